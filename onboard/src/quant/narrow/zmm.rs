//! The point-major kernels' arithmetic on 512 bits (AVX-512 F, BW, VL and VNNI): a point's 32
//! channels are two vectors of 16 f32, or one of 32 i16 (its phases and sines), where the
//! 256-bit lanes ([`super`]'s helpers) take four and two. Every function is its 256-bit twin's
//! operation for operation on wider lanes, so the bits are the same (the narrow tests compare
//! every build the CPU runs with the blocked kernels); the dense layers' multiply-adds are
//! `vpdpwssd` on 512 bits ([`dpwssd`]), two per point and input pair instead of four, each
//! pair word broadcast by a load ([`broadcast`]), and the kernels take four points a run where
//! AVX2's take two ([`DISTANCE_POINTS`]).
//!
//! On a core with a full 512-bit datapath (Zen 5, Intel's server cores) that halves the
//! instructions of every vector step; a core that splits 512-bit operations in two (Zen 4)
//! still saves the front end's work.

use core::arch::x86_64::{
    __m256i, __m512, __m512i, _CMP_LE_OQ, _mm512_abs_ps, _mm512_add_epi16, _mm512_add_epi32,
    _mm512_add_ps, _mm512_adds_epi16, _mm512_castps_si512, _mm512_castsi512_si256,
    _mm512_cmp_ps_mask, _mm512_cvtepi16_epi32, _mm512_cvtepi32_ps, _mm512_dpwssd_epi32,
    _mm512_extracti64x4_epi64, _mm512_max_epi16, _mm512_min_epi16, _mm512_mul_ps,
    _mm512_mulhrs_epi16, _mm512_mullo_epi32, _mm512_packs_epi32, _mm512_permutexvar_epi64,
    _mm512_reduce_add_epi32, _mm512_set_epi64, _mm512_set1_epi16, _mm512_set1_epi32,
    _mm512_setzero_ps, _mm512_setzero_si512, _mm512_srai_epi32, _mm512_sub_epi16, _mm512_sub_epi32,
    _mm512_sub_ps,
};

use super::{Dense, HIDDEN, MAX_SINE_ARG, Net, PAIRS, POINT_DIM, ROUND_MAGIC, Row};
use super::{INV_Q15, INV_TAU, QUARTER, SIN_POLY};

/// One point's channels (two vectors of sixteen).
pub(super) type Channels = [__m512; 2];

/// Per point, the derivatives of a network's hidden layers (layer 0 first).
pub(super) type Tape = [Channels; HIDDEN];

/// A point's phases (32 i16).
pub(super) type Phases = __m512i;

/// Points per run of the distance kernel: four (16 vectors of sums in two chains, half of
/// AVX-512's registers), so that four points' chains of dependent steps interleave.
pub(super) const DISTANCE_POINTS: usize = 4;

/// Points per run of the gradient kernel (its forward and its backward passes): four.
pub(super) const GRADIENT_POINTS: usize = 4;

/// `c` in every lane.
#[inline(always)]
pub(super) fn splat(c: f32) -> __m512 {
    bytemuck::cast([c; 16])
}

/// A [`Row`] (32 values) as two vectors.
#[inline(always)]
pub(super) fn load(v: &Row) -> Channels {
    bytemuck::cast(*v)
}

#[inline(always)]
pub(super) fn store(v: Channels) -> Row {
    bytemuck::cast(v)
}

#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn mul(a: __m512, b: __m512) -> __m512 {
    _mm512_mul_ps(a, b)
}

#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn add(a: __m512, b: __m512) -> __m512 {
    _mm512_add_ps(a, b)
}

/// `a * b` lane by lane.
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn mul_channels(a: Channels, b: &Channels) -> Channels {
    let mut out = a;
    for (o, v) in out.iter_mut().zip(b) {
        *o = mul(*o, *v);
    }
    out
}

/// Layer 0 of `net` at a point: `((wx x + wy y) + wz z) + b` per row.
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn point_layer(net: &Net, p: &[f32; POINT_DIM]) -> Channels {
    let [x, y, z] = *p;
    let (x, y, z) = (splat(x), splat(y), splat(z));
    let [wx, wy, wz] = &net.point;
    let (wx, wy, wz) = (load(wx), load(wy), load(wz));
    let b = load(&net.bias0);
    let mut h = [_mm512_setzero_ps(); 2];
    for ((((hv, wx), wy), wz), b) in h.iter_mut().zip(wx).zip(wy).zip(wz).zip(b) {
        *hv = add(add(add(mul(wx, x), mul(wy, y)), mul(wz, z)), b);
    }
    h
}

/// [`super::point_poison`]: NaN if a layer-0 pre-activation is out of the sine's range or
/// NaN, else 0, at once 0 within the net's [`Net::in_range`].
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn point_poison(net: &Net, p: &[f32; POINT_DIM], h: &Channels) -> f32 {
    if net.within_reach(p) {
        return 0.0;
    }
    // A lane is in range where `|h| <= MAX_SINE_ARG` (false for NaN).
    let max = splat(MAX_SINE_ARG);
    let mut ok = !0u16;
    for v in h {
        ok &= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(_mm512_abs_ps(*v), max);
    }
    if ok == !0 { 0.0 } else { f32::NAN }
}

/// 32 channels' i32 values as one vector of 32 saturated i16, in channel order (`packs`
/// interleaves 128-bit lanes; the permutation of 64-bit quarters restores the order).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn pack(q: [__m512i; 2]) -> __m512i {
    let [lo, hi] = q;
    _mm512_permutexvar_epi64(_mm512_set_epi64(7, 5, 3, 1, 6, 4, 2, 0), _mm512_packs_epi32(lo, hi))
}

/// Layer 0's pre-activations (radians) as Q16 phases: [`super::super::phase::phase_of_radians`].
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn point_phases(h: &Channels) -> __m512i {
    let (inv_tau, magic, unit) = (splat(INV_TAU), splat(ROUND_MAGIC), splat(65_536.0));
    let magic_bits = _mm512_set1_epi32(ROUND_MAGIC.to_bits() as i32);
    let mut q = [_mm512_setzero_si512(); 2];
    for (qv, v) in q.iter_mut().zip(h) {
        let u = mul(*v, inv_tau);
        let f = _mm512_sub_ps(u, _mm512_sub_ps(add(u, magic), magic));
        *qv = _mm512_sub_epi32(_mm512_castps_si512(add(mul(f, unit), magic)), magic_bits);
    }
    pack(q)
}

/// A hidden dense layer's Q16 phases from its integer sums ([`super::layer_phases`]).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn layer_phases(layer: &Dense, sums: &[__m512i; 2]) -> __m512i {
    let [m, f, a]: [[__m512i; 2]; 3] = [
        bytemuck::cast(layer.phase_mul),
        bytemuck::cast(layer.phase_frac),
        bytemuck::cast(layer.phase_add),
    ];
    let mut q = [_mm512_setzero_si512(); 2];
    for ((qv, s), ((m, f), a)) in q.iter_mut().zip(sums).zip(m.iter().zip(&f).zip(&a)) {
        let fine = _mm512_srai_epi32::<1>(_mm512_mullo_epi32(_mm512_srai_epi32::<13>(*s), *f));
        let q32 = _mm512_add_epi32(_mm512_mullo_epi32(*s, *m), fine);
        *qv = _mm512_srai_epi32::<16>(_mm512_add_epi32(q32, *a));
    }
    pack(q)
}

/// [`super::super::phase::sin_q15`] on 32 lanes ([`super::sin16`]'s operations).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn sin32(phase: __m512i) -> __m512i {
    let [c7, c5, c3, c1] = SIN_POLY;
    let (c7, c5, c3, c1) = (
        _mm512_set1_epi16(c7),
        _mm512_set1_epi16(c5),
        _mm512_set1_epi16(c3),
        _mm512_set1_epi16(c1),
    );
    let (quarter, neg_quarter) = (_mm512_set1_epi16(QUARTER), _mm512_set1_epi16(-QUARTER));
    let f =
        _mm512_add_epi16(_mm512_max_epi16(phase, quarter), _mm512_min_epi16(phase, neg_quarter));
    let y = _mm512_sub_epi16(phase, _mm512_add_epi16(f, f));
    let t = _mm512_max_epi16(_mm512_adds_epi16(y, y), _mm512_set1_epi16(-i16::MAX));
    let t2 = _mm512_mulhrs_epi16(t, t);
    let p = _mm512_add_epi16(_mm512_mulhrs_epi16(c7, t2), c5);
    let p = _mm512_add_epi16(_mm512_mulhrs_epi16(p, t2), c3);
    let p = _mm512_add_epi16(_mm512_mulhrs_epi16(p, t2), c1);
    _mm512_adds_epi16(t, _mm512_mulhrs_epi16(t, p))
}

/// A point's 32 channels of Q16 phases to their Q15 sines, as the next layer's pair words.
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn sines(phase: &__m512i) -> [u32; PAIRS] {
    bytemuck::cast(sin32(*phase))
}

/// A point's Q15 cosines as f32 channels plus its `poison` ([`super::cosines`]).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn cosines(phase: &__m512i, poison: f32) -> Channels {
    let (unit, poison) = (splat(INV_Q15), splat(poison));
    let c = sin32(_mm512_add_epi16(*phase, _mm512_set1_epi16(QUARTER)));
    let halves = [_mm512_castsi512_si256(c), _mm512_extracti64x4_epi64::<1>(c)];
    let mut out = [_mm512_setzero_ps(); 2];
    for (o, h) in out.iter_mut().zip(halves) {
        *o = add(mul(_mm512_cvtepi32_ps(_mm512_cvtepi16_epi32(h)), unit), poison);
    }
    out
}

/// `vpdpwssd acc, a, b` on 512 bits (`_mm512_dpwssd_epi32`'s i32 lanes: `acc + a.lo * b.lo +
/// a.hi * b.hi`, wrapping) as that one instruction. LLVM's default tuning turns the intrinsic
/// into `vpmaddwd` + `vpaddd` wherever that shortens a chain of sums (its `fast-dpwssd`
/// tuning, which no `#[target_feature]` can set, keeps it): in the dense layers' sums it did so
/// for 56 of 60 (twice the instructions, on the bowl's distances a ninth of the run).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn dpwssd(acc: __m512i, a: __m512i, b: __m512i) -> __m512i {
    let mut acc = acc;
    // SAFETY: the instruction needs AVX-512 F and VNNI, which this function's target features
    // enable, so it runs only where they are (a caller of a `#[target_feature]` function
    // vouches for them); it touches only the three registers named, no memory, no flags.
    #[allow(unsafe_code)]
    unsafe {
        core::arch::asm!(
            "vpdpwssd {acc}, {a}, {b}",
            acc = inout(zmm_reg) acc,
            a = in(zmm_reg) a,
            b = in(zmm_reg) b,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

/// A hidden dense layer's integer sums at `N` points (their Q15 pair words `a`): one
/// `vpdpwssd` per 16 rows, the even and the odd input pairs on two chains of sums (the
/// multiply's latency would otherwise sit on each sum's chain), added at the end; i32 sums
/// wrap, so the order changes no bit.
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn sums<const N: usize>(layer: &Dense, a: &[[u32; PAIRS]; N]) -> [[__m512i; 2]; N] {
    // `chains[c][point]`: the sums of the input pairs `k` with `k % 2 == c`.
    let mut chains = [[[_mm512_setzero_si512(); 2]; N]; 2];
    for (i, words) in layer.words.chunks_exact(2).enumerate() {
        for (c, (chain, words)) in chains.iter_mut().zip(words).enumerate() {
            let words: [__m512i; 2] = bytemuck::cast(*words);
            for (acc, x) in chain.iter_mut().zip(a) {
                let Some(x) = x.get(2 * i + c) else { continue };
                let b = broadcast(x);
                for (av, w) in acc.iter_mut().zip(words) {
                    *av = dpwssd(*av, b, w);
                }
            }
        }
    }
    let [even, odd] = &chains;
    let mut out = [[_mm512_setzero_si512(); 2]; N];
    for ((o, e), d) in out.iter_mut().zip(even).zip(odd) {
        *o = [_mm512_add_epi32(e[0], d[0]), _mm512_add_epi32(e[1], d[1])];
    }
    out
}

/// `x` in every 32-bit lane, loaded from memory by `vpbroadcastd` (a load, no shuffle). Left to
/// itself LLVM broadcasts a point's pair words from the register its sines are in by `vpermd`,
/// which takes the shuffle unit once per point and pair, half as often as the multiply-adds:
/// on the Zen 5 the load made the three fixtures' refinements 7.5-8.6% faster (the AVX2 build
/// broadcasts from memory already).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn broadcast(x: &u32) -> __m512i {
    let out: __m512i;
    // SAFETY: reads the four bytes of `x`, a valid reference; needs AVX-512 F, which this
    // function's target features enable; writes only the register named, no flags.
    #[allow(unsafe_code)]
    unsafe {
        core::arch::asm!(
            "vpbroadcastd {out}, dword ptr [{x}]",
            out = out(zmm_reg) out,
            x = in(reg) x,
            options(pure, readonly, nostack, preserves_flags),
        );
    }
    out
}

/// An output layer's integer sums at one point, its (at most 8) rows in the lanes: each the
/// lanes' sum of one `vpdpwssd` of the point's 32 channels with the row's.
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn output_sums(layer: &Dense, a: &[u32; PAIRS]) -> __m256i {
    let a: __m512i = bytemuck::cast(*a);
    let mut sums = [0i32; 8];
    for (s, w) in sums.iter_mut().zip(&layer.out_words).take(layer.rows) {
        let products = _mm512_dpwssd_epi32(_mm512_setzero_si512(), a, bytemuck::cast(*w));
        *s = _mm512_reduce_add_epi32(products);
    }
    bytemuck::cast(sums)
}

/// `g * d` channel by channel ([`super::mul_row`]).
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
pub(super) fn mul_row(g: &Row, d: &Channels) -> Row {
    store(mul_channels(load(g), d))
}
