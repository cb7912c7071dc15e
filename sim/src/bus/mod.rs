//! The simulated Kinova JACO2 actuator bus.
//!
//! - [`arm`]: the actuators (joints `0x10..=0x15`, fingers `0x16..=0x18`) answering the
//!   messages of PROTOCOLS.md, moving at a finite speed within KINOVA.md's limits, with latched
//!   error codes, fault clearing and a stuck-finger switch.
//! - [`contact`]: the pluggable finger contact model ([`FingerContact`]): where a finger stops;
//!   the actuator turns a stop short of its drive into a rising current.
//! - [`can`] and [`serial`]: in-process transports implementing the `embedded-can` and
//!   `embedded-io` traits, with seeded fault injection ([`faults`]: drop, corrupt, delay,
//!   duplicate), timed by a [`SimClock`] shared with the driver, so tests are deterministic and
//!   take no wall-clock time.
//! - [`JacoSim`]: the arm behind a transport ([`ArmPort`]), advanced by [`JacoSim::poll`].
//!
//! ```
//! use transgrasp_sim::bus::{ArmConfig, JacoSim, LinkFaults, ObjectBetweenFingers, SimClock};
//! let clock = SimClock::new();
//! let mut setup = JacoSim::over_can(
//!     ArmConfig::KG2, Box::new(ObjectBetweenFingers::new(0.06)), clock.clone(),
//!     LinkFaults::default(), 42,
//! );
//! // Give `setup.controller` to the driver (`CanBus::new`); then, every tick:
//! clock.advance(500);
//! setup.sim.poll();
//! ```

pub mod arm;
pub mod can;
pub mod cli;
pub mod contact;
pub mod faults;
pub mod faulty;
pub mod physics;
pub mod port;
pub mod pty;
pub mod serial;
pub mod server;
pub mod socket_can;
pub mod timing;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

pub use arm::{Actuator, ActuatorKind, ArmConfig, InjectedError, SimArm};
pub use can::{CanEndpoint, CanLinkHandle, SimCanError, can_link};
pub use contact::{FingerContact, FreeFingers, ObjectBetweenFingers, width_to_finger_units};
pub use faults::{Direction, InjectionStats, LinkFaults};
pub use faulty::{FaultHandle, FaultySerial};
pub use physics::PhysicsContact;
pub use port::{ArmPort, CanArmPort, SerialArmPort};
pub use pty::{PtyPort, WaitInput};
pub use serial::{SerialEndpoint, SerialLinkHandle, serial_link};
pub use server::{Endpoint, FaultPlan, Onset, Server};
pub use socket_can::SocketCanPort;

use transgrasp_protocol::jaco::ActuatorRepr;

/// A simulated monotonic clock (µs) shared by the simulator, its transports and the driver.
#[derive(Debug, Clone, Default)]
pub struct SimClock(Arc<AtomicU64>);

impl SimClock {
    /// A clock at 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Now (µs).
    pub fn now_us(&self) -> u64 {
        self.0.load(Ordering::SeqCst)
    }

    /// Sets the time (never backwards: an earlier time is ignored).
    pub fn set(&self, now_us: u64) {
        self.0.fetch_max(now_us, Ordering::SeqCst);
    }

    /// Advances the time by `dt_us`; returns the new time.
    pub fn advance(&self, dt_us: u64) -> u64 {
        self.0.fetch_add(dt_us, Ordering::SeqCst) + dt_us
    }
}

/// Counters of the simulated arm's traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimStats {
    /// Valid messages received.
    pub received: u64,
    /// Frames that were not valid messages.
    pub malformed: u64,
    /// Replies and reports sent.
    pub sent: u64,
    /// Replies the transport refused.
    pub refused: u64,
}

/// A simulated arm on an in-process transport: the arm, the controller's end of the link
/// (give it to the driver's bus), and the link's handle (fault injection, statistics).
#[derive(Debug)]
pub struct SimSetup<E, H> {
    /// The arm.
    pub sim: JacoSim,
    /// The controller's endpoint.
    pub controller: E,
    /// The link's handle.
    pub link: H,
}

/// The simulated arm behind a transport.
pub struct JacoSim {
    arm: SimArm,
    port: Box<dyn ArmPort>,
    clock: SimClock,
    stats: SimStats,
    inbox: Vec<Result<ActuatorRepr, ()>>,
    outbox: Vec<ActuatorRepr>,
}

impl std::fmt::Debug for JacoSim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JacoSim").field("arm", &self.arm).field("stats", &self.stats).finish()
    }
}

impl JacoSim {
    /// The arm behind `port`, timed by `clock`.
    pub fn new(arm: SimArm, port: Box<dyn ArmPort>, clock: SimClock) -> Self {
        JacoSim {
            arm,
            port,
            clock,
            stats: SimStats::default(),
            inbox: Vec::new(),
            outbox: Vec::new(),
        }
    }

    /// An arm on an in-process CAN bus: returns it with the controller's endpoint and the link's
    /// handle.
    pub fn over_can(
        config: ArmConfig,
        contact: Box<dyn FingerContact>,
        clock: SimClock,
        faults: LinkFaults,
        seed: u64,
    ) -> SimSetup<CanEndpoint, CanLinkHandle> {
        let (controller, arm_end, link) = can_link(clock.clone(), faults, seed);
        let sim =
            JacoSim::new(SimArm::new(config, contact), Box::new(CanArmPort::new(arm_end)), clock);
        SimSetup { sim, controller, link }
    }

    /// An arm on an in-process serial line.
    pub fn over_serial(
        config: ArmConfig,
        contact: Box<dyn FingerContact>,
        clock: SimClock,
        faults: LinkFaults,
        seed: u64,
    ) -> SimSetup<SerialEndpoint, SerialLinkHandle> {
        let (controller, arm_end, link) = serial_link(clock.clone(), faults, seed);
        let sim = JacoSim::new(
            SimArm::new(config, contact),
            Box::new(SerialArmPort::new(arm_end)),
            clock,
        );
        SimSetup { sim, controller, link }
    }

    /// The arm.
    pub fn arm(&self) -> &SimArm {
        &self.arm
    }

    /// The arm, mutably (fault injection, contact model).
    pub fn arm_mut(&mut self) -> &mut SimArm {
        &mut self.arm
    }

    /// Traffic counters.
    pub fn stats(&self) -> SimStats {
        self.stats
    }

    /// Waits for input on the port, at most `timeout` (a real-time serving loop's idle wait).
    pub fn wait_input(&mut self, timeout: std::time::Duration) {
        self.port.wait_input(timeout);
    }

    /// Advances the arm to the clock's time, answers every message that has arrived, and sends
    /// its own reports.
    pub fn poll(&mut self) {
        let now = self.clock.now_us();
        self.arm.step_to(now);
        self.inbox.clear();
        self.port.receive(now, &mut self.inbox);
        self.outbox.clear();
        self.outbox.extend(self.arm.take_unsolicited());
        for message in &self.inbox {
            match message {
                Ok(m) => {
                    self.stats.received += 1;
                    self.arm.handle(m, &mut self.outbox);
                }
                Err(()) => self.stats.malformed += 1,
            }
        }
        for reply in &self.outbox {
            if self.port.send(reply) {
                self.stats.sent += 1;
            } else {
                self.stats.refused += 1;
            }
        }
    }
}
