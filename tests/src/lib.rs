//! End-to-end and hardware-in-the-loop tests live in `tests/tests/`; this library holds the
//! helpers they share:
//!
//! - [`SimProcess`]: the simulated JACO arm (`hil-jaco-sim`, i.e. `jaco-sim serve`), or the
//!   onboard runner (`hil-onboard`, i.e. `transgrasp-onboard`), as a child process serving on a
//!   pseudo-terminal, its stdout collected line by line.
//! - [`PtyDriver`]: the onboard gripper driver on the pty's other side, on the wall clock.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use transgrasp_onboard::driver::{Driver, DriverConfig, SerialBus, State};
use transgrasp_sim::bus::{PtyPort, WaitInput};

/// How long the simulator may take to print its pty.
const START_TIMEOUT: Duration = Duration::from_secs(10);

/// The simulated arm as a child process. Killed (this process's own child, by its handle)
/// when dropped.
#[derive(Debug)]
pub struct SimProcess {
    child: Child,
    /// The pty the arm serves on.
    pub path: String,
    lines: Arc<Mutex<Vec<String>>>,
}

impl SimProcess {
    /// Starts `exe serve <args>` and waits for its `serving on <path>` line.
    pub fn start(exe: &Path, args: &[&str]) -> Result<SimProcess, String> {
        let mut all = vec!["serve"];
        all.extend_from_slice(args);
        Self::start_ready(exe, &all, "serving on ")
    }

    /// Starts `exe <args>` and waits for the stdout line that starts with `ready`; what follows
    /// it is [`SimProcess::path`] (the onboard runner prints `link: <pty>`).
    pub fn start_ready(exe: &Path, args: &[&str], ready: &str) -> Result<SimProcess, String> {
        let mut child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot start {}: {e}", exe.display()))?;
        let stdout = child.stdout.take().ok_or("no stdout")?;
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Ok(mut l) = sink.lock() {
                    l.push(line);
                }
            }
        });
        let start = Instant::now();
        let mut sim = SimProcess { child, path: String::new(), lines };
        while start.elapsed() < START_TIMEOUT {
            if let Some(path) = sim.lines().iter().find_map(|l| l.strip_prefix(ready)) {
                sim.path = path.trim().to_string();
                return Ok(sim);
            }
            if let Ok(Some(status)) = sim.child.try_wait() {
                let mut err = String::new();
                if let Some(mut e) = sim.child.stderr.take() {
                    let _ = std::io::Read::read_to_string(&mut e, &mut err);
                }
                return Err(format!("{} exited ({status}): {err}", exe.display()));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Err(format!("{} did not print `{ready}<path>`", exe.display()))
    }

    /// Starts the onboard runner (`exe`: `hil-onboard`) on a new host-link pty, with its
    /// actuator bus on `bus` (the simulator's pty) and the quantized mug decoder `model`,
    /// serving for `lifetime_s` seconds; [`SimProcess::path`] is the host-link pty.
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

    /// The log lines so far.
    pub fn lines(&self) -> Vec<String> {
        self.lines.lock().map(|l| l.clone()).unwrap_or_default()
    }

    /// Waits up to `timeout` for a log line containing `needle`.
    pub fn wait_for_line(&self, needle: &str, timeout: Duration) -> Option<String> {
        let start = Instant::now();
        loop {
            if let Some(l) = self.lines().into_iter().find(|l| l.contains(needle)) {
                return Some(l);
            }
            if start.elapsed() > timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for SimProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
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
