//! The gripper driver: the Kinova KG-2/KG-3 fingers on the JACO actuator bus.
//!
//! [`Driver`] owns its bus (anything implementing [`ActuatorBus`]: [`CanBus`] over an
//! `embedded-can` controller, [`SerialBus`] over an `embedded-io` port) and is a state machine
//! driven by [`Driver::poll`] with a caller-given monotonic clock in microseconds. It never reads
//! a clock of its own, never waits, never allocates and never panics: every poll does bounded
//! work (at most [`DriverConfig::max_messages_per_poll`] received messages, one request per
//! finger).
//!
//! What it does:
//!
//! - **Bring-up** ([`Driver::bring_up`]): per finger, set address, clear faults, start servo, read
//!   the position; then [`State::Ready`] holding the fingers where they are.
//! - **Cyclic position commands and read-back** at [`DriverConfig::control_period_us`] (200 Hz by
//!   default): every cycle each finger gets a position command (0x0010) whose reply (0x0011)
//!   carries its position and current.
//! - **Close to a width** ([`Driver::close_to_width`]) through the KG-2 opening table
//!   ([`kg2`]), with a current limit, and **object detection by stall**: a finger that stops short
//!   of its target (no progress for [`DriverConfig::stall_window_us`]) after its current rose
//!   above [`DriverConfig::contact_current_a`] has stalled on the object; when every finger has,
//!   the state is [`State::ObjectDetected`] (Robotiq's "contact while closing") and the fingers
//!   hold [`DriverConfig::grip_squeeze_units`] past the contact point.
//! - **Open** ([`Driver::open`]), **report** ([`Driver::status`]).
//! - **Time-outs and bounded retries** on every request ([`DriverConfig::reply_timeout_us`],
//!   [`DriverConfig::max_attempts`]); a finger that never answers is a
//!   [`FaultKind::ActuatorTimeout`] and the driver holds every finger in [`State::Fault`].
//! - **Actuator error reports** (0x0030): cleared (0x0033) up to
//!   [`DriverConfig::max_fault_clears`] times in a row, then [`State::Fault`].
//! - **A stuck finger** (commanded to move, no progress for [`DriverConfig::stuck_timeout_us`]
//!   and no contact current): [`FaultKind::StuckFinger`], [`State::Fault`].
//! - **Emergency stop** ([`Driver::emergency_stop`]): stop servo (0x0004) on every finger at
//!   once, [`State::EStopped`] until [`Driver::bring_up`] runs again.
//! - **Watchdog**: no [`Driver::host_heartbeat`] for [`DriverConfig::watchdog_us`] (250 ms) stops
//!   all motion: every finger holds where it is (or keeps its grip on a detected object) in
//!   [`State::Stopped`].
//!
//! The safe states are "hold" ([`State::Stopped`], [`State::Fault`]: cyclic position commands at
//! the measured position, so a held object is not dropped and the actuators' own watchdogs stay
//! fed) and "servo off" ([`State::EStopped`]: the category-0 stop an emergency stop asks for).
//!
//! Panic contract: nothing in this module panics, on any input from the bus or the caller.

pub mod bus;
pub mod kg2;

pub use bus::{ActuatorBus, BusError, CanBus, SerialBus, TransportError};

use core::fmt;

use transgrasp_protocol::jaco::{
    ActuatorRepr, ActuatorState, Address, Command, ErrorCode, FingerPosition, Payload,
};
use transgrasp_protocol::types::{MAX_FAULTS, MAX_FINGERS};

/// The kind of every error and fault of the driver and its buses (the embedded-hal habit: each
/// layer keeps its own type and maps to this through `kind()`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The caller passed an invalid value (configuration, width).
    InvalidInput,
    /// The driver is not in a state that accepts the request.
    NotReady,
    /// A transmit path is full.
    Busy,
    /// An actuator did not answer within its time-out and retries.
    Timeout,
    /// The bus transport failed.
    Bus,
    /// Bytes or frames from the bus were not a valid message.
    Malformed,
    /// An actuator reported an error, refused a command, or did not move.
    Actuator,
    /// A safety stop: emergency stop or host watchdog.
    Safety,
}

/// Parameters of the driver. [`DriverConfig::KG2`] is the two-finger gripper with documented
/// defaults; every value is in bus units (fingers: 0 open .. 6800 closed), amperes or µs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriverConfig {
    /// Fingers on the bus (2 for KG-2, 3 for KG-3): addresses 0x16, 0x17, 0x18.
    pub fingers: u8,
    /// Period of the cyclic position command and read-back (µs): 5,000 = 200 Hz.
    pub control_period_us: u64,
    /// Time-out of one request (µs).
    pub reply_timeout_us: u64,
    /// Attempts per request (the first send plus retries) before the actuator is declared lost.
    pub max_attempts: u8,
    /// Actuator errors cleared in a row (without a good reply between) before [`State::Fault`].
    pub max_fault_clears: u8,
    /// Host heartbeat watchdog (µs).
    pub watchdog_us: u64,
    /// Current limit while closing and holding (A): above it the push past the fingers'
    /// position is halved.
    pub current_limit_a: f32,
    /// Current (A) above which a finger is pressing on something. It must lie above a freely
    /// moving finger's current and below a blocked one's at the smallest shortfall a grasp
    /// leaves: a wall thinner than the service's smallest close target is pinched with the
    /// fingers commanded fully closed, and near the closed end the KG-2's gap changes so
    /// steeply with the angle that a 2 mm wall stops them only 57 units short of the command.
    pub contact_current_a: f32,
    /// No progress for this long, after contact current, is a stall (µs).
    pub stall_window_us: u64,
    /// Smallest motion (units) that counts as progress.
    pub stall_motion_units: f32,
    /// A finger within this distance of its target has reached it (units).
    pub position_tolerance_units: f32,
    /// No progress and no contact current for this long while commanded to move: stuck (µs).
    pub stuck_timeout_us: u64,
    /// How far past the contact point the fingers are held on a detected object (units).
    pub grip_squeeze_units: f32,
    /// Most messages taken from the bus per poll.
    pub max_messages_per_poll: u16,
}

impl DriverConfig {
    /// The KG-2 two-finger gripper at 200 Hz (grip force and finger speed are not published;
    /// these values are ours, argued in the fields' docs and the crate README).
    pub const KG2: DriverConfig = DriverConfig {
        fingers: 2,
        control_period_us: 5_000,
        reply_timeout_us: 10_000,
        max_attempts: 4,
        max_fault_clears: 2,
        watchdog_us: 250_000,
        current_limit_a: 1.0,
        // Free motion draws 0.2 A and a finger blocked 57 units short (a 2 mm wall, fully
        // closed) 0.31 A in the simulated bus's current model (`transgrasp_sim::bus::ArmConfig`,
        // 0.2 A + 2 mA per unit of shortfall); 0.5 A called a 4 mm bowl rim a stuck finger.
        contact_current_a: 0.27,
        stall_window_us: 30_000,
        stall_motion_units: 15.0,
        position_tolerance_units: 40.0,
        stuck_timeout_us: 100_000,
        grip_squeeze_units: 150.0,
        max_messages_per_poll: 32,
    };

    /// The KG-3 three-finger gripper: as [`DriverConfig::KG2`] with a third finger.
    pub const KG3: DriverConfig = DriverConfig { fingers: 3, ..DriverConfig::KG2 };

    /// Checks every field.
    pub fn validate(&self) -> Result<(), DriverError> {
        let bad = |what| Err(DriverError::InvalidConfig(what));
        if self.fingers == 0 || usize::from(self.fingers) > MAX_FINGERS {
            return bad("fingers must be 1..=3");
        }
        if self.control_period_us == 0 || self.reply_timeout_us == 0 || self.watchdog_us == 0 {
            return bad("periods and time-outs must be positive");
        }
        if self.stall_window_us == 0 || self.stuck_timeout_us == 0 {
            return bad("stall and stuck windows must be positive");
        }
        if self.max_attempts == 0 || self.max_messages_per_poll == 0 {
            return bad("max_attempts and max_messages_per_poll must be at least 1");
        }
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !positive(self.current_limit_a)
            || !positive(self.contact_current_a)
            || self.contact_current_a >= self.current_limit_a
        {
            return bad("currents must be positive with contact current below the limit");
        }
        if !positive(self.stall_motion_units)
            || !positive(self.position_tolerance_units)
            || !positive(self.grip_squeeze_units)
            || self.grip_squeeze_units <= self.position_tolerance_units
        {
            return bad("motion thresholds must be positive and the squeeze above the tolerance");
        }
        Ok(())
    }
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig::KG2
    }
}

/// The state of the driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum State {
    /// Created, bus not brought up.
    Idle,
    /// Setting addresses, clearing faults, starting servos, reading positions.
    BringUp,
    /// Bus up, fingers holding still, no object.
    Ready,
    /// Closing towards a target.
    Closing,
    /// Every finger stalled on an object short of its target: holding it.
    ObjectDetected,
    /// Closed to the target with no object between the fingers.
    AtTarget,
    /// Opening.
    Opening,
    /// The host watchdog stopped all motion: holding; needs [`Driver::bring_up`].
    Stopped,
    /// Emergency stop: servos off; needs [`Driver::bring_up`].
    EStopped,
    /// A fault that clearing and retries did not fix: holding; needs [`Driver::bring_up`].
    Fault,
}

impl State {
    /// `true` in the states that need [`Driver::bring_up`] before any motion.
    pub fn is_latched(self) -> bool {
        matches!(self, State::Stopped | State::EStopped | State::Fault)
    }

    /// `true` in the states a motion command is accepted in.
    pub fn accepts_motion(self) -> bool {
        matches!(
            self,
            State::Ready
                | State::Closing
                | State::ObjectDetected
                | State::AtTarget
                | State::Opening
        )
    }

    /// `true` when the fingers are commanded to move.
    pub fn is_moving(self) -> bool {
        matches!(self, State::Closing | State::Opening)
    }
}

/// The object-detection status of the last motion (Robotiq's `gOBJ`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Detection {
    /// Fingers moving, nothing detected yet.
    Moving,
    /// Stopped by contact while opening.
    ContactOpening,
    /// Stopped by contact while closing: an object is held.
    ContactClosing,
    /// At the target (or no motion commanded); no object.
    AtTarget,
}

/// What a [`Fault`] is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultKind {
    /// An actuator reported this error more times in a row than the driver clears.
    ActuatorError(ErrorCode),
    /// An actuator did not answer a request within its time-out and retries.
    ActuatorTimeout,
    /// An actuator refused (NACK) a command on every attempt.
    Refused(Command),
    /// A finger commanded to move did not move and drew no contact current.
    StuckFinger,
    /// No host heartbeat within the watchdog time: motion stopped.
    HostWatchdog,
    /// [`Driver::emergency_stop`] was called.
    EmergencyStop,
}

impl FaultKind {
    /// The shared error kind.
    pub fn kind(&self) -> ErrorKind {
        match self {
            FaultKind::ActuatorError(_) | FaultKind::Refused(_) | FaultKind::StuckFinger => {
                ErrorKind::Actuator
            }
            FaultKind::ActuatorTimeout => ErrorKind::Timeout,
            FaultKind::HostWatchdog | FaultKind::EmergencyStop => ErrorKind::Safety,
        }
    }
}

/// One fault the driver holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Fault {
    /// What happened.
    pub kind: FaultKind,
    /// The actuator concerned ([`Address::CONTROLLER`] when none).
    pub address: Address,
    /// When it was raised (µs, the caller's clock).
    pub at_us: u64,
}

impl Fault {
    /// The shared error kind.
    pub fn kind(&self) -> ErrorKind {
        self.kind.kind()
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.kind {
            FaultKind::ActuatorError(code) => {
                write!(f, "actuator {} reports error {}", self.address, u32::from(code))
            }
            FaultKind::ActuatorTimeout => write!(f, "actuator {} does not answer", self.address),
            FaultKind::Refused(c) => {
                write!(f, "actuator {} refuses command {:#06x}", self.address, u16::from(c))
            }
            FaultKind::StuckFinger => write!(f, "finger {} does not move", self.address),
            FaultKind::HostWatchdog => f.write_str("no host heartbeat: motion stopped"),
            FaultKind::EmergencyStop => f.write_str("emergency stop"),
        }?;
        write!(f, " (at {} µs)", self.at_us)
    }
}

/// The faults raised since the last bring-up: the first [`MAX_FAULTS`] distinct ones are kept
/// (the first fault explains the others), later ones are only counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultLog {
    faults: [Option<Fault>; MAX_FAULTS],
    dropped: u16,
}

impl FaultLog {
    /// The faults kept, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &Fault> + '_ {
        self.faults.iter().flatten()
    }

    /// The first fault.
    pub fn first(&self) -> Option<&Fault> {
        self.iter().next()
    }

    /// Faults kept.
    pub fn len(&self) -> usize {
        self.iter().count()
    }

    /// `true` when no fault was raised.
    pub fn is_empty(&self) -> bool {
        self.first().is_none()
    }

    /// Faults raised but not kept (log full).
    pub fn dropped(&self) -> u16 {
        self.dropped
    }

    /// `true` when a fault of `kind` is kept.
    pub fn contains(&self, kind: FaultKind) -> bool {
        self.iter().any(|f| f.kind == kind)
    }

    fn push(&mut self, fault: Fault) {
        if self.iter().any(|f| f.kind == fault.kind && f.address == fault.address) {
            return;
        }
        match self.faults.iter_mut().find(|f| f.is_none()) {
            Some(slot) => *slot = Some(fault),
            None => self.dropped = self.dropped.saturating_add(1),
        }
    }
}

/// Counters of bus traffic and recoveries since the driver was created (wrapping).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    /// Requests sent (first attempts and retries).
    pub sent: u32,
    /// Replies that completed a request.
    pub replies: u32,
    /// Requests resent after a time-out or a NACK.
    pub retries: u32,
    /// Requests that timed out (each attempt).
    pub timeouts: u32,
    /// Messages dropped as malformed or misrouted, and replies with out-of-range values.
    pub malformed: u32,
    /// Valid messages that matched no outstanding request (late or duplicated replies).
    pub unexpected: u32,
    /// Bus send or receive errors (full transmit path, transport errors).
    pub bus_errors: u32,
    /// Error reports received from actuators.
    pub error_reports: u32,
    /// Fault clears sent.
    pub fault_clears: u32,
    /// Times the current limit reduced a finger's push.
    pub current_limited: u32,
}

/// One finger's read-back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerReport {
    /// Its bus address.
    pub address: Address,
    /// Last position read back.
    pub position: FingerPosition,
    /// Last current read back (A).
    pub current_a: f32,
    /// The position it is commanded to.
    pub target: FingerPosition,
    /// The pad gap at `position` (m, KG-2 table).
    pub width_m: f32,
    /// `true` when the read-back is recent (within the time-out and retries of one request).
    pub fresh: bool,
    /// The last error the actuator reported, until a good reply.
    pub error: Option<ErrorCode>,
}

/// What [`Driver::status`] reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Status {
    /// The state.
    pub state: State,
    /// When the state was entered (µs).
    pub since_us: u64,
    /// Object detection of the last motion.
    pub detection: Detection,
    /// `true` while the fingers hold a detected object (also after the watchdog stopped them).
    pub object_detected: bool,
    /// Per finger in address order; only the first `finger_count` are valid.
    pub fingers: [FingerReport; MAX_FINGERS],
    /// Fingers on the bus.
    pub finger_count: u8,
    /// Faults since the last bring-up.
    pub faults: FaultLog,
    /// Traffic counters.
    pub counters: Counters,
    /// The last transport error seen, if any.
    pub last_bus_error: Option<BusError>,
}

impl Status {
    /// The valid finger reports.
    pub fn fingers(&self) -> &[FingerReport] {
        self.fingers.get(..usize::from(self.finger_count)).unwrap_or(&self.fingers)
    }
}

/// Why the driver refused a call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum DriverError {
    /// A configuration field is out of range (which one, and why).
    InvalidConfig(&'static str),
    /// A width that is NaN, infinite or negative.
    InvalidWidth,
    /// The driver is in a state that does not accept the request.
    NotReady {
        /// The state.
        state: State,
    },
}

impl DriverError {
    /// The shared error kind.
    pub fn kind(&self) -> ErrorKind {
        match self {
            DriverError::InvalidConfig(_) | DriverError::InvalidWidth => ErrorKind::InvalidInput,
            DriverError::NotReady { .. } => ErrorKind::NotReady,
        }
    }
}

impl fmt::Display for DriverError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DriverError::InvalidConfig(why) => write!(f, "invalid driver configuration: {why}"),
            DriverError::InvalidWidth => f.write_str("grasp width must be finite and >= 0"),
            DriverError::NotReady { state } => {
                write!(f, "the gripper driver is {state:?}: bring the bus up (again) before moving")
            }
        }
    }
}

impl core::error::Error for DriverError {}

/// One request to an actuator.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Request {
    SetAddress,
    ClearFault(ErrorCode),
    StartServo,
    StopServo,
    GetPosition,
    Position(f32),
}

/// The bring-up sequence of every finger.
const BRING_UP: [Request; 4] = [
    Request::SetAddress,
    Request::ClearFault(ErrorCode::None),
    Request::StartServo,
    Request::GetPosition,
];

/// Replies needed after a motion command before its supervision starts.
const MIN_READINGS: u32 = 2;

/// Read-back values beyond these are rejected as corrupt (units, A).
const POSITION_SANITY_UNITS: core::ops::RangeInclusive<f32> = -500.0..=7_300.0;
const CURRENT_SANITY_A: f32 = 50.0;

impl Request {
    fn command(self) -> Command {
        match self {
            Request::SetAddress => Command::SetAddress,
            Request::ClearFault(_) => Command::ClearFault,
            Request::StartServo => Command::StartServo,
            Request::StopServo => Command::StopServo,
            Request::GetPosition => Command::GetActualPosition,
            Request::Position(_) => Command::PositionCommand,
        }
    }

    fn payload(self, address: Address) -> Payload {
        match self {
            Request::SetAddress => Payload::SetAddress { address },
            Request::ClearFault(code) => Payload::ClearFault { code },
            Request::StartServo => Payload::StartServo,
            Request::StopServo => Payload::StopServo,
            Request::GetPosition => Payload::GetActualPosition,
            Request::Position(target) => Payload::PositionCommand { target },
        }
    }

    /// `true` when `reply` answers this request.
    fn accepts(self, reply: &Payload) -> bool {
        match (self, reply) {
            (Request::GetPosition, Payload::ActualPosition(_)) => true,
            (Request::Position(_), Payload::PositionReply(_)) => true,
            (
                Request::SetAddress
                | Request::ClearFault(_)
                | Request::StartServo
                | Request::StopServo,
                Payload::Ack { command },
            ) => *command == self.command(),
            _ => false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Pending {
    request: Request,
    sent_us: u64,
    attempts: u8,
}

/// The driver's view of one finger.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FingerLink {
    address: Address,
    pending: Option<Pending>,
    next_due_us: u64,
    bring_up_step: usize,
    servo_stopped: bool,
    need_clear: Option<ErrorCode>,
    clears: u8,
    error: Option<ErrorCode>,
    position: f32,
    current: f32,
    last_reply_us: Option<u64>,
    target: f32,
    /// Target of the motion command (the squeeze never goes past it).
    command_target: f32,
    /// +1 closing, -1 opening, 0 holding.
    direction: f32,
    readings: u32,
    progress_position: f32,
    progress_us: u64,
    contact: bool,
}

impl FingerLink {
    fn new(address: Address) -> Self {
        FingerLink {
            address,
            pending: None,
            next_due_us: 0,
            bring_up_step: 0,
            servo_stopped: false,
            need_clear: None,
            clears: 0,
            error: None,
            position: 0.0,
            current: 0.0,
            last_reply_us: None,
            target: 0.0,
            command_target: 0.0,
            direction: 0.0,
            readings: 0,
            progress_position: 0.0,
            progress_us: 0,
            contact: false,
        }
    }

    /// Takes a read-back; `false` when its values are out of range.
    fn observe(&mut self, s: &ActuatorState, now_us: u64, config: &DriverConfig) -> bool {
        if !POSITION_SANITY_UNITS.contains(&s.position) || s.current.abs() > CURRENT_SANITY_A {
            return false;
        }
        self.position = s.position;
        self.current = s.current;
        self.last_reply_us = Some(now_us);
        self.readings = self.readings.saturating_add(1);
        self.error = None;
        self.clears = 0;
        if (self.position - self.progress_position).abs() > config.stall_motion_units {
            self.progress_position = self.position;
            self.progress_us = now_us;
            self.contact = false;
        }
        if self.current >= config.contact_current_a {
            self.contact = true;
        }
        true
    }

    /// Starts supervising a motion to `target`.
    fn start_motion(&mut self, target: f32, now_us: u64) {
        self.target = target;
        self.command_target = target;
        self.direction = if target >= self.position { 1.0 } else { -1.0 };
        self.readings = 0;
        self.progress_position = self.position;
        self.progress_us = now_us;
        self.contact = false;
        self.next_due_us = now_us;
    }
}

/// How one finger's motion stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Progress {
    Moving,
    AtTarget,
    Stalled,
    Stuck,
}

/// The gripper driver. See the [module docs](self).
#[derive(Debug)]
pub struct Driver<B> {
    bus: B,
    config: DriverConfig,
    state: State,
    since_us: u64,
    detection: Detection,
    object_detected: bool,
    fingers: [FingerLink; MAX_FINGERS],
    faults: FaultLog,
    counters: Counters,
    last_bus_error: Option<BusError>,
    last_heartbeat_us: Option<u64>,
    now_us: u64,
}

impl<B: ActuatorBus> Driver<B> {
    /// A driver that owns `bus`, in [`State::Idle`].
    pub fn new(bus: B, config: DriverConfig) -> Result<Self, DriverError> {
        config.validate()?;
        let finger = |i: u8| FingerLink::new(Address::finger(i).unwrap_or(Address::CONTROLLER));
        Ok(Driver {
            bus,
            config,
            state: State::Idle,
            since_us: 0,
            detection: Detection::AtTarget,
            object_detected: false,
            fingers: [finger(0), finger(1), finger(2)],
            faults: FaultLog::default(),
            counters: Counters::default(),
            last_bus_error: None,
            last_heartbeat_us: None,
            now_us: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DriverConfig {
        &self.config
    }

    /// The state.
    pub fn state(&self) -> State {
        self.state
    }

    /// The bus.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// The bus, mutably (for diagnostics; sending behind the driver's back confuses it).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    /// Gives the bus back.
    pub fn into_bus(self) -> B {
        self.bus
    }

    fn count(&self) -> usize {
        usize::from(self.config.fingers)
    }

    fn set_state(&mut self, state: State, now_us: u64) {
        if self.state != state {
            self.state = state;
            self.since_us = now_us;
        }
    }

    fn raise(&mut self, kind: FaultKind, address: Address, now_us: u64) {
        self.faults.push(Fault { kind, address, at_us: now_us });
    }

    /// Records a heartbeat from the host (any valid link frame may count as one).
    pub fn host_heartbeat(&mut self, now_us: u64) {
        self.last_heartbeat_us = Some(now_us);
    }

    /// Brings the bus up: from [`State::Idle`], or again after a stop, an emergency stop or a
    /// fault (clearing the fault log). Also counts as a host heartbeat.
    pub fn bring_up(&mut self, now_us: u64) {
        self.faults = FaultLog::default();
        self.last_heartbeat_us = Some(now_us);
        self.object_detected = false;
        self.detection = Detection::AtTarget;
        let count = self.count();
        for f in self.fingers.iter_mut().take(count) {
            let address = f.address;
            *f =
                FingerLink { position: f.position, current: f.current, ..FingerLink::new(address) };
        }
        self.set_state(State::BringUp, now_us);
        self.issue_requests(now_us);
    }

    /// Closes the fingers to a pad gap of `width` metres (KG-2 table). An object wider than
    /// `width` stops them: [`State::ObjectDetected`]; otherwise [`State::AtTarget`].
    pub fn close_to_width(&mut self, width: f32, now_us: u64) -> Result<(), DriverError> {
        if !width.is_finite() || width < 0.0 {
            return Err(DriverError::InvalidWidth);
        }
        self.close_to_position(kg2::width_to_position(width), now_us)
    }

    /// Moves every finger to `target` (clamped to `OPEN..=CLOSED`), supervising for stalls.
    pub fn close_to_position(
        &mut self,
        target: FingerPosition,
        now_us: u64,
    ) -> Result<(), DriverError> {
        self.start_motion(target.clamped().units(), State::Closing, now_us)
    }

    /// Opens the fingers fully; [`State::Ready`] when they are open.
    pub fn open(&mut self, now_us: u64) -> Result<(), DriverError> {
        self.start_motion(FingerPosition::OPEN.units(), State::Opening, now_us)
    }

    fn start_motion(&mut self, target: f32, state: State, now_us: u64) -> Result<(), DriverError> {
        if !self.state.accepts_motion() {
            return Err(DriverError::NotReady { state: self.state });
        }
        let count = self.count();
        for f in self.fingers.iter_mut().take(count) {
            f.start_motion(target, now_us);
        }
        self.object_detected = false;
        self.detection = Detection::Moving;
        self.set_state(state, now_us);
        self.issue_requests(now_us);
        Ok(())
    }

    /// Emergency stop: stop servo on every finger now; [`State::EStopped`] until
    /// [`Driver::bring_up`].
    pub fn emergency_stop(&mut self, now_us: u64) {
        self.raise(FaultKind::EmergencyStop, Address::CONTROLLER, now_us);
        let count = self.count();
        for f in self.fingers.iter_mut().take(count) {
            f.pending = None;
            f.need_clear = None;
            f.servo_stopped = false;
            f.direction = 0.0;
            f.next_due_us = now_us;
        }
        self.object_detected = false;
        self.set_state(State::EStopped, now_us);
        self.issue_requests(now_us);
    }

    /// Stops all motion and holds (`state` is [`State::Stopped`] or [`State::Fault`]).
    fn hold(&mut self, state: State, now_us: u64) {
        let keep_grip = self.state == State::ObjectDetected || self.object_detected;
        let count = self.count();
        for f in self.fingers.iter_mut().take(count) {
            if !keep_grip {
                f.target = f.position;
            }
            f.direction = 0.0;
            f.pending = None;
            f.need_clear = None;
            f.next_due_us = now_us;
        }
        self.set_state(state, now_us);
    }

    fn fail(&mut self, kind: FaultKind, address: Address, now_us: u64) {
        self.raise(kind, address, now_us);
        if !matches!(self.state, State::Fault | State::EStopped) {
            self.hold(State::Fault, now_us);
        }
    }

    /// Runs the state machine at `now_us`: watchdog, received messages, time-outs and retries,
    /// supervision, and the requests due. Returns the state after.
    pub fn poll(&mut self, now_us: u64) -> State {
        self.now_us = now_us;
        let heartbeat = *self.last_heartbeat_us.get_or_insert(now_us);
        if self.state.accepts_motion()
            && now_us.saturating_sub(heartbeat) >= self.config.watchdog_us
        {
            self.raise(FaultKind::HostWatchdog, Address::CONTROLLER, now_us);
            self.hold(State::Stopped, now_us);
        }
        self.receive_all(now_us);
        self.check_timeouts(now_us);
        self.supervise(now_us);
        self.issue_requests(now_us);
        self.state
    }

    /// The report.
    pub fn status(&self) -> Status {
        let freshness =
            self.config.reply_timeout_us.saturating_mul(u64::from(self.config.max_attempts))
                + self.config.control_period_us;
        let report = |f: &FingerLink| FingerReport {
            address: f.address,
            position: FingerPosition::from_units(f.position),
            current_a: f.current,
            target: FingerPosition::from_units(f.target),
            width_m: kg2::position_to_width(FingerPosition::from_units(f.position)),
            fresh: f.last_reply_us.is_some_and(|t| self.now_us.saturating_sub(t) <= freshness),
            error: f.error,
        };
        let [a, b, c] = &self.fingers;
        Status {
            state: self.state,
            since_us: self.since_us,
            detection: self.detection,
            object_detected: self.object_detected,
            fingers: [report(a), report(b), report(c)],
            finger_count: self.config.fingers,
            faults: self.faults,
            counters: self.counters,
            last_bus_error: self.last_bus_error,
        }
    }

    fn receive_all(&mut self, now_us: u64) {
        for _ in 0..self.config.max_messages_per_poll {
            match self.bus.receive(now_us) {
                Ok(None) => break,
                Ok(Some(message)) => self.handle(&message, now_us),
                Err(BusError::Malformed | BusError::Misrouted) => {
                    self.counters.malformed = self.counters.malformed.wrapping_add(1);
                }
                Err(e) => {
                    self.counters.bus_errors = self.counters.bus_errors.wrapping_add(1);
                    self.last_bus_error = Some(e);
                    break;
                }
            }
        }
    }

    fn handle(&mut self, message: &ActuatorRepr, now_us: u64) {
        let count = self.count();
        let Some(i) = message.source.finger_index().map(usize::from).filter(|&i| i < count) else {
            self.counters.unexpected = self.counters.unexpected.wrapping_add(1);
            return;
        };
        match message.payload {
            Payload::ReportError { code } => self.on_error_report(i, code, now_us),
            Payload::Nack { command } => self.on_nack(i, command, now_us),
            payload => self.on_reply(i, &payload, now_us),
        }
    }

    fn on_reply(&mut self, i: usize, payload: &Payload, now_us: u64) {
        let config = self.config;
        let state = self.state;
        let Some(f) = self.fingers.get_mut(i) else { return };
        let Some(pending) = f.pending.filter(|p| p.request.accepts(payload)) else {
            self.counters.unexpected = self.counters.unexpected.wrapping_add(1);
            return;
        };
        f.pending = None;
        self.counters.replies = self.counters.replies.wrapping_add(1);
        if let Payload::ActualPosition(s) | Payload::PositionReply(s) = payload
            && !f.observe(s, now_us, &config)
        {
            self.counters.malformed = self.counters.malformed.wrapping_add(1);
        }
        match pending.request {
            Request::StopServo => f.servo_stopped = true,
            Request::ClearFault(_) => f.need_clear = None,
            _ => {}
        }
        if state == State::BringUp && BRING_UP.get(f.bring_up_step) == Some(&pending.request) {
            f.bring_up_step += 1;
        }
    }

    fn on_error_report(&mut self, i: usize, code: ErrorCode, now_us: u64) {
        self.counters.error_reports = self.counters.error_reports.wrapping_add(1);
        if code == ErrorCode::None {
            return;
        }
        let max_clears = self.config.max_fault_clears;
        let latched = matches!(self.state, State::Fault | State::EStopped);
        let Some(f) = self.fingers.get_mut(i) else { return };
        f.error = Some(code);
        let address = f.address;
        // The actuator refused whatever it was asked (an error report answers the request).
        f.pending = None;
        if latched {
            return;
        }
        // Clear the fault, then ask again.
        if f.clears < max_clears {
            f.clears += 1;
            f.need_clear = Some(code);
            self.counters.fault_clears = self.counters.fault_clears.wrapping_add(1);
        } else {
            self.fail(FaultKind::ActuatorError(code), address, now_us);
        }
    }

    fn on_nack(&mut self, i: usize, command: Command, now_us: u64) {
        let max_attempts = self.config.max_attempts;
        let Some(f) = self.fingers.get_mut(i) else { return };
        let Some(pending) = f.pending.filter(|p| p.request.command() == command) else {
            self.counters.unexpected = self.counters.unexpected.wrapping_add(1);
            return;
        };
        if pending.attempts < max_attempts {
            self.resend(i, now_us);
        } else {
            let address = f.address;
            f.pending = None;
            if !matches!(self.state, State::Fault | State::EStopped) {
                self.fail(FaultKind::Refused(command), address, now_us);
            }
        }
    }

    fn check_timeouts(&mut self, now_us: u64) {
        for i in 0..self.count() {
            let Some(f) = self.fingers.get_mut(i) else { continue };
            let Some(pending) = f.pending else { continue };
            if now_us.saturating_sub(pending.sent_us) < self.config.reply_timeout_us {
                continue;
            }
            self.counters.timeouts = self.counters.timeouts.wrapping_add(1);
            if pending.attempts < self.config.max_attempts {
                self.resend(i, now_us);
                continue;
            }
            // Out of attempts.
            f.pending = None;
            let address = f.address;
            match self.state {
                State::EStopped => {
                    // Stop servo was not confirmed: report it and fall back to read-back.
                    f.servo_stopped = true;
                    self.raise(FaultKind::ActuatorTimeout, address, now_us);
                }
                State::Fault => self.raise(FaultKind::ActuatorTimeout, address, now_us),
                _ => self.fail(FaultKind::ActuatorTimeout, address, now_us),
            }
        }
    }

    fn send(&mut self, i: usize, request: Request, attempts: u8, now_us: u64) {
        let Some(f) = self.fingers.get_mut(i) else { return };
        f.pending = Some(Pending { request, sent_us: now_us, attempts });
        let message = ActuatorRepr {
            source: Address::CONTROLLER,
            destination: f.address,
            payload: request.payload(f.address),
        };
        self.counters.sent = self.counters.sent.wrapping_add(1);
        if let Err(e) = self.bus.send(&message, now_us) {
            // The request stays pending: its time-out retries it.
            self.counters.bus_errors = self.counters.bus_errors.wrapping_add(1);
            self.last_bus_error = Some(e);
        }
    }

    fn resend(&mut self, i: usize, now_us: u64) {
        let Some(f) = self.fingers.get(i) else { return };
        let Some(pending) = f.pending else { return };
        let request = match pending.request {
            Request::Position(_) => Request::Position(f.target),
            other => other,
        };
        self.counters.retries = self.counters.retries.wrapping_add(1);
        self.send(i, request, pending.attempts.saturating_add(1), now_us);
    }

    fn issue_requests(&mut self, now_us: u64) {
        let period = self.config.control_period_us;
        for i in 0..self.count() {
            let state = self.state;
            let Some(f) = self.fingers.get_mut(i) else { continue };
            if f.pending.is_some() {
                continue;
            }
            let due = now_us >= f.next_due_us;
            let request = match (f.need_clear, state) {
                (Some(code), s) if !s.is_latched() => Some(Request::ClearFault(code)),
                (_, State::Idle) => None,
                (_, State::BringUp) => BRING_UP.get(f.bring_up_step).copied(),
                (_, State::EStopped) if !f.servo_stopped => Some(Request::StopServo),
                (_, State::EStopped) => due.then_some(Request::GetPosition),
                _ => due.then_some(Request::Position(f.target)),
            };
            let Some(request) = request else { continue };
            if matches!(request, Request::GetPosition | Request::Position(_)) && due {
                f.next_due_us = f.next_due_us.saturating_add(period);
                if f.next_due_us <= now_us {
                    f.next_due_us = now_us.saturating_add(period);
                }
            }
            self.send(i, request, 1, now_us);
        }
    }

    fn supervise(&mut self, now_us: u64) {
        match self.state {
            State::BringUp => {
                let count = self.count();
                let done =
                    self.fingers.iter().take(count).all(|f| f.bring_up_step >= BRING_UP.len());
                if done {
                    for f in self.fingers.iter_mut().take(count) {
                        f.target = f.position;
                        f.direction = 0.0;
                        f.next_due_us = now_us;
                    }
                    self.detection = Detection::AtTarget;
                    self.set_state(State::Ready, now_us);
                }
            }
            State::Closing | State::Opening => self.supervise_motion(now_us),
            State::ObjectDetected => self.limit_current(),
            _ => {}
        }
    }

    /// Halves the push of fingers drawing more than the current limit while closing/holding.
    fn limit_current(&mut self) {
        let config = self.config;
        let count = self.count();
        for f in self.fingers.iter_mut().take(count) {
            let push = f.target - f.position;
            if f.current > config.current_limit_a && push > config.position_tolerance_units {
                f.target = f.position + (push * 0.5).max(config.position_tolerance_units);
                self.counters.current_limited = self.counters.current_limited.wrapping_add(1);
            }
        }
    }

    fn supervise_motion(&mut self, now_us: u64) {
        let closing = self.state == State::Closing;
        if closing {
            self.limit_current();
        }
        let config = self.config;
        let count = self.count();
        let mut all_settled = true;
        let mut stalled = 0;
        let mut stuck = None;
        for f in self.fingers.iter().take(count) {
            let progress = finger_progress(f, now_us, &config);
            match progress {
                Progress::Moving => all_settled = false,
                Progress::Stalled => stalled += 1,
                Progress::Stuck => stuck = stuck.or(Some(f.address)),
                Progress::AtTarget => {}
            }
        }
        if let Some(address) = stuck {
            self.fail(FaultKind::StuckFinger, address, now_us);
            return;
        }
        if !all_settled {
            return;
        }
        let grip = closing && stalled == count;
        for f in self.fingers.iter_mut().take(count) {
            if finger_progress(f, now_us, &config) == Progress::Stalled {
                f.target = if grip {
                    let squeezed = f.position + f.direction * config.grip_squeeze_units;
                    if f.direction > 0.0 {
                        squeezed.min(f.command_target)
                    } else {
                        squeezed.max(f.command_target)
                    }
                } else {
                    f.position
                };
            }
            f.direction = 0.0;
        }
        if grip {
            self.object_detected = true;
            self.detection = Detection::ContactClosing;
            self.set_state(State::ObjectDetected, now_us);
        } else if closing {
            self.detection = Detection::AtTarget;
            self.set_state(State::AtTarget, now_us);
        } else {
            self.detection =
                if stalled > 0 { Detection::ContactOpening } else { Detection::AtTarget };
            self.set_state(State::Ready, now_us);
        }
    }
}

fn finger_progress(f: &FingerLink, now_us: u64, config: &DriverConfig) -> Progress {
    if f.direction == 0.0 {
        return Progress::AtTarget;
    }
    if f.readings < MIN_READINGS {
        return Progress::Moving;
    }
    let remaining = (f.command_target - f.position) * f.direction;
    if remaining <= config.position_tolerance_units {
        return Progress::AtTarget;
    }
    let quiet = now_us.saturating_sub(f.progress_us);
    if f.contact && quiet >= config.stall_window_us {
        Progress::Stalled
    } else if !f.contact && quiet >= config.stuck_timeout_us {
        Progress::Stuck
    } else {
        Progress::Moving
    }
}
