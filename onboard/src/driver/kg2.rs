//! The Kinova KG-2 two-finger gripper's opening table: planned width <-> finger position.
//!
//! The fingers rotate (KINOVA.md): the gap between the distal pads as a function of the driven
//! proximal joint's angle was measured from Kinova's URDF meshes:
//!
//! | angle (rad) | 0 | 0.4 | 0.8 | 1.0 | 1.2 | 1.4 |
//! | --- | --- | --- | --- | --- | --- | --- |
//! | gap (mm) | 122 | 99 | 67 | 50 | 26 | 0 |
//!
//! Between the entries the gap is interpolated linearly. Bus units follow
//! `angle (deg) = units * 80 / 6800`, so 1.4 rad (80.2 deg) lies just past the closed end; the
//! command is clamped to 6800 units. The published mapping "70 mm = 4000 units" agrees with this
//! table to 5 mm.
//!
//! Panic contract: nothing here panics; NaN widths map to fully open.

use transgrasp_protocol::jaco::FingerPosition;

/// The opening table: (finger angle in rad, gap between the pads in m), angle increasing.
pub const KG2_OPENING: [(f32, f32); 6] =
    [(0.0, 0.122), (0.4, 0.099), (0.8, 0.067), (1.0, 0.050), (1.2, 0.026), (1.4, 0.0)];

/// Widest opening (m): the gap with the fingers fully open.
pub const KG2_MAX_WIDTH: f32 = 0.122;

/// The finger angle (rad) at which the pads are `width` metres apart (clamped into the table).
pub fn width_to_angle(width: f32) -> f32 {
    if width.is_nan() || width >= KG2_MAX_WIDTH {
        return 0.0;
    }
    let mut previous = (0.0f32, KG2_MAX_WIDTH);
    for &(angle, gap) in KG2_OPENING.iter().skip(1) {
        if width >= gap {
            let (a0, g0) = previous;
            let t = (g0 - width) / (g0 - gap);
            return a0 + t * (angle - a0);
        }
        previous = (angle, gap);
    }
    previous.0
}

/// The gap (m) between the pads at finger angle `angle` (rad), clamped into the table.
pub fn angle_to_width(angle: f32) -> f32 {
    if angle.is_nan() || angle <= 0.0 {
        return KG2_MAX_WIDTH;
    }
    let mut previous = (0.0f32, KG2_MAX_WIDTH);
    for &(a, gap) in KG2_OPENING.iter().skip(1) {
        if angle <= a {
            let (a0, g0) = previous;
            let t = (angle - a0) / (a - a0);
            return g0 + t * (gap - g0);
        }
        previous = (a, gap);
    }
    previous.1
}

/// The finger position command (bus units, clamped to `OPEN..=CLOSED`) for a pad gap of `width`.
pub fn width_to_position(width: f32) -> FingerPosition {
    FingerPosition::from_radians(width_to_angle(width)).clamped()
}

/// The pad gap (m) at a finger position.
pub fn position_to_width(position: FingerPosition) -> f32 {
    angle_to_width(position.clamped().radians())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance of round trips through the table (m).
    const WIDTH_TOLERANCE: f32 = 1e-4;
    /// Agreement with the published "70 mm = 4000 units" point (m of gap).
    const PUBLISHED_TOLERANCE: f32 = 0.005;

    #[test]
    fn table_entries_are_exact() {
        for &(angle, gap) in &KG2_OPENING {
            assert!((width_to_angle(gap) - angle).abs() < 1e-5, "gap {gap}");
            assert!((angle_to_width(angle) - gap).abs() < 1e-6, "angle {angle}");
        }
    }

    #[test]
    fn widths_round_trip_and_clamp() {
        for mm in 1..120 {
            let w = mm as f32 * 1e-3;
            let p = width_to_position(w);
            assert!((position_to_width(p) - w).abs() < WIDTH_TOLERANCE, "{w}");
        }
        assert_eq!(width_to_position(0.2), FingerPosition::OPEN);
        assert_eq!(width_to_position(f32::NAN), FingerPosition::OPEN);
        assert_eq!(width_to_position(-1.0), FingerPosition::CLOSED);
        // Wider gaps take smaller finger positions.
        assert!(width_to_position(0.06).units() < width_to_position(0.03).units());
    }

    #[test]
    fn agrees_with_published_mapping() {
        let width = position_to_width(FingerPosition::from_units(4000.0));
        assert!((width - 0.070).abs() < PUBLISHED_TOLERANCE, "{width}");
    }
}
