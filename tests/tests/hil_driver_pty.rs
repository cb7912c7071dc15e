//! Hardware in the loop over pseudo-terminals: the onboard gripper driver against the simulated
//! JACO arm running as its own process (`hil-jaco-sim serve`, the `jaco-sim` command line) on a
//! pty, in real time. A grasp ends with the object detected and held; each injected fault ends
//! in a safe, reported state within 250 ms of its onset, never a hang.

use std::path::Path;
use std::time::Duration;

use transgrasp_onboard::driver::{Detection, FaultKind, State};
use transgrasp_protocol::jaco::ErrorCode;
use transgrasp_sim::bus::width_to_finger_units;
use transgrasp_tests::{PtyDriver, SimProcess, is_settled};

const SIM: &str = env!("CARGO_BIN_EXE_hil-jaco-sim");
/// The object between the fingers (m) and the width commanded (narrower).
const OBJECT_WIDTH: f32 = 0.06;
const GRASP_WIDTH: f32 = 0.03;
/// Every fault must end in a safe, reported state this soon after its onset.
const SAFE_WITHIN: Duration = Duration::from_millis(250);
/// The watchdog fires 250 ms after the last heartbeat; the driver polls every 250 µs or so, and
/// the scheduler of a loaded machine may add a few ms.
const WATCHDOG_SLACK: Duration = Duration::from_millis(20);
/// A stalled finger's position agrees with the object's contact this well (units).
const CONTACT_TOLERANCE_UNITS: f32 = 1.0;
/// How long a simulator process serves before it stops on its own.
const SIM_LIFETIME_S: &str = "20";

fn start(args: &[&str]) -> (SimProcess, PtyDriver) {
    let mut all = vec!["--duration-s", SIM_LIFETIME_S];
    all.extend_from_slice(args);
    let sim = SimProcess::start(Path::new(SIM), &all).unwrap_or_else(|e| panic!("{e}"));
    let mut d = PtyDriver::open(&sim.path).unwrap_or_else(|e| panic!("{e}"));
    d.bring_up().unwrap_or_else(|e| panic!("{e}; sim log: {:?}", sim.lines()));
    (sim, d)
}

/// Closes to [`GRASP_WIDTH`] (the fault onset with `--fault-onset close`) and waits for the
/// driver to settle; the time from the command.
fn close_and_settle(d: &mut PtyDriver) -> Duration {
    let now = d.now();
    d.driver.close_to_width(GRASP_WIDTH, now).unwrap();
    d.run_until(Duration::from_secs(3), is_settled)
        .unwrap_or_else(|| panic!("the driver hung: {:?}", d.driver.status()))
}

#[test]
fn grasp_over_a_pty_detects_and_holds_the_object() {
    let (sim, mut d) = start(&["--object-width", "0.06"]);
    let took = close_and_settle(&mut d);
    let status = d.driver.status();
    assert_eq!(status.state, State::ObjectDetected, "{status:?}");
    assert_eq!(status.detection, Detection::ContactClosing);
    let contact = width_to_finger_units(OBJECT_WIDTH);
    for f in status.fingers() {
        assert!((f.position.units() - contact).abs() < CONTACT_TOLERANCE_UNITS, "{f:?}");
        assert!(f.fresh, "{f:?}");
    }
    // Travel from open to contact at 5,000 units/s.
    assert!(took > Duration::from_secs_f32(contact / 5_000.0), "{took:?}");
    // The simulator saw both fingers stop on the object.
    for finger in ["0x16", "0x17"] {
        let line = format!("finger {finger} stopped on the object");
        assert!(sim.wait_for_line(&line, Duration::from_secs(1)).is_some(), "{:?}", sim.lines());
    }
    // It holds for half a second with the current above contact and within the limit.
    d.run_for(Duration::from_millis(500));
    let status = d.driver.status();
    assert_eq!(status.state, State::ObjectDetected);
    for f in status.fingers() {
        assert!(f.current_a >= d.driver.config().contact_current_a, "{f:?}");
        assert!(f.current_a <= d.driver.config().current_limit_a + 0.1, "{f:?}");
    }
    let now = d.now();
    d.driver.open(now).unwrap();
    d.run_until(Duration::from_secs(3), |s| s == State::Ready).expect("open");
    assert!(!d.driver.status().object_detected);
}

#[test]
fn persistent_actuator_error_faults_safely() {
    let (sim, mut d) = start(&[
        "--object-width",
        "0.06",
        "--error-code",
        "8",
        "--persistent",
        "--fault-onset",
        "close",
    ]);
    let took = close_and_settle(&mut d);
    let status = d.driver.status();
    assert_eq!(status.state, State::Fault, "{status:?}");
    assert_eq!(
        status.faults.first().map(|f| f.kind),
        Some(FaultKind::ActuatorError(ErrorCode::Current))
    );
    assert!(took <= SAFE_WITHIN, "{took:?}");
    assert!(
        sim.wait_for_line("error 8 latched", Duration::from_secs(1)).is_some(),
        "{:?}",
        sim.lines()
    );
}

#[test]
fn stuck_finger_faults_safely() {
    let (_sim, mut d) = start(&["--stuck-finger", "0x16", "--fault-onset", "close"]);
    let took = close_and_settle(&mut d);
    let status = d.driver.status();
    assert_eq!(status.state, State::Fault, "{status:?}");
    assert_eq!(status.faults.first().map(|f| f.kind), Some(FaultKind::StuckFinger));
    assert!(took <= SAFE_WITHIN, "{took:?}");
}

#[test]
fn dead_link_times_out_safely() {
    let (sim, mut d) =
        start(&["--object-width", "0.06", "--drop", "1.0", "--fault-onset", "close"]);
    let took = close_and_settle(&mut d);
    let status = d.driver.status();
    assert_eq!(status.state, State::Fault, "{status:?}");
    assert_eq!(status.faults.first().map(|f| f.kind), Some(FaultKind::ActuatorTimeout));
    assert!(took <= SAFE_WITHIN, "{took:?}");
    assert!(sim.wait_for_line("fault onset: link drop 1", Duration::from_secs(1)).is_some());
}

#[test]
fn lossy_link_still_grasps() {
    let (_sim, mut d) = start(&[
        "--object-width",
        "0.06",
        "--drop",
        "0.02",
        "--corrupt",
        "0.02",
        "--duplicate",
        "0.05",
        "--delay",
        "0.05",
        "--delay-ms",
        "15",
        "--seed",
        "11",
        "--fault-onset",
        "close",
    ]);
    close_and_settle(&mut d);
    let status = d.driver.status();
    assert_eq!(status.state, State::ObjectDetected, "{status:?}");
    assert!(status.counters.retries > 0 || status.counters.unexpected > 0, "{status:?}");
}

#[test]
fn heartbeat_loss_and_emergency_stop_end_safe() {
    let (sim, mut d) = start(&["--object-width", "0.06"]);
    // Heartbeats stop as the fingers start closing from fully open (a 1.3 s stroke).
    let now = d.now();
    d.driver.close_to_width(GRASP_WIDTH, now).unwrap();
    d.heartbeat = false;
    let took = d.run_until(Duration::from_secs(2), is_settled).expect("watchdog");
    let status = d.driver.status();
    assert_eq!(status.state, State::Stopped, "{status:?}");
    assert_eq!(status.faults.first().map(|f| f.kind), Some(FaultKind::HostWatchdog));
    assert!(took <= SAFE_WITHIN + WATCHDOG_SLACK, "{took:?}");
    // Bring up again, close, and stop hard mid-stroke: servos off within one poll's round trip.
    d.heartbeat = true;
    d.bring_up().unwrap();
    let now = d.now();
    d.driver.close_to_width(GRASP_WIDTH, now).unwrap();
    d.run_for(Duration::from_millis(50));
    let now = d.now();
    d.driver.emergency_stop(now);
    assert_eq!(d.driver.state(), State::EStopped);
    for finger in ["0x16", "0x17"] {
        let line = format!("actuator {finger} servo off");
        // Bring-up turns servos on; only the emergency stop turns them off.
        let found = sim.wait_for_line(&line, SAFE_WITHIN);
        assert!(found.is_some(), "{finger}: {:?}", sim.lines());
    }
}
