//! An in-process serial line: a pair of byte-pipe endpoints implementing
//! [`embedded_io::Read`], [`embedded_io::Write`], [`embedded_io::ReadReady`] and
//! [`embedded_io::WriteReady`], timed by a [`SimClock`], with seeded fault injection per frame.
//!
//! Bytes written are grouped into frames at each `0x00` delimiter (the serial framing of the
//! actuator bus); each frame gets a fate (drop, one bit flipped, duplicated, delayed). A serial
//! line cannot reorder: a delayed frame holds back everything written after it. Bytes become
//! readable at their arrival time; `read` never blocks (it returns 0 when nothing has arrived:
//! check [`embedded_io::ReadReady`] first, as the driver does).

use std::collections::VecDeque;
use std::convert::Infallible;
use std::sync::{Arc, Mutex, MutexGuard};

use super::SimClock;
use super::faults::{Direction, Fate, InjectionStats, Injector, LinkFaults};

/// Bytes without a delimiter after which a pipe passes them on as one frame anyway.
pub const MAX_UNDELIMITED: usize = 256;

#[derive(Debug)]
struct Shared {
    queues: [VecDeque<(u64, u8)>; 2],
    partial: [Vec<u8>; 2],
    injectors: [Injector; 2],
}

impl Shared {
    fn push_frame(&mut self, direction: Direction, now_us: u64) {
        let d = direction.index();
        let Some(mut frame) = self.partial.get_mut(d).map(std::mem::take) else { return };
        let Some(injector) = self.injectors.get_mut(d) else { return };
        let fate = injector.fate(now_us);
        let Fate::Deliver { at_us, corrupt, copies } = fate else { return };
        if corrupt {
            let len = frame.len().saturating_sub(1).max(1);
            injector.flip_bit(&mut frame, len);
        }
        let Some(q) = self.queues.get_mut(d) else { return };
        // No overtaking on a serial line.
        let at_us = q.back().map_or(at_us, |&(last, _)| last.max(at_us));
        for _ in 0..copies {
            q.extend(frame.iter().map(|&b| (at_us, b)));
        }
    }
}

fn lock(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// One end of the in-process serial line.
#[derive(Debug, Clone)]
pub struct SerialEndpoint {
    shared: Arc<Mutex<Shared>>,
    tx: Direction,
    rx: Direction,
    clock: SimClock,
}

/// Controls a serial link from outside.
#[derive(Debug, Clone)]
pub struct SerialLinkHandle {
    shared: Arc<Mutex<Shared>>,
    clock: SimClock,
}

/// A serial link: `(controller end, arm end, handle)`.
pub fn serial_link(
    clock: SimClock,
    faults: LinkFaults,
    seed: u64,
) -> (SerialEndpoint, SerialEndpoint, SerialLinkHandle) {
    let shared = Arc::new(Mutex::new(Shared {
        queues: [VecDeque::new(), VecDeque::new()],
        partial: [Vec::new(), Vec::new()],
        injectors: [
            Injector::new(faults, seed),
            Injector::new(faults, seed ^ 0x9E37_79B9_7F4A_7C15),
        ],
    }));
    let end = |tx, rx| SerialEndpoint { shared: shared.clone(), tx, rx, clock: clock.clone() };
    (
        end(Direction::ToArm, Direction::ToController),
        end(Direction::ToController, Direction::ToArm),
        SerialLinkHandle { shared: shared.clone(), clock },
    )
}

impl SerialLinkHandle {
    /// Replaces the faults of one direction (from now on).
    pub fn set_faults(&self, direction: Direction, faults: LinkFaults) {
        if let Some(i) = lock(&self.shared).injectors.get_mut(direction.index()) {
            i.faults = faults;
        }
    }

    /// What the injector did so far in one direction.
    pub fn stats(&self, direction: Direction) -> InjectionStats {
        lock(&self.shared).injectors.get(direction.index()).map(|i| i.stats).unwrap_or_default()
    }

    /// Puts raw bytes on the line towards `direction`'s receiver now, bypassing injection.
    pub fn inject(&self, direction: Direction, bytes: &[u8]) {
        let now = self.clock.now_us();
        if let Some(q) = lock(&self.shared).queues.get_mut(direction.index()) {
            let at = q.back().map_or(now, |&(last, _)| last.max(now));
            q.extend(bytes.iter().map(|&b| (at, b)));
        }
    }

    /// Bytes in flight towards `direction`'s receiver.
    pub fn in_flight(&self, direction: Direction) -> usize {
        lock(&self.shared).queues.get(direction.index()).map_or(0, VecDeque::len)
    }
}

impl embedded_io::ErrorType for SerialEndpoint {
    type Error = Infallible;
}

impl embedded_io::Read for SerialEndpoint {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, Infallible> {
        let now = self.clock.now_us();
        let mut s = lock(&self.shared);
        let Some(q) = s.queues.get_mut(self.rx.index()) else { return Ok(0) };
        let mut n = 0;
        for slot in buf.iter_mut() {
            match q.front() {
                Some(&(at, b)) if at <= now => {
                    *slot = b;
                    q.pop_front();
                    n += 1;
                }
                _ => break,
            }
        }
        Ok(n)
    }
}

impl embedded_io::ReadReady for SerialEndpoint {
    fn read_ready(&mut self) -> Result<bool, Infallible> {
        let now = self.clock.now_us();
        let s = lock(&self.shared);
        Ok(s.queues
            .get(self.rx.index())
            .and_then(VecDeque::front)
            .is_some_and(|&(at, _)| at <= now))
    }
}

impl embedded_io::Write for SerialEndpoint {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Infallible> {
        let now = self.clock.now_us();
        let mut s = lock(&self.shared);
        for &b in buf {
            let Some(partial) = s.partial.get_mut(self.tx.index()) else { break };
            partial.push(b);
            let full = partial.len() >= MAX_UNDELIMITED;
            if b == 0 || full {
                s.push_frame(self.tx, now);
            }
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> Result<(), Infallible> {
        Ok(())
    }
}

impl embedded_io::WriteReady for SerialEndpoint {
    fn write_ready(&mut self) -> Result<bool, Infallible> {
        Ok(true)
    }
}

/// Capture of a serial stream's statistics for reports.
pub type SerialStats = InjectionStats;

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_io::{Read, ReadReady, Write};

    #[test]
    fn bytes_arrive_in_order_after_latency() {
        let clock = SimClock::new();
        let faults = LinkFaults { delay: 1.0, delay_us: 1_000, ..LinkFaults::clean(10) };
        let (mut ctrl, mut arm, handle) = serial_link(clock.clone(), faults, 3);
        ctrl.write_all(&[1, 2, 0]).unwrap();
        handle.set_faults(Direction::ToArm, LinkFaults::clean(10));
        ctrl.write_all(&[3, 0]).unwrap();
        let mut buf = [0u8; 8];
        clock.set(100);
        // The first frame is delayed and holds the second back.
        assert!(!arm.read_ready().unwrap());
        assert_eq!(arm.read(&mut buf).unwrap(), 0);
        clock.set(1_010);
        assert_eq!(arm.read(&mut buf).unwrap(), 5);
        assert_eq!(&buf[..5], &[1, 2, 0, 3, 0]);
    }

    #[test]
    fn corruption_flips_one_bit() {
        let clock = SimClock::new();
        let faults = LinkFaults { corrupt: 1.0, ..LinkFaults::clean(0) };
        let (mut ctrl, mut arm, _) = serial_link(clock, faults, 5);
        let frame = [0x11, 0x22, 0x33, 0x44, 0];
        ctrl.write_all(&frame).unwrap();
        let mut buf = [0u8; 8];
        assert_eq!(arm.read(&mut buf).unwrap(), 5);
        let flipped: u32 = buf[..5].iter().zip(&frame).map(|(a, b)| (a ^ b).count_ones()).sum();
        assert_eq!(flipped, 1);
        assert_eq!(buf[4], 0);
    }
}
