//! Every message's maximum encoded size: the largest instance of each message (full vectors,
//! every varint at its maximum, floats without zero bytes so COBS adds its worst overhead)
//! encodes to exactly its `MAX_ENCODED_LEN`, and every frame fits in `MAX_FRAME_LEN`.

use transgrasp_protocol::MAX_FRAME_LEN;
use transgrasp_protocol::link::frame::WORST_CASE_FRAME_LEN;
use transgrasp_protocol::link::{
    Ack, DriverState, ErrorCode, ErrorReport, ExecuteGrasp, Fault, FaultCode, FingerStatus,
    GraspBatch, Heartbeat, Hello, Limits, MaxEncodedLen, Message, RefinedGrasp, RefinedGrasps,
    Role, SetObject, Status, decode_frame, encode_frame,
};
use transgrasp_protocol::types::{
    CategoryId, GRASPS_PER_FRAME, Grasp, GraspPoints, MAX_FAULTS, MAX_FINGERS, MAX_LATENT, Pose,
    RefineLosses,
};

/// 0x3F8CCCCD: no zero byte.
const F: f32 = 1.1;

fn pose() -> Pose {
    Pose { rotation: [F; 9], translation: [F; 3] }
}

fn full<T: Clone, const N: usize>(item: T) -> heapless::Vec<T, N> {
    let mut v = heapless::Vec::new();
    while v.push(item.clone()).is_ok() {}
    v
}

/// The largest instance of every message, with the size the message type declares.
fn largest() -> Vec<(Message, usize)> {
    let all = [
        Message::Hello(Hello {
            version: u16::MAX,
            role: Role::Unknown(u8::MAX),
            limits: Limits {
                max_frame_len: u16::MAX,
                max_latent: u8::MAX,
                max_grasps_per_batch: u16::MAX,
                grasps_per_frame: u8::MAX,
                fingers: u8::MAX,
            },
            capabilities: u32::MAX,
        }),
        Message::SetObject(SetObject {
            object_id: u16::MAX,
            category: CategoryId(u16::MAX),
            latent: full(F),
            scale: F,
            pose: pose(),
        }),
        Message::GraspBatch(GraspBatch {
            batch_id: u16::MAX,
            object_id: u16::MAX,
            first: u16::MAX,
            total: u16::MAX,
            grasps: full(GraspPoints { p1: [F; 3], p2: [F; 3], depth: F, approach: [F; 3] }),
        }),
        Message::RefinedGrasps(RefinedGrasps {
            batch_id: u16::MAX,
            first: u16::MAX,
            total: u16::MAX,
            grasps: full(RefinedGrasp {
                source_index: u16::MAX,
                grasp: Grasp { pose: pose(), width: F },
                losses: RefineLosses { anti: F, touch: F, collision: F, reg: F, total: F },
                collision: true,
            }),
        }),
        Message::ExecuteGrasp(ExecuteGrasp { batch_id: u16::MAX, rank: u16::MAX }),
        Message::Status(Status {
            seq: u32::MAX,
            timestamp_us: u64::MAX,
            state: DriverState::Unknown(u8::MAX),
            fingers: full(FingerStatus { position: F, current: F }),
            object_detected: true,
            faults: full(Fault {
                code: FaultCode::Unknown(u16::MAX),
                address: 0xFF,
                detail: u32::MAX,
            }),
        }),
        Message::Stop,
        Message::Release,
        Message::Reset,
        Message::Heartbeat(Heartbeat { seq: u32::MAX }),
        Message::Ack(Ack { tag: u8::MAX, id: u16::MAX }),
        Message::Error(ErrorReport { code: ErrorCode::Unknown(u16::MAX), detail: u32::MAX }),
    ];
    all.into_iter()
        .map(|m| {
            // No wildcard: a new message variant does not compile until it has a largest instance.
            let max = 1 + match &m {
                Message::Hello(_) => Hello::MAX_ENCODED_LEN,
                Message::SetObject(_) => SetObject::MAX_ENCODED_LEN,
                Message::GraspBatch(_) => GraspBatch::MAX_ENCODED_LEN,
                Message::RefinedGrasps(_) => RefinedGrasps::MAX_ENCODED_LEN,
                Message::ExecuteGrasp(_) => ExecuteGrasp::MAX_ENCODED_LEN,
                Message::Status(_) => Status::MAX_ENCODED_LEN,
                Message::Stop | Message::Release | Message::Reset => 0,
                Message::Heartbeat(_) => Heartbeat::MAX_ENCODED_LEN,
                Message::Ack(_) => Ack::MAX_ENCODED_LEN,
                Message::Error(_) => ErrorReport::MAX_ENCODED_LEN,
            };
            (m, max)
        })
        .collect()
}

#[test]
fn largest_instances_encode_to_exactly_their_maximum() {
    let cases = largest();
    let mut tags: Vec<u8> = cases.iter().map(|(m, _)| m.tag()).collect();
    tags.dedup();
    assert_eq!(
        tags,
        (0..12).collect::<Vec<u8>>(),
        "one largest instance per message, in tag order"
    );
    for (message, max) in &cases {
        let payload = postcard::to_allocvec(message).unwrap();
        assert_eq!(payload.len(), *max, "message tag {}", message.tag());
        assert!(*max <= Message::MAX_ENCODED_LEN);
        let mut frame = vec![0u8; MAX_FRAME_LEN];
        let n = encode_frame(message, &mut frame).unwrap();
        assert!(n <= WORST_CASE_FRAME_LEN, "tag {}: frame {n}", message.tag());
        assert_eq!(&decode_frame(&mut frame[..n]).unwrap(), message);
    }
}

#[test]
fn the_largest_message_is_sixteen_refined_grasps() {
    assert_eq!(Message::MAX_ENCODED_LEN, 1227);
    assert_eq!(RefinedGrasp::MAX_ENCODED_LEN, 76);
    assert_eq!(WORST_CASE_FRAME_LEN, 1237);
    let (refined, _) = &largest()[3];
    let mut frame = vec![0u8; MAX_FRAME_LEN];
    assert_eq!(encode_frame(refined, &mut frame), Ok(WORST_CASE_FRAME_LEN));
}

#[test]
fn capacities_are_the_declared_limits() {
    let (set_object, _) = &largest()[1];
    let Message::SetObject(s) = set_object else { unreachable!() };
    assert_eq!(s.latent.len(), MAX_LATENT);
    let (status, _) = &largest()[5];
    let Message::Status(s) = status else { unreachable!() };
    assert_eq!((s.fingers.len(), s.faults.len()), (MAX_FINGERS, MAX_FAULTS));
    let (batch, _) = &largest()[2];
    let Message::GraspBatch(b) = batch else { unreachable!() };
    assert_eq!(b.grasps.len(), GRASPS_PER_FRAME);
}

#[test]
fn a_short_buffer_is_an_error_not_a_panic() {
    for (message, _) in largest() {
        for len in [0, 1, 5, 100] {
            let mut buf = vec![0u8; len];
            if let Ok(n) = encode_frame(&message, &mut buf) {
                assert!(n <= len);
            }
        }
    }
}

#[test]
fn an_over_capacity_vector_is_malformed() {
    // A SetObject announcing 65 latent values: postcard refuses it past heapless's capacity.
    let mut payload = vec![1u8, 0, 0, (MAX_LATENT + 1) as u8];
    payload.extend(std::iter::repeat_n(0x3f, 4 * (MAX_LATENT + 1) + 4 + 48));
    assert!(postcard::from_bytes::<Message>(&payload).is_err());
}
