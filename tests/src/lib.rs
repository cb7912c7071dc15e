//! End-to-end and hardware-in-the-loop tests live in `tests/tests/`; this library holds the
//! helpers they share:
//!
//! - [`SimProcess`]: the simulated JACO arm (`hil-jaco-sim`, i.e. `jaco-sim serve`), or the
//!   onboard runner (`hil-onboard`, i.e. `transgrasp-onboard`), as a child process serving on a
//!   pseudo-terminal, its stdout collected line by line.
//! - [`PtyDriver`]: the onboard gripper driver on the pty's other side, on the wall clock.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use transgrasp::link::child::PtyChild;

use transgrasp_onboard::driver::{Driver, DriverConfig, SerialBus, State};
use transgrasp_sim::bus::{PtyPort, WaitInput};

/// How long the simulator may take to print its pty.
const START_TIMEOUT: Duration = Duration::from_secs(10);

/// The simulated arm (or the onboard runner) as a child process serving on a pty: a
/// [`PtyChild`] (its `path`, `lines()`, `wait_for_line`), killed when dropped.
#[derive(Debug)]
pub struct SimProcess(PtyChild);

impl std::ops::Deref for SimProcess {
    type Target = PtyChild;

    fn deref(&self) -> &PtyChild {
        &self.0
    }
}

impl SimProcess {
    /// Starts `exe serve <args>` and waits for its `serving on <path>` line.
    pub fn start(exe: &Path, args: &[&str]) -> Result<SimProcess, String> {
        let mut all = vec!["serve"];
        all.extend_from_slice(args);
        Self::start_ready(exe, &all, "serving on ")
    }

    /// Starts `exe <args>` and waits for the stdout line that starts with `ready`; what follows
    /// it is the path (the onboard runner prints `link: <pty>`).
    pub fn start_ready(exe: &Path, args: &[&str], ready: &str) -> Result<SimProcess, String> {
        PtyChild::start(Command::new(exe).args(args), ready, START_TIMEOUT).map(SimProcess)
    }

    /// Starts the onboard runner (`exe`: `hil-onboard`) on a new host-link pty, with its
    /// actuator bus on `bus` (the simulator's pty) and the quantized mug decoder `model`,
    /// serving for `lifetime_s` seconds; the path is the host-link pty.
    pub fn start_runner(
        exe: &Path,
        bus: &str,
        model: &Path,
        lifetime_s: &str,
    ) -> Result<SimProcess, String> {
        let model = model.to_str().ok_or("the model path is not UTF-8")?;
        let args = [
            "--link",
            "pty",
            "--bus-serial",
            bus,
            "--model",
            model,
            "--category",
            "mug",
            "--duration-s",
            lifetime_s,
        ];
        Self::start_ready(exe, &args, "link: ")
    }
}

/// The workspace root (assets, models and labels are found from it).
pub fn workspace_root() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The driver configuration of the pty tests: the KG-2's with a 20 ms reply time-out instead of
/// 10 ms. The simulated arm is another process on a shared machine, not an actuator on a wire:
/// with six tests and their simulators on two cores busy with other jobs, replies came more than
/// 40 ms late (four attempts of 10 ms: spurious `ActuatorTimeout` faults, 2026-12-17). Four
/// attempts of 20 ms (80 ms) still declare a dead link lost before the 100 ms stuck-finger
/// time-out would call it a stuck finger (25 ms did not), and well inside the 250 ms asked.
pub const PTY_DRIVER: DriverConfig = DriverConfig { reply_timeout_us: 20_000, ..DriverConfig::KG2 };

/// The onboard driver on a serial port (a pty's client side), on the wall clock (µs since it
/// was created).
#[derive(Debug)]
pub struct PtyDriver {
    /// The driver.
    pub driver: Driver<SerialBus<PtyPort>>,
    start: Instant,
    /// `false` stops the host heartbeats.
    pub heartbeat: bool,
}

impl PtyDriver {
    /// Opens `path` and puts a KG-2 driver on it ([`PTY_DRIVER`]).
    pub fn open(path: &str) -> Result<PtyDriver, String> {
        let port = PtyPort::open(path, 1_000_000).map_err(|e| e.to_string())?;
        let driver = Driver::new(SerialBus::new(port), PTY_DRIVER).map_err(|e| e.to_string())?;
        Ok(PtyDriver { driver, start: Instant::now(), heartbeat: true })
    }

    /// Now (µs).
    pub fn now(&self) -> u64 {
        self.start.elapsed().as_micros() as u64
    }

    /// One pass: heartbeat, poll, then wait for input (at most 250 µs).
    pub fn tick(&mut self) -> State {
        let now = self.now();
        if self.heartbeat {
            self.driver.host_heartbeat(now);
        }
        let state = self.driver.poll(now);
        self.driver.bus_mut().inner_mut().wait_input(Duration::from_micros(250));
        state
    }

    /// Ticks until `done(state)` or `max` passes; the time it took.
    pub fn run_until(
        &mut self,
        max: Duration,
        mut done: impl FnMut(State) -> bool,
    ) -> Option<Duration> {
        let start = Instant::now();
        while start.elapsed() < max {
            if done(self.tick()) {
                return Some(start.elapsed());
            }
        }
        None
    }

    /// Ticks for `d`.
    pub fn run_for(&mut self, d: Duration) {
        let start = Instant::now();
        while start.elapsed() < d {
            self.tick();
        }
    }

    /// Brings the bus up; `Ready` within 2 s or an error with the driver's status.
    pub fn bring_up(&mut self) -> Result<Duration, String> {
        let now = self.now();
        self.driver.bring_up(now);
        self.run_until(Duration::from_secs(2), |s| s == State::Ready)
            .ok_or_else(|| format!("bring-up failed: {:?}", self.driver.status()))
    }
}

/// `true` in the states a motion or a fault may end in.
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
