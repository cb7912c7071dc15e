//! The actuator bus the driver owns: one trait, [`ActuatorBus`], and its two carriers.
//!
//! - [`CanBus`] over any [`embedded_can::nb::Can`] (SocketCAN through `socketcan` 4, an MCU's
//!   CAN peripheral, the simulator's in-process bus): the protocol's CAN mapping, three classic
//!   frames per actuator message (ISO-TP-style, `transgrasp_protocol::can`).
//! - [`SerialBus`] over any [`embedded_io::Read`] + [`embedded_io::Write`] +
//!   [`embedded_io::ReadReady`] port (a UART, a USB serial adapter, a pty, the simulator's
//!   byte pipe): the protocol's serial framing, COBS + CRC-16/MODBUS, 24 bytes per message
//!   (`transgrasp_protocol::jaco::serial`).
//!
//! Both never wait: [`ActuatorBus::send`] queues or writes at most one message,
//! [`ActuatorBus::receive`] reads only what is ready and does bounded work per call (at most
//! [`MAX_FRAMES_PER_RECEIVE`] CAN frames or [`MAX_READS_PER_RECEIVE`] reads), returning
//! `Ok(None)` when nothing complete is waiting. Time comes from the caller.
//!
//! Panic contract: nothing here panics, on any bytes or frames from the bus.

use core::fmt;

use embedded_can::nb::Can;
use embedded_can::{Frame, Id};
use embedded_io::{Read, ReadReady, Write};
use transgrasp_protocol::can::{
    ACTUATOR_FRAMES, ActuatorReceiver, CanEvent, Channel, DEFAULT_REASSEMBLY_TIMEOUT_US,
    encode_actuator,
};
use transgrasp_protocol::jaco::serial::{SERIAL_FRAME_LEN, SerialDecoder, encode_serial};
use transgrasp_protocol::jaco::{ActuatorRepr, Address};

use super::ErrorKind;

/// CAN frames the transmit queue of [`CanBus`] holds (eight actuator messages).
pub const CAN_TX_QUEUE: usize = 8 * ACTUATOR_FRAMES;

/// Reassembly slots of [`CanBus`]: one per actuator address (six joints, three fingers).
pub const CAN_RX_SLOTS: usize = 9;

/// Most CAN frames one [`ActuatorBus::receive`] call takes from the controller.
pub const MAX_FRAMES_PER_RECEIVE: usize = 16;

/// Most `read` calls one [`ActuatorBus::receive`] call makes on a serial port.
pub const MAX_READS_PER_RECEIVE: usize = 4;

/// Bytes read from a serial port at a time.
pub const SERIAL_READ_CHUNK: usize = 64;

/// A transport's own error, reduced to its standard kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransportError {
    /// A CAN controller error.
    Can(embedded_can::ErrorKind),
    /// A serial port error.
    Io(embedded_io::ErrorKind),
    /// A serial port accepted no bytes (`write` returned 0).
    WriteZero,
}

/// Why a bus operation did not move a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum BusError {
    /// The transmit path is full: the message was not sent (the driver's time-out retries it).
    TxFull,
    /// The transport failed.
    Transport(TransportError),
    /// Bytes or frames that do not form a valid actuator message: dropped.
    Malformed,
    /// A valid actuator message that is not from an actuator to the controller: dropped.
    Misrouted,
}

impl BusError {
    /// The shared error kind.
    pub fn kind(&self) -> ErrorKind {
        match self {
            BusError::TxFull => ErrorKind::Busy,
            BusError::Transport(_) => ErrorKind::Bus,
            BusError::Malformed | BusError::Misrouted => ErrorKind::Malformed,
        }
    }
}

impl fmt::Display for BusError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusError::TxFull => f.write_str("actuator bus transmit queue full"),
            BusError::Transport(TransportError::Can(k)) => write!(f, "CAN controller error: {k}"),
            BusError::Transport(TransportError::Io(k)) => write!(f, "serial port error: {k:?}"),
            BusError::Transport(TransportError::WriteZero) => {
                f.write_str("serial port accepted no bytes")
            }
            BusError::Malformed => f.write_str("malformed actuator message dropped"),
            BusError::Misrouted => f.write_str("actuator message not addressed to the controller"),
        }
    }
}

impl core::error::Error for BusError {}

/// What the driver needs from an actuator bus. Implementations never block.
pub trait ActuatorBus {
    /// Sends one message to an actuator at `now_us`.
    fn send(&mut self, message: &ActuatorRepr, now_us: u64) -> Result<(), BusError>;

    /// The next complete message from an actuator to the controller, if one is waiting.
    /// `Err(Malformed | Misrouted)` reports one dropped message: the caller may call again.
    fn receive(&mut self, now_us: u64) -> Result<Option<ActuatorRepr>, BusError>;
}

/// `true` for a message an actuator sends to the controller.
fn is_for_controller(repr: &ActuatorRepr) -> bool {
    repr.destination == Address::CONTROLLER && !repr.source.is_controller()
}

/// The last frame received on one identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct LastFrame {
    id: Id,
    len: usize,
    data: [u8; 8],
}

/// Drops a frame identical to the one received just before it on the same identifier.
///
/// On a CAN bus a frame can arrive twice (a transmitter that missed the acknowledgement of a
/// frame the receiver took sends it again). ISO-TP reassembly would take a repeated consecutive
/// frame as a sequence error and lose the message; a repeated first frame would restart it. No
/// legitimate stream repeats a frame back to back on one identifier (consecutive frames count
/// their sequence number, and a message's first frame follows the previous message's last
/// consecutive frame), so such a repeat is always a duplicate.
#[derive(Debug, Clone, Copy, Default)]
struct DuplicateFilter {
    last: [Option<LastFrame>; CAN_RX_SLOTS],
    next: usize,
}

impl DuplicateFilter {
    /// `true` when `frame` repeats the previous frame on its identifier.
    fn is_duplicate<F: Frame>(&mut self, frame: &F) -> bool {
        let data = frame.data();
        let mut copy = [0u8; 8];
        let len = data.len().min(8);
        if let (Some(dst), Some(src)) = (copy.get_mut(..len), data.get(..len)) {
            dst.copy_from_slice(src);
        }
        let this = LastFrame { id: frame.id(), len, data: copy };
        if let Some(slot) = self.last.iter_mut().find(|l| l.is_some_and(|l| l.id == this.id)) {
            let repeated = *slot == Some(this);
            *slot = Some(this);
            return repeated;
        }
        if let Some(slot) = self.last.get_mut(self.next) {
            *slot = Some(this);
        }
        self.next = (self.next + 1) % CAN_RX_SLOTS;
        false
    }
}

/// The actuator bus on classic CAN through the protocol's mapping.
///
/// Received frames that repeat the previous frame on their identifier are dropped as
/// duplicates before reassembly (see `DuplicateFilter` in the source).
#[derive(Debug)]
pub struct CanBus<C: Can> {
    can: C,
    rx: ActuatorReceiver<CAN_RX_SLOTS>,
    duplicates: DuplicateFilter,
    tx: [Option<C::Frame>; CAN_TX_QUEUE],
    tx_head: usize,
    tx_len: usize,
}

impl<C: Can> CanBus<C> {
    /// Wraps a CAN controller (reassembly time-out [`DEFAULT_REASSEMBLY_TIMEOUT_US`]).
    pub fn new(can: C) -> Self {
        Self::with_reassembly_timeout(can, DEFAULT_REASSEMBLY_TIMEOUT_US)
    }

    /// Wraps a CAN controller with a reassembly time-out between two frames (µs).
    pub fn with_reassembly_timeout(can: C, timeout_us: u64) -> Self {
        Self {
            can,
            rx: ActuatorReceiver::new(timeout_us),
            duplicates: DuplicateFilter::default(),
            tx: core::array::from_fn(|_| None),
            tx_head: 0,
            tx_len: 0,
        }
    }

    /// The controller.
    pub fn inner(&self) -> &C {
        &self.can
    }

    /// The controller, mutably.
    pub fn inner_mut(&mut self) -> &mut C {
        &mut self.can
    }

    /// Gives the controller back.
    pub fn into_inner(self) -> C {
        self.can
    }

    /// Frames waiting in the transmit queue.
    pub fn queued_frames(&self) -> usize {
        self.tx_len
    }

    fn slot(&mut self, i: usize) -> Option<&mut Option<C::Frame>> {
        self.tx.get_mut((self.tx_head + i) % CAN_TX_QUEUE)
    }

    fn push_back(&mut self, frame: C::Frame) -> bool {
        if self.tx_len >= CAN_TX_QUEUE {
            return false;
        }
        let len = self.tx_len;
        match self.slot(len) {
            Some(slot) => {
                *slot = Some(frame);
                self.tx_len += 1;
                true
            }
            None => false,
        }
    }

    fn push_front(&mut self, frame: C::Frame) -> bool {
        if self.tx_len >= CAN_TX_QUEUE {
            return false;
        }
        self.tx_head = (self.tx_head + CAN_TX_QUEUE - 1) % CAN_TX_QUEUE;
        self.tx_len += 1;
        match self.slot(0) {
            Some(slot) => {
                *slot = Some(frame);
                true
            }
            None => false,
        }
    }

    fn pop_front(&mut self) -> Option<C::Frame> {
        if self.tx_len == 0 {
            return None;
        }
        let frame = self.slot(0).and_then(Option::take);
        self.tx_head = (self.tx_head + 1) % CAN_TX_QUEUE;
        self.tx_len -= 1;
        frame
    }

    /// Hands queued frames to the controller until it is full (bounded by the queue length).
    fn flush(&mut self) -> Result<(), BusError> {
        for _ in 0..CAN_TX_QUEUE {
            let Some(frame) = self.pop_front() else { return Ok(()) };
            match self.can.transmit(&frame) {
                Ok(None) => {}
                Ok(Some(replaced)) => {
                    // A lower-priority frame left the controller's mailbox: send it again next.
                    // The queue just lost one frame, so there is room.
                    let _ = self.push_front(replaced);
                }
                Err(nb::Error::WouldBlock) => {
                    let _ = self.push_front(frame);
                    return Ok(());
                }
                Err(nb::Error::Other(e)) => {
                    let _ = self.push_front(frame);
                    return Err(BusError::Transport(TransportError::Can(
                        embedded_can::Error::kind(&e),
                    )));
                }
            }
        }
        Ok(())
    }
}

impl<C: Can> ActuatorBus for CanBus<C> {
    fn send(&mut self, message: &ActuatorRepr, _now_us: u64) -> Result<(), BusError> {
        let frames: [C::Frame; ACTUATOR_FRAMES] =
            encode_actuator(message).map_err(|_| BusError::Misrouted)?;
        let flushed = self.flush();
        if CAN_TX_QUEUE - self.tx_len < ACTUATOR_FRAMES {
            flushed?;
            return Err(BusError::TxFull);
        }
        for frame in frames {
            // Room for all three was checked above.
            let _ = self.push_back(frame);
        }
        flushed.and_then(|()| self.flush())
    }

    fn receive(&mut self, now_us: u64) -> Result<Option<ActuatorRepr>, BusError> {
        self.flush()?;
        self.rx.poll(now_us);
        for _ in 0..MAX_FRAMES_PER_RECEIVE {
            let frame = match self.can.receive() {
                Ok(frame) => frame,
                Err(nb::Error::WouldBlock) => return Ok(None),
                Err(nb::Error::Other(e)) => {
                    return Err(BusError::Transport(TransportError::Can(
                        embedded_can::Error::kind(&e),
                    )));
                }
            };
            if self.duplicates.is_duplicate(&frame) {
                continue;
            }
            match self.rx.push(&frame, now_us) {
                Ok(None) | Ok(Some(CanEvent::Heartbeat(_))) => {}
                Ok(Some(CanEvent::Message { channel, bytes })) => {
                    if matches!(channel, Channel::Request { .. }) {
                        return Err(BusError::Misrouted);
                    }
                    let repr =
                        ActuatorRepr::parse_bytes(&bytes).map_err(|_| BusError::Malformed)?;
                    if !channel.carries(&repr) || !is_for_controller(&repr) {
                        return Err(BusError::Misrouted);
                    }
                    return Ok(Some(repr));
                }
                Err(_) => return Err(BusError::Malformed),
            }
        }
        Ok(None)
    }
}

/// The actuator bus on a serial line through the protocol's COBS + CRC framing.
#[derive(Debug)]
pub struct SerialBus<T> {
    port: T,
    decoder: SerialDecoder,
    buf: [u8; SERIAL_READ_CHUNK],
    start: usize,
    end: usize,
}

impl<T: Read + Write + ReadReady> SerialBus<T> {
    /// Wraps a serial port.
    pub fn new(port: T) -> Self {
        Self { port, decoder: SerialDecoder::new(), buf: [0; SERIAL_READ_CHUNK], start: 0, end: 0 }
    }

    /// The port.
    pub fn inner(&self) -> &T {
        &self.port
    }

    /// The port, mutably.
    pub fn inner_mut(&mut self) -> &mut T {
        &mut self.port
    }

    /// Gives the port back.
    pub fn into_inner(self) -> T {
        self.port
    }

    /// Decodes buffered bytes until a frame ends.
    fn drain_buffer(&mut self) -> Option<Result<ActuatorRepr, BusError>> {
        while self.start < self.end {
            let byte = self.buf.get(self.start).copied().unwrap_or(0);
            self.start += 1;
            if let Some(done) = self.decoder.push(byte) {
                return Some(match done {
                    Ok(bytes) => match ActuatorRepr::parse_bytes(&bytes) {
                        Ok(repr) if is_for_controller(&repr) => Ok(repr),
                        Ok(_) => Err(BusError::Misrouted),
                        Err(_) => Err(BusError::Malformed),
                    },
                    Err(_) => Err(BusError::Malformed),
                });
            }
        }
        None
    }
}

fn io_error<E: embedded_io::Error>(e: E) -> BusError {
    BusError::Transport(TransportError::Io(e.kind()))
}

impl<T: Read + Write + ReadReady> ActuatorBus for SerialBus<T> {
    fn send(&mut self, message: &ActuatorRepr, _now_us: u64) -> Result<(), BusError> {
        if !message.source.is_controller() || message.destination.is_controller() {
            return Err(BusError::Misrouted);
        }
        let frame = encode_serial(&message.to_bytes());
        let mut written = 0;
        // Each successful write moves at least one byte, so 24 calls always suffice.
        for _ in 0..SERIAL_FRAME_LEN {
            let Some(rest) = frame.get(written..).filter(|r| !r.is_empty()) else { break };
            match self.port.write(rest) {
                Ok(0) => return Err(BusError::Transport(TransportError::WriteZero)),
                Ok(n) => written += n,
                Err(e) => return Err(io_error(e)),
            }
        }
        Ok(())
    }

    fn receive(&mut self, _now_us: u64) -> Result<Option<ActuatorRepr>, BusError> {
        for _ in 0..MAX_READS_PER_RECEIVE {
            if let Some(done) = self.drain_buffer() {
                return done.map(Some);
            }
            if !self.port.read_ready().map_err(io_error)? {
                return Ok(None);
            }
            let n = self.port.read(&mut self.buf).map_err(io_error)?;
            self.start = 0;
            self.end = n.min(SERIAL_READ_CHUNK);
            if n == 0 {
                return Ok(None);
            }
        }
        self.drain_buffer().transpose()
    }
}
