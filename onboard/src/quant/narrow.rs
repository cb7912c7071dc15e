//! Point-major AVX2 and AVX-512 VNNI kernels for narrow models (every layer at most
//! [`WIDTH`] = 32 channels wide, sine activations: the shipped models), with `std` on x86-64.
//!
//! The blocked kernels ([`super::kernels`], [`super::fixed`]) keep a block's activations per
//! channel, `P` points in the lanes: right for wide layers, where each weight is used on many
//! points, but a refinement asks for ~18 distances and ~6 gradients at a time, so the blocks
//! of 4 to 32 points run part empty, and at 32 channels the per-channel loops and buffers
//! cost more than the multiply-adds. Here one point's 32 channels are the lanes (four 256-bit
//! vectors, or two of 512 bits), a few points go through each layer together (two, or four
//! for the VNNI build's distances and its gradients' forward pass) so that every weight vector
//! loaded serves all and their chains of dependent steps interleave, and nothing is padded but
//! a batch's last run (its last point repeated).
//!
//! The arithmetic is the blocked path's, operation for operation, so the results are the same
//! bits (tests `the_narrow_kernels_give_the_blocked_bits`): layer 0 in f32 (`((wx x + wy y) +
//! wz z) + b`) turned into Q16 phases ([`super::phase::phase_of_radians`]), the hidden dense
//! layers in integers (exact i32 sums of weight pairs by `vpmaddwd`, the row's phase map by
//! `vpmulld` and `vpaddd`, its high half, and the Q15 sine of [`super::phase::sin_q15`] on 16
//! lanes by `vpmulhrsw`: the next layer's operand as it comes), the output layer's sums
//! rescaled to f32 (`sum * (2^-15 * s_row) + b`), and the reverse-mode backward pass in f32
//! with the blocked path's grouping of rows (four at a time, then one by one), from zero.
//! With AVX-512 F, BW, VL and VNNI ([`Level::Avx512`]) the same arithmetic runs on 512 bits
//! ([`zmm`]: a point's channels in two vectors, its phases and sines in one) and the dense
//! layers' multiply-adds are `vpdpwssd`, one instruction for `vpmaddwd` and `vpaddd` (the same
//! i32 sums); one macro stamps the kernels' control flow for either ([`ymm`] or [`zmm`]).
//! [`Kernels`] picks the build, and `TRANSGRASP_KERNELS=avx2` keeps the AVX2 one.
//! A point whose layer-0 pre-activation is out of the sine's range or NaN is poisoned (its
//! outputs and tape NaN) as the blocked path's NaN lanes poison it.
//!
//! Tables ([`Narrow`], made once per decoder, about 45 KiB): per dense layer the weight pair
//! words transposed (input pair `k`, then the rows: one vector holds eight rows' words for one
//! pair) for the forward pass, row by row for an output layer's dot products, the hidden
//! rows' phase maps, and the int8 rows as f32 for the backward pass.

use core::arch::x86_64::{
    __m128, __m256, __m256i, _CMP_LE_OQ, _mm_add_epi32, _mm_add_ps, _mm_cvtsi128_si32, _mm_mul_ps,
    _mm_set1_ps, _mm_setzero_ps, _mm_shuffle_epi32, _mm256_add_epi16, _mm256_add_epi32,
    _mm256_add_ps, _mm256_adds_epi16, _mm256_and_ps, _mm256_andnot_ps, _mm256_castps_si256,
    _mm256_castsi256_si128, _mm256_cmp_ps, _mm256_cvtepi16_epi32, _mm256_cvtepi32_ps,
    _mm256_cvtss_f32, _mm256_extracti128_si256, _mm256_madd_epi16, _mm256_max_epi16,
    _mm256_min_epi16, _mm256_mul_ps, _mm256_mulhrs_epi16, _mm256_mullo_epi32, _mm256_packs_epi32,
    _mm256_permute_ps, _mm256_permute2f128_ps, _mm256_permute4x64_epi64, _mm256_set1_epi16,
    _mm256_set1_epi32, _mm256_set1_ps, _mm256_setzero_ps, _mm256_setzero_si256, _mm256_srai_epi32,
    _mm256_sub_epi16, _mm256_sub_epi32, _mm256_sub_ps,
};

use super::fixed::pair_word;
use super::format::{Activation, DEFORM_OUT, MAX_WIDTH, Model, NetView, POINT_DIM};
use super::isa::{self, Level};
use super::kernels::{MAX_SINE_ARG, ROUND_MAGIC};
use super::phase::{INV_Q15, INV_TAU, QUARTER, SIN_POLY, row_phase};
use crate::sdf::Vec3;

mod zmm;

/// Channels of every layer of a narrow model (narrower layers are padded with zero weights,
/// which leave the sums, the scales and the sines unchanged: sin 0 = 0).
pub const WIDTH: usize = 32;
/// Input pairs of a dense layer.
const PAIRS: usize = WIDTH / 2;
/// 8-lane vectors per layer.
const BLOCKS: usize = WIDTH / 8;
/// Dense layers (after layer 0) per network the tables hold: the shipped models have three
/// (two hidden and the output).
pub const DENSE_LAYERS: usize = 3;
/// Hidden layers per network (layer 0 and every dense layer but the last).
const HIDDEN: usize = DENSE_LAYERS;

/// [`WIDTH`] f32 values as the four vectors a point's channels are.
type Row = [[f32; 8]; BLOCKS];

/// Value `i` of a [`Row`].
#[inline(always)]
fn at(row: &mut Row, i: usize) -> Option<&mut f32> {
    row.get_mut(i / 8).and_then(|b| b.get_mut(i % 8))
}

/// One dense layer laid out for the point-major kernels.
#[derive(Clone)]
struct Dense {
    /// `words[k][b]`: the weight pair words ([`pair_word`]) of input pair `k` for rows
    /// `8 b .. 8 b + 8`; zero past the layer's shape.
    words: [[[u32; 8]; BLOCKS]; PAIRS],
    /// The int8 rows as f32 (`rows_f32[r]`: row `r`, eight inputs per vector), for the
    /// backward pass.
    rows_f32: [Row; WIDTH],
    scales: Row,
    biases: Row,
    /// The rows' pair words row by row (`out_words[r]`: row `r`'s input pairs), for an output
    /// layer (at most 8 rows), whose sums are dot products of a point's channels.
    out_words: [[u32; PAIRS]; 8],
    /// A hidden layer's integer phase maps ([`super::phase::RowPhase`]), per row; zero past
    /// the layer's rows (phase 0, sine 0) and in the output layer.
    phase_mul: [[i32; 8]; BLOCKS],
    phase_frac: [[i32; 8]; BLOCKS],
    phase_add: [[u32; 8]; BLOCKS],
    /// Output rows (the backward pass groups them as the blocked path does).
    rows: usize,
}

/// One network: layer 0's point columns and bias, then its dense layers.
#[derive(Clone)]
struct Net {
    /// `point[k]`: layer 0's weights of point coordinate `k`, per row.
    point: [Row; POINT_DIM],
    /// Layer 0's weights by row, `[wx, wy, wz, 0]` (its backward pass).
    point_rows: [[f32; 4]; WIDTH],
    /// Layer 0's bias (the Deform-Net's includes the latent code's columns).
    bias0: Row,
    /// Layer 0's rows (its backward pass sums them in order).
    rows0: usize,
    /// A point whose coordinates are all within this (in magnitude) has every layer-0
    /// pre-activation within the sine's range, by `|h_r| <= sum_k |w_rk| |x_k| + |b_r|` with a
    /// factor 2 for rounding: its range check is skipped (negative, so no point is within it,
    /// where the bias is too large or a weight NaN).
    in_range: f32,
    dense: [Dense; DENSE_LAYERS],
    /// Dense layers in use (the last is the output layer, at most 8 rows).
    count: usize,
}

/// The point-major tables of a narrow model (the Deform-Net first).
#[derive(Clone)]
pub struct Narrow {
    nets: [Net; 2],
}

impl core::fmt::Debug for Narrow {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Narrow").field("dense", &[self.nets[0].count, self.nets[1].count]).finish()
    }
}

impl Narrow {
    /// The tables of `model` with the Deform-Net's layer-0 bias `deform_bias0`, if it is
    /// narrow: sine activations, every layer at most [`WIDTH`] wide, an output layer of at
    /// most 8 rows, 2 to [`DENSE_LAYERS`] + 1 layers per network, and every hidden row's scale
    /// and bias within the integer phases' reach ([`row_phase`]).
    pub fn new(model: &Model<'_>, deform_bias0: &[f32; MAX_WIDTH]) -> Option<Self> {
        let deform = Net::new(model.deform(), Some(deform_bias0))?;
        let template = Net::new(model.template(), None)?;
        Some(Narrow { nets: [deform, template] })
    }

    /// Replaces the Deform-Net's layer-0 bias (a new latent code).
    pub fn set_deform_bias(&mut self, bias: &[f32; MAX_WIDTH]) {
        let [deform, _] = &mut self.nets;
        for (i, b) in bias.iter().enumerate().take(deform.rows0) {
            if let Some(dst) = at(&mut deform.bias0, i) {
                *dst = *b;
            }
        }
        deform.set_in_range();
    }
}

impl Net {
    /// Whether every coordinate of `p` is within [`Net::in_range`] (NaN is not), so that no
    /// layer-0 pre-activation can leave the sine's range.
    #[inline(always)]
    fn within_reach(&self, p: &[f32; POINT_DIM]) -> bool {
        let [x, y, z] = *p;
        let r = self.in_range;
        (x.abs() <= r) & (y.abs() <= r) & (z.abs() <= r)
    }

    /// Sets [`Net::in_range`] from layer 0's weights and bias.
    fn set_in_range(&mut self) {
        let (mut weights, mut bias) = (0.0f32, 0.0f32);
        let bias0: [f32; WIDTH] = bytemuck::cast(self.bias0);
        let [wx, wy, wz]: [[f32; WIDTH]; POINT_DIM] = self.point.map(bytemuck::cast);
        let rows = wx.iter().zip(&wy).zip(&wz).zip(&bias0).take(self.rows0);
        // The largest, NaN winning (`f32::max` would drop it).
        let max = |a: f32, b: f32| if b > a || b.is_nan() { b } else { a };
        for (((x, y), z), b) in rows {
            weights = max(weights, x.abs() + y.abs() + z.abs());
            bias = max(bias, b.abs());
        }
        let reach = (0.5 * MAX_SINE_ARG - bias) / weights;
        // NaN (a NaN weight or bias) and negative reaches skip nothing.
        self.in_range = if reach >= 0.0 { reach } else { -1.0 };
    }

    fn new(net: &NetView<'_>, bias0: Option<&[f32; MAX_WIDTH]>) -> Option<Self> {
        let layers = net.layers();
        let (first, dense) = layers.split_first()?;
        if net.activation != Activation::Sine
            || dense.is_empty()
            || dense.len() > DENSE_LAYERS
            || first.out_dim > WIDTH
        {
            return None;
        }
        let mut out = Net {
            point: [[[0.0; 8]; BLOCKS]; POINT_DIM],
            in_range: -1.0,
            point_rows: [[0.0; 4]; WIDTH],
            bias0: [[0.0; 8]; BLOCKS],
            rows0: first.out_dim,
            dense: core::array::from_fn(|_| Dense::zero()),
            count: dense.len(),
        };
        for (r, w) in first.point_rows().enumerate().take(WIDTH) {
            for (col, wk) in out.point.iter_mut().zip(w) {
                if let Some(dst) = at(col, r) {
                    *dst = wk;
                }
            }
            if let Some(dst) = out.point_rows.get_mut(r) {
                let [x, y, z] = w;
                *dst = [x, y, z, 0.0];
            }
        }
        let biases: &mut dyn Iterator<Item = f32> = match bias0 {
            Some(b) => &mut b.iter().copied().take(first.out_dim),
            None => &mut first.biases(),
        };
        for (r, b) in biases.enumerate().take(WIDTH) {
            if let Some(dst) = at(&mut out.bias0, r) {
                *dst = b;
            }
        }
        for (i, (dst, layer)) in out.dense.iter_mut().zip(dense).enumerate() {
            let last = i + 1 == dense.len();
            if layer.in_dim > WIDTH || layer.out_dim > if last { 8 } else { WIDTH } {
                return None;
            }
            dst.rows = layer.out_dim;
            for (r, row) in layer.rows().enumerate().take(layer.out_dim) {
                let row = row.get(..layer.in_dim).unwrap_or(&[]);
                for (j, &q) in row.iter().enumerate() {
                    if let Some(v) = dst.rows_f32.get_mut(r).and_then(|w| at(w, j)) {
                        *v = f32::from(q as i8);
                    }
                }
                for (k, pair) in row.chunks(2).enumerate() {
                    let word = match *pair {
                        [a, b] => pair_word(a, b),
                        [a] => pair_word(a, 0),
                        _ => 0,
                    };
                    let slot = dst.words.get_mut(k).and_then(|b| b.get_mut(r / 8));
                    if let Some(w) = slot.and_then(|b| b.get_mut(r % 8)) {
                        *w = word;
                    }
                    if let Some(w) = dst.out_words.get_mut(r).and_then(|row| row.get_mut(k)) {
                        *w = word;
                    }
                }
            }
            for (r, (sc, b)) in layer.row_scales().zip(layer.biases()).enumerate().take(WIDTH) {
                if let (Some(ds), Some(db)) = (at(&mut dst.scales, r), at(&mut dst.biases, r)) {
                    (*ds, *db) = (sc, b);
                }
                if !last {
                    let phase = row_phase(sc, b)?;
                    let (i, j) = (r / 8, r % 8);
                    let slot = |t: &mut [[i32; 8]; BLOCKS], v| {
                        if let Some(d) = t.get_mut(i).and_then(|b| b.get_mut(j)) {
                            *d = v;
                        }
                    };
                    slot(&mut dst.phase_mul, phase.mul);
                    slot(&mut dst.phase_frac, phase.frac);
                    if let Some(d) = dst.phase_add.get_mut(i).and_then(|b| b.get_mut(j)) {
                        *d = phase.offset;
                    }
                }
            }
        }
        out.set_in_range();
        Some(out)
    }
}

impl Dense {
    fn zero() -> Self {
        Dense {
            words: [[[0; 8]; BLOCKS]; PAIRS],
            rows_f32: [[[0.0; 8]; BLOCKS]; WIDTH],
            scales: [[0.0; 8]; BLOCKS],
            biases: [[0.0; 8]; BLOCKS],
            out_words: [[0; PAIRS]; 8],
            phase_mul: [[0; 8]; BLOCKS],
            phase_frac: [[0; 8]; BLOCKS],
            phase_add: [[0; 8]; BLOCKS],
            rows: 0,
        }
    }
}

/// One point's channels (four vectors of eight).
type Channels = [__m256; BLOCKS];

/// `c` in every lane (a plain function, so that `map` takes it).
#[inline(always)]
fn splat(c: f32) -> __m256 {
    bytemuck::cast([c; 8])
}

#[inline(always)]
fn load(v: &[f32; 8]) -> __m256 {
    bytemuck::cast(*v)
}

#[inline(always)]
fn load_blocks(v: &Row) -> Channels {
    v.each_ref().map(load)
}

#[inline(always)]
fn store(v: Channels) -> Row {
    v.map(bytemuck::cast::<__m256, [f32; 8]>)
}

/// 0 where `|x| <= MAX_SINE_ARG`, NaN elsewhere (and for NaN).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn out_of_range(x: __m256) -> __m256 {
    let abs = _mm256_and_ps(x, abs_mask());
    let ok = _mm256_cmp_ps::<_CMP_LE_OQ>(abs, _mm256_set1_ps(MAX_SINE_ARG));
    _mm256_andnot_ps(ok, _mm256_set1_ps(f32::NAN))
}

/// The mask of an f32's magnitude bits.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn abs_mask() -> __m256 {
    bytemuck::cast([0x7fff_ffff_u32; 8])
}

#[target_feature(enable = "avx2,fma")]
#[inline]
fn mul(a: __m256, b: __m256) -> __m256 {
    _mm256_mul_ps(a, b)
}

#[target_feature(enable = "avx2,fma")]
#[inline]
fn add(a: __m256, b: __m256) -> __m256 {
    _mm256_add_ps(a, b)
}

/// Layer 0 of `net` at a point: `((wx x + wy y) + wz z) + b` per row.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn point_layer(net: &Net, p: &[f32; POINT_DIM]) -> Channels {
    let [x, y, z] = p.map(splat);
    let [wx, wy, wz] = net.point.each_ref().map(load_blocks);
    let b = load_blocks(&net.bias0);
    let mut h = [_mm256_setzero_ps(); BLOCKS];
    for ((((hv, wx), wy), wz), b) in h.iter_mut().zip(wx).zip(wy).zip(wz).zip(b) {
        *hv = add(add(add(mul(wx, x), mul(wy, y)), mul(wz, z)), b);
    }
    h
}

/// The sum of the lanes of `v`, in some order (only whether it is NaN matters here).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sum_lanes(v: __m256) -> f32 {
    let s = add(v, _mm256_permute2f128_ps::<1>(v, v));
    let s = add(s, _mm256_permute_ps::<0b01_00_11_10>(s));
    let s = add(s, _mm256_permute_ps::<0b10_11_00_01>(s));
    _mm256_cvtss_f32(s)
}

/// A point's poison from its layer-0 pre-activations: NaN if any is out of the sine's range
/// or NaN (the blocked path's NaN lane, which the next layer's probe spreads to the point),
/// else 0.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn poison(h: &Channels) -> f32 {
    let mut bad = _mm256_setzero_ps();
    for v in h {
        bad = add(bad, out_of_range(*v));
    }
    if sum_lanes(bad).is_nan() { f32::NAN } else { 0.0 }
}

/// [`poison`] of a point's layer 0, but 0 at once for coordinates within the net's
/// [`Net::in_range`] (NaN is not within it).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn point_poison(net: &Net, p: &[f32; POINT_DIM], h: &Channels) -> f32 {
    if net.within_reach(p) { 0.0 } else { poison(h) }
}

/// 32 channels' i32 values as two vectors of 16 saturated i16, in channel order (`packs`
/// interleaves 128-bit halves; the permutation restores the order).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn pack(q: [__m256i; BLOCKS]) -> [__m256i; 2] {
    let [q0, q1, q2, q3] = q;
    let lo = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(q0, q1));
    let hi = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(q2, q3));
    [lo, hi]
}

/// Layer 0's pre-activations (radians) as Q16 phases: [`super::phase::phase_of_radians`].
#[target_feature(enable = "avx2,fma")]
#[inline]
fn point_phases(h: &Channels) -> [__m256i; 2] {
    let (inv_tau, magic, unit) = (splat(INV_TAU), splat(ROUND_MAGIC), splat(65_536.0));
    let magic_bits = _mm256_set1_epi32(ROUND_MAGIC.to_bits() as i32);
    // Loops, not `map`: a closure is compiled without the target features, so `map` would
    // call it out of line.
    let mut q = [_mm256_setzero_si256(); BLOCKS];
    for (qv, v) in q.iter_mut().zip(h) {
        let u = mul(*v, inv_tau);
        let f = _mm256_sub_ps(u, _mm256_sub_ps(add(u, magic), magic));
        *qv = _mm256_sub_epi32(_mm256_castps_si256(add(mul(f, unit), magic)), magic_bits);
    }
    pack(q)
}

/// A hidden dense layer's Q16 phases from its integer sums: `(sum * mul + ((sum >> 13) *
/// frac) >> 1 + offset) >> 16` per row ([`super::phase::phase_of_sum`]).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn layer_phases(layer: &Dense, sums: &[__m256i; BLOCKS]) -> [__m256i; 2] {
    let mut q = [_mm256_setzero_si256(); BLOCKS];
    let maps = layer.phase_mul.iter().zip(&layer.phase_frac).zip(&layer.phase_add);
    for ((qv, s), ((m, f), a)) in q.iter_mut().zip(sums).zip(maps) {
        let (m, f, a): (__m256i, __m256i, __m256i) =
            (bytemuck::cast(*m), bytemuck::cast(*f), bytemuck::cast(*a));
        let fine = _mm256_srai_epi32::<1>(_mm256_mullo_epi32(_mm256_srai_epi32::<13>(*s), f));
        let q32 = _mm256_add_epi32(_mm256_mullo_epi32(*s, m), fine);
        *qv = _mm256_srai_epi32::<16>(_mm256_add_epi32(q32, a));
    }
    pack(q)
}

/// [`super::phase::sin_q15`] on 16 lanes (the same operations: the same bits).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sin16(phase: __m256i) -> __m256i {
    let [c7, c5, c3, c1] = SIN_POLY;
    let (c7, c5, c3, c1) = (
        _mm256_set1_epi16(c7),
        _mm256_set1_epi16(c5),
        _mm256_set1_epi16(c3),
        _mm256_set1_epi16(c1),
    );
    let (quarter, neg_quarter) = (_mm256_set1_epi16(QUARTER), _mm256_set1_epi16(-QUARTER));
    let f =
        _mm256_add_epi16(_mm256_max_epi16(phase, quarter), _mm256_min_epi16(phase, neg_quarter));
    let y = _mm256_sub_epi16(phase, _mm256_add_epi16(f, f));
    let t = _mm256_max_epi16(_mm256_adds_epi16(y, y), _mm256_set1_epi16(-i16::MAX));
    let t2 = _mm256_mulhrs_epi16(t, t);
    let p = _mm256_add_epi16(_mm256_mulhrs_epi16(c7, t2), c5);
    let p = _mm256_add_epi16(_mm256_mulhrs_epi16(p, t2), c3);
    let p = _mm256_add_epi16(_mm256_mulhrs_epi16(p, t2), c1);
    _mm256_adds_epi16(t, _mm256_mulhrs_epi16(t, p))
}

/// A point's 32 channels of Q16 phases to their Q15 sines, as the next layer's pair words.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sines(phase: &[__m256i; 2]) -> [u32; PAIRS] {
    let [lo, hi] = phase;
    bytemuck::cast([sin16(*lo), sin16(*hi)])
}

/// A point's Q15 cosines (the sines' derivatives) as f32 channels plus its `poison`: the
/// blocked path's tape values.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn cosines(phase: &[__m256i; 2], poison: f32) -> Channels {
    let quarter = _mm256_set1_epi16(QUARTER);
    let (unit, poison) = (splat(INV_Q15), splat(poison));
    let [lo, hi] = phase;
    let (lo, hi) = (sin16(_mm256_add_epi16(*lo, quarter)), sin16(_mm256_add_epi16(*hi, quarter)));
    let halves = [
        _mm256_castsi256_si128(lo),
        _mm256_extracti128_si256::<1>(lo),
        _mm256_castsi256_si128(hi),
        _mm256_extracti128_si256::<1>(hi),
    ];
    let mut out = [_mm256_setzero_ps(); BLOCKS];
    for (o, h) in out.iter_mut().zip(halves) {
        *o = add(mul(_mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(h)), unit), poison);
    }
    out
}

/// `sum * (s_point * s_row) + b` for the first `N` vectors of rows (the rest zero).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn finish<const N: usize>(layer: &Dense, acc: &[__m256i; N], point_scale: f32) -> Channels {
    let ps = splat(point_scale);
    let mut out = [_mm256_setzero_ps(); BLOCKS];
    let rows = out.iter_mut().zip(acc).zip(&layer.scales).zip(&layer.biases);
    for (((o, a), sc), b) in rows {
        *o = add(mul(_mm256_cvtepi32_ps(*a), mul(ps, load(sc))), load(b));
    }
    out
}

/// A hidden dense layer's integer sums at `N` points (their Q15 pair words `a`): `vpmaddwd`,
/// then `vpaddd` into the sums.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sums_avx2<const N: usize>(layer: &Dense, a: &[[u32; PAIRS]; N]) -> [[__m256i; BLOCKS]; N] {
    let mut acc = [[_mm256_setzero_si256(); BLOCKS]; N];
    for (k, words) in layer.words.iter().enumerate() {
        for (acc, x) in acc.iter_mut().zip(a) {
            let Some(&x) = x.get(k) else { continue };
            let b = _mm256_set1_epi32(x as i32);
            for (av, w) in acc.iter_mut().zip(words) {
                *av = _mm256_add_epi32(*av, _mm256_madd_epi16(b, bytemuck::cast(*w)));
            }
        }
    }
    acc
}

/// Per point, the derivatives of a network's hidden layers (layer 0 first).
type Tape = [Channels; HIDDEN];

/// The sum of the eight i32 lanes of `v`.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sum_lanes_i32(v: __m256i) -> i32 {
    let h = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
    let h = _mm_add_epi32(h, _mm_shuffle_epi32::<0b01_00_11_10>(h));
    let h = _mm_add_epi32(h, _mm_shuffle_epi32::<0b10_11_00_01>(h));
    _mm_cvtsi128_si32(h)
}

/// An output layer's integer sums at one point (its Q15 pair words `a`), its (at most 8) rows
/// in the lanes: each a dot product of the point's two vectors of channels with the row's,
/// summed across the lanes (the same integers as the column-wise sums: i32 sums wrap, so
/// their order does not matter). 1 or 3 rows cost about a fifth of a column-wise pass over 8.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn output_sums_avx2(layer: &Dense, a: &[u32; PAIRS]) -> __m256i {
    let [a0, a1]: [__m256i; 2] = bytemuck::cast(*a);
    let mut sums = [0i32; 8];
    for (s, w) in sums.iter_mut().zip(&layer.out_words).take(layer.rows) {
        let [w0, w1]: [__m256i; 2] = bytemuck::cast(*w);
        let products = _mm256_add_epi32(_mm256_madd_epi16(a0, w0), _mm256_madd_epi16(a1, w1));
        *s = sum_lanes_i32(products);
    }
    bytemuck::cast(sums)
}

/// y = x + D(z, x) for a point, from the Deform-Net's outputs.
#[inline(always)]
fn displaced(x: &[f32; POINT_DIM], d: &[f32; 8]) -> [f32; POINT_DIM] {
    let mut y = *x;
    for (yv, dv) in y.iter_mut().zip(d.iter().take(DEFORM_OUT)) {
        *yv += dv;
    }
    y
}

#[inline(always)]
fn coords(p: &Vec3) -> [f32; POINT_DIM] {
    [p.x, p.y, p.z]
}

#[target_feature(enable = "avx2,fma")]
#[inline]
fn mul_blocks(a: Channels, b: &Channels) -> Channels {
    let mut out = a;
    for (o, v) in out.iter_mut().zip(b) {
        *o = mul(*o, *v);
    }
    out
}

/// `g * d` channel by channel: the backward pass through a sine layer (`d` its derivatives),
/// or a dense layer's row scales applied (`d` the scales).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn mul_row(g: &Row, d: &Channels) -> Row {
    store(mul_blocks(load_blocks(g), d))
}

/// The gradient at the output layer of `layers` (the dense layers in use): `grad_out` on its
/// first three rows (those it has), zero elsewhere.
#[inline(always)]
fn output_gradient(layers: &[Dense], grad_out: [f32; 3]) -> Row {
    let mut g: Row = [[0.0; 8]; BLOCKS];
    let outputs = layers.last().map_or(0, |l| l.rows).min(3);
    for (i, o) in grad_out.into_iter().enumerate().take(outputs) {
        if let Some(v) = at(&mut g, i) {
            *v = o;
        }
    }
    g
}

/// Layer 0's point columns' share of the backward pass at `N` points: the gradients `g` at
/// its (post-sine) rows to the points', summed over the rows in order.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn point_backward<const N: usize>(net: &Net, g: &[Row; N]) -> [[f32; POINT_DIM]; N] {
    // Per point the three coordinates in the lanes of one vector, the rows in order (each
    // lane's sum is the blocked path's, from zero).
    let g: [[f32; WIDTH]; N] = g.map(bytemuck::cast);
    let mut acc = [_mm_setzero_ps(); N];
    let mut step = |r: usize, w: &[f32; 4]| {
        for (a, gp) in acc.iter_mut().zip(&g) {
            let Some(&gv) = gp.get(r) else { continue };
            *a = row_product(*a, gv, w);
        }
    };
    if net.rows0 == WIDTH {
        // Every row: a fixed count, so the loop unrolls without a test per row (the counted
        // loop's tests were half its instructions).
        for (r, w) in net.point_rows.iter().enumerate() {
            step(r, w);
        }
    } else {
        for (r, w) in net.point_rows.iter().enumerate().take(net.rows0) {
            step(r, w);
        }
    }
    let mut out = [[0.0f32; POINT_DIM]; N];
    for (o, a) in out.iter_mut().zip(acc) {
        let [x, y, z, _]: [f32; 4] = bytemuck::cast(a);
        *o = [x, y, z];
    }
    out
}

/// `acc + w g`: one row of layer 0's backward pass.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn row_product(acc: __m128, g: f32, w: &[f32; 4]) -> __m128 {
    _mm_add_ps(acc, _mm_mul_ps(bytemuck::cast(*w), _mm_set1_ps(g)))
}

/// A build of the point-major kernels that this CPU runs: made only by [`Kernels::detect`]
/// (and [`Kernels::available`]), after [`isa::level`] has checked the features at run time,
/// so that calling its `#[target_feature]` code is sound.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Kernels(Build);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Build {
    /// AVX2 and FMA: the multiply-adds by `vpmaddwd` and `vpaddd`.
    Avx2,
    /// AVX-512 F, BW, VL and VNNI as well ([`Level::Avx512`]): everything on 512 bits
    /// ([`zmm`]), the multiply-adds by `vpdpwssd`.
    Vnni,
}

impl Kernels {
    /// The best build this process runs ([`isa::level`]), if any.
    pub(crate) fn detect() -> Option<Self> {
        match isa::level() {
            Level::Avx512 => Some(Kernels(Build::Vnni)),
            Level::Avx2 => Some(Kernels(Build::Avx2)),
            Level::Portable => None,
        }
    }

    /// Every build this process runs (the tests compare them).
    #[cfg(test)]
    fn available() -> std::vec::Vec<Self> {
        let level = isa::level();
        let builds = [(Level::Avx2, Build::Avx2), (Level::Avx512, Build::Vnni)];
        builds.into_iter().filter(|(l, _)| *l <= level).map(|(_, b)| Kernels(b)).collect()
    }

    /// The signed distances of `points` into `out` (up to the shorter), a few points at a
    /// time.
    pub(crate) fn distances(self, narrow: &Narrow, points: &[Vec3], out: &mut [f32]) {
        #[allow(unsafe_code)]
        match self.0 {
            // SAFETY: a `Kernels` is made only where `isa::level` found AVX2 and FMA.
            Build::Avx2 => unsafe { avx2::distances(narrow, points, out) },
            // SAFETY: made only where `isa::level` found AVX-512 F, BW, VL and VNNI too.
            Build::Vnni => unsafe { vnni::distances(narrow, points, out) },
        }
    }

    /// Signed distances and gradients (d sdf / dx) of `points` (up to the shortest of the
    /// three), a few at a time.
    pub(crate) fn distances_gradients(
        self,
        narrow: &Narrow,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        #[allow(unsafe_code)]
        match self.0 {
            // SAFETY: as in `Kernels::distances`.
            Build::Avx2 => unsafe {
                avx2::distances_gradients(narrow, points, distances, gradients)
            },
            // SAFETY: as in `Kernels::distances`.
            Build::Vnni => unsafe {
                vnni::distances_gradients(narrow, points, distances, gradients)
            },
        }
    }
}

/// The 256-bit lanes: a point's channels in four vectors ([`Channels`]), its phases and sines
/// in two. The arithmetic a build's kernels call but the dense layers' sums.
mod ymm {
    pub(super) use super::{
        Channels, Tape, add, cosines, layer_phases, load_blocks as load, mul, mul_row, point_layer,
        point_phases, point_poison, sines, splat, store,
    };

    /// A point's phases (two vectors of 16 i16).
    pub(super) type Phases = [super::__m256i; 2];

    /// Points per run of the distance kernel: two (each of four vectors of sums per point
    /// takes one of AVX2's 16 registers).
    pub(super) const DISTANCE_POINTS: usize = 2;

    /// Points per run of the gradient kernel: two.
    pub(super) const GRADIENT_POINTS: usize = 2;
}

/// The kernels, once per build: `$features` their target features, `$lanes` the module of
/// their arithmetic ([`ymm`] or [`zmm`]: the vector types it names go with it), `$sums` and
/// `$output_sums` the build's dense-layer sums (everything they call is code of fewer
/// features, which inlines into the build).
macro_rules! build {
    (
        $(#[$doc:meta])* $name:ident, $features:literal, $lanes:ident,
        $sums:path, $output_sums:path
    ) => {
        $(#[$doc])*
        mod $name {
            use super::{Dense, Narrow, Net, Row, BLOCKS, PAIRS, POINT_DIM, WIDTH, Vec3};
            use super::{coords, displaced, finish, output_gradient, point_backward, INV_Q15};
            use super::$lanes::{
                add, cosines, layer_phases, load, mul, mul_row, point_layer, point_phases,
                point_poison, sines, splat, store, Channels, Phases, Tape, DISTANCE_POINTS,
                GRADIENT_POINTS,
            };
            use bytemuck::Zeroable;

            /// Runs `net` at `N` points together (every weight vector loaded serves all, and
            /// their chains of dependent steps interleave); returns each point's first eight
            /// outputs. With `tape`, the hidden layers' sine derivatives are recorded (hidden
            /// layer `i`'s in `tape[point][i]`).
            #[target_feature(enable = $features)]
            #[inline]
            fn run<const N: usize>(
                net: &Net,
                x: &[[f32; POINT_DIM]; N],
                mut tape: Option<&mut [Tape; N]>,
            ) -> [[f32; 8]; N] {
                let mut h = [Channels::zeroed(); N];
                let mut poisons = [0.0f32; N];
                let mut phases = [Phases::zeroed(); N];
                let first = h.iter_mut().zip(&mut poisons).zip(&mut phases).zip(x);
                for (((h, poison), phase), x) in first {
                    *h = point_layer(net, x);
                    *poison = point_poison(net, x, h);
                    *phase = point_phases(h);
                }
                let layers = net.dense.get(..net.count).unwrap_or(&[]);
                let Some((last, inner)) = layers.split_last() else {
                    return [[f32::NAN; 8]; N];
                };
                let mut words = [[0u32; PAIRS]; N];
                for hidden in 0..=inner.len() {
                    for (w, phase) in words.iter_mut().zip(&phases) {
                        *w = sines(phase);
                    }
                    if let Some(tapes) = tape.as_deref_mut() {
                        for ((t, phase), poison) in tapes.iter_mut().zip(&phases).zip(&poisons) {
                            let Some(d) = t.get_mut(hidden) else { return [[f32::NAN; 8]; N] };
                            *d = cosines(phase, *poison);
                        }
                    }
                    if let Some(layer) = inner.get(hidden) {
                        let sums = $sums(layer, &words);
                        for (phase, s) in phases.iter_mut().zip(&sums) {
                            *phase = layer_phases(layer, s);
                        }
                    }
                }
                let mut out = [[0.0f32; 8]; N];
                for ((o, w), poison) in out.iter_mut().zip(&words).zip(&poisons) {
                    let [o0, ..] = finish(last, &[$output_sums(last, w)], INV_Q15 + *poison);
                    *o = bytemuck::cast(o0);
                }
                out
            }

            /// The backward passes of `net` at `N` points: from the gradients with respect to
            /// their first three outputs to those with respect to their point inputs, through
            /// the sine derivatives on their tapes (for each point the blocked path's
            /// `backward_net`: the same products, summed in the same order). The points go
            /// together, so that every weight loaded serves all and their chains of sums
            /// interleave.
            #[target_feature(enable = $features)]
            #[inline]
            fn backward<const N: usize>(
                net: &Net,
                tapes: &[Tape; N],
                grad_out: [[f32; 3]; N],
            ) -> [[f32; POINT_DIM]; N] {
                let layers = net.dense.get(..net.count).unwrap_or(&[]);
                let mut g = [[[0.0f32; 8]; BLOCKS]; N];
                for (gp, o) in g.iter_mut().zip(grad_out) {
                    *gp = output_gradient(layers, o);
                }
                // Dense layer i (the network's layer i + 1) outputs hidden layer i + 1, but for
                // the last.
                for (i, layer) in layers.iter().enumerate().rev() {
                    if i + 1 < layers.len() {
                        for (gp, tape) in g.iter_mut().zip(tapes) {
                            if let Some(d) = tape.get(i + 1) {
                                *gp = mul_row(gp, d);
                            }
                        }
                    }
                    g = dense_backward(layer, &g);
                }
                // Through layer 0's sine, then its point columns.
                for (gp, tape) in g.iter_mut().zip(tapes) {
                    if let Some(d) = tape.first() {
                        *gp = mul_row(gp, d);
                    }
                }
                point_backward(net, &g)
            }

            /// `grad_in[j] = sum_r s_r q_rj g_r` over the layer's rows at `N` points (their
            /// gradients `g`): four rows at a time (`gi + (((w0 u0 + w1 u1) + w2 u2) + w3 u3)`,
            /// `u = g s`), then the rest one by one, from zero: for each point the blocked
            /// path's `dense_i8_backward`.
            #[target_feature(enable = $features)]
            #[inline]
            fn dense_backward<const N: usize>(layer: &Dense, g: &[Row; N]) -> [Row; N] {
                let scales = load(&layer.scales);
                let mut u = [[0.0f32; WIDTH]; N];
                for (u, g) in u.iter_mut().zip(g) {
                    *u = bytemuck::cast(mul_row(g, &scales));
                }
                let mut gi = [Channels::zeroed(); N];
                let rows = layer.rows.min(WIDTH);
                let groups = rows / 4;
                for (q, w4) in layer.rows_f32.chunks_exact(4).enumerate().take(groups) {
                    let Ok([w0, w1, w2, w3]) = <&[Row; 4]>::try_from(w4) else { continue };
                    let [w0, w1, w2, w3] = [load(w0), load(w1), load(w2), load(w3)];
                    for (gp, u) in gi.iter_mut().zip(&u) {
                        let Some(Ok([u0, u1, u2, u3])) =
                            u.get(4 * q..4 * q + 4).map(<[f32; 4]>::try_from)
                        else {
                            continue;
                        };
                        let [u0, u1, u2, u3] = [splat(u0), splat(u1), splat(u2), splat(u3)];
                        let quad = gp.iter_mut().zip(w0).zip(w1).zip(w2).zip(w3);
                        for ((((gv, a), b), c), d) in quad {
                            let sum = add(add(add(mul(a, u0), mul(b, u1)), mul(c, u2)), mul(d, u3));
                            *gv = add(*gv, sum);
                        }
                    }
                }
                // By index: `take(rows).skip(..)` left `Skip::next` out of line (1% of a
                // refinement).
                for r in 4 * groups..rows {
                    let Some(w) = layer.rows_f32.get(r) else { continue };
                    let w = load(w);
                    for (gp, u) in gi.iter_mut().zip(&u) {
                        let Some(&ur) = u.get(r) else { continue };
                        let uv = splat(ur);
                        for (gv, wv) in gp.iter_mut().zip(w) {
                            *gv = add(*gv, mul(wv, uv));
                        }
                    }
                }
                let mut out = [[[0.0f32; 8]; BLOCKS]; N];
                for (o, gp) in out.iter_mut().zip(gi) {
                    *o = store(gp);
                }
                out
            }

            /// Both networks at `N` points: the Deform-Net at `x`, the Template-Net at the
            /// displaced points; returns the Template-Net's outputs. With `tapes` (the
            /// Deform-Net's, then the Template-Net's), their sine derivatives are recorded.
            #[target_feature(enable = $features)]
            #[inline]
            fn sdf_run<const N: usize>(
                narrow: &Narrow,
                x: &[[f32; POINT_DIM]; N],
                tapes: Option<&mut [[Tape; N]; 2]>,
            ) -> [[f32; 8]; N] {
                let [deform, template] = &narrow.nets;
                let (deform_tape, template_tape) = match tapes {
                    Some([d, t]) => (Some(d), Some(t)),
                    None => (None, None),
                };
                let d = run(deform, x, deform_tape);
                let mut y = *x;
                for ((yv, xv), dv) in y.iter_mut().zip(x).zip(&d) {
                    *yv = displaced(xv, dv);
                }
                run(template, &y, template_tape)
            }

            /// The coordinates of the points of `chunk` (at most `N`), the last repeated into
            /// the lanes a short chunk leaves; `None` for an empty chunk.
            #[inline(always)]
            fn chunk_coords<const N: usize>(chunk: &[Vec3]) -> Option<[[f32; POINT_DIM]; N]> {
                let mut x = [coords(chunk.last()?); N];
                for (xv, p) in x.iter_mut().zip(chunk) {
                    *xv = coords(p);
                }
                Some(x)
            }

            /// The signed distances of `points` into `out` (up to the shorter),
            /// [`DISTANCE_POINTS`] at a time.
            #[target_feature(enable = $features)]
            pub(super) fn distances(narrow: &Narrow, points: &[Vec3], out: &mut [f32]) {
                let chunks = points.chunks(DISTANCE_POINTS).zip(out.chunks_mut(DISTANCE_POINTS));
                for (pc, oc) in chunks {
                    let Some(x) = chunk_coords::<DISTANCE_POINTS>(pc) else { continue };
                    let t = sdf_run(narrow, &x, None);
                    for ((o, [t, ..]), p) in oc.iter_mut().zip(t).zip(pc) {
                        *o = if p.iter().all(|c| c.is_finite()) { t } else { f32::NAN };
                    }
                }
            }

            /// Signed distances and gradients (d sdf / dx) of `points`,
            /// [`GRADIENT_POINTS`] at a time (a last chunk of one or two points, two).
            #[target_feature(enable = $features)]
            pub(super) fn distances_gradients(
                narrow: &Narrow,
                points: &[Vec3],
                distances: &mut [f32],
                gradients: &mut [Vec3],
            ) {
                let chunks = points
                    .chunks(GRADIENT_POINTS)
                    .zip(distances.chunks_mut(GRADIENT_POINTS))
                    .zip(gradients.chunks_mut(GRADIENT_POINTS));
                for ((pc, dc), gc) in chunks {
                    if pc.len() <= 2 {
                        gradients_at::<2>(narrow, pc, dc, gc);
                    } else {
                        gradients_at::<GRADIENT_POINTS>(narrow, pc, dc, gc);
                    }
                }
            }

            /// Signed distances and gradients of the (at most `N`) points `pc`: the taped
            /// forward pass of both networks, then the backward passes (template, then
            /// deform), all `N` points together.
            #[target_feature(enable = $features)]
            #[inline]
            fn gradients_at<const N: usize>(
                narrow: &Narrow,
                pc: &[Vec3],
                dc: &mut [f32],
                gc: &mut [Vec3],
            ) {
                let [deform, template] = &narrow.nets;
                let Some(x) = chunk_coords::<N>(pc) else { return };
                let mut tapes = [[Tape::zeroed(); N]; 2];
                let t = sdf_run(narrow, &x, Some(&mut tapes));
                let [deform_tape, template_tape] = &tapes;
                let g_y = backward(template, template_tape, [[1.0, 0.0, 0.0]; N]);
                let g_d = backward(deform, deform_tape, g_y);
                let mut grads = [Vec3::zeros(); N];
                for ((g, g_y), g_d) in grads.iter_mut().zip(g_y).zip(g_d) {
                    for ((c, a), b) in g.iter_mut().zip(g_y).zip(g_d) {
                        *c = a + b;
                    }
                }
                let outputs = dc.iter_mut().zip(gc.iter_mut()).zip(pc.iter().zip(t).zip(grads));
                for ((d, g), ((p, [value, ..]), grad)) in outputs {
                    (*d, *g) = if p.iter().all(|c| c.is_finite()) {
                        (value, grad)
                    } else {
                        (f32::NAN, Vec3::repeat(f32::NAN))
                    };
                }
            }
        }
    };
}

build!(
    /// The AVX2 + FMA build.
    avx2,
    "avx2,fma",
    ymm,
    super::sums_avx2,
    super::output_sums_avx2
);
build!(
    /// The AVX-512 VNNI build.
    vnni,
    "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni",
    zmm,
    super::zmm::sums,
    super::zmm::output_sums
);

#[cfg(test)]
mod tests {
    use super::super::synth::{SynthShape, random_latent, random_model};
    use super::super::{Decoder, Model};
    use super::*;
    use crate::sdf::Sdf;
    use std::vec::Vec;

    fn points(seed: u64, n: usize, half: f32) -> Vec<Vec3> {
        let mut rng = super::super::synth::SplitMix64::new(seed);
        (0..n).map(|_| Vec3::new(rng.uniform(half), rng.uniform(half), rng.uniform(half))).collect()
    }

    /// The same number, or NaN for both.
    fn same(a: f32, b: f32) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }

    /// Point-major against blocked (`set_point_major(false)`), distances and gradients, over
    /// batches of every length up to 19 (odd tails, single points) and some awkward points.
    fn check(bytes: &[u8], latents: &[Vec<f32>]) {
        let Some(first) = latents.first() else { return };
        let model = Model::parse(bytes).expect("parse");
        let mut fast = Decoder::new(model, first).expect("setup");
        let mut slow = fast.clone();
        slow.set_point_major(false);
        assert!(fast.point_major(), "the model should take the point-major kernels");
        assert!(!slow.point_major());
        let mut pts = points(5, 17, 0.6);
        pts.extend([
            Vec3::new(f32::NAN, 0.0, 0.0),
            Vec3::new(0.1, f32::INFINITY, 0.0),
            Vec3::new(3.0e4, -2.0e4, 1.0),
            Vec3::zeros(),
            Vec3::new(-0.0, 0.0, -0.0),
        ]);
        pts.extend(points(6, 13, 2.0));
        for z in latents {
            fast.set_latent(z).expect("latent");
            slow.set_latent(z).expect("latent");
            for n in 0..=19usize.min(pts.len()) {
                for start in [0, pts.len() - n] {
                    let p = &pts[start..start + n];
                    let (mut df, mut ds) = (std::vec![9.0f32; n], std::vec![9.0f32; n]);
                    fast.distance_batch(p, &mut df);
                    slow.distance_batch(p, &mut ds);
                    for (i, (a, b)) in df.iter().zip(&ds).enumerate() {
                        assert!(same(*a, *b), "distance {i} of {n} at {:?}: {a} vs {b}", p[i]);
                    }
                    let mut gf = std::vec![Vec3::zeros(); n];
                    let mut gs = std::vec![Vec3::zeros(); n];
                    fast.distance_gradient_batch(p, &mut df, &mut gf);
                    slow.distance_gradient_batch(p, &mut ds, &mut gs);
                    for (i, ((a, b), (ga, gb))) in
                        df.iter().zip(&ds).zip(gf.iter().zip(&gs)).enumerate()
                    {
                        assert!(same(*a, *b), "gradient-pass distance {i} of {n}: {a} vs {b}");
                        for k in 0..3 {
                            assert!(
                                same(ga[k], gb[k]),
                                "gradient {i}[{k}] of {n}: {ga:?} vs {gb:?}"
                            );
                        }
                    }
                    // Every build this CPU runs, not only the one the decoder picks.
                    let (narrow, _) = fast.point_major_tables().expect("tables");
                    let mut dk = std::vec![9.0f32; n];
                    for kernels in Kernels::available() {
                        let mut gk = std::vec![Vec3::zeros(); n];
                        kernels.distances(narrow, p, &mut dk);
                        assert!(dk.iter().zip(&ds).all(|(a, b)| same(*a, *b)), "{kernels:?}");
                        kernels.distances_gradients(narrow, p, &mut dk, &mut gk);
                        let bits = |(a, b): (&Vec3, &Vec3)| (0..3).all(|k| same(a[k], b[k]));
                        assert!(dk.iter().zip(&ds).all(|(a, b)| same(*a, *b)), "{kernels:?}");
                        assert!(gk.iter().zip(&gs).all(bits), "{kernels:?} gradients");
                    }
                }
            }
            for p in &pts {
                assert!(same(fast.distance(p), slow.distance(p)));
                let ((a, ga), (b, gb)) = (fast.distance_gradient(p), slow.distance_gradient(p));
                assert!(same(a, b) && (0..3).all(|k| same(ga[k], gb[k])));
            }
        }
        // A batch writes only its own entries.
        let mut out = [7.0f32; 5];
        let mut grads = [Vec3::repeat(7.0); 5];
        fast.distance_batch(&pts[..3], &mut out);
        assert_eq!(out[3..], [7.0, 7.0]);
        fast.distance_gradient_batch(&pts[..3], &mut out, &mut grads);
        assert_eq!(out[3..], [7.0, 7.0]);
        assert_eq!(grads[3..], [Vec3::repeat(7.0); 2]);
    }

    #[test]
    fn the_narrow_kernels_give_the_blocked_bits() {
        if crate::quant::isa::level() < crate::quant::isa::Level::Avx2
            || !crate::quant::isa::point_major()
        {
            std::eprintln!("no AVX2 + FMA, or TRANSGRASP_LAYOUT=blocked: nothing to compare");
            return;
        }
        if !Kernels::available().contains(&Kernels(Build::Vnni)) {
            std::eprintln!("no AVX-512 VNNI here: its 512-bit build is not compared");
        }
        // The shipped models' shape (32 wide, three hidden layers, latent 32) ...
        let bytes = random_model(11, &SynthShape::siren(32, 32)).expect("emit");
        check(&bytes, &[random_latent(11, 32), random_latent(12, 32)]);
        // ... narrower and odd widths (padding, an odd input pair), two hidden layers ...
        let odd = SynthShape {
            latent_dim: 3,
            template_hidden: std::vec![20, 17],
            deform_hidden: std::vec![9, 31],
            activation: Activation::Sine,
        };
        let bytes = random_model(13, &odd).expect("emit");
        check(&bytes, &[random_latent(13, 3)]);
        // ... and the shipped mug decoder with a latent code of its scale.
        let bytes =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/onboard/mug.tgq"))
                .expect("assets/onboard/mug.tgq");
        let dim = Model::parse(&bytes).expect("parse").latent_dim();
        check(&bytes, &[std::vec![0.0; dim], random_latent(14, dim)]);
    }

    /// Within a net's coordinate reach every layer-0 pre-activation is within the sine's
    /// range (so skipping the check there is exact), and the shipped models' reach covers
    /// the shape space (about a unit cube) and more.
    #[test]
    fn the_coordinate_reach_keeps_every_layer_0_channel_in_range() {
        let shipped =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/onboard/mug.tgq"))
                .expect("assets/onboard/mug.tgq");
        let synthetic = random_model(11, &SynthShape::siren(32, 32)).expect("emit");
        for (name, bytes) in [("mug.tgq", &shipped), ("synthetic", &synthetic)] {
            let model = Model::parse(bytes).expect("parse");
            // The Deform-Net's layer-0 bias as a latent code would set it (any bias: the bound
            // holds for each), here within +-10.
            let mut bias = [0.0f32; MAX_WIDTH];
            for (b, v) in bias.iter_mut().zip(points(21, MAX_WIDTH, 10.0)) {
                *b = v.x;
            }
            let narrow = Narrow::new(&model, &bias).expect("narrow");
            for net in &narrow.nets {
                let r = net.in_range;
                assert!(r > 1.0, "{name}: reach {r}");
                let [wx, wy, wz]: [[f32; WIDTH]; POINT_DIM] = net.point.map(bytemuck::cast);
                let b: [f32; WIDTH] = bytemuck::cast(net.bias0);
                for corner in 0..8 {
                    let s = |bit: usize| if corner >> bit & 1 == 1 { r } else { -r };
                    let (x, y, z) = (s(0), s(1), s(2));
                    for row in 0..net.rows0 {
                        let h = ((wx[row] * x + wy[row] * y) + wz[row] * z) + b[row];
                        assert!(h.abs() <= MAX_SINE_ARG, "{name}: row {row} at {r}: {h}");
                    }
                }
            }
        }
    }

    #[test]
    fn only_narrow_sine_models_get_the_tables() {
        let narrow = |shape: &SynthShape| {
            let bytes = random_model(3, shape).expect("emit");
            let model = Model::parse(&bytes).expect("parse");
            let z = random_latent(3, shape.latent_dim);
            Decoder::new(model, &z).expect("setup").point_major()
        };
        let available = crate::quant::isa::level() >= crate::quant::isa::Level::Avx2
            && crate::quant::isa::point_major();
        assert_eq!(narrow(&SynthShape::siren(32, 8)), available);
        assert!(!narrow(&SynthShape::siren(33, 8)), "33 wide");
        assert!(!narrow(&SynthShape::siren(64, 8)), "64 wide");
        let deep = SynthShape { template_hidden: std::vec![16; 4], ..SynthShape::siren(16, 4) };
        assert!(!narrow(&deep), "five dense layers");
        let relu = SynthShape { activation: Activation::Relu, ..SynthShape::siren(16, 4) };
        assert!(!narrow(&relu), "ReLU");
    }
}
