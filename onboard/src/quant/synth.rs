//! Synthetic `.tgq` models with random weights in the trained models' regime, for tests and
//! benches (feature `std`: it builds the image in a `Vec`). Deterministic: the same seed and
//! shape give the same bytes. The onboard crate has no `rand`; a SplitMix64 stream stands in.

use std::vec::Vec;

use super::format::{Activation, LayerSpec, ModelSpec, NetSpec, POINT_DIM, emit, encoded_len};

/// Shape of a synthetic model.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthShape {
    /// Latent size.
    pub latent_dim: usize,
    /// Template-Net hidden widths.
    pub template_hidden: Vec<usize>,
    /// Deform-Net hidden widths.
    pub deform_hidden: Vec<usize>,
    /// Hidden activation of both nets.
    pub activation: Activation,
}

impl SynthShape {
    /// The networks engineer's default sizes: 32-d latent, 3 hidden layers of `width`.
    pub fn siren(width: usize, latent_dim: usize) -> Self {
        Self {
            latent_dim,
            template_hidden: std::vec![width; 3],
            deform_hidden: std::vec![width; 3],
            activation: Activation::Sine,
        }
    }
}

/// SplitMix64: a tiny seeded generator.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-a, a).
    pub fn uniform(&mut self, a: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        (2.0 * u - 1.0) * a
    }
}

struct OwnedLayer {
    in_dim: usize,
    out_dim: usize,
    point_weights: Vec<f32>,
    scales: Vec<f32>,
    weights: Vec<i8>,
    bias: Vec<f32>,
}

impl OwnedLayer {
    fn spec(&self) -> LayerSpec<'_> {
        LayerSpec {
            in_dim: self.in_dim,
            out_dim: self.out_dim,
            point_weights: &self.point_weights,
            scales: &self.scales,
            weights: &self.weights,
            bias: &self.bias,
        }
    }
}

fn int8_block(rng: &mut SplitMix64, n: usize) -> Vec<i8> {
    (0..n).map(|_| rng.uniform(127.5).round().clamp(-127.0, 127.0) as i8).collect()
}

fn net_layers(
    rng: &mut SplitMix64,
    input: usize,
    hidden: &[usize],
    output: usize,
    deform: bool,
    act: Activation,
) -> Vec<OwnedLayer> {
    // SIREN's initialisation with w0 = 30 folded in (first layer U(+-w0/in), hidden
    // U(+-sqrt(6/in))); ReLU/softplus use He-like U(+-sqrt(6/in)) everywhere. The last layer
    // is scaled down so the Deform-Net's offsets stay a few hundredths.
    let w0 = if act == Activation::Sine { 30.0 } else { 1.0 };
    let mut dims = std::vec![input];
    dims.extend_from_slice(hidden);
    dims.push(output);
    let n = dims.len() - 1;
    let mut layers = Vec::new();
    for (i, w) in dims.windows(2).enumerate() {
        let [in_dim, out_dim] = *w else { continue };
        let last = i + 1 == n;
        let bound = if i == 0 && act == Activation::Sine {
            w0 / in_dim as f32
        } else {
            (6.0 / in_dim as f32).sqrt()
        } * if last && deform {
            0.02
        } else if last {
            0.3
        } else {
            1.0
        };
        let bias_bound = if last { 0.01 } else { (1.0 / in_dim as f32).sqrt() * w0.min(3.0) };
        let bias = (0..out_dim).map(|_| rng.uniform(bias_bound)).collect();
        let layer = if i == 0 {
            let point_weights = (0..3 * out_dim).map(|_| rng.uniform(bound)).collect();
            let latent = in_dim - POINT_DIM;
            let (scales, weights) = if deform {
                ((0..out_dim).map(|_| bound / 127.0).collect(), int8_block(rng, out_dim * latent))
            } else {
                (Vec::new(), Vec::new())
            };
            OwnedLayer { in_dim, out_dim, point_weights, scales, weights, bias }
        } else {
            let scales = (0..out_dim)
                .map(|_| bound / 127.0 * (0.5 + 0.5 * rng.uniform(1.0).abs()))
                .collect();
            let weights = int8_block(rng, out_dim * in_dim);
            OwnedLayer { in_dim, out_dim, point_weights: Vec::new(), scales, weights, bias }
        };
        layers.push(layer);
    }
    layers
}

/// A random model of `shape`, as a `.tgq` image.
pub fn random_model(seed: u64, shape: &SynthShape) -> Result<Vec<u8>, super::format::EmitError> {
    let mut rng = SplitMix64::new(seed);
    let t = net_layers(&mut rng, POINT_DIM, &shape.template_hidden, 1, false, shape.activation);
    let d = net_layers(
        &mut rng,
        POINT_DIM + shape.latent_dim,
        &shape.deform_hidden,
        3,
        true,
        shape.activation,
    );
    let ts: Vec<LayerSpec<'_>> = t.iter().map(OwnedLayer::spec).collect();
    let ds: Vec<LayerSpec<'_>> = d.iter().map(OwnedLayer::spec).collect();
    let spec = ModelSpec {
        latent_dim: shape.latent_dim,
        template: NetSpec { activation: shape.activation, layers: &ts },
        deform: NetSpec { activation: shape.activation, layers: &ds },
    };
    let mut out = std::vec![0u8; encoded_len(&spec)?];
    let n = emit(&spec, &mut out)?;
    out.truncate(n);
    Ok(out)
}

/// A random latent code (entries U(-0.1, 0.1), the scale of fitted codes).
pub fn random_latent(seed: u64, latent_dim: usize) -> Vec<f32> {
    let mut rng = SplitMix64::new(seed ^ 0x5A5A_5A5A);
    (0..latent_dim).map(|_| rng.uniform(0.1)).collect()
}
