//! Actuator messages on classic CAN (11-bit identifiers, 8 data bytes), over `embedded-can` 0.4.
//!
//! Why classic CAN with ISO-TP-style segmentation rather than CAN FD: the `embedded-can` 0.4
//! `Frame` trait (which `socketcan` 4, the MCU HALs and our simulated bus implement) carries at
//! most 8 data bytes; most USB-CAN adapters on arm computers (slcan/CANable, gs_usb clones, the
//! older PEAK and Kvaser devices) and most MCU CAN peripherals (bxCAN on STM32F4) are classic
//! only. A 20-byte message costs three frames (FF + 2 CF, [`isotp`]), about 0.4 ms at 1 Mbit/s:
//! still > 2,000 messages per second, above the 300-500 Hz the JACO bus reaches.
//!
//! Identifiers (CANopen-like, by the actuator's bus address `a`, see [`Channel`]):
//!
//! | id | from | to | carries |
//! | --- | --- | --- | --- |
//! | `0x080 + a` | actuator `a` | controller | error reports (command 0x0030), highest priority |
//! | `0x580 + a` | actuator `a` | controller | every other reply |
//! | `0x600 + a` | controller | actuator `a` | every command to `a` |
//! | `0x700 + a` | node `a` (controller `0x00` too) | all | heartbeat: 1 byte NMT state |
//!
//! Every sender uses its own identifiers, so the three frames of two messages from different
//! actuators may interleave on the bus; the receiver reassembles per identifier.
//!
//! Panic contract: nothing here panics, on any input.

pub mod isotp;

use core::fmt;

use embedded_can::{ExtendedId, Frame, Id, StandardId};

use crate::jaco::{ActuatorRepr, Address, Command, MESSAGE_LEN};
use crate::wire_enum::wire_enum;
use isotp::{IsoTpError, Reassembler};

/// Base id of error reports from actuators.
pub const ERROR_REPORT_BASE: u16 = 0x080;
/// Base id of replies from actuators.
pub const REPLY_BASE: u16 = 0x580;
/// Base id of commands to actuators.
pub const REQUEST_BASE: u16 = 0x600;
/// Base id of heartbeats.
pub const HEARTBEAT_BASE: u16 = 0x700;

/// CAN frames per actuator message.
pub const ACTUATOR_FRAMES: usize = isotp::frame_count(MESSAGE_LEN);

const _: () = assert!(ACTUATOR_FRAMES == 3);

/// Default reassembly time-out between two frames of one message (µs). The three frames of a
/// message leave back to back; 5 ms absorbs USB-CAN adapters that batch frames per USB frame.
pub const DEFAULT_REASSEMBLY_TIMEOUT_US: u64 = 5_000;

/// What an identifier carries, and for whom.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    /// Controller to actuator `to`.
    Request {
        /// The actuator.
        to: Address,
    },
    /// Actuator `from` to the controller.
    Reply {
        /// The actuator.
        from: Address,
    },
    /// Actuator `from` to the controller: an error report.
    ErrorReport {
        /// The actuator.
        from: Address,
    },
    /// Heartbeat of `node`.
    Heartbeat {
        /// The node.
        node: Address,
    },
}

impl Channel {
    /// The 11-bit identifier.
    pub fn id(self) -> StandardId {
        let raw = match self {
            Channel::Request { to } => REQUEST_BASE + u16::from(to.raw()),
            Channel::Reply { from } => REPLY_BASE + u16::from(from.raw()),
            Channel::ErrorReport { from } => ERROR_REPORT_BASE + u16::from(from.raw()),
            Channel::Heartbeat { node } => HEARTBEAT_BASE + u16::from(node.raw()),
        };
        // Bases + 0x18 are at most 0x718, inside 11 bits.
        StandardId::new(raw).unwrap_or(StandardId::MAX)
    }

    /// The channel of an identifier, if it is one of ours.
    pub fn from_id(id: Id) -> Option<Channel> {
        let Id::Standard(id) = id else { return None };
        let raw = id.as_raw();
        let base = raw & !0x7F;
        let address = Address::new(u8::try_from(raw & 0x7F).ok()?)?;
        match base {
            ERROR_REPORT_BASE if !address.is_controller() => {
                Some(Channel::ErrorReport { from: address })
            }
            REPLY_BASE if !address.is_controller() => Some(Channel::Reply { from: address }),
            REQUEST_BASE if !address.is_controller() => Some(Channel::Request { to: address }),
            HEARTBEAT_BASE => Some(Channel::Heartbeat { node: address }),
            _ => None,
        }
    }

    /// The channel an actuator message travels on: controller to actuator, or actuator to
    /// controller (error reports apart).
    pub fn for_message(repr: &ActuatorRepr) -> Result<Channel, CanError> {
        match (repr.source.is_controller(), repr.destination.is_controller()) {
            (true, false) => Ok(Channel::Request { to: repr.destination }),
            (false, true) if repr.command() == Command::ReportError => {
                Ok(Channel::ErrorReport { from: repr.source })
            }
            (false, true) => Ok(Channel::Reply { from: repr.source }),
            _ => Err(CanError::Unroutable),
        }
    }

    /// `true` when a message with these addresses may travel on this channel.
    pub fn carries(self, repr: &ActuatorRepr) -> bool {
        Channel::for_message(repr) == Ok(self)
    }
}

/// Why a CAN frame could not be built or understood.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum CanError {
    /// An identifier outside the mapping (or an extended one).
    UnknownId(Id),
    /// A remote (RTR) frame: not used.
    Remote,
    /// Segmentation or reassembly failed.
    IsoTp(IsoTpError),
    /// A reassembled message that is not 20 bytes long.
    Length {
        /// Its length.
        len: usize,
    },
    /// An actuator message between two actuators, or from the controller to itself.
    Unroutable,
    /// A heartbeat frame that is not exactly one byte.
    BadHeartbeat,
    /// The frame type refused the data (`Frame::new` returned `None`).
    FrameRefused,
}

impl fmt::Display for CanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CanError::UnknownId(Id::Standard(id)) => {
                write!(f, "CAN id {:#05x} is not in the actuator mapping", id.as_raw())
            }
            CanError::UnknownId(Id::Extended(id)) => {
                write!(f, "extended CAN id {:#010x} is not used", id.as_raw())
            }
            CanError::Remote => f.write_str("remote (RTR) CAN frames are not used"),
            CanError::IsoTp(e) => write!(f, "{e}"),
            CanError::Length { len } => {
                write!(f, "reassembled actuator message is {len} bytes, expected {MESSAGE_LEN}")
            }
            CanError::Unroutable => {
                f.write_str("actuator message must go between the controller and an actuator")
            }
            CanError::BadHeartbeat => f.write_str("heartbeat frame must carry exactly one byte"),
            CanError::FrameRefused => f.write_str("the CAN frame type refused 8 data bytes"),
        }
    }
}

impl core::error::Error for CanError {}

impl From<IsoTpError> for CanError {
    fn from(e: IsoTpError) -> Self {
        CanError::IsoTp(e)
    }
}

/// The three frames of an actuator message, in sending order.
pub fn encode_actuator<F: Frame>(repr: &ActuatorRepr) -> Result<[F; ACTUATOR_FRAMES], CanError> {
    encode_actuator_bytes(Channel::for_message(repr)?, &repr.to_bytes())
}

/// The three frames of 20 message bytes on `channel`.
pub fn encode_actuator_bytes<F: Frame>(
    channel: Channel,
    message: &[u8; MESSAGE_LEN],
) -> Result<[F; ACTUATOR_FRAMES], CanError> {
    let id = channel.id();
    let mut segments = isotp::segment(message)?;
    let mut next = || -> Result<F, CanError> {
        let data = segments.next().ok_or(CanError::Length { len: MESSAGE_LEN })?;
        F::new(id, data.as_slice()).ok_or(CanError::FrameRefused)
    };
    Ok([next()?, next()?, next()?])
}

wire_enum! {
    /// CANopen NMT states as sent in heartbeats.
    pub enum NmtState(u8) {
        /// Just booted.
        BootUp = 0x00,
        /// Stopped: no commands executed.
        Stopped = 0x04,
        /// Operational: servo running.
        Operational = 0x05,
        /// Pre-operational: configured, servo stopped.
        PreOperational = 0x7F,
    }
}

/// A heartbeat: id `0x700 + node`, one data byte, the NMT state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Heartbeat {
    /// The sending node.
    pub node: Address,
    /// Its state.
    pub state: NmtState,
}

impl Heartbeat {
    /// The frame.
    pub fn to_frame<F: Frame>(&self) -> Result<F, CanError> {
        F::new(Channel::Heartbeat { node: self.node }.id(), &[u8::from(self.state)])
            .ok_or(CanError::FrameRefused)
    }
}

/// What a received frame completed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CanEvent {
    /// An actuator message (20 bytes, not yet parsed) and the channel it came on.
    Message {
        /// The channel.
        channel: Channel,
        /// The message bytes: parse with [`ActuatorRepr::parse_bytes`] and check
        /// [`Channel::carries`].
        bytes: [u8; MESSAGE_LEN],
    },
    /// A heartbeat.
    Heartbeat(Heartbeat),
}

/// Receives actuator messages and heartbeats from CAN frames, from up to `SLOTS` senders whose
/// messages interleave (the controller needs one per actuator; an actuator needs one).
#[derive(Debug, Clone)]
pub struct ActuatorReceiver<const SLOTS: usize> {
    reassembler: Reassembler<SLOTS, MESSAGE_LEN>,
}

impl<const SLOTS: usize> ActuatorReceiver<SLOTS> {
    /// A receiver with a reassembly time-out of `timeout_us` between two frames.
    pub const fn new(timeout_us: u64) -> Self {
        Self { reassembler: Reassembler::new(timeout_us) }
    }

    /// Partial messages in progress.
    pub fn in_progress(&self) -> usize {
        self.reassembler.in_progress()
    }

    /// Drops partial messages that timed out at `now_us`; returns how many.
    pub fn poll(&mut self, now_us: u64) -> usize {
        self.reassembler.poll(now_us)
    }

    /// Takes one frame received at `now_us`.
    pub fn push<F: Frame>(&mut self, frame: &F, now_us: u64) -> Result<Option<CanEvent>, CanError> {
        if frame.is_remote_frame() {
            return Err(CanError::Remote);
        }
        let id = frame.id();
        let channel = Channel::from_id(id).ok_or(CanError::UnknownId(id))?;
        if let Channel::Heartbeat { node } = channel {
            let [state] = frame.data() else { return Err(CanError::BadHeartbeat) };
            return Ok(Some(CanEvent::Heartbeat(Heartbeat {
                node,
                state: NmtState::from(*state),
            })));
        }
        let key = u32::from(channel.id().as_raw());
        let Some(done) = self.reassembler.push(key, frame.data(), now_us)? else {
            return Ok(None);
        };
        let bytes = done
            .as_slice()
            .try_into()
            .map_err(|_| CanError::Length { len: done.as_slice().len() })?;
        Ok(Some(CanEvent::Message { channel, bytes }))
    }
}

/// A plain classic CAN frame implementing [`embedded_can::Frame`], for in-process buses, tests
/// and fuzzing (`socketcan::CanFrame` and MCU HAL frames work the same way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: Id,
    remote: bool,
    dlc: u8,
    data: [u8; 8],
}

impl Frame for CanFrame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        let mut bytes = [0u8; 8];
        bytes.get_mut(..data.len())?.copy_from_slice(data);
        Some(CanFrame { id: id.into(), remote: false, dlc: data.len() as u8, data: bytes })
    }

    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        if dlc > 8 {
            return None;
        }
        Some(CanFrame { id: id.into(), remote: true, dlc: dlc as u8, data: [0; 8] })
    }

    fn is_extended(&self) -> bool {
        matches!(self.id, Id::Extended(_))
    }

    fn is_remote_frame(&self) -> bool {
        self.remote
    }

    fn id(&self) -> Id {
        self.id
    }

    fn dlc(&self) -> usize {
        usize::from(self.dlc)
    }

    fn data(&self) -> &[u8] {
        if self.remote { &[] } else { self.data.get(..usize::from(self.dlc)).unwrap_or(&self.data) }
    }
}

impl CanFrame {
    /// A data frame from a raw identifier (`extended` selects 29 bits); `None` when the id or
    /// the data length is out of range.
    pub fn from_raw(raw_id: u32, extended: bool, data: &[u8]) -> Option<Self> {
        let id: Id = if extended {
            ExtendedId::new(raw_id)?.into()
        } else {
            StandardId::new(u16::try_from(raw_id).ok()?)?.into()
        };
        <CanFrame as Frame>::new(id, data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::jaco::{ErrorCode, Payload};

    const TIMEOUT_US: u64 = 1_000;

    #[test]
    fn ids_map_both_ways() {
        for address in Address::ALL {
            let hb = Channel::Heartbeat { node: address };
            assert_eq!(Channel::from_id(hb.id().into()), Some(hb));
            if address.is_controller() {
                continue;
            }
            for ch in [
                Channel::Request { to: address },
                Channel::Reply { from: address },
                Channel::ErrorReport { from: address },
            ] {
                assert_eq!(Channel::from_id(ch.id().into()), Some(ch));
            }
        }
        assert_eq!(Channel::Request { to: Address::finger(0).unwrap() }.id().as_raw(), 0x616);
        assert_eq!(Channel::Heartbeat { node: Address::CONTROLLER }.id().as_raw(), 0x700);
        assert_eq!(Channel::from_id(StandardId::new(0x600).unwrap().into()), None);
        assert_eq!(Channel::from_id(StandardId::new(0x123).unwrap().into()), None);
        assert_eq!(Channel::from_id(ExtendedId::new(0x616).unwrap().into()), None);
    }

    #[test]
    fn messages_round_trip_through_frames() {
        let repr = ActuatorRepr {
            source: Address::finger(1).unwrap(),
            destination: Address::CONTROLLER,
            payload: Payload::ReportError { code: ErrorCode::Current },
        };
        let frames: [CanFrame; 3] = encode_actuator(&repr).unwrap();
        assert!(frames.iter().all(|f| f.id() == Id::Standard(StandardId::new(0x097).unwrap())));
        let mut rx = ActuatorReceiver::<4>::new(TIMEOUT_US);
        assert_eq!(rx.push(&frames[0], 0), Ok(None));
        assert_eq!(rx.push(&frames[1], 0), Ok(None));
        let Some(CanEvent::Message { channel, bytes }) = rx.push(&frames[2], 0).unwrap() else {
            panic!("no message");
        };
        assert_eq!(channel, Channel::ErrorReport { from: repr.source });
        let parsed = ActuatorRepr::parse_bytes(&bytes).unwrap();
        assert_eq!(parsed, repr);
        assert!(channel.carries(&parsed));
    }

    #[test]
    fn heartbeats_and_bad_frames() {
        let hb = Heartbeat { node: Address::joint(0).unwrap(), state: NmtState::Operational };
        let frame: CanFrame = hb.to_frame().unwrap();
        assert_eq!(frame.data(), &[0x05]);
        let mut rx = ActuatorReceiver::<1>::new(TIMEOUT_US);
        assert_eq!(rx.push(&frame, 0), Ok(Some(CanEvent::Heartbeat(hb))));
        let two = CanFrame::from_raw(0x710, false, &[5, 5]).unwrap();
        assert_eq!(rx.push(&two, 0), Err(CanError::BadHeartbeat));
        let rtr = <CanFrame as Frame>::new_remote(StandardId::new(0x616).unwrap(), 8).unwrap();
        assert_eq!(rx.push(&rtr, 0), Err(CanError::Remote));
        let sf = CanFrame::from_raw(0x616, false, &[0x03, 1, 2, 3]).unwrap();
        assert_eq!(rx.push(&sf, 0), Err(CanError::Length { len: 3 }));
        let unroutable = ActuatorRepr {
            source: Address::joint(0).unwrap(),
            destination: Address::joint(1).unwrap(),
            payload: Payload::StartServo,
        };
        assert_eq!(encode_actuator::<CanFrame>(&unroutable).err(), Some(CanError::Unroutable));
        assert!(CanFrame::from_raw(0x800, false, &[]).is_none());
        assert!(CanFrame::from_raw(0, false, &[0; 9]).is_none());
    }
}
