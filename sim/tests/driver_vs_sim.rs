//! The onboard gripper driver against the simulated JACO bus, on CAN and on serial, on one
//! simulated clock: deterministic and instant.

mod common;

use common::harness::{
    Bench, FaultCase, GRASP_WIDTH, OBJECT_WIDTH, Outcome, TICK_US, Transport, run_scenario,
};
use proptest::prelude::*;
use transgrasp_onboard::driver::{Detection, FaultKind, State, kg2};
use transgrasp_protocol::can::CanFrame;
use transgrasp_protocol::jaco::{ErrorCode, FingerPosition};
use transgrasp_sim::bus::{Direction, FreeFingers, ObjectBetweenFingers, width_to_finger_units};

/// Every fault must end in a safe, reported state this soon after its onset (µs).
const SAFE_WITHIN_US: u64 = 250_000;
/// How close a stalled finger must be to the object's contact position (units).
const CONTACT_TOLERANCE_UNITS: f32 = 1.0;
/// How close an unobstructed finger must get to its target (units): the driver's tolerance.
const TARGET_TOLERANCE_UNITS: f32 = 40.0;
/// The two copies of the KG-2 opening table (onboard, sim) must agree this well (units).
const TABLE_AGREEMENT_UNITS: f32 = 0.5;
/// Seed of the fault scenarios.
const SEED: u64 = 7;

fn contact_units() -> f32 {
    width_to_finger_units(OBJECT_WIDTH)
}

#[test]
fn kg2_tables_agree() {
    for mm in 0..=125 {
        let w = mm as f32 * 1e-3;
        let onboard = kg2::width_to_position(w).units();
        let sim = width_to_finger_units(w);
        assert!((onboard - sim).abs() < TABLE_AGREEMENT_UNITS, "{w}: {onboard} vs {sim}");
    }
}

#[test]
fn bring_up_close_on_object_and_open() {
    for transport in Transport::ALL {
        let mut bench = Bench::new(transport, Box::new(ObjectBetweenFingers::new(OBJECT_WIDTH)), 1);
        assert_eq!(bench.driver.state(), State::Idle);
        bench.bring_up().expect("bring-up");
        for a in bench.sim.arm().actuators().filter(|a| a.address.finger_index().is_some()) {
            assert!(a.addressed && a.servo, "{transport:?}: {a:?}");
        }
        let now = bench.now();
        bench.driver.close_to_width(GRASP_WIDTH, now).unwrap();
        assert_eq!(bench.driver.state(), State::Closing);
        let took = bench.run_until(2_000_000, |s| s != State::Closing).expect("closing must end");
        let status = bench.driver.status();
        assert_eq!(status.state, State::ObjectDetected, "{transport:?}: {status:?}");
        assert!(status.object_detected);
        assert_eq!(status.detection, Detection::ContactClosing);
        assert!(status.faults.is_empty(), "{:?}", status.faults);
        // Travel to contact at 5,000 units/s, then the stall window.
        let travel_us = (contact_units() / 5_000.0 * 1e6) as u64;
        assert!(took > travel_us, "{transport:?}: {took} µs");
        for f in status.fingers() {
            assert!(
                (f.position.units() - contact_units()).abs() < CONTACT_TOLERANCE_UNITS,
                "{f:?}"
            );
            assert!((f.width_m - OBJECT_WIDTH).abs() < 1e-3, "{f:?}");
            assert!(f.fresh);
        }
        // The grip holds, within the current limit.
        bench.run_for(300_000);
        let status = bench.driver.status();
        assert_eq!(status.state, State::ObjectDetected);
        for f in status.fingers() {
            assert!(f.current_a <= bench.driver.config().current_limit_a + 0.1, "{f:?}");
            assert!(f.current_a >= bench.driver.config().contact_current_a, "{f:?}");
        }
        let now = bench.now();
        bench.driver.open(now).unwrap();
        bench.run_until(2_000_000, |s| s == State::Ready).expect("open");
        let status = bench.driver.status();
        assert!(!status.object_detected);
        assert_eq!(status.detection, Detection::AtTarget);
        for f in status.fingers() {
            assert!(f.position.units() < TARGET_TOLERANCE_UNITS, "{f:?}");
        }
    }
}

/// Walls thinner than the service's smallest close target (a bowl's 4 mm rim) are pinched with
/// the fingers commanded fully closed. Near the closed end the KG-2's gap changes steeply with
/// the finger angle, so the fingers stop only 50-150 units short of the command, where the
/// blocked current is lowest: the driver must still report the object, not a stuck finger
/// (demo `--category bowl --seed 3` and `--seed 8` were faulted this way with a 0.5 A
/// threshold while physics held the bowl).
#[test]
fn a_thin_wall_pinched_fully_closed_is_an_object() {
    use transgrasp_onboard::service::ServiceConfig;
    for wall in [0.002f32, 0.003, 0.004, 0.006] {
        let target = ServiceConfig::DEFAULT.close_target(wall);
        assert_eq!(target, 0.0, "a {wall} m wall is pinched fully closed");
        for transport in Transport::ALL {
            let mut bench = Bench::new(transport, Box::new(ObjectBetweenFingers::new(wall)), 1);
            bench.bring_up().expect("bring-up");
            let now = bench.now();
            bench.driver.close_to_width(target, now).unwrap();
            bench.run_until(2_000_000, |s| s != State::Closing).expect("closing must end");
            let status = bench.driver.status();
            assert_eq!(status.state, State::ObjectDetected, "{wall} m, {transport:?}: {status:?}");
            assert!(status.faults.is_empty(), "{:?}", status.faults);
            for f in status.fingers() {
                assert!((f.width_m - wall).abs() < 1e-3, "{wall} m: {f:?}");
            }
        }
    }
}

#[test]
fn close_without_object_reaches_target() {
    for transport in Transport::ALL {
        let mut bench = Bench::new(transport, Box::new(FreeFingers), 2);
        bench.bring_up().expect("bring-up");
        let now = bench.now();
        bench.driver.close_to_width(GRASP_WIDTH, now).unwrap();
        bench.run_until(3_000_000, |s| s != State::Closing).expect("closing must end");
        let status = bench.driver.status();
        assert_eq!(status.state, State::AtTarget);
        assert!(!status.object_detected);
        let target = kg2::width_to_position(GRASP_WIDTH).units();
        for f in status.fingers() {
            assert!((f.position.units() - target).abs() < TARGET_TOLERANCE_UNITS, "{f:?}");
        }
    }
}

#[test]
fn commands_are_refused_before_bring_up_and_after_a_stop() {
    let mut bench = Bench::new(Transport::Can, Box::new(FreeFingers), 3);
    let now = bench.now();
    let err = bench.driver.close_to_width(0.05, now).unwrap_err();
    assert_eq!(err.kind(), transgrasp_onboard::driver::ErrorKind::NotReady);
    bench.bring_up().unwrap();
    assert_eq!(
        bench.driver.close_to_width(f32::NAN, now).unwrap_err().kind(),
        transgrasp_onboard::driver::ErrorKind::InvalidInput
    );
    let now = bench.now();
    bench.driver.emergency_stop(now);
    assert!(bench.driver.open(now).is_err());
    // Reset: bring-up again, then motion works.
    bench.bring_up().expect("bring-up after e-stop");
    let now = bench.now();
    bench.driver.open(now).unwrap();
}

fn check_safe(case: FaultCase, transport: Transport, o: &Outcome) {
    let t = o.time_to_safe_us.unwrap_or_else(|| panic!("{case:?} on {transport:?} hung: {o:?}"));
    let limit =
        if case == FaultCase::HeartbeatLoss { SAFE_WITHIN_US + TICK_US } else { SAFE_WITHIN_US };
    assert!(t <= limit, "{case:?} on {transport:?}: {t} µs: {o:?}");
    assert!(o.stable, "{case:?} on {transport:?} not stable: {o:?}");
    match o.state {
        State::ObjectDetected => {
            for p in &o.sim_positions {
                assert!((p - contact_units()).abs() < CONTACT_TOLERANCE_UNITS, "{o:?}");
            }
            assert!(o.object_detected);
        }
        State::Fault | State::Stopped | State::EStopped => assert!(o.fault.is_some(), "{o:?}"),
        other => panic!("{case:?} on {transport:?} ended in {other:?}"),
    }
}

#[test]
fn clean_bus_grasps_within_the_safe_time() {
    for transport in Transport::ALL {
        let o = run_scenario(transport, FaultCase::None, SEED);
        check_safe(FaultCase::None, transport, &o);
        assert_eq!(o.state, State::ObjectDetected);
        assert_eq!(o.counters.retries, 0);
    }
}

#[test]
fn dead_or_garbled_bus_faults_on_timeout() {
    for transport in Transport::ALL {
        for case in [
            FaultCase::Drop(1.0),
            FaultCase::Corrupt(1.0),
            FaultCase::Delay { p: 1.0, us: 300_000 },
        ] {
            let o = run_scenario(transport, case, SEED);
            check_safe(case, transport, &o);
            assert_eq!(o.state, State::Fault, "{case:?} {transport:?}");
            assert_eq!(o.fault.map(|f| f.kind), Some(FaultKind::ActuatorTimeout));
            assert!(o.counters.retries > 0 && o.counters.timeouts > 0);
        }
    }
}

#[test]
fn lossy_bus_recovers_by_retrying() {
    for transport in Transport::ALL {
        for case in [
            FaultCase::Drop(0.02),
            FaultCase::Corrupt(0.02),
            FaultCase::Delay { p: 0.05, us: 15_000 },
        ] {
            let o = run_scenario(transport, case, SEED);
            check_safe(case, transport, &o);
            assert_eq!(o.state, State::ObjectDetected, "{case:?} {transport:?}: {o:?}");
            assert!(o.counters.retries > 0, "{case:?} {transport:?}: {o:?}");
        }
    }
}

#[test]
fn duplicated_frames_are_ignored_or_fault_safely() {
    for transport in Transport::ALL {
        for case in [FaultCase::Duplicate(0.3), FaultCase::Duplicate(1.0)] {
            let o = run_scenario(transport, case, SEED);
            check_safe(case, transport, &o);
            if transport == Transport::Serial {
                // Whole duplicated messages: the second copy matches nothing.
                assert_eq!(o.state, State::ObjectDetected, "{case:?}: {o:?}");
                assert!(o.counters.unexpected > 0);
            }
        }
    }
}

#[test]
fn actuator_errors_are_cleared_or_fault() {
    for transport in Transport::ALL {
        let o = run_scenario(transport, FaultCase::ActuatorError { persistent: false }, SEED);
        check_safe(FaultCase::ActuatorError { persistent: false }, transport, &o);
        assert_eq!(o.state, State::ObjectDetected, "{o:?}");
        assert!(o.counters.fault_clears >= 1 && o.counters.error_reports >= 1);
        let o = run_scenario(transport, FaultCase::ActuatorError { persistent: true }, SEED);
        check_safe(FaultCase::ActuatorError { persistent: true }, transport, &o);
        assert_eq!(o.state, State::Fault);
        assert_eq!(o.fault.map(|f| f.kind), Some(FaultKind::ActuatorError(ErrorCode::Current)));
    }
}

#[test]
fn stuck_finger_faults() {
    for transport in Transport::ALL {
        let o = run_scenario(transport, FaultCase::StuckFinger, SEED);
        check_safe(FaultCase::StuckFinger, transport, &o);
        assert_eq!(o.state, State::Fault);
        assert_eq!(o.fault.map(|f| f.kind), Some(FaultKind::StuckFinger));
    }
}

#[test]
fn heartbeat_loss_stops_motion() {
    for transport in Transport::ALL {
        let o = run_scenario(transport, FaultCase::HeartbeatLoss, SEED);
        check_safe(FaultCase::HeartbeatLoss, transport, &o);
        assert_eq!(o.state, State::Stopped);
        assert_eq!(o.fault.map(|f| f.kind), Some(FaultKind::HostWatchdog));
        // Stopped mid-stroke, before the object: no grip, servos still on (holding).
        assert!(!o.object_detected);
        assert!(o.servos_on);
        for p in &o.sim_positions {
            assert!(*p < contact_units() - TARGET_TOLERANCE_UNITS, "{o:?}");
        }
    }
}

#[test]
fn emergency_stop_turns_servos_off() {
    for transport in Transport::ALL {
        let o = run_scenario(transport, FaultCase::EmergencyStop, SEED);
        check_safe(FaultCase::EmergencyStop, transport, &o);
        assert_eq!(o.state, State::EStopped);
        assert!(!o.servos_on, "{o:?}");
        assert!(o.time_to_safe_us.is_some_and(|t| t <= TICK_US), "{o:?}");
    }
}

/// Ticks the driver alone (no simulated arm) with `garbage` arriving on the bus; it must never
/// panic and must give up bring-up with a time-out fault.
fn garbage_only(transport: Transport, garbage: &[Vec<u8>]) {
    let mut bench = Bench::new(transport, Box::new(FreeFingers), 0);
    let now = bench.now();
    bench.driver.bring_up(now);
    let mut chunks = garbage.iter();
    for _ in 0..(200_000 / TICK_US) {
        let now = bench.clock.advance(TICK_US);
        if let Some(chunk) = chunks.next() {
            match &bench.link {
                common::harness::AnyLink::Serial(l) => l.inject(Direction::ToController, chunk),
                common::harness::AnyLink::Can(l) => {
                    for piece in chunk.chunks(10) {
                        let (id, data) = piece.split_at(piece.len().min(2));
                        let raw = u32::from(u16::from_le_bytes([
                            id.first().copied().unwrap_or(0),
                            id.get(1).copied().unwrap_or(0) & 0x07,
                        ]));
                        if let Some(f) = CanFrame::from_raw(raw, false, &data[..data.len().min(8)])
                        {
                            l.inject(Direction::ToController, f);
                        }
                    }
                }
            }
        }
        bench.driver.host_heartbeat(now);
        bench.driver.poll(now);
    }
    let status = bench.driver.status();
    assert_eq!(status.state, State::Fault, "{status:?}");
    assert_eq!(status.faults.first().map(|f| f.kind), Some(FaultKind::ActuatorTimeout));
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 64,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x0073_696d),
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_bytes_never_panic_the_driver(
        garbage in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..64), 0..200),
    ) {
        garbage_only(Transport::Serial, &garbage);
        garbage_only(Transport::Can, &garbage);
    }

    #[test]
    fn garbage_mixed_into_a_working_bus_is_survived(
        garbage in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 1..32), 1..40),
        seed in 0u64..1000,
    ) {
        let mut bench = Bench::new(Transport::Serial, Box::new(ObjectBetweenFingers::new(OBJECT_WIDTH)), seed);
        bench.bring_up().expect("bring-up");
        let now = bench.now();
        bench.driver.close_to_width(GRASP_WIDTH, now).unwrap();
        let mut chunks = garbage.iter();
        let mut settled = false;
        for i in 0..(2_000_000 / TICK_US) {
            if i % 8 == 0
                && let (Some(chunk), common::harness::AnyLink::Serial(l)) = (chunks.next(), &bench.link) {
                    l.inject(Direction::ToController, chunk);
                }
            let state = bench.tick();
            if common::harness::is_settled(state) {
                settled = true;
                break;
            }
        }
        prop_assert!(settled, "{:?}", bench.driver.status());
        let status = bench.driver.status();
        prop_assert!(matches!(status.state, State::ObjectDetected | State::Fault), "{:?}", status);
        if status.state == State::ObjectDetected {
            for f in status.fingers() {
                prop_assert!((f.position.units() - contact_units()).abs() < CONTACT_TOLERANCE_UNITS);
            }
        }
        let _ = FingerPosition::OPEN;
    }
}

fn outcome_text(o: &Outcome) -> String {
    let fault = o.fault.map_or_else(|| "no fault".to_string(), |f| format!("{:?}", f.kind));
    let grip = if o.object_detected { ", object held" } else { "" };
    let servo = if o.servos_on { "" } else { ", servos off" };
    format!("{:?} ({fault}{grip}{servo})", o.state)
}

/// The fault matrix of docs/MEASUREMENTS.md: every injected fault on both transports, the state
/// it ends in and the time from its onset to that safe state (simulated clock, deterministic).
/// Print it with `cargo test -p transgrasp-sim --test driver_vs_sim fault_matrix -- --nocapture`.
#[test]
fn fault_matrix() {
    let mut table = String::from(
        "| fault | transport | observed outcome | time to safe state (ms) | retries / time-outs / clears | frames dropped / corrupted / duplicated / delayed |\n\
         | --- | --- | --- | --- | --- | --- |\n",
    );
    for case in FaultCase::MATRIX {
        for transport in Transport::ALL {
            let o = run_scenario(transport, case, SEED);
            check_safe(case, transport, &o);
            let [a, b] = o.injected;
            table.push_str(&format!(
                "| {} | {} | {} | {:.2} | {} / {} / {} | {} / {} / {} / {} |\n",
                case.describe(),
                transport.name(),
                outcome_text(&o),
                o.time_to_safe_us.unwrap_or(u64::MAX) as f64 / 1000.0,
                o.counters.retries,
                o.counters.timeouts,
                o.counters.fault_clears,
                a.dropped + b.dropped,
                a.corrupted + b.corrupted,
                a.duplicated + b.duplicated,
                a.delayed + b.delayed,
            ));
        }
    }
    println!("{table}");
}

/// The fingers driven by the driver stop where the physics trial's fingers stopped on a cup,
/// the current rises, and the driver reports the object.
#[test]
fn physics_backed_fingers_stop_on_a_cup() {
    use transgrasp_protocol::gripper::GripperGeometry;
    use transgrasp_sim::bus::PhysicsContact;
    use transgrasp_sim::{
        DecompositionCache, GraspPose, ObjectMesh, PreparedObject, Protocol, TrialSettings,
        VhacdSettings,
    };
    let cup = PreparedObject::new(
        ObjectMesh::cup(0.03, 0.05, 0.004, 0.006, 32),
        &VhacdSettings::default(),
        &DecompositionCache::in_memory(),
    )
    .unwrap();
    let g = GripperGeometry::JACO2_2F;
    // From the side (approach -x), closing along y, the pads' middle on the cup's axis.
    let depth = 0.5 * (g.finger_base_z + g.finger_tip_z);
    let grasp = GraspPose::from_axes(
        [0.0, 0.0, 1.0],
        [0.0, 1.0, 0.0],
        [-1.0, 0.0, 0.0],
        [depth, 0.0, 0.0],
        0.06,
    );
    let physics = PhysicsContact::from_trial(
        &cup,
        &g,
        &grasp,
        &Protocol::reference(),
        &TrialSettings::exact(),
        5,
    )
    .unwrap();
    let contact = physics.contact_units().expect("the fingers touch the cup");
    let gap = physics.outcome().contact.closed_opening_m;
    assert!((gap - 0.06).abs() < 3e-3, "{:?}", physics.outcome());
    for transport in Transport::ALL {
        let mut bench = Bench::new(transport, Box::new(physics.clone()), 4);
        bench.bring_up().expect("bring-up");
        let now = bench.now();
        bench.driver.close_to_width(GRASP_WIDTH, now).unwrap();
        bench.run_until(2_000_000, |s| s != State::Closing).expect("closing must end");
        let status = bench.driver.status();
        assert_eq!(status.state, State::ObjectDetected, "{status:?}");
        for f in status.fingers() {
            assert!((f.position.units() - contact).abs() < CONTACT_TOLERANCE_UNITS, "{f:?}");
            assert!(f.current_a >= bench.driver.config().contact_current_a, "{f:?}");
        }
        for a in bench.sim.arm().actuators().filter(|a| a.address.finger_index().is_some()) {
            assert!(a.blocked && a.current > 0.5, "{a:?}");
        }
    }
}
