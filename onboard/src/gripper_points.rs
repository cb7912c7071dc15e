//! Points on the gripper's surfaces, in the gripper frame, for the collision loss of refinement
//! (and any other gripper-vs-field check).
//!
//! The paper samples 150 points: 30 on the palm and 60 on each finger ([`PointCounts::PAPER`]).
//! Points are uniform over the surface area of each box (every face, chosen in proportion to its
//! area), for a given finger opening, and deterministic per seed: the generator is a SplitMix64
//! ([`SplitMix64`]), so the same seed gives the same points on every target, with or without std.
//! Capacity is the const generic `N` of [`GripperPoints`] ([`MAX_GRIPPER_POINTS`] in
//! refinement); nothing allocates.

use core::fmt;

use transgrasp_protocol::gripper::{Finger, GripperError, GripperGeometry};

use crate::sdf::Vec3;

/// The paper's palm point count.
pub const DEFAULT_PALM_POINTS: usize = 30;
/// The paper's point count per finger.
pub const DEFAULT_FINGER_POINTS: usize = 60;
/// The paper's total: 30 + 2 x 60.
pub const DEFAULT_GRIPPER_POINTS: usize = DEFAULT_PALM_POINTS + 2 * DEFAULT_FINGER_POINTS;
/// Capacity of the gripper point buffers of refinement.
pub const MAX_GRIPPER_POINTS: usize = 160;

/// How many points to put on each part of the gripper.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PointCounts {
    /// Points on the palm box.
    pub palm: usize,
    /// Points on each finger box.
    pub per_finger: usize,
}

impl PointCounts {
    /// The paper's counts: 30 on the palm, 60 on each finger.
    pub const PAPER: PointCounts =
        PointCounts { palm: DEFAULT_PALM_POINTS, per_finger: DEFAULT_FINGER_POINTS };

    /// Total number of points (saturating).
    pub fn total(&self) -> usize {
        self.palm.saturating_add(self.per_finger.saturating_mul(2))
    }
}

impl Default for PointCounts {
    fn default() -> Self {
        PointCounts::PAPER
    }
}

/// The part of the gripper a point lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripperPart {
    /// The palm box.
    Palm,
    /// One of the finger boxes.
    Finger(Finger),
}

/// Why gripper points could not be sampled.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum SampleError {
    /// More points were requested than the buffer holds.
    TooManyPoints {
        /// Requested total.
        requested: usize,
        /// Capacity `N`.
        capacity: usize,
    },
    /// The gripper geometry is invalid.
    Gripper(GripperError),
    /// The opening is NaN or infinite.
    NonFiniteOpening,
}

impl fmt::Display for SampleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SampleError::TooManyPoints { requested, capacity } => {
                write!(f, "{requested} gripper points requested but the buffer holds {capacity}")
            }
            SampleError::Gripper(e) => write!(f, "invalid gripper: {e}"),
            SampleError::NonFiniteOpening => write!(f, "the finger opening is not finite"),
        }
    }
}

impl core::error::Error for SampleError {}

/// SplitMix64 (Steele, Lea and Flood 2014): a tiny, fast, well-mixed generator. Not
/// cryptographic; used only to place sample points deterministically.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator started from `seed`.
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform float in `[0, 1)` (24 random bits).
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }
}

/// A fixed-capacity set of points on the gripper's surfaces, in the gripper frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperPoints<const N: usize> {
    points: [Vec3; N],
    parts: [GripperPart; N],
    len: usize,
}

/// One uniform point on the surface of a box of half extents `half`, centred at the origin.
fn sample_box_local(half: [f32; 3], rng: &mut SplitMix64) -> Vec3 {
    let [hx, hy, hz] = half;
    // Face areas (each face pair): x-faces 4 hy hz, y-faces 4 hx hz, z-faces 4 hx hy.
    let ax = hy * hz;
    let ay = hx * hz;
    let az = hx * hy;
    let total = ax + ay + az;
    let pick = rng.next_f32() * total;
    let side = if rng.next_f32() < 0.5 { -1.0 } else { 1.0 };
    let u = 2.0 * rng.next_f32() - 1.0;
    let w = 2.0 * rng.next_f32() - 1.0;
    if pick < ax {
        Vec3::new(side * hx, u * hy, w * hz)
    } else if pick < ax + ay {
        Vec3::new(u * hx, side * hy, w * hz)
    } else {
        Vec3::new(u * hx, w * hy, side * hz)
    }
}

/// The center of a part's box with the fingers' inner faces `opening` apart.
fn part_center(gripper: &GripperGeometry, part: GripperPart, opening: f32) -> Vec3 {
    let b = match part {
        GripperPart::Palm => gripper.palm,
        GripperPart::Finger(f) => gripper.finger_box(f, opening),
    };
    let [cx, cy, cz] = b.center;
    Vec3::new(cx, cy, cz)
}

/// Gripper points drawn once, before the fingers are placed: each point's offset from its
/// box's center. The boxes' sizes do not depend on the opening, only the fingers' centers,
/// so [`SurfaceSample::place`] at any opening gives the points [`GripperPoints::sample`] draws
/// there from the same seed, bit for bit; a batch of grasps draws once and places per grasp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceSample<const N: usize> {
    offsets: [Vec3; N],
    parts: [GripperPart; N],
    len: usize,
}

impl<const N: usize> SurfaceSample<N> {
    /// Draws `counts` points on the palm and the two fingers of `gripper` from `seed` (in
    /// order: palm, `-y` finger, `+y` finger).
    pub fn new(
        gripper: &GripperGeometry,
        counts: PointCounts,
        seed: u64,
    ) -> Result<Self, SampleError> {
        let requested = counts.total();
        if requested > N {
            return Err(SampleError::TooManyPoints { requested, capacity: N });
        }
        gripper.validate().map_err(SampleError::Gripper)?;
        let mut out =
            SurfaceSample { offsets: [Vec3::zeros(); N], parts: [GripperPart::Palm; N], len: 0 };
        let mut rng = SplitMix64::new(seed);
        let boxes = [
            (GripperPart::Palm, gripper.palm.half_extents, counts.palm),
            (GripperPart::Finger(Finger::Negative), gripper.finger_half_extents, counts.per_finger),
            (GripperPart::Finger(Finger::Positive), gripper.finger_half_extents, counts.per_finger),
        ];
        let mut slots = out.offsets.iter_mut().zip(out.parts.iter_mut()).take(requested);
        for (part, half, count) in boxes {
            for _ in 0..count {
                if let Some((p, k)) = slots.next() {
                    *p = sample_box_local(half, &mut rng);
                    *k = part;
                }
            }
        }
        out.len = requested;
        Ok(out)
    }

    /// The points with the fingers' inner faces `opening` apart (clamped to `[0, stroke]`),
    /// for the `gripper` the sample was drawn for.
    pub fn place(
        &self,
        gripper: &GripperGeometry,
        opening: f32,
    ) -> Result<GripperPoints<N>, SampleError> {
        if !opening.is_finite() {
            return Err(SampleError::NonFiniteOpening);
        }
        let centers = [
            part_center(gripper, GripperPart::Palm, opening),
            part_center(gripper, GripperPart::Finger(Finger::Negative), opening),
            part_center(gripper, GripperPart::Finger(Finger::Positive), opening),
        ];
        let mut out = GripperPoints::empty();
        let src = self.offsets.iter().zip(&self.parts).take(self.len);
        for ((p, k), (local, part)) in out.points.iter_mut().zip(out.parts.iter_mut()).zip(src) {
            let c = match part {
                GripperPart::Palm => centers[0],
                GripperPart::Finger(Finger::Negative) => centers[1],
                GripperPart::Finger(Finger::Positive) => centers[2],
            };
            *p = local + c;
            *k = *part;
        }
        out.len = self.len;
        Ok(out)
    }
}

impl<const N: usize> GripperPoints<N> {
    /// An empty set.
    pub fn empty() -> Self {
        GripperPoints { points: [Vec3::zeros(); N], parts: [GripperPart::Palm; N], len: 0 }
    }

    /// Samples `counts` points on the palm and the two fingers of `gripper`, with the fingers'
    /// inner faces `opening` apart (clamped to `[0, stroke]`), deterministically from `seed`.
    /// Points come in order: palm, `-y` finger, `+y` finger.
    pub fn sample(
        gripper: &GripperGeometry,
        opening: f32,
        counts: PointCounts,
        seed: u64,
    ) -> Result<Self, SampleError> {
        SurfaceSample::new(gripper, counts, seed)?.place(gripper, opening)
    }

    /// The points, in the gripper frame.
    pub fn points(&self) -> &[Vec3] {
        self.points.get(..self.len).unwrap_or(&[])
    }

    /// The part of each point.
    pub fn parts(&self) -> &[GripperPart] {
        self.parts.get(..self.len).unwrap_or(&[])
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Slack for a point lying on a box face (m).
    const ON_FACE_TOLERANCE: f32 = 1e-6;

    fn on_surface(b: &transgrasp_protocol::gripper::BoxShape, p: &Vec3) -> bool {
        let lo = b.min();
        let hi = b.max();
        let inside =
            (0..3).all(|i| p[i] >= lo[i] - ON_FACE_TOLERANCE && p[i] <= hi[i] + ON_FACE_TOLERANCE);
        let on_face = (0..3).any(|i| {
            (p[i] - lo[i]).abs() < ON_FACE_TOLERANCE || (p[i] - hi[i]).abs() < ON_FACE_TOLERANCE
        });
        inside && on_face
    }

    #[test]
    fn a_placed_sample_moves_only_its_fingers_with_the_opening() {
        // A batch draws once and places per grasp: at every opening each point lies on its
        // part's box, the palm's points stay put and a finger's keep their offset from its box.
        for gripper in [GripperGeometry::FRANKA, GripperGeometry::JACO2_2F] {
            let sample = SurfaceSample::<MAX_GRIPPER_POINTS>::new(&gripper, PointCounts::PAPER, 9)
                .expect("sample");
            let closed = sample.place(&gripper, 0.0).expect("place");
            for opening in [0.013, 0.05, 0.5 * gripper.stroke, 2.0 * gripper.stroke] {
                let placed = sample.place(&gripper, opening).expect("place");
                assert_eq!(placed.len(), PointCounts::PAPER.total());
                for ((p, q), part) in
                    placed.points().iter().zip(closed.points()).zip(placed.parts())
                {
                    let (b, b0) = match part {
                        GripperPart::Palm => (gripper.palm, gripper.palm),
                        GripperPart::Finger(f) => {
                            (gripper.finger_box(*f, opening), gripper.finger_box(*f, 0.0))
                        }
                    };
                    assert!(on_surface(&b, p), "{p:?} off its box at opening {opening}");
                    let (c, c0) = (Vec3::from(b.center), Vec3::from(b0.center));
                    assert!(((p - c) - (q - c0)).norm() < 1e-6, "{part:?} at {opening}");
                }
            }
            assert_eq!(sample.place(&gripper, f32::NAN), Err(SampleError::NonFiniteOpening));
        }
    }

    #[test]
    fn paper_counts_on_each_part_surface() {
        let g = GripperGeometry::FRANKA;
        let pts = GripperPoints::<DEFAULT_GRIPPER_POINTS>::sample(&g, 0.05, PointCounts::PAPER, 7)
            .unwrap();
        assert_eq!(pts.len(), 150);
        let mut counts = [0usize; 3];
        for (p, part) in pts.points().iter().zip(pts.parts()) {
            let b = match part {
                GripperPart::Palm => {
                    counts[0] += 1;
                    g.palm
                }
                GripperPart::Finger(Finger::Negative) => {
                    counts[1] += 1;
                    g.finger_box(Finger::Negative, 0.05)
                }
                GripperPart::Finger(Finger::Positive) => {
                    counts[2] += 1;
                    g.finger_box(Finger::Positive, 0.05)
                }
            };
            assert!(on_surface(&b, p), "{p:?} not on {part:?}");
        }
        assert_eq!(counts, [30, 60, 60]);
    }

    #[test]
    fn same_seed_same_points_other_seed_other_points() {
        let g = GripperGeometry::JACO2_2F;
        let a = GripperPoints::<150>::sample(&g, 0.07, PointCounts::PAPER, 42).unwrap();
        let b = GripperPoints::<150>::sample(&g, 0.07, PointCounts::PAPER, 42).unwrap();
        let c = GripperPoints::<150>::sample(&g, 0.07, PointCounts::PAPER, 43).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.points(), c.points());
    }

    #[test]
    fn capacity_and_bad_input_are_errors() {
        let g = GripperGeometry::FRANKA;
        assert_eq!(
            GripperPoints::<100>::sample(&g, 0.05, PointCounts::PAPER, 1),
            Err(SampleError::TooManyPoints { requested: 150, capacity: 100 })
        );
        assert_eq!(
            GripperPoints::<150>::sample(&g, f32::NAN, PointCounts::PAPER, 1),
            Err(SampleError::NonFiniteOpening)
        );
        let mut bad = g;
        bad.stroke = -1.0;
        assert!(matches!(
            GripperPoints::<150>::sample(&bad, 0.05, PointCounts::PAPER, 1),
            Err(SampleError::Gripper(_))
        ));
    }

    #[test]
    fn splitmix_is_uniform_enough() {
        let mut rng = SplitMix64::new(0);
        let n = 10_000;
        let mean = (0..n).map(|_| rng.next_f32()).sum::<f32>() / n as f32;
        const MEAN_TOLERANCE: f32 = 0.02;
        assert!((mean - 0.5).abs() < MEAN_TOLERANCE);
    }
}
