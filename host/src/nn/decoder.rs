//! The float DIF-Decoder in plain Rust: the host's fast inference path.
//!
//! Weights are those of the model files (`[out, in]`, SIREN's w0 folded into W and b). A
//! [`Decoder`] is the decoder of one object: its code's share of Deform-Net's first layer is
//! folded into that layer's bias once, so a query costs the two MLPs on the 3-d point only. The
//! gradient comes from three forward tangents (exact). [`Decoder`] implements
//! [`transgrasp_onboard::Sdf`] in shape space; batched calls run in blocks on rayon's pool.

use rayon::prelude::*;
use transgrasp_onboard::sdf::{Sdf, Vec3};

use super::{Activation, NnError, Result};

/// One affine layer in model-file form: `weight` is `[n_out, n_in]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatLayer {
    /// Weight, `[n_out, n_in]` row-major.
    pub weight: Vec<f32>,
    /// Bias, `[n_out]`.
    pub bias: Vec<f32>,
    /// Input width.
    pub n_in: usize,
    /// Output width.
    pub n_out: usize,
}

impl FloatLayer {
    /// `out[p] = W a[p] (+ b)` for `n` rows of `a`.
    #[inline]
    fn apply(&self, a: &[f32], n: usize, with_bias: bool, out: &mut Vec<f32>) {
        out.clear();
        out.resize(n * self.n_out, 0.0);
        for p in 0..n {
            let row = &a[p * self.n_in..(p + 1) * self.n_in];
            let dst = &mut out[p * self.n_out..(p + 1) * self.n_out];
            for (o, d) in dst.iter_mut().enumerate() {
                let w = &self.weight[o * self.n_in..(o + 1) * self.n_in];
                let mut acc = if with_bias { self.bias[o] } else { 0.0 };
                for (x, y) in row.iter().zip(w) {
                    acc += x * y;
                }
                *d = acc;
            }
        }
    }

    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.weight.len() + self.bias.len()
    }
}

/// An MLP in model-file form: hidden layers apply `activation`, the last is linear.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatMlp {
    /// Layers, input first.
    pub layers: Vec<FloatLayer>,
    /// Hidden activation (folded form).
    pub activation: Activation,
}

/// Reusable buffers of one block evaluation.
#[derive(Default)]
struct Scratch {
    a: Vec<f32>,
    z: Vec<f32>,
    t: Vec<f32>,
    tz: Vec<f32>,
}

impl FloatMlp {
    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(FloatLayer::n_params).sum()
    }

    /// Output (`[n, out]`) at `n` rows of `input` (`[n, in]`), and, when `tangents` is given,
    /// the derivatives with respect to the first 3 input columns as `[3][n, out]` blocks.
    fn eval(
        &self,
        input: &[f32],
        n: usize,
        mut tangents: Option<&mut Vec<f32>>,
        s: &mut Scratch,
    ) -> Vec<f32> {
        let last = self.layers.len() - 1;
        s.a.clear();
        s.a.extend_from_slice(input);
        for (l, layer) in self.layers.iter().enumerate() {
            layer.apply(&s.a, n, true, &mut s.z);
            let want_t = tangents.is_some();
            if want_t {
                if l == 0 {
                    // Basis tangents: row j of W^T (column j of W), the same for every point.
                    s.tz.clear();
                    s.tz.resize(3 * n * layer.n_out, 0.0);
                    for j in 0..3 {
                        for p in 0..n {
                            let dst =
                                &mut s.tz[(j * n + p) * layer.n_out..(j * n + p + 1) * layer.n_out];
                            for (o, d) in dst.iter_mut().enumerate() {
                                *d = layer.weight[o * layer.n_in + j];
                            }
                        }
                    }
                } else {
                    layer.apply(&s.t, 3 * n, false, &mut s.tz);
                }
            }
            if l == last {
                std::mem::swap(&mut s.a, &mut s.z);
                if let Some(t) = tangents.as_deref_mut() {
                    std::mem::swap(t, &mut s.tz);
                }
            } else {
                let act = self.activation;
                let width = layer.n_out;
                for (idx, zv) in s.z.iter_mut().enumerate() {
                    let (h, d) = act.eval_folded(*zv);
                    *zv = h;
                    if want_t {
                        let p = idx / width;
                        let o = idx % width;
                        for j in 0..3 {
                            s.tz[(j * n + p) * width + o] *= d;
                        }
                    }
                }
                std::mem::swap(&mut s.a, &mut s.z);
                if want_t {
                    std::mem::swap(&mut s.t, &mut s.tz);
                }
            }
        }
        s.a.clone()
    }
}

/// Template-Net and Deform-Net of a category, in model-file form.
#[derive(Debug, Clone, PartialEq)]
pub struct DifWeights {
    /// Latent size L.
    pub latent_dim: usize,
    /// Template-Net 3 -> 1.
    pub template: FloatMlp,
    /// Deform-Net (3 + L) -> 3.
    pub deform: FloatMlp,
}

impl DifWeights {
    /// The decoder of the object with code `z`.
    pub fn decoder(&self, z: &[f32]) -> Result<Decoder> {
        if z.len() != self.latent_dim {
            return Err(NnError::Shape {
                name: "latent code".into(),
                got: vec![z.len()],
                expected: vec![self.latent_dim],
            });
        }
        let first = self
            .deform
            .layers
            .first()
            .ok_or_else(|| NnError::Data("Deform-Net has no layers".into()))?;
        // Fold the code into layer 0: b' = b + W[:, 3..] z; keep W[:, 0..3].
        let mut weight = Vec::with_capacity(first.n_out * 3);
        let mut bias = first.bias.clone();
        for o in 0..first.n_out {
            let row = &first.weight[o * first.n_in..(o + 1) * first.n_in];
            weight.extend_from_slice(&row[..3]);
            bias[o] += row[3..].iter().zip(z).map(|(w, c)| w * c).sum::<f32>();
        }
        let mut deform = self.deform.clone();
        deform.layers[0] = FloatLayer { weight, bias, n_in: 3, n_out: first.n_out };
        Ok(Decoder { template: self.template.clone(), deform, code: z.to_vec() })
    }
}

/// Points per block of a batched evaluation.
const BLOCK: usize = 128;

/// The float decoder of one object (shape space): sdf(x) = T(x + D(z, x)).
#[derive(Debug, Clone, PartialEq)]
pub struct Decoder {
    template: FloatMlp,
    /// Deform-Net with the code folded into layer 0 (input 3).
    deform: FloatMlp,
    code: Vec<f32>,
}

/// One block's outputs.
struct BlockOut {
    sdf: Vec<f32>,
    grad: Vec<[f32; 3]>,
    offset: Vec<[f32; 3]>,
}

impl Decoder {
    /// The object's latent code.
    pub fn code(&self) -> &[f32] {
        &self.code
    }

    fn eval_block(&self, pts: &[[f32; 3]], want_grad: bool, s: &mut Scratch) -> BlockOut {
        let n = pts.len();
        let x: Vec<f32> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        let mut jac = Vec::new();
        let dx = self.deform.eval(&x, n, want_grad.then_some(&mut jac), s);
        let y: Vec<f32> = x.iter().zip(&dx).map(|(a, b)| a + b).collect();
        let mut gt = Vec::new();
        let sdf = self.template.eval(&y, n, want_grad.then_some(&mut gt), s);
        let offset = (0..n).map(|p| [dx[3 * p], dx[3 * p + 1], dx[3 * p + 2]]).collect();
        let grad = if want_grad {
            (0..n)
                .map(|p| {
                    let g = [gt[p], gt[n + p], gt[2 * n + p]];
                    let mut out = g;
                    for (j, o) in out.iter_mut().enumerate() {
                        // d dx_i / d x_j is jac[(j n + p) 3 + i].
                        let base = (j * n + p) * 3;
                        *o += g[0] * jac[base] + g[1] * jac[base + 1] + g[2] * jac[base + 2];
                    }
                    out
                })
                .collect()
        } else {
            Vec::new()
        };
        BlockOut { sdf, grad, offset }
    }

    fn run(&self, points: &[[f32; 3]], want_grad: bool) -> Vec<BlockOut> {
        if points.len() <= BLOCK {
            return vec![self.eval_block(points, want_grad, &mut Scratch::default())];
        }
        points
            .par_chunks(BLOCK)
            .map_init(Scratch::default, |s, c| self.eval_block(c, want_grad, s))
            .collect()
    }

    /// SDF at many points.
    pub fn sdf_many(&self, points: &[[f32; 3]]) -> Vec<f32> {
        self.run(points, false).into_iter().flat_map(|b| b.sdf).collect()
    }

    /// SDF and exact gradient at many points.
    pub fn sdf_gradient_many(&self, points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        let mut sdf = Vec::with_capacity(points.len());
        let mut grad = Vec::with_capacity(points.len());
        for b in self.run(points, true) {
            sdf.extend(b.sdf);
            grad.extend(b.grad);
        }
        (sdf, grad)
    }

    /// Points mapped into template space, x + D(z, x) (for correspondence and grasp transfer).
    pub fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let offs: Vec<[f32; 3]> =
            self.run(points, false).into_iter().flat_map(|b| b.offset).collect();
        points.iter().zip(offs).map(|(p, d)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]]).collect()
    }
}

impl Sdf for Decoder {
    fn distance(&self, p: &Vec3) -> f32 {
        self.eval_block(&[[p.x, p.y, p.z]], false, &mut Scratch::default()).sdf[0]
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let b = self.eval_block(&[[p.x, p.y, p.z]], true, &mut Scratch::default());
        let g = b.grad[0];
        (b.sdf[0], Vec3::new(g[0], g[1], g[2]))
    }

    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        let pts: Vec<[f32; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        for (o, v) in out.iter_mut().zip(self.sdf_many(&pts)) {
            *o = v;
        }
    }

    fn distance_gradient_batch(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        let pts: Vec<[f32; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let (d, g) = self.sdf_gradient_many(&pts);
        for ((o, v), (og, vg)) in distances.iter_mut().zip(d).zip(gradients.iter_mut().zip(g)) {
            *o = v;
            *og = Vec3::new(vg[0], vg[1], vg[2]);
        }
    }
}
