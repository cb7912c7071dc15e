//! Where the fingers stop: the pluggable contact model of the simulated gripper.
//!
//! The finger actuators of [`super::SimArm`] integrate their own motion (a position loop at a
//! finite speed) and ask a [`FingerContact`] each step where the fingers actually get to. The
//! simple models here are kinematic: [`FreeFingers`] never stop, [`ObjectBetweenFingers`] stops
//! each finger at the position where its pad meets an object of a given width (KG-2 opening
//! table). The actuator turns "driven further than reached" into a rising motor current, so a
//! stall looks on the bus as it does on the arm: position stops short, current climbs to the
//! limit. A physics-backed model (the rapier grasp trial of `crate::trial`) plugs in through the
//! same trait: it receives each finger's drive position and motor current per step and reports
//! the joint positions its solver reached.

/// The KG-2 opening table (KINOVA.md): (finger angle in rad, gap between the pads in m).
pub const KG2_OPENING: [(f32, f32); 6] =
    [(0.0, 0.122), (0.4, 0.099), (0.8, 0.067), (1.0, 0.050), (1.2, 0.026), (1.4, 0.0)];

/// Bus units at the closed end (80 degrees).
pub const FINGER_CLOSED_UNITS: f32 = 6800.0;

/// The finger position (bus units) at which the pads are `width` metres apart (clamped).
pub fn width_to_finger_units(width: f32) -> f32 {
    let angle = if width.is_nan() || width >= 0.122 {
        0.0
    } else {
        let mut angle = 1.4;
        for pair in KG2_OPENING.windows(2) {
            let ((a0, g0), (a1, g1)) = (pair[0], pair[1]);
            if width >= g1 {
                angle = a0 + (g0 - width) / (g0 - g1) * (a1 - a0);
                break;
            }
        }
        angle
    };
    (angle.to_degrees() * FINGER_CLOSED_UNITS / 80.0).clamp(0.0, FINGER_CLOSED_UNITS)
}

/// The contact model of the fingers. Called once per simulation step with every finger.
pub trait FingerContact: Send {
    /// One step of `dt_s` seconds. For finger `i`: `from[i]` is its position before the step,
    /// `drive[i]` where its motor would take it unobstructed (bus units) and `effort_a[i]` its
    /// motor current (A). Writes where the finger actually is after the step into `reached[i]`.
    fn step(
        &mut self,
        dt_s: f64,
        from: &[f32],
        drive: &[f32],
        effort_a: &[f32],
        reached: &mut [f32],
    );

    /// A short name for reports.
    fn name(&self) -> &str;
}

/// Nothing between the fingers.
#[derive(Debug, Clone, Copy, Default)]
pub struct FreeFingers;

impl FingerContact for FreeFingers {
    fn step(&mut self, _: f64, _: &[f32], drive: &[f32], _: &[f32], reached: &mut [f32]) {
        reached.copy_from_slice(drive);
    }

    fn name(&self) -> &str {
        "free"
    }
}

/// A rigid object centred between the pads: every finger closing past the position where the
/// gap equals the object's width stops there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectBetweenFingers {
    /// The object's width across the pads (m).
    pub width: f32,
    /// The finger position at contact (bus units).
    pub contact_units: f32,
}

impl ObjectBetweenFingers {
    /// An object `width` metres wide.
    pub fn new(width: f32) -> Self {
        Self { width, contact_units: width_to_finger_units(width) }
    }
}

impl FingerContact for ObjectBetweenFingers {
    fn step(&mut self, _: f64, from: &[f32], drive: &[f32], _: &[f32], reached: &mut [f32]) {
        for ((r, &f), &d) in reached.iter_mut().zip(from).zip(drive) {
            // A finger already past the contact point (the object was put in after closing)
            // moves freely; one crossing it stops on the object.
            *r = if f <= self.contact_units && d > self.contact_units {
                self.contact_units
            } else {
                d
            };
        }
    }

    fn name(&self) -> &str {
        "object"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance of the table conversions (units).
    const UNIT_TOLERANCE: f32 = 0.5;

    #[test]
    fn table_converts_widths() {
        assert_eq!(width_to_finger_units(0.2), 0.0);
        assert_eq!(width_to_finger_units(0.0), FINGER_CLOSED_UNITS);
        let at_067 = 0.8f32.to_degrees() * FINGER_CLOSED_UNITS / 80.0;
        assert!((width_to_finger_units(0.067) - at_067).abs() < UNIT_TOLERANCE);
    }

    #[test]
    fn object_stops_closing_fingers_only() {
        let mut object = ObjectBetweenFingers::new(0.06);
        let c = object.contact_units;
        let mut reached = [0.0; 2];
        object.step(0.001, &[c - 10.0, c + 10.0], &[c + 30.0, c + 40.0], &[0.0; 2], &mut reached);
        assert_eq!(reached, [c, c + 40.0]);
        object.step(0.001, &[c, 0.0], &[c - 20.0, 100.0], &[0.0; 2], &mut reached);
        assert_eq!(reached, [c - 20.0, 100.0]);
    }
}
