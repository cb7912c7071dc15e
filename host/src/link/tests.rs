//! The client against the real onboard service loop, in a thread, over an in-process socket
//! pair and over a pseudo-terminal pair; the fingers are a scripted fake bus.

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};
use transgrasp_onboard::driver::{ActuatorBus, BusError, Driver, DriverConfig};
use transgrasp_onboard::quant::synth::{SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Activation, Model};
use transgrasp_onboard::service::{Service, ServiceConfig};
use transgrasp_protocol::jaco::{ActuatorRepr, ActuatorState, Address, Payload};
use transgrasp_protocol::link::{DriverState, ErrorCode, FaultCode, SetObject};
use transgrasp_protocol::types::{CategoryId, GraspPoints, Pose};

use super::*;

const LATENT: usize = 8;
const T: Duration = Duration::from_secs(5);

/// Fingers that answer at once and stop at 3,000 units (an object) while closing.
#[derive(Default)]
struct Fingers {
    replies: VecDeque<ActuatorRepr>,
    position: [f32; 3],
}

impl ActuatorBus for Fingers {
    fn send(&mut self, m: &ActuatorRepr, _now_us: u64) -> Result<(), BusError> {
        let i = m.destination.finger_index().map(usize::from).ok_or(BusError::Misrouted)?;
        let s = |position, current| ActuatorState { current, position, speed: 0.0, torque: 0.0 };
        let payload = match m.payload {
            Payload::GetActualPosition => Payload::ActualPosition(s(self.position[i], 0.1)),
            Payload::PositionCommand { target } => {
                let p = self.position[i];
                let next =
                    if target > p { (p + 120.0).min(target) } else { (p - 120.0).max(target) };
                let (next, current) = if next > 3000.0 { (3000.0, 0.8) } else { (next, 0.1) };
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

fn model_bytes() -> Vec<u8> {
    let shape = SynthShape {
        latent_dim: LATENT,
        template_hidden: vec![16, 16],
        deform_hidden: vec![16, 16],
        activation: Activation::Sine,
    };
    random_model(11, &shape).unwrap()
}

/// Runs the onboard service at 1 kHz over `read`/`write` (non-blocking: 0 when nothing moves)
/// until `stop`.
fn serve(
    mut read: impl FnMut(&mut [u8]) -> usize,
    mut write: impl FnMut(&[u8]) -> usize,
    stop: Arc<AtomicBool>,
) {
    let bytes = model_bytes();
    let model = Model::parse(&bytes).unwrap();
    let driver = Driver::new(Fingers::default(), DriverConfig::KG2).unwrap();
    let mut config = ServiceConfig::DEFAULT;
    config.refine.point_counts =
        transgrasp_onboard::gripper_points::PointCounts { palm: 10, per_finger: 20 };
    config.grasps_per_poll = 4;
    let mut service = Service::new(driver, model, config).unwrap();
    let start = Instant::now();
    let mut buf = [0u8; 512];
    while !stop.load(Ordering::SeqCst) {
        let now = start.elapsed().as_micros() as u64;
        let n = read(&mut buf);
        service.receive(&buf[..n], now);
        service.poll(now);
        while !service.pending_tx().is_empty() {
            let n = write(service.pending_tx());
            if n == 0 {
                break;
            }
            service.consume_tx(n);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn object() -> SetObject {
    SetObject {
        object_id: 2,
        category: CategoryId::MUG,
        latent: heapless::Vec::from_slice(&random_latent(5, LATENT)).unwrap(),
        scale: 0.15,
        pose: Pose { rotation: Pose::IDENTITY.rotation, translation: [0.5, 0.0, 0.1] },
    }
}

fn grasps(n: usize) -> Vec<GraspPoints> {
    (0..n)
        .map(|i| {
            let a = i as f32 * 0.41;
            GraspPoints {
                p1: [-0.03 * a.cos(), -0.03 * a.sin(), 0.0],
                p2: [0.03 * a.cos(), 0.03 * a.sin(), 0.0],
                depth: 0.17,
                approach: [0.0, 0.0, -1.0],
            }
        })
        .collect()
}

/// Hello, object, 20 grasps, execute the best, hold; then the watchdog and a reset.
fn session(link: &mut LinkClient) {
    let hello = link.hello(T).unwrap();
    assert_eq!(hello.role, Role::Onboard);
    assert_eq!(usize::from(hello.limits.max_latent), LATENT);
    link.wait_status(|s| s.state == DriverState::Ready, T).unwrap();

    let mut wrong = object();
    wrong.category = CategoryId::BOWL;
    match link.set_object(&wrong, T) {
        Err(LinkError::Refused(e)) => assert_eq!(e.code, ErrorCode::WrongDecoder),
        other => panic!("a bowl on a mug decoder is refused: {other:?}"),
    }
    link.set_object(&object(), T).unwrap();
    let ranked = link.refine(7, 2, &grasps(20), T).unwrap();
    assert!(!ranked.is_empty() && ranked.len() <= 20);
    let mut seen: Vec<u16> = ranked.iter().map(|g| g.source_index).collect();
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(seen.len(), ranked.len(), "each source grasp ranked once");

    link.execute(7, 0, T).unwrap();
    let held = link.wait_status(|s| s.state == DriverState::Holding, T).unwrap();
    assert!(held.object_detected);
    match link.execute(7, ranked.len() as u16, T) {
        Err(LinkError::Refused(e)) => assert_eq!(e.code, ErrorCode::BadRank),
        other => panic!("a rank beyond the batch is refused: {other:?}"),
    }

    // A silent host: the onboard watchdog stops motion (keeping the grip) within 250 ms.
    link.set_heartbeat(false);
    let t0 = Instant::now();
    let s = link.wait_status(|s| s.state == DriverState::Stopped, T).unwrap();
    assert!(t0.elapsed() < Duration::from_millis(600), "stopped after {:?}", t0.elapsed());
    assert!(s.faults.iter().any(|f| f.code == FaultCode::HostWatchdog));
    assert!(s.object_detected, "the watchdog holds the object");
    link.set_heartbeat(true);
    link.reset(T).unwrap();
    link.wait_status(|s| s.state == DriverState::Ready && s.faults.is_empty(), T).unwrap();
    link.stop(T).unwrap();
    link.wait_status(|s| s.state == DriverState::Stopped, T).unwrap();
}

#[test]
fn client_and_service_over_a_socket_pair() {
    let (host, onboard) = UnixStream::pair().unwrap();
    onboard.set_nonblocking(true).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let server = {
        let stop = Arc::clone(&stop);
        let mut r = onboard.try_clone().unwrap();
        let mut w = onboard;
        std::thread::spawn(move || {
            serve(
                move |buf| r.read(buf).unwrap_or(0),
                move |buf| match w.write(buf) {
                    Ok(n) => n,
                    Err(e) if e.kind() == ErrorKind::WouldBlock => 0,
                    Err(e) => panic!("onboard write: {e}"),
                },
                stop,
            )
        })
    };
    host.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let mut link = LinkClient::from_stream(host.try_clone().unwrap(), host);
    session(&mut link);
    assert_eq!(link.bad_frames(), 0);
    stop.store(true, Ordering::SeqCst);
    server.join().unwrap();
}

#[test]
fn client_and_service_over_a_pty() {
    let (mut master, slave) = TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    master.set_timeout(Duration::from_millis(1)).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let server = {
        let stop = Arc::clone(&stop);
        let mut w = master.try_clone_native().unwrap();
        std::thread::spawn(move || {
            serve(
                move |buf| match master.bytes_to_read() {
                    Ok(0) | Err(_) => 0,
                    Ok(_) => master.read(buf).unwrap_or(0),
                },
                move |buf| w.write(buf).unwrap_or(0),
                stop,
            )
        })
    };
    let mut link = LinkClient::open_serial(&path, 921_600).unwrap();
    session(&mut link);
    stop.store(true, Ordering::SeqCst);
    server.join().unwrap();
    drop(slave);
}

#[test]
fn a_missing_port_and_a_silent_peer_are_clear_errors() {
    let e = LinkClient::open_serial("/dev/does-not-exist", 115_200).unwrap_err();
    assert!(e.to_string().contains("/dev/does-not-exist"), "{e}");
    let (host, _peer) = UnixStream::pair().unwrap();
    host.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let mut link = LinkClient::from_stream(host.try_clone().unwrap(), host);
    let e = link.hello(Duration::from_millis(100)).unwrap_err();
    assert!(matches!(e, LinkError::Timeout { waiting_for: "hello", .. }), "{e}");
    assert!(e.to_string().contains("transgrasp-onboard"));
}
