//! Shape priors the pose estimator fits against: a signed distance in shape space, with its
//! gradient in the point and, for learned priors, in the latent code.
//!
//! - [`DifPrior`]: the trained DIF-Decoder. The SDF and its point gradient come from the fast
//!   batched float decoder; the latent gradient from a reverse-mode pass (one backward pass
//!   through Template-Net, then one through Deform-Net whose input is `[x, z]`), which gives
//!   `d sdf / d x` and `d sdf / d z` together for the price of about three forward passes.
//! - [`ExactPrior`]: a known shape (a generated instance), no latent: pose estimation of a known
//!   object, and the tests' ground truth.

use transgrasp_onboard::{Sdf, Vec3};

use super::freespace::SurfaceSample;
use crate::mesh::marching::Grid;
use crate::nn::decoder::DifWeights;
use crate::nn::eval::{DECODER_LIPSCHITZ, march_values, sparse_values};
use crate::shapes::GeneratedShape;

/// Cells a side of the shape-space box in which [`ShapePrior::surface_samples`] extracts the
/// surface (a 32-cell grid resolves a mug's handle; a few thousand SDF evaluations).
pub const SURFACE_SAMPLE_RESOLUTION: usize = 32;

/// A category (or instance) shape model in shape space.
pub trait ShapePrior: Sync {
    /// Size of the latent code (0 for a fixed shape).
    fn latent_dim(&self) -> usize;

    /// SDF at `points` for code `z`.
    fn sdf(&self, z: &[f32], points: &[[f32; 3]]) -> Vec<f32>;

    /// SDF and its gradient in the point.
    fn sdf_grad(&self, z: &[f32], points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>);

    /// SDF, gradient in the point and gradient in the code (`points.len()` rows of
    /// [`ShapePrior::latent_dim`], row-major).
    fn sdf_grad_latent(
        &self,
        z: &[f32],
        points: &[[f32; 3]],
    ) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>);

    /// At most `n` points of the zero level set at code `z` with outward normals, spread over
    /// the surface (vertices of a coarse marching-cubes extraction, evenly thinned;
    /// deterministic). Empty when the surface does not cross the shape-space box.
    fn surface_samples(&self, z: &[f32], n: usize) -> Vec<SurfaceSample> {
        extract_samples(self, z, n)
    }

    /// `samples` (of another code's surface) moved onto the zero level set at code `z` by
    /// [`PROJECTION_STEPS`] Newton steps along the gradient, with the normals at the result:
    /// the surface of a nearby shape for a fraction of an extraction.
    fn project_samples(&self, z: &[f32], samples: &[SurfaceSample]) -> Vec<SurfaceSample> {
        let mut pts: Vec<[f32; 3]> = samples.iter().map(|s| s.point).collect();
        let mut grads = Vec::new();
        for step in 0..=PROJECTION_STEPS {
            let (d, g) = self.sdf_grad(z, &pts);
            if step == PROJECTION_STEPS {
                grads = g;
                break;
            }
            for ((p, d), g) in pts.iter_mut().zip(&d).zip(&g) {
                let g2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
                if d.is_finite() && g2 > 1e-8 {
                    let k = (d / g2).clamp(-0.1, 0.1);
                    for a in 0..3 {
                        p[a] -= k * g[a];
                    }
                }
            }
        }
        with_normals(pts, grads)
    }
}

/// Newton steps of [`ShapePrior::project_samples`].
pub const PROJECTION_STEPS: usize = 2;

fn with_normals(points: Vec<[f32; 3]>, grads: Vec<[f32; 3]>) -> Vec<SurfaceSample> {
    points
        .into_iter()
        .zip(grads)
        .filter_map(|(point, g)| {
            let norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            (norm.is_finite() && norm > 1e-6 && point.iter().all(|c| c.is_finite()))
                .then(|| SurfaceSample { point, normal: [g[0] / norm, g[1] / norm, g[2] / norm] })
        })
        .collect()
}

/// The default [`ShapePrior::surface_samples`]: a coarse extraction, thinned.
fn extract_samples<P: ShapePrior + ?Sized>(prior: &P, z: &[f32], n: usize) -> Vec<SurfaceSample> {
    {
        let Ok(grid) = Grid::new([-0.5; 3], [0.5; 3], SURFACE_SAMPLE_RESOLUTION) else {
            return Vec::new();
        };
        let values = sparse_values(|p: &[[f32; 3]]| prior.sdf(z, p), &grid, DECODER_LIPSCHITZ);
        let Ok(mesh) = march_values(&grid, &values) else {
            return Vec::new();
        };
        let step = mesh.vertices.len().div_ceil(n.max(1)).max(1);
        let points: Vec<[f32; 3]> = mesh.vertices.iter().step_by(step).copied().collect();
        let (_, grads) = prior.sdf_grad(z, &points);
        with_normals(points, grads)
    }
}

/// One cached surface extraction: the code, the sample count asked for, the samples.
type SurfaceCache = (Vec<f32>, usize, Vec<SurfaceSample>);

/// The trained DIF-Decoder as a prior.
#[derive(Debug, Clone)]
pub struct DifPrior {
    dif: DifWeights,
    /// The last [`ShapePrior::surface_samples`] result (an extraction costs ~0.1 s; the
    /// estimator asks for the mean code's surface on every cloud). Shared by clones.
    surface: std::sync::Arc<std::sync::Mutex<Option<SurfaceCache>>>,
}

impl DifPrior {
    /// The prior of a model's decoder.
    pub fn new(dif: &DifWeights) -> Self {
        Self { dif: dif.clone(), surface: Default::default() }
    }

    fn decoder(&self, z: &[f32]) -> Option<crate::nn::decoder::Decoder> {
        self.dif.decoder(z).ok()
    }
}

impl ShapePrior for DifPrior {
    fn latent_dim(&self) -> usize {
        self.dif.latent_dim
    }

    fn sdf(&self, z: &[f32], points: &[[f32; 3]]) -> Vec<f32> {
        match self.decoder(z) {
            Some(d) => d.sdf_many(points),
            None => vec![f32::NAN; points.len()],
        }
    }

    fn sdf_grad(&self, z: &[f32], points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        match self.decoder(z) {
            Some(d) => d.sdf_gradient_many(points),
            None => (vec![f32::NAN; points.len()], vec![[f32::NAN; 3]; points.len()]),
        }
    }

    fn sdf_grad_latent(
        &self,
        z: &[f32],
        points: &[[f32; 3]],
    ) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>) {
        match self.decoder(z) {
            Some(d) => d.sdf_gradient_latent_many(points),
            None => (
                vec![f32::NAN; points.len()],
                vec![[f32::NAN; 3]; points.len()],
                vec![f32::NAN; points.len() * self.dif.latent_dim],
            ),
        }
    }

    fn surface_samples(&self, z: &[f32], n: usize) -> Vec<SurfaceSample> {
        let hit = |c: &Option<SurfaceCache>| {
            c.as_ref().filter(|(cz, cn, _)| cz.as_slice() == z && *cn == n).map(|c| c.2.clone())
        };
        if let Ok(cache) = self.surface.lock()
            && let Some(s) = hit(&cache)
        {
            return s;
        }
        let samples = extract_samples(self, z, n);
        if let Ok(mut cache) = self.surface.lock() {
            *cache = Some((z.to_vec(), n, samples.clone()));
        }
        samples
    }
}

/// A fixed, known shape (object frame in metres, divided by its size) as a prior.
#[derive(Debug, Clone)]
pub struct ExactPrior {
    shape: GeneratedShape,
    size: f32,
}

impl ExactPrior {
    /// The prior of a generated instance.
    pub fn new(shape: GeneratedShape) -> Self {
        let size = shape.size();
        Self { shape, size }
    }
}

impl ShapePrior for ExactPrior {
    fn latent_dim(&self) -> usize {
        0
    }

    fn sdf(&self, _z: &[f32], points: &[[f32; 3]]) -> Vec<f32> {
        let s = self.size;
        points.iter().map(|p| self.shape.distance(&(Vec3::new(p[0], p[1], p[2]) * s)) / s).collect()
    }

    fn sdf_grad(&self, _z: &[f32], points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        let s = self.size;
        points
            .iter()
            .map(|p| {
                let (d, g) = self.shape.distance_gradient(&(Vec3::new(p[0], p[1], p[2]) * s));
                (d / s, [g.x, g.y, g.z])
            })
            .unzip()
    }

    fn sdf_grad_latent(
        &self,
        z: &[f32],
        points: &[[f32; 3]],
    ) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>) {
        let (d, g) = self.sdf_grad(z, points);
        (d, g, Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::decoder::FloatMlp;
    use crate::nn::decoder::tests::layer;
    use crate::nn::{Activation, ActivationKind};

    /// Agreement of the reverse-mode gradients with central differences.
    const GRADIENT_TOLERANCE: f32 = 2e-3;

    #[test]
    fn reverse_mode_gradients_match_finite_differences() {
        let act = Activation { kind: ActivationKind::Sine, w0: 30.0, beta: 100.0 };
        let l = 4;
        let dif = DifWeights {
            latent_dim: l,
            template: FloatMlp { layers: vec![layer(3, 16, 1), layer(16, 1, 2)], activation: act },
            deform: FloatMlp {
                layers: vec![layer(3 + l, 16, 3), layer(16, 3, 4)],
                activation: act,
            },
            deform_cond: Vec::new(),
            level: None,
        };
        let prior = DifPrior::new(&dif);
        let z = vec![0.1, -0.2, 0.05, 0.3];
        let p = [[0.1f32, -0.05, 0.2]];
        let (s, gx, gz) = prior.sdf_grad_latent(&z, &p);
        let (s2, gx2) = prior.sdf_grad(&z, &p);
        assert!((s[0] - s2[0]).abs() < 1e-5);
        for k in 0..3 {
            assert!((gx[0][k] - gx2[0][k]).abs() < GRADIENT_TOLERANCE * (1.0 + gx2[0][k].abs()));
        }
        let h = 1e-3f32;
        for j in 0..l {
            let (mut zp, mut zm) = (z.clone(), z.clone());
            zp[j] += h;
            zm[j] -= h;
            let fd = (prior.sdf(&zp, &p)[0] - prior.sdf(&zm, &p)[0]) / (2.0 * h);
            assert!(
                (fd - gz[j]).abs() < GRADIENT_TOLERANCE * (1.0 + fd.abs()),
                "{j}: {fd} {}",
                gz[j]
            );
        }
    }
}
