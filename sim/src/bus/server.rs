//! Serving the simulated arm in real time on a real port: what the `jaco-sim` binary runs.
//!
//! A [`Server`] owns a [`JacoSim`] on a pty (or a serial device, or a SocketCAN interface), a
//! [`SimClock`] it sets from the wall clock, and the faults to inject. [`Server::run`] loops:
//! clock, [`JacoSim::poll`] (physics at 1 kHz, every message answered), fault onset, event log,
//! then an idle wait on the port (woken by input, at most until the next physics step).
//!
//! Faults start at their onset ([`Onset`]): at once, a time after the start, or when the
//! fingers are first commanded to close (so bring-up runs on a clean bus). Link faults apply to
//! both directions of a serial port; on SocketCAN only actuator faults are injected.
//!
//! The log (one line per event, `t=<ms>` first) reports fault onsets, fingers stopping on the
//! object or moving again, latched and cleared actuator errors, servo changes, periodic status
//! lines if asked, and a summary at the end.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use transgrasp_protocol::jaco::{Address, ErrorCode};

use super::faulty::{FaultHandle, FaultySerial};
use super::port::{CanArmPort, SerialArmPort};
use super::pty::PtyPort;
use super::socket_can::{SocketCanOpenError, SocketCanPort};
use super::{
    Actuator, ArmConfig, Direction, FingerContact, InjectedError, JacoSim, LinkFaults, SimArm,
    SimClock, SimStats,
};

/// When the injected faults start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Onset {
    /// At once.
    Start,
    /// This long after the server starts (ms).
    AfterMs(u64),
    /// When a finger is first commanded to close (target beyond its position).
    OnClose,
}

impl std::str::FromStr for Onset {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "start" => Ok(Onset::Start),
            "close" => Ok(Onset::OnClose),
            ms => ms.strip_suffix("ms").unwrap_or(ms).parse().map(Onset::AfterMs).map_err(|_| {
                format!("fault onset `{s}`: expected `start`, `close` or a time in ms (`500ms`)")
            }),
        }
    }
}

/// A target this far beyond a finger's position (units) is a closing command.
const CLOSING_UNITS: f32 = 100.0;
/// Longest idle wait of the serving loop.
const MAX_WAIT: Duration = Duration::from_millis(1);

/// What to inject, and when.
#[derive(Debug, Clone, Default)]
pub struct FaultPlan {
    /// Frame faults on the link (both directions).
    pub link: Option<LinkFaults>,
    /// An actuator error to latch.
    pub error: Option<(Address, InjectedError)>,
    /// A finger to stick.
    pub stuck: Option<Address>,
    /// When (default: at once).
    pub onset: Option<Onset>,
}

impl FaultPlan {
    /// `true` when nothing is injected.
    pub fn is_empty(&self) -> bool {
        self.link.is_none() && self.error.is_none() && self.stuck.is_none()
    }
}

/// Where the server serves.
#[derive(Debug)]
pub enum Endpoint {
    /// A new pseudo-terminal; its slave path is printed.
    Pty,
    /// A serial device by path.
    Serial {
        /// Its path.
        path: String,
        /// Its bit rate.
        baud: u32,
    },
    /// A SocketCAN interface.
    Can {
        /// Its name.
        interface: String,
    },
}

/// Why a server did not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The serial port or pty failed.
    #[error("{0}")]
    Port(#[from] std::io::Error),
    /// The CAN interface failed.
    #[error("{0}")]
    Can(#[from] SocketCanOpenError),
    /// The plan does not fit the endpoint.
    #[error("{0}")]
    Plan(String),
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Summary {
    /// Wall time served.
    pub served: Duration,
    /// The arm's traffic.
    pub stats: SimStats,
    /// Link injections (to the arm, to the controller), when link faults were possible.
    pub injected: Option<[super::InjectionStats; 2]>,
    /// The actuators at the end.
    pub actuators: Vec<Actuator>,
}

/// The simulated arm served on a real port.
pub struct Server {
    sim: JacoSim,
    clock: SimClock,
    faults: Option<FaultHandle>,
    plan: FaultPlan,
    onset_done: bool,
    start: Instant,
    path: String,
    log: Box<dyn Write + Send>,
    report_every: Option<Duration>,
    next_report_us: u64,
    seen: Vec<Actuator>,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server").field("path", &self.path).field("sim", &self.sim).finish()
    }
}

impl Server {
    /// A server on `endpoint` with `contact` between the fingers; events go to `log`.
    pub fn new(
        endpoint: Endpoint,
        config: ArmConfig,
        contact: Box<dyn FingerContact>,
        plan: FaultPlan,
        seed: u64,
        log: Box<dyn Write + Send>,
    ) -> Result<Server, ServeError> {
        if let Some(l) = plan.link.filter(|l| !l.is_valid()) {
            return Err(ServeError::Plan(format!(
                "fault probabilities must be in 0..=1 (got {l:?})"
            )));
        }
        let clock = SimClock::new();
        let arm = SimArm::new(config, contact);
        let (port, faults, path): (Box<dyn super::ArmPort>, _, _) = match endpoint {
            Endpoint::Pty | Endpoint::Serial { .. } => {
                let port = match endpoint {
                    Endpoint::Serial { path, baud } => PtyPort::open(&path, baud)?,
                    _ => PtyPort::pair()?,
                };
                let path = port.path().unwrap_or("?").to_string();
                let (faulty, handle) =
                    FaultySerial::arm_side(port, clock.clone(), LinkFaults::clean(0), seed);
                (Box::new(SerialArmPort::new(faulty)), Some(handle), path)
            }
            Endpoint::Can { interface } => {
                if plan.link.is_some() {
                    return Err(ServeError::Plan(
                        "frame faults (drop, corrupt, delay, duplicate) are injected on serial \
                         ports only: on SocketCAN inject actuator errors or a stuck finger, or \
                         serve on a pty"
                            .to_string(),
                    ));
                }
                let port = SocketCanPort::open(&interface)?;
                (Box::new(CanArmPort::new(port)), None, interface)
            }
        };
        let sim = JacoSim::new(arm, port, clock.clone());
        let seen = sim.arm().actuators().copied().collect();
        Ok(Server {
            sim,
            clock,
            faults,
            plan,
            onset_done: false,
            start: Instant::now(),
            path,
            log,
            report_every: None,
            next_report_us: 0,
            seen,
        })
    }

    /// Status lines every `every` (none by default).
    pub fn report_every(&mut self, every: Option<Duration>) {
        self.report_every = every;
    }

    /// The port's path (the pty's slave side) or the CAN interface.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The simulated arm.
    pub fn sim(&self) -> &JacoSim {
        &self.sim
    }

    /// The simulated arm, to change it while serving (e.g. [`SimArm::set_contact`] through
    /// [`JacoSim::arm_mut`] when the object to grasp is known).
    pub fn sim_mut(&mut self) -> &mut JacoSim {
        &mut self.sim
    }

    fn log(&mut self, line: std::fmt::Arguments<'_>) {
        let t = self.clock.now_us() as f64 * 1e-3;
        // A closed log (a parent that went away) must not stop the arm.
        let _ = writeln!(self.log, "t={t:.3}ms {line}");
        let _ = self.log.flush();
    }

    fn onset_due(&self) -> bool {
        match self.plan.onset.unwrap_or(Onset::Start) {
            Onset::Start => true,
            Onset::AfterMs(ms) => self.clock.now_us() >= ms.saturating_mul(1000),
            Onset::OnClose => self.sim.arm().actuators().any(|a| {
                a.address.finger_index().is_some()
                    && a.servo
                    && a.target > a.position + CLOSING_UNITS
            }),
        }
    }

    fn apply_onset(&mut self) {
        self.onset_done = true;
        if self.plan.is_empty() {
            return;
        }
        if let (Some(link), Some(h)) = (self.plan.link, &self.faults) {
            for d in [Direction::ToArm, Direction::ToController] {
                h.set_faults(d, link);
            }
            self.log(format_args!(
                "fault onset: link drop {} corrupt {} duplicate {} delay {} x {} us",
                link.drop, link.corrupt, link.duplicate, link.delay, link.delay_us
            ));
        }
        if let Some((address, error)) = self.plan.error
            && self.sim.arm_mut().inject_error(address, error)
        {
            self.log(format_args!(
                "fault onset: actuator {address} error {} ({})",
                u32::from(error.code),
                if error.persistent { "persistent" } else { "clears" }
            ));
        }
        if let Some(address) = self.plan.stuck
            && self.sim.arm_mut().set_stuck(address, true)
        {
            self.log(format_args!("fault onset: finger {address} stuck"));
        }
    }

    fn report_changes(&mut self) {
        let now: Vec<Actuator> = self.sim.arm().actuators().copied().collect();
        let seen = std::mem::take(&mut self.seen);
        for (a, b) in seen.iter().zip(&now) {
            let finger = b.address.finger_index().is_some();
            if finger && a.blocked != b.blocked {
                if b.blocked {
                    self.log(format_args!(
                        "finger {} stopped on the object at {:.0} units ({:.2} A)",
                        b.address, b.position, b.current
                    ));
                } else {
                    self.log(format_args!("finger {} free at {:.0} units", b.address, b.position));
                }
            }
            if a.servo != b.servo {
                self.log(format_args!(
                    "actuator {} servo {}",
                    b.address,
                    if b.servo { "on" } else { "off" }
                ));
            }
            if a.fault != b.fault {
                match b.fault {
                    Some(code) => self.log(format_args!(
                        "actuator {} error {} latched",
                        b.address,
                        u32::from(code)
                    )),
                    None => self.log(format_args!("actuator {} fault cleared", b.address)),
                }
            }
        }
        self.seen = now;
    }

    fn status_line(&mut self) {
        let fingers: Vec<String> = self
            .sim
            .arm()
            .actuators()
            .filter(|a| a.address.finger_index().is_some())
            .map(|a| {
                format!(
                    "{} pos={:.0} target={:.0} current={:.2}A servo={} blocked={} fault={}",
                    a.address,
                    a.position,
                    a.target,
                    a.current,
                    a.servo,
                    a.blocked,
                    a.fault.map_or(0, u32::from)
                )
            })
            .collect();
        self.log(format_args!("status {}", fingers.join(" | ")));
    }

    /// One pass of the serving loop (without the idle wait).
    pub fn step(&mut self) {
        let now = self.start.elapsed().as_micros() as u64;
        self.clock.set(now);
        self.sim.poll();
        if !self.onset_done && self.onset_due() {
            self.apply_onset();
        }
        self.report_changes();
        if let Some(every) = self.report_every
            && now >= self.next_report_us
        {
            self.next_report_us = now + every.as_micros() as u64;
            self.status_line();
        }
    }

    /// Serves until `stop` is set or `duration` passes.
    pub fn run(&mut self, stop: &AtomicBool, duration: Option<Duration>) -> Summary {
        while !stop.load(Ordering::Relaxed) && duration.is_none_or(|d| self.start.elapsed() < d) {
            self.step();
            self.idle();
        }
        self.summary()
    }

    /// The idle wait of the serving loop after a [`Server::step`]: until input arrives or the
    /// next physics step is due (at most 1 ms). A caller with its own loop (to change the arm
    /// between steps) alternates `step` and `idle`.
    pub fn idle(&mut self) {
        let step_us = self.sim.arm().config().step_us.max(1);
        let now = self.clock.now_us();
        let to_step = Duration::from_micros(step_us - now % step_us);
        self.sim.wait_input(to_step.min(MAX_WAIT));
    }

    /// What the run did so far.
    pub fn summary(&self) -> Summary {
        Summary {
            served: self.start.elapsed(),
            stats: self.sim.stats(),
            injected: self
                .faults
                .as_ref()
                .map(|h| [h.stats(Direction::ToArm), h.stats(Direction::ToController)]),
            actuators: self.sim.arm().actuators().copied().collect(),
        }
    }

    /// Logs the summary.
    pub fn log_summary(&mut self) {
        let s = self.summary();
        self.log(format_args!(
            "summary: served {:.3} s, received {} messages, {} malformed, sent {}, refused {}",
            s.served.as_secs_f64(),
            s.stats.received,
            s.stats.malformed,
            s.stats.sent,
            s.stats.refused
        ));
        if let Some([to_arm, to_ctrl]) = s.injected {
            self.log(format_args!("summary: injected towards the arm {to_arm:?}"));
            self.log(format_args!("summary: injected towards the controller {to_ctrl:?}"));
        }
        self.status_line();
    }
}

/// Parses an actuator address: `0x16`, `22`, or `finger0`..`finger2`, `joint0`..`joint5`.
pub fn parse_address(s: &str) -> Result<Address, String> {
    let bad = || {
        format!(
            "actuator `{s}`: expected 0x10-0x18 (joints 0x10-0x15, fingers 0x16-0x18), fingerN or jointN"
        )
    };
    if let Some(i) = s.strip_prefix("finger") {
        return i.parse().ok().and_then(Address::finger).ok_or_else(bad);
    }
    if let Some(i) = s.strip_prefix("joint") {
        return i.parse().ok().and_then(Address::joint).ok_or_else(bad);
    }
    let raw = match s.strip_prefix("0x") {
        Some(hex) => u8::from_str_radix(hex, 16).ok(),
        None => s.parse().ok(),
    };
    let address = raw.and_then(Address::new).ok_or_else(bad)?;
    if address.finger_index().is_some() || address.joint_index().is_some() {
        Ok(address)
    } else {
        Err(bad())
    }
}

/// Parses an actuator error code (1-9 of PROTOCOLS.md).
pub fn parse_error_code(s: &str) -> Result<ErrorCode, String> {
    let code: u32 = s.parse().map_err(|_| format!("error code `{s}` is not a number"))?;
    if !(1..=9).contains(&code) {
        return Err(format!(
            "error code {code}: expected 1-9 (1-2 temperature, 3 velocity, 4 position limit, 5 \
             absolute position, 6 relative position, 7 command, 8 current, 9 torque)"
        ));
    }
    Ok(ErrorCode::from(code))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_and_codes_parse() {
        assert_eq!(parse_address("0x16").unwrap(), Address::finger(0).unwrap());
        assert_eq!(parse_address("finger1").unwrap(), Address::finger(1).unwrap());
        assert_eq!(parse_address("16").unwrap(), Address::joint(0).unwrap());
        assert!(parse_address("0x05").unwrap_err().contains("0x10-0x18"));
        assert!(parse_address("finger7").is_err());
        assert_eq!(parse_error_code("8").unwrap(), ErrorCode::Current);
        assert!(parse_error_code("0").unwrap_err().contains("1-9"));
        assert_eq!("close".parse::<Onset>().unwrap(), Onset::OnClose);
        assert_eq!("250ms".parse::<Onset>().unwrap(), Onset::AfterMs(250));
        assert!("soon".parse::<Onset>().is_err());
    }
}
