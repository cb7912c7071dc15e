//! Branch-free sine and cosine for the float decoder's SIREN layers.
//!
//! `f32::sin` is a libm call per element, which neither inlines nor vectorises; in the decoder
//! it cost more than the matrix products around it. Here: Cody-Waite reduction by pi/2 (two
//! constants), Taylor polynomials of degree 9 (sine) and 8 (cosine) on [-pi/4, pi/4] (truncation
//! below 4e-7), and the quadrant applied with selects, so a loop over a slice vectorises. Within 2e-6
//! of libm for |x| < 6000 (the folded pre-activations of a trained SIREN stay below ~100);
//! beyond, the reduction loses precision gradually, and non-finite inputs give NaN as libm does.

use std::f32::consts::FRAC_2_PI;

/// pi/2 split so that `k * PIO2_HI` is exact for |k| < 2^12 (its low 12 mantissa bits are 0).
const PIO2_HI: f32 = 1.570_312_5;

#[inline(always)]
fn reduce(x: f32) -> (f32, i32) {
    let k = (x * FRAC_2_PI).round_ties_even();
    let r = (x - k * PIO2_HI) - k * PIO2_LO_EXACT;
    (r, k as i32)
}

/// The low part of pi/2: pi/2 - PIO2_HI.
const PIO2_LO_EXACT: f32 = 4.838_268e-4;

#[inline(always)]
fn poly(r: f32) -> (f32, f32) {
    let r2 = r * r;
    let s = r
        * (1.0
            + r2 * (-1.0 / 6.0
                + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362_880.0)))));
    let c = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24.0 + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40_320.0))));
    (s, c)
}

/// `(sin x, cos x)`.
#[inline(always)]
pub fn sin_cos(x: f32) -> (f32, f32) {
    let (r, k) = reduce(x);
    let (s, c) = poly(r);
    let swap = k & 1 != 0;
    let (sv, cv) = if swap { (c, s) } else { (s, c) };
    let sin = if k & 2 != 0 { -sv } else { sv };
    let cos = if k.wrapping_add(1) & 2 != 0 { -cv } else { cv };
    (sin, cos)
}

/// `sin x`.
#[inline(always)]
pub fn sin(x: f32) -> f32 {
    let (r, k) = reduce(x);
    let (s, c) = poly(r);
    let v = if k & 1 != 0 { c } else { s };
    if k & 2 != 0 { -v } else { v }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Largest absolute error accepted against libm (f32).
    const TOLERANCE: f32 = 2e-6;

    #[test]
    fn agrees_with_libm_over_the_decoder_range() {
        let mut worst = 0.0f32;
        for i in -2_000_000..=2_000_000 {
            let x = i as f32 * 1e-4;
            let (s, c) = sin_cos(x);
            worst = worst.max((s - x.sin()).abs()).max((c - x.cos()).abs());
            assert_eq!(s, sin(x));
        }
        assert!(worst < TOLERANCE, "worst error {worst}");
    }

    #[test]
    fn non_finite_inputs_give_nan() {
        assert!(sin(f32::NAN).is_nan());
        assert!(sin_cos(f32::INFINITY).0.is_nan());
    }
}
