//! The Shape Encoder: a PointNet (shared per-point MLP, max-pool, MLP head) from a partial point
//! cloud in shape space to the latent code z of the DIF-Decoder.
//!
//! REFERENCE: per point 3 -> 64 -> 128 -> 1024, max-pool, 1024 -> 512 -> 256 -> 128 -> latent,
//! 1024 input points, no transform nets. Here, by default, 3 -> 64 -> 128 -> 256, max-pool,
//! 256 -> 256 -> 128 -> L over 512 points (144k parameters, 578 kB): the code is 32-d, not 128,
//! and a pooled feature 8x wider than the code is enough for it; that keeps encoder training at
//! ~0.2 s per step of 16 clouds on this shared 2-core machine.
//! ReLU everywhere but the last layer.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::decoder::FloatLayer;
use super::tangent::{Dense, uniform, values};
use super::{NnError, Result};

/// Configuration of the Shape Encoder (the `encoder` object of the model JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    /// Widths of the shared per-point layers (the last is the pooled feature size).
    pub point: Vec<usize>,
    /// Widths of the hidden head layers (then a linear layer to the latent).
    pub head: Vec<usize>,
    /// Points per input cloud.
    pub n_points: usize,
    /// Activation of every layer but the last ("relu").
    #[serde(default = "relu_name")]
    pub activation: String,
}

fn relu_name() -> String {
    "relu".into()
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            point: vec![64, 128, 256],
            head: vec![256, 128],
            n_points: 512,
            activation: relu_name(),
        }
    }
}

/// The Shape Encoder (burn, for training).
#[derive(Module, Debug)]
pub struct ShapeEncoder {
    /// Shared per-point layers (ReLU after each).
    pub point: Vec<Dense>,
    /// Head layers (ReLU after each but the last).
    pub head: Vec<Dense>,
}

fn init_layer(
    n_in: usize,
    n_out: usize,
    scale: f32,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Dense {
    // He-uniform weights for ReLU nets, zero biases.
    let bound = scale * (6.0 / n_in as f32).sqrt();
    Dense::from_values(uniform(rng, n_in * n_out, bound), vec![0.0; n_out], n_in, n_out, device)
}

impl ShapeEncoder {
    /// A freshly initialised encoder producing codes of `latent_dim`.
    pub fn new(
        cfg: &EncoderConfig,
        latent_dim: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let mut prev = 3;
        let mut point = Vec::new();
        for &w in &cfg.point {
            point.push(init_layer(prev, w, 1.0, rng, device));
            prev = w;
        }
        let mut head = Vec::new();
        for &w in &cfg.head {
            head.push(init_layer(prev, w, 1.0, rng, device));
            prev = w;
        }
        // A small last layer: the codes are O(0.01-0.1).
        head.push(init_layer(prev, latent_dim, 0.01, rng, device));
        Self { point, head }
    }

    /// Codes `[B, L]` of `B` clouds of `P` points (`[B, P, 3]`).
    pub fn forward(&self, clouds: Tensor<3>) -> Tensor<2> {
        let [b, p, _] = clouds.dims();
        let mut a = clouds.reshape([b * p, 3]);
        for layer in &self.point {
            a = layer.forward(a).clamp_min(0.0);
        }
        let [_, c] = a.dims();
        let mut g = a.reshape([b, p, c]).max_dim(1).reshape([b, c]);
        let last = self.head.len() - 1;
        for (l, layer) in self.head.iter().enumerate() {
            g = layer.forward(g);
            if l != last {
                g = g.clamp_min(0.0);
            }
        }
        g
    }

    /// The plain-Rust form of the trained encoder.
    pub fn to_weights(&self, n_points: usize) -> Result<EncoderWeights> {
        let conv = |layers: &[Dense]| -> Result<Vec<FloatLayer>> {
            layers
                .iter()
                .map(|d| {
                    let (n_in, n_out) = d.dims();
                    let w = values(d.weight.val())?;
                    let mut weight = vec![0.0; n_in * n_out];
                    for i in 0..n_in {
                        for o in 0..n_out {
                            weight[o * n_in + i] = w[i * n_out + o];
                        }
                    }
                    Ok(FloatLayer { weight, bias: values(d.bias.val())?, n_in, n_out })
                })
                .collect()
        };
        Ok(EncoderWeights { point: conv(&self.point)?, head: conv(&self.head)?, n_points })
    }
}

/// The Shape Encoder in plain Rust (model-file form, weights `[out, in]`): inference.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderWeights {
    /// Per-point layers.
    pub point: Vec<FloatLayer>,
    /// Head layers.
    pub head: Vec<FloatLayer>,
    /// Points the encoder was trained on per cloud.
    pub n_points: usize,
}

fn dense_relu(layer: &FloatLayer, a: &[f32], relu: bool) -> Vec<f32> {
    (0..layer.n_out)
        .map(|o| {
            let w = &layer.weight[o * layer.n_in..(o + 1) * layer.n_in];
            let v = layer.bias[o] + dot(w, a);
            if relu { v.max(0.0) } else { v }
        })
        .collect()
}

/// `sum_i w_i a_i` in eight interleaved partial sums (one running sum is a chain of dependent
/// additions that LLVM may not reorder; eight are vector lanes: the head's matrix-vector
/// products were 3% of an estimate).
fn dot(w: &[f32], a: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (w8, a8) = (w.chunks_exact(8), a.chunks_exact(8));
    let rest: f32 = w8.remainder().iter().zip(a8.remainder()).map(|(x, y)| x * y).sum();
    for (wc, ac) in w8.zip(a8) {
        for ((s, x), y) in acc.iter_mut().zip(wc).zip(ac) {
            *s += x * y;
        }
    }
    acc.iter().sum::<f32>() + rest
}

impl EncoderWeights {
    /// The latent code of a partial cloud in shape space. Clouds larger than the training size
    /// are subsampled (seeded, so the same cloud gives the same code); an empty cloud is an error.
    pub fn encode(&self, cloud: &[[f32; 3]]) -> Result<Vec<f32>> {
        if cloud.is_empty() {
            return Err(NnError::Cloud("the partial cloud is empty: nothing to encode".into()));
        }
        if cloud.iter().any(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(NnError::Cloud("the partial cloud holds a non-finite coordinate".into()));
        }
        let pts = subsample(cloud, self.n_points, 0);
        // The per-point layers on all points at once (one GEMM each), then the max-pool.
        let mut a: Vec<f32> = pts.iter().flatten().copied().collect();
        let mut b = Vec::new();
        for layer in &self.point {
            layer.forward_rows(&a, pts.len(), &mut b);
            for v in &mut b {
                *v = v.max(0.0);
            }
            std::mem::swap(&mut a, &mut b);
        }
        let c = self.point.last().map_or(3, |l| l.n_out);
        let mut pooled = vec![f32::NEG_INFINITY; c];
        for row in a.chunks_exact(c) {
            for (m, v) in pooled.iter_mut().zip(row) {
                *m = m.max(*v);
            }
        }
        let last = self.head.len() - 1;
        let mut g = pooled;
        for (l, layer) in self.head.iter().enumerate() {
            g = dense_relu(layer, &g, l != last);
        }
        Ok(g)
    }
}

/// `n` points of `cloud`: a seeded random subset when larger, all of them (cycled) when smaller.
pub fn subsample(cloud: &[[f32; 3]], n: usize, seed: u64) -> Vec<[f32; 3]> {
    if cloud.len() == n || cloud.is_empty() {
        return cloud.to_vec();
    }
    if cloud.len() > n {
        let mut idx: Vec<usize> = (0..cloud.len()).collect();
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        idx.truncate(n);
        idx.sort_unstable();
        idx.into_iter().map(|i| cloud[i]).collect()
    } else {
        (0..n).map(|i| cloud[i % cloud.len()]).collect()
    }
}
