//! Deform-Net D: (z, x) -> dx (paper: D(z, p) = dp), and the DIF-Decoder sdf(x) = T(x + D(z, x)).
//!
//! REFERENCE drives a SIREN Deform-Net with a ~14M-parameter hypernetwork from a 128-d code. Here
//! the code is concatenated to the point (DeepSDF / Deep Implicit Templates style): layer 0 takes
//! `[x0, x1, x2, z0..z_{L-1}]`, so the latent's share of the first layer is a per-object bias,
//! computed once per object by the onboard core. Default (3 + 32) -> 32 x 3 -> 3.
//!
//! Two options, off in the shipped models and refused by `export-onboard` until the onboard
//! format carries them (measured in docs/MEASUREMENTS.md, issue 4): `condition_all`, the code
//! in every layer (each layer's share is again a per-object bias), and `level`, a per-object
//! SDF level c(z) added to the template's value.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::decoder::{DifWeights, FloatLayer};
use super::tangent::{Dense, Mlp};
use super::template_net::TemplateNet;
use super::{MlpConfig, Result};

/// Scale of the last layer's initial weights: the deformation starts near zero, so the template
/// first learns the category's mean shape.
const DEFORM_INIT_SCALE: f32 = 0.1;

/// Configuration of a Deform-Net (the `deform` object of the model JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeformNetConfig {
    /// Hidden widths and activation.
    #[serde(flatten)]
    pub mlp: MlpConfig,
    /// The code conditions every layer, not only the first: layer l >= 1 takes `[h, z]`, so
    /// each gets a per-object bias (free per point once folded).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub condition_all: bool,
    /// A per-object level offset of the SDF from the code, sdf = T(x + D) + c(z): a shell's
    /// wall thinner or thicker than the template's without a deformation across it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub level: bool,
}

impl Default for DeformNetConfig {
    fn default() -> Self {
        Self { mlp: MlpConfig::siren(32, 3), condition_all: false, level: false }
    }
}

/// Deform-Net.
#[derive(Module, Debug)]
pub struct DeformNet {
    /// The MLP (3 + L) -> hidden -> 3.
    pub mlp: Mlp,
    /// With `condition_all`: the code's columns of layers 1.. (L -> out_l each, training form).
    pub cond: Vec<Dense>,
    /// With `level`: the level offset c(z) = z w + b, L -> 1 (zero at the start).
    pub level: Option<Dense>,
}

impl DeformNet {
    /// A freshly initialised Deform-Net for latent codes of `latent_dim`.
    pub fn new(
        cfg: &DeformNetConfig,
        latent_dim: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let mlp = Mlp::init(&cfg.mlp, 3 + latent_dim, 3, DEFORM_INIT_SCALE, rng, device);
        let cond = if cfg.condition_all {
            let sizes = cfg.mlp.layer_sizes(3 + latent_dim, 3);
            let last = sizes.len() - 1;
            // As layer 0's code columns: U(-1/fan, 1/fan), the last layer's scaled down.
            let bound = 1.0 / (3 + latent_dim) as f32;
            sizes[1..]
                .iter()
                .enumerate()
                .map(|(i, &(_, o))| {
                    let scale = if i + 1 == last { DEFORM_INIT_SCALE } else { 1.0 };
                    let w = super::tangent::uniform(rng, latent_dim * o, bound * scale);
                    Dense::from_values(w, vec![0.0; o], latent_dim, o, device)
                })
                .collect()
        } else {
            Vec::new()
        };
        let level = cfg
            .level
            .then(|| Dense::from_values(vec![0.0; latent_dim], vec![0.0], latent_dim, 1, device));
        Self { mlp, cond, level }
    }

    /// The options' layers in model-file form: the code's columns of layers 1.. (folded as
    /// their layers are) and the level offset.
    pub fn options_to_float(&self) -> Result<(Vec<FloatLayer>, Option<FloatLayer>)> {
        let last = self.mlp.layers.len() - 1;
        let cond = (self.cond.iter().enumerate())
            .map(|(i, c)| c.to_float(self.mlp.fold(i + 1, last)))
            .collect::<Result<_>>()?;
        Ok((cond, self.level.as_ref().map(|c| c.to_float(1.0)).transpose()?))
    }

    /// The Deform-Net of model-file weights (the inverse of [`Mlp::to_folded`] and
    /// [`DeformNet::options_to_float`]).
    pub fn from_float(dif: &DifWeights, device: &Device) -> Self {
        let mlp = Mlp::from_folded(&dif.deform.layers, dif.deform.activation, device);
        let last = mlp.layers.len() - 1;
        let cond = (dif.deform_cond.iter().enumerate())
            .map(|(i, c)| Dense::from_float(c, mlp.fold(i + 1, last), device))
            .collect();
        let level = dif.level.as_ref().map(|c| Dense::from_float(c, 1.0, device));
        Self { mlp, cond, level }
    }

    /// `sdf + c(z)` where the net has a level offset.
    pub fn with_level(&self, sdf: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        match &self.level {
            Some(c) => sdf + c.forward(z),
            None => sdf,
        }
    }

    /// The code's share of layers 1.. (`[N, out_l]` each; none without `condition_all`).
    fn shifts(&self, z: &Tensor<2>) -> Vec<Tensor<2>> {
        self.cond.iter().map(|c| c.forward(z.clone())).collect()
    }

    /// Offsets dx at points `x` (`[N, 3]`) of the shapes with codes `z` (`[N, L]`, one row per
    /// point).
    pub fn forward(&self, x: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        let shifts = self.shifts(&z);
        self.mlp.forward_shifted(Tensor::cat(vec![x, z], 1), &shifts)
    }

    /// Offsets and their Jacobian with respect to x: `([N, 3], [3, N, 3])`, block j of the
    /// Jacobian being d dx / d x_j.
    pub fn forward_with_jacobian(&self, x: Tensor<2>, z: Tensor<2>) -> (Tensor<2>, Tensor<3>) {
        let shifts = self.shifts(&z);
        self.mlp.forward_with_tangents_shifted(Tensor::cat(vec![x, z], 1), 3, &shifts)
    }
}

/// Everything the DIF-Decoder's losses need at a batch of points.
#[derive(Debug, Clone)]
pub struct DifEval {
    /// sdf(x) = T(x + D(z, x)), `[N, 1]`.
    pub sdf: Tensor<2>,
    /// d sdf / d x, `[N, 3]` (exact, by tangents).
    pub gradient: Tensor<2>,
    /// Template gradient at the deformed point, grad T(x + dx), `[N, 3]`.
    pub template_gradient: Tensor<2>,
    /// The deformation dx, `[N, 3]`.
    pub offset: Tensor<2>,
    /// d dx / d x, `[3, N, 3]`.
    pub jacobian: Tensor<3>,
}

/// sdf(x) = T(x + D(z, x)) at `x` (`[N, 3]`) with codes `z` (`[N, L]`).
pub fn dif_sdf(
    template: &TemplateNet,
    deform: &DeformNet,
    x: Tensor<2>,
    z: Tensor<2>,
) -> Tensor<2> {
    let dx = deform.forward(x.clone(), z.clone());
    deform.with_level(template.forward(x + dx), z)
}

/// The DIF-Decoder with exact input derivatives: three tangents through each net, then the chain
/// rule d sdf / d x_j = dT/dy_j + sum_i dT/dy_i * d dx_i / d x_j.
pub fn dif_eval(template: &TemplateNet, deform: &DeformNet, x: Tensor<2>, z: Tensor<2>) -> DifEval {
    let [n, _] = x.dims();
    let (dx, jacobian) = deform.forward_with_jacobian(x.clone(), z.clone());
    let (sdf, gt) = template.forward_with_gradient(x + dx.clone());
    let sdf = deform.with_level(sdf, z);
    let through = (gt.clone().unsqueeze_dim::<3>(0) * jacobian.clone())
        .sum_dim(2)
        .reshape([3, n])
        .transpose();
    DifEval { sdf, gradient: gt.clone() + through, template_gradient: gt, offset: dx, jacobian }
}
