//! Measurements of a trained category model on held-out shapes: reconstruction (Chamfer-L1 and
//! normal consistency, from latent fitting on dense samples and from the encoder on one partial
//! view), correspondence through the template (part-label agreement, height-fraction error),
//! timings (encoder + surface extraction per object, SDF+gradient throughput).
//!
//! Chamfer-L1 (shape-space units): the mean of the two directed mean nearest-neighbour Euclidean
//! distances between 4000 area-weighted points of the reconstruction and 4000 of the ground-truth
//! mesh. Normal consistency: the mean |n_a . n_b| over the same nearest-neighbour pairs, both ways.
//!
//! Correspondence: the first test shape is the source; each other one's first 2000 surface
//! samples are mapped into template space at its fitted code, and each takes the generator's
//! part label (and height fraction) of the nearest of 16 000 source surface points mapped at
//! the source's code ([`CORRESPONDENCE_SOURCE_POINTS`]: with 2000, as until 2026-12-22, the
//! sampling alone capped a bowl's agreement at 0.86). The same over every ordered pair of test
//! shapes is reported too (`part_agreement_all_pairs`), and with the labels' source, the
//! category's typical instance (`transgrasp label`'s default, the shipped labels' source), as
//! the source of every test shape (`part_agreement_labels_source`: the correspondence the
//! transfer uses).

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use transgrasp_onboard::Vec3;

use super::data::{MeshShape, SampledShape};
use super::decoder::Decoder;
use super::fit::{FitConfig, FitTarget, FrozenDecoder};
use super::io::ShapeModel;
use super::train::random_view;
use super::{NnError, Result};
use crate::mesh::TriMesh;
use crate::mesh::marching::{Grid, march_precomputed};
use crate::samples::{ShapeSamples, SurfaceSampler};
use crate::shapes::GeneratedShape;

/// Points per surface in the Chamfer and normal-consistency measures.
pub const CHAMFER_POINTS: usize = 4000;
/// Default surface-extraction resolution (cells along each side of the shape-space box).
pub const SURFACE_RESOLUTION: usize = 64;
/// Lipschitz bound assumed for the decoder's narrow band: the field is trained to be a distance
/// (eikonal) but is not exactly one, so the band is kept twice as wide as for a true distance.
pub const DECODER_LIPSCHITZ: f32 = 2.0;

/// Zero level set of a decoder on the shape-space box [-0.5, 0.5]^3 with `resolution` cells a side.
pub fn extract_surface(decoder: &Decoder, resolution: usize) -> Result<TriMesh> {
    extract_surface_and_field(decoder, resolution).map(|(mesh, _)| mesh)
}

/// [`extract_surface`], keeping the sampled field: its [`SparseField::bounds`] bound the
/// decoder's SDF anywhere from the values the extraction computed anyway.
pub fn extract_surface_and_field(
    decoder: &Decoder,
    resolution: usize,
) -> Result<(TriMesh, SparseField)> {
    let grid = Grid::new([-0.5; 3], [0.5; 3], resolution)
        .map_err(|e| NnError::Data(format!("surface grid: {e}")))?;
    let field = sparse_field(|pts: &[[f32; 3]]| decoder.sdf_many(pts), &grid, DECODER_LIPSCHITZ);
    let mesh = march_values(&field.grid, &field.values)?;
    Ok((mesh, field))
}

/// A field sampled by [`sparse_field`]: every grid vertex's value, which of them were evaluated
/// exactly, and the Lipschitz bound that makes those values bound the field everywhere.
#[derive(Debug, Clone)]
pub struct SparseField {
    /// The grid.
    pub grid: Grid,
    /// Every vertex's value (x fastest): exact where evaluated, interpolated elsewhere.
    pub values: Vec<f32>,
    exact: Vec<bool>,
    lipschitz: f32,
}

impl SparseField {
    /// The enclosed volume and its centroid (shape units): every grid vertex stands for the
    /// cube of one cell about it, filled by `clamp(1/2 - v / cell, 0, 1)` of its value `v` (a
    /// plane through the cube's centre half fills it, a distance of half a cell either way
    /// fills or empties it). Unlike the marching-cubes mesh's volume, it keeps a wall thinner
    /// than a cell, which the grid's vertices may all see from outside: a 4 mm bowl wall on
    /// 5 mm cells counts about 0.6 of its volume where the mesh loses it. `None` if nothing is
    /// inside.
    pub fn solid(&self) -> Option<([f32; 3], f64)> {
        let n = self.grid.cells;
        let dims = [n[0] + 1, n[1] + 1, n[2] + 1];
        let cell = f64::from(self.grid.cell);
        let (mut fill, mut moment) = (0.0f64, [0.0f64; 3]);
        for (idx, &v) in self.values.iter().enumerate() {
            let f = (0.5 - f64::from(v) / cell).clamp(0.0, 1.0);
            if f > 0.0 {
                let ijk = [idx % dims[0], (idx / dims[0]) % dims[1], idx / (dims[0] * dims[1])];
                fill += f;
                for ((m, &i), &o) in moment.iter_mut().zip(&ijk).zip(&self.grid.origin) {
                    *m += f * (f64::from(o) + i as f64 * cell);
                }
            }
        }
        (fill > 0.0).then(|| (moment.map(|m| (m / fill) as f32), fill * cell.powi(3)))
    }

    /// Bounds `(lo, hi)` of the field at `p`: `v - L d` and `v + L d` over the exactly evaluated
    /// corners (value `v`, distance `d` from `p`) of the cell of 1, 2, 4 or 8 grid cells that
    /// holds `p` (the finest with an evaluated corner; `p` clamped into the grid to find it, the
    /// distance measured from `p` itself). With an L-Lipschitz field the value at `p` lies
    /// between them; `(-inf, inf)` for a non-finite `p` or a grid without an evaluated vertex.
    pub fn bounds(&self, p: &[f32; 3]) -> (f32, f32) {
        let n = self.grid.cells;
        let dims = [n[0] + 1, n[1] + 1];
        let (mut lo, mut hi) = (f32::NEG_INFINITY, f32::INFINITY);
        if !p.iter().all(|c| c.is_finite()) {
            return (lo, hi);
        }
        let g = &self.grid;
        let cell = |a: usize| {
            let t = ((p[a] - g.origin[a]) / g.cell).floor();
            (t.max(0.0) as usize).min(n[a].saturating_sub(1))
        };
        let base = [cell(0), cell(1), cell(2)];
        // Levels 1, 2, 4, 8 (the sampling's cell sides, aligned on their multiples).
        for level in 0..=COARSE_FACTOR.trailing_zeros() {
            let f = 1usize << level;
            let mut span = [[0usize; 2]; 3];
            for a in 0..3 {
                let c0 = base[a] >> level << level;
                span[a] = [c0, (c0 + f).min(n[a])];
            }
            for &k in &span[2] {
                for &j in &span[1] {
                    for &i in &span[0] {
                        let id = (k * dims[1] + j) * dims[0] + i;
                        if !self.exact.get(id).copied().unwrap_or(false) {
                            continue;
                        }
                        let v = self.values.get(id).copied().unwrap_or(f32::MAX);
                        if v == f32::MAX {
                            // The decoder gave NaN there: no bound.
                            continue;
                        }
                        let e = [
                            p[0] - (g.origin[0] + i as f32 * g.cell),
                            p[1] - (g.origin[1] + j as f32 * g.cell),
                            p[2] - (g.origin[2] + k as f32 * g.cell),
                        ];
                        let r = self.lipschitz * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
                        lo = lo.max(v - r);
                        hi = hi.min(v + r);
                    }
                }
            }
            if lo > f32::NEG_INFINITY {
                break;
            }
        }
        (lo, hi)
    }
}

/// Coarsest level of [`sparse_values`]: cells of this many grid cells a side.
const COARSE_FACTOR: usize = 8;

/// The field at every vertex of `grid` (x fastest), evaluated coarse to fine: cells of 8, 4, 2
/// and 1 grid cells a side are refined only where a corner is within `lipschitz` times half the
/// cell's diagonal of zero (only there can the surface pass; the bound was the whole diagonal
/// before 2026-12-22, a band twice as wide as needed); elsewhere the value is interpolated
/// trilinearly from the enclosing refined cell, whose corners then all share one sign, so the
/// sign (all marching needs away from the surface) is right. With an L-Lipschitz field the
/// result classifies every vertex as a full evaluation does and is exact near the surface.
pub fn sparse_values<F>(field: F, grid: &Grid, lipschitz: f32) -> Vec<f32>
where
    F: FnMut(&[[f32; 3]]) -> Vec<f32>,
{
    sparse_field(field, grid, lipschitz).values
}

/// [`sparse_values`], with which vertices were evaluated exactly (for [`SparseField::bounds`]).
pub fn sparse_field<F>(mut field: F, grid: &Grid, lipschitz: f32) -> SparseField
where
    F: FnMut(&[[f32; 3]]) -> Vec<f32>,
{
    let n = grid.cells;
    let dims = [n[0] + 1, n[1] + 1, n[2] + 1];
    let id = |i: usize, j: usize, k: usize| (k * dims[1] + j) * dims[0] + i;
    let pos = |i: usize, j: usize, k: usize| {
        [
            grid.origin[0] + i as f32 * grid.cell,
            grid.origin[1] + j as f32 * grid.cell,
            grid.origin[2] + k as f32 * grid.cell,
        ]
    };
    let mut values = vec![f32::NAN; dims[0] * dims[1] * dims[2]];
    // Vertices already asked for: each is evaluated once, in the order first asked (marking
    // them instead of sorting and deduplicating the list was 20% of an estimate's time).
    let mut queued = vec![false; values.len()];
    let mut evaluate = |ids: &[[usize; 3]], values: &mut Vec<f32>| {
        let pts: Vec<[f32; 3]> = ids.iter().map(|&[i, j, k]| pos(i, j, k)).collect();
        let v = field(&pts);
        for (&[i, j, k], x) in ids.iter().zip(v) {
            // A NaN would be evaluated again; keep it as "outside" instead.
            values[id(i, j, k)] = if x.is_nan() { f32::MAX } else { x };
        }
    };
    // Cells of the coarsest level: (lo corner, side in grid cells).
    let mut f = COARSE_FACTOR;
    let mut cells: Vec<[usize; 3]> = Vec::new();
    for k in (0..n[2]).step_by(f) {
        for j in (0..n[1]).step_by(f) {
            for i in (0..n[0]).step_by(f) {
                cells.push([i, j, k]);
            }
        }
    }
    // Refined cells whose vertices get interpolated values: (lo, hi).
    let mut far: Vec<([usize; 3], [usize; 3])> = Vec::new();
    loop {
        let hi = |c: [usize; 3]| [(c[0] + f).min(n[0]), (c[1] + f).min(n[1]), (c[2] + f).min(n[2])];
        // The corners not yet evaluated nor queued, each once.
        let mut ids = Vec::with_capacity(cells.len() * 2);
        for &c in &cells {
            let h = hi(c);
            for corner in 0..8 {
                let q = [
                    if corner & 1 == 0 { c[0] } else { h[0] },
                    if corner & 2 == 0 { c[1] } else { h[1] },
                    if corner & 4 == 0 { c[2] } else { h[2] },
                ];
                let v = id(q[0], q[1], q[2]);
                if values[v].is_nan() && !queued[v] {
                    queued[v] = true;
                    ids.push(q);
                }
            }
        }
        evaluate(&ids, &mut values);
        if f == 1 {
            break;
        }
        let mut next = Vec::new();
        for &c in &cells {
            let h = hi(c);
            let ext = [(h[0] - c[0]) as f32, (h[1] - c[1]) as f32, (h[2] - c[2]) as f32];
            // Every point of the cell is within half its diagonal of a corner, so a cell all of
            // whose corners are farther than `lipschitz` times that from zero holds no surface
            // (and its corners share one sign: two of opposite signs an edge apart would put one
            // within half the edge of zero).
            let half_diag =
                0.5 * grid.cell * (ext[0] * ext[0] + ext[1] * ext[1] + ext[2] * ext[2]).sqrt();
            let near = (0..8).any(|corner| {
                let v = values[id(
                    if corner & 1 == 0 { c[0] } else { h[0] },
                    if corner & 2 == 0 { c[1] } else { h[1] },
                    if corner & 4 == 0 { c[2] } else { h[2] },
                )];
                v.abs() <= lipschitz * half_diag * 1.001 + 1.0e-6
            });
            if near {
                let g = f / 2;
                for dk in [0, g] {
                    for dj in [0, g] {
                        for di in [0, g] {
                            let q = [c[0] + di, c[1] + dj, c[2] + dk];
                            if q[0] < h[0] && q[1] < h[1] && q[2] < h[2] {
                                next.push(q);
                            }
                        }
                    }
                }
            } else {
                far.push((c, h));
            }
        }
        cells = next;
        f /= 2;
    }
    // Interpolate the rest, coarsest cells first (finer cells never overlap a far cell).
    for (lo, hi) in far {
        let corner = |a: usize, b: usize, c: usize| {
            values[id(
                if a == 0 { lo[0] } else { hi[0] },
                if b == 0 { lo[1] } else { hi[1] },
                if c == 0 { lo[2] } else { hi[2] },
            )]
        };
        let cv = [
            corner(0, 0, 0),
            corner(1, 0, 0),
            corner(0, 1, 0),
            corner(1, 1, 0),
            corner(0, 0, 1),
            corner(1, 0, 1),
            corner(0, 1, 1),
            corner(1, 1, 1),
        ];
        let span = |a: usize, b: usize| (b - a).max(1) as f32;
        for k in lo[2]..=hi[2] {
            let tz = (k - lo[2]) as f32 / span(lo[2], hi[2]);
            for j in lo[1]..=hi[1] {
                let ty = (j - lo[1]) as f32 / span(lo[1], hi[1]);
                for i in lo[0]..=hi[0] {
                    let v = &mut values[id(i, j, k)];
                    if !v.is_nan() {
                        continue;
                    }
                    let tx = (i - lo[0]) as f32 / span(lo[0], hi[0]);
                    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
                    let x00 = lerp(cv[0], cv[1], tx);
                    let x10 = lerp(cv[2], cv[3], tx);
                    let x01 = lerp(cv[4], cv[5], tx);
                    let x11 = lerp(cv[6], cv[7], tx);
                    *v = lerp(lerp(x00, x10, ty), lerp(x01, x11, ty), tz);
                }
            }
        }
    }
    // Every queued vertex was evaluated.
    SparseField { grid: *grid, values, exact: queued, lipschitz }
}

/// Marches precomputed vertex `values` of `grid` (x fastest, as [`sparse_values`] returns them).
pub fn march_values(grid: &Grid, values: &[f32]) -> Result<TriMesh> {
    march_precomputed(grid, values.to_vec())
        .map_err(|e| NnError::Data(format!("surface extraction: {e}")))
}

/// Surface points of the correspondence measure's source shape (shape space).
///
/// Why this many: each target point takes the part of its nearest source point, so a source
/// sampled sparsely mislabels targets on a thin wall whatever the correspondence: with the
/// exact correspondence ([`exact_correspondence_agreement`], `cargo run --release -p
/// transgrasp --example part_ceiling -- C`), 2000 source points agree on 0.863 of a bowl's
/// target points, 0.877 of a mug's, 0.982 of a bottle's; 16 000 on 0.987, 0.991 and 0.994.
pub const CORRESPONDENCE_SOURCE_POINTS: usize = 16_000;
/// A source's surface samples [`EvalReport::part_agreement_aligned`]'s fits align to.
const ALIGN_REFERENCE_POINTS: usize = 4000;

/// Target points per target shape of the correspondence measure.
pub const CORRESPONDENCE_TARGET_POINTS: usize = 2000;

/// `n` area-weighted points of `src`'s generated surface `mesh` (meshed as for its samples),
/// in shape space, and their outward normals.
#[allow(clippy::type_complexity)]
fn correspondence_source(
    src: &GeneratedShape,
    mesh: &TriMesh,
    n: usize,
    seed: u64,
) -> Result<(Vec<[f32; 3]>, Vec<[f32; 3]>)> {
    let sampler = SurfaceSampler::new(mesh)
        .map_err(|e| NnError::Data(format!("source shape's surface: {e}")))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC0_44E5);
    let (points, normals) = sampler.sample_n(n, &mut rng);
    let inv = 1.0 / src.size();
    Ok((points.into_iter().map(|p| p.map(|c| c * inv)).collect(), normals))
}

/// Bands of the target's height fraction [`EvalReport::part_agreement_by_height`] splits the
/// agreement into (tenths, from the bottom).
pub const HEIGHT_BANDS: usize = 10;

/// The band of height fraction `h` (in [0, 1]; 1 falls in the top band).
fn height_band(h: f32) -> usize {
    ((h * HEIGHT_BANDS as f32) as usize).min(HEIGHT_BANDS - 1)
}

/// One source shape of the correspondence measure: its dense surface points mapped into
/// template space (a kd-tree), their part labels and normals.
struct CorrespondenceSource {
    tree: kiddo::ImmutableKdTree<f32, 3>,
    parts: Vec<(crate::shapes::Part, crate::shapes::CanonicalCoords)>,
    normals: Vec<[f32; 3]>,
}

/// Agreement of one (source, target) pair.
struct PairAgreement {
    /// Same part as the nearest mapped source point.
    agreement: f32,
    /// Same part as the nearest facing one (the transfer's matching).
    facing: f32,
    /// Mean height-fraction difference to the nearest one.
    height_error: f32,
    /// Per tenth of the target's height ([`HEIGHT_BANDS`], from the bottom): its target
    /// points and how many of them have the nearest source point's part.
    by_height: [(usize, usize); HEIGHT_BANDS],
    /// Per target point whose nearest source point has another part: the two parts, the
    /// template-space distance to that nearest point and to the nearest source point of the
    /// target's own part among the [`crate::transfer::FACING_CANDIDATES`] nearest (infinite
    /// when none is).
    mismatches: Vec<(crate::shapes::Part, crate::shapes::Part, f32, f32)>,
}

impl CorrespondenceSource {
    /// `n` points of `src` mapped into template space by `map`.
    fn new(
        map: &dyn crate::transfer::TemplateMap,
        src: &GeneratedShape,
        n: usize,
        seed: u64,
    ) -> Result<Self> {
        let res = src.recommended_resolution(super::data::SAMPLING_RESOLUTION_FLOOR);
        let mesh = src.mesh(res).map_err(|e| NnError::Data(format!("source shape: {e}")))?;
        Self::with_mesh(map, src, &mesh, n, seed)
    }

    /// [`CorrespondenceSource::new`] with `src` already meshed as for its samples.
    fn with_mesh(
        map: &dyn crate::transfer::TemplateMap,
        src: &GeneratedShape,
        mesh: &TriMesh,
        n: usize,
        seed: u64,
    ) -> Result<Self> {
        let (points, normals) = correspondence_source(src, mesh, n, seed)?;
        let mapped = map.to_template(&points);
        let tree = kiddo::ImmutableKdTree::<f32, 3>::new_from_slice(&mapped)
            .map_err(|e| NnError::Data(format!("kd-tree of the source: {e:?}")))?;
        let parts = points.iter().map(|p| semantics(src, p)).collect();
        Ok(Self { tree, parts, normals })
    }

    /// Agreement with `target`.
    fn agreement(&self, target: &CorrespondenceTarget<'_>) -> PairAgreement {
        let k = std::num::NonZeroUsize::new(crate::transfer::FACING_CANDIDATES)
            .unwrap_or(std::num::NonZeroUsize::MIN);
        let (mut same, mut same_facing, mut herr) = (0usize, 0usize, 0.0f32);
        let mut by_height = [(0usize, 0usize); HEIGHT_BANDS];
        let mut mismatches = Vec::new();
        let normals = target.normals.iter().map(Some).chain(std::iter::repeat(None));
        for (((part_t, c_t), q), n) in target.parts.iter().zip(&target.mapped).zip(normals) {
            let found = self.tree.query(q).nearest_n::<kiddo::SquaredEuclidean<f32>>(k).execute();
            let Some(nearest) = found.first().map(|r| r.item as usize) else { continue };
            let (part_s, c_s) = self.parts[nearest];
            same += usize::from(*part_t == part_s);
            if let Some(band) = by_height.get_mut(height_band(c_t.height)) {
                band.0 += 1;
                band.1 += usize::from(*part_t == part_s);
            }
            if *part_t != part_s {
                let own = found
                    .iter()
                    .find(|r| self.parts[r.item as usize].0 == *part_t)
                    .map_or(f32::INFINITY, |r| r.distance.sqrt());
                let d = found.first().map_or(f32::INFINITY, |r| r.distance.sqrt());
                mismatches.push((*part_t, part_s, d, own));
            }
            herr += (c_t.height - c_s.height).abs();
            // The transfer's matching: the nearest whose normal faces the target point's way.
            let faces = |i: usize| {
                let (a, b) = (self.normals[i], n.copied().unwrap_or([0.0; 3]));
                a[0] * b[0] + a[1] * b[1] + a[2] * b[2] > 0.0
            };
            let facing =
                found.iter().map(|r| r.item as usize).find(|&i| faces(i)).unwrap_or(nearest);
            same_facing += usize::from(*part_t == self.parts[facing].0);
        }
        let m = target.mapped.len().max(1) as f32;
        PairAgreement {
            agreement: same as f32 / m,
            facing: same_facing as f32 / m,
            height_error: herr / m,
            by_height,
            mismatches,
        }
    }
}

/// One target shape of the correspondence measure: its first
/// [`CORRESPONDENCE_TARGET_POINTS`] surface samples mapped into template space, their part
/// labels and normals (made once per shape, whatever the number of sources).
struct CorrespondenceTarget<'a> {
    mapped: Vec<[f32; 3]>,
    parts: Vec<(crate::shapes::Part, crate::shapes::CanonicalCoords)>,
    normals: &'a [[f32; 3]],
}

impl<'a> CorrespondenceTarget<'a> {
    fn new(map: &dyn crate::transfer::TemplateMap, t: &'a SampledShape) -> Self {
        let m = CORRESPONDENCE_TARGET_POINTS.min(t.samples.surface.len());
        let points = &t.samples.surface[..m];
        Self {
            mapped: map.to_template(points),
            parts: points.iter().map(|p| semantics(&t.shape, p)).collect(),
            normals: &t.samples.normals,
        }
    }
}

/// The identity map: every instance its own template.
struct Identity;

impl crate::transfer::TemplateMap for Identity {
    fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        points.to_vec()
    }
}

/// The correspondence measure's ceiling on `shape`: its agreement with itself under the exact
/// correspondence (the identity), its surface samples as the target and `source_points` fresh
/// points of its surface as the source. What the source's sampling alone loses (why
/// [`CORRESPONDENCE_SOURCE_POINTS`]).
pub fn exact_correspondence_agreement(
    shape: &SampledShape,
    source_points: usize,
    seed: u64,
) -> Result<f32> {
    let source = CorrespondenceSource::new(&Identity, &shape.shape, source_points, seed)?;
    Ok(source.agreement(&CorrespondenceTarget::new(&Identity, shape)).agreement)
}

/// The generator's part label and canonical coordinates of a shape-space point of `s`.
fn semantics(
    shape: &GeneratedShape,
    p: &[f32; 3],
) -> (crate::shapes::Part, crate::shapes::CanonicalCoords) {
    let size = shape.size();
    shape.semantics(&Vec3::new(p[0] * size, p[1] * size, p[2] * size))
}

/// Nearest neighbour of every point of `a` among `b`: `(index, distance)`.
fn nearest(a: &[[f32; 3]], b: &[[f32; 3]]) -> Vec<(usize, f32)> {
    a.par_iter()
        .map(|p| {
            let mut best = (0usize, f32::INFINITY);
            for (i, q) in b.iter().enumerate() {
                let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                if d < best.1 {
                    best = (i, d);
                }
            }
            (best.0, best.1.sqrt())
        })
        .collect()
}

/// Chamfer-L1 and normal consistency between two oriented point sets.
pub fn chamfer_and_normals(
    a: &[[f32; 3]],
    na: &[[f32; 3]],
    b: &[[f32; 3]],
    nb: &[[f32; 3]],
) -> (f32, f32) {
    let ab = nearest(a, b);
    let ba = nearest(b, a);
    let mean_d = |v: &[(usize, f32)]| v.iter().map(|x| x.1).sum::<f32>() / v.len().max(1) as f32;
    let dot = |x: [f32; 3], y: [f32; 3]| (x[0] * y[0] + x[1] * y[1] + x[2] * y[2]).abs();
    let nc_ab = ab.iter().enumerate().map(|(i, &(j, _))| dot(na[i], nb[j])).sum::<f32>()
        / ab.len().max(1) as f32;
    let nc_ba = ba.iter().enumerate().map(|(i, &(j, _))| dot(nb[i], na[j])).sum::<f32>()
        / ba.len().max(1) as f32;
    (0.5 * (mean_d(&ab) + mean_d(&ba)), 0.5 * (nc_ab + nc_ba))
}

/// Mean and 90th percentile.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Mean.
    pub mean: f32,
    /// 90th percentile.
    pub p90: f32,
    /// Samples.
    pub n: usize,
}

impl Stats {
    /// Of `v` (empty gives zeros).
    pub fn of(v: &[f32]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f32::total_cmp);
        let p90 = s[((s.len() as f32 * 0.9).ceil() as usize).clamp(1, s.len()) - 1];
        Self { mean: s.iter().sum::<f32>() / s.len() as f32, p90, n: s.len() }
    }
}

/// Reconstruction quality of one way of getting the code.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReconstructionReport {
    /// Chamfer-L1, shape-space units.
    pub chamfer: Stats,
    /// Normal consistency.
    pub normal_consistency: Stats,
    /// Shapes whose reconstruction had no surface.
    pub empty: usize,
}

/// Everything [`evaluate`] measures.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Held-out shapes.
    pub n_shapes: usize,
    /// From latent fitting on dense samples.
    pub fitted: ReconstructionReport,
    /// From the encoder on one partial view (rendered; simulated when none was rendered).
    pub encoder: ReconstructionReport,
    /// From latent fitting on the same partial view's points only.
    pub fitted_partial: ReconstructionReport,
    /// Part-label agreement through the template (mean over test pairs).
    pub part_agreement: Stats,
    /// The same with the transfer's matching (`transfer::TargetSurface::nearest_facing`):
    /// among the 32 nearest source points in template space, the nearest whose normal has a
    /// positive component along the target point's (both shapes stand upright in their own
    /// frames), else the nearest.
    #[serde(default)]
    pub part_agreement_facing: Stats,
    /// Part-label agreement over every ordered pair of test shapes (each in turn the source).
    #[serde(default)]
    pub part_agreement_all_pairs: Stats,
    /// Part-label agreement with the labels' source as the source of every test shape: the
    /// category's typical instance (`transgrasp label`'s default source, the shipped labels'),
    /// its code fitted as the test shapes' are.
    #[serde(default)]
    pub part_agreement_labels_source: Stats,
    /// With [`FitConfig::align_weight`] > 0: the agreements again with each target's code
    /// fitted aligned to its source's map ([`FrozenDecoder::fit_aligned`]; one fit per ordered
    /// pair).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part_agreement_aligned: Option<AlignedAgreement>,
    /// Per test shape (in the test split's order), its mean agreement as the target of every
    /// other test shape (none with a single test shape): the instances the model corresponds
    /// badly whatever the source.
    #[serde(default)]
    pub part_agreement_by_target: Vec<Option<f32>>,
    /// Over every ordered pair of test shapes, per tenth of the target's height (from the
    /// bottom): the share of all target points that lie there and the agreement among them,
    /// `(share, agreement)` (agreement NaN where none lie): where on the objects the
    /// correspondence goes wrong (a bowl's floor and rim, a bottle's shoulder).
    #[serde(default)]
    pub part_agreement_by_height: Vec<(f32, f32)>,
    /// Height-fraction error of the matched points (mean over test pairs of the mean).
    pub height_error: Stats,
    /// Where the first shape's matches go wrong: per (target part, nearest source part) pair of
    /// different parts, its share of all target points and the median template-space distances
    /// to that nearest point and to the nearest of the target's own part (shape units).
    #[serde(default)]
    pub part_confusion: Vec<PartConfusion>,
    /// Encoder + surface extraction per object (ms): mean and p90.
    pub encode_and_extract_ms: Stats,
    /// Surface extraction alone (ms).
    pub extract_ms: Stats,
    /// Latent fitting per object (ms).
    pub fit_ms: Stats,
    /// SDF+gradient queries per second, all threads of rayon's pool.
    pub queries_per_second: f64,
    /// SDF+gradient queries per second on one thread.
    pub queries_per_second_one_thread: f64,
    /// Surface-extraction resolution.
    pub resolution: usize,
}

/// The correspondence figures with the targets' codes fitted aligned to their source
/// ([`EvalReport::part_agreement_aligned`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AlignedAgreement {
    /// The first test shape as the source ([`EvalReport::part_agreement`]'s pairs).
    pub first_source: Stats,
    /// The same with the transfer's matching ([`EvalReport::part_agreement_facing`]).
    pub first_source_facing: Stats,
    /// Every ordered pair of test shapes.
    pub all_pairs: Stats,
    /// The labels' source as the source.
    pub labels_source: Stats,
    /// Over every ordered pair, per tenth of the target's height: `(share, agreement)`.
    pub by_height: Vec<(f32, f32)>,
}

/// [`AlignedAgreement`] being gathered.
#[derive(Default)]
struct AlignedAcc {
    first_source: Vec<f32>,
    first_source_facing: Vec<f32>,
    all_pairs: Vec<f32>,
    labels_source: Vec<f32>,
    by_height: [(usize, usize); HEIGHT_BANDS],
}

/// The evaluation's aligned fits ([`EvalReport::part_agreement_aligned`]): the frozen
/// networks, the fit and the test shapes.
struct Aligner<'a> {
    frozen: &'a FrozenDecoder,
    model: &'a ShapeModel,
    fit: &'a FitConfig,
    shapes: &'a [SampledShape],
}

impl<'a> Aligner<'a> {
    /// Every test shape but `skip`, its code fitted to its dense samples aligned to the source
    /// whose samples are `source` and map `map` ([`FrozenDecoder::fit_aligned`] on
    /// [`ALIGN_REFERENCE_POINTS`] of the source's surface samples mapped): `(map, shape)`;
    /// `progress` after each fit.
    fn fits(
        &self,
        source: &ShapeSamples,
        map: &Decoder,
        skip: Option<usize>,
        progress: &mut dyn FnMut(),
    ) -> Result<Vec<(Decoder, &'a SampledShape)>> {
        let n = ALIGN_REFERENCE_POINTS.min(source.surface.len());
        let reference = crate::transfer::TemplateMap::to_template(map, &source.surface[..n]);
        let normals = &source.normals[..n.min(source.normals.len())];
        let mut out = Vec::with_capacity(self.shapes.len());
        for (j, t) in self.shapes.iter().enumerate() {
            if Some(j) != skip {
                let target = FitTarget::Dense(&t.samples);
                let (z, _) = self.frozen.fit_aligned(target, self.fit, &reference, normals)?;
                out.push((self.model.dif.decoder(&z)?, t));
                progress();
            }
        }
        Ok(out)
    }
}

/// One kind of correspondence mistake of [`EvalReport::part_confusion`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartConfusion {
    /// The target point's part.
    pub target: crate::shapes::Part,
    /// The part of the nearest mapped source point.
    pub source: crate::shapes::Part,
    /// Share of all target points (over the first shape's pairs).
    pub share: f32,
    /// Median distance to the nearest mapped source point.
    pub nearest_median: f32,
    /// Median distance to the nearest mapped source point of the target's part (among the
    /// [`crate::transfer::FACING_CANDIDATES`] nearest; `None` when for half the group none is).
    pub own_part_median: Option<f32>,
}

/// `(share of all points, agreement)` per band from `(points, agreeing)` counts.
fn height_bands(counts: &[(usize, usize)]) -> Vec<(f32, f32)> {
    let total = counts.iter().map(|c| c.0).sum::<usize>().max(1) as f32;
    counts
        .iter()
        .map(|&(n, same)| {
            let agreement = if n > 0 { same as f32 / n as f32 } else { f32::NAN };
            (n as f32 / total, agreement)
        })
        .collect()
}

/// Groups the mismatches of `n_points` target points by their pair of parts, largest first.
fn confusion(
    mismatches: &[(crate::shapes::Part, crate::shapes::Part, f32, f32)],
    n_points: usize,
) -> Vec<PartConfusion> {
    let mut groups: std::collections::BTreeMap<_, (Vec<f32>, Vec<f32>)> = Default::default();
    for &(t, s, d, own) in mismatches {
        let g = groups.entry((t, s)).or_default();
        g.0.push(d);
        g.1.push(own);
    }
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f32::NAN)
    };
    let mut out: Vec<PartConfusion> = groups
        .into_iter()
        .map(|((target, source), (d, own))| PartConfusion {
            target,
            source,
            share: d.len() as f32 / n_points.max(1) as f32,
            nearest_median: median(d),
            own_part_median: Some(median(own)).filter(|d| d.is_finite()),
        })
        .collect();
    out.sort_by(|a, b| b.share.total_cmp(&a.share));
    out
}

/// Surface points and their normals.
type PointsNormals = (Vec<[f32; 3]>, Vec<[f32; 3]>);

fn oriented_samples(mesh: &TriMesh, seed: u64) -> Option<PointsNormals> {
    let sampler = SurfaceSampler::new(mesh).ok()?;
    Some(sampler.sample_n(CHAMFER_POINTS, &mut ChaCha8Rng::seed_from_u64(seed)))
}

fn quality(
    decoder: &Decoder,
    truth: &ShapeSamples,
    resolution: usize,
    seed: u64,
) -> Result<Option<(f32, f32)>> {
    let mesh = extract_surface(decoder, resolution)?;
    let Some((pa, na)) = oriented_samples(&mesh, seed) else {
        return Ok(None);
    };
    let n = CHAMFER_POINTS.min(truth.surface.len());
    Ok(Some(chamfer_and_normals(&pa, &na, &truth.surface[..n], &truth.normals[..n])))
}

fn push(r: &mut (Vec<f32>, Vec<f32>, usize), q: Option<(f32, f32)>) {
    match q {
        Some((c, n)) => {
            r.0.push(c);
            r.1.push(n);
        }
        None => r.2 += 1,
    }
}

fn report(r: &(Vec<f32>, Vec<f32>, usize)) -> ReconstructionReport {
    ReconstructionReport {
        chamfer: Stats::of(&r.0),
        normal_consistency: Stats::of(&r.1),
        empty: r.2,
    }
}

/// How many times [`evaluate`] calls its `progress` on `n` shapes with `fit`: once a shape, and
/// with [`FitConfig::align_weight`] > 0 once more an aligned fit (`n - 1` a test source, `n`
/// for the labels' source).
pub fn evaluation_steps(n: usize, fit: &FitConfig) -> usize {
    if fit.align_weight > 0.0 { n + n * n } else { n }
}

/// Measures `model` on held-out `shapes` (see the module docs); `progress` is called per shape
/// (and per aligned fit, [`evaluation_steps`]).
pub fn evaluate(
    model: &ShapeModel,
    shapes: &[SampledShape],
    fit: &FitConfig,
    resolution: usize,
    seed: u64,
    progress: &mut dyn FnMut(),
) -> Result<EvalReport> {
    let frozen = FrozenDecoder::new(model);
    let encoder = model.encoder.as_ref();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut fitted, mut enc, mut partial) =
        ((vec![], vec![], 0), (vec![], vec![], 0), (vec![], vec![], 0));
    let (mut t_enc, mut t_ext, mut t_fit) = (vec![], vec![], vec![]);
    let mut codes = Vec::new();
    for (k, s) in shapes.iter().enumerate() {
        let t0 = Instant::now();
        let (z, _) = frozen.fit(FitTarget::Dense(&s.samples), fit)?;
        t_fit.push(t0.elapsed().as_secs_f32() * 1e3);
        let dec = model.dif.decoder(&z)?;
        push(&mut fitted, quality(&dec, &s.samples, resolution, seed ^ k as u64)?);
        let n_points = encoder.map_or(1024, |e| e.n_points);
        let view = match s.views.first() {
            Some(v) => v.clone(),
            None => random_view(&s.samples, n_points, false, &mut rng),
        };
        if let Some(e) = encoder {
            let t0 = Instant::now();
            let ze = e.encode(&view)?;
            let de = model.dif.decoder(&ze)?;
            let t1 = Instant::now();
            let mesh = extract_surface(&de, resolution)?;
            let t2 = Instant::now();
            t_enc.push((t2 - t0).as_secs_f32() * 1e3);
            t_ext.push((t2 - t1).as_secs_f32() * 1e3);
            let q = oriented_samples(&mesh, seed ^ k as u64).map(|(pa, na)| {
                let n = CHAMFER_POINTS.min(s.samples.surface.len());
                chamfer_and_normals(&pa, &na, &s.samples.surface[..n], &s.samples.normals[..n])
            });
            push(&mut enc, q);
        }
        let (zp, _) = frozen.fit(FitTarget::Surface(&view), fit)?;
        push(
            &mut partial,
            quality(&model.dif.decoder(&zp)?, &s.samples, resolution, seed ^ k as u64)?,
        );
        codes.push(z);
        progress();
    }
    // Correspondence: shape 0 of the test split as the source of every other one (the
    // measure's figures since 2026-12-16), and every ordered pair of test shapes.
    let (mut agree, mut agree_facing, mut height) = (Vec::new(), Vec::new(), Vec::new());
    let mut agree_all = Vec::new();
    let mut by_target = vec![(0.0f32, 0usize); shapes.len()];
    let mut by_height = [(0usize, 0usize); HEIGHT_BANDS];
    let (mut mismatches, mut first_points) = (Vec::new(), 0usize);
    let decoders: Vec<Decoder> =
        codes.iter().map(|z| model.dif.decoder(z)).collect::<Result<_>>()?;
    let targets: Vec<CorrespondenceTarget<'_>> =
        shapes.iter().zip(&decoders).map(|(t, d)| CorrespondenceTarget::new(d, t)).collect();
    let mut aligned = (fit.align_weight > 0.0).then(AlignedAcc::default);
    let aligner = Aligner { frozen: &frozen, model, fit, shapes };
    for (i, (src, map)) in shapes.iter().zip(&decoders).enumerate() {
        let source =
            CorrespondenceSource::new(map, &src.shape, CORRESPONDENCE_SOURCE_POINTS, seed)?;
        if let Some(acc) = &mut aligned {
            for (dec, t) in aligner.fits(&src.samples, map, Some(i), progress)? {
                let pair = source.agreement(&CorrespondenceTarget::new(&dec, t));
                acc.all_pairs.push(pair.agreement);
                if i == 0 {
                    acc.first_source.push(pair.agreement);
                    acc.first_source_facing.push(pair.facing);
                }
                for (band, (n, same)) in acc.by_height.iter_mut().zip(pair.by_height) {
                    band.0 += n;
                    band.1 += same;
                }
            }
        }
        for (j, target) in targets.iter().enumerate() {
            if i == j {
                continue;
            }
            let pair = source.agreement(target);
            agree_all.push(pair.agreement);
            for (band, (n, same)) in by_height.iter_mut().zip(pair.by_height) {
                band.0 += n;
                band.1 += same;
            }
            if let Some((sum, n)) = by_target.get_mut(j) {
                *sum += pair.agreement;
                *n += 1;
            }
            if i == 0 {
                agree.push(pair.agreement);
                agree_facing.push(pair.facing);
                height.push(pair.height_error);
                first_points += target.mapped.len();
                mismatches.extend(pair.mismatches);
            }
        }
    }
    // The labels' source (the category's typical instance, `transgrasp label`'s default) as
    // the source of every test shape: the correspondence the transfer uses.
    let mut agree_typical = Vec::new();
    if let Some(first) = shapes.first() {
        let category = first.shape.params().category();
        let typical = GeneratedShape::new(
            crate::shapes::ShapeParams::typical(category),
            crate::shapes::Augmentation::IDENTITY,
        )
        .map_err(|e| NnError::Data(format!("the typical {category}: {e}")))?;
        let (mesh, samples) = super::data::mesh_and_sample(
            &typical,
            &crate::samples::SampleCounts::default(),
            seed ^ 0x7E_91CA,
            &format!("the typical {category}"),
        )?;
        let (z, _) = frozen.fit(FitTarget::Dense(&samples), fit)?;
        let map = model.dif.decoder(&z)?;
        let source = CorrespondenceSource::with_mesh(
            &map,
            &typical,
            &mesh,
            CORRESPONDENCE_SOURCE_POINTS,
            seed,
        )?;
        for target in &targets {
            agree_typical.push(source.agreement(target).agreement);
        }
        if let Some(acc) = &mut aligned {
            let fits = aligner.fits(&samples, &map, None, progress)?;
            for (dec, t) in &fits {
                acc.labels_source
                    .push(source.agreement(&CorrespondenceTarget::new(dec, t)).agreement);
            }
        }
    }
    // Throughput: 150k SDF+gradient queries (the onboard refinement's budget) near the surface.
    let (qps, qps1) = match (shapes.first(), codes.first()) {
        (Some(s), Some(z)) => {
            let dec = model.dif.decoder(z)?;
            let pts: Vec<[f32; 3]> =
                (0..150_000).map(|i| s.samples.near[i % s.samples.near.len()]).collect();
            let t0 = Instant::now();
            let _ = dec.sdf_gradient_many(&pts);
            let all = pts.len() as f64 / t0.elapsed().as_secs_f64();
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .map_err(|e| NnError::Data(format!("thread pool: {e}")))?;
            let t0 = Instant::now();
            pool.install(|| {
                let _ = dec.sdf_gradient_many(&pts);
            });
            (all, pts.len() as f64 / t0.elapsed().as_secs_f64())
        }
        _ => (0.0, 0.0),
    };
    Ok(EvalReport {
        n_shapes: shapes.len(),
        fitted: report(&fitted),
        encoder: report(&enc),
        fitted_partial: report(&partial),
        part_agreement: Stats::of(&agree),
        part_agreement_facing: Stats::of(&agree_facing),
        part_agreement_all_pairs: Stats::of(&agree_all),
        part_agreement_labels_source: Stats::of(&agree_typical),
        part_agreement_aligned: aligned.map(|a| AlignedAgreement {
            first_source: Stats::of(&a.first_source),
            first_source_facing: Stats::of(&a.first_source_facing),
            all_pairs: Stats::of(&a.all_pairs),
            labels_source: Stats::of(&a.labels_source),
            by_height: height_bands(&a.by_height),
        }),
        part_agreement_by_target: by_target
            .iter()
            .map(|&(sum, n)| (n > 0).then(|| sum / n as f32))
            .collect(),
        part_agreement_by_height: height_bands(&by_height),
        height_error: Stats::of(&height),
        part_confusion: confusion(&mismatches, first_points),
        encode_and_extract_ms: Stats::of(&t_enc),
        extract_ms: Stats::of(&t_ext),
        fit_ms: Stats::of(&t_fit),
        queries_per_second: qps,
        queries_per_second_one_thread: qps1,
        resolution,
    })
}

/// Reconstruction of one mesh that is not a generator shape (a scan).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshRow {
    /// File stem.
    pub name: String,
    /// Chamfer-L1 and normal consistency from latent fitting on dense samples (None: no surface).
    pub fitted: Option<(f32, f32)>,
    /// The same from the encoder on the first rendered view.
    pub encoder: Option<(f32, f32)>,
    /// The same from latent fitting on that view's points only.
    pub fitted_partial: Option<(f32, f32)>,
}

/// What [`evaluate_meshes`] measures.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshEvalReport {
    /// Per mesh.
    pub meshes: Vec<MeshRow>,
    /// From latent fitting on dense samples.
    pub fitted: ReconstructionReport,
    /// From the encoder on one rendered partial view.
    pub encoder: ReconstructionReport,
    /// From latent fitting on that view's points only.
    pub fitted_partial: ReconstructionReport,
    /// Surface-extraction resolution.
    pub resolution: usize,
}

/// Reconstruction quality of `model` on meshes that are not generator shapes (see
/// [`super::data::sample_mesh_folder`]); `progress` is called per mesh.
pub fn evaluate_meshes(
    model: &ShapeModel,
    shapes: &[MeshShape],
    fit: &FitConfig,
    resolution: usize,
    seed: u64,
    progress: &mut dyn FnMut(),
) -> Result<MeshEvalReport> {
    let frozen = FrozenDecoder::new(model);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut fitted, mut enc, mut partial) =
        ((vec![], vec![], 0), (vec![], vec![], 0), (vec![], vec![], 0));
    let mut rows = Vec::new();
    for (k, s) in shapes.iter().enumerate() {
        let seed_k = seed ^ k as u64;
        let (z, _) = frozen.fit(FitTarget::Dense(&s.samples), fit)?;
        let qf = quality(&model.dif.decoder(&z)?, &s.samples, resolution, seed_k)?;
        let n_points = model.encoder.as_ref().map_or(1024, |e| e.n_points);
        let view = match s.views.first() {
            Some(v) => v.clone(),
            None => random_view(&s.samples, n_points, false, &mut rng),
        };
        let qe = match &model.encoder {
            Some(e) => {
                quality(&model.dif.decoder(&e.encode(&view)?)?, &s.samples, resolution, seed_k)?
            }
            None => None,
        };
        let (zp, _) = frozen.fit(FitTarget::Surface(&view), fit)?;
        let qp = quality(&model.dif.decoder(&zp)?, &s.samples, resolution, seed_k)?;
        push(&mut fitted, qf);
        if model.encoder.is_some() {
            push(&mut enc, qe);
        }
        push(&mut partial, qp);
        rows.push(MeshRow { name: s.name.clone(), fitted: qf, encoder: qe, fitted_partial: qp });
        progress();
    }
    Ok(MeshEvalReport {
        meshes: rows,
        fitted: report(&fitted),
        encoder: report(&enc),
        fitted_partial: report(&partial),
        resolution,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::marching::march;

    #[test]
    fn the_confusion_groups_mismatches_by_parts_largest_first() {
        use crate::shapes::Part::{InnerWall, OuterWall, Rim};
        let m = [
            (InnerWall, OuterWall, 0.01, 0.02),
            (Rim, InnerWall, 0.005, f32::INFINITY),
            (InnerWall, OuterWall, 0.03, 0.01),
            (InnerWall, OuterWall, 0.02, 0.04),
        ];
        let c = confusion(&m, 100);
        assert_eq!(c.len(), 2);
        assert_eq!((c[0].target, c[0].source), (InnerWall, OuterWall));
        assert!((c[0].share - 0.03).abs() < 1e-6 && (c[1].share - 0.01).abs() < 1e-6);
        assert_eq!((c[0].nearest_median, c[0].own_part_median), (0.02, Some(0.02)));
        assert_eq!((c[1].target, c[1].own_part_median), (Rim, None));
        assert!(confusion(&[], 0).is_empty());
    }

    #[test]
    fn height_bands_split_the_points_by_tenths_and_give_each_its_agreement() {
        assert_eq!(
            [0.0, 0.05, 0.1, 0.55, 0.999, 1.0].map(height_band),
            [0, 0, 1, 5, HEIGHT_BANDS - 1, HEIGHT_BANDS - 1]
        );
        let mut counts = [(0usize, 0usize); HEIGHT_BANDS];
        counts[0] = (30, 15);
        counts[9] = (10, 10);
        let bands = height_bands(&counts);
        assert_eq!(bands.len(), HEIGHT_BANDS);
        assert_eq!(bands[0], (0.75, 0.5));
        assert_eq!(bands[9], (0.25, 1.0));
        assert!(bands[4].0 == 0.0 && bands[4].1.is_nan());
    }

    #[test]
    fn the_correspondence_measure_is_near_one_for_the_exact_correspondence_with_a_dense_source() {
        // A generated bowl (4 mm walls) against its own samples, mapped by the identity.
        let spec = crate::nn::data::spec(crate::shapes::Category::Bowl, 4, 1, 0);
        let counts = crate::samples::SampleCounts {
            surface: CORRESPONDENCE_TARGET_POINTS,
            near: 10,
            uniform: 10,
            ..Default::default()
        };
        let shapes = super::super::data::sample_split(
            &spec,
            crate::shapes::dataset::Split::Test,
            &counts,
            0,
            &|| {},
        )
        .unwrap();
        let bowl = &shapes[0];
        let source =
            CorrespondenceSource::new(&Identity, &bowl.shape, CORRESPONDENCE_SOURCE_POINTS, 1);
        let dense = source.unwrap().agreement(&CorrespondenceTarget::new(&Identity, bowl));
        assert!(dense.agreement > 0.97, "16 000 source points: {}", dense.agreement);
        assert!(dense.facing >= dense.agreement - 0.005, "facing {}", dense.facing);
        assert!(dense.height_error < 0.01, "height error {}", dense.height_error);
        assert_eq!(
            exact_correspondence_agreement(bowl, CORRESPONDENCE_SOURCE_POINTS, 1).unwrap(),
            dense.agreement
        );
        // The measure of before (2000 source points) loses a tenth of the bowl to the sampling.
        let sparse = exact_correspondence_agreement(bowl, 2000, 1).unwrap();
        assert!(sparse < dense.agreement - 0.03, "{} vs {}", sparse, dense.agreement);
    }

    /// A thin spherical shell (radius 0.3, half-thickness 0.01) plus a small ball: a 1-Lipschitz
    /// field with thin walls and a separate component, the cases a sparse evaluation could miss.
    fn shell(p: &[f32; 3]) -> f32 {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        let s = (r - 0.3).abs() - 0.01;
        let q = [p[0] - 0.05, p[1] + 0.02, p[2] - 0.04];
        let b = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() - 0.04;
        s.min(b)
    }

    #[test]
    fn the_sampled_fields_bounds_hold_the_field_everywhere() {
        let grid = Grid::new([-0.5; 3], [0.5; 3], 40).unwrap();
        let field = sparse_field(|pts: &[[f32; 3]]| pts.iter().map(shell).collect(), &grid, 1.0);
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
        let mut widths = Vec::new();
        for _ in 0..20_000 {
            // Inside the grid and up to 0.2 beyond it.
            let p: [f32; 3] =
                core::array::from_fn(|_| rand::RngExt::random_range(&mut rng, -0.7..0.7));
            let (lo, hi) = field.bounds(&p);
            let v = shell(&p);
            assert!(lo <= v + 1e-5 && v <= hi + 1e-5, "{p:?}: {lo} <= {v} <= {hi}");
            if v.abs() < 0.02 {
                widths.push(hi - lo);
            }
        }
        // Near the surface the bounds come from the finest cells: within 2 L half a diagonal.
        widths.sort_by(f32::total_cmp);
        let median = widths[widths.len() / 2];
        assert!(median <= 2.0 * 0.5 * grid.cell * 3f32.sqrt(), "{median}");
        assert_eq!(field.bounds(&[f32::NAN, 0.0, 0.0]), (f32::NEG_INFINITY, f32::INFINITY));
    }

    #[test]
    fn the_sampled_solid_keeps_a_wall_thinner_than_a_cell() {
        // The shell: a 0.02 wall at radius 0.3 on 0.025 cells, and a ball of radius 0.04 inside.
        let grid = Grid::new([-0.5; 3], [0.5; 3], 40).unwrap();
        let field = sparse_field(|pts: &[[f32; 3]]| pts.iter().map(shell).collect(), &grid, 1.0);
        let ball = 4.0 / 3.0 * std::f64::consts::PI * 0.04f64.powi(3);
        let wall = 4.0 / 3.0 * std::f64::consts::PI * (0.31f64.powi(3) - 0.29f64.powi(3));
        let (centre, volume) = field.solid().unwrap();
        let truth = wall + ball;
        assert!((volume / truth - 1.0).abs() < 0.1, "{volume} against {truth}");
        let expected = [0.05, -0.02, 0.04].map(|c| (c * ball / truth) as f32);
        for (c, e) in centre.iter().zip(expected) {
            assert!((c - e).abs() < 2e-3, "{centre:?} against {expected:?}");
        }
        // A solid ball of radius 0.2 off the centre.
        let solid_ball = |p: &[f32; 3]| {
            ((p[0] - 0.1).powi(2) + p[1].powi(2) + (p[2] + 0.05).powi(2)).sqrt() - 0.2
        };
        let field =
            sparse_field(|pts: &[[f32; 3]]| pts.iter().map(solid_ball).collect(), &grid, 1.0);
        let (centre, volume) = field.solid().unwrap();
        let truth = 4.0 / 3.0 * std::f64::consts::PI * 0.2f64.powi(3);
        assert!((volume / truth - 1.0).abs() < 0.02, "{volume} against {truth}");
        for (c, e) in centre.iter().zip([0.1, 0.0, -0.05]) {
            assert!((c - e).abs() < 1e-3, "{centre:?}");
        }
        let empty = sparse_field(|pts: &[[f32; 3]]| vec![1.0; pts.len()], &grid, 1.0);
        assert_eq!(empty.solid(), None);
    }

    #[test]
    fn sparse_evaluation_gives_the_full_mesh_with_fewer_queries() {
        for resolution in [50, 64] {
            let grid = Grid::new([-0.5; 3], [0.5; 3], resolution).unwrap();
            let full =
                march(|pts: &[[f32; 3]]| pts.iter().map(shell).collect(), &grid, None).unwrap();
            let mut queries = 0usize;
            let values = sparse_values(
                |pts: &[[f32; 3]]| {
                    queries += pts.len();
                    pts.iter().map(shell).collect()
                },
                &grid,
                1.0,
            );
            let sparse = march_values(&grid, &values).unwrap();
            assert_eq!(sparse.triangles.len(), full.triangles.len(), "resolution {resolution}");
            assert_eq!(sparse.vertices, full.vertices, "resolution {resolution}");
            let all = (resolution + 1).pow(3);
            assert!(queries < all / 2, "{queries} queries of {all} vertices");
        }
    }
}
