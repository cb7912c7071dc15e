//! The Kinova JACO2 actuator message: 20 bytes, little-endian (PROTOCOLS.md).
//!
//! | bytes | field |
//! | --- | --- |
//! | 0-1 | command (`u16`) |
//! | 2 | source address |
//! | 3 | destination address |
//! | 4-19 | payload: 4 words, read as `f32`, `u32` or bytes depending on the command |
//!
//! Two levels, as in smoltcp: [`ActuatorMessage`] is a zero-copy view over any byte buffer
//! (field ranges in [`field`]), and [`ActuatorRepr`] is the checked, typed form with
//! [`parse`](ActuatorRepr::parse), [`emit`](ActuatorRepr::emit) and
//! [`buffer_len`](ActuatorRepr::buffer_len). Commands and error codes keep unknown values.
//! Carriage over a serial line is in [`serial`]; over CAN in [`crate::can`].
//!
//! Panic contract: nothing in this module panics. A view can only be built over a buffer of at
//! least [`MESSAGE_LEN`] bytes ([`ActuatorMessage::new_checked`]); its accessors never index out
//! of bounds (a buffer whose `AsRef` later shrinks reads as zeros and ignores writes).

pub mod serial;

use core::fmt;

use crate::wire_enum::wire_enum;

/// Length of an actuator message.
pub const MESSAGE_LEN: usize = 20;

/// Length of its payload.
pub const PAYLOAD_LEN: usize = 16;

/// Byte ranges of the fields.
pub mod field {
    use core::ops::Range;

    /// Command, `u16` little-endian.
    pub const COMMAND: Range<usize> = 0..2;
    /// Source address.
    pub const SOURCE: usize = 2;
    /// Destination address.
    pub const DESTINATION: usize = 3;
    /// Payload: 16 bytes.
    pub const PAYLOAD: Range<usize> = 4..20;

    /// Payload word `i` (0..4), 4 bytes little-endian.
    pub const fn word(i: usize) -> Range<usize> {
        PAYLOAD.start + 4 * i..PAYLOAD.start + 4 * i + 4
    }
}

wire_enum! {
    /// The command of an actuator message (PROTOCOLS.md).
    pub enum Command(u16) {
        /// Bus initialisation: assign an address (payload word 0: the address).
        SetAddress = 0x0000,
        /// Ask for the actual position.
        GetActualPosition = 0x0001,
        /// Reply: current (A), position, speed, torque (N m).
        ActualPosition = 0x0002,
        /// Start the servo loop.
        StartServo = 0x0003,
        /// Stop the servo loop.
        StopServo = 0x0004,
        /// Position command: target in `f32` words 0 and 1, both equal.
        PositionCommand = 0x0010,
        /// Reply to a position command: current, position, speed, torque.
        PositionReply = 0x0011,
        /// Position command asking for all values.
        PositionCommandAll = 0x0014,
        /// First reply to [`Command::PositionCommandAll`].
        AllValues1 = 0x0015,
        /// Second reply to [`Command::PositionCommandAll`].
        AllValues2 = 0x0016,
        /// Third reply to [`Command::PositionCommandAll`].
        AllValues3 = 0x0017,
        /// Position limits.
        PositionLimits = 0x0021,
        /// Error report: `u32` word 1 is the [`ErrorCode`].
        ReportError = 0x0030,
        /// Clear a fault: `u32` word 1 is the code, 0 clears all.
        ClearFault = 0x0033,
        /// Refused (payload word 0: the refused command).
        Nack = 0x003E,
        /// Accepted (payload word 0: the accepted command).
        Ack = 0x003F,
    }
}

wire_enum! {
    /// Actuator error codes (`u32` word 1 of [`Command::ReportError`]).
    pub enum ErrorCode(u32) {
        /// No error (in [`Command::ClearFault`]: clear all).
        None = 0,
        /// The first temperature error (public sources do not say which sensor).
        Temperature1 = 1,
        /// The second temperature error.
        Temperature2 = 2,
        /// Velocity.
        Velocity = 3,
        /// Position limit.
        PositionLimit = 4,
        /// Absolute position.
        AbsolutePosition = 5,
        /// Relative position.
        RelativePosition = 6,
        /// Command.
        Command = 7,
        /// Current.
        Current = 8,
        /// Torque.
        Torque = 9,
    }
}

/// An address on the actuator bus: the controller (`0x00`), a joint (`0x10..=0x15`, base to
/// wrist) or a finger (`0x16..=0x18`). Built only through checked constructors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Address(u8);

impl Address {
    /// The controller: the onboard core.
    pub const CONTROLLER: Address = Address(0x00);
    /// First joint address.
    pub const FIRST_JOINT: u8 = 0x10;
    /// Joints on the bus.
    pub const JOINTS: u8 = 6;
    /// First finger address.
    pub const FIRST_FINGER: u8 = 0x16;
    /// Fingers the bus can address.
    pub const FINGERS: u8 = 3;

    /// Every valid address, in order.
    pub const ALL: [Address; 10] = [
        Address(0x00),
        Address(0x10),
        Address(0x11),
        Address(0x12),
        Address(0x13),
        Address(0x14),
        Address(0x15),
        Address(0x16),
        Address(0x17),
        Address(0x18),
    ];

    /// `Some` for a valid bus address.
    pub const fn new(raw: u8) -> Option<Address> {
        match raw {
            0x00 | 0x10..=0x18 => Some(Address(raw)),
            _ => None,
        }
    }

    /// Joint `index` (0 = base .. 5 = wrist).
    pub const fn joint(index: u8) -> Option<Address> {
        if index < Self::JOINTS { Some(Address(Self::FIRST_JOINT + index)) } else { None }
    }

    /// Finger `index` (0..3).
    pub const fn finger(index: u8) -> Option<Address> {
        if index < Self::FINGERS { Some(Address(Self::FIRST_FINGER + index)) } else { None }
    }

    /// The raw address byte.
    pub const fn raw(self) -> u8 {
        self.0
    }

    /// `true` for the controller.
    pub const fn is_controller(self) -> bool {
        self.0 == 0
    }

    /// The joint index, if this is a joint.
    pub const fn joint_index(self) -> Option<u8> {
        match self.0 {
            0x10..=0x15 => Some(self.0 - Self::FIRST_JOINT),
            _ => None,
        }
    }

    /// The finger index, if this is a finger.
    pub const fn finger_index(self) -> Option<u8> {
        match self.0 {
            0x16..=0x18 => Some(self.0 - Self::FIRST_FINGER),
            _ => None,
        }
    }
}

impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#04x}", self.0)
    }
}

/// A finger position in bus units: 0 is open, 6800 is closed (80 degrees of rotation of the
/// driven proximal joint; KINOVA.md). `angle (deg) = units * 80 / 6800`.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
pub struct FingerPosition(pub f32);

impl FingerPosition {
    /// Fully open.
    pub const OPEN: FingerPosition = FingerPosition(0.0);
    /// Fully closed.
    pub const CLOSED: FingerPosition = FingerPosition(Self::CLOSED_UNITS);
    /// Units at the closed end.
    pub const CLOSED_UNITS: f32 = 6800.0;
    /// Degrees at the closed end.
    pub const CLOSED_DEGREES: f32 = 80.0;

    /// From bus units.
    pub const fn from_units(units: f32) -> Self {
        FingerPosition(units)
    }

    /// From degrees of finger rotation.
    pub fn from_degrees(degrees: f32) -> Self {
        FingerPosition(degrees * (Self::CLOSED_UNITS / Self::CLOSED_DEGREES))
    }

    /// From radians of finger rotation.
    pub fn from_radians(radians: f32) -> Self {
        Self::from_degrees(radians.to_degrees())
    }

    /// Bus units.
    pub const fn units(self) -> f32 {
        self.0
    }

    /// Degrees of finger rotation.
    pub fn degrees(self) -> f32 {
        self.0 * (Self::CLOSED_DEGREES / Self::CLOSED_UNITS)
    }

    /// Radians of finger rotation.
    pub fn radians(self) -> f32 {
        self.degrees().to_radians()
    }

    /// Clamped into `OPEN..=CLOSED` (NaN becomes `OPEN`).
    pub fn clamped(self) -> Self {
        if self.0.is_nan() {
            Self::OPEN
        } else {
            FingerPosition(self.0.clamp(0.0, Self::CLOSED_UNITS))
        }
    }
}

/// Why bytes are not a valid actuator message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ParseError {
    /// The buffer is shorter than [`MESSAGE_LEN`].
    Truncated {
        /// Its length.
        len: usize,
    },
    /// The source byte is not a bus address.
    BadSource(u8),
    /// The destination byte is not a bus address.
    BadDestination(u8),
    /// A position command whose words 0 and 1 differ.
    InconsistentTarget,
    /// A typed value is NaN or infinite.
    NonFinite,
    /// An address, command or code word holds bits beyond its range.
    BadWord,
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParseError::Truncated { len } => {
                write!(f, "actuator message is {len} bytes, needs {MESSAGE_LEN}")
            }
            ParseError::BadSource(a) => write!(f, "source {a:#04x} is not a bus address"),
            ParseError::BadDestination(a) => write!(f, "destination {a:#04x} is not a bus address"),
            ParseError::InconsistentTarget => {
                f.write_str("position command words 0 and 1 must be equal")
            }
            ParseError::NonFinite => f.write_str("actuator message holds a NaN or infinite value"),
            ParseError::BadWord => f.write_str("actuator payload word out of range"),
        }
    }
}

impl core::error::Error for ParseError {}

/// A zero-copy view of an actuator message over a buffer of at least 20 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActuatorMessage<T: AsRef<[u8]>> {
    buffer: T,
}

fn read<const K: usize>(buf: &[u8], at: usize) -> [u8; K] {
    buf.get(at..at + K).and_then(|s| <[u8; K]>::try_from(s).ok()).unwrap_or([0; K])
}

impl<T: AsRef<[u8]>> ActuatorMessage<T> {
    /// Wraps `buffer`, checking that it holds a whole message.
    pub fn new_checked(buffer: T) -> Result<Self, ParseError> {
        let len = buffer.as_ref().len();
        if len < MESSAGE_LEN { Err(ParseError::Truncated { len }) } else { Ok(Self { buffer }) }
    }

    /// The wrapped buffer.
    pub fn into_inner(self) -> T {
        self.buffer
    }

    /// The message's 20 bytes.
    pub fn as_bytes(&self) -> &[u8] {
        let buf = self.buffer.as_ref();
        buf.get(..MESSAGE_LEN).unwrap_or(buf)
    }

    /// The raw command number.
    pub fn raw_command(&self) -> u16 {
        u16::from_le_bytes(read(self.buffer.as_ref(), field::COMMAND.start))
    }

    /// The command.
    pub fn command(&self) -> Command {
        Command::from(self.raw_command())
    }

    /// The raw source address byte.
    pub fn source(&self) -> u8 {
        read::<1>(self.buffer.as_ref(), field::SOURCE)[0]
    }

    /// The raw destination address byte.
    pub fn destination(&self) -> u8 {
        read::<1>(self.buffer.as_ref(), field::DESTINATION)[0]
    }

    /// The 16 payload bytes.
    pub fn payload(&self) -> [u8; PAYLOAD_LEN] {
        read(self.buffer.as_ref(), field::PAYLOAD.start)
    }

    /// Payload word `i` as `u32` (`None` for `i >= 4`).
    pub fn word_u32(&self, i: usize) -> Option<u32> {
        (i < 4).then(|| u32::from_le_bytes(read(self.buffer.as_ref(), field::word(i).start)))
    }

    /// Payload word `i` as `f32` (`None` for `i >= 4`).
    pub fn word_f32(&self, i: usize) -> Option<f32> {
        self.word_u32(i).map(f32::from_bits)
    }
}

fn write(buf: &mut [u8], at: usize, bytes: &[u8]) {
    if let Some(dst) = buf.get_mut(at..at + bytes.len()) {
        dst.copy_from_slice(bytes);
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> ActuatorMessage<T> {
    /// Sets the command.
    pub fn set_command(&mut self, command: Command) {
        write(self.buffer.as_mut(), field::COMMAND.start, &u16::from(command).to_le_bytes());
    }

    /// Sets the source address.
    pub fn set_source(&mut self, address: Address) {
        write(self.buffer.as_mut(), field::SOURCE, &[address.raw()]);
    }

    /// Sets the destination address.
    pub fn set_destination(&mut self, address: Address) {
        write(self.buffer.as_mut(), field::DESTINATION, &[address.raw()]);
    }

    /// Sets the 16 payload bytes.
    pub fn set_payload(&mut self, payload: &[u8; PAYLOAD_LEN]) {
        write(self.buffer.as_mut(), field::PAYLOAD.start, payload);
    }

    /// Sets payload word `i` (ignored for `i >= 4`).
    pub fn set_word_u32(&mut self, i: usize, value: u32) {
        if i < 4 {
            write(self.buffer.as_mut(), field::word(i).start, &value.to_le_bytes());
        }
    }

    /// Sets payload word `i` as `f32` (ignored for `i >= 4`).
    pub fn set_word_f32(&mut self, i: usize, value: f32) {
        self.set_word_u32(i, value.to_bits());
    }
}

/// What an actuator reports about itself (commands 0x0002 and 0x0011): payload words 0-3.
///
/// Joints: position in degrees, speed in degrees per second. Fingers: position in
/// [`FingerPosition`] units, speed in units per second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorState {
    /// Motor current (A), word 0.
    pub current: f32,
    /// Position, word 1.
    pub position: f32,
    /// Speed, word 2.
    pub speed: f32,
    /// Torque (N m), word 3.
    pub torque: f32,
}

/// The typed payload of an actuator message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Payload {
    /// 0x0000: assign `address` (word 0) to the actuator.
    SetAddress {
        /// The address assigned.
        address: Address,
    },
    /// 0x0001: no payload.
    GetActualPosition,
    /// 0x0002: the actual state.
    ActualPosition(ActuatorState),
    /// 0x0003: no payload.
    StartServo,
    /// 0x0004: no payload.
    StopServo,
    /// 0x0010: move to `target` (joints: degrees; fingers: [`FingerPosition`] units).
    PositionCommand {
        /// Target position (words 0 and 1).
        target: f32,
    },
    /// 0x0011: the state after a position command.
    PositionReply(ActuatorState),
    /// 0x0014: move to `target` and answer with all values (0x0015-0x0017).
    PositionCommandAll {
        /// Target position (words 0 and 1).
        target: f32,
    },
    /// 0x0030: the actuator reports `code` (word 1).
    ReportError {
        /// The error.
        code: ErrorCode,
    },
    /// 0x0033: clear `code` (word 1; [`ErrorCode::None`] clears all).
    ClearFault {
        /// The fault to clear.
        code: ErrorCode,
    },
    /// 0x003E: `command` (word 0) was refused.
    Nack {
        /// The refused command.
        command: Command,
    },
    /// 0x003F: `command` (word 0) was accepted.
    Ack {
        /// The accepted command.
        command: Command,
    },
    /// Any command without a typed payload here (0x0015-0x0017, 0x0021, unknown commands),
    /// with its raw payload. Must not carry a command that has a typed variant.
    Other {
        /// The command.
        command: Command,
        /// The 16 payload bytes, as received.
        data: [u8; PAYLOAD_LEN],
    },
}

impl Payload {
    /// The command this payload belongs to.
    pub fn command(&self) -> Command {
        match self {
            Payload::SetAddress { .. } => Command::SetAddress,
            Payload::GetActualPosition => Command::GetActualPosition,
            Payload::ActualPosition(_) => Command::ActualPosition,
            Payload::StartServo => Command::StartServo,
            Payload::StopServo => Command::StopServo,
            Payload::PositionCommand { .. } => Command::PositionCommand,
            Payload::PositionReply(_) => Command::PositionReply,
            Payload::PositionCommandAll { .. } => Command::PositionCommandAll,
            Payload::ReportError { .. } => Command::ReportError,
            Payload::ClearFault { .. } => Command::ClearFault,
            Payload::Nack { .. } => Command::Nack,
            Payload::Ack { .. } => Command::Ack,
            Payload::Other { command, .. } => *command,
        }
    }
}

/// The checked form of an actuator message.
///
/// `parse` accepts any reserved (unused) payload bytes and ignores them; `emit` writes them as
/// zeros. So `parse(emit(r)) == r` always, and `emit(parse(b)) == b` when `b`'s reserved bytes
/// are zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorRepr {
    /// Sender.
    pub source: Address,
    /// Receiver.
    pub destination: Address,
    /// Command and payload.
    pub payload: Payload,
}

fn finite(v: f32) -> Result<f32, ParseError> {
    if v.is_finite() { Ok(v) } else { Err(ParseError::NonFinite) }
}

impl ActuatorRepr {
    /// Parses a view.
    pub fn parse<T: AsRef<[u8]>>(message: &ActuatorMessage<T>) -> Result<Self, ParseError> {
        let source =
            Address::new(message.source()).ok_or(ParseError::BadSource(message.source()))?;
        let destination = Address::new(message.destination())
            .ok_or(ParseError::BadDestination(message.destination()))?;
        let word = |i| message.word_u32(i).unwrap_or(0);
        let f = |i| f32::from_bits(word(i));
        let state = || -> Result<ActuatorState, ParseError> {
            Ok(ActuatorState {
                current: finite(f(0))?,
                position: finite(f(1))?,
                speed: finite(f(2))?,
                torque: finite(f(3))?,
            })
        };
        let target = || -> Result<f32, ParseError> {
            if word(0) != word(1) {
                return Err(ParseError::InconsistentTarget);
            }
            finite(f(0))
        };
        let command_word = || -> Result<Command, ParseError> {
            u16::try_from(word(0)).map(Command::from).map_err(|_| ParseError::BadWord)
        };
        let command = message.command();
        let payload = match command {
            Command::SetAddress => {
                let raw = u8::try_from(word(0)).map_err(|_| ParseError::BadWord)?;
                Payload::SetAddress { address: Address::new(raw).ok_or(ParseError::BadWord)? }
            }
            Command::GetActualPosition => Payload::GetActualPosition,
            Command::ActualPosition => Payload::ActualPosition(state()?),
            Command::StartServo => Payload::StartServo,
            Command::StopServo => Payload::StopServo,
            Command::PositionCommand => Payload::PositionCommand { target: target()? },
            Command::PositionReply => Payload::PositionReply(state()?),
            Command::PositionCommandAll => Payload::PositionCommandAll { target: target()? },
            Command::ReportError => Payload::ReportError { code: ErrorCode::from(word(1)) },
            Command::ClearFault => Payload::ClearFault { code: ErrorCode::from(word(1)) },
            Command::Nack => Payload::Nack { command: command_word()? },
            Command::Ack => Payload::Ack { command: command_word()? },
            Command::AllValues1
            | Command::AllValues2
            | Command::AllValues3
            | Command::PositionLimits
            | Command::Unknown(_) => Payload::Other { command, data: message.payload() },
        };
        Ok(ActuatorRepr { source, destination, payload })
    }

    /// Parses 20 (or more) bytes.
    pub fn parse_bytes(bytes: &[u8]) -> Result<Self, ParseError> {
        Self::parse(&ActuatorMessage::new_checked(bytes)?)
    }

    /// Bytes [`emit`](Self::emit) writes: always [`MESSAGE_LEN`].
    pub const fn buffer_len(&self) -> usize {
        MESSAGE_LEN
    }

    /// The command.
    pub fn command(&self) -> Command {
        self.payload.command()
    }

    /// Writes the message into a view (all 20 bytes, reserved bytes zero).
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, message: &mut ActuatorMessage<T>) {
        message.set_command(self.command());
        message.set_source(self.source);
        message.set_destination(self.destination);
        message.set_payload(&[0; PAYLOAD_LEN]);
        match &self.payload {
            Payload::ActualPosition(s) | Payload::PositionReply(s) => {
                for (i, v) in [s.current, s.position, s.speed, s.torque].into_iter().enumerate() {
                    message.set_word_f32(i, v);
                }
            }
            Payload::SetAddress { address } => message.set_word_u32(0, u32::from(address.raw())),
            Payload::PositionCommand { target } | Payload::PositionCommandAll { target } => {
                message.set_word_f32(0, *target);
                message.set_word_f32(1, *target);
            }
            Payload::ReportError { code } | Payload::ClearFault { code } => {
                message.set_word_u32(1, u32::from(*code));
            }
            Payload::Nack { command } | Payload::Ack { command } => {
                message.set_word_u32(0, u32::from(u16::from(*command)));
            }
            Payload::Other { data, .. } => message.set_payload(data),
            Payload::GetActualPosition | Payload::StartServo | Payload::StopServo => {}
        }
    }

    /// The message as 20 bytes.
    pub fn to_bytes(&self) -> [u8; MESSAGE_LEN] {
        let mut bytes = [0u8; MESSAGE_LEN];
        // A 20-byte array always passes the length check.
        if let Ok(mut view) = ActuatorMessage::new_checked(&mut bytes[..]) {
            self.emit(&mut view);
        }
        bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance of the finger unit conversions.
    const UNIT_TOLERANCE: f32 = 1e-3;

    #[test]
    fn addresses_are_checked() {
        assert_eq!(Address::new(0x00), Some(Address::CONTROLLER));
        assert_eq!(Address::new(0x0F), None);
        assert_eq!(Address::new(0x19), None);
        assert_eq!(Address::joint(5).map(Address::raw), Some(0x15));
        assert_eq!(Address::joint(6), None);
        assert_eq!(Address::finger(2).map(Address::raw), Some(0x18));
        assert_eq!(Address::finger(3), None);
        assert_eq!(Address::new(0x16).and_then(Address::finger_index), Some(0));
        assert_eq!(Address::new(0x16).and_then(Address::joint_index), None);
        let valid = (0..=255u8).filter(|&a| Address::new(a).is_some()).count();
        assert_eq!(valid, Address::ALL.len());
    }

    #[test]
    fn finger_units_convert() {
        assert!((FingerPosition::CLOSED.degrees() - 80.0).abs() < UNIT_TOLERANCE);
        assert!((FingerPosition::from_degrees(40.0).units() - 3400.0).abs() < UNIT_TOLERANCE);
        let rad = FingerPosition::from_units(6800.0).radians();
        assert!((rad - 80f32.to_radians()).abs() < UNIT_TOLERANCE);
        assert!((FingerPosition::from_radians(rad).units() - 6800.0).abs() < 0.01);
        assert_eq!(FingerPosition(7000.0).clamped(), FingerPosition::CLOSED);
        assert_eq!(FingerPosition(f32::NAN).clamped(), FingerPosition::OPEN);
    }

    #[test]
    fn view_reads_fields() {
        let bytes = [
            0x10, 0x00, 0x00, 0x16, 0x00, 0x80, 0xBB, 0x44, 0x00, 0x80, 0xBB, 0x44, 0, 0, 0, 0, 0,
            0, 0, 0,
        ];
        let view = ActuatorMessage::new_checked(&bytes[..]).unwrap();
        assert_eq!(view.command(), Command::PositionCommand);
        assert_eq!(view.source(), 0x00);
        assert_eq!(view.destination(), 0x16);
        assert_eq!(view.word_f32(0), Some(1500.0));
        assert_eq!(view.word_f32(4), None);
        let repr = ActuatorRepr::parse(&view).unwrap();
        assert_eq!(repr.payload, Payload::PositionCommand { target: 1500.0 });
        assert_eq!(repr.to_bytes(), bytes);
    }

    #[test]
    fn parse_rejects_bad_messages() {
        assert_eq!(ActuatorRepr::parse_bytes(&[0u8; 19]), Err(ParseError::Truncated { len: 19 }));
        let mut bytes = ActuatorRepr {
            source: Address::CONTROLLER,
            destination: Address::CONTROLLER,
            payload: Payload::PositionCommand { target: 1.0 },
        }
        .to_bytes();
        bytes[3] = 0x42;
        assert_eq!(ActuatorRepr::parse_bytes(&bytes), Err(ParseError::BadDestination(0x42)));
        bytes[3] = 0x10;
        bytes[8] = 0x01;
        assert_eq!(ActuatorRepr::parse_bytes(&bytes), Err(ParseError::InconsistentTarget));
        bytes[4..12].copy_from_slice(&[0, 0, 0xC0, 0x7F, 0, 0, 0xC0, 0x7F]);
        assert_eq!(ActuatorRepr::parse_bytes(&bytes), Err(ParseError::NonFinite));
    }

    #[test]
    fn unknown_commands_and_codes_are_kept() {
        let repr = ActuatorRepr {
            source: Address::finger(0).unwrap(),
            destination: Address::CONTROLLER,
            payload: Payload::Other { command: Command::Unknown(0x1234), data: [7; PAYLOAD_LEN] },
        };
        assert_eq!(ActuatorRepr::parse_bytes(&repr.to_bytes()), Ok(repr));
        let report =
            ActuatorRepr { payload: Payload::ReportError { code: ErrorCode::Unknown(77) }, ..repr };
        assert_eq!(ActuatorRepr::parse_bytes(&report.to_bytes()), Ok(report));
        assert_eq!(Command::from(0x003F), Command::Ack);
        assert_eq!(u16::from(Command::Unknown(0xBEEF)), 0xBEEF);
    }
}
