//! The host link: messages between the host (`transgrasp`) and the onboard core, and their
//! framing (postcard, then CRC-32C, then COBS; see [`frame`] and `SPEC.md`).
//!
//! One [`Message`] enum serves both directions; each variant says who sends it. The postcard
//! encoding of a message is its variant index (a varint, one byte here) followed by its fields
//! in declaration order: integers `u16`/`u32`/`u64` as varints, `u8` and `bool` as one byte,
//! `f32` as 4 little-endian bytes, fixed arrays as their elements, `heapless::Vec` as a varint
//! length and its elements. Field order is part of the protocol: reordering is a version bump.
//!
//! Every message type has a tight upper bound on its encoded size, [`MaxEncodedLen`]; the tests
//! build the largest instance of each and check it encodes to exactly that many bytes.
//! [`Message::validate`] checks what the type system cannot: finite numbers and index ranges.
//!
//! Panic contract: nothing in this module or [`frame`] panics, on any input.

pub mod frame;

use core::fmt;

use heapless::Vec;
use serde::{Deserialize, Serialize};

use crate::types::{
    CategoryId, GRASPS_PER_FRAME, Grasp, GraspPoints, MAX_FAULTS, MAX_FINGERS,
    MAX_GRASPS_PER_BATCH, MAX_LATENT, Pose, RefineLosses,
};
use crate::wire_enum::wire_enum;

pub use frame::{
    DecodeError, EncodeError, Feed, LinkDecoder, MAX_FRAME_LEN, decode_frame, encode_frame,
};

/// Version of the link protocol described in `SPEC.md`. Both ends send it in [`Hello`]; a peer
/// with another version answers [`ErrorCode::UnsupportedVersion`].
pub const PROTOCOL_VERSION: u16 = 1;

/// Upper bound on the postcard-encoded size of a value (the payload, before CRC and COBS).
pub trait MaxEncodedLen {
    /// The largest number of bytes any value of this type encodes to.
    const MAX_ENCODED_LEN: usize;
}

/// Largest postcard varint of a `u16`, `u32`, `u64`.
const VARINT_U16: usize = 3;
const VARINT_U32: usize = 5;
const VARINT_U64: usize = 10;
/// Length prefix of a `heapless::Vec` with at most 127 elements.
const SHORT_LEN: usize = 1;
const F32: usize = 4;

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

impl MaxEncodedLen for Pose {
    const MAX_ENCODED_LEN: usize = 12 * F32;
}
impl MaxEncodedLen for Grasp {
    const MAX_ENCODED_LEN: usize = Pose::MAX_ENCODED_LEN + F32;
}
impl MaxEncodedLen for GraspPoints {
    const MAX_ENCODED_LEN: usize = 10 * F32;
}
impl MaxEncodedLen for RefineLosses {
    const MAX_ENCODED_LEN: usize = 5 * F32;
}
impl MaxEncodedLen for CategoryId {
    const MAX_ENCODED_LEN: usize = VARINT_U16;
}

wire_enum! {
    /// Which end of the link sent a [`Hello`].
    pub enum Role(u8) {
        /// The host (`transgrasp`).
        Host = 0,
        /// The onboard core.
        Onboard = 1,
    }
}

/// Capability bits of [`Hello::capabilities`].
pub mod capability {
    /// The sender refines grasps (the onboard core).
    pub const REFINE: u32 = 1 << 0;
    /// The sender executes grasps with a gripper.
    pub const EXECUTE: u32 = 1 << 1;
    /// The sender can also move the arm's joints.
    pub const ARM: u32 = 1 << 2;
    /// The actuator bus is CAN (else serial).
    pub const CAN_BUS: u32 = 1 << 3;
}

/// The capacities a peer was built with. Each side sends its own; the smaller value of each
/// field is what the two can exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Limits {
    /// Largest frame the sender can receive (bytes on the wire, delimiter included).
    pub max_frame_len: u16,
    /// Largest latent code (`f32`s).
    pub max_latent: u8,
    /// Most grasps in one batch.
    pub max_grasps_per_batch: u16,
    /// Most grasps in one frame.
    pub grasps_per_frame: u8,
    /// Fingers the gripper has (0 for a host).
    pub fingers: u8,
}

impl Limits {
    /// The limits of this build of the protocol crate.
    pub const BUILT: Limits = Limits {
        max_frame_len: MAX_FRAME_LEN as u16,
        max_latent: MAX_LATENT as u8,
        max_grasps_per_batch: MAX_GRASPS_PER_BATCH as u16,
        grasps_per_frame: GRASPS_PER_FRAME as u8,
        fingers: MAX_FINGERS as u8,
    };
}

impl MaxEncodedLen for Limits {
    const MAX_ENCODED_LEN: usize = VARINT_U16 + 1 + VARINT_U16 + 1 + 1;
}

/// Both directions, first message after the port opens (and again after a reset): protocol
/// version, role, limits and capabilities. The receiver answers with its own `Hello`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hello {
    /// [`PROTOCOL_VERSION`] of the sender.
    pub version: u16,
    /// Who is speaking.
    pub role: Role,
    /// The sender's capacities.
    pub limits: Limits,
    /// [`capability`] bits.
    pub capabilities: u32,
}

impl MaxEncodedLen for Hello {
    const MAX_ENCODED_LEN: usize = VARINT_U16 + 1 + Limits::MAX_ENCODED_LEN + VARINT_U32;
}

/// Host to onboard: the object to grasp. The onboard decoder reconstructs its shape from the
/// latent code; `scale` converts the object frame (m) to shape space (`p_shape = p / scale`);
/// `pose` is the object frame in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetObject {
    /// Host-chosen id, echoed in [`Ack`] and referenced by [`GraspBatch::object_id`].
    pub object_id: u16,
    /// The object's category (selects the onboard decoder).
    pub category: CategoryId,
    /// Latent shape code `z_t` (at most [`MAX_LATENT`] values).
    pub latent: Vec<f32, MAX_LATENT>,
    /// Object size `s` (bounding-box diagonal, m): strictly positive.
    pub scale: f32,
    /// Object frame in the robot base frame.
    pub pose: Pose,
}

impl MaxEncodedLen for SetObject {
    const MAX_ENCODED_LEN: usize = VARINT_U16
        + CategoryId::MAX_ENCODED_LEN
        + SHORT_LEN
        + MAX_LATENT * F32
        + F32
        + Pose::MAX_ENCODED_LEN;
}

/// Host to onboard: one frame of transferred grasps `g_t` (object frame, metres).
///
/// A batch of `total` grasps is sent as frames of at most [`GRASPS_PER_FRAME`]; the grasp at
/// `grasps[j]` has index `first + j` in the batch. The batch is complete when every index in
/// `0..total` has arrived; the onboard core then refines it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraspBatch {
    /// Host-chosen batch id.
    pub batch_id: u16,
    /// The [`SetObject::object_id`] these grasps belong to.
    pub object_id: u16,
    /// Index of `grasps[0]` in the batch.
    pub first: u16,
    /// Grasps in the whole batch (at most [`MAX_GRASPS_PER_BATCH`]).
    pub total: u16,
    /// The grasps of this frame.
    pub grasps: Vec<GraspPoints, GRASPS_PER_FRAME>,
}

impl MaxEncodedLen for GraspBatch {
    const MAX_ENCODED_LEN: usize =
        4 * VARINT_U16 + SHORT_LEN + GRASPS_PER_FRAME * GraspPoints::MAX_ENCODED_LEN;
}

/// One refined grasp, as the onboard core selected it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefinedGrasp {
    /// Index of the transferred grasp (in its [`GraspBatch`]) this one was refined from.
    pub source_index: u16,
    /// The refined grasp `(R, t, width)`: the gripper frame in the robot base frame.
    pub grasp: Grasp,
    /// Losses after the last refinement step.
    pub losses: RefineLosses,
    /// `true` when the gripper collides with the object at this pose.
    pub collision: bool,
}

impl MaxEncodedLen for RefinedGrasp {
    const MAX_ENCODED_LEN: usize =
        VARINT_U16 + Grasp::MAX_ENCODED_LEN + RefineLosses::MAX_ENCODED_LEN + 1;
}

/// Onboard to host: one frame of the ranked, refined grasps of a batch. Rank 0 is the best
/// (collision-free first, then lowest `anti + touch`); `grasps[j]` has rank `first + j`, and
/// `total` grasps are ranked in all.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefinedGrasps {
    /// The [`GraspBatch::batch_id`] these come from.
    pub batch_id: u16,
    /// Rank of `grasps[0]`.
    pub first: u16,
    /// Ranked grasps in all.
    pub total: u16,
    /// The grasps of this frame, best first.
    pub grasps: Vec<RefinedGrasp, GRASPS_PER_FRAME>,
}

impl MaxEncodedLen for RefinedGrasps {
    const MAX_ENCODED_LEN: usize =
        3 * VARINT_U16 + SHORT_LEN + GRASPS_PER_FRAME * RefinedGrasp::MAX_ENCODED_LEN;
}

/// Host to onboard: execute the refined grasp of rank `rank` of batch `batch_id`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExecuteGrasp {
    /// The batch.
    pub batch_id: u16,
    /// Rank in [`RefinedGrasps`] (0 = best).
    pub rank: u16,
}

impl MaxEncodedLen for ExecuteGrasp {
    const MAX_ENCODED_LEN: usize = 2 * VARINT_U16;
}

wire_enum! {
    /// State of the onboard state machine, as reported in [`Status`].
    pub enum DriverState(u8) {
        /// Powered, bus not yet brought up.
        Idle = 0,
        /// Setting addresses and starting servos on the actuator bus.
        BringUp = 1,
        /// Bus up, fingers open, waiting for an object and grasps.
        Ready = 2,
        /// Refining a batch.
        Refining = 3,
        /// Moving to a grasp (arm) before closing.
        Approaching = 4,
        /// Closing the fingers towards the grasp width.
        Closing = 5,
        /// Fingers stopped on an object and holding it.
        Holding = 6,
        /// Opening the fingers.
        Opening = 7,
        /// Stopped by a [`Message::Stop`] or the watchdog; needs [`Message::Reset`].
        Stopped = 8,
        /// An actuator fault that clearing did not fix; needs [`Message::Reset`].
        Fault = 9,
    }
}

/// One finger's read-back.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FingerStatus {
    /// Finger angle (rad): 0 open, 80 degrees closed (see `jaco::FingerPosition`).
    pub position: f32,
    /// Motor current (A).
    pub current: f32,
}

impl MaxEncodedLen for FingerStatus {
    const MAX_ENCODED_LEN: usize = 2 * F32;
}

wire_enum! {
    /// What a [`Fault`] is about.
    pub enum FaultCode(u16) {
        /// An actuator reported an error (`detail`: its `jaco::ErrorCode` number).
        ActuatorError = 1,
        /// An actuator did not answer within its time-out and retries.
        ActuatorTimeout = 2,
        /// No host heartbeat for 250 ms: motion stopped.
        HostWatchdog = 3,
        /// A [`Message::Stop`] stopped motion.
        EmergencyStop = 4,
        /// The actuator bus failed (CAN bus-off, serial port error; `detail`: driver specific).
        BusError = 5,
        /// A finger did not move when commanded.
        StuckFinger = 6,
    }
}

/// One fault the onboard core holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fault {
    /// What happened.
    pub code: FaultCode,
    /// Bus address of the actuator concerned (`0x00` when none).
    pub address: u8,
    /// Code-specific detail.
    pub detail: u32,
}

impl MaxEncodedLen for Fault {
    const MAX_ENCODED_LEN: usize = VARINT_U16 + 1 + VARINT_U32;
}

/// Onboard to host, streamed at a fixed rate: the state machine, the fingers and the faults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// Increments by one per status message (wrapping): gaps show lost frames.
    pub seq: u32,
    /// Onboard clock (µs since boot).
    pub timestamp_us: u64,
    /// State machine state.
    pub state: DriverState,
    /// Per finger, in address order (0x16, 0x17, 0x18).
    pub fingers: Vec<FingerStatus, MAX_FINGERS>,
    /// The fingers stopped short of their target with rising current: an object is held.
    pub object_detected: bool,
    /// Active faults (at most [`MAX_FAULTS`]; the oldest are kept).
    pub faults: Vec<Fault, MAX_FAULTS>,
}

impl MaxEncodedLen for Status {
    const MAX_ENCODED_LEN: usize = VARINT_U32
        + VARINT_U64
        + 1
        + SHORT_LEN
        + MAX_FINGERS * FingerStatus::MAX_ENCODED_LEN
        + 1
        + SHORT_LEN
        + MAX_FAULTS * Fault::MAX_ENCODED_LEN;
}

/// Both directions, at least every 100 ms: the onboard core stops all motion when it has not
/// heard a host heartbeat for 250 ms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// The sender's counter, +1 per heartbeat (wrapping).
    pub seq: u32,
}

impl MaxEncodedLen for Heartbeat {
    const MAX_ENCODED_LEN: usize = VARINT_U32;
}

/// Onboard to host: a request was accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    /// [`Message::tag`] of the accepted message.
    pub tag: u8,
    /// Its id (`object_id`, `batch_id`, or 0 when it has none).
    pub id: u16,
}

impl MaxEncodedLen for Ack {
    const MAX_ENCODED_LEN: usize = 1 + VARINT_U16;
}

wire_enum! {
    /// Why a request was refused (in [`ErrorReport`]).
    pub enum ErrorCode(u16) {
        /// A frame failed to decode (COBS, CRC or postcard); `detail`: frames lost so far.
        BadFrame = 1,
        /// The peer's [`PROTOCOL_VERSION`] is not ours; `detail`: our version.
        UnsupportedVersion = 2,
        /// A field exceeds a limit or is not finite; `detail`: the [`Message::tag`].
        Invalid = 3,
        /// Grasps or an execute request arrived before [`SetObject`].
        NoObject = 4,
        /// The batch id is unknown or incomplete; `detail`: the batch id.
        NoBatch = 5,
        /// The rank does not exist in the batch; `detail`: the rank.
        BadRank = 6,
        /// The request needs the idle or ready state; `detail`: the current `DriverState`.
        Busy = 7,
        /// Motion is stopped ([`DriverState::Stopped`] or `Fault`): send [`Message::Reset`].
        Stopped = 8,
        /// This peer does not implement the request; `detail`: the [`Message::tag`].
        Unsupported = 9,
        /// A latent code of another category or size than the onboard decoder's.
        WrongDecoder = 10,
    }
}

/// Both directions: a request was refused, or a frame was bad.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorReport {
    /// What went wrong.
    pub code: ErrorCode,
    /// Code-specific detail (see [`ErrorCode`]).
    pub detail: u32,
}

impl MaxEncodedLen for ErrorReport {
    const MAX_ENCODED_LEN: usize = VARINT_U16 + VARINT_U32;
}

/// Every message of the host link. The variant index is the message tag on the wire
/// ([`Message::tag`]); new variants are only ever appended.
///
/// A `Message` is about 1.3 KB whatever its variant: without allocation there is no boxing the
/// large batch variants, and a receiver holds one decoded message at a time anyway.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Message {
    /// Tag 0, both directions.
    Hello(Hello),
    /// Tag 1, host to onboard.
    SetObject(SetObject),
    /// Tag 2, host to onboard.
    GraspBatch(GraspBatch),
    /// Tag 3, onboard to host.
    RefinedGrasps(RefinedGrasps),
    /// Tag 4, host to onboard.
    ExecuteGrasp(ExecuteGrasp),
    /// Tag 5, onboard to host.
    Status(Status),
    /// Tag 6, host to onboard: emergency stop, all motion stops now.
    Stop,
    /// Tag 7, host to onboard: open the fingers (release the object).
    Release,
    /// Tag 8, host to onboard: clear faults and a stop, bring the bus up again.
    Reset,
    /// Tag 9, both directions.
    Heartbeat(Heartbeat),
    /// Tag 10, onboard to host.
    Ack(Ack),
    /// Tag 11, both directions.
    Error(ErrorReport),
}

impl MaxEncodedLen for Message {
    const MAX_ENCODED_LEN: usize = 1 + max(
        max(
            max(Hello::MAX_ENCODED_LEN, SetObject::MAX_ENCODED_LEN),
            max(GraspBatch::MAX_ENCODED_LEN, RefinedGrasps::MAX_ENCODED_LEN),
        ),
        max(
            max(ExecuteGrasp::MAX_ENCODED_LEN, Status::MAX_ENCODED_LEN),
            max(
                Heartbeat::MAX_ENCODED_LEN,
                max(Ack::MAX_ENCODED_LEN, ErrorReport::MAX_ENCODED_LEN),
            ),
        ),
    );
}

/// Tags of [`Message`] variants (the first byte of every payload).
pub mod tag {
    /// [`super::Message::Hello`].
    pub const HELLO: u8 = 0;
    /// [`super::Message::SetObject`].
    pub const SET_OBJECT: u8 = 1;
    /// [`super::Message::GraspBatch`].
    pub const GRASP_BATCH: u8 = 2;
    /// [`super::Message::RefinedGrasps`].
    pub const REFINED_GRASPS: u8 = 3;
    /// [`super::Message::ExecuteGrasp`].
    pub const EXECUTE_GRASP: u8 = 4;
    /// [`super::Message::Status`].
    pub const STATUS: u8 = 5;
    /// [`super::Message::Stop`].
    pub const STOP: u8 = 6;
    /// [`super::Message::Release`].
    pub const RELEASE: u8 = 7;
    /// [`super::Message::Reset`].
    pub const RESET: u8 = 8;
    /// [`super::Message::Heartbeat`].
    pub const HEARTBEAT: u8 = 9;
    /// [`super::Message::Ack`].
    pub const ACK: u8 = 10;
    /// [`super::Message::Error`].
    pub const ERROR: u8 = 11;
}

impl Message {
    /// The message tag: the postcard variant index, the first payload byte.
    pub fn tag(&self) -> u8 {
        match self {
            Message::Hello(_) => tag::HELLO,
            Message::SetObject(_) => tag::SET_OBJECT,
            Message::GraspBatch(_) => tag::GRASP_BATCH,
            Message::RefinedGrasps(_) => tag::REFINED_GRASPS,
            Message::ExecuteGrasp(_) => tag::EXECUTE_GRASP,
            Message::Status(_) => tag::STATUS,
            Message::Stop => tag::STOP,
            Message::Release => tag::RELEASE,
            Message::Reset => tag::RESET,
            Message::Heartbeat(_) => tag::HEARTBEAT,
            Message::Ack(_) => tag::ACK,
            Message::Error(_) => tag::ERROR,
        }
    }

    /// Checks what decoding cannot: every float finite, `scale > 0`, a non-empty latent code,
    /// and batch and rank ranges inside their totals and limits.
    pub fn validate(&self) -> Result<(), InvalidMessage> {
        match self {
            Message::SetObject(m) => {
                if m.latent.is_empty() {
                    return Err(InvalidMessage::EmptyLatent);
                }
                if !m.latent.iter().all(|v| v.is_finite()) || !m.pose.is_finite() {
                    return Err(InvalidMessage::NonFinite);
                }
                if !(m.scale.is_finite() && m.scale > 0.0) {
                    return Err(InvalidMessage::BadScale);
                }
                Ok(())
            }
            Message::GraspBatch(m) => {
                check_range(m.first, m.grasps.len(), m.total)?;
                if m.grasps.iter().all(GraspPoints::is_finite) {
                    Ok(())
                } else {
                    Err(InvalidMessage::NonFinite)
                }
            }
            Message::RefinedGrasps(m) => {
                check_range(m.first, m.grasps.len(), m.total)?;
                let finite = m.grasps.iter().all(|g| g.grasp.is_finite() && g.losses.is_finite());
                if finite { Ok(()) } else { Err(InvalidMessage::NonFinite) }
            }
            Message::ExecuteGrasp(m) => {
                if usize::from(m.rank) < MAX_GRASPS_PER_BATCH {
                    Ok(())
                } else {
                    Err(InvalidMessage::OutOfRange)
                }
            }
            Message::Status(m) => {
                let finite =
                    m.fingers.iter().all(|f| f.position.is_finite() && f.current.is_finite());
                if finite { Ok(()) } else { Err(InvalidMessage::NonFinite) }
            }
            Message::Hello(_)
            | Message::Stop
            | Message::Release
            | Message::Reset
            | Message::Heartbeat(_)
            | Message::Ack(_)
            | Message::Error(_) => Ok(()),
        }
    }
}

fn check_range(first: u16, len: usize, total: u16) -> Result<(), InvalidMessage> {
    let total = usize::from(total);
    if total > MAX_GRASPS_PER_BATCH {
        return Err(InvalidMessage::TooManyGrasps);
    }
    if usize::from(first).saturating_add(len) > total {
        return Err(InvalidMessage::OutOfRange);
    }
    Ok(())
}

/// Why a decoded message is not acceptable ([`Message::validate`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum InvalidMessage {
    /// A float is NaN or infinite.
    NonFinite,
    /// `SetObject::scale` is not a positive finite number.
    BadScale,
    /// `SetObject::latent` is empty.
    EmptyLatent,
    /// A batch announces more than [`MAX_GRASPS_PER_BATCH`] grasps.
    TooManyGrasps,
    /// `first + grasps.len()` exceeds `total`, or a rank is beyond the batch limit.
    OutOfRange,
}

impl fmt::Display for InvalidMessage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            InvalidMessage::NonFinite => "message holds a NaN or infinite number",
            InvalidMessage::BadScale => "object scale must be a positive finite number (metres)",
            InvalidMessage::EmptyLatent => "latent code is empty",
            InvalidMessage::TooManyGrasps => {
                "batch announces more grasps than MAX_GRASPS_PER_BATCH"
            }
            InvalidMessage::OutOfRange => "grasp index or rank outside its batch",
        })
    }
}

impl core::error::Error for InvalidMessage {}
