//! Export of a trained float DIF-Decoder to the onboard core's quantized `.tgq` image, and the
//! float reference the export is judged against.
//!
//! Input: the shared model-file convention (`<category>.safetensors`, all f32, tensors
//! `template.{i}.weight` `[out, in]` / `.bias`, `deform.{i}.*` with Deform-Net layer 0 columns
//! `[x0, x1, x2, z0..z_{L-1}]`; `<category>.json` with `latent_dim`, `template` and `deform`
//! objects holding `hidden`, `activation` (`sine` with w0 folded, `relu`, `softplus` with
//! `beta`)). Output: `onboard/FORMAT.md`'s layout, written by
//! [`transgrasp_onboard::quant::emit`].
//!
//! Quantization: layer 0's point columns stay f32 (3 per neuron; SIREN's w0 makes them the
//! largest weights); every other weight becomes int8 with one scale per output row,
//! `s_r = max_j |W_rj| / 127`, `q = round(W / s)`. Biases stay f32, corrected for the mean
//! rounding error of their row at the layer's mean input over the box (bias correction, as in
//! Nagel et al., "Data-Free Quantization", 2019), which removes the systematic part of the
//! error in ReLU/softplus nets whose activations have non-zero means.
//!
//! [`FloatModel::sdf_gradient`] is the reference: a plain per-point f32 forward with three
//! forward-mode tangents, independent of both the training code and the onboard kernels, so a
//! comparison through it tests the quantization and nothing else.

use std::collections::HashMap;
use std::path::Path;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::Deserialize;
use transgrasp_onboard::quant::{
    Activation, Decoder, EmitError, LayerSpec, Model, ModelSpec, NetKind, NetSpec, emit,
    encoded_len,
};
use transgrasp_onboard::{Sdf, Vec3};

/// Errors of the export.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExportError {
    /// A model file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The JSON config is malformed.
    #[error("model config: {0}")]
    Config(String),
    /// The safetensors file is malformed, lacks a tensor or has a wrong shape.
    #[error("model weights: {0}")]
    Weights(String),
    /// The model does not fit the onboard format (a capacity or a shape rule).
    #[error("cannot export for the onboard core: {0}")]
    Format(#[from] EmitError),
    /// The written image failed to parse back (a bug, or non-finite weights).
    #[error("exported image does not validate: {0}")]
    Validate(#[from] transgrasp_onboard::quant::FormatError),
    /// A latent code is unusable.
    #[error("latent code: {0}")]
    Latent(#[from] transgrasp_onboard::quant::SetupError),
}

/// Result alias of this module.
pub type Result<T> = std::result::Result<T, ExportError>;

/// Activation names of the convention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivationName {
    /// sin(W a + b), w0 folded.
    Sine,
    /// max(0, .).
    Relu,
    /// log(1 + exp(beta .)) / beta.
    Softplus,
}

/// One net's config (the fields the export needs; others are ignored).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
pub struct NetConfig {
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: ActivationName,
    /// Softplus sharpness (the networks code's default, 100, when absent).
    #[serde(default = "default_beta")]
    pub beta: f32,
    /// The code conditions every layer of the Deform-Net (`train --deform-condition-all`),
    /// which the onboard format does not carry yet: such a model is refused, not exported
    /// without its code's later columns.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub condition_all: bool,
    /// The model's per-object level offset (`train --level-offset`): refused as
    /// `condition_all` is.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub level: bool,
}

fn default_beta() -> f32 {
    100.0
}

impl NetConfig {
    /// A SIREN net with `depth` hidden layers of `width`.
    pub fn siren(width: usize, depth: usize) -> Self {
        Self {
            hidden: vec![width; depth],
            activation: ActivationName::Sine,
            beta: 100.0,
            condition_all: false,
            level: false,
        }
    }

    fn onboard_activation(&self) -> Activation {
        match self.activation {
            ActivationName::Sine => Activation::Sine,
            ActivationName::Relu => Activation::Relu,
            ActivationName::Softplus => Activation::Softplus { beta: self.beta },
        }
    }
}

/// The model JSON's network part.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
pub struct ExportConfig {
    /// Latent size L.
    pub latent_dim: usize,
    /// Template-Net.
    pub template: NetConfig,
    /// Deform-Net.
    pub deform: NetConfig,
}

/// One float layer, `weight` row-major `[out][in]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatLayer {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Weights `[out][in]`.
    pub weight: Vec<f32>,
    /// Biases.
    pub bias: Vec<f32>,
}

/// One float network.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatNet {
    /// Hidden activation.
    pub activation: Activation,
    /// Layers, input first; the last is linear.
    pub layers: Vec<FloatLayer>,
}

/// The float DIF-Decoder of a model file.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatModel {
    /// The config it was read with.
    pub config: ExportConfig,
    /// Template-Net.
    pub template: FloatNet,
    /// Deform-Net.
    pub deform: FloatNet,
    /// Fitted training codes (`latents` tensor), if present.
    pub latents: Vec<Vec<f32>>,
}

fn act_eval(a: Activation, h: f32) -> (f32, f32) {
    match a {
        Activation::Sine => h.sin_cos(),
        Activation::Relu => {
            if h > 0.0 {
                (h, 1.0)
            } else {
                (0.0, 0.0)
            }
        }
        Activation::Softplus { beta } => {
            let bh = beta * h;
            let v = if bh > 20.0 { h } else { bh.exp().ln_1p() / beta };
            (v, 1.0 / (1.0 + (-bh).exp()))
        }
    }
}

impl FloatNet {
    /// Value-only forward that also returns each layer's input.
    fn forward_recording(&self, x: &[f32]) -> (Vec<f32>, Vec<Vec<f32>>) {
        let mut cur = x.to_vec();
        let mut inputs = Vec::with_capacity(self.layers.len());
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            let next: Vec<f32> = l
                .weight
                .chunks_exact(l.in_dim)
                .zip(&l.bias)
                .map(|(row, b)| {
                    let h = b + row.iter().zip(&cur).map(|(w, a)| w * a).sum::<f32>();
                    if i + 1 < n { act_eval(self.activation, h).0 } else { h }
                })
                .collect();
            inputs.push(std::mem::replace(&mut cur, next));
        }
        (cur, inputs)
    }

    /// Forward with tangents: `x[k] = [value, d/dx, d/dy, d/dz]` per input channel.
    fn forward(&self, x: &[[f32; 4]]) -> Vec<[f32; 4]> {
        let mut cur = x.to_vec();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            let mut next = Vec::with_capacity(l.out_dim);
            for (row, b) in l.weight.chunks_exact(l.in_dim).zip(&l.bias) {
                let mut h = [*b, 0.0, 0.0, 0.0];
                for (w, a) in row.iter().zip(&cur) {
                    for (hc, ac) in h.iter_mut().zip(a) {
                        *hc += w * ac;
                    }
                }
                if i + 1 < n {
                    let (v, d) = act_eval(self.activation, h[0]);
                    h = [v, h[1] * d, h[2] * d, h[3] * d];
                }
                next.push(h);
            }
            cur = next;
        }
        cur
    }
}

fn read_tensor(st: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let t = st.tensor(name).map_err(|e| ExportError::Weights(format!("tensor {name}: {e}")))?;
    if t.dtype() != Dtype::F32 {
        return Err(ExportError::Weights(format!(
            "tensor {name} is {:?}, expected F32",
            t.dtype()
        )));
    }
    if t.shape() != shape {
        return Err(ExportError::Weights(format!(
            "tensor {name} has shape {:?}, the config implies {shape:?}",
            t.shape()
        )));
    }
    let v: Vec<f32> =
        t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if v.iter().any(|x| !x.is_finite()) {
        return Err(ExportError::Weights(format!("tensor {name} holds NaN or infinity")));
    }
    Ok(v)
}

fn dims(input: usize, hidden: &[usize], output: usize) -> Vec<(usize, usize)> {
    let mut d = vec![input];
    d.extend_from_slice(hidden);
    d.push(output);
    d.windows(2).map(|w| (w[0], w[1])).collect()
}

impl FloatModel {
    /// Reads a model from its safetensors and JSON files.
    pub fn load(weights: &Path, config: &Path) -> Result<Self> {
        let read = |p: &Path| {
            std::fs::read(p).map_err(|source| ExportError::Io { path: p.to_path_buf(), source })
        };
        let json = read(config)?;
        let cfg: ExportConfig = serde_json::from_slice(&json)
            .map_err(|e| ExportError::Config(format!("{}: {e}", config.display())))?;
        Self::from_bytes(&read(weights)?, cfg)
    }

    /// Reads a model from safetensors bytes and its config.
    pub fn from_bytes(safetensors: &[u8], config: ExportConfig) -> Result<Self> {
        let st = SafeTensors::deserialize(safetensors)
            .map_err(|e| ExportError::Weights(format!("not a safetensors file: {e}")))?;
        for (set, flag, what) in [
            (
                config.deform.condition_all,
                "--deform-condition-all",
                "the code in every Deform-Net layer",
            ),
            (config.deform.level, "--level-offset", "a per-object level offset"),
        ] {
            if set {
                return Err(ExportError::Config(format!(
                    "the model has {what} (`train {flag}`), which the onboard format \
                     (version 1) does not carry: export a model trained without that flag"
                )));
            }
        }
        let net = |prefix: &str, c: &NetConfig, input: usize, output: usize| -> Result<FloatNet> {
            let layers = dims(input, &c.hidden, output)
                .into_iter()
                .enumerate()
                .map(|(i, (in_dim, out_dim))| {
                    Ok(FloatLayer {
                        in_dim,
                        out_dim,
                        weight: read_tensor(
                            &st,
                            &format!("{prefix}.{i}.weight"),
                            &[out_dim, in_dim],
                        )?,
                        bias: read_tensor(&st, &format!("{prefix}.{i}.bias"), &[out_dim])?,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            Ok(FloatNet { activation: c.onboard_activation(), layers })
        };
        let template = net("template", &config.template, 3, 1)?;
        let deform = net("deform", &config.deform, 3 + config.latent_dim, 3)?;
        let latents = match st.tensor("latents") {
            Ok(t) if t.shape().len() == 2 && t.shape()[1] == config.latent_dim => {
                let flat = read_tensor(&st, "latents", t.shape())?;
                flat.chunks_exact(config.latent_dim.max(1)).map(<[f32]>::to_vec).collect()
            }
            Ok(t) => {
                return Err(ExportError::Weights(format!(
                    "tensor latents has shape {:?}, expected [n, {}]",
                    t.shape(),
                    config.latent_dim
                )));
            }
            Err(_) => Vec::new(),
        };
        Ok(Self { config, template, deform, latents })
    }

    /// The model as safetensors bytes in the convention (tests and tools write random models
    /// with it).
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        for (prefix, net) in [("template", &self.template), ("deform", &self.deform)] {
            for (i, l) in net.layers.iter().enumerate() {
                owned.push((
                    format!("{prefix}.{i}.weight"),
                    vec![l.out_dim, l.in_dim],
                    bytes(&l.weight),
                ));
                owned.push((format!("{prefix}.{i}.bias"), vec![l.out_dim], bytes(&l.bias)));
            }
        }
        if !self.latents.is_empty() {
            let flat: Vec<f32> = self.latents.concat();
            owned.push((
                "latents".into(),
                vec![self.latents.len(), self.config.latent_dim],
                bytes(&flat),
            ));
        }
        let views = owned
            .iter()
            .map(|(n, s, d)| {
                TensorView::new(Dtype::F32, s.clone(), d)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| ExportError::Weights(e.to_string()))
            })
            .collect::<Result<HashMap<_, _>>>()?;
        safetensors::serialize(views, None).map_err(|e| ExportError::Weights(e.to_string()))
    }

    /// A random model of `config` in the trained models' regime. Sine: SIREN's initialisation
    /// with w0 = 30 folded into W and b of the hidden layers (layer 0 U(+-w0/in), hidden
    /// U(+-sqrt(6/in)), PyTorch's bias U(+-1/sqrt(in)) times w0, output layer U(+-sqrt(6/in)/w0)).
    /// ReLU/softplus: U(+-sqrt(6/in)) weights, small biases. Then the Template-Net's output
    /// layer is rescaled so that the median |grad sdf| over the box is 1, as a trained SDF's
    /// is, so that distance errors are in shape units. `latents` gets four codes U(+-0.1).
    pub fn random(config: &ExportConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut net = |c: &NetConfig, input: usize, output: usize| {
            let sine = c.activation == ActivationName::Sine;
            let w0 = if sine { 30.0f32 } else { 1.0 };
            let d = dims(input, &c.hidden, output);
            let n = d.len();
            let layers = d
                .into_iter()
                .enumerate()
                .map(|(i, (in_dim, out_dim))| {
                    let last = i + 1 == n;
                    let fan = in_dim as f32;
                    let bound = if sine && i == 0 {
                        w0 / fan
                    } else if sine && last {
                        (6.0 / fan).sqrt() / w0
                    } else {
                        (6.0 / fan).sqrt()
                    };
                    let bias_bound = if last { 1.0 / fan.sqrt() / w0 } else { w0 / fan.sqrt() };
                    let mut u = |b: f32| rng.random_range(-b..b);
                    let weight = (0..in_dim * out_dim).map(|_| u(bound)).collect();
                    let bias = (0..out_dim).map(|_| u(bias_bound)).collect();
                    FloatLayer { in_dim, out_dim, weight, bias }
                })
                .collect();
            FloatNet { activation: c.onboard_activation(), layers }
        };
        let template = net(&config.template, 3, 1);
        let deform = net(&config.deform, 3 + config.latent_dim, 3);
        let latents = (0..4)
            .map(|_| (0..config.latent_dim).map(|_| rng.random_range(-0.1f32..0.1)).collect())
            .collect();
        let mut model = Self { config: config.clone(), template, deform, latents };
        let z = model.latents[0].clone();
        let mut norms: Vec<f32> = (0..256)
            .map(|_| {
                let p = [0; 3].map(|_: i32| rng.random_range(-0.5f32..0.5));
                let (_, g) = model.sdf_gradient(&z, p);
                (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt()
            })
            .collect();
        norms.sort_by(f32::total_cmp);
        let median = norms[norms.len() / 2];
        if median.is_finite()
            && median > 0.0
            && let Some(last) = model.template.layers.last_mut()
        {
            last.weight.iter_mut().chain(last.bias.iter_mut()).for_each(|w| *w /= median);
        }
        model
    }

    /// The reference: SDF and its gradient at shape-space point `p` for latent `z`.
    pub fn sdf_gradient(&self, z: &[f32], p: [f32; 3]) -> (f32, [f32; 3]) {
        let mut x = vec![[p[0], 1.0, 0.0, 0.0], [p[1], 0.0, 1.0, 0.0], [p[2], 0.0, 0.0, 1.0]];
        x.extend(z.iter().map(|&zi| [zi, 0.0, 0.0, 0.0]));
        let d = self.deform.forward(&x);
        let y: Vec<[f32; 4]> = x
            .iter()
            .take(3)
            .zip(&d)
            .map(|(a, b)| [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]])
            .collect();
        let t = self.template.forward(&y);
        let o = t.first().copied().unwrap_or([f32::NAN; 4]);
        (o[0], [o[1], o[2], o[3]])
    }

    /// Mean input of every layer of (Template-Net, Deform-Net) over `n` uniform points in the
    /// box, for latent `z`: the statistics the exporter's bias correction uses.
    pub fn layer_input_means(&self, z: &[f32], n: usize, seed: u64) -> [Vec<Vec<f64>>; 2] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let zeros = |net: &FloatNet| -> Vec<Vec<f64>> {
            net.layers.iter().map(|l| vec![0.0; l.in_dim]).collect()
        };
        let (mut tm, mut dm) = (zeros(&self.template), zeros(&self.deform));
        for _ in 0..n {
            let p = [0; 3].map(|_: i32| rng.random_range(-0.5f32..0.5));
            let mut x = p.to_vec();
            x.extend_from_slice(z);
            let (d, d_in) = self.deform.forward_recording(&x);
            let y: Vec<f32> = p.iter().zip(&d).map(|(a, b)| a + b).collect();
            let (_, t_in) = self.template.forward_recording(&y);
            for (means, inputs) in [(&mut tm, t_in), (&mut dm, d_in)] {
                for (m, inp) in means.iter_mut().zip(inputs) {
                    for (mj, a) in m.iter_mut().zip(inp) {
                        *mj += f64::from(a) / n.max(1) as f64;
                    }
                }
            }
        }
        [tm, dm]
    }

    /// The mean of the fitted codes (zeros without any): the latent the exporter calibrates on.
    pub fn mean_latent(&self) -> Vec<f32> {
        let mut m = vec![0.0f32; self.config.latent_dim];
        for z in &self.latents {
            for (mi, zi) in m.iter_mut().zip(z) {
                *mi += zi / self.latents.len() as f32;
            }
        }
        m
    }

    /// A latent code to check the export with: the first fitted code, else zeros.
    pub fn check_latent(&self) -> Vec<f32> {
        self.latents.first().cloned().unwrap_or_else(|| vec![0.0; self.config.latent_dim])
    }
}

/// Quantization error of one layer's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerReport {
    /// Which net.
    pub net: NetKind,
    /// Layer index.
    pub index: usize,
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// How the weights are stored (`"f32 point + int8 latent"`, `"f32"`, `"int8"`).
    pub storage: &'static str,
    /// Largest |W - dequantized W|.
    pub max_abs_error: f32,
    /// ||W - dequantized W|| / ||W|| (Frobenius).
    pub rel_rms_error: f32,
}

/// An exported image with its per-layer report.
#[derive(Debug, Clone)]
pub struct Exported {
    /// The `.tgq` bytes.
    pub bytes: Vec<u8>,
    /// Per-layer quantization error.
    pub layers: Vec<LayerReport>,
}

/// Per-row symmetric int8 quantization of `[rows][cols]` weights: (q, scales).
fn quantize_rows(w: &[f32], cols: usize) -> (Vec<i8>, Vec<f32>) {
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::new();
    if cols == 0 {
        return (q, scales);
    }
    for row in w.chunks_exact(cols) {
        let max = row.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let s = max / 127.0;
        scales.push(s);
        q.extend(
            row.iter()
                .map(|x| if s > 0.0 { (x / s).round().clamp(-127.0, 127.0) as i8 } else { 0 }),
        );
    }
    (q, scales)
}

struct QuantLayer {
    point_weights: Vec<f32>,
    weights: Vec<i8>,
    scales: Vec<f32>,
    bias: Vec<f32>,
}

/// Uniform box points the bias correction averages over.
pub const CALIBRATION_POINTS: usize = 2048;

/// Quantizes `model` and writes the `.tgq` image (validated by parsing it back).
pub fn quantize(model: &FloatModel) -> Result<Exported> {
    let mut reports = Vec::new();
    let mut quant: Vec<Vec<QuantLayer>> = Vec::new();
    let means = model.layer_input_means(&model.mean_latent(), CALIBRATION_POINTS, 0);
    for ((kind, net), net_means) in
        [(NetKind::Template, &model.template), (NetKind::Deform, &model.deform)]
            .into_iter()
            .zip(&means)
    {
        let mut layers = Vec::new();
        for ((index, l), mean_in) in net.layers.iter().enumerate().zip(net_means) {
            let (point_weights, int_part, int_cols) = if index == 0 {
                let pw: Vec<f32> =
                    l.weight.chunks_exact(l.in_dim).flat_map(|r| r[..3].to_vec()).collect();
                let lat: Vec<f32> =
                    l.weight.chunks_exact(l.in_dim).flat_map(|r| r[3..].to_vec()).collect();
                (pw, lat, l.in_dim - 3)
            } else {
                (Vec::new(), l.weight.clone(), l.in_dim)
            };
            let (weights, scales) = quantize_rows(&int_part, int_cols);
            // Error over the whole weight matrix (the f32 columns contribute zero).
            let mut err2 = 0.0f64;
            let mut norm2 = 0.0f64;
            let mut max_abs = 0.0f32;
            if int_cols > 0 {
                for ((row, qrow), s) in
                    int_part.chunks_exact(int_cols).zip(weights.chunks_exact(int_cols)).zip(&scales)
                {
                    for (w, q) in row.iter().zip(qrow) {
                        let e = w - f32::from(*q) * s;
                        err2 += f64::from(e * e);
                        max_abs = max_abs.max(e.abs());
                    }
                }
            }
            for w in &l.weight {
                norm2 += f64::from(w * w);
            }
            let storage = match (index == 0, int_cols > 0) {
                (true, true) => "f32 point + int8 latent",
                (true, false) => "f32",
                _ => "int8",
            };
            reports.push(LayerReport {
                net: kind,
                index,
                in_dim: l.in_dim,
                out_dim: l.out_dim,
                storage,
                max_abs_error: max_abs,
                rel_rms_error: if norm2 > 0.0 { (err2 / norm2).sqrt() as f32 } else { 0.0 },
            });
            // The Template-Net's layer 0 has no latent columns: no int8 part, no scales.
            let (weights, scales) = if index == 0 && kind == NetKind::Template {
                (Vec::new(), Vec::new())
            } else {
                (weights, scales)
            };
            // Bias correction: the rounding error of a row, W_r - s_r q_r, shifts the layer's
            // output by (W_r - s_r q_r) . a on average; fold that mean (at the calibration
            // inputs' mean) into the bias. Layer 0's point weights are exact (f32).
            let mut bias = l.bias.clone();
            if index > 0 {
                for (((b, row), qrow), s) in bias
                    .iter_mut()
                    .zip(l.weight.chunks_exact(l.in_dim))
                    .zip(weights.chunks_exact(l.in_dim))
                    .zip(&scales)
                {
                    let shift: f64 = row
                        .iter()
                        .zip(qrow)
                        .zip(mean_in)
                        .map(|((w, q), m)| f64::from(w - f32::from(*q) * s) * m)
                        .sum();
                    *b += shift as f32;
                }
            }
            layers.push(QuantLayer { point_weights, weights, scales, bias });
        }
        quant.push(layers);
    }
    let specs: Vec<Vec<LayerSpec<'_>>> = [&model.template, &model.deform]
        .iter()
        .zip(&quant)
        .map(|(net, q)| {
            net.layers
                .iter()
                .zip(q)
                .map(|(l, ql)| LayerSpec {
                    in_dim: l.in_dim,
                    out_dim: l.out_dim,
                    point_weights: &ql.point_weights,
                    scales: &ql.scales,
                    weights: &ql.weights,
                    bias: &ql.bias,
                })
                .collect()
        })
        .collect();
    let spec = ModelSpec {
        latent_dim: model.config.latent_dim,
        template: NetSpec { activation: model.template.activation, layers: &specs[0] },
        deform: NetSpec { activation: model.deform.activation, layers: &specs[1] },
    };
    let mut bytes = vec![0u8; encoded_len(&spec)?];
    let n = emit(&spec, &mut bytes)?;
    bytes.truncate(n);
    Model::parse(&bytes)?;
    Ok(Exported { bytes, layers: reports })
}

/// Quantized-vs-float agreement of a decoder.
#[derive(Debug, Clone, PartialEq)]
pub struct Accuracy {
    /// Surface points compared (band points after projection).
    pub surface_points: usize,
    /// Mean |sdf_q - sdf_f| on the surface band (shape units).
    pub band_mean_abs_sdf: f32,
    /// Largest |sdf_q - sdf_f| on the band.
    pub band_max_abs_sdf: f32,
    /// Median angle between quantized and float gradients on the band (degrees).
    pub normal_median_deg: f32,
    /// 95th percentile of that angle (degrees).
    pub normal_p95_deg: f32,
    /// Mean |sdf_q - sdf_f| at uniform points in the box.
    pub box_mean_abs_sdf: f32,
}

/// Width of the surface band (shape units) the accuracy is measured in (issue 5: within 0.01
/// of the surface).
pub const SURFACE_BAND: f32 = 0.01;

/// Compares the quantized image against the float reference at `n` points: uniform in the box
/// [-0.5, 0.5]^3, and the same points projected onto the float zero level set (five Newton
/// steps x -= f grad / |grad|^2), kept where |f| < [`SURFACE_BAND`].
pub fn compare(
    model: &FloatModel,
    image: &[u8],
    z: &[f32],
    n: usize,
    seed: u64,
) -> Result<Accuracy> {
    let q = Decoder::new(Model::parse(image)?, z)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let uniform: Vec<[f32; 3]> =
        (0..n).map(|_| [0; 3].map(|_: i32| rng.random_range(-0.5f32..0.5))).collect();
    let mut box_err = 0.0f64;
    let mut band = Vec::new();
    for p in &uniform {
        let (f, _) = model.sdf_gradient(z, *p);
        box_err += f64::from((q.distance(&Vec3::from(*p)) - f).abs());
        let mut x = *p;
        for _ in 0..5 {
            let (f, g) = model.sdf_gradient(z, x);
            let g2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
            if g2.is_nan() || g2 <= 1e-12 {
                break;
            }
            for k in 0..3 {
                x[k] -= f * g[k] / g2;
            }
        }
        let inside_box = x.iter().all(|c| c.abs() <= 0.5);
        if inside_box && model.sdf_gradient(z, x).0.abs() < SURFACE_BAND {
            band.push(Vec3::from(x));
        }
    }
    let mut dq = vec![0.0f32; band.len()];
    let mut gq = vec![Vec3::zeros(); band.len()];
    q.distance_gradient_batch(&band, &mut dq, &mut gq);
    let mut errs = Vec::with_capacity(band.len());
    let mut angles = Vec::with_capacity(band.len());
    for ((p, d), g) in band.iter().zip(&dq).zip(&gq) {
        let (f, gf) = model.sdf_gradient(z, [p.x, p.y, p.z]);
        errs.push((d - f).abs());
        let gf = Vec3::from(gf);
        let cos = (g.dot(&gf) / (g.norm() * gf.norm())).clamp(-1.0, 1.0);
        angles.push(cos.acos().to_degrees());
    }
    angles.sort_by(f32::total_cmp);
    let pct = |v: &[f32], p: f32| {
        v.get(((v.len() as f32 - 1.0) * p).round() as usize).copied().unwrap_or(f32::NAN)
    };
    Ok(Accuracy {
        surface_points: band.len(),
        band_mean_abs_sdf: errs.iter().sum::<f32>() / errs.len().max(1) as f32,
        band_max_abs_sdf: errs.iter().fold(0.0, |m, e| m.max(*e)),
        normal_median_deg: pct(&angles, 0.5),
        normal_p95_deg: pct(&angles, 0.95),
        box_mean_abs_sdf: (box_err / n.max(1) as f64) as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 5's bounds, on random models in the trained regime: mean |SDF difference| on the
    /// surface band <= 0.5% of the object size (1 in shape space), median normal error <= 3 deg.
    const MAX_BAND_MEAN_SDF: f32 = 0.005;
    const MAX_NORMAL_MEDIAN_DEG: f32 = 3.0;
    /// The reference gradient against central differences of the reference SDF.
    const FD_STEP: f32 = 1e-3;
    const FD_TOL: f32 = 1e-2;

    fn config(act: ActivationName, width: usize, latent: usize) -> ExportConfig {
        let net = NetConfig {
            hidden: vec![width; 3],
            activation: act,
            beta: 100.0,
            condition_all: false,
            level: false,
        };
        ExportConfig { latent_dim: latent, template: net.clone(), deform: net }
    }

    #[test]
    fn safetensors_round_trip_in_the_convention() {
        let m = FloatModel::random(&config(ActivationName::Sine, 16, 4), 1);
        let bytes = m.to_safetensors().expect("serialize");
        let back = FloatModel::from_bytes(&bytes, m.config.clone()).expect("read back");
        assert_eq!(back, m);
    }

    #[test]
    fn reference_gradient_matches_finite_differences() {
        let m = FloatModel::random(&config(ActivationName::Sine, 32, 8), 2);
        let z = m.check_latent();
        for p in [[0.1f32, -0.2, 0.3], [-0.4, 0.05, 0.0], [0.2, 0.2, -0.2]] {
            let (_, g) = m.sdf_gradient(&z, p);
            let gn = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1.0);
            for k in 0..3 {
                let (mut a, mut b) = (p, p);
                a[k] += FD_STEP;
                b[k] -= FD_STEP;
                let fd = (m.sdf_gradient(&z, a).0 - m.sdf_gradient(&z, b).0) / (2.0 * FD_STEP);
                assert!((fd - g[k]).abs() < FD_TOL * gn, "{k}: {fd} vs {}", g[k]);
            }
        }
    }

    #[test]
    fn quantized_decoder_matches_float_reference() {
        for (seed, act, width) in [
            (3, ActivationName::Sine, 64),
            (4, ActivationName::Sine, 128),
            (5, ActivationName::Relu, 64),
            (6, ActivationName::Softplus, 64),
        ] {
            let m = FloatModel::random(&config(act, width, 32), seed);
            let ex = quantize(&m).expect("export");
            assert_eq!(ex.layers.len(), 8);
            assert!(ex.layers.iter().all(|l| l.rel_rms_error < 0.01), "{act:?}: {:?}", ex.layers);
            for z in &m.latents[..2] {
                let acc = compare(&m, &ex.bytes, z, 400, seed).expect("compare");
                assert!(acc.surface_points > 50, "{act:?}: {acc:?}");
                assert!(acc.band_mean_abs_sdf <= MAX_BAND_MEAN_SDF, "{act:?} w{width}: {acc:?}");
                assert!(
                    acc.normal_median_deg <= MAX_NORMAL_MEDIAN_DEG,
                    "{act:?} w{width}: {acc:?}"
                );
            }
        }
    }

    #[test]
    fn files_round_trip_through_load_and_export() {
        let dir = std::env::temp_dir().join(format!("tgq-export-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let m = FloatModel::random(&config(ActivationName::Sine, 24, 6), 7);
        let (st, js) = (dir.join("mug.safetensors"), dir.join("mug.json"));
        std::fs::write(&st, m.to_safetensors().expect("st")).expect("write");
        // Extra fields (the training report) are allowed in the JSON.
        let mut json = serde_json::to_value(&m.config).expect("json");
        json["report"] = serde_json::json!({"epochs": 3});
        std::fs::write(&js, serde_json::to_vec(&json).expect("json")).expect("write");
        let loaded = FloatModel::load(&st, &js).expect("load");
        assert_eq!(loaded, m);
        let model_bytes = quantize(&loaded).expect("export").bytes;
        let parsed = Model::parse(&model_bytes).expect("parse");
        assert_eq!(parsed.latent_dim(), 6);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_inputs_are_errors() {
        let m = FloatModel::random(&config(ActivationName::Sine, 16, 4), 8);
        let bytes = m.to_safetensors().expect("st");
        let mut wrong = m.config.clone();
        wrong.template.hidden = vec![16, 17, 16];
        assert!(matches!(FloatModel::from_bytes(&bytes, wrong), Err(ExportError::Weights(_))));
        assert!(matches!(
            FloatModel::from_bytes(b"nonsense", m.config.clone()),
            Err(ExportError::Weights(_))
        ));
        // A model the onboard format cannot carry is refused, not exported without a part.
        let options = [(true, false, "--deform-condition-all"), (false, true, "--level-offset")];
        for (condition_all, level, flag) in options {
            let mut config = m.config.clone();
            (config.deform.condition_all, config.deform.level) = (condition_all, level);
            let refused = FloatModel::from_bytes(&bytes, config);
            assert!(
                matches!(&refused, Err(ExportError::Config(m)) if m.contains(flag)),
                "{flag}: {refused:?}"
            );
        }
        let too_wide = FloatModel::random(&config(ActivationName::Relu, 200, 4), 9);
        assert!(matches!(quantize(&too_wide), Err(ExportError::Format(_))));
        let missing = FloatModel::load(
            Path::new("/nonexistent/x.safetensors"),
            Path::new("/nonexistent/x.json"),
        );
        assert!(matches!(missing, Err(ExportError::Io { .. })));
    }
}
