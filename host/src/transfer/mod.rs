//! Grasp transfer (the paper's Sec. 3.2) and the direct-mapping baseline of its ablation.
//!
//! **Transfer:** source grasp points (object frame of the labelled instance, metres) are moved
//! into shape space (divided by the source's size) and onto the template by the Deform-Net at
//! the source's code, `x + D(z_s, x)`. The target's surface points (vertices of the zero level
//! set of its decoder, shape space) are deformed the same way with `z_t`; each template grasp
//! point takes the nearest deformed target point (a kd-tree, `kiddo`) and the grasp gets that
//! point's *original* position, scaled back to metres by the target's size. When the target's
//! surface normals are known ([`TargetSurface::with_normals`]), a grasp point takes the nearest
//! deformed point whose outward normal faces away from the grasp's other point (the side an
//! antipodal contact is on), among the [`FACING_CANDIDATES`] nearest, else the nearest: across a
//! wall thinner than the deformation's error (a bowl's 4 mm rim), the nearest point is often on
//! the wall's other face, and the pinch then lands inside the wall. The approach depth
//! `d` and vector `v` are kept (metres and unit vector: the gripper does not scale). A grasp
//! whose two points land on one target point, closer than [`TransferOptions::min_width`], or
//! whose approach is parallel to its closing line (Algorithm 2 fails) is dropped.
//!
//! **Direct mapping** (the ablation's baseline): the source points scaled by
//! `size_target / size_source`, `d` and `v` kept.
//!
//! The template maps are a trait ([`TemplateMap`]) so that the same matching runs on the
//! Deform-Net ([`crate::nn::decoder::Decoder`]) and on known analytic correspondences (tests).

pub mod pipeline;

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use transgrasp_onboard::Vec3;
use transgrasp_onboard::grasp::GraspPoints;

use crate::nn::decoder::Decoder;

/// A map from an instance's shape space into the category template.
pub trait TemplateMap {
    /// `x -> x + D(z, x)` for every point (shape space in, template space out).
    fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]>;
}

impl TemplateMap for Decoder {
    fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        Decoder::to_template(self, points)
    }
}

/// Errors of the transfer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TransferError {
    /// The target surface has no point (its reconstruction is empty).
    #[error(
        "the target's reconstructed surface has no point: the latent code gives no surface \
         (check the partial cloud and the pose)"
    )]
    EmptySurface,
    /// A size is not positive and finite.
    #[error("object size {0} is not positive and finite")]
    BadSize(f32),
    /// The kd-tree could not be built.
    #[error("kd-tree construction failed: {0}")]
    KdTree(String),
}

/// Options of the transfer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransferOptions {
    /// Grasps narrower than this after transfer are dropped (metres).
    pub min_width: f32,
    /// Grasps wider than this after transfer are dropped (metres): the hand's stroke, which
    /// [`pipeline::CategoryAssets`] sets from its gripper (a grasp the fingers cannot open
    /// round is not one to try); infinite by default.
    pub max_width: f32,
    /// Make every transferred pair antipodal on the continuous reconstruction
    /// ([`snap_antipodal`], applied by the pipeline, which holds the decoder). Off by default:
    /// measured, it raises the raw transfer on bowls (2.5 -> 29.5%) but lowers what the
    /// refinement makes of it (70.8 -> 57.1%), and lowers bottles and mugs slightly.
    pub antipodal_snap: bool,
    /// Move the gripper back along its approach until the palm clears the reconstruction by
    /// this much (metres; [`clear_palm`], applied by the pipeline). `None`: the source's depth.
    pub palm_clearance: Option<f32>,
    /// Keep the template's closing direction: the transferred pair is re-centred on the
    /// midpoint of its two matched points, along the template pair's direction, at their
    /// distance. The matched points are vertices of the extracted surface, matched
    /// independently, millimetres apart along a thin wall, which tilts the closing line: 86% of
    /// the bowls' raw transferred rim pinches started with a finger in the wall. On by default
    /// since 2026-12-22 (with the refinement's palm back-off triggered at 5 mm): `transgrasp
    /// eval --category all --objects 10 --seed 0 [--closing-direction matched]`, Table 1, KG-2,
    /// transfer / transfer + refine: mugs 85.5 / 88.6 -> 87.6 / 88.3, bottles 94.9 / 95.2 ->
    /// 95.5 / 95.6, bowls 10.2 / 74.2 -> 60.3 / 73.1 (means 63.5 / 86.0 -> 81.1 / 85.7: the
    /// transfer above direct mapping's 77.1, the paper's order); Table 2 over the 210 views of
    /// seeds 0-3, 202 -> 204 held; the real bowls' transfer + refine 64.8 -> 57.2
    /// (docs/MEASUREMENTS.md issue 6).
    pub keep_closing_direction: bool,
}

impl Default for TransferOptions {
    /// 2 mm: two contacts closer than that are one point of the surface; no snap; the palm
    /// kept 5 mm clear of the reconstruction; the template's closing direction kept; no widest
    /// grasp (the pipeline sets the stroke).
    fn default() -> Self {
        Self {
            min_width: 0.002,
            max_width: f32::INFINITY,
            antipodal_snap: false,
            palm_clearance: Some(0.005),
            keep_closing_direction: true,
        }
    }
}

/// Source grasps on the template (shape space of the template), with their `d` and `v`.
#[derive(Debug, Clone, PartialEq)]
pub struct TemplateGrasps {
    /// Template-space `p1` of every source grasp.
    pub p1: Vec<[f32; 3]>,
    /// Template-space `p2`.
    pub p2: Vec<[f32; 3]>,
    /// Approach depth of every source grasp (metres, kept).
    pub depth: Vec<f32>,
    /// Approach vector of every source grasp (kept).
    pub approach: Vec<Vec3>,
}

impl TemplateGrasps {
    /// Number of grasps.
    pub fn len(&self) -> usize {
        self.p1.len()
    }

    /// True when there is none.
    pub fn is_empty(&self) -> bool {
        self.p1.is_empty()
    }
}

fn arr(v: &Vec3) -> [f32; 3] {
    [v.x, v.y, v.z]
}

/// Moves the source grasps (object frame, metres, object of size `source_size`) onto the
/// template through `source_map` (the Deform-Net at the source's code).
pub fn source_to_template(
    source_map: &dyn TemplateMap,
    grasps: &[GraspPoints],
    source_size: f32,
) -> Result<TemplateGrasps, TransferError> {
    if !(source_size.is_finite() && source_size > 0.0) {
        return Err(TransferError::BadSize(source_size));
    }
    let inv = 1.0 / source_size;
    let mut pts = Vec::with_capacity(2 * grasps.len());
    for g in grasps {
        pts.push(arr(&(g.p1 * inv)));
        pts.push(arr(&(g.p2 * inv)));
    }
    let t = source_map.to_template(&pts);
    Ok(TemplateGrasps {
        p1: t.iter().step_by(2).copied().collect(),
        p2: t.iter().skip(1).step_by(2).copied().collect(),
        depth: grasps.iter().map(|g| g.depth).collect(),
        approach: grasps.iter().map(|g| g.approach).collect(),
    })
}

/// How many nearest deformed target points [`TargetSurface::nearest_facing`] looks through for
/// one on the grasp point's side.
pub const FACING_CANDIDATES: usize = 32;

/// The target's surface points (shape space), their template images and a kd-tree over them.
pub struct TargetSurface {
    points: Vec<[f32; 3]>,
    /// Outward unit normals of `points`, when known.
    normals: Option<Vec<[f32; 3]>>,
    tree: ImmutableKdTree<f32, 3>,
}

impl std::fmt::Debug for TargetSurface {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TargetSurface").field("points", &self.points.len()).finish()
    }
}

impl TargetSurface {
    /// The surface `points` (shape space) of a target whose template map is `target_map`.
    pub fn new(target_map: &dyn TemplateMap, points: Vec<[f32; 3]>) -> Result<Self, TransferError> {
        if points.is_empty() {
            return Err(TransferError::EmptySurface);
        }
        let deformed = target_map.to_template(&points);
        let tree = ImmutableKdTree::<f32, 3>::new_from_slice(&deformed)
            .map_err(|e| TransferError::KdTree(format!("{e:?}")))?;
        Ok(Self { points, normals: None, tree })
    }

    /// [`TargetSurface::new`] with the outward unit `normals` of the points (one each; a
    /// mismatched count is ignored, as if none were given), which the matching uses to keep a
    /// contact on its side of a thin wall.
    pub fn with_normals(
        target_map: &dyn TemplateMap,
        points: Vec<[f32; 3]>,
        normals: Vec<[f32; 3]>,
    ) -> Result<Self, TransferError> {
        let mut surface = Self::new(target_map, points)?;
        if normals.len() == surface.points.len() {
            surface.normals = Some(normals);
        }
        Ok(surface)
    }

    /// Number of surface points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false (construction refuses an empty surface).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Index of the surface point whose template image is nearest to `q`.
    pub fn nearest(&self, q: &[f32; 3]) -> usize {
        let r = self.tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        r.item as usize
    }

    /// Index of the surface point nearest to `q` (template space) among the
    /// [`FACING_CANDIDATES`] nearest whose normal has a positive component along `facing`;
    /// the nearest when no normals are known or none of them faces that way.
    pub fn nearest_facing(&self, q: &[f32; 3], facing: [f32; 3]) -> usize {
        let Some(normals) = &self.normals else { return self.nearest(q) };
        let k = NonZeroUsize::new(FACING_CANDIDATES).unwrap_or(NonZeroUsize::MIN);
        let found = self.tree.query(q).nearest_n::<SquaredEuclidean<f32>>(k).execute();
        let faces = |i: usize| {
            normals
                .get(i)
                .is_some_and(|n| n[0] * facing[0] + n[1] * facing[1] + n[2] * facing[2] > 0.0)
        };
        found
            .iter()
            .map(|r| r.item as usize)
            .find(|&i| faces(i))
            .unwrap_or_else(|| found.first().map_or_else(|| self.nearest(q), |r| r.item as usize))
    }

    /// Surface point `i` (shape space).
    pub fn point(&self, i: usize) -> [f32; 3] {
        self.points[i]
    }
}

/// Why a grasp was dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DropCounts {
    /// Both points matched the same target point.
    pub same_point: usize,
    /// Narrower than [`TransferOptions::min_width`].
    pub too_narrow: usize,
    /// Wider than [`TransferOptions::max_width`].
    #[serde(default)]
    pub too_wide: usize,
    /// Algorithm 2 failed (approach along the closing line, non-finite numbers).
    pub degenerate: usize,
}

impl DropCounts {
    /// All dropped grasps.
    pub fn total(&self) -> usize {
        self.same_point + self.too_narrow + self.too_wide + self.degenerate
    }
}

/// Transferred (or directly mapped) grasps on the target, object frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Transferred {
    /// The kept grasps.
    pub grasps: Vec<GraspPoints>,
    /// For each kept grasp, the index of its source grasp.
    pub source_index: Vec<usize>,
    /// Why the others were dropped.
    pub dropped: DropCounts,
}

fn keep_or_drop(g: GraspPoints, i: usize, opts: &TransferOptions, out: &mut Transferred) {
    if g.width().is_nan() || g.width() < opts.min_width {
        out.dropped.too_narrow += 1;
    } else if g.width() > opts.max_width {
        out.dropped.too_wide += 1;
    } else if g.to_pose().is_err() {
        out.dropped.degenerate += 1;
    } else {
        out.grasps.push(g);
        out.source_index.push(i);
    }
}

/// Transfers the template grasps onto `target` (an object of size `target_size`, metres).
pub fn transfer(
    template: &TemplateGrasps,
    target: &TargetSurface,
    target_size: f32,
    opts: &TransferOptions,
) -> Result<Transferred, TransferError> {
    if !(target_size.is_finite() && target_size > 0.0) {
        return Err(TransferError::BadSize(target_size));
    }
    let mut out = Transferred {
        grasps: Vec::new(),
        source_index: Vec::new(),
        dropped: DropCounts::default(),
    };
    for i in 0..template.len() {
        // An antipodal contact's outward normal points away from the other contact.
        let (t1, t2) = (template.p1[i], template.p2[i]);
        let away = [t1[0] - t2[0], t1[1] - t2[1], t1[2] - t2[2]];
        let a = target.nearest_facing(&t1, away);
        let b = target.nearest_facing(&t2, away.map(|c| -c));
        if a == b {
            out.dropped.same_point += 1;
            continue;
        }
        let pa = target.point(a);
        let pb = target.point(b);
        let (mut p1, mut p2) = (
            Vec3::new(pa[0], pa[1], pa[2]) * target_size,
            Vec3::new(pb[0], pb[1], pb[2]) * target_size,
        );
        let along = Vec3::new(t2[0] - t1[0], t2[1] - t1[1], t2[2] - t1[2]);
        if opts.keep_closing_direction && along.norm() > 0.0 {
            let (mid, half) = ((p1 + p2) * 0.5, (p2 - p1).norm() * 0.5);
            let u = along.normalize();
            (p1, p2) = (mid - u * half, mid + u * half);
        }
        let g = GraspPoints { p1, p2, depth: template.depth[i], approach: template.approach[i] };
        keep_or_drop(g, i, opts, &mut out);
    }
    Ok(out)
}

/// Samples along each closing line searched by [`snap_antipodal`].
pub const SNAP_LINE_SAMPLES: usize = 64;
/// Newton projections of a contact onto the zero level set in [`snap_antipodal`].
const SNAP_PROJECTIONS: usize = 3;
/// Bisection iterations locating a surface crossing in [`snap_antipodal`].
const SNAP_BISECTIONS: usize = 10;

/// Makes a transferred pair of contacts antipodal on the continuous target surface `sdf`
/// (shape space): for each contact in turn, project it onto the zero level set, cast the line
/// along its inward normal through the material, and take the exit (inside to outside) nearest
/// to the other transferred contact, within 1.5 times the pair's width; the pair whose new
/// contact lands nearer its transferred counterpart is returned, in the order `(p1, p2)`.
/// `None` when neither line leaves the material within reach (the pair is then kept as it was).
///
/// Why: the transferred contacts are vertices of a surface extracted on a coarse grid
/// (40^3 cells, 4-5 mm on a bowl), matched independently; across a bowl's 4 mm rim the two
/// land a few millimetres apart along the wall, and a closing line tilted that much drives the
/// 88 mm fingers into the wall (measured: 95% of raw transferred bowl pinches started in the
/// object, 65% after the snap). The line along the surface normal crosses the wall squarely,
/// but it also narrows the pinch to the reconstructed wall, so the fingers open less around the
/// true one: after refinement the unsnapped pinches hold more often (docs/MEASUREMENTS.md,
/// issue 6), and the pipeline leaves the snap off by default
/// ([`TransferOptions::antipodal_snap`]).
pub fn snap_antipodal<S: transgrasp_onboard::Sdf + ?Sized>(
    sdf: &S,
    p1: Vec3,
    p2: Vec3,
) -> Option<(Vec3, Vec3)> {
    let width = (p2 - p1).norm();
    if !(width.is_finite() && width > 0.0) {
        return None;
    }
    let reach = 1.5 * width;
    let from = |a: Vec3, other: Vec3| -> Option<(Vec3, Vec3, f32)> {
        let a = project_to_surface(sdf, a)?;
        let (_, g) = sdf.distance_gradient(&a);
        let inward = -g.try_normalize(1e-12)?;
        let line: Vec<Vec3> = (1..=SNAP_LINE_SAMPLES)
            .map(|k| a + inward * (reach * k as f32 / SNAP_LINE_SAMPLES as f32))
            .collect();
        let mut d = vec![0.0f32; line.len()];
        sdf.distance_batch(&line, &mut d);
        // Exits: inside (< 0) at one sample, outside (>= 0) at the next. The start counts as
        // inside (the line enters the material at `a`).
        let mut best: Option<(Vec3, f32)> = None;
        let mut prev = (a, -1.0f32);
        for (q, &dq) in line.iter().zip(&d) {
            if prev.1 < 0.0 && dq >= 0.0 {
                let exit = bisect(sdf, prev.0, *q);
                let miss = (exit - other).norm();
                if best.is_none_or(|(_, m)| miss < m) {
                    best = Some((exit, miss));
                }
            }
            prev = (*q, dq);
        }
        best.map(|(exit, miss)| (a, exit, miss))
    };
    match (from(p1, p2), from(p2, p1)) {
        (Some((a, e, m1)), Some((b, f, m2))) => Some(if m1 <= m2 { (a, e) } else { (f, b) }),
        (Some((a, e, _)), None) => Some((a, e)),
        (None, Some((b, f, _))) => Some((f, b)),
        (None, None) => None,
    }
}

/// `p` moved onto the zero level set by a few Newton steps along the gradient; `None` where
/// the gradient vanishes or a value is not finite.
fn project_to_surface<S: transgrasp_onboard::Sdf + ?Sized>(sdf: &S, p: Vec3) -> Option<Vec3> {
    let mut p = p;
    for _ in 0..SNAP_PROJECTIONS {
        let (d, g) = sdf.distance_gradient(&p);
        let g2 = g.norm_squared();
        if !(d.is_finite() && g2.is_finite() && g2 > 1e-12) {
            return None;
        }
        p -= g * (d / g2);
    }
    Some(p)
}

/// The zero crossing between `inside` (sdf < 0) and `outside` (sdf >= 0), by bisection.
fn bisect<S: transgrasp_onboard::Sdf + ?Sized>(sdf: &S, inside: Vec3, outside: Vec3) -> Vec3 {
    let (mut lo, mut hi) = (inside, outside);
    for _ in 0..SNAP_BISECTIONS {
        let mid = (lo + hi) * 0.5;
        if sdf.distance(&mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (lo + hi) * 0.5
}

/// [`snap_antipodal`] on every grasp (object frame, metres, an object of size `size` whose
/// shape-space field is `sdf`); a grasp whose snap finds no exit, or whose snapped form fails
/// Algorithm 2, is kept as it was.
pub fn snap_grasps<S: transgrasp_onboard::Sdf + ?Sized>(
    grasps: &mut [GraspPoints],
    sdf: &S,
    size: f32,
) {
    for g in grasps.iter_mut() {
        if let Some((a, b)) = snap_antipodal(sdf, g.p1 / size, g.p2 / size) {
            let snapped = GraspPoints { p1: a * size, p2: b * size, ..*g };
            if snapped.width() >= MIN_SNAPPED_WIDTH && snapped.to_pose().is_ok() {
                *g = snapped;
            }
        }
    }
}

/// Moves each grasp's gripper back along its approach (a larger depth `d`, the contacts
/// further out along the fingers) until the palm's face towards the fingers clears the target
/// by `clearance` (metres) on `sdf` (shape space, an object of size `size`), or the contacts
/// reach `transgrasp_onboard::palm::MAX_DEPTH_FRACTION` of the fingers: the onboard
/// [`transgrasp_onboard::palm::clear_palm`]; the refinement runs the same back-off after its
/// last step on palms nearer than `RefineConfig::palm_trigger`. Returns how many
/// grasps moved.
///
/// Why: the depth is kept from the source, so on a target wider or longer than the source
/// beyond the contact line the palm starts inside it (measured on the generated bottles: 24%
/// of the transferred and refined grasps started in collision, all by the palm); the
/// refinement moves a grasp by millimetres, not the centimetres this takes.
pub fn clear_palm<S: transgrasp_onboard::Sdf + ?Sized>(
    grasps: &mut [GraspPoints],
    sdf: &S,
    field: Option<&crate::nn::eval::SparseField>,
    size: f32,
    gripper: &transgrasp_protocol::gripper::GripperGeometry,
    clearance: f32,
) -> usize {
    let metric = transgrasp_onboard::shapes::Scaled { inner: sdf, scale: size };
    let face = transgrasp_onboard::palm::palm_face(gripper);
    let mut moved = 0;
    for g in grasps.iter_mut() {
        // A palm whose face the field's bounds (shape units) put `clearance` clear is left as
        // it is without a query: its first measurement would find it clear.
        if let (Some(field), Ok(pose)) = (field, g.to_pose())
            && face.iter().all(|q| {
                let w = pose.transform_point(q) / size;
                field.bounds(&[w.x, w.y, w.z]).0 * size >= clearance
            })
        {
            continue;
        }
        if transgrasp_onboard::palm::clear_palm(&metric, gripper, g, clearance) {
            moved += 1;
        }
    }
    moved
}

/// Narrowest snapped pair kept (metres): below it the snap found the entry again.
const MIN_SNAPPED_WIDTH: f32 = 1e-3;

/// The direct-mapping baseline: source points scaled by `target_size / source_size`, `d` and
/// `v` kept.
pub fn direct_mapping(
    grasps: &[GraspPoints],
    source_size: f32,
    target_size: f32,
    opts: &TransferOptions,
) -> Result<Transferred, TransferError> {
    for s in [source_size, target_size] {
        if !(s.is_finite() && s > 0.0) {
            return Err(TransferError::BadSize(s));
        }
    }
    let k = target_size / source_size;
    let mut out = Transferred {
        grasps: Vec::new(),
        source_index: Vec::new(),
        dropped: DropCounts::default(),
    };
    for (i, g) in grasps.iter().enumerate() {
        let m = GraspPoints { p1: g.p1 * k, p2: g.p2 * k, depth: g.depth, approach: g.approach };
        keep_or_drop(m, i, opts, &mut out);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A template map that scales z (a known correspondence between a shape and its
    /// height-scaled copy).
    struct ScaleZ(f32);

    impl TemplateMap for ScaleZ {
        fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
            points.iter().map(|p| [p[0], p[1], p[2] * self.0]).collect()
        }
    }

    #[test]
    fn degenerate_grasps_are_dropped_and_kept_ones_keep_d_and_v() {
        // Target surface: two points only; a grasp whose points both map to one is dropped.
        let target =
            TargetSurface::new(&ScaleZ(1.0), vec![[0.0, -0.1, 0.0], [0.0, 0.1, 0.0]]).unwrap();
        let t = TemplateGrasps {
            p1: vec![[0.0, -0.09, 0.0], [0.0, 0.09, 0.0]],
            p2: vec![[0.0, 0.09, 0.0], [0.0, 0.08, 0.0]],
            depth: vec![0.09, 0.09],
            approach: vec![Vec3::x(), Vec3::x()],
        };
        let out = transfer(&t, &target, 0.2, &TransferOptions::default()).unwrap();
        assert_eq!(out.grasps.len(), 1);
        assert_eq!(out.dropped.same_point, 1);
        assert_eq!(out.source_index, vec![0]);
        let g = out.grasps[0];
        assert!((g.p1 - Vec3::new(0.0, -0.02, 0.0)).norm() < 1e-6);
        assert!((g.depth - 0.09).abs() < 1e-7 && g.approach == Vec3::x());
        assert!(TargetSurface::new(&ScaleZ(1.0), vec![]).is_err());
    }

    /// A template map that shifts x (a deformation error across a thin wall).
    struct ShiftX(f32);

    impl TemplateMap for ShiftX {
        fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
            points.iter().map(|p| [p[0] + self.0, p[1], p[2]]).collect()
        }
    }

    /// An analytic field for the snap tests: a closure over the point, gradient by central
    /// differences.
    struct Field<F: Fn(Vec3) -> f32>(F);

    impl<F: Fn(Vec3) -> f32> transgrasp_onboard::Sdf for Field<F> {
        fn distance(&self, p: &Vec3) -> f32 {
            (self.0)(*p)
        }
        fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
            let h = 1e-5;
            let g = Vec3::from_fn(|k, _| {
                let mut e = Vec3::zeros();
                e[k] = h;
                ((self.0)(p + e) - (self.0)(p - e)) / (2.0 * h)
            });
            ((self.0)(*p), g)
        }
    }

    #[test]
    fn the_snap_squares_a_pinch_across_a_thin_wall() {
        // A 4 mm wall |x| <= 2 mm; contacts on its faces, 3 mm apart along the wall.
        let wall = Field(|p: Vec3| p.x.abs() - 0.002);
        let (a, b) =
            snap_antipodal(&wall, Vec3::new(-0.002, 0.0, 0.0), Vec3::new(0.002, 0.003, 0.001))
                .expect("snapped");
        assert!((b - a - Vec3::new(0.004, 0.0, 0.0)).norm() < 1e-5, "{a:?} {b:?}");
        assert!(a.x < 0.0 && b.x > 0.0, "the order of p1, p2 is kept");
        // Contacts off the surface are projected onto it first.
        let (a, b) =
            snap_antipodal(&wall, Vec3::new(-0.0025, 0.0, 0.0), Vec3::new(0.0015, 0.0, 0.0))
                .expect("snapped");
        assert!((a.x + 0.002).abs() < 1e-5 && (b.x - 0.002).abs() < 1e-5, "{a:?} {b:?}");
    }

    #[test]
    fn the_snap_keeps_a_grasp_around_a_hollow_body_around_it() {
        // A tube of outer radius 40 mm and 4 mm wall about z: a grasp around the body has two
        // exits on its line (into the cavity, and out of the far wall); the far one is nearer
        // the transferred p2.
        let tube = Field(|p: Vec3| {
            let r = (p.x * p.x + p.y * p.y).sqrt();
            (r - 0.038).abs() - 0.002
        });
        let (a, b) =
            snap_antipodal(&tube, Vec3::new(-0.040, 0.0, 0.0), Vec3::new(0.040, 0.002, 0.0))
                .expect("snapped");
        // Either line serves: both pass through the axis, from outer face to outer face.
        assert!((a + b).norm() < 1e-4, "{a:?} {b:?}");
        assert!((a.norm() - 0.040).abs() < 1e-5 && a.x < -0.039, "{a:?}");
        // No material along either line: nothing to snap to.
        let empty = Field(|_p: Vec3| 1.0);
        assert!(snap_antipodal(&empty, Vec3::zeros(), Vec3::new(0.01, 0.0, 0.0)).is_none());
        assert!(snap_antipodal(&tube, Vec3::zeros(), Vec3::zeros()).is_none());
    }

    #[test]
    fn clear_palm_backs_the_gripper_off_until_the_palm_is_clear() {
        let gripper = transgrasp_protocol::gripper::GripperGeometry::JACO2_2F;
        // An 80 mm cube (shape space = metres: size 1), grasped across y from above.
        let cube = Field(|p: Vec3| p.x.abs().max(p.y.abs()).max(p.z.abs()) - 0.04);
        let approach = Vec3::new(0.0, 0.0, -1.0);
        let grasp = |depth: f32| GraspPoints {
            p1: Vec3::new(0.0, -0.04, 0.0),
            p2: Vec3::new(0.0, 0.04, 0.0),
            depth,
            approach,
        };
        // The palm face 15 mm above the contact line: 25 mm inside the cube.
        let mut grasps = [grasp(gripper.finger_base_z + 0.015), grasp(0.18)];
        let moved = clear_palm(&mut grasps, &cube, None, 1.0, &gripper, 0.005);
        assert_eq!(moved, 1, "the clear grasp stays");
        let needed = gripper.finger_base_z + 0.04 + 0.005;
        assert!((grasps[0].depth - needed).abs() < 1e-4, "{} vs {needed}", grasps[0].depth);
        assert_eq!(grasps[1].depth, 0.18);
        assert_eq!(grasps[0].p1, grasp(0.0).p1, "the contacts stay");
        // A cube too tall to clear: the contacts stop at 85% of the fingers.
        let tall = Field(|p: Vec3| p.x.abs().max(p.y.abs()).max(p.z.abs() - 0.06) - 0.04);
        let mut grasps = [grasp(gripper.finger_base_z + 0.015)];
        clear_palm(&mut grasps, &tall, None, 1.0, &gripper, 0.005);
        let cap = gripper.finger_base_z + 0.85 * gripper.finger_length();
        assert!((grasps[0].depth - cap).abs() < 1e-6, "{}", grasps[0].depth);
        // With the cube's field sampled as the surface extraction samples a decoder (a 0.2 m
        // cube in shape units, size 0.4: the same cube in metres), the same depths.
        let unit = Field(|p: Vec3| p.x.abs().max(p.y.abs()).max(p.z.abs()) - 0.1);
        let grid = crate::mesh::marching::Grid::new([-0.5; 3], [0.5; 3], 40).unwrap();
        let field = crate::nn::eval::sparse_field(
            |pts: &[[f32; 3]]| pts.iter().map(|p| (unit.0)(Vec3::new(p[0], p[1], p[2]))).collect(),
            &grid,
            1.0,
        );
        let depths = [0.015, 0.03, 0.06, 0.1, 0.14, 0.18, 0.25].map(|d| gripper.finger_base_z + d);
        let mut plain = depths.map(grasp);
        let mut bounded = plain;
        let moved = clear_palm(&mut plain, &unit, None, 0.4, &gripper, 0.005);
        assert_eq!(clear_palm(&mut bounded, &unit, Some(&field), 0.4, &gripper, 0.005), moved);
        assert!(moved > 0 && moved < depths.len(), "{moved}");
        assert_eq!(plain.map(|g| g.depth), bounded.map(|g| g.depth));
    }

    /// A 10 mm wall in shape space: its outer face x = +0.005 (normal +x) and its inner face
    /// x = -0.005 (normal -x), 5 x 5 points each 1 cm apart, the inner face's shifted by
    /// `inner_dz` in z.
    fn wall(inner_dz: f32) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for (x, n, dz) in [(0.005, 1.0, 0.0), (-0.005, -1.0, inner_dz)] {
            for j in 0..5 {
                for k in 0..5 {
                    points.push([x, 0.01 * j as f32 - 0.02, 0.01 * k as f32 - 0.02 + dz]);
                    normals.push([n, 0.0, 0.0]);
                }
            }
        }
        (points, normals)
    }

    /// The source's pinch across [`wall`] at its middle, outer contact first.
    fn pinch_across_wall() -> TemplateGrasps {
        TemplateGrasps {
            p1: vec![[0.005, 0.0, 0.0]],
            p2: vec![[-0.005, 0.0, 0.0]],
            depth: vec![0.09],
            approach: vec![Vec3::z()],
        }
    }

    #[test]
    fn normals_keep_a_pinch_on_both_faces_of_a_thin_wall() {
        // A 10 mm wall (shape space): its outer face x = +0.005 (normal +x) and inner face
        // x = -0.005 (normal -x), 5 x 5 points each; the target's map shifts x by 8 mm, more
        // than half the wall, so the outer face's nearest image is an inner-face point.
        let (points, normals) = wall(0.0);
        let t = pinch_across_wall();
        let opts = TransferOptions { min_width: 0.0005, ..TransferOptions::default() };
        let plain = TargetSurface::new(&ShiftX(0.008), points.clone()).unwrap();
        let out = transfer(&t, &plain, 1.0, &opts).unwrap();
        // Without normals both contacts land on the inner face.
        assert_eq!(out.grasps.len(), 0, "{out:?}");
        let facing = TargetSurface::with_normals(&ShiftX(0.008), points, normals).unwrap();
        let out = transfer(&t, &facing, 1.0, &opts).unwrap();
        assert_eq!(out.grasps.len(), 1, "{out:?}");
        let g = out.grasps[0];
        assert!((g.p1 - Vec3::new(0.005, 0.0, 0.0)).norm() < 1e-6, "{g:?}");
        assert!((g.p2 - Vec3::new(-0.005, 0.0, 0.0)).norm() < 1e-6, "{g:?}");
    }

    #[test]
    fn a_pinch_keeps_the_templates_closing_direction_across_staggered_vertices() {
        // A 10 mm wall whose two faces' vertices are staggered by 4 mm in z, as the vertices of
        // an extracted surface are: the matched pair tilts; kept, it closes along x again.
        let (points, normals) = wall(0.004);
        let t = pinch_across_wall();
        let surface = TargetSurface::with_normals(&ShiftX(0.0), points, normals).unwrap();
        let matched =
            TransferOptions { keep_closing_direction: false, ..TransferOptions::default() };
        let g = transfer(&t, &surface, 1.0, &matched).unwrap().grasps[0];
        assert!(((g.p2 - g.p1).z - 0.004).abs() < 1e-6, "the matched pair tilts: {g:?}");
        let g = transfer(&t, &surface, 1.0, &TransferOptions::default()).unwrap().grasps[0];
        let d = g.p2 - g.p1;
        assert!(d.y.abs() < 1e-6 && d.z.abs() < 1e-6 && d.x < 0.0, "along the template: {g:?}");
        assert!((d.norm() - (0.01f32.powi(2) + 0.004f32.powi(2)).sqrt()).abs() < 1e-6, "{g:?}");
        let mid = (g.p1 + g.p2) * 0.5;
        assert!((mid - Vec3::new(0.0, 0.0, 0.002)).norm() < 1e-6, "{g:?}");
    }

    /// A 6 cm chord along y at z = 1 cm, approached along x.
    fn chord_6cm() -> GraspPoints {
        GraspPoints {
            p1: Vec3::new(0.0, -0.03, 0.01),
            p2: Vec3::new(0.0, 0.03, 0.01),
            depth: 0.1,
            approach: Vec3::x(),
        }
    }

    #[test]
    fn direct_mapping_scales_points_only() {
        let g = chord_6cm();
        let out = direct_mapping(&[g], 0.2, 0.1, &TransferOptions::default()).unwrap();
        assert!((out.grasps[0].p2 - Vec3::new(0.0, 0.015, 0.005)).norm() < 1e-7);
        assert!((out.grasps[0].depth - 0.1).abs() < 1e-7);
        assert!(direct_mapping(&[g], 0.0, 0.1, &TransferOptions::default()).is_err());
    }

    #[test]
    fn grasps_wider_than_the_widest_are_dropped_and_counted() {
        let g = chord_6cm();
        // 6 cm at the source's size, 12 cm on a target twice as large: a 10 cm hand drops it.
        let opts = TransferOptions { max_width: 0.10, ..TransferOptions::default() };
        let out = direct_mapping(&[g, g], 0.1, 0.2, &opts).unwrap();
        assert!(out.grasps.is_empty());
        assert_eq!((out.dropped.too_wide, out.dropped.total()), (2, 2));
        let kept = direct_mapping(&[g], 0.1, 0.15, &opts).unwrap();
        assert_eq!((kept.grasps.len(), kept.dropped.total()), (1, 0));
    }
}
