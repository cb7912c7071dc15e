//! Test-time latent fitting (auto-decoder inference): the networks stay frozen and only the code z
//! of a new shape moves, by Adam on the SDF loss plus the latent regulariser of training.
//!
//! Two targets: dense samples of a known shape ([`FitTarget::Dense`]: surface, near and uniform
//! points with ground-truth SDF, as in training, and the surface points' normals, which
//! [`FitConfig::normal_weight`] can fit too), or only the surface points of a partial cloud
//! ([`FitTarget::Surface`]: sdf = 0 there). The gradient with respect to z comes from burn's
//! autodiff (through the forward-mode input gradient for the normal term); the update is a
//! hand-written Adam over the L numbers of the code. [`FrozenDecoder::fit_aligned`] also pulls
//! a dense target's map onto another instance's in template space (a diagnostic of the
//! correspondence, docs/MEASUREMENTS.md issue 4, "Fits aligned to the source").

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use kiddo::SquaredEuclidean;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::deform_net::{DeformNet, dif_sdf};
use super::io::ShapeModel;
use super::tangent::{Mlp, points3, values};
use super::template_net::TemplateNet;
use super::{NnError, Result};
use crate::samples::ShapeSamples;

/// What the code is fitted to.
#[derive(Debug, Clone, Copy)]
pub enum FitTarget<'a> {
    /// Dense samples with ground-truth SDF.
    Dense(&'a ShapeSamples),
    /// Surface points only (a partial cloud in shape space).
    Surface(&'a [[f32; 3]]),
}

/// Latent fitting parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// Adam steps.
    pub steps: usize,
    /// Adam learning rate on z.
    pub lr: f32,
    /// Points per step.
    pub points_per_step: usize,
    /// Weight of the clamped L1 SDF term (training's).
    pub sdf_weight: f32,
    /// Weight of mean(z^2) (training's).
    pub latent_weight: f32,
    /// Weight of training's normal term, 1 - cos(grad sdf, n), on a quarter as many of a dense
    /// target's surface points a step (0: none, the SDF alone, as before 2026-12-25). A bowl's
    /// floor and underside are a few millimetres apart with opposite normals, and the SDF alone
    /// fits some thin bowls with the floor where the template's underside is (docs/MEASUREMENTS.md
    /// issue 4, "The normals in the latent fit"). Ignored for a [`FitTarget::Surface`].
    #[serde(default)]
    pub normal_weight: f32,
    /// Where a dense target's extremes should land in template space (`None` by default):
    /// the squared distance of the mean template height x_z + D_z of its topmost surface points
    /// (within [`super::train::EXTREME_BAND`] of its highest) to `top`, and of its lowest to
    /// `bottom`, weighted. Ignored for a [`FitTarget::Surface`].
    #[serde(default)]
    pub extremes: Option<ExtremeTarget>,
    /// Weight of the alignment to a reference instance in template space
    /// ([`FrozenDecoder::fit_aligned`]): the two-sided Chamfer (squared distances) between
    /// [`ALIGN_POINTS`] of a dense target's surface points mapped by the code and the
    /// reference's mapped points (0: none, the default). Ignored without a reference and for a
    /// [`FitTarget::Surface`].
    #[serde(default)]
    pub align_weight: f32,
    /// Weight of the shape-space normals in the alignment's nearest-point searches (0: the
    /// positions alone, the default): a search key is the mapped point and this times the
    /// normal, so that with 0.1 opposite normals cost 0.04 of squared distance and a thin wall's
    /// inner face does not take the reference's outer face for its nearest.
    #[serde(default)]
    pub align_facing: f32,
    /// SDF clamp.
    pub clamp: f32,
    /// Seed of the point sampling.
    pub seed: u64,
}

/// Template heights a fit pulls a dense target's top and bottom to ([`FitConfig::extremes`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtremeTarget {
    /// Weight of the two squared distances.
    pub weight: f32,
    /// Template height of the top.
    pub top: f32,
    /// Template height of the bottom, if it is pulled too.
    pub bottom: Option<f32>,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            steps: 200,
            lr: 5e-3,
            points_per_step: 1024,
            sdf_weight: 3000.0,
            latent_weight: 1e4,
            normal_weight: 0.0,
            extremes: None,
            align_weight: 0.0,
            align_facing: 0.0,
            clamp: 0.5,
            seed: 0,
        }
    }
}

impl FitConfig {
    /// The defaults with the SDF clamp and the SDF, normal and latent weights `model` was
    /// trained with (so the code sees the same balance between data and prior as in training;
    /// the normal term acts on dense targets only).
    pub fn for_model(model: &ShapeModel) -> Self {
        let mut cfg = Self::default();
        if let Some(t) = &model.config.train {
            cfg.sdf_weight = t.weights.sdf;
            cfg.latent_weight = t.weights.latent;
            cfg.normal_weight = t.weights.normal;
            cfg.clamp = t.clamp;
        }
        cfg
    }
}

/// Top and bottom points a fit step takes for [`FitConfig::extremes`].
const EXTREME_FIT_POINTS: usize = 64;

/// Target surface points (and reference points) a fit step takes for
/// [`FitConfig::align_weight`].
pub const ALIGN_POINTS: usize = 512;

/// Target surface points (the first) whose maps a fit step searches for the reference points'
/// nearest ([`FitConfig::align_weight`]).
const ALIGN_TARGET_POINTS: usize = 4000;

/// A kd-tree over an aligned fit's mapped points: their positions alone, or with their
/// shape-space normals weighted by [`FitConfig::align_facing`] (a search key is the point, then
/// that weight times the normal). Also the training's pair-alignment searches
/// ([`super::train::LossWeights::pair_alignment`]).
pub(crate) enum AlignTree {
    Positions(kiddo::ImmutableKdTree<f32, 3>),
    Facing(kiddo::ImmutableKdTree<f32, 6>, f32),
}

impl AlignTree {
    /// A tree over `points`, with `normals` (one a point) when `facing` > 0.
    pub(crate) fn new(points: &[[f32; 3]], normals: &[[f32; 3]], facing: f32) -> Result<Self> {
        let err = |e: String| NnError::Data(format!("kd-tree of an aligned fit's map: {e}"));
        if facing > 0.0 {
            let keys: Vec<[f32; 6]> =
                points.iter().zip(normals).map(|(p, n)| facing_key(p, n, facing)).collect();
            kiddo::ImmutableKdTree::new_from_slice(&keys)
                .map(|t| Self::Facing(t, facing))
                .map_err(|e| err(format!("{e:?}")))
        } else {
            kiddo::ImmutableKdTree::new_from_slice(points)
                .map(Self::Positions)
                .map_err(|e| err(format!("{e:?}")))
        }
    }

    /// The weight of the normals in the keys (0 for positions alone).
    fn facing(&self) -> f32 {
        match self {
            Self::Positions(_) => 0.0,
            Self::Facing(_, f) => *f,
        }
    }

    /// The index of the point nearest to `p`, whose normal is `n`.
    pub(crate) fn nearest(&self, p: &[f32; 3], n: &[f32; 3]) -> usize {
        let nearest = match self {
            Self::Positions(t) => t.query(p).nearest_one::<SquaredEuclidean<f32>>().execute(),
            Self::Facing(t, f) => {
                t.query(&facing_key(p, n, *f)).nearest_one::<SquaredEuclidean<f32>>().execute()
            }
        };
        nearest.item as usize
    }
}

/// An aligned fit's reference: another instance's template-space points, their shape-space
/// normals (empty unless the searches weigh them) and a tree over them.
struct AlignReference<'a> {
    points: &'a [[f32; 3]],
    normals: &'a [[f32; 3]],
    tree: AlignTree,
}

/// An aligned fit's search key of a point `p` with normal `n` ([`AlignTree::Facing`]).
fn facing_key(p: &[f32; 3], n: &[f32; 3], facing: f32) -> [f32; 6] {
    [p[0], p[1], p[2], facing * n[0], facing * n[1], facing * n[2]]
}

/// The normal of surface sample `k` (zero for samples without normals, which only a fit with
/// [`FitConfig::align_facing`] 0 accepts).
fn normal_of(normals: &[[f32; 3]], k: usize) -> &[f32; 3] {
    normals.get(k).unwrap_or(&[0.0; 3])
}

/// Frozen burn copies of a model's networks.
pub struct FrozenDecoder {
    template: TemplateNet,
    deform: DeformNet,
    device: Device,
    latent_dim: usize,
    init: Vec<f32>,
}

impl FrozenDecoder {
    /// Burn copies (no parameter gradients) of `model`'s DIF-Decoder on the flex device.
    pub fn new(model: &ShapeModel) -> Self {
        let device = Device::flex().autodiff();
        let dif = &model.dif;
        let template = TemplateNet {
            mlp: Mlp::from_folded(&dif.template.layers, dif.template.activation, &device),
        }
        .no_grad();
        let deform = DeformNet::from_float(dif, &device).no_grad();
        let l = dif.latent_dim;
        // Start from the mean training code (zero without codes).
        let mut init = vec![0.0f32; l];
        for z in &model.latents {
            for (m, v) in init.iter_mut().zip(z) {
                *m += v / model.latents.len() as f32;
            }
        }
        Self { template, deform, device, latent_dim: l, init }
    }

    /// Starts later fits from `z` (e.g. the encoder's code) instead of the mean training code.
    pub fn set_initial(&mut self, z: &[f32]) {
        if z.len() == self.latent_dim {
            self.init = z.to_vec();
        }
    }

    /// Fits a code to `target`; returns it and the final loss.
    pub fn fit(&self, target: FitTarget<'_>, cfg: &FitConfig) -> Result<(Vec<f32>, f32)> {
        self.fit_aligned(target, cfg, &[], &[])
    }

    /// [`FrozenDecoder::fit`], with a dense target's mapped surface also pulled onto
    /// `reference` (another instance's surface points in template space) with
    /// [`FitConfig::align_weight`]: the template-space Chamfer distance between the two, so
    /// that the target's map lands where the reference's does (where both instances share a
    /// surface), not only anywhere on the template's surface. `reference_normals` are the
    /// reference points' shape-space normals, which the searches weigh with
    /// [`FitConfig::align_facing`] (needed only when that is above 0).
    pub fn fit_aligned(
        &self,
        target: FitTarget<'_>,
        cfg: &FitConfig,
        reference: &[[f32; 3]],
        reference_normals: &[[f32; 3]],
    ) -> Result<(Vec<f32>, f32)> {
        let (pts, gt): (Vec<[f32; 3]>, Vec<f32>) = match target {
            FitTarget::Dense(s) => {
                let mut p = s.surface.clone();
                let mut g = vec![0.0; p.len()];
                p.extend_from_slice(&s.near);
                g.extend_from_slice(&s.near_sdf);
                p.extend_from_slice(&s.uniform);
                g.extend_from_slice(&s.uniform_sdf);
                (p, g)
            }
            FitTarget::Surface(c) => (c.to_vec(), vec![0.0; c.len()]),
        };
        if pts.is_empty() {
            return Err(NnError::Cloud("no points to fit a latent code to".into()));
        }
        if pts.iter().any(|p| p.iter().any(|v| !v.is_finite())) || gt.iter().any(|v| !v.is_finite())
        {
            return Err(NnError::Cloud("a fitting point or SDF value is not finite".into()));
        }
        let l = self.latent_dim;
        let n = cfg.points_per_step.clamp(1, pts.len().max(1) * 4);
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let extremes = match (target, cfg.extremes) {
            (FitTarget::Dense(samples), Some(e)) if e.weight > 0.0 => {
                // Both bands hold a point whenever the target has a surface point.
                let bands = super::train::extreme_points(samples);
                bands.iter().all(|b| !b.is_empty()).then_some((bands, e))
            }
            _ => None,
        };
        let align = match target {
            FitTarget::Dense(samples)
                if cfg.align_weight > 0.0
                    && !reference.is_empty()
                    && !samples.surface.is_empty() =>
            {
                let f = cfg.align_facing;
                if f > 0.0
                    && (reference_normals.len() != reference.len()
                        || samples.normals.len() != samples.surface.len())
                {
                    return Err(NnError::Data(format!(
                        "the aligned fit weighs normals (align_facing {f}) but has {} reference \
                         normals for {} points and {} target normals for {}: give one normal \
                         per point, or align_facing 0",
                        reference_normals.len(),
                        reference.len(),
                        samples.normals.len(),
                        samples.surface.len()
                    )));
                }
                let tree = AlignTree::new(reference, reference_normals, f)?;
                Some((
                    samples,
                    AlignReference { points: reference, normals: reference_normals, tree },
                ))
            }
            _ => None,
        };
        let mut z = self.init.clone();
        let (mut m1, mut m2) = (vec![0.0f32; l], vec![0.0f32; l]);
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let mut last = f32::NAN;
        for step in 0..cfg.steps {
            let mut x = Vec::with_capacity(n * 3);
            let mut g = Vec::with_capacity(n);
            for _ in 0..n {
                let k = rng.random_range(0..pts.len());
                x.extend_from_slice(&pts[k]);
                g.push(gt[k]);
            }
            let zt = Tensor::<2>::from_data(TensorData::new(z.clone(), [1, l]), &self.device)
                .require_grad();
            let xt = Tensor::<2>::from_data(TensorData::new(x, [n, 3]), &self.device);
            let gtt = Tensor::<2>::from_data(TensorData::new(g, [n, 1]), &self.device);
            let sdf = dif_sdf(&self.template, &self.deform, xt, zt.clone().repeat_dim(0, n));
            let c = cfg.clamp;
            let mut loss =
                (sdf.clamp(-c, c) - gtt.clamp(-c, c)).abs().mean().mul_scalar(cfg.sdf_weight)
                    + zt.clone().square().mean().mul_scalar(cfg.latent_weight);
            if let FitTarget::Dense(samples) = target
                && cfg.normal_weight > 0.0
                && let Some(normal) = self.normal_term(samples, &zt, (n / 4).max(1), &mut rng)
            {
                loss = loss + normal.mul_scalar(cfg.normal_weight);
            }
            if let (FitTarget::Dense(samples), Some((bands, e))) = (target, &extremes) {
                // The mean template height of EXTREME_FIT_POINTS random points of a band.
                let mut height = |band: &[usize]| {
                    let m = EXTREME_FIT_POINTS;
                    let mut x = Vec::with_capacity(m * 3);
                    for _ in 0..m {
                        x.extend_from_slice(
                            &samples.surface[band[rng.random_range(0..band.len())]],
                        );
                    }
                    let x = Tensor::<2>::from_data(TensorData::new(x, [m, 3]), &self.device);
                    let dx = self.deform.forward(x.clone(), zt.clone().repeat_dim(0, m));
                    (x + dx).narrow(1, 2, 1).mean()
                };
                let [top, bottom] = bands;
                let mut pull = height(top).sub_scalar(e.top).square();
                if let Some(b) = e.bottom {
                    pull = pull + height(bottom).sub_scalar(b).square();
                }
                loss = loss + pull.mul_scalar(e.weight);
            }
            if let Some((samples, reference)) = &align {
                let term = self.align_term(samples, reference, &zt, &mut rng)?;
                loss = loss + term.mul_scalar(cfg.align_weight);
            }
            last = values(loss.clone())?.first().copied().unwrap_or(f32::NAN);
            if !last.is_finite() {
                return Err(NnError::Diverged { step, loss: last });
            }
            let grads = loss.backward();
            let grad = zt.grad(&grads).map(values).transpose()?.unwrap_or_else(|| vec![0.0; l]);
            let t = (step + 1) as i32;
            for i in 0..l {
                m1[i] = b1 * m1[i] + (1.0 - b1) * grad[i];
                m2[i] = b2 * m2[i] + (1.0 - b2) * grad[i] * grad[i];
                let mh = m1[i] / (1.0 - b1.powi(t));
                let vh = m2[i] / (1.0 - b2.powi(t));
                z[i] -= cfg.lr * mh / (vh.sqrt() + eps);
            }
        }
        Ok((z, last))
    }

    /// The template-space Chamfer term of [`FrozenDecoder::fit_aligned`]: [`ALIGN_POINTS`]
    /// random surface points of `samples` mapped by `z` (`[1, L]`, tracked), each to its
    /// nearest `reference` point, and as many random reference points each to its nearest
    /// among the first [`ALIGN_TARGET_POINTS`] surface points mapped; the mean squared
    /// distances of both, summed. The searches weigh the normals as the reference's tree does
    /// ([`FitConfig::align_facing`]).
    fn align_term(
        &self,
        samples: &ShapeSamples,
        reference: &AlignReference<'_>,
        z: &Tensor<2>,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor<1>> {
        let m = ALIGN_POINTS;
        let mut x = Vec::with_capacity(m * 3);
        let mut normals = Vec::with_capacity(m);
        for _ in 0..m {
            let k = rng.random_range(0..samples.surface.len());
            x.extend_from_slice(&samples.surface[k]);
            normals.push(normal_of(&samples.normals, k));
        }
        let x = Tensor::<2>::from_data(TensorData::new(x, [m, 3]), &self.device);
        let dx = self.deform.forward(x.clone(), z.clone().repeat_dim(0, m));
        let mapped = x + dx;
        // Target -> reference: each mapped point's nearest reference point.
        let mut near = Vec::with_capacity(m * 3);
        for (p, n) in points3(mapped.clone())?.iter().zip(normals) {
            near.extend_from_slice(&reference.points[reference.tree.nearest(p, n)]);
        }
        let near = Tensor::<2>::from_data(TensorData::new(near, [m, 3]), &self.device);
        // Reference -> target: random reference points, each to its nearest among the
        // target's first ALIGN_TARGET_POINTS surface points mapped (untracked), then that
        // point mapped again, tracked.
        let dense = &samples.surface[..ALIGN_TARGET_POINTS.min(samples.surface.len())];
        let xd: Vec<f32> = dense.iter().flatten().copied().collect();
        let xd = Tensor::<2>::from_data(TensorData::new(xd, [dense.len(), 3]), &self.device);
        let zd = z.clone().detach().repeat_dim(0, dense.len());
        let all = points3(xd.clone() + self.deform.forward(xd, zd))?;
        let all_normals = &samples.normals[..dense.len().min(samples.normals.len())];
        let all_tree = AlignTree::new(&all, all_normals, reference.tree.facing())?;
        let (mut q, mut xb) = (Vec::with_capacity(m * 3), Vec::with_capacity(m * 3));
        for _ in 0..m {
            let r = rng.random_range(0..reference.points.len());
            let nearest = all_tree.nearest(&reference.points[r], normal_of(reference.normals, r));
            q.extend_from_slice(&reference.points[r]);
            xb.extend_from_slice(&dense[nearest]);
        }
        let xb = Tensor::<2>::from_data(TensorData::new(xb, [m, 3]), &self.device);
        let back = xb.clone() + self.deform.forward(xb, z.clone().repeat_dim(0, m));
        let q = Tensor::<2>::from_data(TensorData::new(q, [m, 3]), &self.device);
        let forward = (mapped - near).square().sum_dim(1).mean();
        let backward = (back - q).square().sum_dim(1).mean();
        Ok(forward + backward)
    }

    /// Training's normal term, mean(1 - cos(grad sdf, n)), at `m` random surface points of
    /// `samples` with their normals, for the code `z` (`[1, L]`, tracked): the SDF's input
    /// gradient by forward-mode tangents ([`super::deform_net::dif_eval`]), so that the backward
    /// pass reaches the code through it. `None` when no surface point has a normal.
    fn normal_term(
        &self,
        samples: &ShapeSamples,
        z: &Tensor<2>,
        m: usize,
        rng: &mut ChaCha8Rng,
    ) -> Option<Tensor<1>> {
        let count = samples.surface.len().min(samples.normals.len());
        if count == 0 {
            return None;
        }
        let (mut x, mut normals) = (Vec::with_capacity(m * 3), Vec::with_capacity(m * 3));
        for _ in 0..m {
            let k = rng.random_range(0..count);
            x.extend_from_slice(&samples.surface[k]);
            normals.extend_from_slice(&samples.normals[k]);
        }
        let x = Tensor::<2>::from_data(TensorData::new(x, [m, 3]), &self.device);
        let normals = Tensor::<2>::from_data(TensorData::new(normals, [m, 3]), &self.device);
        let z = z.clone().repeat_dim(0, m);
        let eval = super::deform_net::dif_eval(&self.template, &self.deform, x, z);
        Some(super::train::cosine(eval.gradient, normals).neg().add_scalar(1.0).mean())
    }
}
