//! The neural shape model of the paper's section 3.1: the DIF-Decoder (Template-Net +
//! Deform-Net, sdf(x) = T(x + D(z, x))) and the Shape Encoder (a PointNet over a partial cloud),
//! trained on the CPU with `burn` (flex backend + autodiff), stored as safetensors.
//!
//! Module map (one file per model, as in candle):
//! - [`template_net`]: Template-Net T: R^3 -> R, shared by a category.
//! - [`deform_net`]: Deform-Net D: (z, x) -> dx, conditioned on the latent by concatenation.
//! - [`encoder`]: the Shape Encoder, partial cloud (shape space) -> z.
//! - [`tangent`]: the burn MLP with exact forward-mode input derivatives (three tangents).
//! - [`train`]: auto-decoder training of the DIF-Decoder, then encoder training.
//! - [`fit`]: test-time latent fitting (dense samples, or a partial cloud's surface points).
//! - [`decoder`]: the float decoder in plain Rust (batched SDF + gradient, `Sdf` impl, surface
//!   extraction), the host's fast inference path.
//! - [`io`]: the model files (`<category>.safetensors` + `<category>.json`).
//!
//! # Sizes and activation (what was chosen and why)
//!
//! The default sizes are Template-Net 3 -> 32 -> 32 -> 32 -> 1 and Deform-Net
//! (3 + 32) -> 32 -> 32 -> 32 -> 3 with a 32-d latent: about 2.3k + 3.4k parameters, 4.4k
//! multiply-adds per point for the SDF on the onboard core (the latent's columns folded into a
//! bias). Until 2026-12-22 they were 64 wide (8.6k + 10.7k parameters, 17k multiply-adds): on
//! the held-out shapes the 32-wide models trained with the default budget reconstruct as well
//! or better (Chamfer-L1 mug 0.0140 -> 0.0126, bottle 0.0106 -> 0.0089, bowl 0.0141 -> 0.0133),
//! the bottle's part agreement rose 0.898 -> 0.967 (mug 0.950 -> 0.928, bowl 0.842 -> 0.826),
//! and every stage that queries the decoder is 2-3x faster (docs/MEASUREMENTS.md issue 4).
//! REFERENCE's 128-wide nets (hypernetwork-driven) cost ~16x more per point. `transgrasp train
//! --width W` trains another width. The latent enters Deform-Net by
//! concatenation: the latent's share of layer 0 is a per-object bias, computed once.
//!
//! Activation: SIREN sine with w0 = 30 and SIREN's initialisation, as REFERENCE. During training
//! the parameters are kept in SIREN's form (h = sin(w0 (W a + b))) so Adam sees SIREN's
//! parameterisation; the model files store w0 folded into W and b (h = sin(W a + b)), per the
//! shared model-file convention.

pub mod data;
pub mod decoder;
pub mod deform_net;
pub mod encoder;
pub mod eval;
pub mod fit;
pub mod io;
pub mod tangent;
pub mod template_net;
pub mod train;

use serde::{Deserialize, Serialize};

/// The hidden-layer activation of an MLP (the last layer of every net is linear).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivationKind {
    /// SIREN sine: h = sin(w0 (W a + b)) in training form, sin(W a + b) once folded.
    Sine,
    /// max(0, z).
    Relu,
    /// log(1 + exp(beta z)) / beta.
    Softplus,
}

/// An activation with its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Activation {
    /// Which function.
    pub kind: ActivationKind,
    /// SIREN frequency (only for [`ActivationKind::Sine`]).
    pub w0: f32,
    /// Softplus sharpness (only for [`ActivationKind::Softplus`]).
    pub beta: f32,
}

impl Activation {
    /// The scale folded into W and b of a hidden layer when exporting (w0 for sine, 1 otherwise).
    pub fn fold_scale(&self) -> f32 {
        match self.kind {
            ActivationKind::Sine => self.w0,
            _ => 1.0,
        }
    }

    /// Value of the activation at a folded pre-activation `z`.
    #[inline]
    pub fn value_folded(&self, z: f32) -> f32 {
        match self.kind {
            ActivationKind::Sine => z.sin(),
            ActivationKind::Relu => z.max(0.0),
            ActivationKind::Softplus => {
                let bz = self.beta * z;
                if bz > 20.0 { z } else { bz.exp().ln_1p() / self.beta }
            }
        }
    }

    /// Value and derivative of the activation at a pre-activation `z` already multiplied by the
    /// fold scale (the form the model files store).
    #[inline]
    pub fn eval_folded(&self, z: f32) -> (f32, f32) {
        match self.kind {
            ActivationKind::Sine => (z.sin(), z.cos()),
            ActivationKind::Relu => {
                if z > 0.0 {
                    (z, 1.0)
                } else {
                    (0.0, 0.0)
                }
            }
            ActivationKind::Softplus => {
                let bz = self.beta * z;
                // Stable softplus and sigmoid.
                let v = if bz > 20.0 { z } else { bz.exp().ln_1p() / self.beta };
                let s = 1.0 / (1.0 + (-bz).exp());
                (v, s)
            }
        }
    }
}

/// Widths and activation of one MLP (the serde form of the model-file convention).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Widths of the hidden layers.
    pub hidden: Vec<usize>,
    /// Hidden-layer activation.
    pub activation: ActivationKind,
    /// SIREN frequency of the sine layers (informative in the files: already folded into W, b).
    #[serde(default = "default_w0")]
    pub w0: f32,
    /// Softplus sharpness.
    #[serde(default = "default_beta")]
    pub beta: f32,
}

fn default_w0() -> f32 {
    30.0
}

fn default_beta() -> f32 {
    100.0
}

impl MlpConfig {
    /// A SIREN MLP with `depth` hidden layers of `width`.
    pub fn siren(width: usize, depth: usize) -> Self {
        Self { hidden: vec![width; depth], activation: ActivationKind::Sine, w0: 30.0, beta: 100.0 }
    }

    /// The activation of the hidden layers.
    pub fn activation(&self) -> Activation {
        Activation { kind: self.activation, w0: self.w0, beta: self.beta }
    }

    /// Layer sizes `(in, out)` from `input` through the hidden layers to `output`.
    pub fn layer_sizes(&self, input: usize, output: usize) -> Vec<(usize, usize)> {
        let mut sizes = Vec::with_capacity(self.hidden.len() + 1);
        let mut prev = input;
        for &w in &self.hidden {
            sizes.push((prev, w));
            prev = w;
        }
        sizes.push((prev, output));
        sizes
    }
}

/// Errors of the network code.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NnError {
    /// A model file could not be read or written.
    #[error("model file {path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A safetensors file is malformed or lacks a tensor.
    #[error("model weights {path}: {message}")]
    Weights {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A model JSON is malformed.
    #[error("model config {path}: {source} (re-run `transgrasp train` to rewrite it)")]
    Config {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: serde_json::Error,
    },
    /// A tensor has the wrong shape for the config.
    #[error("tensor {name}: shape {got:?}, the config expects {expected:?}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Shape found.
        got: Vec<usize>,
        /// Shape expected.
        expected: Vec<usize>,
    },
    /// The training data cannot train anything.
    #[error("training data: {0}")]
    Data(String),
    /// Training produced non-finite values.
    #[error("training diverged at step {step} (loss {loss}); lower the learning rate")]
    Diverged {
        /// Step.
        step: usize,
        /// Loss value.
        loss: f32,
    },
    /// An input point cloud is unusable.
    #[error("point cloud: {0}")]
    Cloud(String),
}

/// Result alias of this module.
pub type Result<T> = std::result::Result<T, NnError>;
