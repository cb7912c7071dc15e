//! The value-only dense layer in fixed point: int8 weights times int16 activations, summed in
//! i32 by pairwise multiply-adds (`i16x8::dot`: SSE2 `pmaddwd`, NEON `smull` + `addp`, a scalar
//! loop elsewhere; AVX2 `vpmaddwd` on 8 points, or AVX-512 VNNI `vpdpwssd` on 16 points at
//! once, where `isa` finds them), one multiply per output back to f32.
//!
//! Operands: each point's activations as int16 pairs of consecutive channels ([`Pairs`]), and
//! each weight pair as one 32-bit word of two int16 ([`pair_word`]) that the kernel broadcasts
//! to every point of a vector. The decoder packs those words once at setup ([`pack_rows`],
//! `decoder::PACKED_WORDS`); rows it could not keep are packed here, four at a time.
//!
//! A sine network's hidden layers take Q15 activations as they are ([`quantize_q15`]: the
//! integer sines of [`super::phase`], exact as f32) and map their sums to phases
//! ([`dense_sine`]). Any other activation is quantized per point ([`quantize`]): each point's
//! largest |a| maps to 32 767, so a lane's rounding error is at most 1.5e-5 of its own
//! largest activation and one point never sets another's scale. The
//! sum of at most [`MAX_WIDTH`] products of an int8 and an int16 stays below 2^29, so the i32
//! accumulators cannot overflow. Integer sums are exact: the SIMD and the scalar paths (blocks
//! whose point count is not a multiple of 4) give the same bits.
//!
//! A point with a non-finite activation gets NaN outputs (its scale is NaN); the other points
//! of the block are unaffected.

use wide::{f32x4, i16x8, i32x4};

use super::format::{MAX_WIDTH, le_f32};
use super::kernels::Lanes;

/// One int16 activation pair (channels `2i`, `2i + 1`) per point: the operand layout of a
/// pairwise multiply-add.
pub type Pairs<const P: usize> = [[[i16; 2]; P]; MAX_WIDTH / 2];

/// The int8 weight pair `(a, b)` as the 32-bit word of two int16 (little-endian lanes: `a` in
/// the low half), the operand a pairwise multiply-add broadcasts.
#[inline(always)]
pub fn pair_word(a: u8, b: u8) -> u32 {
    u32::from(a as i8 as i16 as u16) | (u32::from(b as i8 as i16 as u16) << 16)
}

/// Writes the pair words of `rows` (each `stride` bytes, `in_dim` used) into `out`, row after
/// row, `in_dim.div_ceil(2)` words per row; returns the words written (0 if `out` is short).
pub fn pack_rows(weights: &[u8], stride: usize, in_dim: usize, out: &mut [u32]) -> usize {
    let per_row = in_dim.div_ceil(2);
    let rows = weights.len() / stride.max(1);
    let Some(out) = out.get_mut(..rows * per_row) else { return 0 };
    for (dst, row) in out.chunks_exact_mut(per_row.max(1)).zip(weights.chunks_exact(stride.max(1)))
    {
        for (w, pair) in dst.iter_mut().zip(row.chunks_exact(2)) {
            *w = match *pair {
                [a, b] => pair_word(a, b),
                _ => 0,
            };
        }
    }
    rows * per_row
}

/// Chunks of four points the vector path takes (blocks of up to 32 points; larger ones take
/// the scalar loop).
const CHUNKS4: usize = 8;

/// The largest quantized activation.
const Q_MAX: f32 = 32_767.0;

/// Rounds `x` (|x| <= 32 767) to the nearest integer, ties to even, without a branch, a call
/// or a float-to-int conversion: adding 1.5 * 2^23 pushes the fraction out of the mantissa,
/// whose low bits are then the integer. (A NaN gives some integer; its lane's scale is NaN.)
#[inline(always)]
fn round_to_i16(x: f32) -> i16 {
    const MAGIC: f32 = 12_582_912.0;
    ((x + MAGIC).to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32) as i16
}

/// Quantizes the channels `input` (their value column, column 0) into `pairs` (the channel
/// past an odd count is zero; `pairs` needs `input.len().div_ceil(2)` entries, at most
/// [`Pairs`]'s, and channels past its end are not quantized) and returns each point's scale `s`
/// (activation = `s * q`; NaN for a point with a non-finite activation, 0 for an all-zero one).
#[inline(always)]
pub fn quantize<const P: usize, const C: usize>(
    input: &[Lanes<P, C>],
    pairs: &mut [[[i16; 2]; P]],
) -> [f32; P] {
    let mut max = [0.0f32; P];
    let mut probe = [0.0f32; P];
    for ch in input.iter().filter_map(|c| c.first()) {
        // Four lanes at a time (LLVM left the plain loop scalar), then any rest.
        let quads = max.chunks_exact_mut(4).zip(probe.chunks_exact_mut(4)).zip(ch.chunks_exact(4));
        for ((m4, z4), v4) in quads {
            let (Ok(m), Ok(z), Ok(v)) =
                (<[f32; 4]>::try_from(&*m4), <[f32; 4]>::try_from(&*z4), <[f32; 4]>::try_from(v4))
            else {
                continue;
            };
            let (m, v) = (f32x4::from(m), f32x4::from(v));
            // `max` takes the non-NaN operand: a NaN `|v|` leaves the lane's maximum, as below.
            let m = m.max(v.abs());
            let z = f32x4::from(z) + v * 0.0;
            for ((dm, dz), (xm, xz)) in
                m4.iter_mut().zip(z4.iter_mut()).zip(m.to_array().into_iter().zip(z.to_array()))
            {
                *dm = xm;
                *dz = xz;
            }
        }
        let done = P / 4 * 4;
        for ((m, z), v) in max.iter_mut().zip(probe.iter_mut()).zip(ch).skip(done) {
            let a = v.abs();
            *m = if a > *m { a } else { *m };
            // NaN for NaN or an infinity, 0 otherwise.
            *z += *v * 0.0;
        }
    }
    let mut inv = [0.0f32; P];
    let mut scale = [0.0f32; P];
    for (((i, s), m), z) in inv.iter_mut().zip(scale.iter_mut()).zip(max).zip(probe) {
        // NaN max never happens (comparisons skip NaN); an infinite one zeroes the lane,
        // whose scale the probe makes NaN.
        *i = if m > 0.0 && m.is_finite() { Q_MAX / m } else { 0.0 };
        *s = m / Q_MAX + z;
    }
    fill_pairs(input, pairs, &inv);
    scale
}

/// Each point's channels (their value column) times its `inv`, rounded to int16, into
/// `pairs` (channels `2i`, `2i + 1` in entry `i`; the channel past an odd count is zero;
/// channels past `pairs`' end are not written).
#[inline(always)]
fn fill_pairs<const P: usize, const C: usize>(
    input: &[Lanes<P, C>],
    pairs: &mut [[[i16; 2]; P]],
    inv: &[f32; P],
) {
    let mut channels = input.chunks(2);
    for pair in pairs.iter_mut() {
        match channels
            .next()
            .map(|c| (c.first().and_then(|l| l.first()), c.get(1).and_then(|h| h.first())))
        {
            Some((Some(lo), Some(hi))) => {
                for ((q, (a, b)), k) in pair.iter_mut().zip(lo.iter().zip(hi)).zip(inv) {
                    *q = [round_to_i16(a * k), round_to_i16(b * k)];
                }
            }
            Some((Some(lo), None)) => {
                for ((q, a), k) in pair.iter_mut().zip(lo).zip(inv) {
                    *q = [round_to_i16(a * k), 0];
                }
            }
            _ => break,
        }
    }
}

/// Runs `f` with a zeroed pair buffer (see [`Pairs`]) large enough for `channels` input
/// channels: 16 or 32 pairs when they fit (it is zeroed per block), else [`MAX_WIDTH`]'s.
#[inline(always)]
pub fn with_pairs<const P: usize, R>(
    channels: usize,
    f: impl FnOnce(&mut [[[i16; 2]; P]]) -> R,
) -> R {
    match channels.div_ceil(2) {
        0..=16 => f(&mut [[[0i16; 2]; P]; 16]),
        17..=32 => f(&mut [[[0i16; 2]; P]; 32]),
        _ => f(&mut [[[0i16; 2]; P]; MAX_WIDTH / 2]),
    }
}

/// `out[r] = scale_r * sum_j q_rj * a_j` over the first `in_dim` channels of `pairs` (with
/// per-point scales `point_scale`, from [`quantize`]), for each `stride`-byte int8 row of
/// `weights` and its f32 scale in `scales`. Output channels past the number of rows are left
/// alone (as are columns past the first).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn dense<const P: usize, const C: usize>(
    weights: &[u8],
    stride: usize,
    scales: &[u8],
    packed: Option<&[u32]>,
    in_dim: usize,
    pairs: &[[[i16; 2]; P]],
    point_scale: &[f32; P],
    out: &mut [Lanes<P, C>],
) {
    let rows = out.len().min(scales.len() / 4).min(weights.len() / stride.max(1));
    let mut outs = out.iter_mut();
    let mut row_scales = scales.chunks_exact(4).map(le_f32);
    for_each_row_sums(weights, stride, packed, in_dim, pairs, rows, |sum| {
        if let (Some(o), Some(s)) = (outs.next(), row_scales.next()) {
            write_row(o, sum, s, point_scale);
        }
    });
}

/// Calls `f` with the integer sums of each of the first `rows` rows of `weights` (each
/// `stride` bytes, `in_dim` inputs used) with the activation `pairs`, in row order, four rows
/// at a time: the rows' pair words come from `packed` (made once per decoder, [`pack_rows`])
/// or, for a model too large for that, are made here.
#[inline(always)]
fn for_each_row_sums<const P: usize>(
    weights: &[u8],
    stride: usize,
    packed: Option<&[u32]>,
    in_dim: usize,
    pairs: &[[[i16; 2]; P]],
    rows: usize,
    mut f: impl FnMut(&[i32; P]),
) {
    let stride = stride.max(1);
    let per_row = in_dim.div_ceil(2).max(1);
    let pairs = pairs.get(..in_dim.div_ceil(2)).unwrap_or(pairs);
    // A last group of fewer than four rows repeats its first row, whose extra sums are not
    // passed on.
    let mut local = [[0u32; MAX_WIDTH / 2]; 4];
    for r in (0..rows).step_by(4) {
        let m = (rows - r).min(4);
        let words: [&[u32]; 4] = match packed.and_then(|p| p.get(r * per_row..(r + m) * per_row)) {
            Some(rows) => {
                let (first, mut it) =
                    (rows.get(..per_row).unwrap_or(&[]), rows.chunks_exact(per_row));
                [(); 4].map(|_| it.next().unwrap_or(first))
            }
            None => {
                for (k, dst) in local.iter_mut().enumerate().take(m) {
                    let row = weights.get((r + k) * stride..(r + k + 1) * stride).unwrap_or(&[]);
                    pack_rows(row, stride, in_dim, dst);
                }
                core::array::from_fn(|k| {
                    local.get(if k < m { k } else { 0 }).map_or(&[][..], |w| &w[..])
                })
            }
        };
        let sums = dot4(words, pairs);
        for sum in sums.iter().take(m) {
            f(sum);
        }
    }
}

/// Quantizes channels whose values are Q15 activations (the integer sines of
/// [`super::phase`], exact as f32) back to their integers, in `pairs` as [`quantize`] does,
/// and returns each point's poison: NaN for a point with a non-finite activation, else 0.
#[inline(always)]
pub fn quantize_q15<const P: usize, const C: usize>(
    input: &[Lanes<P, C>],
    pairs: &mut [[[i16; 2]; P]],
) -> [f32; P] {
    let mut probe = [0.0f32; P];
    for ch in input.iter().filter_map(|c| c.first()) {
        for (z, v) in probe.iter_mut().zip(ch) {
            *z += *v * 0.0;
        }
    }
    fill_pairs(input, pairs, &[super::phase::Q15; P]);
    probe
}

/// A hidden sine layer in integers: each row's sums through its phase map (`phases[r]`;
/// `None`: NaN outputs) to its Q15 sines ([`super::phase::sine_row`]), written as exact f32
/// into column 0 of `out`, with each point's `poison` added; with `tape`, the cosines into
/// `tape[r]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn dense_sine<const P: usize, const C: usize>(
    weights: &[u8],
    stride: usize,
    packed: Option<&[u32]>,
    in_dim: usize,
    pairs: &[[[i16; 2]; P]],
    phases: &[Option<super::phase::RowPhase>],
    poison: &[f32; P],
    out: &mut [Lanes<P, C>],
    mut tape: Option<&mut [[f32; P]]>,
) {
    let rows = out.len().min(phases.len()).min(weights.len() / stride.max(1));
    let mut outs = out.iter_mut().filter_map(|ch| ch.first_mut());
    let mut row_phases = phases.iter();
    let mut r = 0;
    for_each_row_sums(weights, stride, packed, in_dim, pairs, rows, |sum| {
        let deriv = tape.as_deref_mut().and_then(|t| t.get_mut(r));
        if let (Some(o), Some(ph)) = (outs.next(), row_phases.next()) {
            super::phase::sine_row(sum, *ph, poison, o, deriv);
        }
        r += 1;
    });
}

#[inline(always)]
fn write_row<const P: usize, const C: usize>(
    out: &mut Lanes<P, C>,
    sum: &[i32; P],
    scale: f32,
    point_scale: &[f32; P],
) {
    let Some(o) = out.first_mut() else { return };
    // Four lanes at a time (`cvtdq2ps`: the same rounding as `as f32`); left to itself, LLVM
    // unrolled this loop into scalar conversions, 7% of a refinement.
    let quads = o.chunks_exact_mut(4).zip(sum.chunks_exact(4)).zip(point_scale.chunks_exact(4));
    for ((o4, s4), p4) in quads {
        let (Ok(s4), Ok(p4)) = (<[i32; 4]>::try_from(s4), <[f32; 4]>::try_from(p4)) else {
            continue;
        };
        let v = i32x4::from(s4).round_float() * (f32x4::from(p4) * scale);
        for (d, x) in o4.iter_mut().zip(v.to_array()) {
            *d = x;
        }
    }
    let done = P / 4 * 4;
    for ((ov, &acc), ps) in o.iter_mut().zip(sum).zip(point_scale).skip(done) {
        *ov = acc as f32 * (scale * ps);
    }
}

/// A weight pair word ([`pair_word`]) broadcast to the four points of a vector.
#[inline(always)]
fn broadcast(word: u32) -> i16x8 {
    bytemuck::cast(i32x4::splat(word as i32))
}

/// Four points' activation pairs as eight int16 lanes.
#[inline(always)]
fn lanes4(points: &[[i16; 2]]) -> i16x8 {
    match <[i16; 8]>::try_from(points.as_flattened()) {
        Ok(lanes) => i16x8::from(lanes),
        Err(_) => i16x8::ZERO,
    }
}

/// The integer dot products of four rows of weight pair words ([`pair_word`]) with every
/// point's activations (`pairs` has one entry per pair of input channels; the rows are read
/// that far).
#[inline(always)]
fn dot4<const P: usize>(rows: [&[u32]; 4], pairs: &[[[i16; 2]; P]]) -> [[i32; P]; 4] {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if P.is_multiple_of(16)
        && P <= 16 * vnni::CHUNKS
        && super::isa::level() == super::isa::Level::Avx512
    {
        #[allow(unsafe_code)]
        // SAFETY: `isa::level` found AVX-512 F, BW and VNNI on this CPU at run time.
        return unsafe { vnni::dot4(rows, pairs) };
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if P.is_multiple_of(8)
        && P <= 8 * avx2::CHUNKS
        && super::isa::level() >= super::isa::Level::Avx2
    {
        #[allow(unsafe_code)]
        // SAFETY: `isa::level` found AVX2 on this CPU at run time.
        return unsafe { avx2::dot4(rows, pairs) };
    }
    let [r0, r1, r2, r3] = rows.map(|r| r.iter());
    let weights = r0.zip(r1).zip(r2).zip(r3);
    let mut acc = [[0i32; P]; 4];
    if !P.is_multiple_of(4) || P > 4 * CHUNKS4 {
        for (pair, (((w0, w1), w2), w3)) in pairs.iter().zip(weights) {
            for (a, &w) in acc.iter_mut().zip([w0, w1, w2, w3]) {
                let (k0, k1) = (i32::from(w as u16 as i16), i32::from((w >> 16) as u16 as i16));
                for (s, [x0, x1]) in a.iter_mut().zip(pair) {
                    *s += k0 * i32::from(*x0) + k1 * i32::from(*x1);
                }
            }
        }
        return acc;
    }
    // Per weight pair, the four rows' pairs broadcast once and used on every chunk of four
    // points (the first P / 4 of `sums`).
    let mut sums = [[i32x4::ZERO; 4]; CHUNKS4];
    for (pair, (((w0, w1), w2), w3)) in pairs.iter().zip(weights) {
        let w = [broadcast(*w0), broadcast(*w1), broadcast(*w2), broadcast(*w3)];
        for (s, points) in sums.iter_mut().zip(pair.chunks_exact(4)) {
            let x = lanes4(points);
            for (sv, wv) in s.iter_mut().zip(w) {
                *sv += x.dot(wv);
            }
        }
    }
    for (s, c) in sums.iter().zip(0..P / 4) {
        for (a, sv) in acc.iter_mut().zip(s) {
            for (dst, v) in a.iter_mut().skip(4 * c).zip(sv.to_array()) {
                *dst = v;
            }
        }
    }
    acc
}

/// The same dot products with AVX-512 VNNI (`vpdpwssd`: 16 points' pairs times a broadcast
/// weight pair, added to 16 i32 sums, in one instruction), for blocks of 16 or 32 points. The
/// sums are the same integers as the portable path's.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod vnni {
    use core::arch::x86_64::{
        __m512i, _mm512_dpwssd_epi32, _mm512_set1_epi32, _mm512_setzero_si512,
    };

    /// Chunks of 16 points a block may have.
    pub const CHUNKS: usize = 2;

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub fn dot4<const P: usize>(rows: [&[u32]; 4], pairs: &[[[i16; 2]; P]]) -> [[i32; P]; 4] {
        let [r0, r1, r2, r3] = rows.map(|r| r.iter());
        let weights = r0.zip(r1).zip(r2).zip(r3);
        let mut acc = [[_mm512_setzero_si512(); 4]; CHUNKS];
        for (pair, (((w0, w1), w2), w3)) in pairs.iter().zip(weights) {
            let w = [w0, w1, w2, w3].map(|&word| _mm512_set1_epi32(word as i32));
            for (a, chunk) in acc.iter_mut().zip(pair.chunks_exact(16)) {
                let Ok(lanes) = <[[i16; 2]; 16]>::try_from(chunk) else { continue };
                let x: __m512i = bytemuck::cast(lanes);
                for (av, wv) in a.iter_mut().zip(w) {
                    *av = _mm512_dpwssd_epi32(*av, x, wv);
                }
            }
        }
        let mut out = [[0i32; P]; 4];
        for (c, a) in acc.iter().enumerate().take(P / 16) {
            for (row, av) in out.iter_mut().zip(a) {
                let sums: [i32; 16] = bytemuck::cast(*av);
                for (dst, v) in row.iter_mut().skip(16 * c).zip(sums) {
                    *dst = v;
                }
            }
        }
        out
    }
}

/// The same dot products with AVX2 (`vpmaddwd` on 256 bits: 8 points' pairs times a broadcast
/// weight pair, 8 i32 sums per instruction, twice the 128-bit `i16x8::dot` of the portable
/// path), for blocks of 8 to 32 points. One chunk of 8 points at a time through every weight
/// pair, so that its four rows' sums, the chunk and the four broadcasts stay in registers (all
/// four chunks at once would need 16 accumulators, all of AVX2's registers). The sums are the
/// same integers as the portable path's.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod avx2 {
    use core::arch::x86_64::{
        __m256i, _mm256_add_epi32, _mm256_madd_epi16, _mm256_set1_epi32, _mm256_setzero_si256,
    };

    /// Chunks of 8 points a block may have.
    pub const CHUNKS: usize = 4;

    #[target_feature(enable = "avx2")]
    pub fn dot4<const P: usize>(rows: [&[u32]; 4], pairs: &[[[i16; 2]; P]]) -> [[i32; P]; 4] {
        let mut out = [[0i32; P]; 4];
        for c in 0..P / 8 {
            let [r0, r1, r2, r3] = rows.map(|r| r.iter());
            let weights = r0.zip(r1).zip(r2).zip(r3);
            let mut acc = [_mm256_setzero_si256(); 4];
            for (pair, (((w0, w1), w2), w3)) in pairs.iter().zip(weights) {
                let Some(Ok(lanes)) = pair.get(8 * c..8 * c + 8).map(<[[i16; 2]; 8]>::try_from)
                else {
                    continue;
                };
                let x: __m256i = bytemuck::cast(lanes);
                for (av, &word) in acc.iter_mut().zip([w0, w1, w2, w3]) {
                    *av =
                        _mm256_add_epi32(*av, _mm256_madd_epi16(x, _mm256_set1_epi32(word as i32)));
                }
            }
            for (row, av) in out.iter_mut().zip(acc) {
                let sums: [i32; 8] = bytemuck::cast(av);
                for (dst, v) in row.iter_mut().skip(8 * c).zip(sums) {
                    *dst = v;
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quant::kernels::dense_i8;

    fn lcg(state: &mut u64) -> f32 {
        *state =
            state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        ((*state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// A random int8 layer (`rows` x `cols`, stride 16-aligned) and its scales.
    fn layer(rows: usize, cols: usize, seed: u64) -> (std::vec::Vec<u8>, usize, std::vec::Vec<u8>) {
        let stride = cols.div_ceil(16) * 16;
        let mut st = seed;
        let mut w = std::vec![0u8; rows * stride];
        for r in 0..rows {
            for c in 0..cols {
                w[r * stride + c] = ((lcg(&mut st) * 127.0) as i8) as u8;
            }
        }
        let scales =
            (0..rows).flat_map(|_| (0.01 + 0.01 * lcg(&mut st).abs()).to_le_bytes()).collect();
        (w, stride, scales)
    }

    fn block<const P: usize>(channels: usize, seed: u64) -> std::vec::Vec<Lanes<P, 1>> {
        let mut st = seed;
        (0..channels).map(|_| [core::array::from_fn(|_| lcg(&mut st))]).collect()
    }

    fn run<const P: usize>(
        w: &[u8],
        stride: usize,
        s: &[u8],
        input: &[Lanes<P, 1>],
        rows: usize,
    ) -> std::vec::Vec<Lanes<P, 1>> {
        let mut pairs = [[[0i16; 2]; P]; MAX_WIDTH / 2];
        let ps = quantize(input, &mut pairs);
        let mut out = std::vec![[[0.0f32; P]]; rows];
        dense(w, stride, s, None, input.len(), &pairs, &ps, &mut out);
        // The same with the rows packed beforehand.
        let mut words = std::vec![0u32; rows * input.len().div_ceil(2)];
        assert_eq!(pack_rows(w, stride, input.len(), &mut words), words.len());
        let mut again = std::vec![[[0.0f32; P]]; rows];
        dense(w, stride, s, Some(&words), input.len(), &pairs, &ps, &mut again);
        let bits = |o: &[Lanes<P, 1>]| {
            o.iter().flatten().flatten().map(|v| v.to_bits()).collect::<std::vec::Vec<_>>()
        };
        assert_eq!(bits(&out), bits(&again));
        out
    }

    #[test]
    fn fixed_point_layer_matches_the_f32_layer() {
        for (rows, cols) in [(64, 64), (7, 33), (3, 64), (128, 128), (5, 1)] {
            let (w, stride, s) = layer(rows, cols, rows as u64 * 31 + cols as u64);
            let input = block::<8>(cols, 7);
            let fixed = run(&w, stride, &s, &input, rows);
            let mut float = std::vec![[[0.0f32; 8]]; rows];
            dense_i8(&w, stride, &s, &input, &mut float);
            let size: f32 = s.chunks_exact(4).map(le_f32).fold(0.0, f32::max) * 127.0 * cols as f32;
            for (a, b) in fixed.iter().flatten().flatten().zip(float.iter().flatten().flatten()) {
                // Rounding each activation by <= 1/65534 of the point's largest.
                assert!((a - b).abs() <= size * 1.6e-5, "{rows}x{cols}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn simd_and_scalar_paths_give_the_same_bits() {
        let (w, stride, s) = layer(64, 64, 3);
        let input8 = block::<8>(64, 11);
        let wide = run(&w, stride, &s, &input8, 64);
        // The same points one at a time (P = 1: the scalar path).
        for p in 0..8 {
            let single: std::vec::Vec<Lanes<1, 1>> = input8.iter().map(|[c]| [[c[p]]]).collect();
            let one = run(&w, stride, &s, &single, 64);
            for (r, [[v]]) in one.iter().enumerate() {
                assert_eq!(v.to_bits(), wide[r][0][p].to_bits(), "row {r} point {p}");
            }
        }
    }

    /// Checks `fast` (a SIMD `dot4` of 32 points) against the sums taken one product at a time,
    /// and the dispatched `dot4` too.
    #[cfg(target_arch = "x86_64")]
    fn sums_match(fast: impl Fn([&[u32]; 4], &[[[i16; 2]; 32]]) -> [[i32; 32]; 4]) {
        for cols in [64, 33, 128] {
            let (w, stride, _) = layer(4, cols, cols as u64);
            let per_row = cols.div_ceil(2);
            let mut words = std::vec![0u32; 4 * per_row];
            pack_rows(&w, stride, cols, &mut words);
            let byte_rows: std::vec::Vec<&[u8]> = w.chunks_exact(stride).collect();
            let word_rows: std::vec::Vec<&[u32]> = words.chunks_exact(per_row).collect();
            let rows = [word_rows[0], word_rows[1], word_rows[2], word_rows[3]];
            let input = block::<32>(cols, 5);
            let mut pairs = [[[0i16; 2]; 32]; MAX_WIDTH / 2];
            quantize(&input, &mut pairs);
            let pairs = &pairs[..cols.div_ceil(2)];
            // The portable path's integers (no dispatch inside: the scalar and wide loops).
            let mut portable = [[0i32; 32]; 4];
            for (r, row) in byte_rows.iter().take(4).enumerate() {
                for (p, acc) in portable[r].iter_mut().enumerate() {
                    *acc = (0..cols)
                        .map(|j| i32::from(row[j] as i8) * i32::from(pairs[j / 2][p][j % 2]))
                        .sum();
                }
            }
            assert_eq!(fast(rows, pairs), portable, "{cols} columns");
            assert_eq!(dot4(rows, pairs), portable, "{cols} columns, dispatched");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vnni_sums_are_the_portable_sums() {
        let vnni = std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vnni");
        if !vnni {
            std::eprintln!("no AVX-512 VNNI on this CPU: nothing to compare");
            return;
        }
        #[allow(unsafe_code)]
        // SAFETY: AVX-512 F, BW and VNNI were detected above.
        sums_match(|rows, pairs| unsafe { vnni::dot4(rows, pairs) });
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_sums_are_the_portable_sums() {
        if !std::is_x86_feature_detected!("avx2") {
            std::eprintln!("no AVX2 on this CPU: nothing to compare");
            return;
        }
        #[allow(unsafe_code)]
        // SAFETY: AVX2 was detected above.
        sums_match(|rows, pairs| unsafe { avx2::dot4(rows, pairs) });
        // A block of 8 and one of 24 points (one and three chunks).
        let (w, stride, _) = layer(4, 64, 9);
        let mut words = std::vec![0u32; 4 * 32];
        pack_rows(&w, stride, 64, &mut words);
        let word_rows: std::vec::Vec<&[u32]> = words.chunks_exact(32).collect();
        let rows = [word_rows[0], word_rows[1], word_rows[2], word_rows[3]];
        let mut pairs8 = [[[0i16; 2]; 8]; MAX_WIDTH / 2];
        quantize(&block::<8>(64, 3), &mut pairs8);
        let mut pairs24 = [[[0i16; 2]; 24]; MAX_WIDTH / 2];
        quantize(&block::<24>(64, 4), &mut pairs24);
        #[allow(unsafe_code)]
        // SAFETY: AVX2 was detected above.
        let (fast8, fast24) =
            unsafe { (avx2::dot4(rows, &pairs8[..32]), avx2::dot4(rows, &pairs24[..32])) };
        let scalar = |p: &[[[i16; 2]; 1]]| {
            dot4(rows, p)[..].iter().map(|r| r[0]).collect::<std::vec::Vec<_>>()
        };
        for k in 0..8 {
            let one: std::vec::Vec<[[i16; 2]; 1]> = pairs8[..32].iter().map(|q| [q[k]]).collect();
            assert_eq!(scalar(&one), fast8.iter().map(|r| r[k]).collect::<std::vec::Vec<_>>());
        }
        for k in [0, 9, 23] {
            let one: std::vec::Vec<[[i16; 2]; 1]> = pairs24[..32].iter().map(|q| [q[k]]).collect();
            assert_eq!(scalar(&one), fast24.iter().map(|r| r[k]).collect::<std::vec::Vec<_>>());
        }
    }

    #[test]
    fn a_bad_point_does_not_touch_its_neighbours() {
        let (w, stride, s) = layer(8, 16, 5);
        let clean = block::<4>(16, 9);
        let mut dirty = clean.clone();
        dirty[3][0][1] = f32::NAN;
        dirty[5][0][2] = f32::INFINITY;
        let (a, b) = (run(&w, stride, &s, &clean, 8), run(&w, stride, &s, &dirty, 8));
        for (ra, rb) in a.iter().zip(&b) {
            assert!(rb[0][1].is_nan() && rb[0][2].is_nan());
            assert_eq!(ra[0][0].to_bits(), rb[0][0].to_bits());
            assert_eq!(ra[0][3].to_bits(), rb[0][3].to_bits());
        }
        let zero = std::vec![[[0.0f32; 4]]; 16];
        assert!(run(&w, stride, &s, &zero, 8).iter().flatten().flatten().all(|v| *v == 0.0));
    }
}
