//! Seeded fault injection on a simulated link: drop, corrupt, delay and duplicate frames.
//!
//! Every frame (a CAN frame, or a whole serial frame up to its `0x00` delimiter) gets a fate
//! drawn from a [`ChaCha8Rng`] seeded by the caller, so a run is the same on every machine.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Which way a frame travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// From the controller (the onboard driver) to the arm.
    ToArm,
    /// From the arm to the controller.
    ToController,
}

impl Direction {
    pub(crate) fn index(self) -> usize {
        match self {
            Direction::ToArm => 0,
            Direction::ToController => 1,
        }
    }
}

/// Fault probabilities (per frame) and delays of one direction of a link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkFaults {
    /// Probability that a frame is lost.
    pub drop: f64,
    /// Probability that a frame is damaged (serial: one bit flipped; CAN: the receiving
    /// controller sees a CRC error instead of the frame, as the CAN hardware would).
    pub corrupt: f64,
    /// Probability that a frame arrives twice.
    pub duplicate: f64,
    /// Probability that a frame is held back by [`LinkFaults::delay_us`].
    pub delay: f64,
    /// Extra delay of a delayed frame (µs).
    pub delay_us: u64,
    /// Latency of every frame (µs): the time on the wire.
    pub latency_us: u64,
}

impl LinkFaults {
    /// A perfect link with `latency_us` on the wire.
    pub const fn clean(latency_us: u64) -> Self {
        LinkFaults { drop: 0.0, corrupt: 0.0, duplicate: 0.0, delay: 0.0, delay_us: 0, latency_us }
    }

    /// `true` when every probability is in `0..=1`.
    pub fn is_valid(&self) -> bool {
        [self.drop, self.corrupt, self.duplicate, self.delay]
            .iter()
            .all(|p| (0.0..=1.0).contains(p))
    }
}

impl Default for LinkFaults {
    /// A clean link with 300 µs latency (three CAN frames at 1 Mbit/s, or 24 bytes at 1 Mbaud).
    fn default() -> Self {
        LinkFaults::clean(300)
    }
}

/// What happened to the frames of one direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InjectionStats {
    /// Frames offered to the link.
    pub frames: u64,
    /// Frames dropped.
    pub dropped: u64,
    /// Frames corrupted.
    pub corrupted: u64,
    /// Frames duplicated.
    pub duplicated: u64,
    /// Frames delayed.
    pub delayed: u64,
    /// Frames refused because the receive queue was full.
    pub overflowed: u64,
}

/// The fate of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Fate {
    Drop,
    Deliver { at_us: u64, corrupt: bool, copies: u8 },
}

/// Draws fates for one direction.
#[derive(Debug, Clone)]
pub(crate) struct Injector {
    pub(crate) faults: LinkFaults,
    rng: ChaCha8Rng,
    pub(crate) stats: InjectionStats,
}

impl Injector {
    pub(crate) fn new(faults: LinkFaults, seed: u64) -> Self {
        Injector { faults, rng: ChaCha8Rng::seed_from_u64(seed), stats: InjectionStats::default() }
    }

    fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.rng.random_bool(p.clamp(0.0, 1.0))
    }

    pub(crate) fn fate(&mut self, now_us: u64) -> Fate {
        self.stats.frames += 1;
        let f = self.faults;
        if self.chance(f.drop) {
            self.stats.dropped += 1;
            return Fate::Drop;
        }
        let corrupt = self.chance(f.corrupt);
        let copies = if self.chance(f.duplicate) { 2 } else { 1 };
        let delayed = self.chance(f.delay);
        self.stats.corrupted += u64::from(corrupt);
        self.stats.duplicated += u64::from(copies == 2);
        self.stats.delayed += u64::from(delayed);
        let at_us = now_us + f.latency_us + if delayed { f.delay_us } else { 0 };
        Fate::Deliver { at_us, corrupt, copies }
    }

    /// Flips one random bit in `bytes[..len]`.
    pub(crate) fn flip_bit(&mut self, bytes: &mut [u8], len: usize) {
        let len = len.min(bytes.len());
        if len == 0 {
            return;
        }
        let at = self.rng.random_range(0..len);
        let bit = self.rng.random_range(0..8u32);
        if let Some(b) = bytes.get_mut(at) {
            *b ^= 1 << bit;
        }
    }
}
