//! Fault injection on a real serial port: [`FaultySerial`] wraps any `embedded-io` port (a pty,
//! a device) and gives every frame, in each direction, a seeded fate (drop, one bit flipped,
//! duplicated, delayed) as the in-process serial line does ([`super::serial`]).
//!
//! Frames are cut at the `0x00` delimiter of the actuator bus's serial framing. Bytes written
//! are held until their frame is complete and its delivery time has come; bytes read are
//! released once their frame is complete and due. [`FaultySerial::pump`] moves due frames;
//! `read`, `read_ready`, `write` and `wait_input` pump too. Time comes from a [`SimClock`]
//! (the serving loop sets it from the wall clock). The faults can be changed while it runs
//! through a [`FaultHandle`].

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use embedded_io::{Read, ReadReady, Write};

use super::SimClock;
use super::faults::{Direction, Fate, InjectionStats, Injector, LinkFaults};
use super::pty::WaitInput;
use super::serial::MAX_UNDELIMITED;

#[derive(Debug)]
struct Shared {
    injectors: [Injector; 2],
}

fn lock(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Changes the faults of a [`FaultySerial`] from outside, and reads its statistics.
#[derive(Debug, Clone)]
pub struct FaultHandle {
    shared: Arc<Mutex<Shared>>,
}

impl FaultHandle {
    /// Replaces the faults of one direction (from the next frame on).
    pub fn set_faults(&self, direction: Direction, faults: LinkFaults) {
        if let Some(i) = lock(&self.shared).injectors.get_mut(direction.index()) {
            i.faults = faults;
        }
    }

    /// What the injector did so far in one direction.
    pub fn stats(&self, direction: Direction) -> InjectionStats {
        lock(&self.shared).injectors.get(direction.index()).map(|i| i.stats).unwrap_or_default()
    }
}

/// One direction's frames in flight: `(due time, bytes)`.
#[derive(Debug, Default)]
struct Lane {
    partial: Vec<u8>,
    queue: VecDeque<(u64, Vec<u8>)>,
}

impl Lane {
    /// Completes frames of `bytes`, each with a fate from `injector`.
    fn push(&mut self, bytes: &[u8], injector: &mut Injector, now_us: u64) {
        for &b in bytes {
            self.partial.push(b);
            if b == 0 || self.partial.len() >= MAX_UNDELIMITED {
                let mut frame = std::mem::take(&mut self.partial);
                let Fate::Deliver { at_us, corrupt, copies } = injector.fate(now_us) else {
                    continue;
                };
                if corrupt {
                    let len = frame.len().saturating_sub(1).max(1);
                    injector.flip_bit(&mut frame, len);
                }
                // No overtaking on a serial line.
                let at_us = self.queue.back().map_or(at_us, |(last, _)| (*last).max(at_us));
                for _ in 1..copies {
                    self.queue.push_back((at_us, frame.clone()));
                }
                self.queue.push_back((at_us, frame));
            }
        }
    }

    fn due(&self, now_us: u64) -> bool {
        self.queue.front().is_some_and(|(at, _)| *at <= now_us)
    }
}

/// A serial port with seeded frame faults in both directions.
pub struct FaultySerial<T> {
    inner: T,
    clock: SimClock,
    shared: Arc<Mutex<Shared>>,
    /// Written by us, towards the peer ([`Direction::ToController`] when the arm owns it).
    out_lane: Lane,
    out_direction: Direction,
    /// Read from the peer.
    in_lane: Lane,
    in_direction: Direction,
    /// Bytes of the front outgoing frame already written.
    out_sent: usize,
    ready: VecDeque<u8>,
}

impl<T> std::fmt::Debug for FaultySerial<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FaultySerial").field("faults", &lock(&self.shared).injectors).finish()
    }
}

impl<T: Read + Write + ReadReady> FaultySerial<T> {
    /// Wraps the arm's side of a port: writes travel [`Direction::ToController`], reads
    /// [`Direction::ToArm`]. `seed` seeds both directions.
    pub fn arm_side(
        inner: T,
        clock: SimClock,
        faults: LinkFaults,
        seed: u64,
    ) -> (Self, FaultHandle) {
        let shared = Arc::new(Mutex::new(Shared {
            injectors: [
                Injector::new(faults, seed),
                Injector::new(faults, seed ^ 0x9E37_79B9_7F4A_7C15),
            ],
        }));
        let port = FaultySerial {
            inner,
            clock,
            shared: shared.clone(),
            out_lane: Lane::default(),
            out_direction: Direction::ToController,
            in_lane: Lane::default(),
            in_direction: Direction::ToArm,
            out_sent: 0,
            ready: VecDeque::new(),
        };
        (port, FaultHandle { shared })
    }

    /// The port inside.
    pub fn inner_mut(&mut self) -> &mut T {
        &mut self.inner
    }

    /// Moves what is due: incoming bytes into their lane, due incoming frames to the reader,
    /// due outgoing frames to the port.
    pub fn pump(&mut self) {
        let now = self.clock.now_us();
        let mut buf = [0u8; 256];
        for _ in 0..64 {
            if !matches!(self.inner.read_ready(), Ok(true)) {
                break;
            }
            match self.inner.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    let mut s = lock(&self.shared);
                    if let (Some(i), Some(bytes)) =
                        (s.injectors.get_mut(self.in_direction.index()), buf.get(..n))
                    {
                        self.in_lane.push(bytes, i, now);
                    }
                }
            }
        }
        while self.in_lane.due(now) {
            if let Some((_, frame)) = self.in_lane.queue.pop_front() {
                self.ready.extend(frame);
            }
        }
        while self.out_lane.due(now) {
            let Some((_, frame)) = self.out_lane.queue.front() else { break };
            let rest = frame.get(self.out_sent..).unwrap_or(&[]);
            match self.inner.write(rest) {
                Ok(n) if n == rest.len() => {
                    self.out_sent = 0;
                    self.out_lane.queue.pop_front();
                }
                Ok(n) => {
                    // The kernel buffer is full: the rest goes later.
                    self.out_sent += n;
                    break;
                }
                Err(_) => {
                    // A port that fails loses the frame (as a wire would).
                    self.out_sent = 0;
                    self.out_lane.queue.pop_front();
                }
            }
        }
    }
}

impl<T: embedded_io::ErrorType> embedded_io::ErrorType for FaultySerial<T> {
    type Error = T::Error;
}

impl<T: Read + Write + ReadReady> Read for FaultySerial<T> {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, T::Error> {
        self.pump();
        let n = buf.len().min(self.ready.len());
        for (slot, b) in buf.iter_mut().zip(self.ready.drain(..n)) {
            *slot = b;
        }
        Ok(n)
    }
}

impl<T: Read + Write + ReadReady> ReadReady for FaultySerial<T> {
    fn read_ready(&mut self) -> Result<bool, T::Error> {
        self.pump();
        Ok(!self.ready.is_empty())
    }
}

impl<T: Read + Write + ReadReady> Write for FaultySerial<T> {
    fn write(&mut self, buf: &[u8]) -> Result<usize, T::Error> {
        let now = self.clock.now_us();
        {
            let mut s = lock(&self.shared);
            if let Some(i) = s.injectors.get_mut(self.out_direction.index()) {
                self.out_lane.push(buf, i, now);
            }
        }
        self.pump();
        Ok(buf.len())
    }

    fn flush(&mut self) -> Result<(), T::Error> {
        self.pump();
        Ok(())
    }
}

impl<T: Read + Write + ReadReady + WaitInput> WaitInput for FaultySerial<T> {
    fn wait_input(&mut self, timeout: Duration) {
        self.pump();
        if !self.ready.is_empty() {
            return;
        }
        // Wake for the next delayed frame, whichever direction.
        let now = self.clock.now_us();
        let next = [self.in_lane.queue.front(), self.out_lane.queue.front()]
            .into_iter()
            .flatten()
            .map(|(at, _)| Duration::from_micros(at.saturating_sub(now)))
            .min();
        self.inner.wait_input(next.map_or(timeout, |n| n.min(timeout)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::serial::serial_link;

    #[test]
    fn frames_are_delayed_dropped_and_counted() {
        let clock = SimClock::new();
        // An in-process line as the "port" under the wrapper.
        let (mut peer, arm_end, _) = serial_link(clock.clone(), LinkFaults::clean(0), 1);
        let faults = LinkFaults { delay: 1.0, delay_us: 2_000, ..LinkFaults::clean(0) };
        let (mut port, handle) = FaultySerial::arm_side(arm_end, clock.clone(), faults, 9);
        peer.write_all(&[5, 6, 0]).unwrap();
        let mut buf = [0u8; 8];
        assert_eq!(port.read(&mut buf).unwrap(), 0);
        clock.set(2_000);
        assert_eq!(port.read(&mut buf).unwrap(), 3);
        handle
            .set_faults(Direction::ToController, LinkFaults { drop: 1.0, ..LinkFaults::clean(0) });
        port.write_all(&[7, 0]).unwrap();
        clock.set(10_000);
        port.pump();
        assert_eq!(peer.read(&mut buf).unwrap(), 0);
        assert_eq!(handle.stats(Direction::ToController).dropped, 1);
        assert_eq!(handle.stats(Direction::ToArm).delayed, 1);
    }
}
