//! Property tests (proptest with a fixed seed, `PROPTEST_SEED`, so every run explores the same
//! cases):
//! encode then decode is the identity for every message and frame type, and arbitrary bytes
//! never panic a decoder.

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, RngSeed};

use transgrasp_protocol::MAX_FRAME_LEN;
use transgrasp_protocol::can::isotp::{self, Reassembler};
use transgrasp_protocol::can::{self, ActuatorReceiver, CanEvent, CanFrame, Channel};
use transgrasp_protocol::jaco::serial::{SerialDecoder, encode_serial};
use transgrasp_protocol::jaco::{
    ActuatorMessage, ActuatorRepr, ActuatorState, Address, Command, ErrorCode, PAYLOAD_LEN, Payload,
};
use transgrasp_protocol::link::{
    Ack, DriverState, ErrorCode as LinkErrorCode, ErrorReport, ExecuteGrasp, Fault, FaultCode,
    FingerStatus, GraspBatch, Heartbeat, Hello, Limits, LinkDecoder, Message, RefinedGrasp,
    RefinedGrasps, Role, SetObject, Status, decode_frame, encode_frame,
};
use transgrasp_protocol::types::{
    CategoryId, GRASPS_PER_FRAME, Grasp, GraspPoints, MAX_FAULTS, MAX_FINGERS, MAX_LATENT, Pose,
    RefineLosses,
};

const CAN_TIMEOUT_US: u64 = 5_000;

/// The seed of every property test here.
const PROPTEST_SEED: u64 = 0x7261_6e73_6772_6173;

fn config() -> Config {
    Config {
        cases: 256,
        rng_algorithm: RngAlgorithm::ChaCha,
        rng_seed: RngSeed::Fixed(PROPTEST_SEED),
        failure_persistence: None,
        ..Config::default()
    }
}

fn float() -> impl Strategy<Value = f32> {
    prop_oneof![Just(0.0f32), Just(-1.0f32), -1.0e4f32..1.0e4f32]
}

fn v3() -> impl Strategy<Value = [f32; 3]> {
    [float(), float(), float()]
}

fn pose() -> impl Strategy<Value = Pose> {
    (proptest::array::uniform9(float()), v3())
        .prop_map(|(rotation, translation)| Pose { rotation, translation })
}

fn hvec<T: std::fmt::Debug + Clone, const N: usize>(
    item: impl Strategy<Value = T>,
) -> impl Strategy<Value = heapless::Vec<T, N>> {
    proptest::collection::vec(item, 0..=N).prop_map(|v| heapless::Vec::from_slice(&v).unwrap())
}

fn grasp_points() -> impl Strategy<Value = GraspPoints> {
    (v3(), v3(), float(), v3()).prop_map(|(p1, p2, depth, approach)| GraspPoints {
        p1,
        p2,
        depth,
        approach,
    })
}

fn refined() -> impl Strategy<Value = RefinedGrasp> {
    (any::<u16>(), pose(), float(), proptest::array::uniform5(float()), any::<bool>()).prop_map(
        |(source_index, pose, width, l, collision)| RefinedGrasp {
            source_index,
            grasp: Grasp { pose, width },
            losses: RefineLosses {
                anti: l[0],
                touch: l[1],
                collision: l[2],
                reg: l[3],
                total: l[4],
            },
            collision,
        },
    )
}

fn message() -> impl Strategy<Value = Message> {
    prop_oneof![
        (any::<u16>(), any::<u8>(), any::<[u8; 3]>(), any::<[u16; 2]>(), any::<u32>()).prop_map(
            |(version, role, b, w, capabilities)| Message::Hello(Hello {
                version,
                role: Role::from(role),
                limits: Limits {
                    max_frame_len: w[0],
                    max_latent: b[0],
                    max_grasps_per_batch: w[1],
                    grasps_per_frame: b[1],
                    fingers: b[2],
                },
                capabilities,
            })
        ),
        (any::<u16>(), any::<u16>(), hvec::<f32, MAX_LATENT>(float()), float(), pose()).prop_map(
            |(object_id, c, latent, scale, pose)| Message::SetObject(SetObject {
                object_id,
                category: CategoryId(c),
                latent,
                scale,
                pose,
            })
        ),
        (any::<[u16; 4]>(), hvec::<GraspPoints, GRASPS_PER_FRAME>(grasp_points())).prop_map(
            |(w, grasps)| Message::GraspBatch(GraspBatch {
                batch_id: w[0],
                object_id: w[1],
                first: w[2],
                total: w[3],
                grasps,
            })
        ),
        (any::<[u16; 3]>(), hvec::<RefinedGrasp, GRASPS_PER_FRAME>(refined())).prop_map(
            |(w, grasps)| Message::RefinedGrasps(RefinedGrasps {
                batch_id: w[0],
                first: w[1],
                total: w[2],
                grasps,
            })
        ),
        any::<[u16; 2]>()
            .prop_map(|w| Message::ExecuteGrasp(ExecuteGrasp { batch_id: w[0], rank: w[1] })),
        (
            any::<u32>(),
            any::<u64>(),
            any::<u8>(),
            hvec::<FingerStatus, MAX_FINGERS>(
                (float(), float())
                    .prop_map(|(position, current)| FingerStatus { position, current })
            ),
            any::<bool>(),
            hvec::<Fault, MAX_FAULTS>((any::<u16>(), any::<u8>(), any::<u32>()).prop_map(
                |(c, address, detail)| Fault { code: FaultCode::from(c), address, detail }
            )),
        )
            .prop_map(|(seq, timestamp_us, s, fingers, object_detected, faults)| {
                Message::Status(Status {
                    seq,
                    timestamp_us,
                    state: DriverState::from(s),
                    fingers,
                    object_detected,
                    faults,
                })
            }),
        Just(Message::Stop),
        Just(Message::Release),
        Just(Message::Reset),
        any::<u32>().prop_map(|seq| Message::Heartbeat(Heartbeat { seq })),
        (any::<u8>(), any::<u16>()).prop_map(|(tag, id)| Message::Ack(Ack { tag, id })),
        (any::<u16>(), any::<u32>()).prop_map(|(c, detail)| Message::Error(ErrorReport {
            code: LinkErrorCode::from(c),
            detail
        })),
    ]
}

fn address() -> impl Strategy<Value = Address> {
    proptest::sample::select(Address::ALL.to_vec())
}

fn state() -> impl Strategy<Value = ActuatorState> {
    proptest::array::uniform4(float()).prop_map(|w| ActuatorState {
        current: w[0],
        position: w[1],
        speed: w[2],
        torque: w[3],
    })
}

/// Commands without a typed payload (the only ones `Payload::Other` may carry).
fn untyped_command() -> impl Strategy<Value = Command> {
    any::<u16>().prop_map(Command::from).prop_filter("untyped", |c| {
        matches!(
            c,
            Command::AllValues1
                | Command::AllValues2
                | Command::AllValues3
                | Command::PositionLimits
                | Command::Unknown(_)
        )
    })
}

fn payload() -> impl Strategy<Value = Payload> {
    prop_oneof![
        address().prop_map(|address| Payload::SetAddress { address }),
        Just(Payload::GetActualPosition),
        state().prop_map(Payload::ActualPosition),
        Just(Payload::StartServo),
        Just(Payload::StopServo),
        float().prop_map(|target| Payload::PositionCommand { target }),
        state().prop_map(Payload::PositionReply),
        float().prop_map(|target| Payload::PositionCommandAll { target }),
        any::<u32>().prop_map(|c| Payload::ReportError { code: ErrorCode::from(c) }),
        any::<u32>().prop_map(|c| Payload::ClearFault { code: ErrorCode::from(c) }),
        any::<u16>().prop_map(|c| Payload::Nack { command: Command::from(c) }),
        any::<u16>().prop_map(|c| Payload::Ack { command: Command::from(c) }),
        (untyped_command(), any::<[u8; PAYLOAD_LEN]>())
            .prop_map(|(command, data)| Payload::Other { command, data }),
    ]
}

fn repr() -> impl Strategy<Value = ActuatorRepr> {
    (address(), address(), payload()).prop_map(|(source, destination, payload)| ActuatorRepr {
        source,
        destination,
        payload,
    })
}

/// A message between the controller and an actuator (routable on CAN).
fn routable_repr() -> impl Strategy<Value = ActuatorRepr> {
    (1..Address::ALL.len(), any::<bool>(), payload()).prop_map(|(i, to_actuator, payload)| {
        let actuator = Address::ALL[i];
        let (source, destination) = if to_actuator {
            (Address::CONTROLLER, actuator)
        } else {
            (actuator, Address::CONTROLLER)
        };
        ActuatorRepr { source, destination, payload }
    })
}

fn frame_of(message: &Message) -> Vec<u8> {
    let mut buf = vec![0u8; MAX_FRAME_LEN];
    let n = encode_frame(message, &mut buf).unwrap();
    buf.truncate(n);
    buf
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn link_frames_round_trip(m in message()) {
        let mut frame = frame_of(&m);
        prop_assert!(frame.len() <= MAX_FRAME_LEN);
        prop_assert_eq!(*frame.last().unwrap(), 0);
        prop_assert!(!frame[..frame.len() - 1].contains(&0));
        prop_assert_eq!(decode_frame(&mut frame).unwrap(), m);
    }

    #[test]
    fn link_decoder_recovers_after_garbage(
        garbage in proptest::collection::vec(any::<u8>(), 0..300),
        m in message(),
        chunk in 1usize..64,
    ) {
        let mut stream = garbage;
        stream.push(0);
        stream.extend(frame_of(&m));
        let mut decoder = LinkDecoder::new();
        let mut results = Vec::new();
        for piece in stream.chunks(chunk) {
            results.extend(decoder.feed(piece));
        }
        prop_assert_eq!(results.last().cloned().unwrap(), Ok(m));
    }

    #[test]
    fn corrupted_link_frames_never_decode_to_another_message(
        m in message(),
        at in any::<prop::sample::Index>(),
        bit in 0u8..8,
    ) {
        let mut frame = frame_of(&m);
        let body = frame.len() - 1;
        frame[at.index(body)] ^= 1 << bit;
        if let Ok(decoded) = decode_frame(&mut frame[..body]) {
            prop_assert_eq!(decoded, m);
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic_the_link_decoder(
        bytes in proptest::collection::vec(any::<u8>(), 0..3000),
    ) {
        let mut decoder = LinkDecoder::new();
        for m in decoder.feed(&bytes).flatten() {
            // Whatever decodes re-encodes to a frame that decodes to the same bytes.
            let again = frame_of(&m);
            let mut copy = again.clone();
            prop_assert_eq!(frame_of(&decode_frame(&mut copy).unwrap()), again);
        }
        let mut copy = bytes.clone();
        let _ = decode_frame(&mut copy);
        let _ = postcard::from_bytes::<Message>(&bytes);
    }

    #[test]
    fn actuator_messages_round_trip(r in repr()) {
        let bytes = r.to_bytes();
        prop_assert_eq!(ActuatorRepr::parse_bytes(&bytes), Ok(r));
        let view = ActuatorMessage::new_checked(&bytes[..]).unwrap();
        prop_assert_eq!(view.command(), r.command());
        prop_assert_eq!(view.source(), r.source.raw());
        prop_assert_eq!(view.destination(), r.destination.raw());
    }

    #[test]
    fn arbitrary_actuator_bytes_parse_or_fail_cleanly(bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
        if let Ok(r) = ActuatorRepr::parse_bytes(&bytes) {
            prop_assert_eq!(ActuatorRepr::parse_bytes(&r.to_bytes()), Ok(r));
        } else {
            prop_assert!(bytes.len() < 20 || ActuatorMessage::new_checked(&bytes[..]).is_ok());
        }
    }

    #[test]
    fn serial_frames_round_trip_after_garbage(
        r in repr(),
        garbage in proptest::collection::vec(any::<u8>(), 0..100),
    ) {
        let frame = encode_serial(&r.to_bytes());
        prop_assert_eq!(frame.len(), 24);
        let mut decoder = SerialDecoder::new();
        let mut last = None;
        for b in garbage.iter().copied().chain([0]).chain(frame) {
            if let Some(result) = decoder.push(b) {
                last = Some(result);
            }
        }
        prop_assert_eq!(last, Some(Ok(r.to_bytes())));
    }

    #[test]
    fn can_messages_round_trip_interleaved(
        a in routable_repr(),
        b in routable_repr(),
        order in proptest::collection::vec(any::<bool>(), 6),
    ) {
        let fa: [CanFrame; 3] = can::encode_actuator(&a).unwrap();
        let fb: [CanFrame; 3] = can::encode_actuator(&b).unwrap();
        let same_sender = Channel::for_message(&a) == Channel::for_message(&b);
        let mut rx = ActuatorReceiver::<10>::new(CAN_TIMEOUT_US);
        // Frames of one sender stay in order; different senders interleave freely.
        let (mut qa, mut qb) = (fa.to_vec(), fb.to_vec());
        let mut merged = Vec::new();
        for pick_a in order {
            let from_a = if same_sender { !qa.is_empty() } else { (pick_a || qb.is_empty()) && !qa.is_empty() };
            let q = if from_a { &mut qa } else { &mut qb };
            merged.push(q.remove(0));
        }
        let mut got = Vec::new();
        for (t, frame) in merged.into_iter().enumerate() {
            if let Some(CanEvent::Message { channel, bytes }) = rx.push(&frame, t as u64).unwrap() {
                let r = ActuatorRepr::parse_bytes(&bytes).unwrap();
                prop_assert!(channel.carries(&r));
                got.push(r);
            }
        }
        prop_assert!(got.contains(&a) && got.contains(&b));
    }

    #[test]
    fn isotp_segments_round_trip(message in proptest::collection::vec(any::<u8>(), 1..300)) {
        let frames: Vec<_> = isotp::segment(&message).unwrap().collect();
        prop_assert_eq!(frames.len(), isotp::frame_count(message.len()));
        let mut r = Reassembler::<1, 300>::new(CAN_TIMEOUT_US);
        let mut done = None;
        for f in &frames {
            prop_assert!(done.is_none());
            prop_assert!(f.as_slice().len() <= 8);
            done = r.push(0x596, f.as_slice(), 0).unwrap();
        }
        let done = done.unwrap();
        prop_assert_eq!(done.as_slice(), &message[..]);
    }

    #[test]
    fn arbitrary_can_frames_never_panic(
        frames in proptest::collection::vec(
            (0u16..0x800, proptest::collection::vec(any::<u8>(), 0..=8), 0u64..10_000),
            0..64,
        ),
    ) {
        let mut rx = ActuatorReceiver::<4>::new(CAN_TIMEOUT_US);
        let mut now = 0u64;
        for (id, data, dt) in frames {
            now += dt;
            let frame = CanFrame::from_raw(u32::from(id), false, &data).unwrap();
            if let Ok(Some(CanEvent::Message { bytes, .. })) = rx.push(&frame, now) {
                let _ = ActuatorRepr::parse_bytes(&bytes);
            }
            rx.poll(now);
        }
        prop_assert!(rx.in_progress() <= 4);
    }
}
