//! The host-link service loop: the onboard end of the host link (`transgrasp_protocol::link`).
//!
//! [`Service`] owns the gripper [`Driver`] and the quantized decoder of one category, and
//! turns link frames into work:
//!
//! - **Hello**: checks the protocol version, answers with its own `Hello` (limits and
//!   capabilities) and brings the actuator bus up the first time.
//! - **SetObject**: sets the decoder up for the object's latent code (`quant::Decoder::new`)
//!   and remembers its scale and pose.
//! - **GraspBatch** frames: assembled by index; when all `total` grasps are in, they are
//!   refined, [`ServiceConfig::grasps_per_poll`] grasps per [`Service::poll`] (so the loop keeps
//!   running while a batch refines), ranked (collision-free first, then the lowest
//!   `w_anti L_anti + w_touch L_touch`, the rule of `refine::select_grasp`; colliding grasps by
//!   their total loss; invalid grasps are dropped) and sent back as `RefinedGrasps` frames in
//!   the robot base frame.
//! - **ExecuteGrasp**: closes the fingers through the driver to
//!   [`ServiceConfig::close_target`] of the grasp's width (aiming past the contact so the
//!   fingers stall on the object and the driver detects it). The arm is not moved: the caller has positioned it.
//! - **Stop** (emergency stop, servos off), **Release** (open), **Reset** (bring-up again).
//! - **Heartbeat**: feeds the driver's watchdog; 250 ms without one stops all motion (the
//!   driver holds in `Stopped`, reported in the status).
//! - **Status** streamed every [`ServiceConfig::status_period_us`], and our own heartbeat every
//!   [`ServiceConfig::heartbeat_period_us`].
//! - Every refused request and every bad frame is answered with an `Error` message; every
//!   accepted request with an `Ack`.
//!
//! # Transport
//! The service is transport-free: bytes in through [`Service::receive`], bytes out through
//! [`Service::pending_tx`] / [`Service::consume_tx`], time from the caller. [`Service::poll_io`]
//! does one loop iteration over any non-blocking `embedded-io` port (`ReadReady` +
//! `WriteReady`). Outgoing frames are encoded one at a time into a [`MAX_FRAME_LEN`] buffer;
//! replies wait in a queue of [`OUTBOX_LEN`] small messages (overflow is counted in
//! [`ServiceCounters::tx_dropped`]).
//!
//! # Bounds
//! No allocation, no panic on any input, no waiting: [`Service::receive`] does work linear in
//! its input (each frame is handled at once; the costliest, `SetObject`, folds the latent code
//! into one layer's bias), [`Service::poll`] polls the driver (bounded, see `driver`) and
//! refines at most `grasps_per_poll` grasps (each a fixed 11 evaluations of the gripper's
//! points). The service is about 16 KB (the batch of 64 grasps, their refinement results, one
//! frame buffer and the link decoder).

#[cfg(test)]
mod tests;

use core::fmt;

use nalgebra::Vector3;
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_protocol::link::{
    Ack, DriverState, ErrorCode, ErrorReport, Fault as LinkFault, FaultCode, FingerStatus,
    Heartbeat, Hello, LinkDecoder, MAX_FRAME_LEN, Message, PROTOCOL_VERSION, RefinedGrasp,
    RefinedGrasps, Role, Status, capability, encode_frame, tag,
};
use transgrasp_protocol::types::{
    CategoryId, GRASPS_PER_FRAME, MAX_GRASPS_PER_BATCH, MAX_LATENT, Pose, RefineLosses,
};

use crate::driver::{ActuatorBus, Driver, FaultKind, State};
use crate::grasp::{GraspPoints, GraspPose, Mat3};
use crate::quant::{Decoder, Model};
use crate::refine::{self, RefineConfig, RefineError};
use crate::sdf::Vec3;
use crate::shapes::Scaled;

/// Small replies (hello, acks, errors) waiting for the transmit buffer.
pub const OUTBOX_LEN: usize = 8;

/// Most bytes [`Service::poll_io`] reads in one call.
pub const MAX_READ_PER_POLL: usize = 4 * MAX_FRAME_LEN;

/// Read chunk of [`Service::poll_io`].
const READ_CHUNK: usize = 256;

/// Everything the service can be told.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServiceConfig {
    /// The category of the onboard decoder: a `SetObject` of another category is refused.
    pub category: CategoryId,
    /// The gripper refinement poses (its points and stroke).
    pub gripper: GripperGeometry,
    /// Refinement settings (the paper's by default).
    pub refine: RefineConfig,
    /// Grasps refined per [`Service::poll`] (at least 1).
    pub grasps_per_poll: u16,
    /// Period of the status stream (µs; 20,000 = 50 Hz).
    pub status_period_us: u64,
    /// Period of our own heartbeat (µs; the protocol asks for at most 100,000).
    pub heartbeat_period_us: u64,
    /// The fingers are commanded to the grasp width minus this (m) at least, so they stall on
    /// the object before reaching their target: that stall is the object detection.
    pub close_margin_m: f32,
    /// ... or minus this fraction of the width, when that is more: a planned width comes from
    /// the reconstruction and is off in proportion to the object (measured: a bottle planned
    /// at 97.8 mm met the fingers at 79.7 mm, and a 20 mm margin left the target above it).
    pub close_margin_fraction: f32,
    /// The actuator bus is CAN (reported in the capabilities).
    pub can_bus: bool,
}

impl ServiceConfig {
    /// The KG-2 gripper on the JACO2, the default refinement ([`RefineConfig::DEFAULT`]: the
    /// paper's, and a palm inside the object backed off), 50 Hz status, 50 ms heartbeat, a 2 cm
    /// close margin, for mugs.
    pub const DEFAULT: ServiceConfig = ServiceConfig {
        category: CategoryId::MUG,
        gripper: GripperGeometry::JACO2_2F,
        refine: RefineConfig::DEFAULT,
        grasps_per_poll: 1,
        status_period_us: 20_000,
        heartbeat_period_us: 50_000,
        close_margin_m: 0.02,
        close_margin_fraction: 0.25,
        can_bus: false,
    };

    /// Checks every field.
    pub fn validate(&self) -> Result<(), ServiceError> {
        self.refine.validate().map_err(ServiceError::Refine)?;
        self.gripper.validate().map_err(|e| ServiceError::Refine(RefineError::Gripper(e)))?;
        if self.grasps_per_poll == 0 {
            return Err(ServiceError::InvalidConfig("grasps_per_poll must be at least 1"));
        }
        if self.status_period_us == 0 || self.heartbeat_period_us == 0 {
            return Err(ServiceError::InvalidConfig("status and heartbeat periods must be > 0"));
        }
        if self.heartbeat_period_us > 100_000 {
            return Err(ServiceError::InvalidConfig(
                "heartbeat_period_us must be at most 100,000 (the protocol's heartbeat period)",
            ));
        }
        if !(self.close_margin_m.is_finite() && self.close_margin_m >= 0.0) {
            return Err(ServiceError::InvalidConfig("close_margin_m must be finite and >= 0"));
        }
        if !(0.0..=1.0).contains(&self.close_margin_fraction) {
            return Err(ServiceError::InvalidConfig("close_margin_fraction must be in [0, 1]"));
        }
        Ok(())
    }

    /// The finger opening commanded to execute a grasp of contact `width` (m): the width less
    /// the larger of [`ServiceConfig::close_margin_m`] and [`ServiceConfig::close_margin_fraction`]
    /// of it; fully closed (0) when that is under [`MIN_CLOSE_GAP_M`] or NaN.
    pub fn close_target(&self, width: f32) -> f32 {
        let margin = self.close_margin_m.max(self.close_margin_fraction * width);
        let t = width - margin;
        if t.is_nan() || t < MIN_CLOSE_GAP_M { 0.0 } else { t }
    }
}

/// Targets narrower than this (m) close the fingers fully. Near closed the KG-2's opening
/// changes steeply with the finger angle, so a target a few millimetres inside a thin part
/// leaves the fingers almost no travel past the contact: measured on a bowl's rim (demo
/// `--category bowl --seed 1`), a 26 mm refined pinch aimed at 6.1 mm stopped on the 6.8 mm rim
/// within the position tolerance, and the driver reported its target reached, not an object.
pub const MIN_CLOSE_GAP_M: f32 = 0.01;

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig::DEFAULT
    }
}

/// Why a service could not be built.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum ServiceError {
    /// A configuration value is out of range (which, and why).
    InvalidConfig(&'static str),
    /// The refinement settings or the gripper are invalid.
    Refine(RefineError),
    /// The model's latent size cannot cross the link (0 or above `MAX_LATENT`).
    LatentSize {
        /// The model's latent size.
        latent_dim: usize,
    },
}

impl fmt::Display for ServiceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ServiceError::InvalidConfig(why) => write!(f, "invalid service configuration: {why}"),
            ServiceError::Refine(e) => write!(f, "{e}"),
            ServiceError::LatentSize { latent_dim } => write!(
                f,
                "the model's latent code has {latent_dim} values; the host link carries 1 to \
                 {MAX_LATENT}: export the model with a latent size in that range"
            ),
        }
    }
}

impl core::error::Error for ServiceError {}

/// Counters since the service started (wrapping).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServiceCounters {
    /// Frames decoded.
    pub frames_in: u32,
    /// Frames rejected (COBS, CRC, postcard, over-long).
    pub frames_bad: u32,
    /// Frames sent.
    pub frames_out: u32,
    /// Replies dropped because the outbox was full.
    pub tx_dropped: u32,
    /// Requests refused with an `Error`.
    pub refused: u32,
    /// Host heartbeats received.
    pub heartbeats: u32,
    /// Grasps refined.
    pub grasps_refined: u32,
    /// Batches refined and ranked.
    pub batches: u32,
}

/// The object the decoder is set up for.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Object {
    id: u16,
    scale: f32,
    pose: Pose,
}

/// Where the current batch stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BatchState {
    /// No batch.
    Empty,
    /// Frames arriving; `received` has bit `i` for grasp `i`.
    Receiving { received: u64 },
    /// Complete; grasps `0..next` are refined.
    Refining { next: u16 },
    /// Refined and ranked: `ranked` valid grasps in `order`.
    Done { ranked: u16 },
}

/// The batch of grasps, from its frames to its ranked results.
#[derive(Debug, Clone)]
struct Batch {
    id: u16,
    object_id: u16,
    total: u16,
    state: BatchState,
    grasps: [GraspPoints; MAX_GRASPS_PER_BATCH],
    results: [refine::RefinedGrasp; MAX_GRASPS_PER_BATCH],
    /// Result indices by rank (the first `ranked` are valid).
    order: [u8; MAX_GRASPS_PER_BATCH],
    /// Rank of the next `RefinedGrasps` frame to send (`None`: nothing to send).
    send_next: Option<u16>,
}

const ZERO_GRASP: GraspPoints = GraspPoints {
    p1: Vector3::new(0.0, 0.0, 0.0),
    p2: Vector3::new(0.0, 0.0, 0.0),
    depth: 0.0,
    approach: Vector3::new(0.0, 0.0, 1.0),
};

impl Batch {
    fn new() -> Self {
        Batch {
            id: 0,
            object_id: 0,
            total: 0,
            state: BatchState::Empty,
            grasps: [ZERO_GRASP; MAX_GRASPS_PER_BATCH],
            results: [refine::RefinedGrasp::default(); MAX_GRASPS_PER_BATCH],
            order: [0; MAX_GRASPS_PER_BATCH],
            send_next: None,
        }
    }

    fn clear(&mut self) {
        self.state = BatchState::Empty;
        self.send_next = None;
    }
}

/// A small reply waiting for the transmit buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Small {
    Hello,
    Ack(Ack),
    Error(ErrorReport),
}

/// A fixed ring of small replies.
#[derive(Debug, Clone, Copy)]
struct Outbox {
    items: [Option<Small>; OUTBOX_LEN],
    head: usize,
    len: usize,
}

impl Outbox {
    const fn new() -> Self {
        Outbox { items: [None; OUTBOX_LEN], head: 0, len: 0 }
    }

    fn push(&mut self, item: Small) -> bool {
        if self.len >= OUTBOX_LEN {
            return false;
        }
        if let Some(slot) = self.items.get_mut((self.head + self.len) % OUTBOX_LEN) {
            *slot = Some(item);
            self.len += 1;
            true
        } else {
            false
        }
    }

    fn pop(&mut self) -> Option<Small> {
        if self.len == 0 {
            return None;
        }
        let item = self.items.get_mut(self.head).and_then(Option::take);
        self.head = (self.head + 1) % OUTBOX_LEN;
        self.len -= 1;
        item
    }
}

/// The host-link service. See the [module docs](self).
#[derive(Debug)]
pub struct Service<'m, B> {
    driver: Driver<B>,
    model: Model<'m>,
    decoder: Option<Decoder<'m>>,
    object: Option<Object>,
    config: ServiceConfig,
    batch: Batch,
    decoder_in: LinkDecoder,
    outbox: Outbox,
    tx: [u8; MAX_FRAME_LEN],
    tx_len: usize,
    tx_pos: usize,
    status_seq: u32,
    heartbeat_seq: u32,
    next_status_us: u64,
    next_heartbeat_us: u64,
    host_seen: bool,
    counters: ServiceCounters,
    now_us: u64,
}

/// `detail` of an error about a driver state.
fn state_detail(state: State) -> u32 {
    u32::from(wire_state(state, false).raw())
}

/// The link's name of a driver state (`refining` when a batch is being refined and the
/// fingers are idle).
fn wire_state(state: State, refining: bool) -> DriverState {
    match state {
        State::Idle => DriverState::Idle,
        State::BringUp => DriverState::BringUp,
        State::Ready | State::AtTarget if refining => DriverState::Refining,
        State::Ready | State::AtTarget => DriverState::Ready,
        State::Closing => DriverState::Closing,
        State::ObjectDetected => DriverState::Holding,
        State::Opening => DriverState::Opening,
        State::Stopped | State::EStopped => DriverState::Stopped,
        State::Fault => DriverState::Fault,
    }
}

/// The link's view of a driver fault.
fn wire_fault(fault: &crate::driver::Fault) -> LinkFault {
    let (code, detail) = match fault.kind {
        FaultKind::ActuatorError(e) => (FaultCode::ActuatorError, u32::from(e)),
        // A refused command is an actuator error; the detail carries the command with bit 16
        // set, so it cannot be mistaken for an error code.
        FaultKind::Refused(c) => (FaultCode::ActuatorError, 0x1_0000 | u32::from(u16::from(c))),
        FaultKind::ActuatorTimeout => (FaultCode::ActuatorTimeout, 0),
        FaultKind::StuckFinger => (FaultCode::StuckFinger, 0),
        FaultKind::HostWatchdog => (FaultCode::HostWatchdog, 0),
        FaultKind::EmergencyStop => (FaultCode::EmergencyStop, 0),
    };
    LinkFault { code, address: fault.address.raw(), detail }
}

fn rotation(pose: &Pose) -> Mat3 {
    Mat3::from_row_slice(&pose.rotation)
}

/// The selection key of a refined grasp: lower is better; `None` for an invalid grasp.
fn rank_key(r: &refine::RefinedGrasp, config: &RefineConfig) -> Option<(bool, f32)> {
    if !r.is_valid() || r.pose.is_none() {
        return None;
    }
    let colliding = r.loss.collision != 0.0;
    let score = if colliding { r.loss.total } else { r.loss.grasp_quality(&config.weights) };
    if score.is_finite() { Some((colliding, score)) } else { None }
}

impl<'m, B: ActuatorBus> Service<'m, B> {
    /// A service over `driver` (any state; normally `Idle`) with the decoder `model`.
    pub fn new(
        driver: Driver<B>,
        model: Model<'m>,
        config: ServiceConfig,
    ) -> Result<Self, ServiceError> {
        config.validate()?;
        let latent_dim = model.latent_dim();
        if latent_dim == 0 || latent_dim > MAX_LATENT {
            return Err(ServiceError::LatentSize { latent_dim });
        }
        Ok(Service {
            driver,
            model,
            decoder: None,
            object: None,
            config,
            batch: Batch::new(),
            decoder_in: LinkDecoder::new(),
            outbox: Outbox::new(),
            tx: [0; MAX_FRAME_LEN],
            tx_len: 0,
            tx_pos: 0,
            status_seq: 0,
            heartbeat_seq: 0,
            next_status_us: 0,
            next_heartbeat_us: 0,
            host_seen: false,
            counters: ServiceCounters::default(),
            now_us: 0,
        })
    }

    /// The driver.
    pub fn driver(&self) -> &Driver<B> {
        &self.driver
    }

    /// The driver, mutably (for the runner's shutdown and diagnostics).
    pub fn driver_mut(&mut self) -> &mut Driver<B> {
        &mut self.driver
    }

    /// The configuration.
    pub fn config(&self) -> &ServiceConfig {
        &self.config
    }

    /// Traffic counters.
    pub fn counters(&self) -> ServiceCounters {
        self.counters
    }

    /// The state reported to the host.
    pub fn state(&self) -> DriverState {
        wire_state(self.driver.state(), matches!(self.batch.state, BatchState::Refining { .. }))
    }

    /// `true` while a batch is being refined.
    pub fn is_refining(&self) -> bool {
        matches!(self.batch.state, BatchState::Refining { .. })
    }

    /// Our `Hello`.
    pub fn hello(&self) -> Hello {
        let mut limits = transgrasp_protocol::link::Limits::BUILT;
        limits.fingers = self.driver.config().fingers;
        limits.max_latent = u8::try_from(self.model.latent_dim()).unwrap_or(u8::MAX);
        let mut capabilities = capability::REFINE | capability::EXECUTE;
        if self.config.can_bus {
            capabilities |= capability::CAN_BUS;
        }
        Hello { version: PROTOCOL_VERSION, role: Role::Onboard, limits, capabilities }
    }

    /// Takes bytes from the link at `now_us`; every complete frame is handled at once.
    pub fn receive(&mut self, bytes: &[u8], now_us: u64) {
        self.now_us = self.now_us.max(now_us);
        for &byte in bytes {
            match self.decoder_in.push(byte) {
                None => {}
                Some(Ok(message)) => {
                    self.counters.frames_in = self.counters.frames_in.wrapping_add(1);
                    self.handle(&message, now_us);
                }
                Some(Err(_)) => {
                    self.counters.frames_bad = self.counters.frames_bad.wrapping_add(1);
                    self.refuse(ErrorCode::BadFrame, self.counters.frames_bad);
                }
            }
        }
    }

    /// One iteration of the loop at `now_us`: the driver, refinement, status and heartbeat,
    /// and the next frame to send. Returns the state reported to the host.
    pub fn poll(&mut self, now_us: u64) -> DriverState {
        self.now_us = self.now_us.max(now_us);
        self.driver.poll(now_us);
        self.refine_step();
        self.fill_tx(now_us);
        self.state()
    }

    /// The bytes waiting to be written to the link (one frame, or the rest of it).
    pub fn pending_tx(&self) -> &[u8] {
        self.tx.get(self.tx_pos..self.tx_len).unwrap_or(&[])
    }

    /// Marks `n` bytes of [`Service::pending_tx`] as written; when the frame is out, the next
    /// one is encoded at once (at the time of the last [`Service::poll`]).
    pub fn consume_tx(&mut self, n: usize) {
        self.tx_pos = self.tx_pos.saturating_add(n).min(self.tx_len);
        if self.tx_pos >= self.tx_len {
            let now = self.now_us;
            self.fill_tx(now);
        }
    }

    /// One loop iteration over a non-blocking port: reads what is ready (at most
    /// [`MAX_READ_PER_POLL`] bytes), polls, and writes while the port is ready.
    pub fn poll_io<T>(&mut self, io: &mut T, now_us: u64) -> Result<DriverState, T::Error>
    where
        T: embedded_io::Read
            + embedded_io::ReadReady
            + embedded_io::Write
            + embedded_io::WriteReady,
    {
        let mut chunk = [0u8; READ_CHUNK];
        for _ in 0..MAX_READ_PER_POLL / READ_CHUNK {
            if !io.read_ready()? {
                break;
            }
            let n = io.read(&mut chunk)?;
            if n == 0 {
                break;
            }
            self.receive(chunk.get(..n).unwrap_or(&[]), now_us);
        }
        let state = self.poll(now_us);
        // Each write moves at least one byte or ends the loop: at most one frame and a half.
        for _ in 0..2 * MAX_FRAME_LEN {
            if self.pending_tx().is_empty() || !io.write_ready()? {
                break;
            }
            let n = io.write(self.pending_tx())?;
            if n == 0 {
                break;
            }
            self.consume_tx(n);
        }
        Ok(state)
    }

    /// Stops all motion (emergency stop) and queues a last status: for a runner shutting down.
    pub fn shutdown(&mut self, now_us: u64) {
        self.driver.emergency_stop(now_us);
        self.next_status_us = now_us;
        self.poll(now_us);
    }

    fn queue(&mut self, item: Small) {
        if !self.outbox.push(item) {
            self.counters.tx_dropped = self.counters.tx_dropped.wrapping_add(1);
        }
    }

    fn ack(&mut self, tag: u8, id: u16) {
        self.queue(Small::Ack(Ack { tag, id }));
    }

    fn refuse(&mut self, code: ErrorCode, detail: u32) {
        self.counters.refused = self.counters.refused.wrapping_add(1);
        self.queue(Small::Error(ErrorReport { code, detail }));
    }

    fn handle(&mut self, message: &Message, now_us: u64) {
        if message.validate().is_err() {
            self.refuse(ErrorCode::Invalid, u32::from(message.tag()));
            return;
        }
        match message {
            Message::Hello(h) => self.on_hello(h, now_us),
            Message::SetObject(m) => self.on_set_object(m),
            Message::GraspBatch(m) => self.on_grasp_batch(m),
            Message::ExecuteGrasp(m) => self.on_execute(m.batch_id, m.rank, now_us),
            Message::Stop => {
                self.driver.emergency_stop(now_us);
                self.ack(tag::STOP, 0);
            }
            Message::Release => match self.driver.open(now_us) {
                Ok(()) => self.ack(tag::RELEASE, 0),
                Err(_) => self.refuse_state(),
            },
            Message::Reset => {
                self.driver.bring_up(now_us);
                self.ack(tag::RESET, 0);
            }
            Message::Heartbeat(_) => {
                self.counters.heartbeats = self.counters.heartbeats.wrapping_add(1);
                self.driver.host_heartbeat(now_us);
            }
            // An error report from the host needs no answer (and must not start a ping-pong).
            Message::Error(_) => {}
            Message::RefinedGrasps(_) | Message::Status(_) | Message::Ack(_) => {
                self.refuse(ErrorCode::Unsupported, u32::from(message.tag()));
            }
        }
    }

    /// Refuses a motion request in the driver's current state.
    fn refuse_state(&mut self) {
        let state = self.driver.state();
        let code = if state.is_latched() { ErrorCode::Stopped } else { ErrorCode::Busy };
        self.refuse(code, state_detail(state));
    }

    fn on_hello(&mut self, hello: &Hello, now_us: u64) {
        if hello.version != PROTOCOL_VERSION {
            self.refuse(ErrorCode::UnsupportedVersion, u32::from(PROTOCOL_VERSION));
            return;
        }
        if hello.role != Role::Host {
            self.refuse(ErrorCode::Invalid, u32::from(tag::HELLO));
            return;
        }
        self.host_seen = true;
        self.driver.host_heartbeat(now_us);
        if self.driver.state() == State::Idle {
            self.driver.bring_up(now_us);
        }
        self.queue(Small::Hello);
    }

    fn busy_with_motion(&self) -> bool {
        self.driver.state().is_moving()
    }

    fn on_set_object(&mut self, m: &transgrasp_protocol::link::SetObject) {
        if self.is_refining() || self.busy_with_motion() {
            self.refuse_busy();
            return;
        }
        if m.category != self.config.category || m.latent.len() != self.model.latent_dim() {
            self.refuse(ErrorCode::WrongDecoder, u32::from(m.category.0));
            return;
        }
        match Decoder::new(self.model, &m.latent) {
            Ok(decoder) => {
                self.decoder = Some(decoder);
                self.object = Some(Object { id: m.object_id, scale: m.scale, pose: m.pose });
                self.batch.clear();
                self.ack(tag::SET_OBJECT, m.object_id);
            }
            Err(_) => self.refuse(ErrorCode::WrongDecoder, u32::from(m.category.0)),
        }
    }

    fn refuse_busy(&mut self) {
        let detail = u32::from(self.state().raw());
        self.refuse(ErrorCode::Busy, detail);
    }

    fn on_grasp_batch(&mut self, m: &transgrasp_protocol::link::GraspBatch) {
        let Some(object) = self.object else {
            self.refuse(ErrorCode::NoObject, u32::from(m.object_id));
            return;
        };
        if object.id != m.object_id {
            self.refuse(ErrorCode::NoObject, u32::from(m.object_id));
            return;
        }
        if self.is_refining() || self.busy_with_motion() {
            self.refuse_busy();
            return;
        }
        let b = &mut self.batch;
        let received = match b.state {
            BatchState::Receiving { received } if b.id == m.batch_id && b.total == m.total => {
                received
            }
            // A new batch (or the same id again, restarted).
            _ => {
                b.id = m.batch_id;
                b.object_id = m.object_id;
                b.total = m.total;
                b.send_next = None;
                0
            }
        };
        let mut received = received;
        for (j, g) in m.grasps.iter().enumerate() {
            let i = usize::from(m.first) + j;
            if let Some(slot) = b.grasps.get_mut(i) {
                *slot = GraspPoints::from_wire(g);
                received |= 1u64 << (i % 64);
            }
        }
        let all = if m.total >= 64 { u64::MAX } else { (1u64 << m.total) - 1 };
        b.state = if received & all == all {
            BatchState::Refining { next: 0 }
        } else {
            BatchState::Receiving { received }
        };
        self.ack(tag::GRASP_BATCH, m.batch_id);
    }

    fn on_execute(&mut self, batch_id: u16, rank: u16, now_us: u64) {
        let ranked = match self.batch.state {
            BatchState::Done { ranked } if self.batch.id == batch_id => ranked,
            _ => {
                self.refuse(ErrorCode::NoBatch, u32::from(batch_id));
                return;
            }
        };
        if rank >= ranked {
            self.refuse(ErrorCode::BadRank, u32::from(rank));
            return;
        }
        let width = self
            .batch
            .order
            .get(usize::from(rank))
            .and_then(|&i| self.batch.results.get(usize::from(i)))
            .and_then(|r| r.pose)
            .map(|p| p.width);
        let Some(width) = width else {
            self.refuse(ErrorCode::BadRank, u32::from(rank));
            return;
        };
        let target = self.config.close_target(width);
        match self.driver.close_to_width(target, now_us) {
            Ok(()) => self.ack(tag::EXECUTE_GRASP, batch_id),
            Err(_) => self.refuse_state(),
        }
    }

    /// Refines the next grasps of a complete batch; ranks it after the last.
    fn refine_step(&mut self) {
        let BatchState::Refining { next } = self.batch.state else { return };
        let (Some(decoder), Some(object)) = (self.decoder.as_ref(), self.object) else {
            self.batch.clear();
            return;
        };
        let sdf = Scaled { inner: decoder, scale: object.scale };
        let mut next = next;
        for _ in 0..self.config.grasps_per_poll {
            if next >= self.batch.total {
                break;
            }
            let i = usize::from(next);
            if let (Some(g), Some(out)) = (self.batch.grasps.get(i), self.batch.results.get_mut(i))
            {
                *out = refine::refine_grasp(&sdf, &self.config.gripper, g, &self.config.refine)
                    .unwrap_or_default();
            }
            self.counters.grasps_refined = self.counters.grasps_refined.wrapping_add(1);
            next += 1;
        }
        if next < self.batch.total {
            self.batch.state = BatchState::Refining { next };
            return;
        }
        let ranked = self.rank();
        self.batch.state = BatchState::Done { ranked };
        self.batch.send_next = Some(0);
        self.counters.batches = self.counters.batches.wrapping_add(1);
    }

    /// Sorts the valid results (insertion sort: stable, at most 64 entries, no allocation).
    fn rank(&mut self) -> u16 {
        let total = usize::from(self.batch.total).min(MAX_GRASPS_PER_BATCH);
        let config = self.config.refine;
        let results = &self.batch.results;
        let key = |i: u8| results.get(usize::from(i)).and_then(|r| rank_key(r, &config));
        let mut n = 0usize;
        for i in 0..total {
            let idx = u8::try_from(i).unwrap_or(u8::MAX);
            let Some(k) = key(idx) else { continue };
            // Insert after every entry that is not worse.
            let mut pos = n;
            while pos > 0 {
                let prev = self.batch.order.get(pos - 1).copied().unwrap_or(0);
                let Some(pk) = key(prev) else { break };
                let worse = (pk.0 && !k.0) || (pk.0 == k.0 && pk.1 > k.1);
                if !worse {
                    break;
                }
                if let Some(slot) = self.batch.order.get_mut(pos) {
                    *slot = prev;
                }
                pos -= 1;
            }
            if let Some(slot) = self.batch.order.get_mut(pos) {
                *slot = idx;
            }
            n += 1;
        }
        u16::try_from(n).unwrap_or(0)
    }

    /// The refined grasp of result `i` in the robot base frame.
    fn wire_refined(&self, i: usize) -> Option<RefinedGrasp> {
        let r = self.batch.results.get(i)?;
        let pose = r.pose?;
        let object = self.object?;
        let r_obj = rotation(&object.pose);
        let t_obj = Vec3::from(object.pose.translation);
        let in_base = GraspPose {
            rotation: r_obj * pose.rotation,
            translation: r_obj * pose.translation + t_obj,
            width: pose.width,
        };
        Some(RefinedGrasp {
            source_index: u16::try_from(i).unwrap_or(u16::MAX),
            grasp: in_base.to_wire(),
            losses: RefineLosses {
                anti: r.loss.anti,
                touch: r.loss.touch,
                collision: r.loss.collision,
                reg: r.loss.reg,
                total: r.loss.total,
            },
            collision: r.loss.collision != 0.0,
        })
    }

    /// The next `RefinedGrasps` frame, advancing `send_next`.
    fn next_refined_frame(&mut self) -> Option<Message> {
        let first = self.batch.send_next?;
        let BatchState::Done { ranked } = self.batch.state else {
            self.batch.send_next = None;
            return None;
        };
        let mut frame = RefinedGrasps {
            batch_id: self.batch.id,
            first,
            total: ranked,
            grasps: heapless::Vec::new(),
        };
        let end = first.saturating_add(GRASPS_PER_FRAME as u16).min(ranked);
        for rank in first..end {
            let i = self.batch.order.get(usize::from(rank)).copied().unwrap_or(0);
            if let Some(g) = self.wire_refined(usize::from(i)) {
                // Capacity is GRASPS_PER_FRAME: never full here.
                let _ = frame.grasps.push(g);
            }
        }
        self.batch.send_next = if end < ranked { Some(end) } else { None };
        Some(Message::RefinedGrasps(frame))
    }

    fn status(&mut self, now_us: u64) -> Message {
        let s = self.driver.status();
        let mut fingers = heapless::Vec::new();
        for f in s.fingers() {
            let _ =
                fingers.push(FingerStatus { position: f.position.radians(), current: f.current_a });
        }
        let mut faults = heapless::Vec::new();
        for f in s.faults.iter() {
            let _ = faults.push(wire_fault(f));
        }
        let seq = self.status_seq;
        self.status_seq = self.status_seq.wrapping_add(1);
        Message::Status(Status {
            seq,
            timestamp_us: now_us,
            state: self.state(),
            fingers,
            object_detected: s.object_detected,
            faults,
        })
    }

    /// Encodes the next frame when the transmit buffer is empty: replies first, then refined
    /// grasps, then a due status, then a due heartbeat.
    fn fill_tx(&mut self, now_us: u64) {
        if self.tx_pos < self.tx_len {
            return;
        }
        self.tx_len = 0;
        self.tx_pos = 0;
        let message = if let Some(small) = self.outbox.pop() {
            match small {
                Small::Hello => Message::Hello(self.hello()),
                Small::Ack(a) => Message::Ack(a),
                Small::Error(e) => Message::Error(e),
            }
        } else if let Some(frame) = self.next_refined_frame() {
            frame
        } else if self.host_seen && now_us >= self.next_status_us {
            self.next_status_us = now_us.saturating_add(self.config.status_period_us);
            self.status(now_us)
        } else if self.host_seen && now_us >= self.next_heartbeat_us {
            self.next_heartbeat_us = now_us.saturating_add(self.config.heartbeat_period_us);
            let seq = self.heartbeat_seq;
            self.heartbeat_seq = self.heartbeat_seq.wrapping_add(1);
            Message::Heartbeat(Heartbeat { seq })
        } else {
            return;
        };
        // A MAX_FRAME_LEN buffer holds every message: encoding cannot fail.
        if let Ok(n) = encode_frame(&message, &mut self.tx) {
            self.tx_len = n;
            self.counters.frames_out = self.counters.frames_out.wrapping_add(1);
        }
    }
}
