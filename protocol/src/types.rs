//! Plain types shared by every crate: poses, the two grasp representations, refinement losses,
//! category ids, and the protocol's limits.
//!
//! Units and frames (ARCHITECTURE.md): metres and radians; the gripper frame has its origin at
//! the palm centre, `+z` along the approach direction and the fingers closing along `y`.
//!
//! Every limit of the host link is a named constant here, so that buffers on both ends are sized
//! from one place; `link::Hello` advertises them and `SPEC.md` argues for their values.
//!
//! Panic contract: nothing in this module panics.

use serde::{Deserialize, Serialize};

/// Largest latent code (shape code `z_t` of the Shape Encoder) the link carries.
pub const MAX_LATENT: usize = 64;

/// Most grasp candidates in one batch (one object): the paper labels 50 grasps per source
/// instance, so 64 leaves room and keeps the onboard candidate table at a few kilobytes.
pub const MAX_GRASPS_PER_BATCH: usize = 64;

/// Most grasps (in or out) in one link frame: a batch of 64 grasps is 4 frames. 16 refined grasps
/// are the largest message of the link (1,227 payload bytes); see `SPEC.md`.
pub const GRASPS_PER_FRAME: usize = 16;

/// Most fingers a gripper on the JACO bus has (KG-3: addresses 0x16, 0x17, 0x18).
pub const MAX_FINGERS: usize = 3;

/// Most faults one status message reports.
pub const MAX_FAULTS: usize = 4;

/// A rigid transform: `p_parent = rotation * p_child + translation`.
///
/// `rotation` is a 3x3 rotation matrix stored row-major (`rotation[3 * row + col]`), so the
/// onboard core can use it without converting; `translation` is in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Row-major 3x3 rotation matrix.
    pub rotation: [f32; 9],
    /// Translation (m).
    pub translation: [f32; 3],
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose =
        Pose { rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], translation: [0.0; 3] };

    /// `true` when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.rotation.iter().chain(self.translation.iter()).all(|v| v.is_finite())
    }

    /// `rotation * v` (a direction: no translation).
    pub fn rotate(&self, v: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        [
            r[0] * v[0] + r[1] * v[1] + r[2] * v[2],
            r[3] * v[0] + r[4] * v[1] + r[5] * v[2],
            r[6] * v[0] + r[7] * v[1] + r[8] * v[2],
        ]
    }

    /// `rotation * p + translation` (a point).
    pub fn transform_point(&self, p: [f32; 3]) -> [f32; 3] {
        let q = self.rotate(p);
        [q[0] + self.translation[0], q[1] + self.translation[1], q[2] + self.translation[2]]
    }
}

/// A grasp as a gripper pose: `(R, t, width)`, the gripper frame in some parent frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grasp {
    /// Pose of the gripper frame.
    pub pose: Pose,
    /// Opening between the finger pads (m).
    pub width: f32,
}

impl Grasp {
    /// `true` when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.pose.is_finite() && self.width.is_finite()
    }
}

/// A grasp in the paper's representation `g = (p1, p2, d, v)`: the two grasp points on the object
/// surface, the approach depth (distance from the gripper origin to the line `p1 p2`) and the
/// approach vector. On the link these are in the object frame, in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GraspPoints {
    /// First grasp point `p1` (m).
    pub p1: [f32; 3],
    /// Second grasp point `p2` (m).
    pub p2: [f32; 3],
    /// Approach depth `d` (m).
    pub depth: f32,
    /// Approach vector `v` (unit length by convention; not checked on the wire).
    pub approach: [f32; 3],
}

impl GraspPoints {
    /// `true` when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.p1.iter().chain(self.p2.iter()).chain(self.approach.iter()).all(|v| v.is_finite())
            && self.depth.is_finite()
    }
}

/// The refinement losses of one grasp after the last refinement step (paper, Sec. 3.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefineLosses {
    /// Antipodal loss `L_anti`.
    pub anti: f32,
    /// Touch loss `L_touch`.
    pub touch: f32,
    /// Collision loss `L_collision`.
    pub collision: f32,
    /// Regularisation loss `L_reg`.
    pub reg: f32,
    /// The weighted total the refinement minimised.
    pub total: f32,
}

impl RefineLosses {
    /// `true` when every component is finite.
    pub fn is_finite(&self) -> bool {
        [self.anti, self.touch, self.collision, self.reg, self.total].iter().all(|v| v.is_finite())
    }
}

/// An object category. Users train their own categories, so this is an open number with names
/// for the categories the project ships.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct CategoryId(pub u16);

impl CategoryId {
    /// Mugs.
    pub const MUG: CategoryId = CategoryId(0);
    /// Bottles.
    pub const BOTTLE: CategoryId = CategoryId(1);
    /// Bowls.
    pub const BOWL: CategoryId = CategoryId(2);
    /// First id for user-trained categories.
    pub const FIRST_USER: CategoryId = CategoryId(0x100);
}
