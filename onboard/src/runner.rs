//! The std runner of the no_std onboard core (feature `std`): what the `transgrasp-onboard`
//! binary and `transgrasp onboard` run.
//!
//! Runs the host-link service ([`crate::service`]) at a fixed rate, with the host link on a
//! serial port or a pseudo-terminal and the actuator bus on a serial port (the protocol's COBS +
//! CRC-16 framing) or a SocketCAN interface. See `onboard/README.md`, "Runner", for the flags.
//! The service itself never allocates; this wrapper (ports, arguments, log lines) may.
#![allow(clippy::std_instead_of_core)]

use std::fmt;
use std::io::{self, Read, Write};
use std::prelude::rust_2024::*;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use std::{eprintln, format, println};

use crate::driver::{ActuatorBus, CanBus, Driver, DriverConfig, SerialBus};
use crate::quant::Model;
use crate::service::{Service, ServiceConfig};
use serialport::{SerialPort, TTYPort};
use socketcan::{CanSocket, Socket};
use transgrasp_protocol::types::CategoryId;

const USAGE: &str = "\
usage: transgrasp-onboard --link <PORT|pty> (--bus-serial <PORT> | --bus-can <IFACE>) --model <FILE.tgq> [options]

  --link <PORT|pty>       host link: a serial port or pty slave (/dev/ttyUSB0, /dev/pts/3), or `pty`
                          to create a pseudo-terminal pair and print `link: <slave path>` on stdout
  --bus-serial <PORT>     actuator bus on a serial port or pty (JACO serial framing)
  --bus-can <IFACE>       actuator bus on a SocketCAN interface (can0, vcan0)
  --model <FILE.tgq>      the quantized decoder of the category (transgrasp export-onboard)
  --category <NAME|N>     category of the model: mug, bottle, bowl or a number (default mug)
  --fingers <2|3>         KG-2 or KG-3 gripper (default 2)
  --link-baud <N>         host-link baud rate (default 921600; ignored by ptys)
  --bus-baud <N>          serial bus baud rate (default 1000000; ignored by ptys)
  --rate-hz <N>           loop rate (default 1000)
  --status-hz <N>         status stream rate (default 50)
  --grasps-per-poll <N>   grasps refined per loop iteration (default 1)
  --duration-s <S>        stop after S seconds (default: run until SIGINT/SIGTERM)
  --verbose               print every state change on stderr";

/// A command-line or start-up error: printed, exit status 2 (usage) or 1.
#[derive(Debug)]
enum RunError {
    /// `--help`: the usage on stdout, exit status 0.
    Help,
    Usage(String),
    Start(String),
}

impl fmt::Display for RunError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RunError::Help => f.write_str(USAGE),
            RunError::Usage(m) => write!(f, "{m}\n\n{USAGE}"),
            RunError::Start(m) => f.write_str(m),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Bus {
    Serial(String),
    Can(String),
}

#[derive(Debug, Clone)]
struct Args {
    link: String,
    bus: Bus,
    model: String,
    category: CategoryId,
    fingers: u8,
    link_baud: u32,
    bus_baud: u32,
    rate_hz: u32,
    status_hz: u32,
    grasps_per_poll: u16,
    duration: Option<Duration>,
    verbose: bool,
}

fn parse_category(s: &str) -> Result<CategoryId, RunError> {
    match s {
        "mug" => Ok(CategoryId::MUG),
        "bottle" => Ok(CategoryId::BOTTLE),
        "bowl" => Ok(CategoryId::BOWL),
        n => n.parse::<u16>().map(CategoryId).map_err(|_| {
            RunError::Usage(format!("--category {n}: not mug, bottle, bowl or a number 0..=65535"))
        }),
    }
}

fn number<T: std::str::FromStr>(flag: &str, v: &str) -> Result<T, RunError> {
    v.parse().map_err(|_| RunError::Usage(format!("{flag} {v}: not a valid number")))
}

fn parse_args(args: &[String]) -> Result<Args, RunError> {
    let mut link = None;
    let mut bus = None;
    let mut model = None;
    let mut a = Args {
        link: String::new(),
        bus: Bus::Serial(String::new()),
        model: String::new(),
        category: CategoryId::MUG,
        fingers: 2,
        link_baud: 921_600,
        bus_baud: 1_000_000,
        rate_hz: 1000,
        status_hz: 50,
        grasps_per_poll: 1,
        duration: None,
        verbose: false,
    };
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        if flag == "--verbose" {
            a.verbose = true;
            continue;
        }
        if flag == "--help" || flag == "-h" {
            return Err(RunError::Help);
        }
        let value =
            it.next().ok_or_else(|| RunError::Usage(format!("{flag} needs a value")))?.as_str();
        let set_bus = |bus: &mut Option<Bus>, b: Bus| {
            if bus.is_some() {
                return Err(RunError::Usage(
                    "give one actuator bus: --bus-serial or --bus-can, not both".into(),
                ));
            }
            *bus = Some(b);
            Ok(())
        };
        match flag.as_str() {
            "--link" => link = Some(value.to_string()),
            "--bus-serial" => set_bus(&mut bus, Bus::Serial(value.to_string()))?,
            "--bus-can" => set_bus(&mut bus, Bus::Can(value.to_string()))?,
            "--model" => model = Some(value.to_string()),
            "--category" => a.category = parse_category(value)?,
            "--fingers" => a.fingers = number(flag, value)?,
            "--link-baud" => a.link_baud = number(flag, value)?,
            "--bus-baud" => a.bus_baud = number(flag, value)?,
            "--rate-hz" => a.rate_hz = number(flag, value)?,
            "--status-hz" => a.status_hz = number(flag, value)?,
            "--grasps-per-poll" => a.grasps_per_poll = number(flag, value)?,
            "--duration-s" => {
                let s: f64 = number(flag, value)?;
                if !(s.is_finite() && s > 0.0) {
                    return Err(RunError::Usage(format!("--duration-s {value}: must be > 0")));
                }
                a.duration = Some(Duration::from_secs_f64(s));
            }
            other => return Err(RunError::Usage(format!("unknown flag {other}"))),
        }
    }
    a.link = link.ok_or_else(|| RunError::Usage("missing --link".into()))?;
    a.bus = bus.ok_or_else(|| RunError::Usage("missing --bus-serial or --bus-can".into()))?;
    a.model = model.ok_or_else(|| RunError::Usage("missing --model".into()))?;
    if !(1..=100_000).contains(&a.rate_hz) {
        return Err(RunError::Usage(format!("--rate-hz {}: must be 1..=100000", a.rate_hz)));
    }
    if !(1..=1000).contains(&a.status_hz) {
        return Err(RunError::Usage(format!("--status-hz {}: must be 1..=1000", a.status_hz)));
    }
    if !(2..=3).contains(&a.fingers) {
        return Err(RunError::Usage(format!("--fingers {}: must be 2 or 3", a.fingers)));
    }
    Ok(a)
}

/// An `embedded-io` port over a serial port or pty, never blocking: reads only what is
/// buffered, writes with a short time-out.
struct StdPort {
    port: TTYPort,
}

/// The `embedded-io` error of [`StdPort`].
#[derive(Debug)]
struct PortError(io::Error);

impl fmt::Display for PortError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl std::error::Error for PortError {}

impl embedded_io::Error for PortError {
    fn kind(&self) -> embedded_io::ErrorKind {
        use embedded_io::ErrorKind as K;
        match self.0.kind() {
            io::ErrorKind::NotFound => K::NotFound,
            io::ErrorKind::PermissionDenied => K::PermissionDenied,
            io::ErrorKind::BrokenPipe => K::BrokenPipe,
            io::ErrorKind::TimedOut => K::TimedOut,
            io::ErrorKind::Interrupted => K::Interrupted,
            io::ErrorKind::InvalidInput => K::InvalidInput,
            _ => K::Other,
        }
    }
}

impl StdPort {
    fn new(mut port: TTYPort) -> io::Result<Self> {
        port.set_timeout(Duration::from_millis(2)).map_err(io::Error::from)?;
        Ok(StdPort { port })
    }
}

impl embedded_io::ErrorType for StdPort {
    type Error = PortError;
}

impl embedded_io::Read for StdPort {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, PortError> {
        match self.port.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == io::ErrorKind::TimedOut => Ok(0),
            Err(e) => Err(PortError(e)),
        }
    }
}

impl embedded_io::ReadReady for StdPort {
    fn read_ready(&mut self) -> Result<bool, PortError> {
        self.port.bytes_to_read().map(|n| n > 0).map_err(|e| PortError(e.into()))
    }
}

impl embedded_io::Write for StdPort {
    fn write(&mut self, buf: &[u8]) -> Result<usize, PortError> {
        match self.port.write(buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == io::ErrorKind::TimedOut => Ok(0),
            Err(e) => Err(PortError(e)),
        }
    }
    fn flush(&mut self) -> Result<(), PortError> {
        Ok(())
    }
}

impl embedded_io::WriteReady for StdPort {
    fn write_ready(&mut self) -> Result<bool, PortError> {
        Ok(true)
    }
}

fn open_serial(path: &str, baud: u32, what: &str) -> Result<TTYPort, RunError> {
    serialport::new(path, baud).open_native().map_err(|e| {
        RunError::Start(format!(
            "cannot open the {what} serial port {path}: {e} (check the path, that no other \
             program holds it, and your permissions on it)"
        ))
    })
}

/// The host link: an opened port, or a pty pair whose master we keep.
fn open_link(a: &Args) -> Result<(StdPort, Option<TTYPort>), RunError> {
    let start = |e: io::Error| RunError::Start(format!("host link: {e}"));
    if a.link == "pty" {
        let (master, slave) = TTYPort::pair().map_err(|e| {
            RunError::Start(format!("cannot create a pseudo-terminal for the host link: {e}"))
        })?;
        let name = slave.name().unwrap_or_else(|| "<unnamed pty>".into());
        println!("link: {name}");
        io::stdout().flush().map_err(start)?;
        // Keep the slave open so the master does not see a hang-up before the host opens it.
        Ok((StdPort::new(master).map_err(start)?, Some(slave)))
    } else {
        let port = open_serial(&a.link, a.link_baud, "host-link")?;
        Ok((StdPort::new(port).map_err(start)?, None))
    }
}

fn open_can(iface: &str) -> Result<CanBus<CanSocket>, RunError> {
    let socket = CanSocket::open(iface).map_err(|e| {
        let missing = matches!(e.raw_os_error(), Some(19)) || e.kind() == io::ErrorKind::NotFound;
        if missing {
            RunError::Start(format!(
                "no such CAN interface {iface:?} ({e}): this machine has no CAN interface of \
                 that name (this kernel may have no SocketCAN support at all); use --bus-serial \
                 <PORT> or bring the interface up (ip link set {iface} up)"
            ))
        } else {
            RunError::Start(format!("cannot open CAN interface {iface:?}: {e}"))
        }
    })?;
    socket
        .set_nonblocking(true)
        .map_err(|e| RunError::Start(format!("CAN interface {iface:?}: non-blocking mode: {e}")))?;
    Ok(CanBus::new(socket))
}

fn run<B: ActuatorBus>(
    bus: B,
    a: &Args,
    model: Model<'_>,
    mut link: StdPort,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    let mut driver_config = if a.fingers == 3 { DriverConfig::KG3 } else { DriverConfig::KG2 };
    driver_config.fingers = a.fingers;
    let driver = Driver::new(bus, driver_config)
        .map_err(|e| RunError::Start(format!("gripper driver: {e}")))?;
    let config = ServiceConfig {
        category: a.category,
        grasps_per_poll: a.grasps_per_poll,
        status_period_us: 1_000_000 / u64::from(a.status_hz),
        can_bus: matches!(a.bus, Bus::Can(_)),
        ..ServiceConfig::DEFAULT
    };
    let mut service =
        Service::new(driver, model, config).map_err(|e| RunError::Start(format!("{e}")))?;
    let period = Duration::from_micros(1_000_000 / u64::from(a.rate_hz));
    let start = Instant::now();
    let now_us = || u64::try_from(start.elapsed().as_micros()).unwrap_or(u64::MAX);
    let mut next = start;
    let mut last_state = None;
    let mut overruns = 0u64;
    let mut iterations = 0u64;
    eprintln!(
        "transgrasp-onboard: running at {} Hz (link {}, bus {:?}, model {}, category {})",
        a.rate_hz, a.link, a.bus, a.model, a.category.0
    );
    let outcome = loop {
        if stop.load(Ordering::SeqCst) {
            break Ok("stopped by signal");
        }
        if a.duration.is_some_and(|d| start.elapsed() >= d) {
            break Ok("duration reached");
        }
        let state = match service.poll_io(&mut link, now_us()) {
            Ok(s) => s,
            Err(e) => break Err(format!("host link failed: {e} (the host closed the port?)")),
        };
        iterations += 1;
        if a.verbose && last_state != Some(state) {
            eprintln!("[{:>10} µs] state {:?}", now_us(), state);
        }
        last_state = Some(state);
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            // Behind (a refinement step took longer than a period): do not try to catch up.
            overruns += 1;
            next = now;
        }
    };
    service.shutdown(now_us());
    // Flush the last status; the link may be gone already.
    for _ in 0..10 {
        if service.pending_tx().is_empty() || service.poll_io(&mut link, now_us()).is_err() {
            break;
        }
    }
    let c = service.counters();
    eprintln!(
        "transgrasp-onboard: {} after {:.3} s, {iterations} iterations ({overruns} overruns); \
         link frames in {} bad {} out {} dropped {}; grasps refined {}; final state {:?}",
        match &outcome {
            Ok(why) => *why,
            Err(why) => why.as_str(),
        },
        start.elapsed().as_secs_f64(),
        c.frames_in,
        c.frames_bad,
        c.frames_out,
        c.tx_dropped,
        c.grasps_refined,
        service.state()
    );
    outcome.map(|_| ()).map_err(RunError::Start)
}

fn main_inner(args: &[String]) -> Result<(), RunError> {
    let a = parse_args(args)?;
    let bytes = std::fs::read(&a.model).map_err(|e| {
        RunError::Start(format!(
            "cannot read the model {}: {e} (make one with `transgrasp export-onboard`)",
            a.model
        ))
    })?;
    let model = Model::parse(&bytes)
        .map_err(|e| RunError::Start(format!("{} is not a valid .tgq model: {e}", a.model)))?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))
            .map_err(|e| RunError::Start(format!("cannot install the signal handler: {e}")))?;
    }
    let (link, _pty_slave) = open_link(&a)?;
    match &a.bus {
        Bus::Serial(path) => {
            let port = open_serial(path, a.bus_baud, "actuator-bus")?;
            let port = StdPort::new(port)
                .map_err(|e| RunError::Start(format!("actuator bus {path}: {e}")))?;
            run(SerialBus::new(port), &a, model, link, &stop)
        }
        Bus::Can(iface) => run(open_can(iface)?, &a, model, link, &stop),
    }
}

/// Runs the runner with the command line `args` (without the program name), printing its
/// messages prefixed by `program`: the `transgrasp-onboard` binary calls it with its own
/// arguments, and `transgrasp onboard` with the same flags (one binary on an arm computer; the
/// demo's child process). Exit status 0 after `--help`, a signal or the duration; 2 on a bad
/// command line; 1 on a start-up or link failure.
pub fn main(program: &str, args: &[String]) -> ExitCode {
    match main_inner(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(RunError::Help) => {
            println!("{program}: the onboard runner\n\n{USAGE}");
            ExitCode::SUCCESS
        }
        Err(e @ RunError::Usage(_)) => {
            eprintln!("{program}: {e}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("{program}: {e}");
            ExitCode::FAILURE
        }
    }
}
