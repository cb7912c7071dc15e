//! The demo's link mode (`link.mode = "pty"`, the default): refinement and execution run on the
//! onboard runner, a child process, over a pseudo-terminal, as on a robot.
//!
//! Three parties, as in `tests/tests/hil_host_runner_sim.rs`:
//! - **the runner**: `transgrasp onboard` (this same executable, so `cargo run -p transgrasp`
//!   is enough; the `transgrasp-onboard` binary runs the same code), started with `--link pty`
//!   and the category's quantized decoder; it prints `link: <pty>` and serves the host link;
//! - **the arm**: the simulated JACO (`transgrasp_sim::bus::Server`) on a second pty, served by
//!   a thread of this process in real time: the runner's actuator bus. Until a grasp is chosen
//!   its fingers close on nothing; then they meet the object where the physics trial of the
//!   chosen grasp on the true object says ([`transgrasp_sim::bus::PhysicsContact`]);
//! - **the host**: this process, through [`LinkClient`]: hello, the object (latent code, size,
//!   identity pose, so the runner's base frame is the estimated object frame), the transferred
//!   grasps in batches of [`MAX_GRASPS_PER_BATCH`], then the execution of the chosen grasp.
//!
//! The link carries each refined grasp as its pose `(R, t, width)` and its losses; the host
//! turns a pose back into grasp points at the depth of the grasp it was refined from
//! ([`GraspPoints::from_pose`]). The runner refines with its own settings
//! (`ServiceConfig::DEFAULT`), not the configuration file's `[refine]` table.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use transgrasp_onboard::driver::kg2::angle_to_width;
use transgrasp_onboard::grasp::{GraspPoints, GraspPose};
use transgrasp_onboard::refine::{GraspStatus, LossTerms, RefinedGrasp};
use transgrasp_protocol::link::{DriverState, RefinedGrasp as WireRefined, SetObject, Status};
use transgrasp_protocol::types::{CategoryId, MAX_GRASPS_PER_BATCH, Pose};
use transgrasp_sim::bus::{ArmConfig, Endpoint, FaultPlan, FingerContact, FreeFingers, Server};

use crate::link::LinkClient;
use crate::link::child::{Lines, PtyChild};
use crate::shapes::Category;

/// How long the runner and the arm may take to start.
const START_TIMEOUT: Duration = Duration::from_secs(10);
/// The refinement of one batch on the runner.
const BATCH_TIMEOUT: Duration = Duration::from_secs(60);
/// Closing the fingers, from the command to a settled state.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(5);
/// The runner stops on its own after this long (s), should this process die without killing it.
const RUNNER_LIFETIME_S: &str = "900";
/// The object id of the demo's one object.
const OBJECT_ID: u16 = 1;

/// The arm's log: the server writes lines into it.
struct LogSink(Lines, Vec<u8>);

impl Write for LogSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.1.extend_from_slice(buf);
        while let Some(end) = self.1.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.1.drain(..=end).collect();
            self.0.push(String::from_utf8_lossy(&line).trim_end().to_string());
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A new finger contact for the arm, and where to say it is in place.
type ContactChange = (Box<dyn FingerContact>, mpsc::Sender<()>);

/// The simulated arm served on a pty by a thread.
struct Arm {
    path: String,
    stop: Arc<AtomicBool>,
    contact: mpsc::Sender<ContactChange>,
    thread: Option<JoinHandle<()>>,
    log: Lines,
}

impl Arm {
    fn start(seed: u64) -> anyhow::Result<Arm> {
        let (path_tx, path_rx) = mpsc::channel::<Result<String, String>>();
        let (contact, contact_rx) = mpsc::channel::<ContactChange>();
        let stop = Arc::new(AtomicBool::new(false));
        let log = Lines::default();
        let (stop_arm, sink) = (Arc::clone(&stop), LogSink(log.clone(), Vec::new()));
        let thread = std::thread::Builder::new()
            .name("jaco-sim".into())
            .spawn(move || {
                let server = Server::new(
                    Endpoint::Pty,
                    ArmConfig::KG2,
                    Box::new(FreeFingers),
                    FaultPlan::default(),
                    seed,
                    Box::new(sink),
                );
                let mut server = match server {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = path_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = path_tx.send(Ok(server.path().to_string()));
                while !stop_arm.load(Ordering::Relaxed) {
                    while let Ok((c, done)) = contact_rx.try_recv() {
                        server.sim_mut().arm_mut().set_contact(c);
                        let _ = done.send(());
                    }
                    server.step();
                    server.idle();
                }
                server.log_summary();
            })
            .context("cannot start the simulated arm's thread")?;
        let path = path_rx
            .recv_timeout(START_TIMEOUT)
            .map_err(|_| anyhow!("the simulated arm did not start"))?
            .map_err(|e| anyhow!("the simulated arm cannot serve on a pseudo-terminal: {e}"))?;
        Ok(Arm { path, stop, contact, thread: Some(thread), log })
    }

    /// Puts `contact` between the fingers; returns once the arm uses it.
    fn set_contact(&self, contact: Box<dyn FingerContact>) -> anyhow::Result<()> {
        let (done, wait) = mpsc::channel();
        self.contact.send((contact, done)).map_err(|_| anyhow!("the simulated arm has stopped"))?;
        wait.recv_timeout(START_TIMEOUT).map_err(|_| anyhow!("the simulated arm does not answer"))
    }
}

impl Drop for Arm {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// How to start the onboard runner: an executable and the arguments before the runner's flags.
#[derive(Debug, Clone)]
pub struct RunnerCommand {
    /// The executable.
    pub exe: PathBuf,
    /// Its first arguments (`onboard` for `transgrasp`, none for `transgrasp-onboard`).
    pub prefix: Vec<String>,
}

impl RunnerCommand {
    /// `<exe> onboard`: the `transgrasp` executable at `exe`.
    pub fn transgrasp(exe: impl Into<PathBuf>) -> RunnerCommand {
        RunnerCommand { exe: exe.into(), prefix: vec!["onboard".into()] }
    }

    /// This process's own executable (`transgrasp`), `transgrasp onboard`.
    pub fn this_executable() -> anyhow::Result<RunnerCommand> {
        let exe = std::env::current_exe()
            .context("cannot find this executable to start the onboard runner")?;
        Ok(RunnerCommand::transgrasp(exe))
    }
}

/// Starts the onboard runner (`cmd`) on a new host-link pty, its actuator bus on `bus`, with
/// `model`; its [`PtyChild::path`] is the link pty it prints.
fn start_runner(
    cmd: &RunnerCommand,
    bus: &str,
    model: &Path,
    category: Category,
) -> anyhow::Result<PtyChild> {
    let model_arg = model.to_str().ok_or_else(|| anyhow!("the model path is not UTF-8"))?;
    let mut command = Command::new(&cmd.exe);
    command
        .args(&cmd.prefix)
        .args(["--link", "pty", "--bus-serial", bus, "--model", model_arg])
        .args(["--category", category.name(), "--duration-s", RUNNER_LIFETIME_S]);
    PtyChild::start(&mut command, "link: ", START_TIMEOUT)
        .map_err(|e| anyhow!("the onboard runner `{}`: {e}", cmd.prefix.join(" ")))
}

/// What the fingers did when the runner executed the grasp.
pub struct LinkExecution {
    /// The runner's state when the fingers settled.
    pub state: DriverState,
    /// The runner reported the object held (fingers stalled on it).
    pub object_detected: bool,
    /// The pad gap of each finger then (mm, from the KG-2 finger angles).
    pub finger_widths_mm: Vec<f32>,
    /// From the execute command to the settled state (wall time, ms).
    pub ms: f64,
    /// Active faults, if any.
    pub faults: Vec<String>,
}

/// The host's side of the link: the configuration's `[link]` table.
#[derive(Debug, Clone, Copy)]
pub struct LinkSettings {
    /// Longest wait for each answer of the runner (`link.timeout_ms`): hello, acknowledgements,
    /// the gripper getting ready. A batch's refinement may take `BATCH_TIMEOUT` or this,
    /// whichever is longer.
    pub answer_timeout: Duration,
    /// The host heartbeat's period (`link.heartbeat_ms`).
    pub heartbeat: Duration,
}

impl Default for LinkSettings {
    fn default() -> Self {
        LinkSettings {
            answer_timeout: Duration::from_secs(5),
            heartbeat: crate::link::HEARTBEAT_PERIOD,
        }
    }
}

/// Host, runner and arm, connected.
pub struct LinkSession {
    client: LinkClient,
    settings: LinkSettings,
    // Declared after the client: dropped after it, so the host closes its end first.
    runner: PtyChild,
    arm: Arm,
    /// The batches sent, in order (grasps on the wire).
    batches: Vec<Vec<transgrasp_protocol::types::GraspPoints>>,
    /// Per input grasp: its batch (index into `batches`) and its rank in that batch.
    placed: Vec<Option<(usize, u16)>>,
    /// The batch the runner holds now (the last one sent).
    current: Option<usize>,
    /// The refined poses, per input grasp, to check a re-sent batch against.
    poses: Vec<Option<GraspPose>>,
}

impl LinkSession {
    /// Starts the arm and the runner (`runner`, with `model`, the category's `.tgq`) and says
    /// hello; `seed` is the simulated arm's.
    pub fn start(
        runner: &RunnerCommand,
        model: &Path,
        category: Category,
        seed: u64,
        settings: LinkSettings,
    ) -> anyhow::Result<LinkSession> {
        if !model.exists() {
            bail!(
                "{} not found: the runner needs the category's quantized decoder (make it with \
                 `transgrasp export-onboard --category {}`, or run with --in-process)",
                model.display(),
                category.name()
            );
        }
        let arm = Arm::start(seed)?;
        let runner = start_runner(runner, &arm.path, model, category)?;
        let mut client = LinkClient::open_serial(&runner.path, 921_600)
            .map_err(|e| anyhow!("cannot open the runner's link {}: {e}", runner.path))?;
        client.set_heartbeat_period(settings.heartbeat);
        client.hello(settings.answer_timeout).map_err(|e| {
            anyhow!("the runner did not answer hello: {e}; runner: {}", runner.stderr_tail(5))
        })?;
        Ok(LinkSession {
            client,
            settings,
            runner,
            arm,
            batches: Vec::new(),
            placed: Vec::new(),
            current: None,
            poses: Vec::new(),
        })
    }

    /// The runner's link pty.
    pub fn link_path(&self) -> &str {
        &self.runner.path
    }

    /// The arm's bus pty.
    pub fn bus_path(&self) -> &str {
        &self.arm.path
    }

    /// Refines `grasps` (object frame, metres) of an object with code `latent` and size
    /// `scale` on the runner. The results are in the order of `grasps`; a grasp the runner
    /// dropped (it could not be refined) comes back invalid, as the in-process refinement's.
    pub fn refine(
        &mut self,
        category: Category,
        grasps: &[GraspPoints],
        latent: &[f32],
        scale: f32,
    ) -> anyhow::Result<Vec<RefinedGrasp>> {
        let object = SetObject {
            object_id: OBJECT_ID,
            category: category_id(category),
            latent: heapless::Vec::from_slice(latent).map_err(|_| {
                anyhow!("a latent code of {} values does not fit the link", latent.len())
            })?,
            scale,
            pose: Pose::IDENTITY,
        };
        self.client
            .set_object(&object, self.settings.answer_timeout)
            .map_err(|e| anyhow!("the runner refused the object: {e}"))?;
        let mut out = vec![RefinedGrasp::default(); grasps.len()];
        self.placed = vec![None; grasps.len()];
        self.poses = vec![None; grasps.len()];
        self.batches.clear();
        for (b, chunk) in grasps.chunks(MAX_GRASPS_PER_BATCH).enumerate() {
            let wire: Vec<_> = chunk.iter().map(GraspPoints::to_wire).collect();
            let ranked = self.send_batch(b, &wire)?;
            self.batches.push(wire);
            for (rank, r) in ranked.iter().enumerate() {
                let local = usize::from(r.source_index);
                let k = b * MAX_GRASPS_PER_BATCH + local;
                let Some(initial) = chunk.get(local) else {
                    bail!("the runner returned grasp {local} of a batch of {}", chunk.len());
                };
                let pose = GraspPose::from_wire(&r.grasp);
                out[k] = refined_from_wire(r, &pose, initial);
                self.placed[k] = Some((b, rank as u16));
                self.poses[k] = Some(pose);
            }
        }
        Ok(out)
    }

    fn send_batch(
        &mut self,
        b: usize,
        wire: &[transgrasp_protocol::types::GraspPoints],
    ) -> anyhow::Result<Vec<WireRefined>> {
        let id = u16::try_from(b + 1).map_err(|_| anyhow!("too many batches"))?;
        let timeout = BATCH_TIMEOUT.max(self.settings.answer_timeout);
        let ranked = self.client.refine(id, OBJECT_ID, wire, timeout).map_err(|e| {
            anyhow!("batch {id} was not refined: {e}; runner: {}", self.runner.stderr_tail(5))
        })?;
        self.current = Some(b);
        Ok(ranked)
    }

    /// Executes the refined grasp `index` (of the last [`LinkSession::refine`]) with `contact`
    /// between the simulated fingers: the runner closes them and reports what it sensed.
    pub fn execute(
        &mut self,
        index: usize,
        contact: Box<dyn FingerContact>,
    ) -> anyhow::Result<LinkExecution> {
        let Some(&Some((b, mut rank))) = self.placed.get(index) else {
            bail!("grasp {index} was not refined on the runner");
        };
        if self.current != Some(b) {
            // The runner holds its last batch only: send this one again. Refinement is
            // deterministic, so it comes back the same (checked).
            let wire = self.batches[b].clone();
            let ranked = self.send_batch(b, &wire)?;
            let local = (index % MAX_GRASPS_PER_BATCH) as u16;
            let Some(pos) = ranked.iter().position(|r| r.source_index == local) else {
                bail!("grasp {index} was dropped when its batch was refined again");
            };
            let again = GraspPose::from_wire(&ranked[pos].grasp);
            if let Some(before) = &self.poses[index]
                && ((again.translation - before.translation).norm() > 1e-6
                    || (again.rotation - before.rotation).norm() > 1e-5)
            {
                bail!("the runner refined grasp {index} differently the second time");
            }
            rank = pos as u16;
        }
        let batch_id = (b + 1) as u16;
        self.client
            .wait_status(|s| s.state == DriverState::Ready, self.settings.answer_timeout)
            .map_err(|e| {
                anyhow!("the runner's gripper is not ready: {e}; arm: {}", self.arm.log.tail(3))
            })?;
        self.arm.set_contact(contact)?;
        let t = Instant::now();
        self.client
            .execute(batch_id, rank, self.settings.answer_timeout)
            .map_err(|e| anyhow!("the runner refused to execute: {e}"))?;
        let mut closing = false;
        let settled = self
            .client
            .wait_status(
                |s| {
                    closing |= s.state == DriverState::Closing;
                    s.object_detected
                        || matches!(s.state, DriverState::Fault | DriverState::Stopped)
                        || (closing && s.state != DriverState::Closing)
                },
                CLOSE_TIMEOUT,
            )
            .map_err(|e| {
                anyhow!(
                    "the fingers did not settle: {e}; last status {:?}; arm: {}",
                    self.client.last_status(),
                    self.arm.log.tail(3)
                )
            })?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(execution(&settled, ms))
    }
}

impl Drop for LinkSession {
    fn drop(&mut self) {
        // Open the fingers and stop: the runner emergency-stops when it is killed anyway.
        let _ = self.client.release(Duration::from_millis(500));
    }
}

fn execution(s: &Status, ms: f64) -> LinkExecution {
    LinkExecution {
        state: s.state,
        object_detected: s.object_detected,
        finger_widths_mm: s.fingers.iter().map(|f| angle_to_width(f.position) * 1e3).collect(),
        ms,
        faults: s.faults.iter().map(|f| format!("{:?} ({})", f.code, f.detail)).collect(),
    }
}

fn category_id(c: Category) -> CategoryId {
    match c {
        Category::Mug => CategoryId::MUG,
        Category::Bottle => CategoryId::BOTTLE,
        Category::Bowl => CategoryId::BOWL,
    }
}

/// A refined grasp as the link reports it: its pose, turned back into points at the depth of
/// the grasp it came from, and its losses. The link does not carry the initial losses (NaN) or
/// the step kept (0).
fn refined_from_wire(r: &WireRefined, pose: &GraspPose, initial: &GraspPoints) -> RefinedGrasp {
    let l = &r.losses;
    let loss = LossTerms {
        anti: l.anti,
        touch: l.touch,
        collision: l.collision,
        reg: l.reg,
        total: l.total,
    };
    let nan = f32::NAN;
    let unknown = LossTerms { anti: nan, touch: nan, collision: nan, reg: nan, total: nan };
    // The depth of the initial grasp, moved to where the refined closing line passes nearest
    // to the initial contacts' middle.
    let mid = (initial.p1 + initial.p2) * 0.5;
    let depth = (mid - pose.translation).dot(&pose.approach());
    RefinedGrasp {
        grasp: GraspPoints::from_pose(pose, depth),
        pose: Some(*pose),
        loss,
        initial_loss: unknown,
        best_step: 0,
        status: GraspStatus::Refined,
    }
}
