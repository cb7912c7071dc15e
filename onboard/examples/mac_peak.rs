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
//! - f32: `vfmadd231ps` on 256 bits (8 MACs), what an f32 kernel with FMA could reach;
//! - with AVX-512 F, VL and VNNI: int16 pairs by `vpdpwssd` (the multiply and the sum in one
//!   instruction) on 256 and 512 bits, and f32 `vfmadd231ps` on 512 bits (faer's GEMM, the
//!   host's float path, takes AVX-512 where it finds it).
//!
//! Run: `cargo run --release -p transgrasp-onboard --example mac_peak`
//! (x86-64 with AVX2 and FMA; elsewhere it says so and exits).

#[cfg(target_arch = "x86_64")]
mod peak {
    use core::arch::x86_64::{
        __m256, __m256i, __m512, __m512i, _mm256_add_epi32, _mm256_adds_epi16, _mm256_dpwssd_epi32,
        _mm256_fmadd_ps, _mm256_madd_epi16, _mm256_maddubs_epi16, _mm256_set1_epi8,
        _mm256_set1_epi16, _mm256_set1_ps, _mm512_dpwssd_epi32, _mm512_fmadd_ps, _mm512_set1_epi16,
        _mm512_set1_ps,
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

    /// int16 pairs by `vpdpwssd` on 256 bits (AVX-512 VL + VNNI).
    #[target_feature(enable = "avx2,avx512f,avx512vl,avx512vnni")]
    fn vnni256(iterations: usize) -> [__m256i; CHAINS] {
        let b = _mm256_set1_epi16(black_box(1));
        let x = _mm256_set1_epi16(black_box(3));
        let mut acc = [_mm256_set1_epi16(0); CHAINS];
        for _ in 0..iterations {
            for av in acc.iter_mut() {
                *av = _mm256_dpwssd_epi32(*av, x, b);
            }
        }
        acc
    }

    /// int16 pairs by `vpdpwssd` on 512 bits.
    #[target_feature(enable = "avx512f,avx512vnni")]
    fn vnni512(iterations: usize) -> [__m512i; CHAINS] {
        let b = _mm512_set1_epi16(black_box(1));
        let x = _mm512_set1_epi16(black_box(3));
        let mut acc = [_mm512_set1_epi16(0); CHAINS];
        for _ in 0..iterations {
            for av in acc.iter_mut() {
                *av = _mm512_dpwssd_epi32(*av, x, b);
            }
        }
        acc
    }

    /// f32 `vfmadd231ps` on 512 bits (16 MACs).
    #[target_feature(enable = "avx512f")]
    fn f32_fma512(iterations: usize) -> [__m512; CHAINS] {
        let (a, b) = (_mm512_set1_ps(black_box(1.000_001)), _mm512_set1_ps(black_box(1e-9)));
        let mut acc = [_mm512_set1_ps(0.0); CHAINS];
        for _ in 0..iterations {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(a, *v, b);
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
        let avx512 = std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512vnni");
        if !avx512 {
            println!("no AVX-512 F + VL + VNNI on this CPU");
            return;
        }
        #[allow(unsafe_code)]
        // SAFETY: AVX-512 F, VL and VNNI were detected above.
        let vnni256_rate = best((CHAINS * 16) as f64, |n| {
            black_box(unsafe { vnni256(n) });
        });
        #[allow(unsafe_code)]
        // SAFETY: as above.
        let vnni512_rate = best((CHAINS * 32) as f64, |n| {
            black_box(unsafe { vnni512(n) });
        });
        #[allow(unsafe_code)]
        // SAFETY: as above.
        let f32_512_rate = best((CHAINS * 16) as f64, |n| {
            black_box(unsafe { f32_fma512(n) });
        });
        println!("int16 pairs (vpdpwssd, 256 bits):          {vnni256_rate:.1} G MAC/s");
        println!("int16 pairs (vpdpwssd, 512 bits):          {vnni512_rate:.1} G MAC/s");
        println!("f32 FMA (vfmadd231ps, 512 bits):          {f32_512_rate:.1} G MAC/s");
        println!(
            "best VNNI / best f32 peak: {:.2}x",
            vnni256_rate.max(vnni512_rate) / f32_rate.max(f32_512_rate)
        );
    }
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    peak::main();
    #[cfg(not(target_arch = "x86_64"))]
    println!("x86-64 only");
}
