//! The service over an in-memory link and a scripted pair of fingers.

use std::collections::VecDeque;
use std::vec::Vec;

use proptest::prelude::*;
use transgrasp_protocol::jaco::{ActuatorRepr, ActuatorState, Address, Payload};
use transgrasp_protocol::link::{
    DriverState, ErrorCode, ExecuteGrasp, FaultCode, GraspBatch, Heartbeat, Hello, Limits,
    LinkDecoder, Message, PROTOCOL_VERSION, RefinedGrasp, Role, SetObject, encode_frame, tag,
};
use transgrasp_protocol::types::{CategoryId, GraspPoints as WireGraspPoints, Pose};

use super::*;
use crate::driver::{BusError, DriverConfig};
use crate::quant::synth::{SynthShape, random_latent, random_model};

/// Loop period of the tests (µs).
const TICK_US: u64 = 1_000;
/// Finger motion per position command (bus units; 6,800 is fully closed).
const FINGER_STEP: f32 = 120.0;
/// Fingers stop on the test object here (bus units).
const OBJECT_UNITS: f32 = 3_000.0;

/// Two fingers that answer every request at once; a position command moves them by
/// `FINGER_STEP` towards the target unless the object stops them (then the current rises).
#[derive(Debug, Default)]
struct FakeFingers {
    replies: VecDeque<ActuatorRepr>,
    position: [f32; 3],
    object: Option<f32>,
    /// When set, requests get no answer (a dead bus).
    mute: bool,
}

impl ActuatorBus for FakeFingers {
    fn send(&mut self, m: &ActuatorRepr, _now_us: u64) -> Result<(), BusError> {
        if self.mute {
            return Ok(());
        }
        let Some(i) = m.destination.finger_index().map(usize::from) else {
            return Err(BusError::Misrouted);
        };
        let state = |position: f32, current: f32| ActuatorState {
            current,
            position,
            speed: 0.0,
            torque: 0.0,
        };
        let payload = match m.payload {
            Payload::GetActualPosition => Payload::ActualPosition(state(self.position[i], 0.1)),
            Payload::PositionCommand { target } => {
                let p = self.position[i];
                let mut next = if target > p {
                    (p + FINGER_STEP).min(target)
                } else {
                    (p - FINGER_STEP).max(target)
                };
                let mut current = 0.1;
                if let Some(stop) = self.object
                    && next > stop
                {
                    next = stop;
                    current = 0.8;
                }
                self.position[i] = next;
                Payload::PositionReply(state(next, current))
            }
            other => Payload::Ack { command: other.command() },
        };
        self.replies.push_back(ActuatorRepr {
            source: m.destination,
            destination: Address::CONTROLLER,
            payload,
        });
        Ok(())
    }

    fn receive(&mut self, _now_us: u64) -> Result<Option<ActuatorRepr>, BusError> {
        Ok(self.replies.pop_front())
    }
}

/// The in-memory link: bytes to the service and bytes from it, with a bounded write side.
#[derive(Debug, Default)]
struct Pipe {
    to_service: VecDeque<u8>,
    from_service: VecDeque<u8>,
}

impl embedded_io::ErrorType for Pipe {
    type Error = core::convert::Infallible;
}

impl embedded_io::Read for Pipe {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, Self::Error> {
        let n = buf.len().min(self.to_service.len());
        for b in buf.iter_mut().take(n) {
            *b = self.to_service.pop_front().unwrap_or(0);
        }
        Ok(n)
    }
}

impl embedded_io::ReadReady for Pipe {
    fn read_ready(&mut self) -> Result<bool, Self::Error> {
        Ok(!self.to_service.is_empty())
    }
}

impl embedded_io::Write for Pipe {
    fn write(&mut self, buf: &[u8]) -> Result<usize, Self::Error> {
        // A slow port: at most 200 bytes per call.
        let n = buf.len().min(200);
        self.from_service.extend(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }
}

impl embedded_io::WriteReady for Pipe {
    fn write_ready(&mut self) -> Result<bool, Self::Error> {
        Ok(self.from_service.len() < 8 * 1024)
    }
}

/// A host, the link and a service at a simulated time.
struct Rig<'m> {
    service: Service<'m, FakeFingers>,
    pipe: Pipe,
    host_rx: LinkDecoder,
    received: Vec<Message>,
    now_us: u64,
    heartbeat_seq: u32,
}

const LATENT: usize = 8;

fn model_bytes() -> Vec<u8> {
    let shape = SynthShape {
        latent_dim: LATENT,
        template_hidden: std::vec![16, 16],
        deform_hidden: std::vec![16, 16],
        activation: crate::quant::Activation::Sine,
    };
    random_model(7, &shape).unwrap()
}

fn config() -> ServiceConfig {
    let mut c = ServiceConfig::DEFAULT;
    // Fewer gripper points: these tests check the service, not refinement.
    c.refine.point_counts = crate::gripper_points::PointCounts { palm: 10, per_finger: 20 };
    c.grasps_per_poll = 4;
    c
}

impl<'m> Rig<'m> {
    fn new(bytes: &'m [u8]) -> Self {
        let model = Model::parse(bytes).unwrap();
        let driver = Driver::new(FakeFingers::default(), DriverConfig::KG2).unwrap();
        Rig {
            service: Service::new(driver, model, config()).unwrap(),
            pipe: Pipe::default(),
            host_rx: LinkDecoder::new(),
            received: Vec::new(),
            now_us: 0,
            heartbeat_seq: 0,
        }
    }

    fn send(&mut self, m: &Message) {
        let mut frame = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(m, &mut frame).unwrap();
        self.pipe.to_service.extend(&frame[..n]);
    }

    /// Runs the loop for `ms` milliseconds, with host heartbeats every 50 ms if `heartbeats`.
    fn run(&mut self, ms: u64, heartbeats: bool) {
        for _ in 0..ms {
            self.now_us += TICK_US;
            if heartbeats && self.now_us.is_multiple_of(50_000) {
                self.heartbeat_seq += 1;
                let hb = Message::Heartbeat(Heartbeat { seq: self.heartbeat_seq });
                self.send(&hb);
            }
            self.service.poll_io(&mut self.pipe, self.now_us).unwrap();
            let bytes: Vec<u8> = self.pipe.from_service.drain(..).collect();
            for r in self.host_rx.feed(&bytes) {
                self.received.push(r.expect("the service sends only valid frames"));
            }
        }
    }

    fn take(&mut self) -> Vec<Message> {
        core::mem::take(&mut self.received)
    }

    fn hello(&mut self) {
        let hello = Message::Hello(Hello {
            version: PROTOCOL_VERSION,
            role: Role::Host,
            limits: Limits::BUILT,
            capabilities: 0,
        });
        self.send(&hello);
        self.run(100, true);
    }

    fn set_object(&mut self, scale: f32) {
        let latent = random_latent(3, LATENT);
        let m = Message::SetObject(SetObject {
            object_id: 5,
            category: CategoryId::MUG,
            latent: heapless::Vec::from_slice(&latent).unwrap(),
            scale,
            pose: Pose {
                rotation: [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                translation: [0.4, 0.1, 0.05],
            },
        });
        self.send(&m);
    }
}

fn errors(ms: &[Message]) -> Vec<ErrorCode> {
    ms.iter().filter_map(|m| if let Message::Error(e) = m { Some(e.code) } else { None }).collect()
}

fn acks(ms: &[Message]) -> Vec<(u8, u16)> {
    ms.iter()
        .filter_map(|m| if let Message::Ack(a) = m { Some((a.tag, a.id)) } else { None })
        .collect()
}

fn last_status(ms: &[Message]) -> Option<&transgrasp_protocol::link::Status> {
    ms.iter().rev().find_map(|m| if let Message::Status(s) = m { Some(s) } else { None })
}

/// `n` grasps across a 6 cm object at the origin: closing directions spread around z.
fn grasps(n: usize) -> Vec<WireGraspPoints> {
    (0..n)
        .map(|i| {
            let a = i as f32 * 0.37;
            let (s, c) = (a.sin(), a.cos());
            WireGraspPoints {
                p1: [-0.03 * c, -0.03 * s, 0.01],
                p2: [0.03 * c, 0.03 * s, 0.01],
                depth: 0.17,
                approach: [0.0, 0.0, -1.0],
            }
        })
        .collect()
}

fn batch_frames(batch_id: u16, object_id: u16, all: &[WireGraspPoints]) -> Vec<Message> {
    all.chunks(GRASPS_PER_FRAME)
        .enumerate()
        .map(|(k, chunk)| {
            Message::GraspBatch(GraspBatch {
                batch_id,
                object_id,
                first: (k * GRASPS_PER_FRAME) as u16,
                total: all.len() as u16,
                grasps: heapless::Vec::from_slice(chunk).unwrap(),
            })
        })
        .collect()
}

#[test]
fn hello_is_answered_and_brings_the_bus_up() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.run(20, false);
    assert!(rig.take().is_empty(), "silent until the host says hello");
    assert_eq!(rig.service.driver().state(), State::Idle);
    rig.hello();
    let got = rig.take();
    let Some(Message::Hello(h)) = got.first() else { panic!("first reply is a Hello: {got:?}") };
    assert_eq!((h.version, h.role), (PROTOCOL_VERSION, Role::Onboard));
    assert_eq!(h.limits.max_latent as usize, LATENT);
    assert_eq!(h.capabilities & capability::REFINE, capability::REFINE);
    assert_eq!(rig.service.driver().state(), State::Ready);
    let s = last_status(&got).expect("status streams after hello");
    assert_eq!(s.state, DriverState::Ready);
    assert_eq!(s.fingers.len(), 2);
    // 100 ms at 50 Hz status, 20 Hz heartbeat.
    let statuses = got.iter().filter(|m| matches!(m, Message::Status(_))).count();
    let beats = got.iter().filter(|m| matches!(m, Message::Heartbeat(_))).count();
    assert!((4..=6).contains(&statuses), "{statuses} statuses in 100 ms");
    assert!((1..=3).contains(&beats), "{beats} heartbeats in 100 ms");
}

#[test]
fn batch_is_refined_ranked_and_executed() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.hello();
    let scale = 0.15;
    rig.set_object(scale);
    let all = grasps(20);
    for f in batch_frames(9, 5, &all) {
        rig.send(&f);
    }
    rig.run(50, true);
    let got = rig.take();
    assert_eq!(acks(&got), [(tag::SET_OBJECT, 5), (tag::GRASP_BATCH, 9), (tag::GRASP_BATCH, 9)]);
    assert!(errors(&got).is_empty(), "{got:?}");
    let refined: Vec<&RefinedGrasps> = got
        .iter()
        .filter_map(|m| if let Message::RefinedGrasps(r) = m { Some(r) } else { None })
        .collect();
    assert!(!refined.is_empty(), "refined grasps come back");
    let total = refined[0].total;
    let ranked: Vec<RefinedGrasp> = refined.iter().flat_map(|r| r.grasps.iter().copied()).collect();
    assert_eq!(ranked.len(), usize::from(total));
    assert!(refined.iter().all(|r| r.batch_id == 9));

    // The same refinement, run directly: rank 0 is `select_grasp`'s choice, and every valid
    // grasp is ranked.
    let model = Model::parse(&bytes).unwrap();
    let decoder = Decoder::new(model, &random_latent(3, LATENT)).unwrap();
    let sdf = Scaled { inner: &decoder, scale };
    let initial: Vec<GraspPoints> = all.iter().map(GraspPoints::from_wire).collect();
    let mut out = std::vec![refine::RefinedGrasp::default(); initial.len()];
    let c = config();
    refine::refine_batch(&sdf, &c.gripper, &initial, &c.refine, &mut out).unwrap();
    let valid = out.iter().filter(|r| r.is_valid()).count();
    assert_eq!(usize::from(total), valid);
    let best = refine::select_grasp(&out, &c.refine.weights).unwrap();
    assert_eq!(usize::from(ranked[0].source_index), best);
    // Ranked order: collision-free first, then by score.
    for w in ranked.windows(2) {
        let key = |g: &RefinedGrasp| {
            let q = c.refine.weights.anti * g.losses.anti + c.refine.weights.touch * g.losses.touch;
            (g.collision, if g.collision { g.losses.total } else { q })
        };
        let (a, b) = (key(&w[0]), key(&w[1]));
        assert!(!a.0 & b.0 || (a.0 == b.0 && a.1 <= b.1), "{a:?} before {b:?}");
    }
    // The pose is in the base frame: the object pose rotates by +90 degrees about z and
    // translates; the grasp width is preserved.
    let r = &out[best];
    let pose = r.pose.unwrap();
    let g = &ranked[0].grasp;
    assert!((g.width - pose.width).abs() < 1e-6);
    let expected = [0.4 - pose.translation.y, 0.1 + pose.translation.x, 0.05 + pose.translation.z];
    for k in 0..3 {
        assert!((g.pose.translation[k] - expected[k]).abs() < 1e-5);
    }

    // Execute the best grasp on fingers that meet an object: held, detected.
    rig.service.driver_mut().bus_mut().object = Some(OBJECT_UNITS);
    rig.send(&Message::ExecuteGrasp(ExecuteGrasp { batch_id: 9, rank: 0 }));
    rig.run(600, true);
    let got = rig.take();
    assert_eq!(acks(&got), [(tag::EXECUTE_GRASP, 9)]);
    assert!(got.iter().any(|m| matches!(m, Message::Status(s) if s.state == DriverState::Closing)));
    let s = last_status(&got).unwrap();
    assert_eq!(s.state, DriverState::Holding, "{s:?}");
    assert!(s.object_detected);
    assert!(s.faults.is_empty());

    // Release opens the fingers.
    rig.service.driver_mut().bus_mut().object = None;
    rig.send(&Message::Release);
    rig.run(600, true);
    let got = rig.take();
    assert_eq!(acks(&got), [(tag::RELEASE, 0)]);
    let s = last_status(&got).unwrap();
    assert_eq!(s.state, DriverState::Ready, "{s:?}");
    assert!(!s.object_detected);
}

#[test]
fn the_loop_keeps_running_while_a_batch_refines() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.service.config.grasps_per_poll = 1;
    rig.hello();
    rig.set_object(0.15);
    for f in batch_frames(1, 5, &grasps(40)) {
        rig.send(&f);
    }
    rig.run(10, true);
    assert!(rig.service.is_refining(), "40 grasps at 1 per poll take 40 polls");
    let got = rig.take();
    assert!(
        got.iter().any(|m| matches!(m, Message::Status(s) if s.state == DriverState::Refining))
    );
    // A request that needs the batch is refused while it refines.
    rig.send(&Message::ExecuteGrasp(ExecuteGrasp { batch_id: 1, rank: 0 }));
    rig.run(40, true);
    let got = rig.take();
    assert_eq!(errors(&got), [ErrorCode::NoBatch]);
    assert!(!rig.service.is_refining());
    assert!(got.iter().any(|m| matches!(m, Message::RefinedGrasps(_))));
}

#[test]
fn silent_host_trips_the_watchdog_within_250_ms() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.hello();
    rig.run(1_000, true);
    assert_eq!(rig.service.state(), DriverState::Ready, "heartbeats keep it ready");
    rig.take();
    let silent_from = rig.now_us;
    let mut stopped_at = None;
    for _ in 0..400 {
        rig.run(1, false);
        if rig.service.state() == DriverState::Stopped {
            stopped_at = Some(rig.now_us);
            break;
        }
    }
    let stopped_at = stopped_at.expect("the watchdog stops motion");
    // The last heartbeat was at most 50 ms before `silent_from`.
    assert!(stopped_at - silent_from <= 250_000, "stopped after {} µs", stopped_at - silent_from);
    rig.run(30, false);
    let s = last_status(&rig.take()).cloned().unwrap();
    assert_eq!(s.state, DriverState::Stopped);
    assert!(s.faults.iter().any(|f| f.code == FaultCode::HostWatchdog));
    // Motion is refused until a reset.
    rig.send(&Message::Release);
    rig.send(&Message::Reset);
    rig.run(100, true);
    let got = rig.take();
    assert_eq!(errors(&got), [ErrorCode::Stopped]);
    assert_eq!(acks(&got), [(tag::RESET, 0)]);
    assert_eq!(rig.service.state(), DriverState::Ready);
}

#[test]
fn stop_is_an_emergency_stop_until_reset() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.hello();
    rig.take();
    rig.send(&Message::Stop);
    rig.run(30, true);
    let got = rig.take();
    assert_eq!(acks(&got), [(tag::STOP, 0)]);
    assert_eq!(rig.service.driver().state(), State::EStopped);
    let s = last_status(&got).unwrap();
    assert_eq!(s.state, DriverState::Stopped);
    assert!(s.faults.iter().any(|f| f.code == FaultCode::EmergencyStop));
}

#[test]
fn bad_requests_are_answered_with_errors() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.hello();
    rig.take();
    let cases: Vec<(Message, ErrorCode)> = std::vec![
        (
            Message::Hello(Hello {
                version: PROTOCOL_VERSION + 1,
                role: Role::Host,
                limits: Limits::BUILT,
                capabilities: 0
            }),
            ErrorCode::UnsupportedVersion
        ),
        (Message::ExecuteGrasp(ExecuteGrasp { batch_id: 3, rank: 0 }), ErrorCode::NoBatch),
        (batch_frames(3, 5, &grasps(4)).remove(0), ErrorCode::NoObject),
        (
            Message::SetObject(SetObject {
                object_id: 1,
                category: CategoryId::MUG,
                latent: heapless::Vec::from_slice(&[0.1; LATENT + 1]).unwrap(),
                scale: 0.1,
                pose: Pose::IDENTITY,
            }),
            ErrorCode::WrongDecoder
        ),
        (
            Message::SetObject(SetObject {
                object_id: 1,
                category: CategoryId::BOWL,
                latent: heapless::Vec::from_slice(&[0.1; LATENT]).unwrap(),
                scale: 0.1,
                pose: Pose::IDENTITY,
            }),
            ErrorCode::WrongDecoder
        ),
        (
            Message::SetObject(SetObject {
                object_id: 1,
                category: CategoryId::MUG,
                latent: heapless::Vec::from_slice(&[f32::NAN; LATENT]).unwrap(),
                scale: 0.1,
                pose: Pose::IDENTITY,
            }),
            ErrorCode::Invalid
        ),
        (Message::Ack(Ack { tag: 0, id: 0 }), ErrorCode::Unsupported),
    ];
    for (m, code) in cases {
        rig.send(&m);
        rig.run(5, true);
        assert_eq!(errors(&rig.take()), [code], "{m:?}");
    }
    // A batch for another object, and a rank beyond the batch.
    rig.set_object(0.15);
    rig.run(5, true);
    rig.send(&batch_frames(3, 6, &grasps(4)).remove(0));
    rig.run(5, true);
    assert_eq!(errors(&rig.take()), [ErrorCode::NoObject]);
    rig.send(&batch_frames(3, 5, &grasps(4)).remove(0));
    rig.run(20, true);
    rig.send(&Message::ExecuteGrasp(ExecuteGrasp { batch_id: 3, rank: 60 }));
    rig.run(5, true);
    assert_eq!(errors(&rig.take()), [ErrorCode::BadRank]);
    // Garbage and a corrupted frame.
    rig.pipe.to_service.extend([1u8, 2, 3, 0]);
    let mut frame = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(&Message::Stop, &mut frame).unwrap();
    frame[1] ^= 0x40;
    rig.pipe.to_service.extend(&frame[..n]);
    rig.run(5, true);
    assert_eq!(errors(&rig.take()), [ErrorCode::BadFrame, ErrorCode::BadFrame]);
    assert_eq!(rig.service.counters().frames_bad, 2);
    assert_eq!(rig.service.state(), DriverState::Ready, "garbage moves nothing");
}

#[test]
fn a_dead_bus_is_reported_as_a_fault() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.service.driver_mut().bus_mut().mute = true;
    rig.hello();
    rig.run(200, true);
    let s = last_status(&rig.take()).cloned().unwrap();
    assert_eq!(s.state, DriverState::Fault);
    assert!(s.faults.iter().any(|f| f.code == FaultCode::ActuatorTimeout && f.address == 0x16));
}

#[test]
fn replies_beyond_the_outbox_are_counted_not_blocking() {
    let bytes = model_bytes();
    let mut rig = Rig::new(&bytes);
    rig.hello();
    rig.take();
    // 40 requests in one read: replies beyond the outbox are dropped and counted.
    for _ in 0..40 {
        rig.send(&Message::Ack(Ack { tag: 0, id: 0 }));
    }
    rig.run(50, true);
    let got = rig.take();
    let n = errors(&got).len();
    let dropped = rig.service.counters().tx_dropped as usize;
    assert!(n >= OUTBOX_LEN && n + dropped == 40, "{n} sent, {dropped} dropped");
}

#[test]
fn config_and_model_are_checked() {
    let c = ServiceConfig::DEFAULT;
    // The larger margin wins: 20 mm on a 40 mm grasp, a quarter of a 100 mm one.
    assert!((c.close_target(0.04) - 0.02).abs() < 1e-6);
    assert!((c.close_target(0.1) - 0.075).abs() < 1e-6);
    assert_eq!(c.close_target(0.01), 0.0);
    // A target under 1 cm closes fully: the fingers then always travel past a thin part.
    assert_eq!(c.close_target(0.026), 0.0);
    assert!((c.close_target(0.03) - 0.01).abs() < 1e-6);
    assert_eq!(c.close_target(f32::NAN), 0.0);
    let bytes = model_bytes();
    let model = Model::parse(&bytes).unwrap();
    let driver = || Driver::new(FakeFingers::default(), DriverConfig::KG2).unwrap();
    let mut c = config();
    c.grasps_per_poll = 0;
    assert!(matches!(Service::new(driver(), model, c), Err(ServiceError::InvalidConfig(_))));
    let mut c = config();
    c.heartbeat_period_us = 200_000;
    assert!(matches!(Service::new(driver(), model, c), Err(ServiceError::InvalidConfig(_))));
    let mut c = config();
    c.close_margin_fraction = 1.5;
    assert!(matches!(Service::new(driver(), model, c), Err(ServiceError::InvalidConfig(_))));
    let mut c = config();
    c.refine.learning_rate = f32::NAN;
    assert!(matches!(Service::new(driver(), model, c), Err(ServiceError::Refine(_))));
    let big = random_model(
        1,
        &SynthShape {
            latent_dim: 65,
            template_hidden: std::vec![8],
            deform_hidden: std::vec![8],
            activation: crate::quant::Activation::Sine,
        },
    )
    .unwrap();
    let big = Model::parse(&big).unwrap();
    let e = Service::new(driver(), big, config()).unwrap_err();
    assert_eq!(e, ServiceError::LatentSize { latent_dim: 65 });
    assert!(std::format!("{e}").contains("1 to 64"));
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 48,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x7365_7276),
        ..ProptestConfig::default()
    })]
    /// Arbitrary bytes (and valid frames among them) never panic the service, and it keeps
    /// answering.
    #[test]
    fn arbitrary_bytes_never_panic(chunks in proptest::collection::vec(
        proptest::collection::vec(any::<u8>(), 0..300), 0..8)) {
        let bytes = model_bytes();
        let mut rig = Rig::new(&bytes);
        rig.hello();
        for c in &chunks {
            rig.pipe.to_service.extend(c);
            rig.run(3, true);
        }
        rig.pipe.to_service.push_back(0);
        rig.run(30, true);
        prop_assert!(rig.take().iter().any(|m| matches!(m, Message::Status(_))));
    }
}
