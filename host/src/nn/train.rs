//! Training: the DIF-Decoder as an auto-decoder over a category's training shapes (one latent
//! code per shape, trained jointly with the networks), then the Shape Encoder on partial views
//! of the same shapes, regressing the fitted codes.
//!
//! # Losses (REFERENCE weights) and how each derivative is obtained
//!
//! Per step, `shapes_per_step` shapes, each contributing surface points (with normals), near
//! points and uniform points (both with ground-truth SDF):
//! - SDF, x3000: |clamp(pred) - clamp(gt)| on all points (gt = 0 on the surface). No derivative.
//! - off-surface, x500: exp(-100 |pred|) on the uniform points farther than 0.02 from the surface
//!   (so it never fights the ground truth). No derivative.
//! - normal, x100: 1 - cos(grad sdf, n) on the surface. Exact gradient by forward tangents.
//! - eikonal, x50: | |grad sdf| - 1 | on all points. Exact, tangents.
//! - template normal consistency, x100 (bowl 30, measured: `cli::train`): 1 - cos(grad
//!   T(x + dx), n) on the surface. Exact, tangents through Template-Net.
//! - deformation smoothness, x5 (bowl 4): sum over the three components of D of the norm of their
//!   gradient with respect to x (DIF-Net's form), on all points. Exact, tangents through
//!   Deform-Net.
//! - template eikonal, x0 (off; `--template-eikonal-weight`): | |grad T(x + dx)| - 1 | on all
//!   points, the template a distance field too. Measured on the bowl at x50: part agreement
//!   0.891 -> 0.819 (MEASUREMENTS.md issue 4), so off. Exact, the same tangents.
//! - latent: mean(z^2) over the codes of the step (codes start at N(0, 0.01^2), DIF-Net's
//!   initialisation), x1e4. REFERENCE weighs it x1e6 for a 128-d code behind a hypernetwork;
//!   with the concatenated latent and CPU-sized runs that prior wins: at 2.5e5 (REFERENCE's
//!   balance rescaled to 32-d) the codes of a 300-step mug run shrank to 0.003 rms, below their
//!   initialisation, and carried no shape; at 1e4 (with the latent learning-rate scale 10 and
//!   Adam 5e-4) they grow to ~0.03 rms and the 300-step SDF error fell from 0.036 to 0.008.
//!
//! With [`GradientMethod::FiniteDifference`] the normal and eikonal terms use central differences
//! of the full decoder instead (six more forward passes), for the comparison in MEASUREMENTS.md.
//!
//! The encoder's partial views are simulated from the surface samples: a view direction (azimuth
//! 0-360 deg, elevation 5-55 deg, REFERENCE's camera ranges) keeps the points whose normal faces
//! the camera and that are not hidden behind nearer points (an orthographic point z-buffer). The
//! augmentation is REFERENCE's: jitter sigma 0.001 clipped at 0.005, tilts within +-7.5 deg about
//! x and y, yaw sigma 30 deg clipped at 22.5 deg, translation sigma 0.01 clipped at 0.05.

use std::time::Instant;

use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::decoder::{DifWeights, FloatMlp};
use super::deform_net::{DeformNet, DeformNetConfig, dif_eval, dif_sdf};
use super::encoder::{EncoderConfig, ShapeEncoder, subsample};
use super::fit::AlignTree;
use super::io::{ModelConfig, ShapeModel};
use super::tangent::{points3, values};
use super::template_net::{TemplateNet, TemplateNetConfig};
use super::{NnError, Result};
use crate::samples::ShapeSamples;

/// Loss weights (REFERENCE's by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Clamped L1 SDF.
    pub sdf: f32,
    /// exp(-100 |sdf|) on uniform points off the surface.
    pub off_surface: f32,
    /// 1 - cos(grad sdf, n) on the surface.
    pub normal: f32,
    /// | |grad sdf| - 1 |.
    pub eikonal: f32,
    /// mean(z^2) of the step's codes.
    pub latent: f32,
    /// 1 - cos(grad T(x + dx), n) on the surface.
    pub template_normal: f32,
    /// Norm of the Jacobian of D.
    pub deform_smooth: f32,
    /// | |grad T(x + D)| - 1 |: the template a distance field too, so that the deformation
    /// keeps distances across a surface (0 before 2026-12-23: REFERENCE has no such term).
    #[serde(default)]
    pub template_eikonal: f32,
    /// The gradient norm the template eikonal term asks of T (1: a distance field; below 1,
    /// a template whose thin walls are thicker than the instances', by its inverse).
    #[serde(default = "unit")]
    pub template_eikonal_target: f32,
    /// mean |D(z, x)|^2: how far the deformation moves a point (0 by default, REFERENCE has
    /// no such term), against instances sliding their faces along the template differently.
    #[serde(default)]
    pub deform_offset: f32,
    /// Another template normal weight for the run's first steps (`None` by default: one weight
    /// throughout, as REFERENCE).
    #[serde(default)]
    pub template_normal_early: Option<EarlyWeight>,
    /// The spread over a step's shapes of where their extremes land in template space: the
    /// variance of each shape's mean template height x_z + D_z over its topmost surface points,
    /// and over its lowest ([`EXTREME_BAND`]); 0 by default (REFERENCE has no such term).
    /// Against instances whose rims (and bottoms) land at different template heights.
    #[serde(default)]
    pub extreme_consistency: f32,
    /// Two training shapes' maps landing on each other: for each of a step's shapes and the
    /// next one (cyclically), the two-sided template-space Chamfer distance (squared) between
    /// their mapped surfaces, each point's nearest among [`PAIR_DENSE_POINTS`] of the other's
    /// (untracked); 0 by default (REFERENCE has no such term). The training form of the
    /// evaluation's `FitConfig::align_weight`, so that the codes' maps are aligned by the model
    /// rather than by a fit per pair.
    #[serde(default)]
    pub pair_alignment: f32,
}

/// Surface samples per shape per step that [`LossWeights::pair_alignment`] maps (untracked) for
/// the nearest-point searches.
pub const PAIR_DENSE_POINTS: usize = 2048;

/// Weight of the shape-space normal in [`LossWeights::pair_alignment`]'s nearest-point
/// searches (a search key is the mapped point and this times the normal): opposite normals
/// then cost 4 x 0.1^2 = 0.04 of squared distance, so a thin wall's inner face does not take
/// the other shape's outer face for its nearest.
const PAIR_FACING_SCALE: f32 = 0.1;

/// Shape-space band below a shape's highest surface sample (above its lowest) whose points are
/// its top (bottom) for [`LossWeights::extreme_consistency`].
pub const EXTREME_BAND: f32 = 0.01;

/// Top and bottom points per shape per step of [`LossWeights::extreme_consistency`].
const EXTREME_POINTS: usize = 16;

/// A weight that holds for the first `until` fraction of the decoder's steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EarlyWeight {
    /// The weight.
    pub weight: f32,
    /// Fraction of the steps, in [0, 1].
    pub until: f32,
}

impl LossWeights {
    /// The template normal weight at `frac` of the run (in [0, 1)).
    pub fn template_normal_at(&self, frac: f32) -> f32 {
        match self.template_normal_early {
            Some(e) if frac < e.until => e.weight,
            _ => self.template_normal,
        }
    }
}

fn unit() -> f32 {
    1.0
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            sdf: 3000.0,
            off_surface: 500.0,
            normal: 100.0,
            eikonal: 50.0,
            latent: 1e4,
            template_normal: 100.0,
            deform_smooth: 5.0,
            template_eikonal: 0.0,
            template_eikonal_target: 1.0,
            deform_offset: 0.0,
            template_normal_early: None,
            extreme_consistency: 0.0,
            pair_alignment: 0.0,
        }
    }
}

/// How the input gradient of the SDF is obtained for the normal and eikonal terms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GradientMethod {
    /// Exact, forward-mode tangents.
    Tangent,
    /// Central finite differences with step `h` (shape-space units).
    FiniteDifference {
        /// Step.
        h: f32,
    },
}

/// Training hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Seed of every random choice (initialisation, batches, views, augmentation).
    pub seed: u64,
    /// DIF-Decoder optimisation steps.
    pub steps: usize,
    /// Shapes per step.
    pub shapes_per_step: usize,
    /// Surface points per shape per step.
    pub surface_per_shape: usize,
    /// Near points per shape per step.
    pub near_per_shape: usize,
    /// Uniform points per shape per step.
    pub uniform_per_shape: usize,
    /// Adam learning rate of the networks.
    pub lr: f64,
    /// The codes are trained as `z / latent_lr_scale`, so Adam moves them `latent_lr_scale`
    /// times faster than the weights (each code only moves when its shape is in the batch).
    pub latent_lr_scale: f32,
    /// The learning rate is halved at these fractions of the run.
    pub lr_halve_at: Vec<f32>,
    /// SDF clamp (shape-space units).
    pub clamp: f32,
    /// Loss weights.
    pub weights: LossWeights,
    /// Gradient method of the normal and eikonal terms.
    pub gradient: GradientMethod,
    /// Encoder optimisation steps (0: no encoder).
    pub encoder_steps: usize,
    /// Clouds per encoder step.
    pub encoder_batch: usize,
    /// Encoder Adam learning rate.
    pub encoder_lr: f64,
    /// Loss curve sampling: one point every this many steps.
    pub log_every: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            steps: 2400,
            shapes_per_step: 12,
            surface_per_shape: 192,
            near_per_shape: 96,
            uniform_per_shape: 96,
            lr: 5e-4,
            latent_lr_scale: 10.0,
            lr_halve_at: vec![0.6, 0.85],
            clamp: 0.5,
            weights: LossWeights::default(),
            gradient: GradientMethod::Tangent,
            encoder_steps: 1500,
            encoder_batch: 16,
            encoder_lr: 1e-3,
            log_every: 50,
        }
    }
}

impl TrainConfig {
    /// A few-minute configuration for smoke runs (`--quick`).
    pub fn quick() -> Self {
        Self { steps: 300, encoder_steps: 150, log_every: 10, ..Self::default() }
    }

    fn lr_at(&self, base: f64, step: usize, steps: usize) -> f64 {
        let frac = step as f32 / steps.max(1) as f32;
        let halvings = self.lr_halve_at.iter().filter(|&&f| frac >= f).count();
        base * 0.5f64.powi(halvings as i32)
    }
}

/// One point of a loss curve (weighted terms).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    /// Step.
    pub step: usize,
    /// Total weighted loss.
    pub total: f32,
    /// Weighted terms: sdf, off_surface, normal, eikonal, latent, template_normal, deform_smooth
    /// (the encoder curve uses `sdf` for its L1 x100).
    pub terms: [f32; 7],
    /// The weighted terms REFERENCE lacks, summed: template eikonal, deformation offset,
    /// extremes and pair alignment (0 when none is weighted; before 2026-12-25 they were
    /// counted in `eikonal` and `deform_smooth`).
    #[serde(default)]
    pub extra: f32,
}

/// What training did (stored in the model JSON).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Training shapes.
    pub n_shapes: usize,
    /// DIF-Decoder loss curve.
    pub decoder_curve: Vec<LossPoint>,
    /// Encoder loss curve (L1 x100 in `total`).
    pub encoder_curve: Vec<LossPoint>,
    /// Seconds spent on the DIF-Decoder.
    pub decoder_seconds: f64,
    /// Seconds spent on the encoder.
    pub encoder_seconds: f64,
    /// Mean L1 between encoder output and code on fresh views of the training shapes.
    pub encoder_l1: f32,
    /// The command line that produced the model.
    #[serde(default)]
    pub command: String,
}

/// Progress of a training run, for progress bars.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress {
    /// DIF-Decoder step done, with its loss.
    Decoder {
        /// Steps done.
        step: usize,
        /// Of.
        steps: usize,
        /// Loss.
        loss: f32,
    },
    /// Encoder step done.
    Encoder {
        /// Steps done.
        step: usize,
        /// Of.
        steps: usize,
        /// Loss.
        loss: f32,
    },
}

/// The trainable DIF-Decoder: both nets and the training codes.
#[derive(Module, Debug)]
pub struct DifModel {
    /// Template-Net.
    pub template: TemplateNet,
    /// Deform-Net.
    pub deform: DeformNet,
    /// One code per training shape divided by the latent learning-rate scale, `[n_shapes, L]`.
    pub latents: Param<Tensor<2>>,
    /// z = latents * latent_scale.
    #[module(skip)]
    pub latent_scale: f32,
}

impl DifModel {
    /// The codes, `[n_shapes, L]`.
    pub fn codes(&self) -> Tensor<2> {
        self.latents.val().mul_scalar(self.latent_scale)
    }
}

/// Uniform points farther than this from the surface take the off-surface term.
const OFF_SURFACE_MARGIN: f32 = 0.02;
/// exp(-OFF_SURFACE_SHARPNESS |sdf|) (REFERENCE: 100).
const OFF_SURFACE_SHARPNESS: f32 = 100.0;
/// Keeps norms differentiable at zero.
const NORM_EPS: f32 = 1e-12;
/// Standard deviation of the initial codes (DIF-Net).
const LATENT_INIT_STD: f32 = 0.01;

fn validate(shapes: &[ShapeSamples]) -> Result<()> {
    if shapes.is_empty() {
        return Err(NnError::Data("no training shapes".into()));
    }
    for (i, s) in shapes.iter().enumerate() {
        if s.surface.is_empty() || s.surface.len() != s.normals.len() {
            return Err(NnError::Data(format!(
                "shape {i}: {} surface points and {} normals (need as many, at least one)",
                s.surface.len(),
                s.normals.len()
            )));
        }
        if s.near.len() != s.near_sdf.len() || s.uniform.len() != s.uniform_sdf.len() {
            return Err(NnError::Data(format!("shape {i}: points and SDF values differ in count")));
        }
        if s.near.is_empty() || s.uniform.is_empty() {
            return Err(NnError::Data(format!("shape {i}: no near or no uniform points")));
        }
    }
    Ok(())
}

fn tensor2(v: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [rows, cols]), device)
}

pub(crate) fn cosine(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    let dot = (a.clone() * b.clone()).sum_dim(1);
    let na = a.square().sum_dim(1).add_scalar(NORM_EPS).sqrt();
    let nb = b.square().sum_dim(1).add_scalar(NORM_EPS).sqrt();
    dot / (na * nb)
}

/// The batch of one step.
struct Batch {
    x: Tensor<2>,
    /// Shape index of every point.
    idx: Tensor<1, Int>,
    /// Indices of the step's shapes.
    shapes: Tensor<1, Int>,
    gt: Tensor<2>,
    normals: Tensor<2>,
    off_mask: Tensor<2>,
    n_surface: usize,
    n_total: usize,
    /// With [`LossWeights::extreme_consistency`]: each shape's [`EXTREME_POINTS`] top then
    /// [`EXTREME_POINTS`] bottom surface points (`[b * 2 K, 3]`) and their codes' indices.
    extremes: Option<(Tensor<2>, Tensor<1, Int>)>,
    /// With [`LossWeights::pair_alignment`]: the samples its nearest-point searches take.
    pairs: Option<PairSamples>,
}

/// The shape-space samples of [`LossWeights::pair_alignment`] for one step.
struct PairSamples {
    /// Each shape's [`PAIR_DENSE_POINTS`] surface samples, `b * P`, and their normals.
    dense: Vec<[f32; 3]>,
    dense_normals: Vec<[f32; 3]>,
    /// The normals of the batch's surface points, `b * s`.
    surface_normals: Vec<[f32; 3]>,
    /// The nearest points under the model before the step (filled in by [`pair_targets`]).
    targets: Option<PairTargets>,
}

/// The nearest points of [`LossWeights::pair_alignment`] for one step, found under the model
/// before the step (untracked), so that the loss is a plain squared distance.
struct PairTargets {
    /// For every surface point of the batch, its partner's nearest mapped point, `[b * s, 3]`.
    forward: Tensor<2>,
    /// Shape-space points of each shape nearest (mapped) to its partner's random mapped
    /// points, `[b * s, 3]`, with their codes' indices...
    back_x: Tensor<2>,
    back_idx: Tensor<1, Int>,
    /// ...and those partner points, `[b * s, 3]`.
    back_to: Tensor<2>,
}

/// The targets of [`LossWeights::pair_alignment`] for `batch` under `model`: shape `k` of the
/// step is paired with shape `k + 1` (cyclically); each of its surface points takes the nearest
/// of the partner's dense mapped points that faces its way ([`PAIR_FACING_SCALE`]), and as
/// many random points of the partner's take the nearest of shape `k`'s. `None` with fewer than
/// two shapes.
fn pair_targets(
    model: &DifModel,
    batch: &Batch,
    chosen: &[usize],
    pairs: &PairSamples,
    rng: &mut ChaCha8Rng,
) -> Result<Option<PairTargets>> {
    let b = chosen.len();
    let (ns, p) = (batch.n_surface, PAIR_DENSE_POINTS);
    let dense = &pairs.dense;
    let sizes_fit = dense.len() == b * p && pairs.dense_normals.len() == b * p;
    if b < 2 || !sizes_fit || ns % b != 0 || pairs.surface_normals.len() != ns {
        return Ok(None);
    }
    let s = ns / b;
    let device = batch.x.device();
    let codes = model.codes().detach();
    let map = |x: Tensor<2>, idx: Tensor<1, Int>| -> Result<Vec<[f32; 3]>> {
        let z = codes.clone().select(0, idx);
        points3(x.clone() + model.deform.forward(x, z).detach())
    };
    let surface = map(batch.x.clone().narrow(0, 0, ns), batch.idx.clone().narrow(0, 0, ns))?;
    let dense_idx: Vec<i64> =
        chosen.iter().flat_map(|&c| std::iter::repeat_n(c as i64, p)).collect();
    let dense_t = tensor2(dense.iter().flatten().copied().collect(), b * p, 3, &device);
    let dense_idx_t = Tensor::from_data(TensorData::new(dense_idx.clone(), [b * p]), &device);
    let mapped = map(dense_t, dense_idx_t)?;
    let normals = &pairs.dense_normals;
    let trees = mapped
        .chunks_exact(p)
        .zip(normals.chunks_exact(p))
        .map(|(m, n)| AlignTree::new(m, n, PAIR_FACING_SCALE))
        .collect::<Result<Vec<_>>>()?;
    let (mut forward, mut back_x, mut back_idx, mut back_to) = (
        Vec::with_capacity(ns * 3),
        Vec::with_capacity(ns * 3),
        Vec::with_capacity(ns),
        Vec::with_capacity(ns * 3),
    );
    for k in 0..b {
        let j = (k + 1) % b;
        for (q, n) in surface[k * s..(k + 1) * s].iter().zip(&pairs.surface_normals[k * s..]) {
            forward.extend_from_slice(&mapped[j * p + trees[j].nearest(q, n)]);
        }
        for _ in 0..s {
            let r = j * p + rng.random_range(0..p);
            let near = trees[k].nearest(&mapped[r], &normals[r]);
            back_x.extend_from_slice(&dense[k * p + near]);
            back_idx.push(dense_idx[k * p]);
            back_to.extend_from_slice(&mapped[r]);
        }
    }
    Ok(Some(PairTargets {
        forward: tensor2(forward, ns, 3, &device),
        back_x: tensor2(back_x, ns, 3, &device),
        back_idx: Tensor::from_data(TensorData::new(back_idx, [ns]), &device),
        back_to: tensor2(back_to, ns, 3, &device),
    }))
}

/// A shape's top and bottom surface samples (indices into `surface`), within
/// [`EXTREME_BAND`] of its highest and lowest (both empty only without a finite sample).
pub fn extreme_points(s: &ShapeSamples) -> [Vec<usize>; 2] {
    let z = |k: &usize| s.surface[*k][2];
    let (lo, hi) = s
        .surface
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |a, p| (a.0.min(p[2]), a.1.max(p[2])));
    let all = 0..s.surface.len();
    [
        all.clone().filter(|k| z(k) >= hi - EXTREME_BAND).collect(),
        all.filter(|k| z(k) <= lo + EXTREME_BAND).collect(),
    ]
}

fn make_batch(
    data: &[ShapeSamples],
    extremes: &[[Vec<usize>; 2]],
    chosen: &[usize],
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Batch {
    let (s, m, u) = (cfg.surface_per_shape, cfg.near_per_shape, cfg.uniform_per_shape);
    let b = chosen.len();
    let total = b * (s + m + u);
    let mut x = Vec::with_capacity(total * 3);
    let mut idx = Vec::with_capacity(total);
    let mut gt = Vec::with_capacity(total);
    let mut normals = Vec::with_capacity(b * s * 3);
    let mut off = Vec::with_capacity(total);
    for &c in chosen {
        let sh = &data[c];
        for _ in 0..s {
            let k = rng.random_range(0..sh.surface.len());
            x.extend_from_slice(&sh.surface[k]);
            normals.extend_from_slice(&sh.normals[k]);
            idx.push(c as i64);
            gt.push(0.0);
            off.push(0.0);
        }
    }
    for &c in chosen {
        let sh = &data[c];
        for _ in 0..m {
            let k = rng.random_range(0..sh.near.len());
            x.extend_from_slice(&sh.near[k]);
            idx.push(c as i64);
            gt.push(sh.near_sdf[k]);
            off.push(0.0);
        }
    }
    for &c in chosen {
        let sh = &data[c];
        for _ in 0..u {
            let k = rng.random_range(0..sh.uniform.len());
            x.extend_from_slice(&sh.uniform[k]);
            idx.push(c as i64);
            gt.push(sh.uniform_sdf[k]);
            off.push(if sh.uniform_sdf[k].abs() > OFF_SURFACE_MARGIN { 1.0 } else { 0.0 });
        }
    }
    let shapes: Vec<i64> = chosen.iter().map(|&c| c as i64).collect();
    // `extremes` is empty unless the term is weighted.
    let extremes = (!extremes.is_empty()).then(|| {
        let mut ex = Vec::with_capacity(b * 2 * EXTREME_POINTS * 3);
        let mut ei = Vec::with_capacity(b * 2 * EXTREME_POINTS);
        for &c in chosen {
            for band in &extremes[c] {
                for _ in 0..EXTREME_POINTS {
                    // Never empty: the highest (lowest) sample is in its own band.
                    let k = band.get(rng.random_range(0..band.len().max(1))).copied().unwrap_or(0);
                    ex.extend_from_slice(&data[c].surface[k]);
                    ei.push(c as i64);
                }
            }
        }
        let n = ei.len();
        (tensor2(ex, n, 3, device), Tensor::from_data(TensorData::new(ei, [n]), device))
    });
    let pairs = (cfg.weights.pair_alignment > 0.0).then(|| {
        let mut dense = Vec::with_capacity(b * PAIR_DENSE_POINTS);
        let mut dense_normals = Vec::with_capacity(b * PAIR_DENSE_POINTS);
        for &c in chosen {
            let sh = &data[c];
            for _ in 0..PAIR_DENSE_POINTS {
                let k = rng.random_range(0..sh.surface.len());
                dense.push(sh.surface[k]);
                dense_normals.push(sh.normals[k]);
            }
        }
        let surface_normals = normals.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        PairSamples { dense, dense_normals, surface_normals, targets: None }
    });
    Batch {
        x: tensor2(x, total, 3, device),
        idx: Tensor::from_data(TensorData::new(idx, [total]), device),
        shapes: Tensor::from_data(TensorData::new(shapes, [b]), device),
        gt: tensor2(gt, total, 1, device),
        normals: tensor2(normals, b * s, 3, device),
        off_mask: tensor2(off, total, 1, device),
        n_surface: b * s,
        n_total: total,
        extremes,
        pairs,
    }
}

/// The weighted loss terms of one batch at `frac` of the run: `(total, [terms], extra)`, `extra`
/// the sum of the weighted terms REFERENCE lacks ([`LossPoint::extra`]) if any is weighted.
fn dif_loss(
    model: &DifModel,
    batch: &Batch,
    cfg: &TrainConfig,
    frac: f32,
) -> (Tensor<1>, [Tensor<1>; 7], Option<Tensor<1>>) {
    let w = &cfg.weights;
    let codes = model.codes();
    let z = codes.clone().select(0, batch.idx.clone());
    let eval = dif_eval(&model.template, &model.deform, batch.x.clone(), z.clone());
    let ns = batch.n_surface;
    let n = batch.n_total;
    let gradient = match cfg.gradient {
        GradientMethod::Tangent => eval.gradient.clone(),
        GradientMethod::FiniteDifference { h } => {
            let device = batch.x.device();
            let mut shifted = Vec::with_capacity(6);
            for j in 0..3 {
                for sgn in [1.0f32, -1.0] {
                    let mut e = [0.0f32; 3];
                    e[j] = sgn * h;
                    let off = Tensor::<1>::from_data(TensorData::new(e.to_vec(), [3]), &device)
                        .unsqueeze::<2>();
                    shifted.push(batch.x.clone() + off);
                }
            }
            let zs = Tensor::cat(vec![z.clone(); 6], 0);
            let v = dif_sdf(&model.template, &model.deform, Tensor::cat(shifted, 0), zs);
            let parts: Vec<Tensor<2>> = (0..3)
                .map(|j| {
                    (v.clone().narrow(0, 2 * j * n, n) - v.clone().narrow(0, (2 * j + 1) * n, n))
                        .div_scalar(2.0 * h)
                })
                .collect();
            Tensor::cat(parts, 1)
        }
    };
    let c = cfg.clamp;
    let sdf = (eval.sdf.clone().clamp(-c, c) - batch.gt.clone().clamp(-c, c)).abs().mean();
    let off = (eval.sdf.abs().mul_scalar(-OFF_SURFACE_SHARPNESS).exp() * batch.off_mask.clone())
        .sum()
        / (batch.off_mask.clone().sum().add_scalar(1.0));
    let g_s = gradient.clone().narrow(0, 0, ns);
    let normal = cosine(g_s, batch.normals.clone()).neg().add_scalar(1.0).mean();
    let eik = gradient.square().sum_dim(1).add_scalar(NORM_EPS).sqrt().sub_scalar(1.0).abs().mean();
    let tn = cosine(eval.template_gradient.clone().narrow(0, 0, ns), batch.normals.clone())
        .neg()
        .add_scalar(1.0)
        .mean();
    // Rows of the Jacobian: component i's gradient is (jac[0][:, i], jac[1][:, i], jac[2][:, i]).
    let smooth = eval.jacobian.square().sum_dim(0).add_scalar(NORM_EPS).sqrt().sum_dim(2).mean();
    // The terms REFERENCE lacks, each only when weighted: the defaults (0) leave the graph,
    // and the training, as before.
    let mut extra: Vec<Tensor<1>> = Vec::new();
    if w.template_eikonal != 0.0 {
        extra.push(
            eval.template_gradient
                .clone()
                .square()
                .sum_dim(1)
                .add_scalar(NORM_EPS)
                .sqrt()
                .sub_scalar(w.template_eikonal_target)
                .abs()
                .mean()
                .mul_scalar(w.template_eikonal),
        );
    }
    if w.deform_offset != 0.0 {
        extra.push(eval.offset.clone().square().sum_dim(1).mean().mul_scalar(w.deform_offset));
    }
    if let Some((xe, ie)) = &batch.extremes {
        // Template heights of each shape's top and bottom points, `[b, 2, K]`.
        let ze = codes.clone().select(0, ie.clone());
        let dz = model.deform.forward(xe.clone(), ze) + xe.clone();
        let b = batch.shapes.dims()[0];
        let heights = dz.narrow(1, 2, 1).reshape([b, 2, EXTREME_POINTS]).mean_dim(2);
        let spread = (heights.clone() - heights.mean_dim(0)).square().mean();
        extra.push(spread.mul_scalar(w.extreme_consistency));
    }
    if let Some(t) = batch.pairs.as_ref().and_then(|p| p.targets.as_ref()) {
        let mapped = batch.x.clone().narrow(0, 0, ns) + eval.offset.clone().narrow(0, 0, ns);
        let forward = (mapped - t.forward.clone()).square().sum_dim(1).mean();
        let zb = codes.clone().select(0, t.back_idx.clone());
        let back = t.back_x.clone() + model.deform.forward(t.back_x.clone(), zb);
        let backward = (back - t.back_to.clone()).square().sum_dim(1).mean();
        extra.push((forward + backward).mul_scalar(w.pair_alignment));
    }
    let lat = codes.select(0, batch.shapes.clone()).square().mean();
    let terms = [
        sdf.mul_scalar(w.sdf),
        off.mul_scalar(w.off_surface),
        normal.mul_scalar(w.normal),
        eik.mul_scalar(w.eikonal),
        lat.mul_scalar(w.latent),
        tn.mul_scalar(w.template_normal_at(frac)),
        smooth.mul_scalar(w.deform_smooth),
    ];
    let extra = extra.into_iter().reduce(|a, b| a + b);
    let total = terms
        .iter()
        .cloned()
        .chain(extra.clone())
        .reduce(|a, b| a + b)
        .unwrap_or_else(|| Tensor::zeros([1], &batch.x.device()));
    (total, terms, extra)
}

/// A fresh model for `n_shapes` training shapes.
pub fn init_model(
    cfg: &ModelConfig,
    n_shapes: usize,
    seed: u64,
    latent_scale: f32,
    device: &Device,
) -> DifModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let template = TemplateNet::new(&cfg.template, &mut rng, device);
    let deform = DeformNet::new(&cfg.deform, cfg.latent_dim, &mut rng, device);
    let codes: Vec<f32> = (0..n_shapes * cfg.latent_dim)
        .map(|_| gaussian(&mut rng, LATENT_INIT_STD) / latent_scale)
        .collect();
    let latents = Param::from_tensor(tensor2(codes, n_shapes, cfg.latent_dim, device));
    DifModel { template, deform, latents, latent_scale }
}

/// A normal sample of standard deviation `sigma` (Box-Muller).
pub(crate) fn gaussian(rng: &mut ChaCha8Rng, sigma: f32) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random_range(0.0f32..1.0);
    sigma * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Trains the DIF-Decoder on `data`: returns the model and the loss curve.
pub fn train_decoder(
    model_cfg: &ModelConfig,
    data: &[ShapeSamples],
    cfg: &TrainConfig,
    device: &Device,
    progress: &mut dyn FnMut(Progress),
) -> Result<(DifModel, Vec<LossPoint>)> {
    validate(data)?;
    let mut model = init_model(
        model_cfg,
        data.len(),
        cfg.seed,
        cfg.latent_lr_scale.max(f32::MIN_POSITIVE),
        device,
    );
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_0001);
    let extremes: Vec<[Vec<usize>; 2]> = if cfg.weights.extreme_consistency > 0.0 {
        data.iter().map(extreme_points).collect()
    } else {
        Vec::new()
    };
    let mut order: Vec<usize> = Vec::new();
    let mut curve = Vec::new();
    let b = cfg.shapes_per_step.clamp(1, data.len());
    for step in 0..cfg.steps {
        // Epochs over a fresh permutation of the shapes.
        if order.len() < b {
            let mut perm: Vec<usize> = (0..data.len()).collect();
            perm.shuffle(&mut rng);
            order.extend(perm);
        }
        let chosen: Vec<usize> = order.drain(..b).collect();
        let mut batch = make_batch(data, &extremes, &chosen, cfg, &mut rng, device);
        if let Some(mut pairs) = batch.pairs.take() {
            pairs.targets = pair_targets(&model, &batch, &chosen, &pairs, &mut rng)?;
            batch.pairs = Some(pairs);
        }
        let (total, terms, extra) = dif_loss(&model, &batch, cfg, step as f32 / cfg.steps as f32);
        let loss = values(total.clone())?.first().copied().unwrap_or(f32::NAN);
        if !loss.is_finite() {
            return Err(NnError::Diverged { step, loss });
        }
        if step % cfg.log_every.max(1) == 0 || step + 1 == cfg.steps {
            let mut t = [0.0f32; 7];
            for (o, term) in t.iter_mut().zip(terms.iter()) {
                *o = values(term.clone())?.first().copied().unwrap_or(f32::NAN);
            }
            let extra = match extra {
                Some(e) => values(e)?.first().copied().unwrap_or(f32::NAN),
                None => 0.0,
            };
            curve.push(LossPoint { step, total: loss, terms: t, extra });
        }
        let grads = GradientsParams::from_grads(total.backward(), &model);
        model = optim.step(cfg.lr_at(cfg.lr, step, cfg.steps), model, grads);
        progress(Progress::Decoder { step: step + 1, steps: cfg.steps, loss });
    }
    Ok((model, curve))
}

/// The float form of a trained model's networks.
pub fn dif_weights(model: &DifModel, cfg: &ModelConfig) -> Result<DifWeights> {
    let (deform_cond, level) = model.deform.options_to_float()?;
    Ok(DifWeights {
        latent_dim: cfg.latent_dim,
        template: FloatMlp {
            layers: model.template.mlp.to_folded()?,
            activation: cfg.template.mlp.activation(),
        },
        deform: FloatMlp {
            layers: model.deform.mlp.to_folded()?,
            activation: cfg.deform.mlp.activation(),
        },
        deform_cond,
        level,
    })
}

/// The codes of a trained model, one row per training shape.
pub fn trained_codes(model: &DifModel) -> Result<Vec<Vec<f32>>> {
    let [_, l] = model.latents.val().dims();
    Ok(values(model.codes())?.chunks(l.max(1)).map(<[f32]>::to_vec).collect())
}

/// A unit vector from azimuth and elevation (radians), z up.
fn direction(azimuth: f32, elevation: f32) -> [f32; 3] {
    [elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin()]
}

/// Cells per unit length of the point z-buffer of [`simulate_partial_view`].
const ZBUFFER_CELLS: f32 = 48.0;
/// Depth tolerance of the point z-buffer (shape-space units).
const ZBUFFER_DEPTH_TOL: f32 = 0.02;

/// The points of a shape's surface samples seen from direction `view` (unit, from the object
/// toward the camera): the normal faces the camera, and no nearer point covers the same cell of
/// an orthographic z-buffer. A stand-in for rendered views where none are available.
pub fn simulate_partial_view(
    surface: &[[f32; 3]],
    normals: &[[f32; 3]],
    view: [f32; 3],
) -> Vec<[f32; 3]> {
    // An orthonormal frame (u, v, view).
    let helper = if view[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    };
    let dot = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut u = cross(helper, view);
    let nu = dot(u, u).sqrt();
    u.iter_mut().for_each(|c| *c /= nu);
    let v = cross(view, u);
    let cells = ZBUFFER_CELLS as usize;
    let cell = |p: [f32; 3]| {
        let a = ((dot(p, u) + 0.5) * ZBUFFER_CELLS).clamp(0.0, ZBUFFER_CELLS - 1.0) as usize;
        let b = ((dot(p, v) + 0.5) * ZBUFFER_CELLS).clamp(0.0, ZBUFFER_CELLS - 1.0) as usize;
        b * cells + a
    };
    // Depth toward the camera: larger dot(p, view) is nearer.
    let mut nearest = vec![f32::NEG_INFINITY; cells * cells];
    for p in surface {
        let c = cell(*p);
        nearest[c] = nearest[c].max(dot(*p, view));
    }
    surface
        .iter()
        .zip(normals)
        .filter(|(p, n)| {
            dot(**n, view) > 0.0 && dot(**p, view) >= nearest[cell(**p)] - ZBUFFER_DEPTH_TOL
        })
        .map(|(p, _)| *p)
        .collect()
}

/// REFERENCE's augmentation of a partial cloud (jitter, small rotation, translation).
pub fn augment(cloud: &mut [[f32; 3]], rng: &mut ChaCha8Rng) {
    let gauss =
        |rng: &mut ChaCha8Rng, sigma: f32, clip: f32| gaussian(rng, sigma).clamp(-clip, clip);
    let deg = std::f32::consts::PI / 180.0;
    let ax = rng.random_range(-7.5f32..=7.5) * deg;
    let ay = rng.random_range(-7.5f32..=7.5) * deg;
    let az = gauss(rng, 30.0, 22.5) * deg;
    let (sx, cx, sy, cy, sz, cz) = (ax.sin(), ax.cos(), ay.sin(), ay.cos(), az.sin(), az.cos());
    let t = [gauss(rng, 0.01, 0.05), gauss(rng, 0.01, 0.05), gauss(rng, 0.01, 0.05)];
    for p in cloud.iter_mut() {
        // R = Rz Ry Rx.
        let [x, y, z] = *p;
        let (y1, z1) = (cx * y - sx * z, sx * y + cx * z);
        let (x2, z2) = (cy * x + sy * z1, -sy * x + cy * z1);
        let (x3, y3) = (cz * x2 - sz * y1, sz * x2 + cz * y1);
        *p = [
            x3 + t[0] + gauss(rng, 0.001, 0.005),
            y3 + t[1] + gauss(rng, 0.001, 0.005),
            z2 + t[2] + gauss(rng, 0.001, 0.005),
        ];
    }
}

/// A random partial view of shape `s` (REFERENCE's camera ranges), augmented, `n` points.
pub fn random_view(
    s: &ShapeSamples,
    n: usize,
    augmented: bool,
    rng: &mut ChaCha8Rng,
) -> Vec<[f32; 3]> {
    let deg = std::f32::consts::PI / 180.0;
    for _ in 0..8 {
        let view =
            direction(rng.random_range(0.0f32..360.0) * deg, rng.random_range(5.0f32..55.0) * deg);
        let pts = simulate_partial_view(&s.surface, &s.normals, view);
        if pts.len() >= 16 {
            let mut pts = subsample(&pts, n, rng.random_range(0..u64::MAX));
            if augmented {
                augment(&mut pts, rng);
            }
            return pts;
        }
    }
    subsample(&s.surface, n, 0)
}

/// Rendered partial views per training shape (shape space); an empty list for a shape falls back
/// to [`simulate_partial_view`].
pub type Views<'a> = &'a [Vec<Vec<[f32; 3]>>];

/// Trains the Shape Encoder to regress `codes` from partial views of `data` (rendered `views`
/// where given, simulated otherwise), augmented as REFERENCE.
pub fn train_encoder(
    enc_cfg: &EncoderConfig,
    data: &[ShapeSamples],
    views: Views<'_>,
    codes: &[Vec<f32>],
    cfg: &TrainConfig,
    device: &Device,
    progress: &mut dyn FnMut(Progress),
) -> Result<(ShapeEncoder, Vec<LossPoint>)> {
    validate(data)?;
    let l = codes.first().map_or(0, Vec::len);
    if codes.len() != data.len() || l == 0 {
        return Err(NnError::Data(format!("{} codes for {} shapes", codes.len(), data.len())));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_0002);
    let mut enc = ShapeEncoder::new(enc_cfg, l, &mut rng, device);
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let p = enc_cfg.n_points;
    let b = cfg.encoder_batch.max(1);
    let mut curve = Vec::new();
    for step in 0..cfg.encoder_steps {
        let mut pts = Vec::with_capacity(b * p * 3);
        let mut target = Vec::with_capacity(b * l);
        for _ in 0..b {
            let i = rng.random_range(0..data.len());
            let cloud = match views.get(i).filter(|v| !v.is_empty()) {
                Some(v) => {
                    let mut c = subsample(
                        &v[rng.random_range(0..v.len())],
                        p,
                        rng.random_range(0..u64::MAX),
                    );
                    augment(&mut c, &mut rng);
                    c
                }
                None => random_view(&data[i], p, true, &mut rng),
            };
            for q in cloud {
                pts.extend_from_slice(&q);
            }
            target.extend_from_slice(&codes[i]);
        }
        let clouds = Tensor::<3>::from_data(TensorData::new(pts, [b, p, 3]), device);
        let target = tensor2(target, b, l, device);
        let loss = (enc.forward(clouds) - target).abs().mean().mul_scalar(100.0);
        let lv = values(loss.clone())?.first().copied().unwrap_or(f32::NAN);
        if !lv.is_finite() {
            return Err(NnError::Diverged { step, loss: lv });
        }
        if step % cfg.log_every.max(1) == 0 || step + 1 == cfg.encoder_steps {
            curve.push(LossPoint {
                step,
                total: lv,
                terms: [lv, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                extra: 0.0,
            });
        }
        let grads = GradientsParams::from_grads(loss.backward(), &enc);
        enc = optim.step(cfg.lr_at(cfg.encoder_lr, step, cfg.encoder_steps), enc, grads);
        progress(Progress::Encoder { step: step + 1, steps: cfg.encoder_steps, loss: lv });
    }
    Ok((enc, curve))
}

/// Trains a whole category model (DIF-Decoder, then encoder when `encoder_steps > 0`).
pub fn train_model(
    category: &str,
    model_cfg: &ModelConfig,
    data: &[ShapeSamples],
    views: Views<'_>,
    cfg: &TrainConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<ShapeModel> {
    let device = Device::flex().autodiff();
    let t0 = Instant::now();
    let (model, decoder_curve) = train_decoder(model_cfg, data, cfg, &device, progress)?;
    let decoder_seconds = t0.elapsed().as_secs_f64();
    let dif = dif_weights(&model, model_cfg)?;
    let latents = trained_codes(&model)?;
    let t1 = Instant::now();
    let mut config = model_cfg.clone();
    config.category = category.to_string();
    config.train = Some(cfg.clone());
    let (encoder, encoder_curve, encoder_l1) = if cfg.encoder_steps > 0 {
        let enc_cfg = model_cfg.encoder.clone().unwrap_or_default();
        let (enc, curve) = train_encoder(&enc_cfg, data, views, &latents, cfg, &device, progress)?;
        let weights = enc.to_weights(enc_cfg.n_points)?;
        // Mean L1 on unaugmented views (the first rendered one, or a fresh simulated one).
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_0003);
        let mut err = 0.0;
        let mut count = 0usize;
        for (i, (s, z)) in data.iter().zip(&latents).enumerate() {
            let cloud = match views.get(i).and_then(|v| v.first()) {
                Some(v) => v.clone(),
                None => random_view(s, enc_cfg.n_points, false, &mut rng),
            };
            let code = weights.encode(&cloud)?;
            err += code.iter().zip(z).map(|(a, b)| (a - b).abs()).sum::<f32>();
            count += z.len();
        }
        config.encoder = Some(enc_cfg);
        (Some(weights), curve, err / count.max(1) as f32)
    } else {
        config.encoder = None;
        (None, Vec::new(), 0.0)
    };
    config.report = Some(TrainReport {
        n_shapes: data.len(),
        decoder_curve,
        encoder_curve,
        decoder_seconds,
        encoder_seconds: t1.elapsed().as_secs_f64(),
        encoder_l1,
        command: String::new(),
    });
    Ok(ShapeModel { config, dif, latents, encoder })
}

/// The default model configuration: 64-wide SIREN nets, 32-d codes, the default encoder.
pub fn default_model_config(category: &str) -> ModelConfig {
    ModelConfig {
        latent_dim: 32,
        template: TemplateNetConfig::default(),
        deform: DeformNetConfig::default(),
        encoder: Some(EncoderConfig::default()),
        category: category.to_string(),
        train: None,
        report: None,
    }
}

/// A toy category with exact SDFs (spheres and vertical capsules of varying size), so that
/// training is testable without the shape generators.
#[cfg(test)]
pub(crate) mod toy {
    use super::*;

    /// A sphere (half_length 0) or a capsule along z.
    #[derive(Debug, Clone, Copy)]
    pub struct Capsule {
        pub radius: f32,
        pub half_length: f32,
    }

    impl Capsule {
        pub fn sdf(&self, p: [f32; 3]) -> (f32, [f32; 3]) {
            let cz = p[2].clamp(-self.half_length, self.half_length);
            let d = [p[0], p[1], p[2] - cz];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
            (n - self.radius, [d[0] / n, d[1] / n, d[2] / n])
        }
    }

    pub fn shapes(n: usize) -> Vec<Capsule> {
        (0..n)
            .map(|i| {
                let t = i as f32 / n.max(2).saturating_sub(1).max(1) as f32;
                Capsule { radius: 0.15 + 0.1 * t, half_length: 0.2 * (1.0 - t) }
            })
            .collect()
    }

    pub fn samples(c: &Capsule, n: usize, seed: u64) -> ShapeSamples {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = ShapeSamples::default();
        let box_pt = |rng: &mut ChaCha8Rng| {
            [
                rng.random_range(-0.5f32..0.5),
                rng.random_range(-0.5f32..0.5),
                rng.random_range(-0.5f32..0.5),
            ]
        };
        while s.surface.len() < n {
            let p = box_pt(&mut rng);
            let (d, g) = c.sdf(p);
            let q = [p[0] - d * g[0], p[1] - d * g[1], p[2] - d * g[2]];
            s.surface.push(q);
            s.normals.push(g);
        }
        for k in 0..n {
            let q = s.surface[k];
            let sigma = if k % 2 == 0 { 0.005 } else { 0.05 };
            let p = [
                q[0] + gaussian(&mut rng, sigma),
                q[1] + gaussian(&mut rng, sigma),
                q[2] + gaussian(&mut rng, sigma),
            ];
            s.near_sdf.push(c.sdf(p).0);
            s.near.push(p);
            let u = box_pt(&mut rng);
            s.uniform_sdf.push(c.sdf(u).0);
            s.uniform.push(u);
        }
        s
    }

    pub fn data(n_shapes: usize, n: usize) -> Vec<ShapeSamples> {
        shapes(n_shapes).iter().enumerate().map(|(i, c)| samples(c, n, i as u64)).collect()
    }

    /// A small model configuration for tests.
    pub fn small_config() -> ModelConfig {
        let mut cfg = default_model_config("toy");
        cfg.latent_dim = 8;
        cfg.template.mlp = crate::nn::MlpConfig::siren(32, 2);
        cfg.deform.mlp = crate::nn::MlpConfig::siren(32, 2);
        cfg.encoder = Some(EncoderConfig {
            point: vec![16, 32],
            head: vec![32],
            n_points: 64,
            ..EncoderConfig::default()
        });
        cfg
    }

    pub fn small_train(steps: usize, seed: u64) -> TrainConfig {
        TrainConfig {
            seed,
            steps,
            shapes_per_step: 3,
            surface_per_shape: 64,
            near_per_shape: 32,
            uniform_per_shape: 32,
            lr: 1e-3,
            encoder_steps: 0,
            encoder_batch: 4,
            log_every: 1,
            ..TrainConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::toy::*;
    use super::*;
    use crate::nn::fit::{FitConfig, FitTarget, FrozenDecoder};
    use transgrasp_onboard::sdf::{Sdf, Vec3};

    /// The float decoder and the burn model agree to this (f32, different summation order).
    const MAX_FLOAT_VS_BURN: f32 = 1e-4;
    /// Analytic-vs-finite-difference gradient tolerance of the float decoder.
    const MAX_DECODER_GRADIENT_ERROR: f32 = 2e-2;
    const FD_STEP: f32 = 1e-3;

    fn mean(v: &[f32]) -> f32 {
        v.iter().sum::<f32>() / v.len() as f32
    }

    #[test]
    fn a_few_training_steps_lower_the_loss() {
        let data = data(4, 512);
        let (_, curve) = train_decoder(
            &small_config(),
            &data,
            &small_train(60, 1),
            &Device::flex().autodiff(),
            &mut |_| {},
        )
        .unwrap();
        let totals: Vec<f32> = curve.iter().map(|p| p.total).collect();
        let (first, last) = (mean(&totals[..5]), mean(&totals[totals.len() - 5..]));
        assert!(last < 0.7 * first, "loss went from {first} to {last}");
    }

    #[test]
    fn the_extremes_term_takes_each_shapes_top_and_bottom_band_and_prices_their_spread() {
        let data = data(3, 256);
        for (s, [top, bottom]) in data.iter().zip(data.iter().map(extreme_points)) {
            let z: Vec<f32> = s.surface.iter().map(|p| p[2]).collect();
            let hi = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let lo = z.iter().copied().fold(f32::INFINITY, f32::min);
            assert!(!top.is_empty() && !bottom.is_empty());
            assert!(top.iter().all(|&k| z[k] >= hi - EXTREME_BAND));
            assert!(bottom.iter().all(|&k| z[k] <= lo + EXTREME_BAND));
            let in_band = z.iter().filter(|&&v| v >= hi - EXTREME_BAND).count();
            assert_eq!(top.len(), in_band, "every sample of the band is a top point");
        }
        assert_an_extra_term(&data, |w| w.extreme_consistency = 1e6);
    }

    /// A 2-step run's first loss-curve point with and without a term REFERENCE lacks (`set`
    /// weighs it): the term is the curve's `extra`, and only when weighted.
    fn assert_an_extra_term(data: &[ShapeSamples], set: impl Fn(&mut LossWeights)) {
        let device = Device::flex().autodiff();
        let run = |weighted: bool| {
            let mut tc = small_train(2, 3);
            if weighted {
                set(&mut tc.weights);
            }
            let (_, curve) =
                train_decoder(&small_config(), data, &tc, &device, &mut |_| {}).unwrap();
            curve[0].clone()
        };
        let (plain, with) = (run(false), run(true));
        assert_eq!(plain.terms, with.terms, "the other terms are the same");
        assert!(plain.extra == 0.0 && with.extra > 0.0, "{} vs {}", with.extra, plain.extra);
        assert!((with.total - plain.total - with.extra).abs() < 1e-3 * with.total);
    }

    #[test]
    fn the_pair_alignment_term_matches_each_point_to_the_next_shapes_nearest_facing_point() {
        let data = data(3, 256);
        let device = Device::flex().autodiff();
        let mut tc = small_train(1, 5);
        tc.weights.pair_alignment = 1e4;
        let model = init_model(&small_config(), data.len(), 5, 1.0, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let chosen = [2, 0, 1];
        let batch = make_batch(&data, &[], &chosen, &tc, &mut rng, &device);
        let pairs = batch.pairs.as_ref().unwrap();
        let t = pair_targets(&model, &batch, &chosen, pairs, &mut rng).unwrap().unwrap();
        // Brute force: every surface point's target is the partner's mapped dense point with the
        // least squared distance plus the normals' scaled one.
        let codes = model.codes();
        let map = |x: &[[f32; 3]], c: usize| {
            let xt = tensor2(x.iter().flatten().copied().collect(), x.len(), 3, &device);
            let z = codes.clone().narrow(0, c, 1).repeat_dim(0, x.len());
            points3(xt.clone() + model.deform.forward(xt, z)).unwrap()
        };
        let (s, p) = (tc.surface_per_shape, PAIR_DENSE_POINTS);
        let xs = points3(batch.x.clone().narrow(0, 0, 3 * s)).unwrap();
        let forward = points3(t.forward.clone()).unwrap();
        let d2 = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(u, v)| (u - v).powi(2)).sum::<f32>();
        let f2 = PAIR_FACING_SCALE * PAIR_FACING_SCALE;
        let mut crossed = 0;
        for k in 0..3 {
            let j = (k + 1) % 3;
            let partner = map(&pairs.dense[j * p..(j + 1) * p], chosen[j]);
            let normals = &pairs.dense_normals[j * p..(j + 1) * p];
            let mine = map(&xs[k * s..(k + 1) * s], chosen[k]);
            for (i, q) in mine.iter().enumerate() {
                let n = pairs.surface_normals[k * s + i];
                let cost = |m: usize| d2(q, &partner[m]) + f2 * d2(&n, &normals[m]);
                let best = (0..p).min_by(|&a, &b| cost(a).total_cmp(&cost(b))).unwrap();
                let got = forward[k * s + i];
                assert!(d2(&got, &partner[best]) < 1e-10, "shape {k} point {i}");
                crossed += usize::from(d2(&n, &normals[best]) > 2.0);
            }
        }
        assert!(crossed < 3 * s / 20, "{crossed} matches face the other way");
        // Each backward point is one of its own shape's dense points.
        let back_x = points3(t.back_x.clone()).unwrap();
        for (k, chunk) in back_x.chunks(s).enumerate() {
            let own = &pairs.dense[k * p..(k + 1) * p];
            assert!(chunk.iter().all(|q| own.contains(q)), "shape {k}");
        }
        assert_an_extra_term(&data, |w| w.pair_alignment = 1e4);
    }

    #[test]
    fn the_early_template_normal_weight_holds_until_its_fraction_then_the_weight() {
        let mut w = LossWeights { template_normal: 1.0, ..LossWeights::default() };
        assert_eq!(w.template_normal_at(0.0), 1.0);
        w.template_normal_early = Some(EarlyWeight { weight: 30.0, until: 0.5 });
        assert_eq!(w.template_normal_at(0.0), 30.0);
        assert_eq!(w.template_normal_at(0.49), 30.0);
        assert_eq!(w.template_normal_at(0.5), 1.0);
        assert_eq!(w.template_normal_at(0.99), 1.0);
    }

    #[test]
    fn training_is_deterministic_for_a_seed() {
        let data = data(3, 256);
        let run = |seed| {
            let (m, curve) = train_decoder(
                &small_config(),
                &data,
                &small_train(4, seed),
                &Device::flex().autodiff(),
                &mut |_| {},
            )
            .unwrap();
            (dif_weights(&m, &small_config()).unwrap(), trained_codes(&m).unwrap(), curve)
        };
        let (a, b) = (run(5), run(5));
        assert_eq!(a.0, b.0);
        assert_eq!(a.1, b.1);
        assert_eq!(a.2, b.2);
        let c = run(6);
        assert_ne!(a.1, c.1, "another seed gives other codes");
    }

    #[test]
    fn float_decoder_matches_burn_and_finite_differences() {
        for conditioned in [false, true] {
            let mut cfg = small_config();
            cfg.deform.condition_all = conditioned;
            cfg.deform.level = conditioned;
            float_decoder_matches_burn(cfg);
        }
    }

    fn float_decoder_matches_burn(cfg: ModelConfig) {
        let data = data(3, 256);
        let device = Device::flex().autodiff();
        let (model, _) =
            train_decoder(&cfg, &data, &small_train(3, 2), &device, &mut |_| {}).unwrap();
        let dif = dif_weights(&model, &cfg).unwrap();
        let codes = trained_codes(&model).unwrap();
        let dec = dif.decoder(&codes[1]).unwrap();
        let pts: Vec<[f32; 3]> = data[0].uniform[..40].to_vec();
        let n = pts.len();
        let x = tensor2(pts.iter().flatten().copied().collect(), n, 3, &device);
        let z = tensor2(codes[1].repeat(n), n, cfg.latent_dim, &device);
        let eval = dif_eval(&model.template, &model.deform, x, z);
        let sdf = values(eval.sdf).unwrap();
        let grad = values(eval.gradient).unwrap();
        let (fs, fg) = dec.sdf_gradient_many(&pts);
        for p in 0..n {
            assert!((sdf[p] - fs[p]).abs() < MAX_FLOAT_VS_BURN, "sdf {} vs {}", sdf[p], fs[p]);
            for j in 0..3 {
                assert!((grad[3 * p + j] - fg[p][j]).abs() < MAX_FLOAT_VS_BURN * 10.0, "gradient");
            }
            // Finite differences of the float decoder itself.
            let v = Vec3::new(pts[p][0], pts[p][1], pts[p][2]);
            let (d, g) = dec.distance_gradient(&v);
            assert!((d - fs[p]).abs() < MAX_FLOAT_VS_BURN);
            for j in 0..3 {
                let mut e = Vec3::zeros();
                e[j] = FD_STEP;
                let fd = (dec.distance(&(v + e)) - dec.distance(&(v - e))) / (2.0 * FD_STEP);
                assert!(
                    (fd - g[j]).abs() < MAX_DECODER_GRADIENT_ERROR * 1f32.max(fd.abs()),
                    "axis {j}: {fd} vs {}",
                    g[j]
                );
            }
        }
    }

    #[test]
    fn model_files_round_trip() {
        let mut cfg = small_config();
        // The code in every Deform-Net layer: the files carry its later columns too.
        cfg.deform.condition_all = true;
        cfg.deform.level = true;
        let data = data(3, 256);
        let tc = TrainConfig { encoder_steps: 3, ..small_train(3, 4) };
        let model = train_model("toy", &cfg, &data, &[], &tc, &mut |_| {}).unwrap();
        let dir =
            std::env::temp_dir().join(format!("transgrasp-nn-roundtrip-{}", std::process::id()));
        model.save(&dir).unwrap();
        let back = ShapeModel::load(&dir, "toy").unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(back, model);
        let missing = ShapeModel::load(&dir, "toy");
        assert!(matches!(missing, Err(NnError::Io { .. })));
    }

    #[test]
    fn latent_fitting_recovers_a_training_shape_better_than_the_mean_code() {
        let cfg = small_config();
        let data = data(4, 512);
        let model =
            train_model("toy", &cfg, &data, &[], &small_train(150, 3), &mut |_| {}).unwrap();
        let frozen = FrozenDecoder::new(&model);
        let target = &data[3];
        let err = |z: &[f32]| {
            let dec = model.dif.decoder(z).unwrap();
            mean(&dec.sdf_many(&target.surface).iter().map(|v| v.abs()).collect::<Vec<_>>())
        };
        let fit_cfg =
            FitConfig { steps: 100, lr: 1e-2, points_per_step: 512, ..FitConfig::default() };
        let (z, _) = frozen.fit(FitTarget::Dense(target), &fit_cfg).unwrap();
        let mean_code: Vec<f32> = (0..cfg.latent_dim)
            .map(|i| mean(&model.latents.iter().map(|z| z[i]).collect::<Vec<_>>()))
            .collect();
        assert!(err(&z) < err(&mean_code), "fitted {} vs mean code {}", err(&z), err(&mean_code));
        // With the normal term the fit follows the surface normals too (on these capsules the
        // SDF alone already gets them to 0.3%: the term moves the code, keeps the normals as
        // good and the fit better than the mean code; its gain is a bowl's, MEASUREMENTS
        // issue 4).
        let normal_err = |z: &[f32]| {
            let dec = model.dif.decoder(z).unwrap();
            let (_, g) = dec.sdf_gradient_many(&target.surface);
            let c: Vec<f32> = g
                .iter()
                .zip(&target.normals)
                .map(|(g, n)| {
                    let dot = g[0] * n[0] + g[1] * n[1] + g[2] * n[2];
                    1.0 - dot / (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-9)
                })
                .collect();
            mean(&c)
        };
        let with_normals = FitConfig { normal_weight: 100.0, ..fit_cfg.clone() };
        let (zn, loss) = frozen.fit(FitTarget::Dense(target), &with_normals).unwrap();
        assert!(loss.is_finite());
        assert_ne!(zn, z, "the normal term changed nothing");
        let (with, without, mean_err) = (normal_err(&zn), normal_err(&z), normal_err(&mean_code));
        assert!(with < 1.1 * without && with < mean_err, "{with} vs {without}, mean {mean_err}");
        assert!(err(&zn) < err(&mean_code), "fitted {} vs mean code {}", err(&zn), err(&mean_code));
        // Pulled, the target's top lands nearer the asked template height than unpulled.
        let top_height = |z: &[f32]| {
            let [top, _] = extreme_points(target);
            let top: Vec<[f32; 3]> = top.iter().map(|&k| target.surface[k]).collect();
            let mapped = model.dif.decoder(z).unwrap().to_template(&top);
            mean(&mapped.iter().map(|q| q[2]).collect::<Vec<_>>())
        };
        let asked = top_height(&z) + 0.05;
        let extremes =
            Some(crate::nn::fit::ExtremeTarget { weight: 1e5, top: asked, bottom: None });
        let (zp, _) = frozen
            .fit(FitTarget::Dense(target), &FitConfig { extremes, ..fit_cfg.clone() })
            .unwrap();
        let (pulled, free) = (top_height(&zp), top_height(&z));
        assert!(
            (pulled - asked).abs() < 0.5 * (free - asked).abs(),
            "{pulled} vs {free}, asked {asked}"
        );
        // Aligned to another shape's map, the target's map lands nearer it in template space.
        let (zr, _) = frozen.fit(FitTarget::Dense(&data[2]), &fit_cfg).unwrap();
        let reference = model.dif.decoder(&zr).unwrap().to_template(&data[2].surface);
        let chamfer = |z: &[f32]| {
            let mapped = model.dif.decoder(z).unwrap().to_template(&target.surface);
            let one_way = |a: &[[f32; 3]], b: &[[f32; 3]]| {
                let d = |p: &[f32; 3], q: &[f32; 3]| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum();
                mean(
                    &a.iter()
                        .map(|p| b.iter().map(|q| d(p, q)).fold(f32::MAX, f32::min))
                        .collect::<Vec<_>>(),
                )
            };
            one_way(&mapped, &reference) + one_way(&reference, &mapped)
        };
        let aligned = FitConfig { align_weight: 1e7, ..fit_cfg.clone() };
        let (za, _) =
            frozen.fit_aligned(FitTarget::Dense(target), &aligned, &reference, &[]).unwrap();
        assert!(chamfer(&za) < 0.99 * chamfer(&z), "aligned {} vs {}", chamfer(&za), chamfer(&z));
        assert!(
            err(&za) < err(&mean_code),
            "aligned {} vs mean code {}",
            err(&za),
            err(&mean_code)
        );
        // The searches weighing the normals: aligned as well, and a fit without the reference's
        // normals is refused with the counts.
        let facing = FitConfig { align_facing: 0.02, ..aligned.clone() };
        let normals = &data[2].normals;
        let (zf, _) =
            frozen.fit_aligned(FitTarget::Dense(target), &facing, &reference, normals).unwrap();
        assert_ne!(zf, za, "the normals changed no search");
        assert!(chamfer(&zf) < 0.99 * chamfer(&z), "facing {} vs {}", chamfer(&zf), chamfer(&z));
        assert!(err(&zf) < err(&mean_code), "facing {} vs {}", err(&zf), err(&mean_code));
        let refused = frozen.fit_aligned(FitTarget::Dense(target), &facing, &reference, &[]);
        let msg = refused.unwrap_err().to_string();
        assert!(msg.contains("0 reference normals") && msg.contains("align_facing 0"), "{msg}");
        // With no weight the reference changes nothing.
        assert_eq!(
            frozen.fit_aligned(FitTarget::Dense(target), &fit_cfg, &reference, &[]).unwrap().0,
            z
        );
        let empty: [[f32; 3]; 0] = [];
        assert!(frozen.fit(FitTarget::Surface(&empty), &fit_cfg).is_err());
        // A partial cloud has no normals: the weight changes nothing there.
        let cloud = &target.surface[..200];
        let (zs, _) = frozen.fit(FitTarget::Surface(cloud), &fit_cfg).unwrap();
        let (zs_n, _) = frozen.fit(FitTarget::Surface(cloud), &with_normals).unwrap();
        assert_eq!(zs, zs_n);
    }

    #[test]
    fn simulated_views_see_one_side() {
        let c = Capsule { radius: 0.25, half_length: 0.0 };
        let s = samples(&c, 2000, 9);
        let view = simulate_partial_view(&s.surface, &s.normals, [1.0, 0.0, 0.0]);
        assert!(!view.is_empty() && view.len() < s.surface.len() * 6 / 10);
        assert!(view.iter().all(|p| p[0] > -0.05), "a point of the far side is visible");
    }
}
