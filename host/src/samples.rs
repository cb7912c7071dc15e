//! Training samples of one shape, in shape space (object frame / size, inside [-0.5, 0.5]^3).
//!
//! [`sample_shape`] draws, from a mesh in the object frame and any [`Sdf`] of the same shape in
//! the same frame: area-weighted surface points with outward normals, near-surface points (surface
//! points plus Gaussian noise at two scales) with their ground-truth SDF, and uniform points in the
//! box with theirs; then divides everything by the object's size. One seed fixes every draw (the
//! random numbers are drawn in one sequential stream; only the SDF evaluations run in parallel,
//! so the result does not depend on the number of threads).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use transgrasp_onboard::sdf::{Sdf, Vec3};

use crate::mesh::{MeshError, TriMesh};

/// The per-shape samples the DIF-Decoder trains on (REFERENCE: 4000 surface points with normals,
/// 2000 uniform points in the box, 2000 near-surface points with ground-truth SDF per step).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ShapeSamples {
    /// Points on the surface.
    pub surface: Vec<[f32; 3]>,
    /// Outward unit normals at `surface`.
    pub normals: Vec<[f32; 3]>,
    /// Points near the surface (surface points plus Gaussian noise at two scales).
    pub near: Vec<[f32; 3]>,
    /// Ground-truth signed distance at `near`.
    pub near_sdf: Vec<f32>,
    /// Points uniform in the box [-0.5, 0.5]^3.
    pub uniform: Vec<[f32; 3]>,
    /// Ground-truth signed distance at `uniform`.
    pub uniform_sdf: Vec<f32>,
}

/// How many samples of each kind, and the noise of the near-surface points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleCounts {
    /// Surface points with normals.
    pub surface: usize,
    /// Near-surface points; the first half at `near_sigma[0]`, the rest at `near_sigma[1]`.
    pub near: usize,
    /// Uniform points in the box.
    pub uniform: usize,
    /// Standard deviations of the near-surface noise, in shape-space units (a fraction of the
    /// object size): a tight scale that teaches the surface and a wide one that teaches the
    /// field around it (the two scales of DeepSDF's sampling, variance 0.0025 and 0.00025 there,
    /// rescaled from its unit sphere to our unit diagonal).
    pub near_sigma: [f32; 2],
}

impl Default for SampleCounts {
    /// REFERENCE's per-step counts: 4000 surface, 2000 near-surface, 2000 uniform.
    fn default() -> Self {
        SampleCounts { surface: 4000, near: 2000, uniform: 2000, near_sigma: [0.008, 0.025] }
    }
}

/// Area-weighted random points on a mesh, with the unit normals of their triangles.
#[derive(Debug, Clone)]
pub struct SurfaceSampler<'a> {
    mesh: &'a TriMesh,
    cumulative: Vec<f64>,
    normals: Vec<[f32; 3]>,
}

impl<'a> SurfaceSampler<'a> {
    /// Prepares sampling on `mesh` (must pass [`TriMesh::validate`] and have area).
    pub fn new(mesh: &'a TriMesh) -> Result<Self, MeshError> {
        mesh.validate("mesh")?;
        let mut acc = 0.0f64;
        let cumulative: Vec<f64> = (0..mesh.triangles.len())
            .map(|t| {
                acc += f64::from(crate::mesh::norm(mesh.area_vector(t)));
                acc
            })
            .collect();
        if acc <= 0.0 {
            return Err(MeshError::ZeroArea {
                path: "mesh".into(),
                triangles: mesh.triangles.len(),
            });
        }
        Ok(SurfaceSampler { mesh, cumulative, normals: mesh.triangle_normals() })
    }

    /// One point and its normal.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> ([f32; 3], [f32; 3]) {
        let total = self.cumulative.last().copied().unwrap_or(0.0);
        let u: f64 = rng.random::<f64>() * total;
        let t = self.cumulative.partition_point(|&c| c <= u).min(self.cumulative.len() - 1);
        let [a, b, c] = self.mesh.corners(t);
        // Uniform on the triangle: sqrt-warped barycentrics.
        let r1 = rng.random::<f32>().sqrt();
        let r2 = rng.random::<f32>();
        let (wa, wb, wc) = (1.0 - r1, r1 * (1.0 - r2), r1 * r2);
        let p = [0, 1, 2].map(|k| wa * a[k] + wb * b[k] + wc * c[k]);
        (p, self.normals[t])
    }

    /// `n` points and normals.
    pub fn sample_n(&self, n: usize, rng: &mut ChaCha8Rng) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        (0..n).map(|_| self.sample(rng)).unzip()
    }
}

/// Evaluates `sdf` at `points` in parallel (chunks of 1024), in order.
pub fn evaluate_sdf<S: Sdf + Sync + ?Sized>(sdf: &S, points: &[[f32; 3]]) -> Vec<f32> {
    let mut out = vec![0.0f32; points.len()];
    out.par_chunks_mut(1024).zip(points.par_chunks(1024)).for_each(|(o, p)| {
        let v: Vec<Vec3> = p.iter().map(|q| Vec3::new(q[0], q[1], q[2])).collect();
        sdf.distance_batch(&v, o);
    });
    out
}

/// Samples one shape. `mesh` and `sdf` are in the object frame (metres, origin at the bounding-box
/// centre), `size` is the object size (bounding-box diagonal); the result is in shape space.
pub fn sample_shape<S: Sdf + Sync + ?Sized>(
    mesh: &TriMesh,
    sdf: &S,
    size: f32,
    counts: &SampleCounts,
    seed: u64,
) -> Result<ShapeSamples, MeshError> {
    if !(size > 0.0 && size.is_finite()) {
        return Err(MeshError::ZeroArea { path: "mesh".into(), triangles: mesh.triangles.len() });
    }
    let sampler = SurfaceSampler::new(mesh)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (surface, normals) = sampler.sample_n(counts.surface, &mut rng);
    let inv = 1.0 / size;
    let mut near = Vec::with_capacity(counts.near);
    for i in 0..counts.near {
        let sigma =
            if i < counts.near / 2 { counts.near_sigma[0] } else { counts.near_sigma[1] } * size;
        let (p, _) = sampler.sample(&mut rng);
        let noise: [f32; 3] = [0, 1, 2].map(|_| StandardNormal.sample(&mut rng));
        near.push([0, 1, 2].map(|k| p[k] + sigma * noise[k]));
    }
    let uniform: Vec<[f32; 3]> = (0..counts.uniform)
        .map(|_| [0, 1, 2].map(|_| (rng.random::<f32>() - 0.5) * size))
        .collect();
    let near_sdf = evaluate_sdf(sdf, &near);
    let uniform_sdf = evaluate_sdf(sdf, &uniform);
    let to_shape = |v: Vec<[f32; 3]>| v.into_iter().map(|p| p.map(|c| c * inv)).collect::<Vec<_>>();
    Ok(ShapeSamples {
        surface: to_shape(surface),
        normals,
        near: to_shape(near),
        near_sdf: near_sdf.into_iter().map(|d| d * inv).collect(),
        uniform: to_shape(uniform),
        uniform_sdf: uniform_sdf.into_iter().map(|d| d * inv).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::MeshSdf;
    use transgrasp_onboard::sdf::Sphere;

    /// Distance of UV-sphere surface samples from the true sphere, in shape units (facet sag).
    const FACET_ERROR: f32 = 2e-3;

    fn sphere() -> (TriMesh, Sphere, f32) {
        let r = 0.1;
        let m = TriMesh::uv_sphere([0.0; 3], r, 48, 96);
        (m, Sphere { center: Vec3::zeros(), radius: r }, 2.0 * 3f32.sqrt() * r)
    }

    #[test]
    fn samples_are_in_shape_space_with_the_right_counts_and_values() {
        let (m, s, size) = sphere();
        let counts =
            SampleCounts { surface: 500, near: 300, uniform: 200, ..SampleCounts::default() };
        let out = sample_shape(&m, &s, size, &counts, 1).unwrap();
        assert_eq!((out.surface.len(), out.normals.len()), (500, 500));
        assert_eq!((out.near.len(), out.near_sdf.len()), (300, 300));
        assert_eq!((out.uniform.len(), out.uniform_sdf.len()), (200, 200));
        let r = 0.1 / size;
        for (p, n) in out.surface.iter().zip(&out.normals) {
            let len = crate::mesh::norm(*p);
            assert!((len - r).abs() < FACET_ERROR, "on the sphere");
            assert!(crate::mesh::dot(*p, *n) > 0.0, "normals point out");
        }
        for (p, d) in out.uniform.iter().zip(&out.uniform_sdf) {
            assert!(p.iter().all(|c| c.abs() <= 0.5));
            assert!((crate::mesh::norm(*p) - r - d).abs() < 1e-5, "sdf in shape units");
        }
        for (p, d) in out.near.iter().zip(&out.near_sdf) {
            assert!((crate::mesh::norm(*p) - r - d).abs() < 1e-5);
        }
        let tight = out.near_sdf[..150].iter().map(|d| d.abs()).sum::<f32>();
        let wide = out.near_sdf[150..].iter().map(|d| d.abs()).sum::<f32>();
        assert!(tight < wide, "two noise scales");
    }

    #[test]
    fn same_seed_same_samples_and_mesh_sdf_works_as_ground_truth() {
        let (m, _, size) = sphere();
        let sdf = MeshSdf::new(&m).unwrap();
        let counts =
            SampleCounts { surface: 100, near: 100, uniform: 100, ..SampleCounts::default() };
        let a = sample_shape(&m, &sdf, size, &counts, 9).unwrap();
        let b = sample_shape(&m, &sdf, size, &counts, 9).unwrap();
        let c = sample_shape(&m, &sdf, size, &counts, 10).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (m, s, _) = sphere();
        assert!(sample_shape(&m, &s, 0.0, &SampleCounts::default(), 0).is_err());
        assert!(sample_shape(&TriMesh::default(), &s, 1.0, &SampleCounts::default(), 0).is_err());
    }
}
