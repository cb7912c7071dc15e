//! The plain description of a parallel-jaw gripper, shared by every crate.
//!
//! Gripper frame (ARCHITECTURE.md): origin at the palm centre, `+z` is the approach direction,
//! the fingers close along `y`. The host parses and validates a TOML file into this struct; the
//! onboard core samples refinement points from it and the driver reads its stroke and force;
//! the simulator builds the physics gripper from it. Units: metres, newtons, kilograms.

use serde::{Deserialize, Serialize};

/// An axis-aligned box in the gripper frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxShape {
    /// Centre of the box in the gripper frame (m).
    pub center: [f32; 3],
    /// Half extents along x, y, z (m).
    pub half_extents: [f32; 3],
}

/// A parallel-jaw gripper: a palm box and two identical finger boxes that slide along `y`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GripperGeometry {
    /// The palm (and everything rigidly attached to it) as one box.
    pub palm: BoxShape,
    /// Finger half extents: x (pad width), y (finger thickness), z (finger length / 2).
    pub finger_half_extents: [f32; 3],
    /// z of the finger's base (palm side) in the gripper frame (m).
    pub finger_base_z: f32,
    /// z of the finger's tip in the gripper frame (m).
    pub finger_tip_z: f32,
    /// Maximum opening between the inner faces of the two fingers (m).
    pub stroke: f32,
    /// z of the tool centre point (the nominal pinch point) in the gripper frame (m).
    pub tcp_z: f32,
    /// Maximum grip force of each finger (N).
    pub max_force: f32,
    /// Coulomb friction coefficient of the finger pads.
    pub friction: f32,
    /// Mass of one finger (kg).
    pub finger_mass: f32,
    /// Mass of the palm (kg).
    pub palm_mass: f32,
}

impl GripperGeometry {
    /// Centre of finger `side` (0: `-y`, 1: `+y`) when the inner faces are `opening` apart.
    pub fn finger_center(&self, side: usize, opening: f32) -> [f32; 3] {
        let half_thickness = self.finger_half_extents[1];
        let y = opening * 0.5 + half_thickness;
        let z = 0.5 * (self.finger_base_z + self.finger_tip_z);
        if side == 0 { [0.0, -y, z] } else { [0.0, y, z] }
    }
}
