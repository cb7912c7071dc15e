//! The `jaco-sim` command line: `serve` the simulated arm on a pty (printed), a serial device
//! or a SocketCAN interface, with an object and faults; `timing` measures the bus over a pty.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_protocol::jaco::{Address, ErrorCode};

use super::server::{Endpoint, FaultPlan, Onset, Server, parse_address, parse_error_code};
use super::{
    ArmConfig, FingerContact, FreeFingers, InjectedError, LinkFaults, ObjectBetweenFingers,
    PhysicsContact,
};
use crate::{
    DecompositionCache, GraspPose, ObjectMesh, PreparedObject, Protocol, TrialSettings,
    VhacdSettings, decompose::default_cache_dir,
};

/// The simulated Kinova JACO2 arm (six joints, KG-2/KG-3 fingers) on a real port.
#[derive(Debug, Parser)]
#[command(name = "jaco-sim", version)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the arm: prints `serving on <path>` first, then one line per event.
    Serve(Box<ServeArgs>),
    /// Measure finger command round trips and the sustained status rate over a pty.
    Timing(TimingArgs),
}

#[derive(Debug, Args)]
struct ServeArgs {
    /// Serve on this serial device instead of a new pty.
    #[arg(long, conflicts_with = "can")]
    serial: Option<String>,
    /// Bit rate of --serial.
    #[arg(long, default_value_t = 1_000_000)]
    baud: u32,
    /// Serve on this SocketCAN interface (e.g. vcan0) instead of a pty.
    #[arg(long)]
    can: Option<String>,
    /// Fingers (2: KG-2, 3: KG-3).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=3))]
    fingers: u8,
    /// Leave the six joints off the bus.
    #[arg(long)]
    no_joints: bool,
    /// A rigid object this wide (m) centred between the pads.
    #[arg(long, conflicts_with = "mesh")]
    object_width: Option<f32>,
    /// An object mesh (OBJ, metres): the fingers stop where the physics trial's do.
    #[arg(long, requires = "grasp")]
    mesh: Option<PathBuf>,
    /// The grasp on --mesh: a JSON file `{"rotation": [[..],[..],[..]], "translation": [..],
    /// "width": w}` (gripper frame in the object frame, KG-2 parallel-jaw approximation).
    #[arg(long, requires = "mesh")]
    grasp: Option<PathBuf>,
    /// The physics trial's protocol: reference or lift-shake.
    #[arg(long, default_value = "reference")]
    protocol: String,
    /// Drop each frame with this probability (both directions; serial only).
    #[arg(long, default_value_t = 0.0)]
    drop: f64,
    /// Flip a bit in each frame with this probability.
    #[arg(long, default_value_t = 0.0)]
    corrupt: f64,
    /// Send each frame twice with this probability.
    #[arg(long, default_value_t = 0.0)]
    duplicate: f64,
    /// Hold each frame back by --delay-ms with this probability.
    #[arg(long, default_value_t = 0.0)]
    delay: f64,
    /// The delay of a delayed frame (ms).
    #[arg(long, default_value_t = 20)]
    delay_ms: u64,
    /// Latch this actuator error code (1-9; 8 = current).
    #[arg(long, value_parser = parse_error_code)]
    error_code: Option<ErrorCode>,
    /// The actuator reporting --error-code (0x16, finger0, joint2, ...).
    #[arg(long, value_parser = parse_address, default_value = "0x16")]
    error_actuator: Address,
    /// The error latches again after every clear.
    #[arg(long)]
    persistent: bool,
    /// Stick this finger (0x16, finger1, ...).
    #[arg(long, value_parser = parse_address)]
    stuck_finger: Option<Address>,
    /// When the faults start: start, close (the first closing command) or a time (500ms).
    #[arg(long, default_value = "start")]
    fault_onset: Onset,
    /// Seed of the frame faults and the physics trial.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stop after this many seconds (default: run until killed).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Print a status line this often (ms).
    #[arg(long)]
    report_ms: Option<u64>,
}

#[derive(Debug, Args)]
struct TimingArgs {
    /// Finger command round trips to time.
    #[arg(long, default_value_t = 2_000)]
    round_trips: usize,
    /// How long to stream status read-back (s).
    #[arg(long, default_value_t = 5.0)]
    status_seconds: f64,
}

/// Loads an OBJ mesh (all its models, triangulated) in metres.
pub fn load_obj(path: &Path) -> Result<ObjectMesh, String> {
    let options = tobj::LoadOptions { triangulate: true, single_index: true, ..Default::default() };
    let (models, _) = tobj::load_obj(path, &options).map_err(|e| {
        format!("cannot read mesh {}: {e} (expected a Wavefront OBJ file)", path.display())
    })?;
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for m in models {
        let base = vertices.len() as u32;
        vertices.extend(m.mesh.positions.chunks_exact(3).map(|p| [p[0], p[1], p[2]]));
        triangles.extend(
            m.mesh.indices.chunks_exact(3).map(|t| [base + t[0], base + t[1], base + t[2]]),
        );
    }
    ObjectMesh::new(vertices, triangles).map_err(|e| format!("mesh {}: {e}", path.display()))
}

/// Reads a grasp JSON file.
pub fn load_grasp(path: &Path) -> Result<GraspPose, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read grasp file {}: {e}", path.display()))?;
    let grasp: GraspPose = serde_json::from_str(&text).map_err(|e| {
        format!(
            "grasp file {}: {e} (expected {{\"rotation\": [[r00, r01, r02], [..], [..]], \
             \"translation\": [x, y, z], \"width\": w}})",
            path.display()
        )
    })?;
    grasp.validate().map_err(|e| format!("grasp file {}: {e}", path.display()))?;
    Ok(grasp)
}

fn contact(args: &ServeArgs) -> Result<Box<dyn FingerContact>, String> {
    if let Some(w) = args.object_width {
        if !(w.is_finite() && w > 0.0 && w < 0.122) {
            return Err(format!(
                "--object-width {w}: expected a width in metres between 0 and 0.122 (the open \
                 KG-2's pad gap)"
            ));
        }
        return Ok(Box::new(ObjectBetweenFingers::new(w)));
    }
    let (Some(mesh), Some(grasp)) = (&args.mesh, &args.grasp) else {
        return Ok(Box::new(FreeFingers));
    };
    let mesh = load_obj(mesh)?;
    let grasp = load_grasp(grasp)?;
    let protocol = Protocol::from_name(&args.protocol).map_err(|e| format!("--protocol: {e}"))?;
    let cache = default_cache_dir()
        .map(DecompositionCache::with_dir)
        .unwrap_or_else(DecompositionCache::in_memory);
    let object = PreparedObject::new(mesh, &VhacdSettings::default(), &cache)
        .map_err(|e| format!("object: {e}"))?;
    let physics = PhysicsContact::from_trial(
        &object,
        &GripperGeometry::JACO2_2F,
        &grasp,
        &protocol,
        &TrialSettings::exact(),
        args.seed,
    )
    .map_err(|e| format!("physics trial: {e}"))?;
    Ok(Box::new(physics))
}

fn serve(args: ServeArgs) -> Result<(), String> {
    let contact = contact(&args)?;
    let link = LinkFaults {
        drop: args.drop,
        corrupt: args.corrupt,
        duplicate: args.duplicate,
        delay: args.delay,
        delay_us: args.delay_ms.saturating_mul(1000),
        latency_us: 0,
    };
    if !link.is_valid() {
        return Err("--drop, --corrupt, --duplicate and --delay are probabilities in 0..=1".into());
    }
    let has_link = [link.drop, link.corrupt, link.duplicate, link.delay].iter().any(|&p| p > 0.0);
    let plan = FaultPlan {
        link: has_link.then_some(link),
        error: args
            .error_code
            .map(|code| (args.error_actuator, InjectedError { code, persistent: args.persistent })),
        stuck: args.stuck_finger,
        onset: Some(args.fault_onset),
    };
    let endpoint = match (&args.serial, &args.can) {
        (Some(path), _) => Endpoint::Serial { path: path.clone(), baud: args.baud },
        (_, Some(interface)) => Endpoint::Can { interface: interface.clone() },
        _ => Endpoint::Pty,
    };
    let config = ArmConfig { fingers: args.fingers, joints: !args.no_joints, ..ArmConfig::KG2 };
    let duration = match args.duration_s {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            return Err(format!("--duration-s {s}: expected a positive number of seconds"));
        }
        Some(s) => Some(Duration::from_secs_f64(s)),
        None => None,
    };
    let contact_name = contact.name().to_string();
    let mut server =
        Server::new(endpoint, config, contact, plan, args.seed, Box::new(std::io::stdout()))
            .map_err(|e| e.to_string())?;
    server.report_every(args.report_ms.map(Duration::from_millis));
    println!("serving on {}", server.path());
    println!(
        "arm: {} fingers at 0x16.., joints {}; contact: {contact_name}",
        config.fingers,
        if config.joints { "0x10-0x15" } else { "off" }
    );
    let stop = Arc::new(AtomicBool::new(false));
    server.run(&stop, duration);
    server.log_summary();
    Ok(())
}

fn timing(args: TimingArgs) -> Result<(), String> {
    if args.round_trips == 0 || !(args.status_seconds.is_finite() && args.status_seconds > 0.0) {
        return Err("--round-trips must be >= 1 and --status-seconds positive".into());
    }
    let r = super::timing::measure(args.round_trips, Duration::from_secs_f64(args.status_seconds))
        .map_err(|e| e.to_string())?;
    println!(
        "finger command round trip over a pty (0x0010 -> 0x0011), {} requests:",
        r.round_trips
    );
    println!(
        "  median {:.0} us, p99 {:.0} us, max {:.0} us, lost {}",
        r.quantile_us(0.5),
        r.quantile_us(0.99),
        r.quantile_us(1.0),
        r.lost
    );
    println!(
        "sustained status read-back (0x0001 -> 0x0002, one request in flight per finger, 2 fingers), {:.1} s:",
        r.status_seconds
    );
    println!(
        "  {} replies to {} requests: {:.0} Hz in total, {:.0} Hz per finger",
        r.status_replies,
        r.status_requests,
        r.status_rate_hz(),
        r.status_rate_hz() / 2.0
    );
    println!(
        "simulator: received {} messages, {} malformed, sent {}",
        r.sim.received, r.sim.malformed, r.sim.sent
    );
    Ok(())
}

/// Runs the command line; the process exit code.
pub fn main() -> i32 {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(a) => serve(*a),
        Command::Timing(a) => timing(a),
    };
    match result {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("jaco-sim: {e}");
            2
        }
    }
}
