//! The burn MLP of the DIF-Decoder, with exact forward-mode input derivatives.
//!
//! Neither burn nor candle gives a correct double backward, so the SDF's gradient with respect to
//! the input point is propagated forward as three tangents (one per input axis) alongside the
//! value: for a hidden layer z = a W + b, h = sigma(z), the tangent of input axis j moves as
//! t' = (t W) * sigma'(z); the last (linear) layer maps t' = t W. The tangents are ordinary
//! tensors of the autodiff graph, so one ordinary backward trains every loss that uses the
//! gradient (normal, eikonal, template normal consistency, deformation smoothness), exactly.
//!
//! Parameters are kept in SIREN's training form (sine layers compute sin(w0 (a W + b))); burn
//! stores weights `[in, out]`. [`Mlp::to_folded`] and [`Mlp::from_folded`] convert to and from
//! the model-file form (`[out, in]`, w0 folded into W and b).

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use super::{Activation, ActivationKind, MlpConfig, NnError, Result};
use crate::nn::decoder::FloatLayer;

/// One affine layer: `a W + b` with `W` of shape `[in, out]`.
#[derive(Module, Debug)]
pub struct Dense {
    /// Weight, `[in, out]`.
    pub weight: Param<Tensor<2>>,
    /// Bias, `[out]`.
    pub bias: Param<Tensor<1>>,
}

impl Dense {
    /// A layer from row-major `[in, out]` weights and a bias.
    pub fn from_values(
        weight: Vec<f32>,
        bias: Vec<f32>,
        n_in: usize,
        n_out: usize,
        device: &Device,
    ) -> Self {
        Self {
            weight: Param::from_tensor(Tensor::from_data(
                TensorData::new(weight, [n_in, n_out]),
                device,
            )),
            bias: Param::from_tensor(Tensor::from_data(TensorData::new(bias, [n_out]), device)),
        }
    }

    /// `a W + b`.
    pub fn forward(&self, a: Tensor<2>) -> Tensor<2> {
        a.matmul(self.weight.val()) + self.bias.val().unsqueeze::<2>()
    }

    /// `(in, out)`.
    pub fn dims(&self) -> (usize, usize) {
        let [i, o] = self.weight.val().dims();
        (i, o)
    }

    /// The layer in model-file form (`[out, in]`), weights and bias times `scale`.
    pub fn to_float(&self, scale: f32) -> Result<FloatLayer> {
        let (n_in, n_out) = self.dims();
        let w = values(self.weight.val())?;
        let b = values(self.bias.val())?;
        let mut weight = vec![0.0; n_in * n_out];
        for i in 0..n_in {
            for o in 0..n_out {
                weight[o * n_in + i] = w[i * n_out + o] * scale;
            }
        }
        let bias = b.iter().map(|v| v * scale).collect();
        Ok(FloatLayer { weight, bias, n_in, n_out })
    }

    /// The inverse of [`Dense::to_float`].
    pub fn from_float(fl: &FloatLayer, scale: f32, device: &Device) -> Self {
        let mut w = vec![0.0; fl.n_in * fl.n_out];
        for o in 0..fl.n_out {
            for i in 0..fl.n_in {
                w[i * fl.n_out + o] = fl.weight[o * fl.n_in + i] / scale;
            }
        }
        let b = fl.bias.iter().map(|v| v / scale).collect();
        Self::from_values(w, b, fl.n_in, fl.n_out, device)
    }
}

/// Uniform samples in `[-bound, bound]`.
pub(crate) fn uniform(rng: &mut ChaCha8Rng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
}

/// Values of a float tensor.
pub(crate) fn values<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| NnError::Data(format!("reading a tensor back failed: {e:?}")))
}

/// The rows of a `[N, 3]` tensor's values.
pub(crate) fn points3(t: Tensor<2>) -> Result<Vec<[f32; 3]>> {
    Ok(values(t)?.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Layer `l`'s pre-activation `z` plus `shifts[l - 1]` where there is one.
fn shifted(z: Tensor<2>, l: usize, shifts: &[Tensor<2>]) -> Tensor<2> {
    match l.checked_sub(1).and_then(|i| shifts.get(i)) {
        Some(s) => z + s.clone(),
        None => z,
    }
}

/// An MLP whose hidden layers apply `activation` and whose last layer is linear.
#[derive(Module, Debug)]
pub struct Mlp {
    /// Layers, input first.
    pub layers: Vec<Dense>,
    /// Hidden-layer activation.
    #[module(skip)]
    pub activation: Activation,
}

impl Mlp {
    /// A freshly initialised MLP. Sine nets take SIREN's initialisation (first layer
    /// U(-1/in, 1/in), later layers U(-sqrt(6/in)/w0, sqrt(6/in)/w0), biases U(-1/sqrt(in),
    /// 1/sqrt(in))); the others PyTorch's default U(-1/sqrt(in), 1/sqrt(in)). The last layer's
    /// weights are multiplied by `last_scale` (a Deform-Net starts near the identity map).
    pub fn init(
        cfg: &MlpConfig,
        n_in: usize,
        n_out: usize,
        last_scale: f32,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let activation = cfg.activation();
        let sizes = cfg.layer_sizes(n_in, n_out);
        let last = sizes.len() - 1;
        let layers = sizes
            .iter()
            .enumerate()
            .map(|(l, &(i, o))| {
                let fan = i as f32;
                let w_bound = match activation.kind {
                    ActivationKind::Sine if l == 0 => 1.0 / fan,
                    ActivationKind::Sine => (6.0 / fan).sqrt() / activation.w0,
                    _ => 1.0 / fan.sqrt(),
                };
                let mut w = uniform(rng, i * o, w_bound);
                if l == last {
                    w.iter_mut().for_each(|v| *v *= last_scale);
                }
                let b = if l == last && last_scale < 1.0 {
                    vec![0.0; o]
                } else {
                    uniform(rng, o, 1.0 / fan.sqrt())
                };
                Dense::from_values(w, b, i, o, device)
            })
            .collect();
        Self { layers, activation }
    }

    fn act(&self, z: Tensor<2>) -> Tensor<2> {
        match self.activation.kind {
            ActivationKind::Sine => z.mul_scalar(self.activation.w0).sin(),
            ActivationKind::Relu => z.clamp_min(0.0),
            ActivationKind::Softplus => {
                let beta = self.activation.beta;
                // softplus(z) = max(z, 0) + log1p(exp(-|beta z|)) / beta, stable for any z.
                let bz = z.clone().mul_scalar(beta);
                z.clamp_min(0.0) + bz.abs().neg().exp().log1p().div_scalar(beta)
            }
        }
    }

    /// Activation value and derivative at pre-activation `z`.
    fn act_with_derivative(&self, z: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        match self.activation.kind {
            ActivationKind::Sine => {
                let w0 = self.activation.w0;
                let s = z.mul_scalar(w0);
                (s.clone().sin(), s.cos().mul_scalar(w0))
            }
            ActivationKind::Relu => {
                let mask = z.clone().greater_elem(0.0).float();
                (z.clamp_min(0.0), mask)
            }
            ActivationKind::Softplus => {
                let beta = self.activation.beta;
                let d = burn::tensor::activation::sigmoid(z.clone().mul_scalar(beta));
                (self.act(z), d)
            }
        }
    }

    /// The output at `a` (`[N, in]` -> `[N, out]`).
    pub fn forward(&self, a: Tensor<2>) -> Tensor<2> {
        self.forward_shifted(a, &[])
    }

    /// [`Mlp::forward`] with `shifts[l - 1]` (`[N, out_l]`) added to the pre-activation of
    /// layer l >= 1 (a per-shape bias: a conditioned layer's share of the code).
    pub fn forward_shifted(&self, mut a: Tensor<2>, shifts: &[Tensor<2>]) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let z = shifted(layer.forward(a), l, shifts);
            a = if l == last { z } else { self.act(z) };
        }
        a
    }

    /// The output at `a` (`[N, in]`) and its derivatives with respect to the first `k` input
    /// columns, as tangents `[k, N, out]` (block j = d output / d a_j).
    pub fn forward_with_tangents(&self, a: Tensor<2>, k: usize) -> (Tensor<2>, Tensor<3>) {
        self.forward_with_tangents_shifted(a, k, &[])
    }

    /// [`Mlp::forward_with_tangents`] with the shifts of [`Mlp::forward_shifted`] (which do not
    /// depend on the input, so the tangents pass them by).
    pub fn forward_with_tangents_shifted(
        &self,
        a: Tensor<2>,
        k: usize,
        shifts: &[Tensor<2>],
    ) -> (Tensor<2>, Tensor<3>) {
        let [n, _] = a.dims();
        let last = self.layers.len() - 1;
        let mut value = a;
        let mut tangents: Option<Tensor<3>> = None;
        for (l, layer) in self.layers.iter().enumerate() {
            let (_, n_out) = layer.dims();
            let z = shifted(layer.forward(value), l, shifts);
            // Pre-activation tangents: t W (the first layer's input tangents are the basis
            // vectors, so t W is row j of W, broadcast over the points).
            let t_pre: Tensor<3> = match tangents {
                None => {
                    layer.weight.val().narrow(0, 0, k).unsqueeze_dim::<3>(1).expand([k, n, n_out])
                }
                Some(t) => {
                    let [_, _, n_in] = t.dims();
                    t.reshape([k * n, n_in]).matmul(layer.weight.val()).reshape([k, n, n_out])
                }
            };
            if l == last {
                value = z;
                tangents = Some(t_pre);
            } else {
                let (h, d) = self.act_with_derivative(z);
                value = h;
                tangents = Some(t_pre * d.unsqueeze_dim::<3>(0));
            }
        }
        let tangents = tangents.unwrap_or_else(|| Tensor::zeros([k, n, 1], &value.device()));
        (value, tangents)
    }

    /// The layers in model-file form: weights `[out, in]` row-major, w0 folded into the hidden
    /// layers of a sine net.
    pub fn to_folded(&self) -> Result<Vec<FloatLayer>> {
        let last = self.layers.len() - 1;
        self.layers
            .iter()
            .enumerate()
            .map(|(l, layer)| layer.to_float(self.fold(l, last)))
            .collect()
    }

    /// The factor layer `l` of `last + 1` is folded by (w0 for a sine layer, else 1).
    pub fn fold(&self, l: usize, last: usize) -> f32 {
        layer_fold(self.activation, l, last)
    }

    /// The inverse of [`Mlp::to_folded`].
    pub fn from_folded(layers: &[FloatLayer], activation: Activation, device: &Device) -> Self {
        let last = layers.len().saturating_sub(1);
        let layers = layers
            .iter()
            .enumerate()
            .map(|(l, fl)| Dense::from_float(fl, layer_fold(activation, l, last), device))
            .collect();
        Self { layers, activation }
    }
}

/// The factor layer `l` of an MLP whose last layer is `last` is folded by: the activation's
/// (w0 for sines) for a hidden layer, 1 for the linear output layer.
fn layer_fold(activation: Activation, l: usize, last: usize) -> f32 {
    if l == last { 1.0 } else { activation.fold_scale() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Largest disagreement between forward-mode tangents and central finite differences
    /// (f32, step 1e-3 on a sine net whose derivatives are O(10)).
    const MAX_TANGENT_ERROR: f32 = 2e-2;
    const FD_STEP: f32 = 1e-3;

    fn check_against_fd(cfg: &MlpConfig) {
        let device = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mlp = Mlp::init(cfg, 5, 2, 1.0, &mut rng, &device);
        let n = 16;
        let pts = uniform(&mut rng, n * 5, 0.5);
        let a = Tensor::<2>::from_data(TensorData::new(pts.clone(), [n, 5]), &device);
        let (value, tangents) = mlp.forward_with_tangents(a.clone(), 3);
        let plain = values(mlp.forward(a)).unwrap();
        let value = values(value).unwrap();
        for (v, p) in value.iter().zip(&plain) {
            assert!((v - p).abs() < 1e-5, "tangent forward changes the value: {v} vs {p}");
        }
        let tangents = values(tangents).unwrap();
        for j in 0..3 {
            let shifted = |delta: f32| {
                let mut p = pts.clone();
                for r in 0..n {
                    p[r * 5 + j] += delta;
                }
                values(mlp.forward(Tensor::from_data(TensorData::new(p, [n, 5]), &device))).unwrap()
            };
            let (plus, minus) = (shifted(FD_STEP), shifted(-FD_STEP));
            for r in 0..n {
                for o in 0..2 {
                    let fd = (plus[r * 2 + o] - minus[r * 2 + o]) / (2.0 * FD_STEP);
                    let t = tangents[(j * n + r) * 2 + o];
                    let scale = 1.0f32.max(fd.abs());
                    assert!(
                        (fd - t).abs() / scale < MAX_TANGENT_ERROR,
                        "d out{o}/d x{j} at point {r}: tangent {t}, finite difference {fd}"
                    );
                }
            }
        }
    }

    #[test]
    fn sine_tangents_agree_with_finite_differences() {
        check_against_fd(&MlpConfig::siren(16, 2));
    }

    #[test]
    fn softplus_tangents_agree_with_finite_differences() {
        let cfg = MlpConfig {
            activation: ActivationKind::Softplus,
            beta: 10.0,
            ..MlpConfig::siren(16, 2)
        };
        check_against_fd(&cfg);
    }

    #[test]
    fn tangents_agree_with_autodiff() {
        // Autodiff of sum(output) with respect to the input equals the sum of the tangents.
        const MAX_AUTODIFF_ERROR: f32 = 1e-4;
        let device = Device::flex().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mlp = Mlp::init(&MlpConfig::siren(16, 2), 3, 1, 1.0, &mut rng, &device);
        let n = 8;
        let a =
            Tensor::<2>::from_data(TensorData::new(uniform(&mut rng, n * 3, 0.5), [n, 3]), &device)
                .require_grad();
        let grads = mlp.forward(a.clone()).sum().backward();
        let auto = values(a.grad(&grads).unwrap()).unwrap();
        let (_, t) = mlp.forward_with_tangents(a.detach(), 3);
        let t = values(t).unwrap();
        for r in 0..n {
            for j in 0..3 {
                let (x, y) = (auto[r * 3 + j], t[j * n + r]);
                assert!(
                    (x - y).abs() < MAX_AUTODIFF_ERROR * 1f32.max(x.abs()),
                    "point {r} axis {j}: {x} vs {y}"
                );
            }
        }
    }

    #[test]
    fn folding_round_trips() {
        const MAX_FOLD_ERROR: f32 = 1e-5;
        let device = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mlp = Mlp::init(&MlpConfig::siren(8, 2), 4, 3, 0.1, &mut rng, &device);
        let folded = mlp.to_folded().unwrap();
        let back = Mlp::from_folded(&folded, mlp.activation, &device);
        let a =
            Tensor::<2>::from_data(TensorData::new(uniform(&mut rng, 20, 0.5), [5, 4]), &device);
        let x = values(mlp.forward(a.clone())).unwrap();
        let y = values(back.forward(a)).unwrap();
        for (p, q) in x.iter().zip(&y) {
            assert!((p - q).abs() < MAX_FOLD_ERROR, "{p} vs {q}");
        }
    }
}
