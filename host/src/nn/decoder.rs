//! The float DIF-Decoder in plain Rust: the host's fast inference path.
//!
//! Weights are those of the model files (`[out, in]`, SIREN's w0 folded into W and b). A
//! [`Decoder`] is the decoder of one object: its code's share of Deform-Net's first layer is
//! folded into that layer's bias once, so a query costs the two MLPs on the 3-d point only. The
//! exact gradients (in the point, and in the code for the pose estimator's joint fit) come in
//! reverse mode: a value pass recording each activation's derivative, then the transposed
//! layers, one GEMM per layer each way (the single-point [`Sdf::distance_gradient`] keeps
//! three forward tangents). [`Decoder`] implements
//! [`transgrasp_onboard::Sdf`] in shape space; batched calls run in blocks on rayon's pool.

use rayon::prelude::*;
use transgrasp_onboard::quant::kernels;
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

    /// `b[o] + W[o, :] . v`: output `o` at one input `v` (`[n_in]`).
    fn row_at(&self, o: usize, v: &[f32]) -> f32 {
        let row = &self.weight[o * self.n_in..(o + 1) * self.n_in];
        self.bias[o] + row.iter().zip(v).map(|(w, x)| w * x).sum::<f32>()
    }

    /// `out = a W^T + b` for the `n` rows of `a` (`[n, n_in]` row-major): one GEMM.
    pub(crate) fn forward_rows(&self, a: &[f32], n: usize, out: &mut Vec<f32>) {
        self.apply(a, n, true, out);
    }

    /// `out[p] = a[p] W^T (+ b)` for `n` rows of `a` (`[n, n_in]`): `W^T` is read as a
    /// transposed view of the model-file layout, so no layer is ever transposed in memory
    /// (copying every layer transposed per decoder was 10% of the pose search).
    #[inline(always)]
    fn apply(&self, a: &[f32], n: usize, with_bias: bool, out: &mut Vec<f32>) {
        let (ni, no) = (self.n_in, self.n_out);
        out.resize(n * no, 0.0);
        if n == 0 || no == 0 {
            return;
        }
        let w = faer::MatRef::from_row_major_slice(&self.weight[..no * ni], no, ni);
        gemm(out, faer::MatRef::from_row_major_slice(&a[..n * ni], n, ni), w.transpose());
        if with_bias {
            for row in out.chunks_exact_mut(no) {
                for (v, b) in row.iter_mut().zip(&self.bias) {
                    *v += b;
                }
            }
        }
    }

    /// `out[p] = g[p] W` for `n` rows of `g` (`[n, n_out]`): the vector-Jacobian product of
    /// the affine map, `[n, n_in]` (one GEMM).
    #[inline(always)]
    fn apply_transposed(&self, g: &[f32], n: usize, out: &mut Vec<f32>) {
        let (ni, no) = (self.n_in, self.n_out);
        out.resize(n * ni, 0.0);
        if n == 0 || ni == 0 {
            return;
        }
        let w = faer::MatRef::from_row_major_slice(&self.weight[..no * ni], no, ni);
        gemm(out, faer::MatRef::from_row_major_slice(&g[..n * no], n, no), w);
    }
}

/// `out = lhs rhs` (row-major, `lhs.nrows() x rhs.ncols()`, overwritten: a buffer of the right
/// length needs no clearing first): faer's blocked, register-tiled GEMM with its own run-time
/// SIMD dispatch (the plain accumulate loop was bound by loading and storing the outputs per
/// input). An empty inner dimension gives zeros.
#[inline(always)]
fn gemm(out: &mut [f32], lhs: faer::MatRef<'_, f32>, rhs: faer::MatRef<'_, f32>) {
    gemm_into(out, lhs, rhs, faer::Accum::Replace);
}

/// [`gemm`] with faer's `accum`: `Add` adds the product to `out` (an empty inner dimension
/// then leaves it as it is).
#[inline(always)]
fn gemm_into(
    out: &mut [f32],
    lhs: faer::MatRef<'_, f32>,
    rhs: faer::MatRef<'_, f32>,
    accum: faer::Accum,
) {
    let (n, m) = (lhs.nrows(), rhs.ncols());
    if lhs.ncols() == 0 {
        if matches!(accum, faer::Accum::Replace) {
            out.fill(0.0);
        }
        return;
    }
    let dst = faer::MatMut::from_row_major_slice_mut(&mut out[..n * m], n, m);
    faer::linalg::matmul::matmul(dst, accum, lhs, rhs, 1.0f32, faer::Par::Seq);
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
    /// Reverse mode: each hidden layer's activation derivatives, per network.
    tape: [Vec<Vec<f32>>; 2],
}

impl FloatMlp {
    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(FloatLayer::n_params).sum()
    }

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
                    // Basis tangents: d z / d a_j is column j of W, the same for every point.
                    s.tz.clear();
                    s.tz.resize(3 * n * no, 0.0);
                    for j in 0..3 {
                        let col: Vec<f32> =
                            (0..no).map(|o| layer.weight[o * layer.n_in + j]).collect();
                        for dst in s.tz[j * n * no..(j + 1) * n * no].chunks_exact_mut(no) {
                            dst.copy_from_slice(&col);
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
                        (*zv, *dv) = sincos_fma(*zv);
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
                        *zv = sin_fma(*zv);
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

    /// The output (`[n, out]`) at `n` rows of `input`, recording each hidden layer's
    /// activation derivative on `tape` (`[n, n_out]` per hidden layer) for [`Self::backward`].
    #[inline(always)]
    fn eval_taped(
        &self,
        input: &[f32],
        n: usize,
        tape: &mut Vec<Vec<f32>>,
        s: &mut Scratch,
    ) -> Vec<f32> {
        let last = self.layers.len().saturating_sub(1);
        tape.resize_with(last, Vec::new);
        s.a.clear();
        s.a.extend_from_slice(input);
        let act = self.activation;
        for (l, layer) in self.layers.iter().enumerate() {
            layer.apply(&s.a, n, true, &mut s.z);
            if let Some(d) = tape.get_mut(l) {
                // Every entry is written below.
                d.resize(s.z.len(), 0.0);
                if act.kind == ActivationKind::Sine {
                    for (zv, dv) in s.z.iter_mut().zip(d.iter_mut()) {
                        (*zv, *dv) = sincos_fma(*zv);
                    }
                } else {
                    for (zv, dv) in s.z.iter_mut().zip(d.iter_mut()) {
                        (*zv, *dv) = act.eval_folded(*zv);
                    }
                }
            }
            std::mem::swap(&mut s.a, &mut s.z);
        }
        s.a.clone()
    }

    /// Reverse mode from the output gradient `gout` (`[n, out]`) back through the layers of
    /// the last [`Self::eval_taped`]: returns the gradient with respect to the first layer's
    /// pre-activation (`[n, n_out]` of layer 0; times layer 0's weights it is the input's).
    #[inline(always)]
    fn backward(&self, gout: &[f32], n: usize, tape: &[Vec<f32>], s: &mut Scratch) -> Vec<f32> {
        self.backward_visiting(gout, n, tape, s, |_, _| {})
    }

    /// [`Self::backward`], handing `visit` the gradient with respect to each layer l >= 1's
    /// pre-activation (`[n, out_l]`), last layer first.
    #[inline(always)]
    fn backward_visiting(
        &self,
        gout: &[f32],
        n: usize,
        tape: &[Vec<f32>],
        s: &mut Scratch,
        mut visit: impl FnMut(usize, &[f32]),
    ) -> Vec<f32> {
        s.t.clear();
        s.t.extend_from_slice(gout);
        for (l, layer) in self.layers.iter().enumerate().skip(1).rev() {
            visit(l, &s.t);
            layer.apply_transposed(&s.t, n, &mut s.tz);
            if let Some(d) = tape.get(l - 1) {
                for (g, dv) in s.tz.iter_mut().zip(d) {
                    *g *= dv;
                }
            }
            std::mem::swap(&mut s.t, &mut s.tz);
        }
        s.t.clone()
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
    /// The code's columns of Deform-Net layers 1.. (`[out_l, L]` each, folded), when the code
    /// conditions every layer.
    pub deform_cond: Vec<FloatLayer>,
    /// The per-object level offset c(z) = w z + b (`[1, L]`), when the model has one.
    pub level: Option<FloatLayer>,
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
        // The code's columns, for the gradient with respect to the code.
        let latent_weight: Vec<f32> = (0..first.n_out)
            .flat_map(|o| first.weight[o * first.n_in + 3..(o + 1) * first.n_in].iter().copied())
            .collect();
        let mut deform = self.deform.clone();
        deform.layers[0] = FloatLayer { weight, bias, n_in: 3, n_out: first.n_out };
        if !self.deform_cond.is_empty() {
            let expected: Vec<usize> = deform.layers[1..].iter().map(|l| l.n_out).collect();
            let got: Vec<usize> = self.deform_cond.iter().map(|c| c.n_out).collect();
            if got != expected || self.deform_cond.iter().any(|c| c.n_in != self.latent_dim) {
                return Err(NnError::Shape {
                    name: "Deform-Net code columns of layers 1..".into(),
                    got,
                    expected,
                });
            }
        }
        // The code's share of layers 1.. (when it conditions every layer) is a bias too.
        for (layer, c) in deform.layers[1..].iter_mut().zip(&self.deform_cond) {
            for o in 0..c.n_out.min(layer.n_out) {
                layer.bias[o] += c.row_at(o, z);
            }
        }
        let level = match &self.level {
            Some(c) if c.n_in == self.latent_dim && c.n_out == 1 => c.row_at(0, z),
            Some(c) => {
                return Err(NnError::Shape {
                    name: "level offset".into(),
                    got: vec![c.n_out, c.n_in],
                    expected: vec![1, self.latent_dim],
                });
            }
            None => 0.0,
        };
        Ok(Decoder {
            template: self.template.clone(),
            deform,
            code: z.to_vec(),
            latent_weight,
            cond: self.deform_cond.clone(),
            level,
            level_weight: self.level.as_ref().map(|c| c.weight.clone()),
        })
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
    /// Deform-Net layer 0's code columns, `[n_out, latent]` row-major.
    latent_weight: Vec<f32>,
    /// The code's columns of layers 1.. when the code conditions every layer (already folded
    /// into `deform`'s biases; kept for the gradient with respect to the code).
    cond: Vec<FloatLayer>,
    /// The object's level offset (0 without one), added to every SDF value.
    level: f32,
    /// The level offset's weights `[L]`, for the gradient in the code.
    level_weight: Option<Vec<f32>>,
}

/// One block's outputs of a reverse-mode evaluation: SDF, gradient in x, and (when asked)
/// the gradient in the code, `[n, latent]` row-major.
struct ReverseOut {
    sdf: Vec<f32>,
    grad: Vec<[f32; 3]>,
    latent: Vec<f32>,
}

/// What a forward block computes.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Pass {
    /// The SDF.
    Value,
    /// The SDF and its gradient by three forward tangents.
    Tangents,
    /// The Deform-Net's offsets only (the Template-Net is not run).
    Offsets,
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
    fn eval_block(&self, pts: &[[f32; 3]], pass: Pass, s: &mut Scratch) -> BlockOut {
        eval_block_dispatch(self, pts, pass, s)
    }

    #[inline(always)]
    fn eval_block_impl(&self, pts: &[[f32; 3]], pass: Pass, s: &mut Scratch) -> BlockOut {
        let n = pts.len();
        let want_grad = pass == Pass::Tangents;
        let x: Vec<f32> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        let mut jac = Vec::new();
        let dx = self.deform.eval(&x, n, want_grad.then_some(&mut jac), s);
        let offset = (0..n).map(|p| [dx[3 * p], dx[3 * p + 1], dx[3 * p + 2]]).collect();
        if pass == Pass::Offsets {
            return BlockOut { sdf: Vec::new(), grad: Vec::new(), offset };
        }
        let y: Vec<f32> = x.iter().zip(&dx).map(|(a, b)| a + b).collect();
        let mut gt = Vec::new();
        let mut sdf = self.template.eval(&y, n, want_grad.then_some(&mut gt), s);
        sdf.iter_mut().for_each(|v| *v += self.level);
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

    /// One block in reverse mode: a value pass through both networks recording the activation
    /// derivatives, then the transposed layers from the SDF back to the point (and the code).
    #[inline(always)]
    fn reverse_block_impl(
        &self,
        pts: &[[f32; 3]],
        want_latent: bool,
        s: &mut Scratch,
    ) -> ReverseOut {
        let n = pts.len();
        let (Some(t0), Some(d0)) = (self.template.layers.first(), self.deform.layers.first())
        else {
            return ReverseOut {
                sdf: vec![f32::NAN; n],
                grad: vec![[f32::NAN; 3]; n],
                latent: Vec::new(),
            };
        };
        let mut tape_d = std::mem::take(&mut s.tape[0]);
        let mut tape_t = std::mem::take(&mut s.tape[1]);
        let x: Vec<f32> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        let dx = self.deform.eval_taped(&x, n, &mut tape_d, s);
        let y: Vec<f32> = x.iter().zip(&dx).map(|(a, b)| a + b).collect();
        let out = self.template.eval_taped(&y, n, &mut tape_t, s);
        let no = self.template.layers.last().map_or(1, |l| l.n_out).max(1);
        // d sdf / d out: the first output channel is the SDF.
        let mut seed = vec![0.0f32; n * no];
        seed.iter_mut().step_by(no).for_each(|v| *v = 1.0);
        let gt = self.template.backward(&seed, n, &tape_t, s);
        let mut gy = Vec::new();
        t0.apply_transposed(&gt, n, &mut gy);
        // d sdf / dx = g_y + (dD/dx)^T g_y.
        // With a code in every layer, its gradient gathers each layer's share on the way.
        let l = self.code.len();
        let mut gz = vec![0.0f32; if want_latent { n * l } else { 0 }];
        let gd = self.deform.backward_visiting(&gy, n, &tape_d, s, |layer, g| {
            // gz += g W_c (`[n, out_l]` times the code's columns `[out_l, L]`), as layer 0's.
            if let Some(c) = self.cond.get(layer - 1).filter(|_| want_latent) {
                gemm_into(
                    &mut gz,
                    faer::MatRef::from_row_major_slice(&g[..n * c.n_out], n, c.n_out),
                    faer::MatRef::from_row_major_slice(&c.weight, c.n_out, l),
                    faer::Accum::Add,
                );
            }
        });
        let mut gx = Vec::new();
        d0.apply_transposed(&gd, n, &mut gx);
        let grad = (0..n).map(|p| [0, 1, 2].map(|k| gy[3 * p + k] + gx[3 * p + k])).collect();
        let latent = if want_latent && l > 0 {
            let h = d0.n_out;
            // Layer 0's share on top of the later layers' (or alone: then in place).
            let accum = if self.cond.is_empty() { faer::Accum::Replace } else { faer::Accum::Add };
            gemm_into(
                &mut gz,
                faer::MatRef::from_row_major_slice(&gd[..n * h], n, h),
                faer::MatRef::from_row_major_slice(&self.latent_weight, h, l),
                accum,
            );
            if let Some(w) = &self.level_weight {
                for row in gz.chunks_exact_mut(l) {
                    row.iter_mut().zip(w).for_each(|(r, w)| *r += w);
                }
            }
            gz
        } else {
            Vec::new()
        };
        s.tape = [tape_d, tape_t];
        let sdf = out.into_iter().step_by(no).map(|v| v + self.level).collect();
        ReverseOut { sdf, grad, latent }
    }

    /// SDF, exact gradient and the gradient with respect to the code (`[n, latent]`
    /// row-major) at many points, in reverse mode.
    pub fn sdf_gradient_latent_many(
        &self,
        points: &[[f32; 3]],
    ) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>) {
        self.reverse_many(points, true)
    }

    fn reverse_many(
        &self,
        points: &[[f32; 3]],
        want_latent: bool,
    ) -> (Vec<f32>, Vec<[f32; 3]>, Vec<f32>) {
        let blocks: Vec<ReverseOut> = if points.len() <= BLOCK {
            vec![reverse_block_dispatch(self, points, want_latent, &mut Scratch::default())]
        } else {
            points
                .par_chunks(BLOCK)
                .map_init(Scratch::default, |s, c| reverse_block_dispatch(self, c, want_latent, s))
                .collect()
        };
        let mut sdf = Vec::with_capacity(points.len());
        let mut grad = Vec::with_capacity(points.len());
        let mut latent =
            Vec::with_capacity(if want_latent { points.len() * self.code.len() } else { 0 });
        for b in blocks {
            sdf.extend(b.sdf);
            grad.extend(b.grad);
            latent.extend(b.latent);
        }
        (sdf, grad, latent)
    }

    fn run(&self, points: &[[f32; 3]], pass: Pass) -> Vec<BlockOut> {
        if points.len() <= BLOCK {
            return vec![self.eval_block(points, pass, &mut Scratch::default())];
        }
        points
            .par_chunks(BLOCK)
            .map_init(Scratch::default, |s, c| self.eval_block(c, pass, s))
            .collect()
    }

    /// SDF at many points.
    pub fn sdf_many(&self, points: &[[f32; 3]]) -> Vec<f32> {
        self.run(points, Pass::Value).into_iter().flat_map(|b| b.sdf).collect()
    }

    /// SDF and exact gradient at many points (reverse mode).
    pub fn sdf_gradient_many(&self, points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        let (sdf, grad, _) = self.reverse_many(points, false);
        (sdf, grad)
    }

    /// [`Decoder::sdf_gradient_many`] by three forward tangents (the tests' second opinion).
    #[cfg(test)]
    fn sdf_gradient_tangents(&self, points: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        let mut sdf = Vec::with_capacity(points.len());
        let mut grad = Vec::with_capacity(points.len());
        for b in self.run(points, Pass::Tangents) {
            sdf.extend(b.sdf);
            grad.extend(b.grad);
        }
        (sdf, grad)
    }

    /// Points mapped into template space, x + D(z, x) (for correspondence and grasp transfer;
    /// the Deform-Net only).
    pub fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let offs: Vec<[f32; 3]> =
            self.run(points, Pass::Offsets).into_iter().flat_map(|b| b.offset).collect();
        points.iter().zip(offs).map(|(p, d)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]]).collect()
    }
}

/// [`kernels::sin`] with fused multiply-adds (its reduction and polynomial, the same
/// constants, in 11 operations instead of 19): the host's value passes run it in the AVX2 + FMA
/// (or NEON) copy of [`eval_block_dispatch`], where `mul_add` is one instruction; a CPU
/// without FMA gets libm's exact software `fmaf`, slow but the same values.
#[inline(always)]
fn sin_fma(x: f32) -> f32 {
    let [pi_1, pi_2, pi_3] = kernels::PIO2_PARTS.map(|c| 2.0 * c);
    let [p0, p1, p2, p3] = kernels::SIN_HALF;
    let t = x.mul_add(std::f32::consts::FRAC_1_PI, kernels::ROUND_MAGIC);
    let k = t - kernels::ROUND_MAGIC;
    let sign = (t.to_bits() & 1) << 31;
    let r = (-k).mul_add(pi_3, (-k).mul_add(pi_2, (-k).mul_add(pi_1, x)));
    let r2 = r * r;
    let p = p3.mul_add(r2, p2).mul_add(r2, p1).mul_add(r2, p0);
    let v = (r * r2).mul_add(p, r);
    f32::from_bits(v.to_bits() ^ sign) + out_of_range(x)
}

/// [`kernels::sincos`] with fused multiply-adds, for the host's taped passes (as
/// [`sin_fma`]).
#[inline(always)]
fn sincos_fma(x: f32) -> (f32, f32) {
    let [pio2_1, pio2_2, pio2_3] = kernels::PIO2_PARTS;
    let ([a0, a1, a2], [b0, b1, b2]) = (kernels::SIN_QUARTER, kernels::COS_QUARTER);
    let t = x.mul_add(std::f32::consts::FRAC_2_PI, kernels::ROUND_MAGIC);
    let k = t - kernels::ROUND_MAGIC;
    let q = t.to_bits();
    let r = (-k).mul_add(pio2_3, (-k).mul_add(pio2_2, (-k).mul_add(pio2_1, x)));
    let r2 = r * r;
    let s = (r * r2).mul_add(a2.mul_add(r2, a1).mul_add(r2, a0), r);
    let c = (r2 * r2).mul_add(b2.mul_add(r2, b1).mul_add(r2, b0), (-0.5f32).mul_add(r2, 1.0));
    let (s0, c0) = if q & 1 != 0 { (c, s) } else { (s, c) };
    // sin changes sign in quadrants 2, 3; cos in quadrants 1, 2.
    let sin_sign = (q & 2) << 30;
    let cos_sign = (q.wrapping_add(1) & 2) << 30;
    let bad = out_of_range(x);
    (f32::from_bits(s0.to_bits() ^ sin_sign) + bad, f32::from_bits(c0.to_bits() ^ cos_sign) + bad)
}

/// NaN beyond [`kernels::MAX_SINE_ARG`] (and for NaN), else 0: added to a sine, as the
/// onboard functions do.
#[inline(always)]
fn out_of_range(x: f32) -> f32 {
    if x.abs() <= kernels::MAX_SINE_ARG { 0.0 } else { f32::NAN }
}

/// [`Decoder::eval_block`] compiled once per target and chosen at run time (`multiversion`):
/// with AVX2 and FMA the layer products and the sine run 8 lanes wide, about 2x the baseline
/// x86-64 build (SSE2) on this machine's decoder.
#[multiversion::multiversion(targets("x86_64+avx2+fma", "aarch64+neon"))]
fn eval_block_dispatch(dec: &Decoder, pts: &[[f32; 3]], pass: Pass, s: &mut Scratch) -> BlockOut {
    dec.eval_block_impl(pts, pass, s)
}

/// [`Decoder::reverse_block_impl`], compiled like [`eval_block_dispatch`].
#[multiversion::multiversion(targets("x86_64+avx2+fma", "aarch64+neon"))]
fn reverse_block_dispatch(
    dec: &Decoder,
    pts: &[[f32; 3]],
    want_latent: bool,
    s: &mut Scratch,
) -> ReverseOut {
    dec.reverse_block_impl(pts, want_latent, s)
}

impl Sdf for Decoder {
    fn distance(&self, p: &Vec3) -> f32 {
        self.eval_block(&[[p.x, p.y, p.z]], Pass::Value, &mut Scratch::default()).sdf[0]
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let b = self.eval_block(&[[p.x, p.y, p.z]], Pass::Tangents, &mut Scratch::default());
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::nn::ActivationKind;

    /// A layer of weights and biases in [-0.75, 0.75) from an LCG of `seed` (shared by the
    /// decoder tests of other modules).
    pub(crate) fn layer(n_in: usize, n_out: usize, seed: u32) -> FloatLayer {
        let mut x = seed;
        let mut next = || {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            ((x >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 1.5
        };
        FloatLayer {
            weight: (0..n_in * n_out).map(|_| next()).collect(),
            bias: (0..n_out).map(|_| next()).collect(),
            n_in,
            n_out,
        }
    }

    /// A small SIREN DIF-Decoder (latent 4; with `conditioned`, the code in every Deform-Net
    /// layer) and 300 points (three blocks, the last short).
    fn decoder_and_points(
        kind: ActivationKind,
        conditioned: bool,
    ) -> (DifWeights, Vec<f32>, Vec<[f32; 3]>) {
        let act = Activation { kind, w0: 30.0, beta: 100.0 };
        let l = 4;
        let dif = DifWeights {
            latent_dim: l,
            template: FloatMlp {
                layers: vec![layer(3, 16, 1), layer(16, 16, 5), layer(16, 1, 2)],
                activation: act,
            },
            deform: FloatMlp {
                layers: vec![layer(3 + l, 16, 3), layer(16, 16, 6), layer(16, 3, 4)],
                activation: act,
            },
            deform_cond: if conditioned { vec![layer(l, 16, 7), layer(l, 3, 8)] } else { vec![] },
            level: conditioned.then(|| layer(l, 1, 9)),
        };
        let z = vec![0.1, -0.2, 0.05, 0.3];
        let pts = (0..300)
            .map(|i| {
                let t = i as f32 * 0.37;
                [0.3 * t.sin(), 0.3 * (1.3 * t).cos(), 0.25 * (0.7 * t).sin()]
            })
            .collect();
        (dif, z, pts)
    }

    #[test]
    fn the_fused_sine_is_the_onboard_sine_to_rounding() {
        use transgrasp_onboard::quant::kernels::{MAX_SINE_ARG, sin};
        for i in -100_000..=100_000 {
            let x = i as f32 * 0.01;
            assert!((sin_fma(x) - sin(x)).abs() <= 3e-7, "{x}");
            assert!((sin_fma(x) - (x as f64).sin() as f32).abs() <= 3e-7, "{x}");
        }
        for x in [f32::NAN, f32::INFINITY, -MAX_SINE_ARG * 2.0] {
            assert!(sin_fma(x).is_nan());
        }
    }

    #[test]
    fn the_fused_sincos_is_the_onboard_sincos_to_rounding() {
        use transgrasp_onboard::quant::kernels::{MAX_SINE_ARG, sincos};
        for i in -100_000..=100_000 {
            let x = i as f32 * 0.01;
            let ((s, c), (es, ec)) = (sincos_fma(x), sincos(x));
            assert!((s - es).abs() <= 3e-7 && (c - ec).abs() <= 3e-7, "{x}");
            let (xs, xc) = (x as f64).sin_cos();
            assert!((s - xs as f32).abs() <= 5e-7 && (c - xc as f32).abs() <= 5e-7, "{x}");
        }
        for x in [f32::NAN, f32::INFINITY, -MAX_SINE_ARG * 2.0] {
            let (s, c) = sincos_fma(x);
            assert!(s.is_nan() && c.is_nan());
        }
    }

    #[test]
    fn reverse_mode_agrees_with_forward_tangents_and_finite_differences_in_the_code() {
        let cases =
            [ActivationKind::Sine, ActivationKind::Softplus].map(|k| [(k, false), (k, true)]);
        for (kind, conditioned) in cases.into_iter().flatten() {
            let (dif, z, pts) = decoder_and_points(kind, conditioned);
            let dec = dif.decoder(&z).unwrap();
            let (s_f, g_f) = dec.sdf_gradient_tangents(&pts);
            let (s_r, g_r, gz) = dec.sdf_gradient_latent_many(&pts);
            assert_eq!((s_r.len(), g_r.len(), gz.len()), (300, 300, 300 * 4));
            for p in 0..pts.len() {
                assert!((s_f[p] - s_r[p]).abs() <= 1e-5 * (1.0 + s_f[p].abs()), "{kind:?} {p}");
                for k in 0..3 {
                    let tol = 1e-4 * (1.0 + g_f[p][k].abs());
                    assert!((g_f[p][k] - g_r[p][k]).abs() <= tol, "{kind:?} {p} {k}");
                }
            }
            // d sdf / dz by central differences at a few points.
            let h = 1e-3f32;
            for p in [0usize, 150, 299] {
                for j in 0..4 {
                    let (mut zp, mut zm) = (z.clone(), z.clone());
                    zp[j] += h;
                    zm[j] -= h;
                    let at = |z: &[f32]| dif.decoder(z).unwrap().sdf_many(&pts[p..p + 1])[0];
                    let fd = (at(&zp) - at(&zm)) / (2.0 * h);
                    let g = gz[p * 4 + j];
                    assert!(
                        (fd - g).abs() <= 2e-3 * (1.0 + fd.abs()),
                        "{kind:?} {p} {j}: {fd} {g}"
                    );
                }
            }
        }
    }
}
