//! Which build of the kernels this CPU runs (`std` on x86-64 only: the host and the runner on
//! an x86 arm computer; a microcontroller build compiles for its own target and has none of
//! this).
//!
//! The portable build targets the baseline of its target (SSE2 on x86-64). With AVX2 and FMA
//! the decoder's blocks run a copy compiled for them ([`Level::Avx2`]); with AVX-512 F, BW and
//! VNNI as well, the fixed-point layers' integer sums use `vpdpwssd` ([`Level::Avx512`]: both
//! the blocked and the point-major kernels on 512 bits; VL for the 256-bit forms the
//! point-major ones mix in). All
//! levels give the same bits: the integer sums are exact, and Rust never contracts `a * b + c`
//! into an FMA, so wider f32 lanes change nothing but the speed (a test checks it).
//!
//! `TRANSGRASP_KERNELS=portable|avx2|avx512` caps the level (to measure one against another);
//! the default is the best the CPU has. `TRANSGRASP_LAYOUT=blocked` keeps every decoder on the
//! blocked kernels where the point-major ones (`super::narrow`) would apply ([`point_major`]).
//! Both are read once, at the first decoder query of the process; that reads the environment,
//! which allocates nothing unless the variable is set (the no-allocation tests run without it).
//!
//! `unsafe` in the onboard crate is calling those `#[target_feature]` copies, each after
//! [`level`] has checked the features at run time, and two single instructions of inline
//! assembly inside such a copy (in `narrow::zmm`: `vpdpwssd`, which LLVM's default tuning would
//! split, and `vpbroadcastd` from memory, which it would turn into a shuffle).

use std::sync::OnceLock;

/// A build of the kernels, in increasing order of the features it needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// The target's baseline (SSE2).
    Portable,
    /// AVX2 and FMA.
    Avx2,
    /// AVX2, FMA and AVX-512 F, BW, VL, VNNI.
    Avx512,
}

/// The level this process runs (detected once).
pub fn level() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        let avx512 = avx2
            && std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512vnni");
        let detected = if avx512 {
            Level::Avx512
        } else if avx2 {
            Level::Avx2
        } else {
            Level::Portable
        };
        let cap = match std::env::var("TRANSGRASP_KERNELS").as_deref() {
            Ok("portable") => Level::Portable,
            Ok("avx2") => Level::Avx2,
            _ => Level::Avx512,
        };
        detected.min(cap)
    })
}

/// Whether decoders may take the point-major kernels (read once: `TRANSGRASP_LAYOUT=blocked`
/// says no, anything else or nothing yes).
pub fn point_major() -> bool {
    static POINT_MAJOR: OnceLock<bool> = OnceLock::new();
    *POINT_MAJOR.get_or_init(|| std::env::var("TRANSGRASP_LAYOUT").as_deref() != Ok("blocked"))
}
