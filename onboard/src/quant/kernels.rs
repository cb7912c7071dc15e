//! The arithmetic of the quantized decoder, written for the autovectoriser: fixed-size lane
//! arrays, contiguous weight rows, iterators instead of indices (no bounds checks), no
//! branches in the inner loops.
//!
//! Activations are kept per channel as `[[f32; P]; C]`: `P` points of a block, `C` columns
//! (column 0 the value; columns 1..4 the three forward-mode tangents d/dx, d/dy, d/dz when the
//! gradient is wanted, `C = 4`; `C = 1` for the SDF alone). A weight multiplies the same
//! `P * C` contiguous lanes, so every int8 weight is converted once and used `P * C` times.

/// One channel of a block: `C` columns of `P` points.
pub type Lanes<const P: usize, const C: usize> = [[f32; P]; C];

/// Largest |argument| for which [`sincos`] is accurate (Cody-Waite reduction with a
/// three-part pi/2); beyond it [`sincos`] returns NaN. A SIREN's pre-activations are a few
/// tens inside the shape box.
pub const MAX_SINE_ARG: f32 = 65_536.0;

/// 1.5 * 2^23: `x + ROUND_MAGIC` (|x| < 2^22) rounds x to an integer k whose two's complement
/// is in the low mantissa bits of the sum, and `(x + ROUND_MAGIC) - ROUND_MAGIC` is k.
pub const ROUND_MAGIC: f32 = 12_582_912.0;

/// pi/2 in three parts for the Cody-Waite reduction (Cephes' sinf: the first two have few
/// significant bits, so k times them is exact for the k of |x| <= [`MAX_SINE_ARG`]). Doubled,
/// exactly, they split pi.
pub const PIO2_PARTS: [f32; 3] = [1.570_312_5, 4.837_513e-4, 7.549_79e-8];

/// Cephes' minimax polynomials on [-pi/4, pi/4]: sin r = r + r^3 (S0 + r^2 (S1 + r^2 S2)).
pub const SIN_QUARTER: [f32; 3] = [-1.666_665_5e-1, 8.332_161e-3, -1.951_529_6e-4];
/// cos r = 1 - r^2 / 2 + r^4 (C0 + r^2 (C1 + r^2 C2)).
pub const COS_QUARTER: [f32; 3] = [4.166_664_6e-2, -1.388_731_6e-3, 2.443_315_7e-5];
/// The odd degree-9 polynomial of [`sin`] on [-pi/2, pi/2]: sin r = r + r^3 (P0 + r^2 (P1 +
/// r^2 (P2 + r^2 P3))) (fitted by Lawson's iteration, max error 4.6e-9 in exact arithmetic).
pub const SIN_HALF: [f32; 4] = [-1.666_665_7e-1, 8.333_017e-3, -1.980_661_5e-4, 2.600_054_7e-6];

/// sin and cos of `x` without branches (so that a loop over lanes vectorises): reduction to
/// [-pi/4, pi/4] and Cephes' minimax polynomials; absolute error <= 2e-7 for
/// |x| <= [`MAX_SINE_ARG`]. NaN, infinities and |x| > [`MAX_SINE_ARG`] give NaN.
#[inline(always)]
pub fn sincos(x: f32) -> (f32, f32) {
    // Round x * 2/pi to an integer k: the low mantissa bits of `t` then hold k (two's
    // complement), so k mod 4 is the quadrant.
    const FRAC_2_PI: f32 = core::f32::consts::FRAC_2_PI;
    const MAGIC: f32 = ROUND_MAGIC;
    let [pio2_1, pio2_2, pio2_3] = PIO2_PARTS;
    let ([a0, a1, a2], [b0, b1, b2]) = (SIN_QUARTER, COS_QUARTER);
    let t = x * FRAC_2_PI + MAGIC;
    let k = t - MAGIC;
    let q = t.to_bits();
    let r = ((x - k * pio2_1) - k * pio2_2) - k * pio2_3;
    let r2 = r * r;
    let s = r + r * r2 * (a0 + r2 * (a1 + r2 * a2));
    let c = 1.0 - 0.5 * r2 + r2 * r2 * (b0 + r2 * (b1 + r2 * b2));
    let swap = q & 1 != 0;
    let (s0, c0) = if swap { (c, s) } else { (s, c) };
    // sin changes sign in quadrants 2, 3; cos in quadrants 1, 2.
    let sin_sign = if q & 2 != 0 { -1.0 } else { 1.0 };
    let cos_sign = if (q.wrapping_add(1)) & 2 != 0 { -1.0 } else { 1.0 };
    let bad = if x.abs() <= MAX_SINE_ARG { 0.0 } else { f32::NAN };
    (s0 * sin_sign + bad, c0 * cos_sign + bad)
}

/// sin of `x` alone, without branches, about half the work of [`sincos`] (the value-only
/// blocks of a SIREN are two-thirds sines): reduction by pi to [-pi/2, pi/2] (Cody-Waite,
/// [`PIO2_PARTS`] doubled) and the odd polynomial [`SIN_HALF`] (rounding dominates its error);
/// absolute error <= 3e-7 for |x| <= 1000. NaN, infinities and |x| > [`MAX_SINE_ARG`] give NaN.
#[inline(always)]
pub fn sin(x: f32) -> f32 {
    const FRAC_1_PI: f32 = core::f32::consts::FRAC_1_PI;
    const MAGIC: f32 = ROUND_MAGIC;
    let [pi_1, pi_2, pi_3] = PIO2_PARTS.map(|c| 2.0 * c);
    let [p0, p1, p2, p3] = SIN_HALF;
    let t = x * FRAC_1_PI + MAGIC;
    let k = t - MAGIC;
    // sin(x) = (-1)^k sin(r): k's low bit, from the mantissa of `t`, into the sign bit.
    let sign = (t.to_bits() & 1) << 31;
    let r = ((x - k * pi_1) - k * pi_2) - k * pi_3;
    let r2 = r * r;
    let p = r + r * r2 * (p0 + r2 * (p1 + r2 * (p2 + r2 * p3)));
    let bad = if x.abs() <= MAX_SINE_ARG { 0.0 } else { f32::NAN };
    f32::from_bits(p.to_bits() ^ sign) + bad
}

/// [`sincos`] of every lane, as a chain of element-wise passes (selects as bit operations), so
/// that short blocks vectorise too (a loop of 8 calls is unrolled before it is vectorised and
/// then stays scalar). The same operations as [`sincos`], so the same bits (a test checks it).
#[inline(always)]
pub fn sincos_lanes<const P: usize>(x: &[f32; P]) -> ([f32; P], [f32; P]) {
    const FRAC_2_PI: f32 = core::f32::consts::FRAC_2_PI;
    const MAGIC: f32 = ROUND_MAGIC;
    let [pio2_1, pio2_2, pio2_3] = PIO2_PARTS;
    let ([a0, a1, a2], [b0, b1, b2]) = (SIN_QUARTER, COS_QUARTER);
    let mut q = [0u32; P];
    let mut r = [0.0f32; P];
    for ((q, r), &x) in q.iter_mut().zip(r.iter_mut()).zip(x) {
        let t = x * FRAC_2_PI + MAGIC;
        let k = t - MAGIC;
        *q = t.to_bits();
        *r = ((x - k * pio2_1) - k * pio2_2) - k * pio2_3;
    }
    let mut s = [0.0f32; P];
    let mut c = [0.0f32; P];
    for ((s, c), &r) in s.iter_mut().zip(c.iter_mut()).zip(&r) {
        let r2 = r * r;
        *s = r + r * r2 * (a0 + r2 * (a1 + r2 * a2));
        *c = 1.0 - 0.5 * r2 + r2 * r2 * (b0 + r2 * (b1 + r2 * b2));
    }
    let one = 1.0f32.to_bits();
    for (((s, c), &q), &x) in s.iter_mut().zip(c.iter_mut()).zip(&q).zip(x) {
        let swap = 0u32.wrapping_sub(q & 1);
        let (sb, cb) = (s.to_bits(), c.to_bits());
        let s0 = f32::from_bits((sb & !swap) | (cb & swap));
        let c0 = f32::from_bits((cb & !swap) | (sb & swap));
        let sin_sign = f32::from_bits(one | ((q & 2) << 30));
        let cos_sign = f32::from_bits(one | ((q.wrapping_add(1) & 2) << 30));
        let bad = f32::from_bits(if x.abs() <= MAX_SINE_ARG { 0 } else { f32::NAN.to_bits() });
        *s = s0 * sin_sign + bad;
        *c = c0 * cos_sign + bad;
    }
    (s, c)
}

/// Softplus and its derivative (the sigmoid), as the model files define them:
/// log(1 + exp(beta h)) / beta, stable for large |beta h|.
#[inline]
pub fn softplus(h: f32, beta: f32) -> (f32, f32) {
    let bh = beta * h;
    let v = if bh > 20.0 { h } else { libm::log1pf(libm::expf(bh)) / beta };
    (v, 1.0 / (1.0 + libm::expf(-bh)))
}

/// ReLU and its derivative. NaN stays NaN.
#[inline(always)]
pub fn relu(h: f32) -> (f32, f32) {
    if h < 0.0 { (0.0, 0.0) } else { (h, 1.0) }
}

/// Applies an activation to a layer's channels: column 0 (pre-activation value) becomes
/// f(h), the tangent columns are multiplied by f'(h).
#[inline(always)]
pub fn activate<const P: usize, const C: usize>(
    act: super::Activation,
    channels: &mut [Lanes<P, C>],
) {
    match act {
        // Value-only blocks need no derivative: sin alone, about half the work.
        super::Activation::Sine if C == 1 => {
            for v in channels.iter_mut().filter_map(|ch| ch.first_mut()) {
                for x in v.iter_mut() {
                    *x = sin(*x);
                }
            }
        }
        super::Activation::Sine => {
            for ch in channels.iter_mut() {
                activate_channel(ch, sincos);
            }
        }
        super::Activation::Relu => {
            for ch in channels.iter_mut() {
                activate_channel(ch, relu);
            }
        }
        super::Activation::Softplus { beta } => {
            for ch in channels.iter_mut() {
                activate_channel(ch, |h| softplus(h, beta));
            }
        }
    }
}

/// [`activate`] on a value-only block that also records each lane's derivative f'(h) in
/// `tape` (one row per channel) for the backward pass ([`dense_i8_backward`]). Only the value
/// column (column 0) is read and written: the blocks it is for have no tangents.
#[inline(always)]
pub fn activate_taped<const P: usize, const C: usize>(
    act: super::Activation,
    channels: &mut [Lanes<P, C>],
    tape: &mut [[f32; P]],
) {
    match act {
        super::Activation::Sine => {
            let values = channels.iter_mut().filter_map(|ch| ch.first_mut());
            for (value, deriv) in values.zip(tape.iter_mut()) {
                (*value, *deriv) = sincos_lanes(value);
            }
        }
        super::Activation::Relu => taped(channels, tape, relu),
        super::Activation::Softplus { beta } => taped(channels, tape, |h| softplus(h, beta)),
    }
}

#[inline(always)]
fn taped<const P: usize, const C: usize>(
    channels: &mut [Lanes<P, C>],
    tape: &mut [[f32; P]],
    f: impl Fn(f32) -> (f32, f32),
) {
    let values = channels.iter_mut().filter_map(|ch| ch.first_mut());
    for (value, deriv) in values.zip(tape.iter_mut()) {
        // Through local lanes, so that the loop vectorises (one array in, two out).
        let (mut fv, mut fd) = ([0.0f32; P], [0.0f32; P]);
        for ((a, b), v) in fv.iter_mut().zip(fd.iter_mut()).zip(value.iter()) {
            (*a, *b) = f(*v);
        }
        *value = fv;
        *deriv = fd;
    }
}

/// Multiplies each gradient row by the recorded activation derivatives (the backward pass
/// through an activation: `g * f'(h)`).
#[inline(always)]
pub fn scale_by_tape<const P: usize>(grad: &mut [[f32; P]], tape: &[[f32; P]]) {
    for (g, d) in grad.iter_mut().zip(tape) {
        for (gv, dv) in g.iter_mut().zip(d) {
            *gv *= dv;
        }
    }
}

/// The backward pass through a layer 0's point columns: `grad_in[k] = sum_r P_rk grad[r]`
/// for the three point coordinates.
#[inline(always)]
pub fn point_layer_backward<const P: usize>(
    rows: impl Iterator<Item = [f32; 3]>,
    grad: &[[f32; P]],
    grad_in: &mut [[f32; P]; 3],
) {
    *grad_in = [[0.0; P]; 3];
    let [gx, gy, gz] = grad_in;
    for (g, [wx, wy, wz]) in grad.iter().zip(rows) {
        for (((x, y), z), gv) in gx.iter_mut().zip(gy.iter_mut()).zip(gz.iter_mut()).zip(g) {
            *x += wx * gv;
            *y += wy * gv;
            *z += wz * gv;
        }
    }
}

/// The backward pass through a dense int8 layer (the transpose of [`dense_i8`]):
/// `grad_in[j] = sum_r scale_r q_rj grad[r]` for `j < grad_in.len()`, over the rows that
/// `grad` covers. Four rows at a time, so that each `grad_in` lane is loaded and stored once
/// per four rows; every int8 weight is converted once and used on `P` lanes.
#[inline(always)]
pub fn dense_i8_backward<const P: usize>(
    weights: &[u8],
    stride: usize,
    scales: &[u8],
    grad: &[[f32; P]],
    grad_in: &mut [[f32; P]],
) {
    let stride = stride.max(1);
    for g in grad_in.iter_mut() {
        *g = [0.0; P];
    }
    let scaled = |g: &[f32; P], s: f32| {
        let mut u = [0.0f32; P];
        for (uv, gv) in u.iter_mut().zip(g) {
            *uv = gv * s;
        }
        u
    };
    let mut g4 = grad.chunks_exact(4);
    let mut w4 = weights.chunks_exact(4 * stride);
    let mut s4 = scales.chunks_exact(16);
    for ((g, w), s) in (&mut g4).zip(&mut w4).zip(&mut s4) {
        let mut rows = w.chunks_exact(stride);
        let mut sc = s.chunks_exact(4).map(super::format::le_f32);
        let (
            Some(r0),
            Some(r1),
            Some(r2),
            Some(r3),
            Some(s0),
            Some(s1),
            Some(s2),
            Some(s3),
            [g0, g1, g2, g3],
        ) = (
            rows.next(),
            rows.next(),
            rows.next(),
            rows.next(),
            sc.next(),
            sc.next(),
            sc.next(),
            sc.next(),
            g,
        )
        else {
            continue;
        };
        let (u0, u1, u2, u3) = (scaled(g0, s0), scaled(g1, s1), scaled(g2, s2), scaled(g3, s3));
        for ((((gi, &q0), &q1), &q2), &q3) in grad_in.iter_mut().zip(r0).zip(r1).zip(r2).zip(r3) {
            let (w0, w1, w2, w3) = (
                f32::from(q0 as i8),
                f32::from(q1 as i8),
                f32::from(q2 as i8),
                f32::from(q3 as i8),
            );
            for ((((gv, a), b), c), d) in gi.iter_mut().zip(&u0).zip(&u1).zip(&u2).zip(&u3) {
                *gv += w0 * a + w1 * b + w2 * c + w3 * d;
            }
        }
    }
    let rows = w4.remainder().chunks_exact(stride);
    let sc = s4.remainder().chunks_exact(4).map(super::format::le_f32);
    for ((g, row), s) in g4.remainder().iter().zip(rows).zip(sc) {
        let u = scaled(g, s);
        for (gi, &q) in grad_in.iter_mut().zip(row) {
            let w = f32::from(q as i8);
            for (gv, uv) in gi.iter_mut().zip(&u) {
                *gv += w * uv;
            }
        }
    }
}

#[inline(always)]
fn activate_channel<const P: usize, const C: usize>(
    ch: &mut Lanes<P, C>,
    f: impl Fn(f32) -> (f32, f32),
) {
    let Some((value, tangents)) = ch.split_first_mut() else { return };
    let mut deriv = [0.0f32; P];
    for (v, d) in value.iter_mut().zip(deriv.iter_mut()) {
        let (fv, fd) = f(*v);
        *v = fv;
        *d = fd;
    }
    for t in tangents.iter_mut() {
        for (ti, d) in t.iter_mut().zip(deriv.iter()) {
            *ti *= d;
        }
    }
}

/// Adds `bias` to the value column of each channel.
#[inline(always)]
pub fn add_bias<const P: usize, const C: usize>(
    channels: &mut [Lanes<P, C>],
    bias: impl Iterator<Item = f32>,
) {
    for (ch, b) in channels.iter_mut().zip(bias) {
        if let Some(v) = ch.first_mut() {
            for x in v.iter_mut() {
                *x += b;
            }
        }
    }
}

/// A network's layer 0 on a point block: `out[r] = W_r . input` over the three point
/// coordinates, in all columns (the tangents of the input go through the same linear map).
/// The bias is added separately.
#[inline(always)]
pub fn point_layer<const P: usize, const C: usize>(
    rows: impl Iterator<Item = [f32; 3]>,
    input: &[Lanes<P, C>; 3],
    out: &mut [Lanes<P, C>],
) {
    let [ix, iy, iz] = input;
    for (o, [wx, wy, wz]) in out.iter_mut().zip(rows) {
        for (((oc, xc), yc), zc) in o.iter_mut().zip(ix).zip(iy).zip(iz) {
            for (((ov, xv), yv), zv) in oc.iter_mut().zip(xc).zip(yc).zip(zc) {
                *ov = wx * xv + wy * yv + wz * zv;
            }
        }
    }
}

/// A dense int8 layer on a block: `out[r] = scale_r * sum_j q_rj * input[j]` in all lanes,
/// in the chosen [`Arithmetic`]; `packed` are the rows' weight pair words when the decoder
/// keeps them (fixed point only).
/// `rows` are `stride`-byte int8 rows; only the first `input.len()` bytes of each are read.
/// Output channels past the number of rows are left alone.
///
/// Value-only blocks (`C == 1`) process four rows at a time so that four independent
/// accumulators hide the add latency and each input lane load is shared; gradient blocks
/// already have `4 P` independent lanes per row.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn dense_i8_with<const P: usize, const C: usize>(
    arithmetic: Arithmetic,
    weights: &[u8],
    stride: usize,
    scales: &[u8],
    packed: Option<&[u32]>,
    input: &[Lanes<P, C>],
    out: &mut [Lanes<P, C>],
) {
    if C == 1 && arithmetic == Arithmetic::FixedPointValues {
        // The pair buffer is zeroed per layer: no larger than the layer needs.
        let n = input.len();
        super::fixed::with_pairs(n, |pairs| {
            let point_scale = super::fixed::quantize(input, pairs);
            super::fixed::dense(weights, stride, scales, packed, n, pairs, &point_scale, out);
        });
    } else {
        dense_i8(weights, stride, scales, input, out);
    }
}

/// How a dense int8 layer multiplies (see the module documentation of [`super`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Arithmetic {
    /// Value-only blocks (the distances, and the forward pass of a reverse-mode gradient) in
    /// integers with i32 sums: a sine network's hidden layers as integer phases and Q15 sines
    /// ([`super::phase`]), other activations per-point int16 ([`super::fixed`]); forward-mode
    /// tangent blocks in f32.
    #[default]
    FixedPointValues,
    /// Every block in f32 (each int8 weight converted to f32).
    Float,
}

/// A dense int8 layer in f32: see [`dense_i8_with`].
#[inline(always)]
pub fn dense_i8<const P: usize, const C: usize>(
    weights: &[u8],
    stride: usize,
    scales: &[u8],
    input: &[Lanes<P, C>],
    out: &mut [Lanes<P, C>],
) {
    let stride = stride.max(1);
    if C == 1 {
        let mut blocks = out.chunks_exact_mut(4);
        let mut wblocks = weights.chunks_exact(4 * stride);
        let mut sblocks = scales.chunks_exact(16);
        for ((o4, w4), s4) in (&mut blocks).zip(&mut wblocks).zip(&mut sblocks) {
            dense_rows4(w4, stride, s4, input, o4);
        }
        let tail = blocks.into_remainder();
        let rows = wblocks.remainder().chunks_exact(stride);
        let scales = sblocks.remainder().chunks_exact(4).map(super::format::le_f32);
        for ((o, row), s) in tail.iter_mut().zip(rows).zip(scales) {
            dense_row(row, s, input, o);
        }
    } else {
        let rows = weights.chunks_exact(stride);
        let scales = scales.chunks_exact(4).map(super::format::le_f32);
        for ((o, row), s) in out.iter_mut().zip(rows).zip(scales) {
            dense_row(row, s, input, o);
        }
    }
}

#[inline(always)]
fn dense_row<const P: usize, const C: usize>(
    row: &[u8],
    scale: f32,
    input: &[Lanes<P, C>],
    out: &mut Lanes<P, C>,
) {
    let mut acc = [[0.0f32; P]; C];
    for (a, &q) in input.iter().zip(row) {
        let w = f32::from(q as i8);
        for (acc_c, a_c) in acc.iter_mut().zip(a) {
            for (s, x) in acc_c.iter_mut().zip(a_c) {
                *s += w * x;
            }
        }
    }
    for (o_c, acc_c) in out.iter_mut().zip(&acc) {
        for (o, s) in o_c.iter_mut().zip(acc_c) {
            *o = s * scale;
        }
    }
}

#[inline(always)]
fn dense_rows4<const P: usize, const C: usize>(
    w4: &[u8],
    stride: usize,
    s4: &[u8],
    input: &[Lanes<P, C>],
    out: &mut [Lanes<P, C>],
) {
    let mut rows = w4.chunks_exact(stride);
    let (Some(r0), Some(r1), Some(r2), Some(r3)) =
        (rows.next(), rows.next(), rows.next(), rows.next())
    else {
        return;
    };
    let mut acc = [[[0.0f32; P]; C]; 4];
    for ((((a, &q0), &q1), &q2), &q3) in input.iter().zip(r0).zip(r1).zip(r2).zip(r3) {
        let w =
            [f32::from(q0 as i8), f32::from(q1 as i8), f32::from(q2 as i8), f32::from(q3 as i8)];
        for (acc_r, w_r) in acc.iter_mut().zip(w) {
            for (acc_c, a_c) in acc_r.iter_mut().zip(a) {
                for (s, x) in acc_c.iter_mut().zip(a_c) {
                    *s += w_r * x;
                }
            }
        }
    }
    let scales = s4.chunks_exact(4).map(super::format::le_f32);
    for ((o, acc_r), scale) in out.iter_mut().zip(&acc).zip(scales) {
        for (o_c, acc_c) in o.iter_mut().zip(acc_r) {
            for (ov, s) in o_c.iter_mut().zip(acc_c) {
                *ov = s * scale;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Absolute error bound of [`sincos`] against libm on |x| <= 1000.
    const SINCOS_TOL: f32 = 5e-7;

    #[test]
    fn sincos_matches_libm() {
        let mut worst = 0.0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 0.005;
            let (s, c) = sincos(x);
            worst = worst.max((s - libm::sinf(x)).abs()).max((c - libm::cosf(x)).abs());
        }
        assert!(worst <= SINCOS_TOL, "worst error {worst}");
        for x in [MAX_SINE_ARG * 0.99, -MAX_SINE_ARG * 0.7, 12345.678] {
            let (s, c) = sincos(x);
            assert!((s - libm::sinf(x)).abs() < 1e-4 && (c - libm::cosf(x)).abs() < 1e-4, "{x}");
        }
    }

    #[test]
    fn sincos_lanes_gives_the_bits_of_sincos() {
        let mut x = [0.0f32; 64];
        for (i, v) in x.iter_mut().enumerate() {
            *v = (i as f32 - 32.0) * 0.731 + 1e-3;
        }
        x[0] = f32::NAN;
        x[1] = f32::INFINITY;
        x[2] = -0.0;
        x[3] = 1e6;
        let (s, c) = sincos_lanes(&x);
        // The same bits, but for NaN, whose sign and payload depend on the order in which the
        // compiler puts the operands of an add (both are NaN).
        let same = |a: f32, b: f32| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
        for ((v, s), c) in x.iter().zip(s).zip(c) {
            let (es, ec) = sincos(*v);
            assert!(same(s, es) && same(c, ec), "at {v}: {s}, {c} vs {es}, {ec}");
        }
    }

    #[test]
    fn sin_matches_libm_and_sincos() {
        let mut worst = 0.0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 0.005;
            let s = sin(x);
            worst = worst.max((s - libm::sinf(x)).abs());
            assert!((s - sincos(x).0).abs() <= 2.0 * SINCOS_TOL, "{x}");
        }
        assert!(worst <= 3e-7, "worst error {worst}");
        for x in [MAX_SINE_ARG * 0.99, -MAX_SINE_ARG * 0.7, 12345.678] {
            assert!((sin(x) - libm::sinf(x)).abs() < 1e-4, "{x}");
        }
        for x in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e9, -MAX_SINE_ARG * 2.0] {
            assert!(sin(x).is_nan(), "{x}");
        }
        // Odd.
        for x in [0.1f32, 1.0, 2.5, 100.0] {
            assert_eq!(sin(-x).to_bits(), (-sin(x)).to_bits());
        }
        assert_eq!(sin(0.0), 0.0);
    }

    #[test]
    fn sincos_of_non_finite_or_huge_is_nan() {
        for x in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e9, -MAX_SINE_ARG * 2.0] {
            let (s, c) = sincos(x);
            assert!(s.is_nan() && c.is_nan(), "{x}");
        }
    }

    #[test]
    fn dense_rows4_and_row_agree() {
        // 6 rows of 5 inputs (stride 16): rows 0..4 through the 4-row path, 4..6 through the tail.
        let mut weights = [0u8; 6 * 16];
        for (i, w) in weights.iter_mut().enumerate() {
            if i % 16 < 5 {
                *w = (i as i32 * 37 % 255 - 127) as i8 as u8;
            }
        }
        let mut scales = [0u8; 24];
        for (i, s) in scales.chunks_exact_mut(4).enumerate() {
            s.copy_from_slice(&(0.01 * (i as f32 + 1.0)).to_le_bytes());
        }
        let mut input = [[[0.0f32; 2]; 1]; 5];
        for (j, a) in input.iter_mut().enumerate() {
            a[0] = [j as f32 * 0.5 - 1.0, 0.25 * j as f32];
        }
        let mut out = [[[0.0f32; 2]; 1]; 6];
        dense_i8(&weights, 16, &scales, &input, &mut out);
        for r in 0..6 {
            for p in 0..2 {
                let expect: f32 = (0..5)
                    .map(|j| f32::from(weights[r * 16 + j] as i8) * input[j][0][p])
                    .sum::<f32>()
                    * 0.01
                    * (r as f32 + 1.0);
                assert!((out[r][0][p] - expect).abs() < 1e-5, "row {r} point {p}");
            }
        }
    }
}
