//! The onboard host-link service loop fed arbitrary bytes.
//!
//! After a fixed prologue (a valid `Hello` and a `SetObject` that fits the model, so the fuzzer
//! starts where batches and executions are accepted), the input is a program of operations:
//!
//! | op `b % 6` | then | does |
//! | --- | --- | --- |
//! | 0 | `n`, `n` bytes | raw bytes to the link (any framing, garbage) |
//! | 1 | `n` (u16 LE, at most 1,300), `n` bytes | the bytes as a message payload, framed with a correct COBS + CRC (so postcard decoding and every message handler see fuzzed values) |
//! | 2 | `k` | advance the clock by `k` ms and poll (the watchdog, time-outs) |
//! | 3 | - | poll |
//! | 4 | `p` | the fingers meet an object at `p * 30` units (0: no object) |
//! | 5 | - | the bus goes mute / speaks again |
//!
//! Checks: nothing panics; every byte the service sends decodes as a valid, valid-checked
//! frame; the transmit side never holds more than one frame.
#![no_main]

use std::collections::VecDeque;

use libfuzzer_sys::fuzz_target;
use transgrasp_onboard::driver::{ActuatorBus, BusError, Driver, DriverConfig};
use transgrasp_onboard::gripper_points::PointCounts;
use transgrasp_onboard::quant::synth::{SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Activation, Model};
use transgrasp_onboard::service::{Service, ServiceConfig};
use transgrasp_protocol::cobs;
use transgrasp_protocol::jaco::{ActuatorRepr, ActuatorState, Address, Payload};
use transgrasp_protocol::link::frame::LINK_CRC;
use transgrasp_protocol::link::{
    Hello, Limits, LinkDecoder, MAX_FRAME_LEN, Message, PROTOCOL_VERSION, Role, SetObject,
    encode_frame,
};
use transgrasp_protocol::types::{CategoryId, Pose};

const LATENT: usize = 4;

#[derive(Default)]
struct Fingers {
    replies: VecDeque<ActuatorRepr>,
    position: [f32; 3],
    object: Option<f32>,
    mute: bool,
}

impl ActuatorBus for Fingers {
    fn send(&mut self, m: &ActuatorRepr, _now_us: u64) -> Result<(), BusError> {
        if self.mute || self.replies.len() > 64 {
            return Ok(());
        }
        let i = m.destination.finger_index().map(usize::from).ok_or(BusError::Misrouted)?;
        let s = |position, current| ActuatorState { current, position, speed: 0.0, torque: 0.0 };
        let payload = match m.payload {
            Payload::GetActualPosition => Payload::ActualPosition(s(self.position[i], 0.1)),
            Payload::PositionCommand { target } => {
                let p = self.position[i];
                let mut next =
                    if target > p { (p + 300.0).min(target) } else { (p - 300.0).max(target) };
                let mut current = 0.1;
                if let Some(stop) = self.object
                    && next > stop
                {
                    next = stop;
                    current = 0.8;
                }
                self.position[i] = next;
                Payload::PositionReply(s(next, current))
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

/// The synthetic decoder the service refines on: 8 wide, two hidden layers a network, so that
/// a refinement runs a hidden dense layer (the point-major kernels' integer sums, phase maps
/// and sines; on an AVX-512 VNNI core their `vpdpwssd` and broadcast `asm!`) besides layer 0
/// and the output.
fn model() -> &'static [u8] {
    static MODEL: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| {
        let shape = SynthShape {
            latent_dim: LATENT,
            template_hidden: vec![8, 8],
            deform_hidden: vec![8, 8],
            activation: Activation::Sine,
        };
        random_model(1, &shape).expect("synthetic model")
    })
}

fn frame(m: &Message) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(m, &mut out).expect("encodes");
    out[..n].to_vec()
}

/// Frames arbitrary payload bytes with a correct CRC and COBS.
fn frame_payload(payload: &[u8]) -> Vec<u8> {
    let mut body = payload.to_vec();
    body.extend_from_slice(&LINK_CRC.checksum(payload).to_le_bytes());
    let mut out = vec![0u8; cobs::max_encoded_len(body.len()) + 1];
    match cobs::encode(&body, &mut out) {
        Ok(n) => {
            out.truncate(n);
            out.push(0);
            out
        }
        Err(_) => Vec::new(),
    }
}

struct Host {
    decoder: LinkDecoder,
}

impl Host {
    /// Takes everything the service wants to send and checks it.
    fn drain<B: ActuatorBus>(&mut self, s: &mut Service<'_, B>) {
        for _ in 0..64 {
            let pending = s.pending_tx();
            if pending.is_empty() {
                break;
            }
            assert!(pending.len() <= MAX_FRAME_LEN);
            let bytes = pending.to_vec();
            // A slow port: at most 100 bytes at a time.
            let n = bytes.len().min(100);
            for r in self.decoder.feed(&bytes[..n]) {
                let m = r.expect("the service sends only valid frames");
                m.validate().expect("the service sends only valid messages");
            }
            s.consume_tx(n);
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let model = Model::parse(model()).expect("parses");
    let driver = Driver::new(Fingers::default(), DriverConfig::KG2).expect("driver");
    let mut config = ServiceConfig::DEFAULT;
    config.refine.point_counts = PointCounts { palm: 2, per_finger: 3 };
    config.refine.steps = 2;
    config.grasps_per_poll = 64;
    let mut service = Service::new(driver, model, config).expect("service");
    let mut host = Host { decoder: LinkDecoder::new() };
    let mut now = 0u64;
    let hello = Message::Hello(Hello {
        version: PROTOCOL_VERSION,
        role: Role::Host,
        limits: Limits::BUILT,
        capabilities: 0,
    });
    let object = Message::SetObject(SetObject {
        object_id: 1,
        category: CategoryId::MUG,
        latent: heapless::Vec::from_slice(&random_latent(2, LATENT)).expect("fits"),
        scale: 0.2,
        pose: Pose::IDENTITY,
    });
    service.receive(&frame(&hello), now);
    service.receive(&frame(&object), now);
    service.poll(now);
    host.drain(&mut service);

    let mut rest = data;
    let mut take = |n: usize| {
        let (a, b) = rest.split_at(n.min(rest.len()));
        rest = b;
        a
    };
    for _ in 0..256 {
        let Some(&op) = take(1).first() else { break };
        match op % 6 {
            0 => {
                let n = take(1).first().copied().unwrap_or(0);
                let bytes = take(usize::from(n));
                service.receive(bytes, now);
            }
            1 => {
                let len = take(2);
                let n = usize::from(len.first().copied().unwrap_or(0))
                    | usize::from(len.get(1).copied().unwrap_or(0)) << 8;
                let payload = take(n.min(1_300));
                service.receive(&frame_payload(payload), now);
            }
            2 => {
                let k = take(1).first().copied().unwrap_or(0);
                now += u64::from(k) * 1_000;
                service.poll(now);
            }
            3 => {
                now += 1_000;
                service.poll(now);
            }
            4 => {
                let p = take(1).first().copied().unwrap_or(0);
                service.driver_mut().bus_mut().object =
                    if p == 0 { None } else { Some(f32::from(p) * 30.0) };
            }
            _ => {
                let bus = service.driver_mut().bus_mut();
                bus.mute = !bus.mute;
            }
        }
        host.drain(&mut service);
    }
    // Let everything settle: the watchdog, time-outs, refinement.
    for _ in 0..50 {
        now += 10_000;
        service.poll(now);
        host.drain(&mut service);
    }
});
