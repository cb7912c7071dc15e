//! The test bench shared by `tests/driver_vs_sim.rs` and `examples/fault_matrix.rs`: the onboard
//! driver against the simulated JACO bus on one simulated clock.

#![allow(dead_code)]

use transgrasp_onboard::driver::{
    ActuatorBus, BusError, CanBus, Driver, DriverConfig, SerialBus, State,
};
use transgrasp_protocol::jaco::ActuatorRepr;
use transgrasp_sim::bus::{
    ArmConfig, CanEndpoint, CanLinkHandle, Direction, FingerContact, InjectionStats, JacoSim,
    LinkFaults, SerialEndpoint, SerialLinkHandle, SimClock,
};

/// One simulation tick (µs): the loop that polls the driver and the arm runs at 4 kHz.
pub const TICK_US: u64 = 250;

/// Which transport carries the actuator bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// The in-process CAN bus (embedded-can).
    Can,
    /// The in-process serial line (embedded-io).
    Serial,
}

impl Transport {
    /// Both.
    pub const ALL: [Transport; 2] = [Transport::Can, Transport::Serial];

    /// A short name.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Can => "CAN",
            Transport::Serial => "serial",
        }
    }
}

/// Either bus, so one bench drives both.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one per test, on the stack: boxing buys nothing
pub enum AnyBus {
    /// CAN.
    Can(CanBus<CanEndpoint>),
    /// Serial.
    Serial(SerialBus<SerialEndpoint>),
}

impl ActuatorBus for AnyBus {
    fn send(&mut self, message: &ActuatorRepr, now_us: u64) -> Result<(), BusError> {
        match self {
            AnyBus::Can(b) => b.send(message, now_us),
            AnyBus::Serial(b) => b.send(message, now_us),
        }
    }

    fn receive(&mut self, now_us: u64) -> Result<Option<ActuatorRepr>, BusError> {
        match self {
            AnyBus::Can(b) => b.receive(now_us),
            AnyBus::Serial(b) => b.receive(now_us),
        }
    }
}

/// Either link handle.
#[derive(Debug, Clone)]
pub enum AnyLink {
    /// CAN.
    Can(CanLinkHandle),
    /// Serial.
    Serial(SerialLinkHandle),
}

impl AnyLink {
    /// Sets the faults of both directions.
    pub fn set_faults(&self, faults: LinkFaults) {
        for d in [Direction::ToArm, Direction::ToController] {
            match self {
                AnyLink::Can(l) => l.set_faults(d, faults),
                AnyLink::Serial(l) => l.set_faults(d, faults),
            }
        }
    }

    /// Statistics of one direction.
    pub fn stats(&self, d: Direction) -> InjectionStats {
        match self {
            AnyLink::Can(l) => l.stats(d),
            AnyLink::Serial(l) => l.stats(d),
        }
    }
}

/// The driver, the simulated arm and their shared clock.
#[derive(Debug)]
pub struct Bench {
    /// The clock.
    pub clock: SimClock,
    /// The simulated arm.
    pub sim: JacoSim,
    /// The driver under test.
    pub driver: Driver<AnyBus>,
    /// The link's handle.
    pub link: AnyLink,
    /// `false` stops the host heartbeats.
    pub heartbeat: bool,
}

impl Bench {
    /// A bench on `transport` with a clean link (300 µs latency) and `contact` between the fingers.
    pub fn new(transport: Transport, contact: Box<dyn FingerContact>, seed: u64) -> Bench {
        Self::with_config(transport, contact, seed, DriverConfig::KG2)
    }

    /// As [`Bench::new`] with a driver configuration.
    pub fn with_config(
        transport: Transport,
        contact: Box<dyn FingerContact>,
        seed: u64,
        config: DriverConfig,
    ) -> Bench {
        let clock = SimClock::new();
        let faults = LinkFaults::default();
        let (sim, bus, link) = match transport {
            Transport::Can => {
                let s = JacoSim::over_can(ArmConfig::KG2, contact, clock.clone(), faults, seed);
                (s.sim, AnyBus::Can(CanBus::new(s.controller)), AnyLink::Can(s.link))
            }
            Transport::Serial => {
                let s = JacoSim::over_serial(ArmConfig::KG2, contact, clock.clone(), faults, seed);
                (s.sim, AnyBus::Serial(SerialBus::new(s.controller)), AnyLink::Serial(s.link))
            }
        };
        let driver = match Driver::new(bus, config) {
            Ok(d) => d,
            Err(e) => panic!("bench driver configuration: {e}"),
        };
        Bench { clock, sim, driver, link, heartbeat: true }
    }

    /// Now (µs).
    pub fn now(&self) -> u64 {
        self.clock.now_us()
    }

    /// One tick: heartbeat, driver poll, arm poll.
    pub fn tick(&mut self) -> State {
        let now = self.clock.advance(TICK_US);
        if self.heartbeat {
            self.driver.host_heartbeat(now);
        }
        let state = self.driver.poll(now);
        self.sim.poll();
        state
    }

    /// Ticks until `done(state)` or `max_us` pass; the time it took (µs), or `None`.
    pub fn run_until(&mut self, max_us: u64, mut done: impl FnMut(State) -> bool) -> Option<u64> {
        let start = self.now();
        while self.now() - start < max_us {
            if done(self.tick()) {
                return Some(self.now() - start);
            }
        }
        None
    }

    /// Ticks for `us` microseconds.
    pub fn run_for(&mut self, us: u64) {
        let start = self.now();
        while self.now() - start < us {
            self.tick();
        }
    }

    /// Brings the bus up; the time it took, or `None` within 1 s.
    pub fn bring_up(&mut self) -> Option<u64> {
        let now = self.now();
        self.driver.bring_up(now);
        self.run_until(1_000_000, |s| s == State::Ready)
    }
}

/// `true` in the states a fault may end in: the motion is over or stopped.
pub fn is_settled(state: State) -> bool {
    matches!(
        state,
        State::ObjectDetected
            | State::AtTarget
            | State::Ready
            | State::Stopped
            | State::EStopped
            | State::Fault
    )
}

use transgrasp_onboard::driver::{Counters, Fault};
use transgrasp_protocol::jaco::{Address, ErrorCode};
use transgrasp_sim::bus::{InjectedError, ObjectBetweenFingers};

/// The object between the fingers in the fault scenarios (m).
pub const OBJECT_WIDTH: f32 = 0.06;
/// The width the fingers are commanded to close to (narrower than the object).
pub const GRASP_WIDTH: f32 = 0.03;
/// Where the fingers wait before the grasp (m): 5 mm from the object on each side.
pub const PRE_GRASP_WIDTH: f32 = 0.07;
/// How long a scenario may take before it counts as a hang (µs).
pub const SCENARIO_LIMIT_US: u64 = 2_000_000;
/// How long a settled state is watched for stability (µs).
pub const HOLD_WATCH_US: u64 = 200_000;
/// How long after settling the commands in flight have landed (µs): four control periods.
pub const SETTLE_MARGIN_US: u64 = 20_000;
/// When the emergency stop comes, after the close command (µs).
pub const ESTOP_AFTER_US: u64 = 50_000;

/// One injected fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultCase {
    /// No fault.
    None,
    /// Each frame lost with this probability, both directions.
    Drop(f64),
    /// Each frame damaged with this probability, both directions.
    Corrupt(f64),
    /// Each frame held back by `us` with probability `p`, both directions.
    Delay {
        /// Probability.
        p: f64,
        /// Delay (µs).
        us: u64,
    },
    /// Each frame doubled with this probability, both directions.
    Duplicate(f64),
    /// Finger 0x16 reports `Current` (error 8); `persistent` re-latches after every clear.
    ActuatorError {
        /// Re-latches after clearing.
        persistent: bool,
    },
    /// Finger 0x16 sticks.
    StuckFinger,
    /// The host stops its heartbeats (closing from fully open, a long motion).
    HeartbeatLoss,
    /// The host calls an emergency stop mid-close.
    EmergencyStop,
}

impl FaultCase {
    /// Every case of the fault matrix.
    pub const MATRIX: [FaultCase; 14] = [
        FaultCase::None,
        FaultCase::Drop(0.02),
        FaultCase::Drop(1.0),
        FaultCase::Corrupt(0.02),
        FaultCase::Corrupt(1.0),
        FaultCase::Delay { p: 0.05, us: 15_000 },
        FaultCase::Delay { p: 1.0, us: 300_000 },
        FaultCase::Duplicate(0.3),
        FaultCase::Duplicate(1.0),
        FaultCase::ActuatorError { persistent: false },
        FaultCase::ActuatorError { persistent: true },
        FaultCase::StuckFinger,
        FaultCase::HeartbeatLoss,
        FaultCase::EmergencyStop,
    ];

    /// A description for the matrix.
    pub fn describe(self) -> String {
        match self {
            FaultCase::None => "none".into(),
            FaultCase::Drop(p) => format!("drop {:.0}% of frames", p * 100.0),
            FaultCase::Corrupt(p) => format!("corrupt {:.0}% of frames", p * 100.0),
            FaultCase::Delay { p, us } => {
                format!("delay {:.0}% of frames by {} ms", p * 100.0, us / 1000)
            }
            FaultCase::Duplicate(p) => format!("duplicate {:.0}% of frames", p * 100.0),
            FaultCase::ActuatorError { persistent: false } => {
                "finger error 8 (current), clears".into()
            }
            FaultCase::ActuatorError { persistent: true } => {
                "finger error 8 (current), persists".into()
            }
            FaultCase::StuckFinger => "stuck finger".into(),
            FaultCase::HeartbeatLoss => "host heartbeat lost".into(),
            FaultCase::EmergencyStop => "emergency stop".into(),
        }
    }

    fn link_faults(self) -> Option<LinkFaults> {
        let clean = LinkFaults::default();
        Some(match self {
            FaultCase::Drop(p) => LinkFaults { drop: p, ..clean },
            FaultCase::Corrupt(p) => LinkFaults { corrupt: p, ..clean },
            FaultCase::Delay { p, us } => LinkFaults { delay: p, delay_us: us, ..clean },
            FaultCase::Duplicate(p) => LinkFaults { duplicate: p, ..clean },
            _ => return None,
        })
    }
}

/// What a scenario ended in.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The state it settled in (or was in when the limit passed).
    pub state: State,
    /// From fault onset to the settled state (µs); `None`: not settled within the limit.
    pub time_to_safe_us: Option<u64>,
    /// `true` when the state and the fingers stayed put for [`HOLD_WATCH_US`] after settling.
    pub stable: bool,
    /// The first fault the driver reported.
    pub fault: Option<Fault>,
    /// Whether the driver reports an object.
    pub object_detected: bool,
    /// The simulated fingers' positions at the end (units).
    pub sim_positions: Vec<f32>,
    /// The positions the driver reports (units).
    pub driver_positions: Vec<f32>,
    /// The driver's counters.
    pub counters: Counters,
    /// The link's injections (to the arm, to the controller).
    pub injected: [InjectionStats; 2],
    /// Whether every finger's servo is on at the end.
    pub servos_on: bool,
}

fn sim_fingers(bench: &Bench) -> Vec<f32> {
    (0..2)
        .filter_map(Address::finger)
        .filter_map(|a| bench.sim.arm().actuator(a).map(|x| x.position))
        .collect()
}

/// Runs one fault scenario: bring-up, fingers to [`PRE_GRASP_WIDTH`] (fully open for
/// [`FaultCase::HeartbeatLoss`]), then at onset the fault and `close_to_width(GRASP_WIDTH)` on an
/// object [`OBJECT_WIDTH`] wide; ticks until the driver settles, then watches it.
pub fn run_scenario(transport: Transport, case: FaultCase, seed: u64) -> Outcome {
    let mut bench = Bench::new(transport, Box::new(ObjectBetweenFingers::new(OBJECT_WIDTH)), seed);
    if bench.bring_up().is_none() {
        panic!("bring-up failed on a clean bus");
    }
    let pre = if case == FaultCase::HeartbeatLoss { 0.122 } else { PRE_GRASP_WIDTH };
    let now = bench.now();
    if let Err(e) = bench.driver.close_to_width(pre, now) {
        panic!("pre-grasp: {e}");
    }
    if bench.run_until(SCENARIO_LIMIT_US, |s| s == State::AtTarget || s == State::Ready).is_none() {
        panic!("pre-grasp did not finish");
    }
    let finger = Address::finger(0).unwrap_or(Address::CONTROLLER);
    let mut onset = bench.now();
    if let Some(f) = case.link_faults() {
        bench.link.set_faults(f);
    }
    match case {
        FaultCase::ActuatorError { persistent } => {
            bench
                .sim
                .arm_mut()
                .inject_error(finger, InjectedError { code: ErrorCode::Current, persistent });
        }
        FaultCase::StuckFinger => {
            bench.sim.arm_mut().set_stuck(finger, true);
        }
        FaultCase::HeartbeatLoss => bench.heartbeat = false,
        _ => {}
    }
    if let Err(e) = bench.driver.close_to_width(GRASP_WIDTH, onset) {
        panic!("close: {e}");
    }
    if case == FaultCase::EmergencyStop {
        bench.run_for(ESTOP_AFTER_US);
        onset = bench.now();
        bench.driver.emergency_stop(onset);
    }
    let settled = bench.run_until(SCENARIO_LIMIT_US, is_settled);
    let time_to_safe_us = settled.map(|_| bench.now() - onset);
    let state = bench.driver.state();
    // Commands in flight when the driver settled still land: watch from a little later.
    bench.run_for(SETTLE_MARGIN_US);
    let before = sim_fingers(&bench);
    bench.run_for(HOLD_WATCH_US);
    let after = sim_fingers(&bench);
    let still = before.iter().zip(&after).all(|(a, b)| (a - b).abs() < 1.0);
    let status = bench.driver.status();
    let servos_on = (0..2)
        .filter_map(Address::finger)
        .all(|a| bench.sim.arm().actuator(a).is_some_and(|x| x.servo));
    Outcome {
        state: status.state,
        time_to_safe_us,
        stable: settled.is_some() && status.state == state && still,
        fault: status.faults.first().copied(),
        object_detected: status.object_detected,
        sim_positions: after,
        driver_positions: status.fingers().iter().map(|f| f.position.units()).collect(),
        counters: status.counters,
        injected: [bench.link.stats(Direction::ToArm), bench.link.stats(Direction::ToController)],
        servos_on,
    }
}
