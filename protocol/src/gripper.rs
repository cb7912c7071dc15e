//! The plain description of a parallel-jaw gripper, shared by every crate.
//!
//! Gripper frame (ARCHITECTURE.md): origin at the centre of the palm's mounting face (the wrist
//! flange side of the palm), `+z` is the approach direction, the fingers close along `y`
//! ([`CLOSING_AXIS`]). The host parses and validates a TOML file into this struct; the onboard
//! core samples refinement points from it and the driver reads its stroke and force; the
//! simulator builds the physics gripper from it. Units: metres, newtons, kilograms, radians.
//!
//! Geometry: one palm box, and two identical finger boxes whose inner faces sit at
//! `y = -opening / 2` (finger 0) and `y = +opening / 2` (finger 1), centred on `x = 0`, spanning
//! `z` from [`GripperGeometry::finger_base_z`] to [`GripperGeometry::finger_tip_z`]. The opening is
//! between 0 and [`GripperGeometry::stroke`]. [`GripperGeometry::validate`] checks every size and
//! their consistency; it never panics.
//!
//! Two presets mirror the TOML files shipped in `assets/grippers/` (a host test pins them equal):
//! [`GripperGeometry::FRANKA`] and [`GripperGeometry::JACO2_2F`].

use core::fmt;

use serde::{Deserialize, Serialize};

/// Index of the closing axis in the gripper frame: the fingers always close along `y`.
pub const CLOSING_AXIS: usize = 1;

/// An axis-aligned box in the gripper frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxShape {
    /// Centre of the box in the gripper frame (m).
    pub center: [f32; 3],
    /// Half extents along x, y, z (m).
    pub half_extents: [f32; 3],
}

impl BoxShape {
    /// The lowest corner (`center - half_extents`).
    pub fn min(&self) -> [f32; 3] {
        let [cx, cy, cz] = self.center;
        let [hx, hy, hz] = self.half_extents;
        [cx - hx, cy - hy, cz - hz]
    }

    /// The highest corner (`center + half_extents`).
    pub fn max(&self) -> [f32; 3] {
        let [cx, cy, cz] = self.center;
        let [hx, hy, hz] = self.half_extents;
        [cx + hx, cy + hy, cz + hz]
    }
}

/// One of the two fingers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Finger {
    /// The finger on the `-y` side (it touches `p1` of a grasp).
    Negative,
    /// The finger on the `+y` side (it touches `p2` of a grasp).
    Positive,
}

impl Finger {
    /// `-1.0` for [`Finger::Negative`], `+1.0` for [`Finger::Positive`].
    pub fn sign(self) -> f32 {
        match self {
            Finger::Negative => -1.0,
            Finger::Positive => 1.0,
        }
    }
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
    /// Least free space (m) each finger keeps from the contact as the gripper approaches: the
    /// approach opening is at least `width + 2 * approach_clearance`
    /// ([`GripperGeometry::approach_opening`]). 0 is the paper's rule (twice the width); an
    /// arm's placement error wants more for thin walls (a bowl's rim, a mug's lip).
    #[serde(default)]
    pub approach_clearance: f32,
    /// z of the tool centre point (the nominal pinch point) in the gripper frame (m).
    pub tcp_z: f32,
    /// z of the origin of the robot's tool frame (the frame an arm controller is commanded in)
    /// in the gripper frame (m). The robot's tool frame shares the gripper's `z` axis.
    pub tool_frame_z: f32,
    /// Rotation about `z` from the gripper frame to the robot's tool frame (rad): the tool
    /// frame's x axis is the gripper's x axis rotated by this angle.
    pub tool_frame_yaw: f32,
    /// Maximum grip force: the squeezing force the pads exert on the object (N).
    pub max_force: f32,
    /// Coulomb friction coefficient of the finger pads.
    pub friction: f32,
    /// Mass of one finger (kg).
    pub finger_mass: f32,
    /// Mass of the palm (kg).
    pub palm_mass: f32,
}

/// Why a [`GripperGeometry`] is unusable. Every variant names the offending field (as the
/// TOML key path of the gripper file) and the fix.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum GripperError {
    /// A value is NaN or infinite.
    NonFinite {
        /// The field.
        field: &'static str,
    },
    /// A size, force or mass that must be strictly positive is zero or negative.
    NotPositive {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f32,
    },
    /// A value that must not be negative is negative.
    Negative {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f32,
    },
    /// The finger tip is not beyond its base along the approach axis.
    FingerTipNotBeyondBase {
        /// `finger.base_z`.
        base_z: f32,
        /// `finger.tip_z`.
        tip_z: f32,
    },
    /// The finger box length disagrees with `tip_z - base_z`.
    FingerLengthMismatch {
        /// The finger length from its box (`2 * half extent z`).
        box_length: f32,
        /// `tip_z - base_z`.
        span: f32,
    },
    /// The fingers start inside the palm box (their base is below the palm's top face).
    FingerOverlapsPalm {
        /// `finger.base_z`.
        base_z: f32,
        /// The z of the palm's top face.
        palm_top_z: f32,
    },
    /// Fully open, the fingers reach beyond the palm along `y`: the palm must carry them.
    StrokeWiderThanPalm {
        /// The outer faces of the open fingers, `stroke / 2 + finger thickness` (m).
        finger_outer_y: f32,
        /// The palm's half width along y about the closing centre (m).
        palm_half_width: f32,
    },
    /// The palm is not centred on the closing axis (its centre must have x = y = 0).
    PalmOffCentre {
        /// The palm centre's x.
        x: f32,
        /// The palm centre's y.
        y: f32,
    },
    /// The palm lies (partly) behind the gripper origin (its bottom must be at z >= 0).
    PalmBehindOrigin {
        /// The z of the palm's bottom face.
        bottom_z: f32,
    },
    /// The friction coefficient is outside the plausible range (0, 5].
    FrictionOutOfRange {
        /// The value.
        value: f32,
    },
}

impl fmt::Display for GripperError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            GripperError::NonFinite { field } => {
                write!(
                    f,
                    "`{field}` is not a finite number: give a value in metres/newtons/kilograms"
                )
            }
            GripperError::NotPositive { field, value } => {
                write!(f, "`{field}` must be greater than zero (got {value})")
            }
            GripperError::Negative { field, value } => {
                write!(f, "`{field}` must not be negative (got {value})")
            }
            GripperError::FingerTipNotBeyondBase { base_z, tip_z } => write!(
                f,
                "`finger.tip_z` ({tip_z}) must be greater than `finger.base_z` ({base_z}): \
                 the tip is further along the approach axis +z than the base"
            ),
            GripperError::FingerLengthMismatch { box_length, span } => write!(
                f,
                "`finger.size[2]` ({box_length}) must equal `finger.tip_z - finger.base_z` \
                 ({span}): make the finger box as long as the finger"
            ),
            GripperError::FingerOverlapsPalm { base_z, palm_top_z } => write!(
                f,
                "the fingers overlap the palm: `finger.base_z` ({base_z}) is below the palm's top \
                 face at z = {palm_top_z} (`palm.center[2] + palm.size[2] / 2`); raise the finger \
                 base or shorten the palm"
            ),
            GripperError::StrokeWiderThanPalm { finger_outer_y, palm_half_width } => write!(
                f,
                "`motion.stroke` is too large for the palm: fully open, the fingers' outer faces \
                 reach y = +-{finger_outer_y} but the palm only spans y = +-{palm_half_width}; \
                 reduce the stroke or the finger thickness, or widen `palm.size[1]`"
            ),
            GripperError::PalmOffCentre { x, y } => write!(
                f,
                "`palm.center` must lie on the approach axis (x = y = 0), got x = {x}, y = {y}"
            ),
            GripperError::PalmBehindOrigin { bottom_z } => write!(
                f,
                "the palm's bottom face is at z = {bottom_z} < 0: the gripper origin is the \
                 centre of the palm's mounting face, so `palm.center[2]` must be at least \
                 `palm.size[2] / 2`"
            ),
            GripperError::FrictionOutOfRange { value } => write!(
                f,
                "`contact.friction` must be in (0, 5] (got {value}); rubber pads are about 1"
            ),
        }
    }
}

impl core::error::Error for GripperError {}

/// Tolerance on the consistency of the finger length with its base and tip (m).
const LENGTH_TOLERANCE: f32 = 1e-6;

fn finite(field: &'static str, value: f32) -> Result<f32, GripperError> {
    if value.is_finite() { Ok(value) } else { Err(GripperError::NonFinite { field }) }
}

fn positive(field: &'static str, value: f32) -> Result<f32, GripperError> {
    let value = finite(field, value)?;
    if value > 0.0 { Ok(value) } else { Err(GripperError::NotPositive { field, value }) }
}

fn non_negative(field: &'static str, value: f32) -> Result<f32, GripperError> {
    let value = finite(field, value)?;
    if value >= 0.0 { Ok(value) } else { Err(GripperError::Negative { field, value }) }
}

impl GripperGeometry {
    /// The Franka hand (the paper's gripper). Mirrors `assets/grippers/franka.toml`, where the
    /// sources of every figure are cited.
    pub const FRANKA: GripperGeometry = GripperGeometry {
        palm: BoxShape { center: [0.0, 0.0, 0.033], half_extents: [0.0315, 0.102, 0.033] },
        finger_half_extents: [0.011, 0.01, 0.023],
        finger_base_z: 0.066,
        finger_tip_z: 0.112,
        stroke: 0.08,
        approach_clearance: 0.0,
        tcp_z: 0.1034,
        tool_frame_z: 0.1034,
        tool_frame_yaw: 0.0,
        max_force: 70.0,
        friction: 1.0,
        finger_mass: 0.015,
        palm_mass: 0.73,
    };

    /// A parallel-jaw approximation of the Kinova KG-2 two-finger gripper on the JACO2 arm.
    /// Mirrors `assets/grippers/jaco2-2f.toml`, where the sources and the approximation are
    /// documented.
    pub const JACO2_2F: GripperGeometry = GripperGeometry {
        palm: BoxShape { center: [0.0, 0.0, 0.0575], half_extents: [0.045, 0.085, 0.0575] },
        finger_half_extents: [0.0115, 0.01, 0.044],
        finger_base_z: 0.115,
        finger_tip_z: 0.203,
        stroke: 0.12,
        approach_clearance: 0.008,
        tcp_z: 0.2,
        tool_frame_z: 0.16,
        tool_frame_yaw: core::f32::consts::FRAC_PI_2,
        max_force: 20.0,
        friction: 1.0,
        finger_mass: 0.02,
        palm_mass: 0.78,
    };

    /// Checks every field and their consistency; `Ok(())` means every consumer (sampling,
    /// collision, refinement, physics, driver) can use this gripper.
    pub fn validate(&self) -> Result<(), GripperError> {
        let [px, py, pz] = self.palm.center;
        finite("palm.center[0]", px)?;
        finite("palm.center[1]", py)?;
        finite("palm.center[2]", pz)?;
        let [phx, phy, phz] = self.palm.half_extents;
        positive("palm.size[0]", phx)?;
        positive("palm.size[1]", phy)?;
        positive("palm.size[2]", phz)?;
        let [fhx, fhy, fhz] = self.finger_half_extents;
        positive("finger.size[0]", fhx)?;
        positive("finger.size[1]", fhy)?;
        positive("finger.size[2]", fhz)?;
        let base_z = finite("finger.base_z", self.finger_base_z)?;
        let tip_z = finite("finger.tip_z", self.finger_tip_z)?;
        let stroke = positive("motion.stroke", self.stroke)?;
        non_negative("motion.approach_clearance", self.approach_clearance)?;
        finite("motion.tcp_z", self.tcp_z)?;
        finite("mount.tool_frame_z", self.tool_frame_z)?;
        finite("mount.tool_frame_yaw", self.tool_frame_yaw)?;
        positive("motion.max_force", self.max_force)?;
        let friction = finite("contact.friction", self.friction)?;
        positive("mass.finger", self.finger_mass)?;
        positive("mass.palm", self.palm_mass)?;
        non_negative("finger.base_z", base_z)?;

        if px != 0.0 || py != 0.0 {
            return Err(GripperError::PalmOffCentre { x: px, y: py });
        }
        let bottom_z = pz - phz;
        if bottom_z < -LENGTH_TOLERANCE {
            return Err(GripperError::PalmBehindOrigin { bottom_z });
        }
        if tip_z <= base_z {
            return Err(GripperError::FingerTipNotBeyondBase { base_z, tip_z });
        }
        let box_length = 2.0 * fhz;
        let span = tip_z - base_z;
        if (box_length - span).abs() > LENGTH_TOLERANCE {
            return Err(GripperError::FingerLengthMismatch { box_length, span });
        }
        let palm_top_z = pz + phz;
        if base_z < palm_top_z - LENGTH_TOLERANCE {
            return Err(GripperError::FingerOverlapsPalm { base_z, palm_top_z });
        }
        let finger_outer_y = 0.5 * stroke + 2.0 * fhy;
        if finger_outer_y > phy + LENGTH_TOLERANCE {
            return Err(GripperError::StrokeWiderThanPalm { finger_outer_y, palm_half_width: phy });
        }
        if !(friction > 0.0 && friction <= 5.0) {
            return Err(GripperError::FrictionOutOfRange { value: friction });
        }
        Ok(())
    }

    /// Centre of finger `side` (0: `-y`, 1: `+y`) when the inner faces are `opening` apart.
    pub fn finger_center(&self, side: usize, opening: f32) -> [f32; 3] {
        let finger = if side == 0 { Finger::Negative } else { Finger::Positive };
        self.finger_box(finger, opening).center
    }

    /// The box of `finger` when the inner faces are `opening` apart (the opening is clamped to
    /// `[0, stroke]`; NaN counts as 0).
    pub fn finger_box(&self, finger: Finger, opening: f32) -> BoxShape {
        let opening = self.clamp_opening(opening);
        let half_thickness = self.finger_half_extents[1];
        let y = finger.sign() * (opening * 0.5 + half_thickness);
        let z = 0.5 * (self.finger_base_z + self.finger_tip_z);
        BoxShape { center: [0.0, y, z], half_extents: self.finger_half_extents }
    }

    /// `opening` clamped to `[0, stroke]`; NaN becomes 0.
    pub fn clamp_opening(&self, opening: f32) -> f32 {
        if opening.is_nan() { 0.0 } else { opening.clamp(0.0, self.stroke.max(0.0)) }
    }

    /// The opening the gripper approaches a grasp of contact `width` with: twice the width,
    /// and at least the width plus [`GripperGeometry::approach_clearance`] on each side, where
    /// the stroke allows, else the full stroke (NaN: the full stroke). One rule for every
    /// crate: the physics trial opens to it, the driver commands it before the approach, and
    /// refinement, the scene check and the selection test collisions at it (or wider).
    pub fn approach_opening(&self, width: f32) -> f32 {
        if width.is_nan() {
            self.stroke.max(0.0)
        } else {
            // `max` drops a NaN clearance as it does a negative one.
            let clearance = self.approach_clearance.max(0.0);
            self.clamp_opening((2.0 * width).max(width + 2.0 * clearance))
        }
    }

    /// z of the palm's top face (where the fingers are mounted).
    pub fn palm_top_z(&self) -> f32 {
        self.palm.center[2] + self.palm.half_extents[2]
    }

    /// Length of a finger along the approach axis (m).
    pub fn finger_length(&self) -> f32 {
        self.finger_tip_z - self.finger_base_z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid() {
        assert_eq!(GripperGeometry::FRANKA.validate(), Ok(()));
        assert_eq!(GripperGeometry::JACO2_2F.validate(), Ok(()));
    }

    #[test]
    fn the_approach_opening_is_twice_the_width_within_the_stroke() {
        let g = GripperGeometry::FRANKA;
        assert_eq!(g.approach_opening(0.02), 0.04);
        assert_eq!(g.approach_opening(0.05), g.stroke);
        assert_eq!(g.approach_opening(f32::NAN), g.stroke);
        assert_eq!(g.approach_opening(-1.0), 0.0);
        // The JACO2's clearance widens thin pinches only: a 6 mm wall opens to 22 mm (8 mm per
        // finger), not 12 mm; from a 16 mm width on, twice the width is the wider.
        let j = GripperGeometry::JACO2_2F;
        assert!((j.approach_opening(0.006) - 0.022).abs() < 1e-6);
        assert!((j.approach_opening(0.03) - 0.06).abs() < 1e-6);
        assert_eq!(j.approach_opening(0.1), j.stroke);
    }

    #[test]
    fn each_inconsistency_has_its_error() {
        let good = GripperGeometry::FRANKA;

        let mut g = good;
        g.stroke = f32::NAN;
        assert_eq!(g.validate(), Err(GripperError::NonFinite { field: "motion.stroke" }));

        let mut g = good;
        g.max_force = 0.0;
        assert!(matches!(
            g.validate(),
            Err(GripperError::NotPositive { field: "motion.max_force", .. })
        ));

        let mut g = good;
        g.finger_half_extents[1] = -0.01;
        assert!(matches!(
            g.validate(),
            Err(GripperError::NotPositive { field: "finger.size[1]", .. })
        ));

        let mut g = good;
        g.finger_base_z = 0.05;
        g.finger_tip_z = 0.096;
        assert!(matches!(g.validate(), Err(GripperError::FingerOverlapsPalm { .. })));

        let mut g = good;
        g.stroke = 0.2;
        assert!(matches!(g.validate(), Err(GripperError::StrokeWiderThanPalm { .. })));

        let mut g = good;
        g.finger_tip_z = 0.2;
        assert!(matches!(g.validate(), Err(GripperError::FingerLengthMismatch { .. })));

        let mut g = good;
        g.finger_tip_z = 0.06;
        assert!(matches!(g.validate(), Err(GripperError::FingerTipNotBeyondBase { .. })));

        let mut g = good;
        g.friction = 0.0;
        assert!(matches!(g.validate(), Err(GripperError::FrictionOutOfRange { .. })));

        let mut g = good;
        g.palm.center[1] = 0.01;
        assert!(matches!(g.validate(), Err(GripperError::PalmOffCentre { .. })));
    }

    #[test]
    fn finger_boxes_sit_at_the_opening() {
        let g = GripperGeometry::FRANKA;
        let inner = g.finger_box(Finger::Positive, 0.06).min()[1];
        assert!((inner - 0.03).abs() < 1e-7);
        let inner = g.finger_box(Finger::Negative, 0.06).max()[1];
        assert!((inner + 0.03).abs() < 1e-7);
        // Clamped to the stroke.
        let inner = g.finger_box(Finger::Positive, 1.0).min()[1];
        assert!((inner - 0.04).abs() < 1e-7);
        assert_eq!(g.finger_center(0, 0.06), g.finger_box(Finger::Negative, 0.06).center);
    }
}
