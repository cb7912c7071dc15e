//! The float DIF-Decoder in plain Rust: the host's fast inference path.
//!
//! Weights are those of the model files (`[out, in]`, SIREN's w0 folded into W and b). A
//! [`Decoder`] is the decoder of one object: its code's share of Deform-Net's first layer is
//! folded into that layer's bias once, so a query costs the two MLPs on the 3-d point only. The
//! gradient comes from three forward tangents (exact). [`Decoder`] implements
//! [`transgrasp_onboard::Sdf`] in shape space; batched calls run in blocks on rayon's pool.

use rayon::prelude::*;
use transgrasp_onboard::quant::kernels::sincos;
use transgrasp_onboard::sdf::{Sdf, Vec3};

use super::{Activation, ActivationKind, NnError, Result};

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
    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.weight.len() + self.bias.len()
    }

    /// `out = a W^T + b` for the `n` rows of `a` (`[n, n_in]` row-major): one GEMM
    /// ([`KernelLayer::apply`]; the transpose is a copy of the weights, for batches).
    pub(crate) fn forward_rows(&self, a: &[f32], n: usize, out: &mut Vec<f32>) {
        self.kernel().apply(a, n, true, out);
    }

    /// The layer with its weight transposed to `[n_in, n_out]`.
    fn kernel(&self) -> KernelLayer {
        let mut wt = vec![0.0; self.n_in * self.n_out];
        for o in 0..self.n_out {
            for i in 0..self.n_in {
                wt[i * self.n_out + o] = self.weight[o * self.n_in + i];
            }
        }
        KernelLayer { wt, bias: self.bias.clone(), n_in: self.n_in, n_out: self.n_out }
    }
}

/// A layer in kernel form: `wt` is `W^T`, `[n_in, n_out]` row-major (the decoder's basis
/// tangents are its rows).
#[derive(Debug, Clone, PartialEq)]
struct KernelLayer {
    wt: Vec<f32>,
    bias: Vec<f32>,
    n_in: usize,
    n_out: usize,
}

impl KernelLayer {
    /// `out[p] = a[p] W^T (+ b)` for `n` rows of `a`.
    #[inline(always)]
    fn apply(&self, a: &[f32], n: usize, with_bias: bool, out: &mut Vec<f32>) {
        let (ni, no) = (self.n_in, self.n_out);
        out.clear();
        out.resize(n * no, 0.0);
        if with_bias {
            for dst in out.chunks_exact_mut(no) {
                dst.copy_from_slice(&self.bias);
            }
        }
        if n == 0 || ni == 0 || no == 0 {
            return;
        }
        // faer's blocked, register-tiled GEMM (with its own run-time SIMD dispatch): the
        // plain accumulate loop was bound by loading and storing the outputs per input.
        let lhs = faer::MatRef::from_row_major_slice(&a[..n * ni], n, ni);
        let rhs = faer::MatRef::from_row_major_slice(&self.wt, ni, no);
        let dst = faer::MatMut::from_row_major_slice_mut(&mut out[..], n, no);
        faer::linalg::matmul::matmul(
            dst,
            if with_bias { faer::Accum::Add } else { faer::Accum::Replace },
            lhs,
            rhs,
            1.0f32,
            faer::Par::Seq,
        );
    }
}

/// An MLP in kernel form.
#[derive(Debug, Clone, PartialEq)]
struct KernelMlp {
    layers: Vec<KernelLayer>,
    activation: Activation,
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
    d: Vec<f32>,
}

impl FloatMlp {
    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(FloatLayer::n_params).sum()
    }

    fn kernel(&self) -> KernelMlp {
        KernelMlp {
            layers: self.layers.iter().map(FloatLayer::kernel).collect(),
            activation: self.activation,
        }
    }
}

impl KernelMlp {
    /// Output (`[n, out]`) at `n` rows of `input` (`[n, in]`), and, when `tangents` is given,
    /// the derivatives with respect to the first 3 input columns as `[3][n, out]` blocks.
    #[inline(always)]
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
        let act = self.activation;
        for (l, layer) in self.layers.iter().enumerate() {
            layer.apply(&s.a, n, true, &mut s.z);
            let want_t = tangents.is_some();
            let no = layer.n_out;
            if want_t {
                if l == 0 {
                    // Basis tangents: d z / d a_j is row j of W^T, the same for every point.
                    s.tz.clear();
                    s.tz.resize(3 * n * no, 0.0);
                    for j in 0..3 {
                        let row = &layer.wt[j * no..(j + 1) * no];
                        for dst in s.tz[j * n * no..(j + 1) * n * no].chunks_exact_mut(no) {
                            dst.copy_from_slice(row);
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
                continue;
            }
            if want_t {
                s.d.clear();
                s.d.resize(n * no, 0.0);
                if act.kind == ActivationKind::Sine {
                    for (zv, dv) in s.z.iter_mut().zip(s.d.iter_mut()) {
                        (*zv, *dv) = sincos(*zv);
                    }
                } else {
                    for (zv, dv) in s.z.iter_mut().zip(s.d.iter_mut()) {
                        (*zv, *dv) = act.eval_folded(*zv);
                    }
                }
                for j in 0..3 {
                    for (t, d) in s.tz[j * n * no..(j + 1) * n * no].iter_mut().zip(&s.d) {
                        *t *= d;
                    }
                }
                std::mem::swap(&mut s.t, &mut s.tz);
            } else {
                if act.kind == ActivationKind::Sine {
                    for zv in s.z.iter_mut() {
                        *zv = sincos(*zv).0;
                    }
                } else {
                    for zv in s.z.iter_mut() {
                        *zv = act.value_folded(*zv);
                    }
                }
            }
            std::mem::swap(&mut s.a, &mut s.z);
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
        Ok(Decoder { template: self.template.kernel(), deform: deform.kernel(), code: z.to_vec() })
    }
}

/// Points per block of a batched evaluation.
const BLOCK: usize = 128;

/// The float decoder of one object (shape space): sdf(x) = T(x + D(z, x)).
#[derive(Debug, Clone, PartialEq)]
pub struct Decoder {
    template: KernelMlp,
    /// Deform-Net with the code folded into layer 0 (input 3).
    deform: KernelMlp,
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

    /// One block, on the widest vector unit the CPU has (see [`eval_block_dispatch`]).
    fn eval_block(&self, pts: &[[f32; 3]], want_grad: bool, s: &mut Scratch) -> BlockOut {
        eval_block_dispatch(self, pts, want_grad, s)
    }

    #[inline(always)]
    fn eval_block_impl(&self, pts: &[[f32; 3]], want_grad: bool, s: &mut Scratch) -> BlockOut {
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

/// [`Decoder::eval_block`] compiled once per target and chosen at run time (`multiversion`):
/// with AVX2 and FMA the layer products and the sine run 8 lanes wide, about 2x the baseline
/// x86-64 build (SSE2) on this machine's decoder.
#[multiversion::multiversion(targets("x86_64+avx2+fma", "aarch64+neon"))]
fn eval_block_dispatch(
    dec: &Decoder,
    pts: &[[f32; 3]],
    want_grad: bool,
    s: &mut Scratch,
) -> BlockOut {
    dec.eval_block_impl(pts, want_grad, s)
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
