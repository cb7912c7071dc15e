//! An in-process CAN bus: a pair of endpoints implementing [`embedded_can::nb::Can`] over shared
//! queues, timed by a [`SimClock`], with seeded fault injection per direction.
//!
//! A frame sent at `t` becomes receivable at `t + latency` (plus the delay of a delayed frame);
//! receivers take frames in order of arrival time. Frames of one identifier keep their order (a
//! delayed frame holds back the later frames of its identifier); frames of different
//! identifiers overtake each other. A corrupted frame is what a CAN
//! controller makes of one: an error ([`embedded_can::ErrorKind::Crc`]) instead of the frame.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use embedded_can::Frame;
use transgrasp_protocol::can::CanFrame;

use super::SimClock;
use super::faults::{Direction, Fate, InjectionStats, Injector, LinkFaults};

/// Frames each direction's queue holds before `transmit` reports `WouldBlock`.
pub const CAN_QUEUE_FRAMES: usize = 256;

/// The error an endpoint reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimCanError(pub embedded_can::ErrorKind);

impl embedded_can::Error for SimCanError {
    fn kind(&self) -> embedded_can::ErrorKind {
        self.0
    }
}

impl std::fmt::Display for SimCanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "simulated CAN bus: {}", self.0)
    }
}

impl std::error::Error for SimCanError {}

#[derive(Debug, Clone, Copy)]
enum Item {
    Frame(CanFrame),
    Garbled,
}

#[derive(Debug)]
struct Shared {
    queues: [VecDeque<(u64, u64, Item)>; 2],
    injectors: [Injector; 2],
    seq: u64,
}

impl Shared {
    fn enqueue(&mut self, direction: Direction, at_us: u64, item: Item) -> bool {
        let seq = self.seq;
        self.seq += 1;
        let Some(q) = self.queues.get_mut(direction.index()) else { return false };
        if q.len() >= CAN_QUEUE_FRAMES {
            return false;
        }
        // Frames of one identifier leave their sender in order (embedded-can's FIFO rule): a
        // delayed frame holds back the later frames of its identifier.
        let at_us = match item {
            Item::Frame(f) => q
                .iter()
                .filter(|(_, _, i)| matches!(i, Item::Frame(g) if g.id() == f.id()))
                .map(|&(at, _, _)| at)
                .fold(at_us, u64::max),
            Item::Garbled => at_us,
        };
        let pos = q.iter().position(|&(at, s, _)| (at, s) > (at_us, seq)).unwrap_or(q.len());
        q.insert(pos, (at_us, seq, item));
        true
    }
}

/// One end of the in-process bus.
#[derive(Debug, Clone)]
pub struct CanEndpoint {
    shared: Arc<Mutex<Shared>>,
    tx: Direction,
    rx: Direction,
    clock: SimClock,
}

/// Controls a link from outside: fault probabilities, statistics, raw injection.
#[derive(Debug, Clone)]
pub struct CanLinkHandle {
    shared: Arc<Mutex<Shared>>,
    clock: SimClock,
}

fn lock(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A CAN link: `(controller end, arm end, handle)`. `seed` seeds both directions' injectors.
pub fn can_link(
    clock: SimClock,
    faults: LinkFaults,
    seed: u64,
) -> (CanEndpoint, CanEndpoint, CanLinkHandle) {
    let shared = Arc::new(Mutex::new(Shared {
        queues: [VecDeque::new(), VecDeque::new()],
        injectors: [
            Injector::new(faults, seed),
            Injector::new(faults, seed ^ 0x9E37_79B9_7F4A_7C15),
        ],
        seq: 0,
    }));
    let end = |tx, rx| CanEndpoint { shared: shared.clone(), tx, rx, clock: clock.clone() };
    (
        end(Direction::ToArm, Direction::ToController),
        end(Direction::ToController, Direction::ToArm),
        CanLinkHandle { shared: shared.clone(), clock },
    )
}

impl CanLinkHandle {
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

    /// Puts a raw frame on the bus towards `direction`'s receiver, bypassing fault injection.
    pub fn inject(&self, direction: Direction, frame: CanFrame) -> bool {
        let now = self.clock.now_us();
        lock(&self.shared).enqueue(direction, now, Item::Frame(frame))
    }

    /// Frames in flight towards `direction`'s receiver.
    pub fn in_flight(&self, direction: Direction) -> usize {
        lock(&self.shared).queues.get(direction.index()).map_or(0, VecDeque::len)
    }
}

impl embedded_can::nb::Can for CanEndpoint {
    type Frame = CanFrame;
    type Error = SimCanError;

    fn transmit(&mut self, frame: &CanFrame) -> nb::Result<Option<CanFrame>, SimCanError> {
        let now = self.clock.now_us();
        let mut s = lock(&self.shared);
        let full = s.queues.get(self.tx.index()).is_none_or(|q| q.len() >= CAN_QUEUE_FRAMES);
        if full {
            return Err(nb::Error::WouldBlock);
        }
        let Some(injector) = s.injectors.get_mut(self.tx.index()) else {
            return Err(nb::Error::WouldBlock);
        };
        match injector.fate(now) {
            Fate::Drop => {}
            Fate::Deliver { at_us, corrupt, copies } => {
                let item = if corrupt { Item::Garbled } else { Item::Frame(*frame) };
                for _ in 0..copies {
                    if !s.enqueue(self.tx, at_us, item)
                        && let Some(i) = s.injectors.get_mut(self.tx.index())
                    {
                        i.stats.overflowed += 1;
                    }
                }
            }
        }
        Ok(None)
    }

    fn receive(&mut self) -> nb::Result<CanFrame, SimCanError> {
        let now = self.clock.now_us();
        let mut s = lock(&self.shared);
        let Some(q) = s.queues.get_mut(self.rx.index()) else { return Err(nb::Error::WouldBlock) };
        match q.front() {
            Some(&(at, _, _)) if at <= now => {}
            _ => return Err(nb::Error::WouldBlock),
        }
        match q.pop_front() {
            Some((_, _, Item::Frame(frame))) => Ok(frame),
            Some((_, _, Item::Garbled)) => {
                Err(nb::Error::Other(SimCanError(embedded_can::ErrorKind::Crc)))
            }
            None => Err(nb::Error::WouldBlock),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::nb::Can;

    fn frame(b: u8) -> CanFrame {
        CanFrame::from_raw(0x616, false, &[b]).unwrap()
    }

    #[test]
    fn frames_arrive_after_latency_in_order() {
        let clock = SimClock::new();
        let (mut ctrl, mut arm, _) = can_link(clock.clone(), LinkFaults::clean(100), 1);
        ctrl.transmit(&frame(1)).unwrap();
        ctrl.transmit(&frame(2)).unwrap();
        assert!(matches!(arm.receive(), Err(nb::Error::WouldBlock)));
        clock.set(100);
        assert_eq!(arm.receive().unwrap().data(), &[1]);
        assert_eq!(arm.receive().unwrap().data(), &[2]);
        assert!(matches!(ctrl.receive(), Err(nb::Error::WouldBlock)));
    }

    #[test]
    fn faults_are_seeded() {
        let faults = LinkFaults { drop: 0.3, duplicate: 0.2, corrupt: 0.1, ..LinkFaults::clean(0) };
        let run = |seed| {
            let clock = SimClock::new();
            let (mut ctrl, mut arm, handle) = can_link(clock, faults, seed);
            for i in 0..100u8 {
                ctrl.transmit(&frame(i)).unwrap();
            }
            let (mut frames, mut errors) = (Vec::new(), 0u64);
            loop {
                match arm.receive() {
                    Ok(f) => frames.push(f.data()[0]),
                    Err(nb::Error::Other(_)) => errors += 1,
                    Err(nb::Error::WouldBlock) => break,
                }
            }
            (frames, errors, handle.stats(Direction::ToArm))
        };
        assert_eq!(run(7), run(7));
        let (frames, errors, stats) = run(7);
        assert_eq!(stats.frames, 100);
        assert!(stats.dropped > 10 && stats.duplicated > 5 && stats.corrupted > 2, "{stats:?}");
        assert_eq!(frames.len() as u64 + errors, 100 - stats.dropped + stats.duplicated);
        assert!(errors >= stats.corrupted);
    }
}
