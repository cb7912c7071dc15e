//! Grasp geometry: the gripper pose `(R, t, width)` and the paper's surface representation
//! `g = (p1, p2, d, v)`, and the two conversions of the paper's supplementary material.
//!
//! - [`GraspPoints::to_pose`] is Algorithm 2 (`g -> R, t`), exactly as published:
//!   `y = unit(p2 - p1)`, `x = unit(y x v)`, `z = x x y`, `R = [x y z]` (columns),
//!   `t = (p1 + p2) / 2 - z d`, `width = |p2 - p1|`. Degenerate input (coincident points, an
//!   approach parallel to the closing line, non-finite numbers) is an error, never NaN.
//! - [`grasp_points_from_pose`] is Algorithm 1 (`R, t -> g`), generic over [`Sdf`]: closing
//!   lines between the finger corner points `A, B` (base) and `D, C` (tip) are swept from each
//!   end (`sweep_steps` steps, 100 in the paper) until a line touches the object; the first
//!   touching line of each sweep is then located between its last free neighbour and itself by
//!   bisection (an addition to the paper, which keeps its 1/100 quantisation), and the middle
//!   line's two surface crossings are `p1` (from the `-y` finger) and `p2` (from the `+y` finger).
//!
//! Conventions (ARCHITECTURE.md): the gripper frame has its origin at the palm's mounting face,
//! `+z` the approach direction, the fingers closing along `y`; `R`'s columns are the gripper's
//! axes in the object frame. `p1` is touched by the `-y` finger, `p2` by the `+y` finger.
//! Nothing here panics or allocates.

use core::fmt;

use transgrasp_protocol::gripper::GripperGeometry;
use wide::f32x4;

use crate::sdf::{Sdf, Vec3};

/// 3x3 matrix type of the geometric API.
pub type Mat3 = nalgebra::Matrix3<f32>;

/// Smallest grasp width (distance between `p1` and `p2`) Algorithm 2 accepts, in the units of
/// the frame (m).
pub const MIN_GRASP_WIDTH: f32 = 1e-6;

/// Smallest sine of the angle between the approach vector and the closing line that Algorithm 2
/// accepts; below it `x = unit(y x v)` is undefined.
pub const MIN_APPROACH_SINE: f32 = 1e-4;

/// The paper's grasp representation `g = (p1, p2, d, v)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspPoints {
    /// Contact point of the `-y` finger on the object surface.
    pub p1: Vec3,
    /// Contact point of the `+y` finger on the object surface.
    pub p2: Vec3,
    /// Approach depth `d`: distance from the gripper origin to the line through `p1`, `p2`,
    /// measured along the approach axis.
    pub depth: f32,
    /// Approach vector `v` (need not be unit length nor exactly perpendicular to `p2 - p1`:
    /// Algorithm 2 orthonormalises it).
    pub approach: Vec3,
}

/// A gripper pose: the gripper frame in the object (or camera) frame, and the opening.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspPose {
    /// Rotation whose columns are the gripper's x, y (closing) and z (approach) axes.
    pub rotation: Mat3,
    /// Position of the gripper origin.
    pub translation: Vec3,
    /// Distance between the contact points (the opening at contact).
    pub width: f32,
}

/// Why Algorithm 2 cannot build a pose from a [`GraspPoints`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum GraspError {
    /// A coordinate, the depth or the approach vector is NaN or infinite.
    NonFinite,
    /// `p1` and `p2` are closer than [`MIN_GRASP_WIDTH`].
    CoincidentPoints,
    /// The approach vector is zero or parallel to `p2 - p1` (sine below [`MIN_APPROACH_SINE`]).
    ApproachParallelToClosing,
}

impl fmt::Display for GraspError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GraspError::NonFinite => write!(f, "the grasp has a non-finite coordinate"),
            GraspError::CoincidentPoints => {
                write!(f, "the grasp points coincide: the closing direction is undefined")
            }
            GraspError::ApproachParallelToClosing => {
                write!(f, "the approach vector is zero or parallel to the closing line p2 - p1")
            }
        }
    }
}

impl core::error::Error for GraspError {}

/// The intermediate values of Algorithm 2, kept for the chain rule of refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Algorithm2 {
    /// Gripper x axis.
    pub x: Vec3,
    /// Gripper y (closing) axis `unit(p2 - p1)`.
    pub y: Vec3,
    /// Gripper z (approach) axis.
    pub z: Vec3,
    /// `|p2 - p1|`.
    pub width: f32,
    /// `|y x v|` before normalisation.
    pub cross_norm: f32,
    /// `(p1 + p2) / 2`.
    pub mid: Vec3,
}

fn finite_vec(v: &Vec3) -> bool {
    v.iter().all(|c| c.is_finite())
}

impl Algorithm2 {
    pub(crate) fn new(g: &GraspPoints) -> Result<Self, GraspError> {
        if !g.is_finite() {
            return Err(GraspError::NonFinite);
        }
        let a = g.p2 - g.p1;
        let width = a.norm();
        if !width.is_finite() || width < MIN_GRASP_WIDTH {
            return Err(GraspError::CoincidentPoints);
        }
        let y = a / width;
        let v_norm = g.approach.norm();
        if !v_norm.is_finite() || v_norm <= 0.0 {
            return Err(GraspError::ApproachParallelToClosing);
        }
        let c = y.cross(&g.approach);
        let cross_norm = c.norm();
        if !cross_norm.is_finite() || cross_norm < MIN_APPROACH_SINE * v_norm {
            return Err(GraspError::ApproachParallelToClosing);
        }
        let x = c / cross_norm;
        let z = x.cross(&y);
        let mid = (g.p1 + g.p2) * 0.5;
        Ok(Algorithm2 { x, y, z, width, cross_norm, mid })
    }

    pub(crate) fn pose(&self, depth: f32) -> GraspPose {
        GraspPose {
            rotation: Mat3::from_columns(&[self.x, self.y, self.z]),
            translation: self.mid - self.z * depth,
            width: self.width,
        }
    }
}

impl GraspPoints {
    /// From its host-link form.
    pub fn from_wire(g: &transgrasp_protocol::types::GraspPoints) -> Self {
        Self {
            p1: Vec3::from(g.p1),
            p2: Vec3::from(g.p2),
            depth: g.depth,
            approach: Vec3::from(g.approach),
        }
    }

    /// Its host-link form.
    pub fn to_wire(&self) -> transgrasp_protocol::types::GraspPoints {
        transgrasp_protocol::types::GraspPoints {
            p1: [self.p1.x, self.p1.y, self.p1.z],
            p2: [self.p2.x, self.p2.y, self.p2.z],
            depth: self.depth,
            approach: [self.approach.x, self.approach.y, self.approach.z],
        }
    }

    /// Algorithm 2 of the supplementary: the gripper pose of this grasp.
    pub fn to_pose(&self) -> Result<GraspPose, GraspError> {
        Algorithm2::new(self).map(|parts| parts.pose(self.depth))
    }

    /// The inverse of Algorithm 2 for a chosen `depth`: the grasp whose pose ([`Self::to_pose`])
    /// is `pose`, with its closing line `depth` along the approach axis from the gripper origin
    /// (`p1, p2 = t + depth z -/+ (width / 2) y`, approach `z`). A pose fixes the closing line
    /// but not where along the approach the contacts are, so the depth is the caller's: the one
    /// of the grasp the pose was refined from keeps the points near the object. This is how a
    /// host turns the onboard core's refined poses (the link sends `(R, t, width)`) back into
    /// grasp points; exact for a rigid `R` (`to_pose` returns `pose` to rounding).
    pub fn from_pose(pose: &GraspPose, depth: f32) -> Self {
        let (y, z) = (pose.closing_axis(), pose.approach());
        let mid = pose.translation + z * depth;
        let half = y * (0.5 * pose.width);
        GraspPoints { p1: mid - half, p2: mid + half, depth, approach: z }
    }

    /// `|p2 - p1|`.
    pub fn width(&self) -> f32 {
        (self.p2 - self.p1).norm()
    }

    /// True when every number is finite.
    pub fn is_finite(&self) -> bool {
        finite_vec(&self.p1)
            && finite_vec(&self.p2)
            && finite_vec(&self.approach)
            && self.depth.is_finite()
    }
}

impl GraspPose {
    /// From its host-link form (`rotation` row-major).
    pub fn from_wire(g: &transgrasp_protocol::types::Grasp) -> Self {
        GraspPose {
            rotation: Mat3::from_row_slice(&g.pose.rotation),
            translation: Vec3::from(g.pose.translation),
            width: g.width,
        }
    }

    /// Its host-link form.
    pub fn to_wire(&self) -> transgrasp_protocol::types::Grasp {
        let mut rotation = [0.0f32; 9];
        for (k, slot) in rotation.iter_mut().enumerate() {
            // Row-major; `get` keeps the no-panic contract (k < 9 always holds).
            *slot = self.rotation.get((k / 3, k % 3)).copied().unwrap_or(0.0);
        }
        let t = &self.translation;
        transgrasp_protocol::types::Grasp {
            pose: transgrasp_protocol::types::Pose { rotation, translation: [t.x, t.y, t.z] },
            width: self.width,
        }
    }

    /// The gripper's x axis (first column of `R`).
    pub fn x_axis(&self) -> Vec3 {
        self.rotation.column(0).into_owned()
    }

    /// The closing axis `y` (second column of `R`).
    pub fn closing_axis(&self) -> Vec3 {
        self.rotation.column(1).into_owned()
    }

    /// The approach axis `z` (third column of `R`).
    pub fn approach(&self) -> Vec3 {
        self.rotation.column(2).into_owned()
    }

    /// A point given in the gripper frame, expressed in the pose's frame: `R q + t`.
    ///
    /// In four-lane vectors, the columns scaled by `q`'s coordinates: per row
    /// `((r0 qx + r1 qy) + r2 qz) + t`, nalgebra's own order of operations for `R * q + t`, so
    /// the same bits in half the arithmetic (this runs for every gripper point of every
    /// evaluation).
    #[inline]
    pub fn transform_point(&self, q: &Vec3) -> Vec3 {
        let lanes = |v: &Vec3| f32x4::from([v.x, v.y, v.z, 0.0]);
        let r = &self.rotation;
        let (c0, c1, c2) = (
            lanes(&r.column(0).into_owned()),
            lanes(&r.column(1).into_owned()),
            lanes(&r.column(2).into_owned()),
        );
        let v = ((c0 * q.x + c1 * q.y) + c2 * q.z) + lanes(&self.translation);
        let [x, y, z, _] = v.to_array();
        Vec3::new(x, y, z)
    }

    /// A point of the pose's frame expressed in the gripper frame: `R^T (p - t)`.
    pub fn inverse_transform_point(&self, p: &Vec3) -> Vec3 {
        self.rotation.transpose() * (p - self.translation)
    }

    /// True when every number is finite and `R` is a rotation within `tolerance`
    /// (`|R^T R - I|` entries and `|det R - 1|`).
    pub fn is_rigid(&self, tolerance: f32) -> bool {
        let finite = self.rotation.iter().all(|c| c.is_finite())
            && finite_vec(&self.translation)
            && self.width.is_finite();
        if !finite {
            return false;
        }
        let err = self.rotation.transpose() * self.rotation - Mat3::identity();
        err.iter().all(|e| e.abs() <= tolerance)
            && (self.rotation.determinant() - 1.0).abs() <= tolerance
    }
}

/// Parameters of Algorithm 1's contact search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactSearch {
    /// Steps of each sweep from one finger end to the other (the paper uses 100).
    pub sweep_steps: u32,
    /// Samples along one closing line for the contact test and the crossing search, at most
    /// [`MAX_LINE_SAMPLES`].
    pub line_samples: u32,
    /// Bisection iterations locating a sweep's first contact and each surface crossing
    /// (0 keeps the paper's quantisation of one sweep step).
    pub bisection_iterations: u32,
    /// Finger opening in which the search runs (the corner points sit on the fingers' inner
    /// faces at `y = +-opening / 2`); `None` uses the gripper's full stroke.
    pub opening: Option<f32>,
}

impl Default for ContactSearch {
    fn default() -> Self {
        ContactSearch {
            sweep_steps: 100,
            line_samples: 128,
            bisection_iterations: 30,
            opening: None,
        }
    }
}

/// Capacity of the per-line sample buffer of Algorithm 1.
pub const MAX_LINE_SAMPLES: u32 = 512;

/// Iterations of the golden-section search that refines a line's minimum distance between
/// samples, so that a line grazing the object between two samples still counts as a contact.
const LINE_MINIMUM_ITERATIONS: u32 = 24;

/// Why Algorithm 1 found no grasp points.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ContactError {
    /// The pose or the opening is non-finite, or `R` is not a rotation.
    InvalidPose,
    /// `sweep_steps` or `line_samples` is zero, or `line_samples` exceeds [`MAX_LINE_SAMPLES`].
    InvalidSearch,
    /// No closing line between the fingers touches the object.
    NoContact,
    /// The middle line between the two first contacts does not cross the surface (a thin or
    /// forked object between the fingers).
    MiddleLineMisses,
    /// The field returned a non-finite value.
    NonFiniteField,
}

impl fmt::Display for ContactError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ContactError::InvalidPose => write!(f, "the gripper pose is not a finite rigid pose"),
            ContactError::InvalidSearch => write!(
                f,
                "the contact search needs sweep_steps >= 1 and 2 <= line_samples <= {MAX_LINE_SAMPLES}"
            ),
            ContactError::NoContact => write!(f, "the fingers touch nothing"),
            ContactError::MiddleLineMisses => {
                write!(f, "the middle closing line does not cross the object surface")
            }
            ContactError::NonFiniteField => {
                write!(f, "the distance field returned a non-finite value")
            }
        }
    }
}

impl core::error::Error for ContactError {}

/// Rotation tolerance of the pose accepted by Algorithm 1.
const RIGID_TOLERANCE: f32 = 1e-3;

/// One closing line: from `e` (on the `-y` finger's inner face) to `f` (on the `+y` finger's).
struct ClosingLines {
    a: Vec3,
    b: Vec3,
    c: Vec3,
    d: Vec3,
}

impl ClosingLines {
    /// The line at sweep parameter `s` (0: finger base `AB`, 1: finger tip `DC`).
    fn at(&self, s: f32) -> (Vec3, Vec3) {
        (self.a + (self.d - self.a) * s, self.b + (self.c - self.b) * s)
    }
}

struct LineProbe<'a, S: ?Sized> {
    sdf: &'a S,
    samples: usize,
}

impl<S: Sdf + ?Sized> LineProbe<'_, S> {
    /// Distances at `samples` evenly spaced points from `e` to `f` (both included).
    fn sample(&self, e: &Vec3, f: &Vec3, out: &mut [f32]) -> Result<usize, ContactError> {
        let mut points = [Vec3::zeros(); MAX_LINE_SAMPLES as usize];
        let n = self.samples.min(points.len()).min(out.len());
        let denom = (n.max(2) - 1) as f32;
        for (i, p) in points.iter_mut().take(n).enumerate() {
            *p = e + (f - e) * (i as f32 / denom);
        }
        let (pts, dst) = (points.get(..n), out.get_mut(..n));
        if let (Some(pts), Some(dst)) = (pts, dst) {
            self.sdf.distance_batch(pts, dst);
            if dst.iter().any(|d| !d.is_finite()) {
                return Err(ContactError::NonFiniteField);
            }
        }
        Ok(n)
    }

    /// True when the segment `e f` reaches the object (its minimum distance is <= 0).
    fn touches(&self, e: &Vec3, f: &Vec3) -> Result<bool, ContactError> {
        let mut d = [0.0f32; MAX_LINE_SAMPLES as usize];
        let n = self.sample(e, f, &mut d)?;
        let mut best = 0usize;
        let mut best_d = f32::INFINITY;
        for (i, &di) in d.iter().take(n).enumerate() {
            if di <= 0.0 {
                return Ok(true);
            }
            if di < best_d {
                best_d = di;
                best = i;
            }
        }
        // Refine the minimum between the neighbours of the best sample (golden section).
        let denom = (n.max(2) - 1) as f32;
        let mut lo = (best.saturating_sub(1)) as f32 / denom;
        let mut hi = ((best + 1).min(n.saturating_sub(1))) as f32 / denom;
        const INV_PHI: f32 = 0.618_034;
        let point = |t: f32| e + (f - e) * t;
        let mut t1 = hi - INV_PHI * (hi - lo);
        let mut t2 = lo + INV_PHI * (hi - lo);
        let mut d1 = self.sdf.distance(&point(t1));
        let mut d2 = self.sdf.distance(&point(t2));
        for _ in 0..LINE_MINIMUM_ITERATIONS {
            if !(d1.is_finite() && d2.is_finite()) {
                return Err(ContactError::NonFiniteField);
            }
            if d1 <= 0.0 || d2 <= 0.0 {
                return Ok(true);
            }
            if d1 < d2 {
                hi = t2;
                t2 = t1;
                d2 = d1;
                t1 = hi - INV_PHI * (hi - lo);
                d1 = self.sdf.distance(&point(t1));
            } else {
                lo = t1;
                t1 = t2;
                d1 = d2;
                t2 = lo + INV_PHI * (hi - lo);
                d2 = self.sdf.distance(&point(t2));
            }
        }
        Ok(d1 <= 0.0 || d2 <= 0.0)
    }

    /// The first surface crossing walking from `from` towards `to`, or `None`.
    fn first_crossing(
        &self,
        from: &Vec3,
        to: &Vec3,
        bisections: u32,
    ) -> Result<Option<Vec3>, ContactError> {
        let mut d = [0.0f32; MAX_LINE_SAMPLES as usize];
        let n = self.sample(from, to, &mut d)?;
        let denom = (n.max(2) - 1) as f32;
        let Some(j) = d.iter().take(n).position(|&di| di <= 0.0) else {
            return Ok(None);
        };
        if j == 0 {
            // The finger face itself is inside the object.
            return Ok(Some(*from));
        }
        let point = |t: f32| from + (to - from) * t;
        let mut lo = (j - 1) as f32 / denom;
        let mut hi = j as f32 / denom;
        for _ in 0..bisections {
            let mid = 0.5 * (lo + hi);
            let dm = self.sdf.distance(&point(mid));
            if !dm.is_finite() {
                return Err(ContactError::NonFiniteField);
            }
            if dm <= 0.0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        // Linear interpolation of the bracket's distances gives the crossing to second order.
        let dl = self.sdf.distance(&point(lo));
        let dh = self.sdf.distance(&point(hi));
        let t = if dl.is_finite() && dh.is_finite() && dl > dh {
            lo + (hi - lo) * (dl / (dl - dh))
        } else {
            hi
        };
        Ok(Some(point(t.clamp(lo, hi))))
    }
}

/// One sweep of Algorithm 1: the sweep parameter of the first line that touches the object,
/// walking from `start` to `end`.
fn first_touching_line<S: Sdf + ?Sized>(
    probe: &LineProbe<'_, S>,
    lines: &ClosingLines,
    start: f32,
    end: f32,
    search: &ContactSearch,
) -> Result<Option<f32>, ContactError> {
    let steps = search.sweep_steps;
    let mut previous = start;
    for i in 0..=steps {
        let s = start + (end - start) * (i as f32 / steps as f32);
        let (e, f) = lines.at(s);
        if probe.touches(&e, &f)? {
            if i == 0 {
                return Ok(Some(s));
            }
            let (mut free, mut touching) = (previous, s);
            for _ in 0..search.bisection_iterations {
                let mid = 0.5 * (free + touching);
                let (e, f) = lines.at(mid);
                if probe.touches(&e, &f)? {
                    touching = mid;
                } else {
                    free = mid;
                }
            }
            return Ok(Some(touching));
        }
        previous = s;
    }
    Ok(None)
}

/// Algorithm 1 of the supplementary: the grasp points `g = (p1, p2, d, v)` of a gripper at
/// `pose` around the object `sdf`, or why there are none.
///
/// `v` is the pose's approach axis (unit length) and `d` the gripper-frame `z` of the middle
/// closing line (its distance from the gripper origin). `pose.width` is not used: the search
/// runs in `search.opening` (default: the full stroke).
pub fn grasp_points_from_pose<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    pose: &GraspPose,
    search: &ContactSearch,
) -> Result<GraspPoints, ContactError> {
    if search.sweep_steps == 0 || search.line_samples < 2 || search.line_samples > MAX_LINE_SAMPLES
    {
        return Err(ContactError::InvalidSearch);
    }
    if !pose.is_rigid(RIGID_TOLERANCE) {
        return Err(ContactError::InvalidPose);
    }
    let opening = search.opening.unwrap_or(gripper.stroke);
    if !opening.is_finite()
        || !gripper.finger_base_z.is_finite()
        || !gripper.finger_tip_z.is_finite()
    {
        return Err(ContactError::InvalidPose);
    }
    let half = 0.5 * gripper.clamp_opening(opening);
    let (base, tip) = (gripper.finger_base_z, gripper.finger_tip_z);
    let lines = ClosingLines {
        a: pose.transform_point(&Vec3::new(0.0, -half, base)),
        b: pose.transform_point(&Vec3::new(0.0, half, base)),
        c: pose.transform_point(&Vec3::new(0.0, half, tip)),
        d: pose.transform_point(&Vec3::new(0.0, -half, tip)),
    };
    let probe = LineProbe { sdf, samples: search.line_samples as usize };
    let Some(s1) = first_touching_line(&probe, &lines, 0.0, 1.0, search)? else {
        return Err(ContactError::NoContact);
    };
    let Some(s2) = first_touching_line(&probe, &lines, 1.0, 0.0, search)? else {
        return Err(ContactError::NoContact);
    };
    let s_mid = 0.5 * (s1 + s2);
    let (e, f) = lines.at(s_mid);
    let bisections = search.bisection_iterations;
    let p1 = probe.first_crossing(&e, &f, bisections)?.ok_or(ContactError::MiddleLineMisses)?;
    let p2 = probe.first_crossing(&f, &e, bisections)?.ok_or(ContactError::MiddleLineMisses)?;
    Ok(GraspPoints { p1, p2, depth: base + (tip - base) * s_mid, approach: pose.approach() })
}

/// Samples along the chord of [`grasp_across`] before bisection.
pub const CHORD_SAMPLES: u32 = 64;

/// Bisection iterations of [`grasp_across`]'s crossings.
const CHORD_BISECTIONS: u32 = 30;

/// A grasp across the object along a chord: `p1` and `p2` are the outermost surface crossings
/// of the line `center + s axis`, `s` in `[-reach, reach]` (the first inward sign change from
/// each end, at [`CHORD_SAMPLES`] samples, then bisected), with approach `approach` and depth
/// `depth`. A quick way to put grasps on any field (benchmarks, tests, perturbed labels); the
/// paper's way from a gripper pose is [`grasp_points_from_pose`].
///
/// Errors: [`ContactError::InvalidPose`] for a zero or non-finite axis, non-finite numbers or
/// a chord end inside the object; [`ContactError::NoContact`] when the chord misses it;
/// [`ContactError::NonFiniteField`] when the field returns NaN.
pub fn grasp_across<S: Sdf + ?Sized>(
    sdf: &S,
    center: &Vec3,
    axis: &Vec3,
    approach: &Vec3,
    depth: f32,
    reach: f32,
) -> Result<GraspPoints, ContactError> {
    let len = axis.norm();
    let valid = len > 0.0
        && len.is_finite()
        && finite_vec(center)
        && finite_vec(approach)
        && depth.is_finite()
        && reach.is_finite()
        && reach > 0.0;
    if !valid {
        return Err(ContactError::InvalidPose);
    }
    let dir = axis / len;
    let at = |s: f32| center + dir * s;
    // Crossing from the end at `from` towards `to`: the last outside and first inside
    // parameters, bisected.
    let crossing = |from: f32, to: f32| -> Result<Vec3, ContactError> {
        let mut outside = from;
        let d0 = sdf.distance(&at(from));
        if d0.is_nan() {
            return Err(ContactError::NonFiniteField);
        }
        if d0 < 0.0 {
            return Err(ContactError::InvalidPose);
        }
        let step = (to - from) / CHORD_SAMPLES as f32;
        for i in 1..=CHORD_SAMPLES {
            let s = from + step * i as f32;
            let d = sdf.distance(&at(s));
            if d.is_nan() {
                return Err(ContactError::NonFiniteField);
            }
            if d < 0.0 {
                let mut inside = s;
                for _ in 0..CHORD_BISECTIONS {
                    let mid = 0.5 * (outside + inside);
                    let dm = sdf.distance(&at(mid));
                    if dm.is_nan() {
                        return Err(ContactError::NonFiniteField);
                    }
                    if dm < 0.0 {
                        inside = mid;
                    } else {
                        outside = mid;
                    }
                }
                return Ok(at(0.5 * (outside + inside)));
            }
            outside = s;
        }
        Err(ContactError::NoContact)
    };
    let p1 = crossing(-reach, reach)?;
    let p2 = crossing(reach, -reach)?;
    Ok(GraspPoints { p1, p2, depth, approach: *approach })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sdf::Sphere;
    use crate::shapes::{Cuboid, Cylinder};

    #[test]
    fn transform_point_gives_nalgebras_bits() {
        // Random rotations (by Algorithm 2 from random grasps), translations and points: the
        // vector form must be `R * q + t` to the bit, the refinement's digests rely on it.
        let mut rng = crate::gripper_points::SplitMix64::new(17);
        let mut u = || 2.0 * rng.next_f32() - 1.0;
        for _ in 0..2_000 {
            let g = GraspPoints {
                p1: Vec3::new(u(), u(), u()),
                p2: Vec3::new(u(), u(), u()),
                depth: 0.05 + 0.05 * u(),
                approach: Vec3::new(u(), u(), u()),
            };
            let Ok(pose) = g.to_pose() else { continue };
            let q = Vec3::new(u() * 0.1, u() * 0.1, u() * 0.2);
            let want = pose.rotation * q + pose.translation;
            let got = pose.transform_point(&q);
            for k in 0..3 {
                assert_eq!(got[k].to_bits(), want[k].to_bits(), "{got:?} vs {want:?}");
            }
        }
    }

    /// The bound on the g -> (R, t) -> g round trip (m).
    const ROUND_TRIP_TOLERANCE: f32 = 1e-5;
    const AXIS_TOLERANCE: f32 = 1e-5;

    fn franka() -> GripperGeometry {
        GripperGeometry::FRANKA
    }

    fn mid_depth(g: &GripperGeometry) -> f32 {
        0.5 * (g.finger_base_z + g.finger_tip_z)
    }

    fn assert_close(a: &Vec3, b: &Vec3, tol: f32, what: &str) {
        assert!((a - b).norm() <= tol, "{what}: {a:?} vs {b:?} ({} m)", (a - b).norm());
    }

    fn round_trip<S: Sdf>(sdf: &S, g: &GraspPoints) -> (GraspPoints, f32) {
        let pose = g.to_pose().expect("algorithm 2");
        let back = grasp_points_from_pose(sdf, &franka(), &pose, &ContactSearch::default())
            .expect("algorithm 1");
        let err =
            (back.p1 - g.p1).norm().max((back.p2 - g.p2).norm()).max((back.depth - g.depth).abs());
        (back, err)
    }

    #[test]
    fn algorithm2_matches_the_published_formulas() {
        let g = GraspPoints {
            p1: Vec3::new(0.0, -0.03, 0.0),
            p2: Vec3::new(0.0, 0.03, 0.0),
            depth: 0.1,
            approach: Vec3::new(0.0, 0.0, -2.0),
        };
        let pose = g.to_pose().unwrap();
        assert_close(&pose.closing_axis(), &Vec3::y(), AXIS_TOLERANCE, "y");
        assert_close(&pose.x_axis(), &Vec3::new(-1.0, 0.0, 0.0), AXIS_TOLERANCE, "x = y x v");
        assert_close(&pose.approach(), &Vec3::new(0.0, 0.0, -1.0), AXIS_TOLERANCE, "z");
        assert_close(&pose.translation, &Vec3::new(0.0, 0.0, 0.1), AXIS_TOLERANCE, "t");
        assert!((pose.width - 0.06).abs() < AXIS_TOLERANCE);
        assert!(pose.is_rigid(AXIS_TOLERANCE));
    }

    #[test]
    fn from_pose_inverts_algorithm2_at_any_depth() {
        // A grasp with a tilted approach (Algorithm 2 orthogonalises it).
        let g = GraspPoints {
            p1: Vec3::new(0.01, -0.03, 0.02),
            p2: Vec3::new(-0.01, 0.035, 0.0),
            depth: 0.09,
            approach: Vec3::new(0.3, 0.1, -1.0),
        };
        let pose = g.to_pose().unwrap();
        // At the grasp's own depth the points come back (the approach orthogonalised).
        let back = GraspPoints::from_pose(&pose, g.depth);
        assert_close(&back.p1, &g.p1, ROUND_TRIP_TOLERANCE, "p1");
        assert_close(&back.p2, &g.p2, ROUND_TRIP_TOLERANCE, "p2");
        assert_close(&back.approach, &pose.approach(), AXIS_TOLERANCE, "approach = z");
        // At any depth the pose is the same.
        for depth in [0.0, 0.05, 0.12] {
            let q = GraspPoints::from_pose(&pose, depth).to_pose().unwrap();
            assert!((q.rotation - pose.rotation).norm() < AXIS_TOLERANCE, "R at {depth}");
            assert_close(&q.translation, &pose.translation, ROUND_TRIP_TOLERANCE, "t");
            assert!((q.width - pose.width).abs() < ROUND_TRIP_TOLERANCE);
        }
    }

    #[test]
    fn algorithm2_rejects_degenerate_grasps() {
        let ok = GraspPoints {
            p1: Vec3::new(0.0, -0.03, 0.0),
            p2: Vec3::new(0.0, 0.03, 0.0),
            depth: 0.1,
            approach: Vec3::z(),
        };
        let mut g = ok;
        g.p2 = g.p1;
        assert_eq!(g.to_pose(), Err(GraspError::CoincidentPoints));
        let mut g = ok;
        g.approach = Vec3::new(0.0, 1.0, 0.0);
        assert_eq!(g.to_pose(), Err(GraspError::ApproachParallelToClosing));
        let mut g = ok;
        g.approach = Vec3::zeros();
        assert_eq!(g.to_pose(), Err(GraspError::ApproachParallelToClosing));
        let mut g = ok;
        g.depth = f32::NAN;
        assert_eq!(g.to_pose(), Err(GraspError::NonFinite));
        let mut g = ok;
        g.p1.x = f32::INFINITY;
        assert_eq!(g.to_pose(), Err(GraspError::NonFinite));
    }

    #[test]
    fn round_trip_on_a_sphere() {
        let gripper = franka();
        let r = 0.02;
        let sphere = Sphere { center: Vec3::new(0.01, 0.02, 0.03), radius: r };
        // Several closing directions and approaches, each with the contacts at opposite poles.
        let dirs = [
            (Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, -1.0)),
            (Vec3::new(0.0, 1.0, 1.0), Vec3::new(1.0, 0.0, 0.0)),
            (Vec3::new(0.3, -0.5, 0.8), Vec3::new(0.0, 0.8, 0.5)),
        ];
        for (axis, approach) in dirs {
            let y = axis.normalize();
            let v = (approach - y * approach.dot(&y)).normalize();
            let g = GraspPoints {
                p1: sphere.center - y * r,
                p2: sphere.center + y * r,
                depth: mid_depth(&gripper) - 0.002,
                approach: v,
            };
            let (back, err) = round_trip(&sphere, &g);
            assert!(err < ROUND_TRIP_TOLERANCE, "round trip error {err} m: {back:?}");
            assert_close(&back.approach, &v, AXIS_TOLERANCE, "approach");
        }
    }

    #[test]
    fn algorithm1_recovers_box_contacts() {
        let gripper = franka();
        // A box wider (x) than the pad and taller than the finger band: the whole finger
        // touches, so the middle line is the middle of the finger.
        let b =
            Cuboid { center: Vec3::new(0.0, 0.0, 0.0), half_extents: Vec3::new(0.05, 0.025, 0.1) };
        let d = mid_depth(&gripper);
        // Gripper approaching along -x of the object from +x, closing along object y.
        let pose = GraspPose {
            rotation: Mat3::from_columns(&[Vec3::z(), Vec3::y(), -Vec3::x()]),
            translation: Vec3::new(0.05 + d - 0.03, 0.0, 0.0),
            width: 0.05,
        };
        let g = grasp_points_from_pose(&b, &gripper, &pose, &ContactSearch::default()).unwrap();
        // The whole finger band (object x in [-0.003, 0.043]) lies along the box's y faces, so
        // the middle line sits at gripper z = d, i.e. object x = 0.02.
        assert_close(&g.p1, &Vec3::new(0.02, -0.025, 0.0), ROUND_TRIP_TOLERANCE, "p1");
        assert_close(&g.p2, &Vec3::new(0.02, 0.025, 0.0), ROUND_TRIP_TOLERANCE, "p2");
        assert!((g.depth - d).abs() < ROUND_TRIP_TOLERANCE);
        // Back through Algorithm 2: the same pose.
        let back = g.to_pose().unwrap();
        assert!((back.rotation - pose.rotation).abs().max() < AXIS_TOLERANCE);
        assert_close(&back.translation, &pose.translation, ROUND_TRIP_TOLERANCE, "t");
        // And the g -> R, t -> g round trip.
        let (_, err) = round_trip(&b, &g);
        assert!(err < ROUND_TRIP_TOLERANCE, "box round trip error {err} m");
    }

    #[test]
    fn algorithm1_recovers_cylinder_contacts() {
        let gripper = franka();
        let d = mid_depth(&gripper);
        // A cylinder lying across the fingers (axis along the gripper's x): the closing line
        // profile is a circle, so the contact band is centred on the axis.
        let r = 0.015;
        let lying = Cylinder {
            center: Vec3::new(0.0, 0.0, 0.0),
            axis: Vec3::x(),
            radius: r,
            half_height: 0.1,
        };
        let axis_depth = d + 0.007;
        let pose = GraspPose {
            rotation: Mat3::identity(),
            translation: Vec3::new(0.0, 0.004, -axis_depth),
            width: 2.0 * r,
        };
        let g = grasp_points_from_pose(&lying, &gripper, &pose, &ContactSearch::default()).unwrap();
        assert_close(&g.p1, &Vec3::new(0.0, -r, 0.0), ROUND_TRIP_TOLERANCE, "p1 lying");
        assert_close(&g.p2, &Vec3::new(0.0, r, 0.0), ROUND_TRIP_TOLERANCE, "p2 lying");
        assert!((g.depth - axis_depth).abs() < ROUND_TRIP_TOLERANCE);
        let (_, err) = round_trip(&lying, &g);
        assert!(err < ROUND_TRIP_TOLERANCE, "lying cylinder round trip error {err} m");

        // A cylinder standing along the approach axis: the whole finger touches.
        let standing = Cylinder {
            center: Vec3::new(0.0, 0.0, 0.0),
            axis: Vec3::z(),
            radius: 0.03,
            half_height: 0.1,
        };
        let pose = GraspPose {
            rotation: Mat3::identity(),
            translation: Vec3::new(0.0, 0.0, -0.08),
            width: 0.06,
        };
        let g =
            grasp_points_from_pose(&standing, &gripper, &pose, &ContactSearch::default()).unwrap();
        let z = d - 0.08;
        assert_close(&g.p1, &Vec3::new(0.0, -0.03, z), ROUND_TRIP_TOLERANCE, "p1 standing");
        assert_close(&g.p2, &Vec3::new(0.0, 0.03, z), ROUND_TRIP_TOLERANCE, "p2 standing");
        let (_, err) = round_trip(&standing, &g);
        assert!(err < ROUND_TRIP_TOLERANCE, "standing cylinder round trip error {err} m");
    }

    #[test]
    fn algorithm1_reports_no_contact_and_bad_input() {
        let gripper = franka();
        let far = Sphere { center: Vec3::new(1.0, 0.0, 0.0), radius: 0.02 };
        let pose = GraspPose { rotation: Mat3::identity(), translation: Vec3::zeros(), width: 0.0 };
        let search = ContactSearch::default();
        assert_eq!(
            grasp_points_from_pose(&far, &gripper, &pose, &search),
            Err(ContactError::NoContact)
        );
        let mut bad = pose;
        bad.rotation[(0, 0)] = f32::NAN;
        assert_eq!(
            grasp_points_from_pose(&far, &gripper, &bad, &search),
            Err(ContactError::InvalidPose)
        );
        let mut bad = pose;
        bad.rotation *= 2.0;
        assert_eq!(
            grasp_points_from_pose(&far, &gripper, &bad, &search),
            Err(ContactError::InvalidPose)
        );
        let zero = ContactSearch { sweep_steps: 0, ..search };
        assert_eq!(
            grasp_points_from_pose(&far, &gripper, &pose, &zero),
            Err(ContactError::InvalidSearch)
        );
    }

    /// The paper's quantisation: without bisection the band edges fall on the 1/100 grid.
    #[test]
    fn algorithm1_without_bisection_is_quantised_to_a_sweep_step() {
        let gripper = franka();
        let step = gripper.finger_length() / 100.0;
        let sphere = Sphere { center: Vec3::new(0.0, 0.0, 0.0), radius: 0.01 };
        let pose = GraspPose {
            rotation: Mat3::identity(),
            translation: Vec3::new(0.0, 0.0, -(mid_depth(&gripper) + 0.0033)),
            width: 0.02,
        };
        let search = ContactSearch { bisection_iterations: 0, ..ContactSearch::default() };
        let g = grasp_points_from_pose(&sphere, &gripper, &pose, &search).unwrap();
        let depth_error = (g.depth - (mid_depth(&gripper) + 0.0033)).abs();
        assert!(depth_error <= step, "depth error {depth_error} beyond one step {step}");
    }

    #[test]
    fn grasp_across_finds_the_outer_crossings() {
        use crate::sdf::Sphere;
        let sphere = Sphere { center: Vec3::new(0.01, 0.0, 0.0), radius: 0.03 };
        let g = grasp_across(&sphere, &Vec3::zeros(), &Vec3::y(), &-Vec3::x(), 0.1, 0.1).unwrap();
        let half = libm::sqrtf(0.03 * 0.03 - 0.01 * 0.01);
        assert_close(&g.p1, &Vec3::new(0.0, -half, 0.0), 1e-6, "p1");
        assert_close(&g.p2, &Vec3::new(0.0, half, 0.0), 1e-6, "p2");
        assert_eq!(g.depth, 0.1);
        let miss =
            grasp_across(&sphere, &Vec3::new(0.0, 0.0, 0.05), &Vec3::y(), &Vec3::x(), 0.1, 0.1);
        assert_eq!(miss, Err(ContactError::NoContact));
        let inside = grasp_across(&sphere, &Vec3::zeros(), &Vec3::y(), &Vec3::x(), 0.1, 0.01);
        assert_eq!(inside, Err(ContactError::InvalidPose));
        let zero = grasp_across(&sphere, &Vec3::zeros(), &Vec3::zeros(), &Vec3::x(), 0.1, 0.1);
        assert_eq!(zero, Err(ContactError::InvalidPose));
        let nan = grasp_across(&sphere, &Vec3::zeros(), &Vec3::y(), &Vec3::x(), f32::NAN, 0.1);
        assert_eq!(nan, Err(ContactError::InvalidPose));
    }
}
