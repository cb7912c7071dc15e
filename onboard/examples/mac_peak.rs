//! This core's multiply-accumulate peak, measured: the achieved rate of the refinement
//! (docs/MEASUREMENTS.md, issue 5) is quoted against it. Independent chains (no latency bound)
//! of the instructions the kernels are made of, one thread:
//!
//! - int16 pairs: `vpmaddwd` + `vpaddd` on 256 bits (16 MACs per `vpmaddwd`), the fixed-point
//!   value layers' sums;
//! - int8 pairs: `vpmaddubsw` (u8 x i8, 32 MACs into 16 saturating i16 pair sums), either
//!   summed in i16 by `vpaddsw` (the most an int8 kernel could reach, if its sums never
//!   saturated) or widened by `vpmaddwd` with ones and summed by `vpaddd` (an exact int8 kernel
//!   without VNNI): the ceiling of narrower weights and activations on this core;
//! - f32: `vfmadd231ps` on 256 bits (8 MACs), what an f32 kernel with FMA could reach.
//!
//! Run: `cargo run --release -p transgrasp-onboard --example mac_peak`
//! (x86-64 with AVX2 and FMA; elsewhere it says so and exits).

#[cfg(target_arch = "x86_64")]
mod peak {
    use core::arch::x86_64::{
        __m256, __m256i, _mm256_add_epi32, _mm256_adds_epi16, _mm256_fmadd_ps, _mm256_madd_epi16,
        _mm256_maddubs_epi16, _mm256_set1_epi8, _mm256_set1_epi16, _mm256_set1_ps,
    };
    use std::hint::black_box;
    use std::time::Instant;

    /// Independent accumulators per loop (enough to cover the latency on current cores).
    const CHAINS: usize = 12;
    const ITERATIONS: usize = 20_000_000;

    #[target_feature(enable = "avx2")]
    fn int16(iterations: usize) -> [__m256i; CHAINS] {
        // Each chain's operand is its last product (so that nothing is loop-invariant), and
        // every product is also summed, as the kernels' accumulators are.
        let b = _mm256_set1_epi16(black_box(1));
        let mut x = [_mm256_set1_epi16(black_box(3)); CHAINS];
        let mut acc = [_mm256_set1_epi16(0); CHAINS];
        for _ in 0..iterations {
            for (xv, av) in x.iter_mut().zip(acc.iter_mut()) {
                *xv = _mm256_madd_epi16(*xv, b);
                *av = _mm256_add_epi32(*av, *xv);
            }
        }
        for (av, xv) in acc.iter_mut().zip(x) {
            *av = _mm256_add_epi32(*av, xv);
        }
        acc
    }

    /// int8 pairs summed in i16 (`widen` false) or widened to i32 on every product (`widen`).
    #[target_feature(enable = "avx2")]
    fn int8(iterations: usize, widen: bool) -> [__m256i; CHAINS] {
        let w = _mm256_set1_epi8(black_box(1));
        let ones = _mm256_set1_epi16(black_box(1));
        let mut x = [_mm256_set1_epi8(black_box(3)); CHAINS];
        let mut acc = [_mm256_set1_epi16(0); CHAINS];
        for _ in 0..iterations {
            for (xv, av) in x.iter_mut().zip(acc.iter_mut()) {
                // u8 x i8 pair sums; the next operand is this product (nothing loop-invariant).
                *xv = _mm256_maddubs_epi16(*xv, w);
                *av = if widen {
                    _mm256_add_epi32(*av, _mm256_madd_epi16(*xv, ones))
                } else {
                    _mm256_adds_epi16(*av, *xv)
                };
            }
        }
        for (av, xv) in acc.iter_mut().zip(x) {
            *av = _mm256_add_epi32(*av, xv);
        }
        acc
    }

    #[target_feature(enable = "avx2,fma")]
    fn f32_fma(iterations: usize) -> [__m256; CHAINS] {
        let (a, b) = (_mm256_set1_ps(black_box(1.000_001)), _mm256_set1_ps(black_box(1e-9)));
        let mut acc = [_mm256_set1_ps(0.0); CHAINS];
        for _ in 0..iterations {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(a, *v, b);
            }
        }
        acc
    }

    /// The best of five runs, in G MAC/s.
    fn best(macs_per_iteration: f64, run: impl Fn(usize)) -> f64 {
        (0..5)
            .map(|_| {
                let t = Instant::now();
                run(ITERATIONS);
                macs_per_iteration * ITERATIONS as f64 / t.elapsed().as_secs_f64() / 1e9
            })
            .fold(0.0, f64::max)
    }

    pub fn main() {
        if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            println!("no AVX2 + FMA on this CPU: nothing to measure");
            return;
        }
        #[allow(unsafe_code)]
        // SAFETY: AVX2 and FMA were detected above.
        let i16_rate = best((CHAINS * 16) as f64, |n| {
            black_box(unsafe { int16(n) });
        });
        #[allow(unsafe_code)]
        // SAFETY: as above.
        let i8_rate = best((CHAINS * 32) as f64, |n| {
            black_box(unsafe { int8(n, false) });
        });
        #[allow(unsafe_code)]
        // SAFETY: as above.
        let i8_wide_rate = best((CHAINS * 32) as f64, |n| {
            black_box(unsafe { int8(n, true) });
        });
        #[allow(unsafe_code)]
        // SAFETY: as above.
        let f32_rate = best((CHAINS * 8) as f64, |n| {
            black_box(unsafe { f32_fma(n) });
        });
        println!("int16 pairs (vpmaddwd + vpaddd, 256 bits): {i16_rate:.1} G MAC/s");
        println!("int8 pairs, i16 sums (vpmaddubsw + vpaddsw): {i8_rate:.1} G MAC/s");
        println!("int8 pairs, widened (vpmaddubsw + vpmaddwd + vpaddd): {i8_wide_rate:.1} G MAC/s");
        println!("f32 FMA (vfmadd231ps, 256 bits):          {f32_rate:.1} G MAC/s");
        println!(
            "best integer / f32 peak: {:.2}x",
            i16_rate.max(i8_rate).max(i8_wide_rate) / f32_rate
        );
    }
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    peak::main();
    #[cfg(not(target_arch = "x86_64"))]
    println!("x86-64 only");
}
