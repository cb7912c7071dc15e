//! Integer phases and fixed-point sines: the hidden layers of a SIREN without a float.
//!
//! A hidden sine layer computes `a_r = sin(h_r)`, `h_r = s_r sum_j q_rj a_j + b_r`, with
//! int8 weights `q_rj`, per-row scales `s_r` and Q15 activations `a_j = A_j / 2^15`. The
//! sine only needs `h_r` modulo a turn, and in turns the row's affine map is
//!
//! ```text
//! phase_r = sum_j q_rj A_j * (s_r 2^-15 / 2pi) + b_r / 2pi   (turns)
//! ```
//!
//! In Q32 turns (a `u32` is a whole turn) the multiplier `M_r = s_r 2^17 / 2pi` (an integer
//! and a Q14 fraction) and the offset `B_r = round(frac(b_r / 2pi) 2^32)` are integers, and the
//! wrapping arithmetic of `sum * M_r + B_r` *is* the reduction modulo a turn: no range reduction, no range check (a
//! hidden phase cannot leave its range), two integer operations per channel. The phase's high
//! 16 bits (Q16 turns, rounded: `B_r` carries half a unit) feed a quarter-wave fold and an odd
//! degree-7 polynomial in Q15 ([`sin_q15`], `vpmulhrsw` on 16 lanes, `SMMULR`-class on a
//! Cortex-M), whose output is the next layer's Q15 input as it is: no rescale, no
//! quantization step.
//!
//! Errors (tests below, exhaustive over the 65 536 phases): [`sin_q15`] within 1.8 units of
//! the exact sine in Q15 (5.4e-5); with the phase's rounding to Q16 (half a unit, 4.8e-5 of a
//! sine) an activation is within about 1e-4 of the float sine of the same `h_r`, against the
//! int8 weights' error of about 1% of the phase. `M_r` is kept to 2^-14 ([`RowPhase`]): a
//! relative error below 1e-6 of the row's scale for the shipped models' rows (multipliers
//! mostly 40 to 400), a fixed change of the weights far below their quantization's.
//!
//! Layer 0 (f32 weights on the point) keeps its float pre-activation and turns it into a
//! phase with one float reduction ([`phase_of_radians`]); the output layer is linear and
//! rescales its integer sums to f32 as before. Every function here is the scalar reference
//! that the point-major AVX2 kernels (`narrow`) reproduce operation for operation.

use super::kernels::{Lanes, MAX_SINE_ARG, ROUND_MAGIC};

/// A quarter turn in Q16 turns.
pub const QUARTER: i16 = 16_384;

/// The Q15 unit: an activation `A` (an `i16`) stands for `A / 2^15`.
pub const Q15: f32 = 32_768.0;

/// `2^-15`: the scale of a Q15 activation.
pub const INV_Q15: f32 = 1.0 / Q15;

/// `1 / 2pi`: radians to turns.
pub const INV_TAU: f32 = 1.0 / core::f32::consts::TAU;

/// The odd polynomial `sin(pi/2 t) = t + t (C1' + t^2 (C3 + t^2 (C5 + t^2 C7)))` on
/// `t` in [-1, 1], in Q15: `[C7, C5, C3, C1 - 1]`. Lawson's minimax fit (5.9e-7 in exact
/// arithmetic), each coefficient then moved by at most 2 units to minimise the error of the
/// integer evaluation itself (1.77 units at worst, 0.32 mean, over every input).
pub const SIN_POLY: [i16; 4] = [-144, 2_604, -21_163, 18_703];

/// `(a b + 2^14) >> 15`: the rounded high half of a Q15 product (`vpmulhrsw`). Exact but for
/// `a = b = -32 768`, which wraps as the instruction does (the fold never makes it).
#[inline(always)]
pub fn mulhrs(a: i16, b: i16) -> i16 {
    ((i32::from(a) * i32::from(b) + 0x4000) >> 15) as i16
}

/// `sin(2 pi phase / 2^16)` in Q15 for a phase in Q16 turns: the quarter-wave fold, then
/// [`SIN_POLY`] by Horner in Q15. Every add wraps or saturates as the AVX2 kernel's does.
#[inline(always)]
pub fn sin_q15(phase: i16) -> i16 {
    let [c7, c5, c3, c1] = SIN_POLY;
    // y = phase within a quarter turn of 0 (the sine is symmetric about each quarter): the
    // excess beyond +-1/4 turn, reflected. No step overflows: |f| <= 16 383.
    let f = phase.max(QUARTER).wrapping_add(phase.min(-QUARTER));
    let y = phase.wrapping_sub(f.wrapping_add(f));
    // t = y / (1/4 turn) in Q15, kept off -1 (whose square wraps).
    let t = y.saturating_add(y).max(-i16::MAX);
    let t2 = mulhrs(t, t);
    let p = mulhrs(c7, t2).wrapping_add(c5);
    let p = mulhrs(p, t2).wrapping_add(c3);
    let p = mulhrs(p, t2).wrapping_add(c1);
    t.saturating_add(mulhrs(t, p))
}

/// `cos(2 pi phase / 2^16)` in Q15: [`sin_q15`] a quarter turn on.
#[inline(always)]
pub fn cos_q15(phase: i16) -> i16 {
    sin_q15(phase.wrapping_add(QUARTER))
}

/// A hidden row's integer affine map to its phase, for Q15 inputs: Q32 turns =
/// `sum * mul + ((sum >> 13) * frac) >> 1 + offset`, every add wrapping (a wrap is a turn).
/// The multiplier `s_r 2^17 / 2pi` is `mul + frac / 2^14`: its integer part alone would be
/// up to 1% off for the small scales of trained rows (their multipliers are mostly 40 to
/// 400), and the fraction's product cannot overflow (`|sum| < 2^29` for any model the
/// format allows, so `|sum >> 13| <= 2^16` and the product stays below 2^30). Dropping the
/// sum's low 13 bits there costs at most 2^13 units of 2^-32 turn (1.2e-5 rad).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RowPhase {
    /// The multiplier's integer part, `floor(s_r 2^17 / 2pi)`.
    pub mul: i32,
    /// Its fraction in Q14 (0 ..= 16 383).
    pub frac: i32,
    /// `round(frac(b_r / 2pi) 2^32) + 2^15` (the half unit rounds the Q16 phase).
    pub offset: u32,
}

/// The largest multiplier [`row_phase`] accepts: a row scale up to about 51 000 (the shipped
/// models' are below 1).
const MAX_MUL: f64 = 1_073_741_824.0;

/// The integer phase map of a row with scale `scale` and bias `bias` (radians), or `None` if
/// either is not finite or the scale is beyond any trained model's (a row whose phase the
/// integers cannot carry; its outputs are NaN). f64 arithmetic: it runs once per row at setup.
pub fn row_phase(scale: f32, bias: f32) -> Option<RowPhase> {
    let m = f64::from(scale) * (131_072.0 / core::f64::consts::TAU);
    if !m.is_finite() || m.abs() >= MAX_MUL || !bias.is_finite() {
        return None;
    }
    let whole = libm::floor(m);
    let mut frac = libm::round((m - whole) * 16_384.0) as i32;
    let mut mul = whole as i32;
    if frac >= 16_384 {
        (mul, frac) = (mul.wrapping_add(1), 0);
    }
    let turns = f64::from(bias) / core::f64::consts::TAU;
    let fraction = turns - libm::round(turns);
    let offset = libm::round(fraction * 4_294_967_296.0) as i64 as u32;
    Some(RowPhase { mul, frac, offset: offset.wrapping_add(0x8000) })
}

/// The Q16 phase of an integer sum through `row` (the high half of the Q32 phase).
#[inline(always)]
pub fn phase_of_sum(sum: i32, row: RowPhase) -> i16 {
    let fine = (sum >> 13).wrapping_mul(row.frac) >> 1;
    let q32 = sum.wrapping_mul(row.mul).wrapping_add(fine) as u32;
    ((q32.wrapping_add(row.offset) as i32) >> 16) as i16
}

/// The Q16 phase of a pre-activation `h` in radians (layer 0's): `u = h / 2pi`, less its
/// nearest integer (ties to even, by [`ROUND_MAGIC`]), times 2^16 rounded the same way and
/// saturated (half a turn, either sign, is -2^15). Any `h` gives some phase; callers poison
/// the lanes [`out_of_range`] finds.
#[inline(always)]
pub fn phase_of_radians(h: f32) -> i16 {
    let u = h * INV_TAU;
    let f = u - ((u + ROUND_MAGIC) - ROUND_MAGIC);
    let q =
        ((f * 65_536.0 + ROUND_MAGIC).to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    q.clamp(i32::from(i16::MIN), i32::from(i16::MAX)) as i16
}

/// 0 where `|h| <= MAX_SINE_ARG`, NaN elsewhere and for NaN (the float sines' contract).
#[inline(always)]
pub fn out_of_range(h: f32) -> f32 {
    if h.abs() <= MAX_SINE_ARG { 0.0 } else { f32::NAN }
}

/// A Q15 activation as the f32 the blocked buffers carry (exact), plus a poison (0 or NaN).
#[inline(always)]
fn value(q: i16, poison: f32) -> f32 {
    f32::from(q) * INV_Q15 + poison
}

/// Layer 0's sines on a block: each pre-activation (radians, column 0) becomes its Q15 sine
/// as an exact f32, NaN where it was out of range; with `tape`, the Q15 cosines (the
/// derivatives) likewise.
#[inline(always)]
pub fn sine_point_layer<const P: usize, const C: usize>(
    channels: &mut [Lanes<P, C>],
    mut tape: Option<&mut [[f32; P]]>,
) {
    for (r, h) in channels.iter_mut().filter_map(|ch| ch.first_mut()).enumerate() {
        let mut phase = [0i16; P];
        let mut poison = [0.0f32; P];
        for ((ph, po), x) in phase.iter_mut().zip(poison.iter_mut()).zip(h.iter()) {
            *ph = phase_of_radians(*x);
            *po = out_of_range(*x);
        }
        if let Some(d) = tape.as_deref_mut().and_then(|t| t.get_mut(r)) {
            for ((dv, ph), po) in d.iter_mut().zip(&phase).zip(&poison) {
                *dv = value(cos_q15(*ph), *po);
            }
        }
        for ((x, ph), po) in h.iter_mut().zip(&phase).zip(&poison) {
            *x = value(sin_q15(*ph), *po);
        }
    }
}

/// One hidden row's outputs from its integer sums: the Q15 sines (and, with `deriv`, cosines)
/// as exact f32, plus each point's poison and the row's (NaN for a row without a phase map).
#[inline(always)]
pub fn sine_row<const P: usize>(
    sum: &[i32; P],
    row: Option<RowPhase>,
    point_poison: &[f32; P],
    out: &mut [f32; P],
    deriv: Option<&mut [f32; P]>,
) {
    let (row, row_poison) = match row {
        Some(r) => (r, 0.0),
        None => (RowPhase::default(), f32::NAN),
    };
    let mut phase = [0i16; P];
    for (ph, s) in phase.iter_mut().zip(sum) {
        *ph = phase_of_sum(*s, row);
    }
    if let Some(d) = deriv {
        for ((dv, ph), po) in d.iter_mut().zip(&phase).zip(point_poison) {
            *dv = value(cos_q15(*ph), po + row_poison);
        }
    }
    for ((o, ph), po) in out.iter_mut().zip(&phase).zip(point_poison) {
        *o = value(sin_q15(*ph), po + row_poison);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn every_phase() -> impl Iterator<Item = i16> {
        i16::MIN..=i16::MAX
    }

    #[test]
    fn the_fixed_point_sine_is_within_two_units_of_the_sine_everywhere() {
        let (mut worst, mut sum) = (0.0f64, 0.0f64);
        for p in every_phase() {
            let exact = (core::f64::consts::TAU * f64::from(p) / 65_536.0).sin() * 32_768.0;
            let err = (f64::from(sin_q15(p)) - exact).abs();
            worst = worst.max(err);
            sum += err;
        }
        assert!(worst < 1.8, "worst error {worst} units of 2^-15");
        assert!(sum / 65_536.0 < 0.35, "mean error {}", sum / 65_536.0);
        // The quarter points and the wrap.
        assert_eq!(sin_q15(0), 0);
        assert!(sin_q15(QUARTER) >= 32_766 && sin_q15(-QUARTER) <= -32_766);
        assert!(sin_q15(i16::MIN).abs() <= 1);
        assert_eq!(cos_q15(0), sin_q15(QUARTER));
    }

    #[test]
    fn the_sine_is_odd() {
        for p in every_phase().filter(|&p| p != i16::MIN) {
            let (s, m) = (sin_q15(p), sin_q15(-p));
            assert!((i32::from(s) + i32::from(m)).abs() <= 1, "phase {p}: {s} vs {m}");
        }
    }

    #[test]
    fn a_rows_integer_phase_is_its_float_phase_modulo_a_turn() {
        // Trained rows' scales are about 2e-3 to 2e-2 (multipliers of 40 to 400).
        let rows = [(0.05f32, 0.3f32), (0.4, -7.9), (1.5e-3, 100.0), (-0.2, 2.0), (2.7e-3, -0.4)];
        for (scale, bias) in rows {
            let row = row_phase(scale, bias).expect("finite");
            for sum in [0i32, 1, -1, 12_345, -987_654, 50_000_000, -120_000_000] {
                let h = f64::from(scale) * f64::from(sum) / 32_768.0 + f64::from(bias);
                let turns = h / core::f64::consts::TAU;
                let want = (turns - turns.round()) * 65_536.0;
                let got = f64::from(phase_of_sum(sum, row));
                // Modulo a turn (65 536): half a unit of rounding, the fraction's 2^-14 of
                // a unit per sum (2^-16 of a Q16 unit) and the dropped low bits.
                let d = (got - want).rem_euclid(65_536.0);
                let d = d.min(65_536.0 - d);
                let tol = 0.51 + f64::from(sum).abs() / 65_536.0 / 32_768.0;
                assert!(d <= tol, "scale {scale} bias {bias} sum {sum}: {got} vs {want}");
            }
        }
        assert_eq!(row_phase(f32::NAN, 0.0), None);
        assert_eq!(row_phase(1.0, f32::INFINITY), None);
        assert_eq!(row_phase(1.0e6, 0.0), None);
    }

    #[test]
    fn layer_zero_phases_wrap_and_round() {
        for (h, want) in [(0.0f32, 0i16), (core::f32::consts::FRAC_PI_2, QUARTER), (-1.0, -10_430)]
        {
            assert_eq!(phase_of_radians(h), want, "h = {h}");
        }
        let turn = core::f32::consts::TAU;
        assert!((phase_of_radians(0.3 + 5.0 * turn) - phase_of_radians(0.3)).abs() <= 2);
        assert!(out_of_range(f32::NAN).is_nan() && out_of_range(1.0e6).is_nan());
        assert_eq!(out_of_range(-30.0), 0.0);
    }
}
