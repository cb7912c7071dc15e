//! Golden bytes: every `golden NAME` block of `protocol/SPEC.md` must equal, token for token,
//! what the code produces for the instance named here, and every instance here must have its
//! block in SPEC.md. So the specification and the code cannot drift apart: change either and
//! this test fails, printing the block the code now produces.
//!
//! Block formats: bytes as hex pairs (16 per line); CAN frames one per line in `candump` style,
//! `ID  [DLC]  bytes`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use transgrasp_protocol::can::{self, CanFrame, Heartbeat, NmtState};
use transgrasp_protocol::jaco::serial::encode_serial;
use transgrasp_protocol::jaco::{
    ActuatorRepr, ActuatorState, Address, Command, ErrorCode, Payload,
};
use transgrasp_protocol::link::{
    Ack, DriverState, ErrorCode as LinkErrorCode, ErrorReport, ExecuteGrasp, Fault, FaultCode,
    FingerStatus, GraspBatch, Heartbeat as LinkHeartbeat, Hello, Limits, Message, RefinedGrasp,
    RefinedGrasps, Role, SetObject, Status, capability, encode_frame, tag,
};
use transgrasp_protocol::types::{CategoryId, Grasp, GraspPoints, Pose, RefineLosses};
use transgrasp_protocol::{MAX_FRAME_LEN, PROTOCOL_VERSION};

use embedded_can::Frame as _;

const SPEC: &str = include_str!("../SPEC.md");

fn hex(bytes: &[u8]) -> String {
    let mut out = String::new();
    for line in bytes.chunks(16) {
        let words: Vec<String> = line.iter().map(|b| format!("{b:02x}")).collect();
        writeln!(out, "{}", words.join(" ")).unwrap();
    }
    out
}

fn candump(frames: &[CanFrame]) -> String {
    let mut out = String::new();
    for f in frames {
        let id = match f.id() {
            embedded_can::Id::Standard(id) => format!("{:03X}", id.as_raw()),
            embedded_can::Id::Extended(id) => format!("{:08X}", id.as_raw()),
        };
        let words: Vec<String> = f.data().iter().map(|b| format!("{b:02X}")).collect();
        writeln!(out, "{id}   [{}]  {}", f.dlc(), words.join(" ")).unwrap();
    }
    out
}

fn frame(message: &Message) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(message, &mut buf).unwrap();
    buf[..n].to_vec()
}

fn payload(message: &Message) -> Vec<u8> {
    postcard::to_allocvec(message).unwrap()
}

/// The instances SPEC.md shows, shared with the fuzz seed writer in spirit (same values).
pub fn link_examples() -> Vec<(&'static str, Message)> {
    let pose = Pose {
        rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        translation: [0.4, 0.0, 0.05],
    };
    vec![
        (
            "hello",
            Message::Hello(Hello {
                version: PROTOCOL_VERSION,
                role: Role::Onboard,
                limits: Limits::BUILT,
                capabilities: capability::REFINE | capability::EXECUTE,
            }),
        ),
        (
            "set_object",
            Message::SetObject(SetObject {
                object_id: 7,
                category: CategoryId::MUG,
                latent: heapless::Vec::from_slice(&[0.5, -0.25, 1.0, 0.0]).unwrap(),
                scale: 0.125,
                pose,
            }),
        ),
        (
            "grasp_batch",
            Message::GraspBatch(GraspBatch {
                batch_id: 3,
                object_id: 7,
                first: 0,
                total: 1,
                grasps: heapless::Vec::from_slice(&[GraspPoints {
                    p1: [0.04, 0.0, 0.05],
                    p2: [-0.04, 0.0, 0.05],
                    depth: 0.1,
                    approach: [0.0, 0.0, -1.0],
                }])
                .unwrap(),
            }),
        ),
        (
            "refined_grasps",
            Message::RefinedGrasps(RefinedGrasps {
                batch_id: 3,
                first: 0,
                total: 1,
                grasps: heapless::Vec::from_slice(&[RefinedGrasp {
                    source_index: 0,
                    grasp: Grasp {
                        pose: Pose { translation: [0.4, 0.0, 0.2], ..pose },
                        width: 0.08,
                    },
                    losses: RefineLosses {
                        anti: 0.01,
                        touch: 0.002,
                        collision: 0.0,
                        reg: 0.0005,
                        total: 0.0125,
                    },
                    collision: false,
                }])
                .unwrap(),
            }),
        ),
        ("execute_grasp", Message::ExecuteGrasp(ExecuteGrasp { batch_id: 3, rank: 0 })),
        (
            "status",
            Message::Status(Status {
                seq: 42,
                timestamp_us: 1_000_000,
                state: DriverState::Holding,
                fingers: heapless::Vec::from_slice(&[
                    FingerStatus { position: 0.875, current: 0.5 },
                    FingerStatus { position: 0.875, current: 0.625 },
                ])
                .unwrap(),
                object_detected: true,
                faults: heapless::Vec::from_slice(&[Fault {
                    code: FaultCode::ActuatorError,
                    address: 0x17,
                    detail: u32::from(ErrorCode::Current),
                }])
                .unwrap(),
            }),
        ),
        ("stop", Message::Stop),
        ("release", Message::Release),
        ("reset", Message::Reset),
        ("heartbeat", Message::Heartbeat(LinkHeartbeat { seq: 5 })),
        ("ack", Message::Ack(Ack { tag: tag::SET_OBJECT, id: 7 })),
        ("error", Message::Error(ErrorReport { code: LinkErrorCode::NoBatch, detail: 3 })),
    ]
}

fn finger() -> Address {
    Address::finger(0).unwrap()
}

fn jaco_examples() -> Vec<(&'static str, ActuatorRepr)> {
    let to_finger =
        |payload| ActuatorRepr { source: Address::CONTROLLER, destination: finger(), payload };
    let from_finger =
        |payload| ActuatorRepr { source: finger(), destination: Address::CONTROLLER, payload };
    let state = ActuatorState { current: 0.5, position: 3400.0, speed: 0.0, torque: 0.25 };
    vec![
        ("set_address", to_finger(Payload::SetAddress { address: finger() })),
        ("get_actual_position", to_finger(Payload::GetActualPosition)),
        ("actual_position", from_finger(Payload::ActualPosition(state))),
        ("start_servo", to_finger(Payload::StartServo)),
        ("stop_servo", to_finger(Payload::StopServo)),
        ("position_command", to_finger(Payload::PositionCommand { target: 3400.0 })),
        ("position_reply", from_finger(Payload::PositionReply(state))),
        ("position_command_all", to_finger(Payload::PositionCommandAll { target: 6800.0 })),
        ("report_error", from_finger(Payload::ReportError { code: ErrorCode::Current })),
        ("clear_fault", to_finger(Payload::ClearFault { code: ErrorCode::None })),
        ("nack", from_finger(Payload::Nack { command: Command::PositionCommand })),
        ("ack", from_finger(Payload::Ack { command: Command::StartServo })),
        (
            "unknown_command",
            from_finger(Payload::Other {
                command: Command::Unknown(0x0042),
                data: core::array::from_fn(|i| i as u8),
            }),
        ),
    ]
}

/// Every golden block the code produces, by name.
fn produced() -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for (name, message) in link_examples() {
        out.insert(format!("link.{name}"), hex(&frame(&message)));
        if matches!(name, "hello" | "heartbeat" | "status") {
            out.insert(format!("link.{name}.payload"), hex(&payload(&message)));
        }
    }
    for (name, repr) in jaco_examples() {
        out.insert(format!("jaco.{name}"), hex(&repr.to_bytes()));
    }
    let command = ActuatorRepr {
        source: Address::CONTROLLER,
        destination: finger(),
        payload: Payload::PositionCommand { target: 3400.0 },
    };
    let reply = ActuatorRepr {
        source: finger(),
        destination: Address::CONTROLLER,
        payload: Payload::PositionReply(ActuatorState {
            current: 0.5,
            position: 3400.0,
            speed: 0.0,
            torque: 0.25,
        }),
    };
    let error = ActuatorRepr {
        source: finger(),
        destination: Address::CONTROLLER,
        payload: Payload::ReportError { code: ErrorCode::Current },
    };
    out.insert("serial.position_command".into(), hex(&encode_serial(&command.to_bytes())));
    out.insert("serial.position_reply".into(), hex(&encode_serial(&reply.to_bytes())));
    for (name, repr) in
        [("position_command", command), ("position_reply", reply), ("report_error", error)]
    {
        let frames: [CanFrame; 3] = can::encode_actuator(&repr).unwrap();
        out.insert(format!("can.{name}"), candump(&frames));
    }
    let hb = Heartbeat { node: finger(), state: NmtState::Operational };
    out.insert("can.heartbeat".into(), candump(&[hb.to_frame::<CanFrame>().unwrap()]));
    out
}

/// The `golden NAME` blocks of SPEC.md, by name.
fn documented() -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut lines = SPEC.lines();
    while let Some(line) = lines.next() {
        let Some(name) = line.trim().strip_prefix("```golden ") else { continue };
        let mut body = String::new();
        for l in lines.by_ref() {
            if l.trim() == "```" {
                break;
            }
            body.push_str(l);
            body.push('\n');
        }
        assert!(out.insert(name.trim().to_string(), body).is_none(), "duplicate block {name}");
    }
    out
}

fn tokens(s: &str) -> Vec<String> {
    s.split_whitespace().map(str::to_ascii_lowercase).collect()
}

#[test]
fn spec_golden_blocks_match_the_code() {
    let produced = produced();
    let documented = documented();
    let mut problems = String::new();
    for (name, bytes) in &produced {
        match documented.get(name) {
            Some(doc) if tokens(doc) == tokens(bytes) => {}
            Some(_) => writeln!(problems, "block {name} differs; the code produces:").unwrap(),
            None => writeln!(problems, "block {name} is missing from SPEC.md; add:").unwrap(),
        }
        if documented.get(name).map(|d| tokens(d)) != Some(tokens(bytes)) {
            writeln!(problems, "```golden {name}\n{bytes}```\n").unwrap();
        }
    }
    for name in documented.keys() {
        if !produced.contains_key(name) {
            writeln!(problems, "SPEC.md block {name} has no instance in tests/golden.rs").unwrap();
        }
    }
    assert!(problems.is_empty(), "{problems}");
}

#[test]
fn golden_instances_decode_back() {
    for (name, message) in link_examples() {
        let mut bytes = frame(&message);
        let decoded = transgrasp_protocol::decode_frame(&mut bytes).unwrap();
        assert_eq!(decoded, message, "{name}");
    }
    for (name, repr) in jaco_examples() {
        assert_eq!(ActuatorRepr::parse_bytes(&repr.to_bytes()), Ok(repr), "{name}");
    }
}

#[test]
fn hand_checked_bytes() {
    // Worked out by hand in SPEC.md: the heartbeat payload is tag 9 then varint 5.
    assert_eq!(payload(&Message::Heartbeat(LinkHeartbeat { seq: 5 })), [0x09, 0x05]);
    // CRC-32C: the catalogue check value, and the heartbeat's CRC quoted in SPEC.md.
    let crc = transgrasp_protocol::link::frame::LINK_CRC;
    assert_eq!(crc.checksum(b"123456789"), 0xE306_9283);
    assert_eq!(crc.checksum(&[0x09, 0x05]), 0x4a26_3801);
    // Position command to finger 0x16, target 3400.0 = 0x45548000.
    let command = ActuatorRepr {
        source: Address::CONTROLLER,
        destination: finger(),
        payload: Payload::PositionCommand { target: 3400.0 },
    };
    assert_eq!(
        command.to_bytes(),
        [
            0x10, 0x00, 0x00, 0x16, 0x00, 0x80, 0x54, 0x45, 0x00, 0x80, 0x54, 0x45, 0, 0, 0, 0, 0,
            0, 0, 0
        ]
    );
}
