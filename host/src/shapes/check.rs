//! Measuring generated shapes against their meshes: the figures of docs/MEASUREMENTS.md.
//!
//! For one shape and its mesh: the mesh topology (watertight, edge-manifold, outward), the
//! agreement of the exact field's sign with the mesh's inside test (parry3d's `TriMesh` built
//! with `TriMeshFlags::ORIENTED`, whose point projection decides inside by pseudo-normals) at
//! uniform points of the slightly enlarged bounding box, and the near-surface error
//! |SDF - signed distance to the mesh| at points within a band around the mesh surface.

use std::time::Instant;

use parry3d::math::Vector;
use parry3d::query::PointQuery;
use parry3d::shape::{TriMesh as ParryMesh, TriMeshFlags};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transgrasp_onboard::{Sdf, Vec3};

use super::GeneratedShape;
use crate::mesh::TriMesh;
use crate::mesh::marching::{Topology, topology};

/// Share of the size by which the box of the uniform points exceeds the bounding box per side.
pub const BOX_MARGIN: f32 = 0.05;

/// What to measure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckOptions {
    /// Uniform points for the sign test.
    pub uniform_points: usize,
    /// Points near the surface for the distance test.
    pub near_points: usize,
    /// Half-width of the near-surface band, as a share of the size.
    pub near_band: f32,
    /// Seed of the sample points.
    pub seed: u64,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self { uniform_points: 10_000, near_points: 10_000, near_band: 0.005, seed: 0 }
    }
}

/// The measured figures of one shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapeCheck {
    /// Mesh topology.
    pub topology: Topology,
    /// Uniform points whose sign agrees with the mesh inside test.
    pub sign_agree: usize,
    /// Uniform points tested.
    pub sign_total: usize,
    /// Largest |SDF - mesh distance| over the near points, as a share of the size.
    pub near_max_error: f32,
    /// Mean |SDF - mesh distance| over the near points, as a share of the size.
    pub near_mean_error: f32,
    /// Near points whose sign agrees with the mesh inside test.
    pub near_sign_agree: usize,
    /// Near points tested.
    pub near_total: usize,
    /// The near point with the largest error.
    pub worst_near_point: [f32; 3],
}

/// Why a check could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckError {
    /// parry3d refused the mesh.
    #[error("parry3d could not build the mesh: {0}")]
    Parry(String),
    /// The mesh has no triangles.
    #[error("the mesh is empty")]
    Empty,
}

/// Measures `shape` against `mesh` (see the module docs).
pub fn check_shape(
    shape: &GeneratedShape,
    mesh: &TriMesh,
    opts: &CheckOptions,
) -> Result<ShapeCheck, CheckError> {
    if mesh.triangles.is_empty() {
        return Err(CheckError::Empty);
    }
    let topo = topology(mesh);
    let verts: Vec<Vector> = mesh.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect();
    let parry = ParryMesh::with_flags(verts, mesh.triangles.clone(), TriMeshFlags::ORIENTED)
        .map_err(|e| CheckError::Parry(format!("{e:?}")))?;
    let size = shape.size();
    let sdf = shape.sdf();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let signed_mesh_distance = |p: [f32; 3]| {
        let q = Vector::new(p[0], p[1], p[2]);
        let proj = parry.project_local_point(q, false);
        let d = (proj.point - q).length();
        if proj.is_inside { -d } else { d }
    };
    // Uniform points in the enlarged box.
    let (lo, hi) = shape.bounds();
    let m = BOX_MARGIN * size;
    let mut sign_agree = 0;
    for _ in 0..opts.uniform_points {
        let p: [f32; 3] = std::array::from_fn(|k| rng.random_range((lo[k] - m)..(hi[k] + m)));
        let exact = sdf.distance(&Vec3::new(p[0], p[1], p[2]));
        let meshed = signed_mesh_distance(p);
        if (exact < 0.0) == (meshed < 0.0) {
            sign_agree += 1;
        }
    }
    // Near points: area-weighted surface points of the mesh moved along a random direction.
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    let tri_points = |t: &[u32; 3]| t.map(|i| mesh.vertices[i as usize]);
    for t in &mesh.triangles {
        let [a, b, c] = tri_points(t);
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        total += 0.5 * ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) as f64).sqrt();
        cumulative.push(total);
    }
    let (mut max_err, mut sum_err, mut near_sign_agree) = (0.0f32, 0.0f64, 0);
    let mut worst = [0.0f32; 3];
    for _ in 0..opts.near_points {
        let x: f64 = rng.random_range(0.0..total);
        let ti = cumulative.partition_point(|&c| c < x).min(mesh.triangles.len() - 1);
        let [a, b, c] = tri_points(&mesh.triangles[ti]);
        let (mut r1, mut r2): (f32, f32) = (rng.random_range(0.0..1.0), rng.random_range(0.0..1.0));
        if r1 + r2 > 1.0 {
            r1 = 1.0 - r1;
            r2 = 1.0 - r2;
        }
        let dir = loop {
            let d: [f32; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let n2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            if n2 > 1.0e-6 && n2 <= 1.0 {
                let n = n2.sqrt();
                break [d[0] / n, d[1] / n, d[2] / n];
            }
        };
        let offset = rng.random_range(-1.0f32..1.0) * opts.near_band * size;
        let p: [f32; 3] = std::array::from_fn(|k| {
            a[k] + (b[k] - a[k]) * r1 + (c[k] - a[k]) * r2 + dir[k] * offset
        });
        let exact = sdf.distance(&Vec3::new(p[0], p[1], p[2]));
        let meshed = signed_mesh_distance(p);
        let err = (exact - meshed).abs() / size;
        if err > max_err {
            max_err = err;
            worst = p;
        }
        sum_err += err as f64;
        if (exact < 0.0) == (meshed < 0.0) {
            near_sign_agree += 1;
        }
    }
    Ok(ShapeCheck {
        topology: topo,
        sign_agree,
        sign_total: opts.uniform_points,
        near_max_error: max_err,
        near_mean_error: (sum_err / opts.near_points.max(1) as f64) as f32,
        near_sign_agree,
        near_total: opts.near_points,
        worst_near_point: worst,
    })
}

/// Single-thread SDF throughput: samples per second of `distance` at `n` uniform points of the
/// shape's box (points drawn before the clock starts). Returns (samples/s, checksum) so the
/// work cannot be optimised away.
pub fn distance_throughput(shape: &GeneratedShape, n: usize, seed: u64) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (lo, hi) = shape.bounds();
    let pts: Vec<Vec3> =
        (0..n).map(|_| Vec3::from_fn(|k, _| rng.random_range(lo[k]..hi[k]))).collect();
    let sdf = shape.sdf();
    let start = Instant::now();
    let mut checksum = 0.0f64;
    for p in &pts {
        checksum += sdf.distance(p) as f64;
    }
    let secs = start.elapsed().as_secs_f64().max(1.0e-9);
    (n as f64 / secs, checksum)
}

/// Single-thread throughput of `distance_gradient`, as [`distance_throughput`].
pub fn gradient_throughput(shape: &GeneratedShape, n: usize, seed: u64) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (lo, hi) = shape.bounds();
    let pts: Vec<Vec3> =
        (0..n).map(|_| Vec3::from_fn(|k, _| rng.random_range(lo[k]..hi[k]))).collect();
    let sdf = shape.sdf();
    let start = Instant::now();
    let mut checksum = 0.0f64;
    for p in &pts {
        let (d, g) = sdf.distance_gradient(p);
        checksum += (d + g.x) as f64;
    }
    let secs = start.elapsed().as_secs_f64().max(1.0e-9);
    (n as f64 / secs, checksum)
}
