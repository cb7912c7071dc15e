//! `transgrasp demo [--category mug|bottle|bowl] [--mesh M] [--seed S] [--out DIR]
//! [--config F] [--in-process] [--json]`: the whole system on one object it never saw.
//!
//! 1. **object**: a shape of the category from its generator, drawn from a base shape after the
//!    ones the model was trained on (so outside the training split; `--seed` picks which), or
//!    the mesh given with `--mesh` (brought into the object frame);
//! 2. **render**: one noisy partial view from the configured depth camera, with the table;
//! 3. **assets**: the trained model, the source labels and the quantized onboard decoder;
//! 4. **table**, **pose+latent**: the table plane (RANSAC) gives the up direction; pose, size
//!    and shape code from the Shape Encoder and analysis by synthesis;
//! 5. **surface**, **transfer**: the reconstruction and the source grasps carried onto it;
//! 6. **refine**: the onboard core's refinement (the quantized decoder when shipped), then the
//!    host's selection; by default (`link.mode = "pty"`) on the onboard runner, a child process
//!    (`transgrasp onboard`) reached over a pseudo-terminal whose actuator bus is the simulated
//!    JACO arm on a second pty (see [`link`]); with `--in-process` in this process;
//! 7. **execute**: the chosen grasp, put back into the true object's frame, is simulated in
//!    rigid-body physics (the configured protocol); the fingers of the simulated JACO meet the
//!    object where that trial says, and the onboard gripper driver closes them until they stall
//!    on it: the runner's driver over the ptys when refinement ran there, else an in-process
//!    driver on an in-process serial bus (simulated time). The verdict is *held* when the
//!    driver detects the object and the physics trial holds it.
//!
//! It prints the time of every stage and writes into `--out`: `scene.png` (partial cloud,
//! reconstruction, top grasps coloured by rank), `refinement.png` (grasps before refinement in
//! red, after in green), `view.png` (the true object and the rendered partial cloud),
//! `scene.gltf` (reconstruction, cloud and grasps), `grasps.json` (the top grasps, camera frame),
//! `partial.ply` + `view.json` (the rendered view and its ground truth) and
//! `object.obj`. A stage whose code or assets are not available is reported as such, and the
//! command then stops with exit code 1: nothing is made up.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use nalgebra::{Matrix3, Vector3};
use transgrasp_onboard::Vec3;
use transgrasp_onboard::driver::{Driver, DriverConfig, SerialBus, State};
use transgrasp_onboard::grasp::{GraspPoints, GraspPose};
use transgrasp_onboard::refine::{RefineConfig, select_grasp};
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::bus::{ArmConfig, JacoSim, LinkFaults, PhysicsContact, SimClock};
use transgrasp_sim::decompose::default_cache_dir;
use transgrasp_sim::{
    DecompositionCache, ObjectMesh, PreparedObject, Protocol, TrialSettings, VhacdSettings,
};

use super::BadInput;

pub mod link;
use crate::cloud::{CloudFormat, encode_cloud};
use crate::config::{LinkMode, PipelineConfig};
use crate::grasps_file::{Frame, GraspRecord, GraspsFile, GraspsHeader, ObjectIdentity};
use crate::mesh::{TriMesh, UpAxis, clean_mesh, load_mesh, to_object_frame};
use crate::nn::eval::extract_surface;
use crate::pose::plane::{RansacOptions, find_table};
use crate::pose::scene::{SceneCheck, SceneVerdict};
use crate::pose::{PoseOptions, estimate_pose};
use crate::render::{CameraPose, Renderer};
use crate::shapes::dataset::{AUTO_RESOLUTION_FLOOR, base_seed};
use crate::shapes::{Augmentation, Category, GeneratedShape};
use crate::transfer::pipeline::{
    CategoryAssets, EncoderInit, MIN_CLOUD_POINTS, RankedGrasp, prepare_cloud, rank,
};
use crate::viz::{self, ViewDir, gltf::GltfScene};

/// Arguments of `transgrasp demo`.
#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  transgrasp demo --in-process\n  transgrasp demo \
                        --category bottle --seed 3 --out demo-bottle\n  transgrasp demo --mesh \
                        my_mug.obj --config assets/config/default.toml --json")]
pub struct Args {
    /// Category: mug, bottle or bowl.
    #[arg(long, default_value = "mug")]
    pub category: Category,
    /// An object mesh (.obj, .stl, .ply, z up) instead of a generated unseen instance.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Seed of the object, the view, the noise and every other random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created if missing).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Pipeline configuration (TOML; see assets/config/default.toml). Defaults without it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Refine in this process instead of on the onboard runner over a pseudo-terminal.
    #[arg(long)]
    pub in_process: bool,
    /// Print a JSON summary on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// How a stage ended.
#[derive(Debug, Clone, PartialEq)]
pub enum StageStatus {
    /// It ran.
    Done,
    /// Its code or its assets are not available here (the reason says which and how to get it).
    NotAvailable(String),
    /// It ran and failed.
    Failed(String),
}

/// One row of the timing table.
#[derive(Debug, Clone, PartialEq)]
pub struct StageRow {
    /// Stage name.
    pub name: &'static str,
    /// Wall time (ms), when it ran.
    pub ms: Option<f64>,
    /// Outcome.
    pub status: StageStatus,
    /// One line of what it did.
    pub detail: String,
}

/// The run so far.
#[derive(Debug, Default)]
struct Report {
    rows: Vec<StageRow>,
    files: Vec<PathBuf>,
    verdict: Option<bool>,
    notes: Vec<String>,
}

impl Report {
    fn done(&mut self, name: &'static str, t: Instant, detail: impl Into<String>) {
        let ms = t.elapsed().as_secs_f64() * 1e3;
        self.rows.push(StageRow {
            name,
            ms: Some(ms),
            status: StageStatus::Done,
            detail: detail.into(),
        });
    }

    fn timed(&mut self, name: &'static str, ms: f64, detail: impl Into<String>) {
        self.rows.push(StageRow {
            name,
            ms: Some(ms),
            status: StageStatus::Done,
            detail: detail.into(),
        });
    }

    fn unavailable(&mut self, name: &'static str, why: impl Into<String>) {
        self.rows.push(StageRow {
            name,
            ms: None,
            status: StageStatus::NotAvailable(why.into()),
            detail: String::new(),
        });
    }

    fn failed(&mut self, name: &'static str, t: Option<Instant>, why: impl Into<String>) {
        self.rows.push(StageRow {
            name,
            ms: t.map(|t| t.elapsed().as_secs_f64() * 1e3),
            status: StageStatus::Failed(why.into()),
            detail: String::new(),
        });
    }

    fn stopped(&self) -> bool {
        self.rows.iter().any(|r| r.status != StageStatus::Done)
    }
}

/// Every stage, in order (those that never started are listed as not run).
const STAGES: [&str; 10] = [
    "object",
    "render",
    "assets",
    "table",
    "pose+latent",
    "surface",
    "transfer",
    "refine",
    "physics",
    "execute",
];

/// The unseen object: its mesh in the object frame, size and identity, and the generated shape
/// it is (its part labels), if it is one.
struct Object {
    mesh: TriMesh,
    size: f32,
    name: String,
    detail: String,
    shape: Option<GeneratedShape>,
}

/// The training split of a model: its dataset seed and number of training shapes.
fn training_split(assets: Option<&CategoryAssets>) -> (u64, usize, &'static str) {
    let default_train = crate::nn::train::TrainConfig::default();
    match assets {
        Some(a) => {
            let seed = a.model.config.train.as_ref().map_or(default_train.seed, |t| t.seed);
            let n = a.model.config.report.as_ref().map_or(0, |r| r.n_shapes);
            if n > 0 {
                (seed, n, "from the model's training report")
            } else {
                (seed, 240, "assumed")
            }
        }
        None => (default_train.seed, 240, "assumed: the category's assets did not load"),
    }
}

fn make_object(args: &Args, assets: Option<&CategoryAssets>) -> anyhow::Result<Object> {
    if let Some(path) = &args.mesh {
        let raw = load_mesh(path).map_err(|e| BadInput(e.to_string()))?;
        let (clean, _) = clean_mesh(&raw, path).map_err(|e| BadInput(e.to_string()))?;
        let (mesh, frame) =
            to_object_frame(&clean, UpAxis::Z, path).map_err(|e| BadInput(e.to_string()))?;
        let name = path.file_stem().map_or("mesh".into(), |s| s.to_string_lossy().to_string());
        // A mug's canonical frame (handle along +x) fitted to the whole mesh, as `eval
        // --meshes` does, so that the pose error printed is against the frame the estimate
        // means; a scan's own yaw is arbitrary. Bottles and bowls keep the centred box.
        let (mesh, size, frame_note) = match assets
            .and_then(|a| Some((a, a.model.encoder.as_ref()?)))
        {
            Some((a, encoder)) => match crate::pose::canonical_mesh(
                &mesh,
                &a.prior,
                &crate::transfer::pipeline::EncoderInit(encoder),
                &a.mean_code,
                args.category,
            ) {
                Ok((placed, fit)) => {
                    let note = fit.map(|fit| format!(", canonical frame fitted: {fit}"));
                    let size = placed.diagonal();
                    (placed, size, note.unwrap_or_default())
                }
                // The demo runs on in the file's frame; only the printed errors mean less.
                Err(e) => (
                    mesh,
                    frame.size,
                    format!(", canonical frame not fitted ({e}): pose errors in the file's frame"),
                ),
            },
            None => (mesh, frame.size, String::new()),
        };
        return Ok(Object {
            detail: format!(
                "{} ({} triangles, size {:.3} m{frame_note})",
                path.display(),
                mesh.triangles.len(),
                size
            ),
            mesh,
            size,
            name,
            shape: None,
        });
    }
    let (train_seed, n_train, how) = training_split(assets);
    let variants = Augmentation::variants(args.category).len().max(1);
    let train_bases = n_train.div_ceil(variants);
    let base = train_bases
        .checked_add(usize::try_from(args.seed % 1_000_000).unwrap_or(0))
        .ok_or_else(|| BadInput("--seed is too large".into()))?;
    let shape = GeneratedShape::sample(args.category, base_seed(train_seed, base))
        .map_err(|e| anyhow::anyhow!("generating the {} of base {base}: {e}", args.category))?;
    let mesh = shape.mesh(shape.recommended_resolution(AUTO_RESOLUTION_FLOOR))?;
    let size = shape.size();
    Ok(Object {
        detail: format!(
            "generated {} base shape {base} (training uses bases 0..{train_bases}, {how}), size \
             {size:.3} m, {} triangles",
            args.category,
            mesh.triangles.len()
        ),
        mesh,
        size,
        name: format!("{}-test-base-{base}", args.category),
        shape: Some(shape),
    })
}

/// Camera-frame grasp -> the true object frame of the render.
fn camera_to_true_object(g: &GraspPoints, pose: &CameraPose) -> GraspPoints {
    let r = Matrix3::from_fn(|i, j| pose.rotation[i][j]);
    let t = Vector3::new(pose.translation[0], pose.translation[1], pose.translation[2]);
    let p = |v: &Vec3| r.transpose() * (v - t);
    GraspPoints { p1: p(&g.p1), p2: p(&g.p2), depth: g.depth, approach: r.transpose() * g.approach }
}

fn sim_pose(p: &GraspPose) -> transgrasp_sim::GraspPose {
    let r = &p.rotation;
    transgrasp_sim::GraspPose {
        rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
        translation: [p.translation.x, p.translation.y, p.translation.z],
        width: p.width,
    }
}

/// Simulation tick of the driver and the arm (µs): 4 kHz, as the driver-vs-sim bench.
const TICK_US: u64 = 250;
/// Bring-up and closing must end within this simulated time (µs).
const MOTION_LIMIT_US: u64 = 3_000_000;
/// The fingers are commanded inside the planned width so that they stall on the object: the
/// onboard service's rule (`ServiceConfig::close_target`), one for the in-process and the
/// runner's execution. Measured on the bottle demo seeds 3 and 4: with a fixed 10 mm the
/// planned width (97.8 / 84.8 mm, from the reconstruction) less the margin lay at or above
/// where the fingers met the real bottle (79.7 / 77.1 mm), and the driver reported "at target"
/// on an object that physics held.
fn close_target(width: f32) -> f32 {
    transgrasp_onboard::service::ServiceConfig::DEFAULT.close_target(width)
}

/// What the driver did.
struct Execution {
    state: State,
    finger_widths_mm: Vec<f32>,
    sim_ms: f64,
}

/// The onboard driver closes the simulated JACO fingers (backed by `contact`) over the
/// in-process serial bus.
fn drive_fingers(contact: PhysicsContact, width: f32, seed: u64) -> anyhow::Result<Execution> {
    let clock = SimClock::new();
    let setup = JacoSim::over_serial(
        ArmConfig::KG2,
        Box::new(contact),
        clock.clone(),
        LinkFaults::default(),
        seed,
    );
    let mut sim = setup.sim;
    let mut driver = Driver::new(SerialBus::new(setup.controller), DriverConfig::KG2)
        .map_err(|e| anyhow::anyhow!("driver configuration: {e}"))?;
    let mut tick = |driver: &mut Driver<_>| {
        let now = clock.advance(TICK_US);
        driver.host_heartbeat(now);
        let s = driver.poll(now);
        sim.poll();
        s
    };
    let start = clock.now_us();
    driver.bring_up(start);
    let mut state = driver.state();
    while state != State::Ready {
        state = tick(&mut driver);
        if clock.now_us() - start > MOTION_LIMIT_US
            || matches!(state, State::Fault | State::EStopped)
        {
            anyhow::bail!(
                "the JACO bus did not come up: driver state {state:?}, {:?}",
                driver.status().faults.first()
            );
        }
    }
    let close_at = clock.now_us();
    driver
        .close_to_width(close_target(width), close_at)
        .map_err(|e| anyhow::anyhow!("close command refused: {e}"))?;
    loop {
        state = tick(&mut driver);
        if state != State::Closing || clock.now_us() - close_at > MOTION_LIMIT_US {
            break;
        }
    }
    let status = driver.status();
    Ok(Execution {
        state,
        finger_widths_mm: status.fingers().iter().map(|f| f.width_m * 1e3).collect(),
        sim_ms: (clock.now_us() - start) as f64 / 1e3,
    })
}

fn write_file(report: &mut Report, path: PathBuf, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    report.files.push(path);
    Ok(())
}

/// Runs `transgrasp demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut cfg =
        PipelineConfig::load(args.config.as_deref()).map_err(|e| BadInput(e.to_string()))?;
    if args.in_process {
        cfg.link.mode = LinkMode::InProcess;
    }
    let gripper = cfg.gripper_spec().map_err(|e| BadInput(e.to_string()))?;
    if let Some(m) = &args.mesh
        && !m.exists()
    {
        return Err(BadInput(format!(
            "--mesh {}: no such file; give the path of an OBJ, STL or PLY mesh",
            m.display()
        ))
        .into());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let total = Instant::now();
    let mut report = Report::default();
    let result = pipeline(&args, &cfg, &gripper.geometry, &gripper.name, &mut report);
    let total_ms = total.elapsed().as_secs_f64() * 1e3;
    if let Err(e) = &result
        && e.chain().any(|c| c.downcast_ref::<BadInput>().is_some())
    {
        return result;
    }
    if let Err(e) = &result {
        report.notes.push(format!("error: {}", super::error_report(e)));
    }
    // Stages that never started.
    let seen: Vec<&str> = report.rows.iter().map(|r| r.name).collect();
    let skipped: Vec<&str> = STAGES.iter().copied().filter(|s| !seen.contains(s)).collect();
    print_report(&args, &cfg, &report, &skipped, total_ms)?;
    match (report.verdict, report.stopped() || result.is_err()) {
        (Some(true), false) => Ok(()),
        (Some(false), _) => {
            Err(anyhow::anyhow!("the grasp did not hold the object (see the execute stage)"))
        }
        _ => {
            let first = report.rows.iter().find(|r| r.status != StageStatus::Done);
            let why = match first.map(|r| (&r.status, r.name)) {
                Some((StageStatus::NotAvailable(w), n)) => {
                    format!("stage `{n}` is not available: {w}")
                }
                Some((StageStatus::Failed(w), n)) => format!("stage `{n}` failed: {w}"),
                _ => result.err().map_or("the demo stopped".into(), |e| super::error_report(&e)),
            };
            Err(anyhow::anyhow!("the demo did not complete: {why}"))
        }
    }
}

fn pipeline(
    args: &Args,
    cfg: &PipelineConfig,
    gripper: &GripperGeometry,
    gripper_name: &str,
    report: &mut Report,
) -> anyhow::Result<()> {
    let seed = args.seed;
    // Assets first: the model says which shapes it was trained on.
    let t = Instant::now();
    let assets = match CategoryAssets::load(
        args.category,
        &cfg.models_dir(),
        &crate::transfer::pipeline::labels_dir_for(
            &crate::config::resolve_path(&cfg.assets.labels),
            gripper_name,
            args.category,
        ),
        &crate::config::resolve_path(&cfg.assets.onboard),
        *gripper,
    ) {
        Ok(a) => Some(a),
        Err(e) => {
            report.notes.push(format!("assets: {e}"));
            None
        }
    };
    let assets_ms = t.elapsed().as_secs_f64() * 1e3;

    let t = Instant::now();
    let object = make_object(args, assets.as_ref())?;
    report.done("object", t, object.detail.clone());
    let mut obj_text = Vec::new();
    crate::shapes::dataset::write_obj(&mut obj_text, &object.mesh, &object.name)?;
    write_file(report, args.out.join("object.obj"), &obj_text)?;

    let t = Instant::now();
    let mut options = cfg.render_options();
    options.keep_table = options.table;
    let renderer = Renderer::new(&object.mesh, object.size, options)
        .map_err(|e| BadInput(format!("the object mesh cannot be rendered: {e}")))?;
    let view = renderer.render_view(0, seed);
    let object_pixels =
        view.image.label.iter().filter(|l| **l == crate::render::PixelLabel::Object).count();
    report.done(
        "render",
        t,
        format!(
            "{} camera {}x{}, {:.2} m away at {:.0} deg elevation: {} points ({object_pixels} on the object)",
            view.meta.camera,
            view.meta.intrinsics.width,
            view.meta.intrinsics.height,
            view.meta.camera_placement.distance,
            view.meta.camera_placement.elevation_deg,
            view.cloud.len()
        ),
    );
    write_file(
        report,
        args.out.join("partial.ply"),
        &encode_cloud(&view.cloud, CloudFormat::PlyBinary),
    )?;
    let mut meta = serde_json::to_string_pretty(&view.meta)?;
    meta.push('\n');
    write_file(report, args.out.join("view.json"), meta.as_bytes())?;
    // The view as rendered: the true object and what the camera saw of it (object frame).
    {
        let truth = view.meta.object_to_camera;
        let r = Matrix3::from_fn(|i, j| truth.rotation[i][j]);
        let t = Vector3::new(truth.translation[0], truth.translation[1], truth.translation[2]);
        // The object's points: above the table (the object's bottom) by 3 mm.
        let floor = object.mesh.bounding_box().map_or(f32::NEG_INFINITY, |b| b.0[2]) + 0.003;
        let seen: Vec<[f32; 3]> = view
            .cloud
            .points
            .iter()
            .map(|p| {
                let q = r.transpose() * (Vector3::new(p[0], p[1], p[2]) - t);
                [q.x, q.y, q.z]
            })
            .filter(|q| q[2] > floor)
            .collect();
        let e = r.transpose() * (-t);
        let dir = ViewDir::orbit(e.y.atan2(e.x).to_degrees() + 25.0, 30.0);
        let title = format!("{} and its partial view (seed {seed})", object.name);
        let pic = viz::scene_figure(
            Some((&object.mesh, "true object")),
            &seen,
            &[],
            gripper,
            &dir,
            &title,
            900,
            700,
        )?;
        let path = args.out.join("view.png");
        viz::save_png(&pic, &path)?;
        report.files.push(path);
    }
    if object_pixels < MIN_CLOUD_POINTS {
        report.failed(
            "render",
            None,
            format!("the camera sees only {object_pixels} object points: try another --seed"),
        );
        return Ok(());
    }

    let Some(assets) = assets else {
        let why = report.notes.last().cloned().unwrap_or_default();
        report.unavailable("assets", why.trim_start_matches("assets: ").to_string());
        return Ok(());
    };
    report.timed(
        "assets",
        assets_ms,
        format!(
            "{} model ({}-d code), {} source labels, refinement on the {} decoder",
            args.category,
            assets.model.dif.latent_dim,
            assets.labels.len(),
            if assets.refines_quantized() { "quantized onboard" } else { "float" }
        ),
    );
    report.notes.extend(assets.notes.iter().cloned());

    // Table and up direction.
    let t = Instant::now();
    let prepared = prepare_cloud(&view.cloud.points, seed).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (object_points, up, table) = if cfg.camera.table {
        match find_table(&prepared.points, &RansacOptions { seed, ..RansacOptions::default() }) {
            Some(f) => {
                let keep = f.points_above(&prepared.points);
                let detail = format!(
                    "table plane from {} points; {} object points above it",
                    f.inliers,
                    keep.len()
                );
                report.done("table", t, detail);
                (keep, Some(f.plane.normal), Some(f.plane))
            }
            None => {
                report.failed("table", Some(t), "RANSAC found no table plane in the view");
                return Ok(());
            }
        }
    } else {
        // No table: the robot knows gravity in its camera's frame from its kinematics.
        let r = view.meta.object_to_camera.rotation;
        let up = Vector3::new(r[0][2], r[1][2], r[2][2]);
        report.done("table", t, "no table: up direction from the camera's mounting");
        (prepared.points.clone(), Some(up), None)
    };
    let (object_points, stray) = crate::cloud::stray::drop_stray_points(&object_points);
    let object_points = crate::cloud::smooth::smooth_ranges(&object_points);
    if stray > 0 {
        report.notes.push(format!("dropped {stray} stray (flying-pixel) point(s) off the object"));
    }
    if object_points.len() < MIN_CLOUD_POINTS {
        report.failed("table", None, format!("only {} object points", object_points.len()));
        return Ok(());
    }

    let t = Instant::now();
    let Some(encoder) = assets.model.encoder.as_ref() else {
        report.unavailable(
            "pose+latent",
            "the model has no Shape Encoder: train it with encoder steps",
        );
        return Ok(());
    };
    let pose = match estimate_pose(
        &assets.prior,
        &EncoderInit(encoder),
        &assets.mean_code,
        &object_points,
        up,
        table.as_ref(),
        &PoseOptions { seed, ..PoseOptions::default() }.for_category(args.category),
    ) {
        Ok(p) => p,
        Err(e) => {
            report.failed("pose+latent", Some(t), e.to_string());
            return Ok(());
        }
    };
    let est = pose.pose;
    let truth = view.meta.object_to_camera;
    // NOCS's rotation error: of the axis alone for a category symmetric about it, and for a
    // mug whose handle the view does not show (its yaw is not observable), also the axis's.
    let gt = crate::pose::ObjectPose::of_view(&view.meta);
    let symmetric = crate::pose::metrics::symmetric_about_z(args.category);
    let errors = crate::pose::metrics::pose_errors(&est, &gt, symmetric);
    let hidden_handle = object.shape.as_ref().filter(|_| !symmetric).and_then(|shape| {
        let handle = crate::pose::metrics::handle_points(shape, &gt, &object_points);
        (!crate::pose::metrics::handle_seen(handle, object_points.len()))
            .then(|| crate::pose::metrics::pose_errors(&est, &gt, true).rotation_deg)
    });
    let rotation = match hidden_handle {
        _ if symmetric => format!("{:.1} deg (of the axis)", errors.rotation_deg),
        Some(axis) => format!(
            "{:.1} deg (the handle is not in view: {axis:.1} deg of the axis, NOCS's rule)",
            errors.rotation_deg
        ),
        None => format!("{:.1} deg", errors.rotation_deg),
    };
    report.done(
        "pose+latent",
        t,
        format!(
            "size {:.3} m (true {:.3}), translation error {:.1} mm, rotation error {rotation}, \
             residual {:.2} mm",
            est.scale,
            object.size,
            errors.translation_m * 1e3,
            pose.residual * 1e3
        ),
    );

    // Transfer (and the reconstruction it extracts).
    let idx = assets.candidate_indices(cfg.grasps.candidates, seed);
    let resolution = crate::transfer::pipeline::EstimateOptions::default().resolution;
    let (transferred, field, solid) =
        match assets.transfer(&idx, &pose.latent, est.scale, resolution) {
            Ok(stage) => {
                let tr = stage.transferred;
                report.timed(
                    "surface",
                    stage.surface_ms,
                    format!("decoder surface at {resolution}^3"),
                );
                report.timed(
                    "transfer",
                    stage.transfer_ms,
                    format!(
                        "{} of {} source grasps transferred ({} dropped)",
                        tr.grasps.len(),
                        idx.len(),
                        tr.dropped.total()
                    ),
                );
                (tr, stage.field, stage.solid)
            }
            Err(e) => {
                report.failed("transfer", None, e.to_string());
                return Ok(());
            }
        };
    if transferred.grasps.is_empty() {
        report.failed("transfer", None, "every transferred grasp was degenerate");
        return Ok(());
    }
    let decoder = assets.decoder(&pose.latent).map_err(|e| anyhow::anyhow!("{e}"))?;
    let recon =
        extract_surface(&decoder, 64).map(|m| m.map_vertices(|v| v.map(|c| c * est.scale))).ok();

    // Refinement and selection.
    let t = Instant::now();
    let refine_cfg = cfg.refine_config(seed);
    let mut session: Option<link::LinkSession> = None;
    let refined = match cfg.link.mode {
        LinkMode::InProcess => {
            match assets.refine(&transferred.grasps, &pose.latent, est.scale, &refine_cfg) {
                Ok(r) => r,
                Err(e) => {
                    report.failed("refine", Some(t), e.to_string());
                    return Ok(());
                }
            }
        }
        LinkMode::Pty => {
            let model = cfg.onboard_model(args.category.name());
            let started = link::RunnerCommand::this_executable().and_then(|r| {
                let settings = link::LinkSettings {
                    answer_timeout: std::time::Duration::from_millis(cfg.link.timeout_ms),
                    heartbeat: std::time::Duration::from_millis(cfg.link.heartbeat_ms),
                };
                link::LinkSession::start(&r, &model, args.category, seed, settings)
            });
            let mut s = match started {
                Ok(s) => s,
                Err(e) => {
                    report.failed("refine", Some(t), super::error_report(&e));
                    return Ok(());
                }
            };
            let runner = transgrasp_onboard::service::ServiceConfig::DEFAULT.refine;
            if (RefineConfig { seed: runner.seed, ..refine_cfg }) != runner {
                report.notes.push(
                    "the configuration's [refine] settings differ from the runner's built-in \
                     ones (ServiceConfig::DEFAULT); the runner refined with its own"
                        .into(),
                );
            }
            let started_ms = t.elapsed().as_secs_f64() * 1e3;
            match s.refine(args.category, &transferred.grasps, &pose.latent, est.scale) {
                Ok(r) => {
                    report.notes.push(format!(
                        "link: runner `transgrasp onboard` on {} (arm on {}), started and \
                         answered hello in {started_ms:.0} ms; {} batches refined",
                        s.link_path(),
                        s.bus_path(),
                        r.len().div_ceil(transgrasp_protocol::types::MAX_GRASPS_PER_BATCH)
                    ));
                    session = Some(s);
                    r
                }
                Err(e) => {
                    report.failed("refine", Some(t), super::error_report(&e));
                    return Ok(());
                }
            }
        }
        LinkMode::Serial => {
            report.unavailable(
                "refine",
                "link.mode = \"serial\": the demo simulates the arm and the physics of the \
                 object, so it runs the onboard runner itself, on a pseudo-terminal (link.mode = \
                 \"pty\", the default) or in this process (--in-process); a runner on an arm \
                 computer's serial port is reached with `transgrasp::link::LinkClient`",
            );
            return Ok(());
        }
    };
    let check = SceneCheck::new(table, &[]).with_object(&object_points);
    let mut ranked = assets.candidates(
        &refined,
        &transferred.source_index,
        &est,
        &decoder,
        Some(&field),
        &check,
    );
    crate::transfer::pipeline::set_observed_gaps(&mut ranked, &object_points);
    let selection = crate::transfer::pipeline::Selection {
        max_moment: cfg.grasps.max_moment_nm,
        density_kg_m3: cfg.grasps.density_kg_m3,
        ..crate::transfer::pipeline::Selection::default()
    };
    crate::transfer::pipeline::set_levers(&mut ranked, solid.as_ref(), selection.density_kg_m3);
    rank(&mut ranked, &refine_cfg, &selection);
    let valid = ranked.iter().filter(|g| g.refined.is_valid()).count();
    let chosen_by_rule = select_grasp(&refined, &refine_cfg.weights);
    let count = |f: fn(&SceneVerdict) -> bool| ranked.iter().filter(|g| f(&g.scene)).count();
    let rejected = format!(
        "{} rejected by the scene ({} through the table, {} through observed object points)",
        count(|v| *v != SceneVerdict::Clear),
        count(|v| matches!(v, SceneVerdict::BelowTable(_))),
        count(|v| matches!(v, SceneVerdict::HitsObject(_))),
    );
    let detail = if session.is_some() {
        format!(
            "{} grasps x {} steps (quantized, on the onboard runner over the link): {valid} \
             valid; {rejected}",
            refined.len(),
            transgrasp_onboard::service::ServiceConfig::DEFAULT.refine.steps,
        )
    } else {
        let improved =
            refined.iter().filter(|r| r.is_valid() && r.loss.total < r.initial_loss.total).count();
        format!(
            "{} grasps x {} steps ({}, in process): {valid} valid, {improved} lowered their loss; \
             {rejected}",
            refined.len(),
            refine_cfg.steps,
            if assets.refines_quantized() { "quantized" } else { "float" },
        )
    };
    report.done("refine", t, detail);
    if chosen_by_rule.is_none() || valid == 0 {
        report.failed("refine", None, "no valid grasp after refinement");
        return Ok(());
    }
    let top: Vec<&RankedGrasp> =
        ranked.iter().filter(|g| g.refined.is_valid()).take(cfg.grasps.top).collect();

    // Outputs: grasps file, pictures, scene.
    let mut header = GraspsHeader::new(Frame::Camera, gripper_name);
    header.object = Some(ObjectIdentity {
        category: Some(args.category.name().to_string()),
        name: Some(object.name.clone()),
        mesh: Some("object.obj".into()),
        ..ObjectIdentity::default()
    });
    header.source =
        Some(format!("transgrasp demo --category {} --seed {seed}", args.category.name()));
    header.seed = Some(seed);
    let records: Vec<GraspRecord> = top
        .iter()
        .enumerate()
        .filter_map(|(rank, g)| {
            let mut rec = GraspRecord::from_points(&g.camera).ok()?;
            rec.loss = Some(f64::from(g.refined.loss.total));
            rec.rank = Some(rank as u32);
            Some(rec)
        })
        .collect();
    let grasps_path = args.out.join("grasps.json");
    GraspsFile::new(header, records).write(&grasps_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    report.files.push(grasps_path);

    let t = Instant::now();
    let cloud_obj: Vec<[f32; 3]> = object_points
        .iter()
        .map(|p| {
            let q = est.camera_to_object(&Vector3::new(p[0], p[1], p[2]));
            [q.x, q.y, q.z]
        })
        .collect();
    let top_poses: Vec<GraspPose> = top.iter().filter_map(|g| g.object.to_pose().ok()).collect();
    let view_dir = picture_view(&est);
    let title = format!(
        "{} {} - top {} grasps (seed {seed})",
        args.category.name(),
        object.name,
        top_poses.len()
    );
    let scene = viz::scene_figure(
        recon.as_ref().map(|m| (m, "reconstruction")),
        &cloud_obj,
        &top_poses,
        gripper,
        &view_dir,
        &title,
        900,
        700,
    )?;
    let scene_png = args.out.join("scene.png");
    viz::save_png(&scene, &scene_png)?;
    report.files.push(scene_png);
    // Before / after of the same grasps: the top ones, and their transferred starting points.
    let shown: Vec<usize> = top.iter().map(|g| g.source_index).collect();
    let mut before = Vec::new();
    let mut after = Vec::new();
    for (k, &si) in transferred.source_index.iter().enumerate() {
        if shown.contains(&si)
            && let (Ok(b), Some(a)) = (transferred.grasps[k].to_pose(), refined[k].pose)
        {
            before.push(b);
            after.push(a);
        }
    }
    let fig = viz::refinement_figure(
        recon.as_ref(),
        &cloud_obj,
        &before,
        &after,
        gripper,
        &view_dir,
        &format!("{} - refinement ({} steps)", object.name, refine_cfg.steps),
        1400,
        700,
    )?;
    let refine_png = args.out.join("refinement.png");
    viz::save_png(&fig, &refine_png)?;
    report.files.push(refine_png);
    let mut gl = GltfScene::new();
    if let Some(m) = &recon {
        gl.add_mesh("reconstruction", m, viz::MESH_COLOUR);
    }
    gl.add_points("partial cloud", &cloud_obj, viz::CLOUD_COLOUR);
    for (i, p) in top_poses.iter().enumerate() {
        gl.add_gripper(
            &format!("grasp rank {}", i + 1),
            gripper,
            p,
            viz::rank_colour(i, top_poses.len()),
        );
    }
    let gltf_path = args.out.join("scene.gltf");
    gl.write(&gltf_path)?;
    report.files.push(gltf_path);
    report
        .notes
        .push(format!("pictures and scene written in {:.0} ms", t.elapsed().as_secs_f64() * 1e3));

    // Execution on the true object.
    let t = Instant::now();
    let chosen = top[0];
    report.notes.push(format!(
        "selected: closing {:.1} mm wide, source label score {:.2}, {:.1} mm from the \
         reconstruction's centre of mass ({:.2} N m of gravity moment at {:.0} kg/m^3, limit \
         {:.2})",
        chosen.object.width() * 1e3,
        chosen.source_score,
        chosen.lever * 1e3,
        chosen.moment,
        selection.density_kg_m3,
        selection.max_moment,
    ));
    let in_truth = camera_to_true_object(&chosen.camera, &truth);
    let Ok(pose_truth) = in_truth.to_pose() else {
        report.failed("physics", Some(t), "the chosen grasp is degenerate in the object frame");
        return Ok(());
    };
    let protocol =
        Protocol::from_name(cfg.trial.protocol.name()).map_err(|e| anyhow::anyhow!("{e}"))?;
    let cache = default_cache_dir()
        .map_or_else(DecompositionCache::in_memory, DecompositionCache::with_dir);
    let mesh = ObjectMesh::new(object.mesh.vertices.clone(), object.mesh.triangles.clone())
        .map_err(|e| anyhow::anyhow!("the object cannot be simulated: {e}"))?;
    let prepared_obj = PreparedObject::new(mesh, &VhacdSettings::default(), &cache)
        .map_err(|e| anyhow::anyhow!("the object cannot be simulated: {e}"))?;
    let contact = match PhysicsContact::from_trial(
        &prepared_obj,
        gripper,
        &sim_pose(&pose_truth),
        &protocol,
        &TrialSettings::default(),
        seed,
    ) {
        Ok(c) => c,
        Err(e) => {
            report.done("physics", t, format!("{} protocol: not simulated: {e}", protocol.name()));
            report.verdict = Some(false);
            report.notes.push(format!("verdict: NOT HELD ({e})"));
            return Ok(());
        }
    };
    let outcome = *contact.outcome();
    report.done(
        "physics",
        t,
        format!(
            "{} protocol: {} after {:.2} s simulated (displacement {:.1} mm, closed at {:.1} mm)",
            protocol.name(),
            outcome.reason,
            outcome.simulated_time_s,
            outcome.displacement_m * 1e3,
            outcome.contact.closed_opening_m * 1e3
        ),
    );
    let t = Instant::now();
    let held_in_physics = contact.held();
    let mm = |w: &[f32]| w.iter().map(|w| format!("{w:.1}")).collect::<Vec<_>>().join(" / ");
    let detected = if let Some(s) = session.as_mut() {
        let Some(index) = transferred.source_index.iter().position(|&i| i == chosen.source_index)
        else {
            report.failed("execute", Some(t), "the chosen grasp is not among the refined ones");
            return Ok(());
        };
        let exec = match s.execute(index, Box::new(contact)) {
            Ok(e) => e,
            Err(e) => {
                report.failed("execute", Some(t), super::error_report(&e));
                return Ok(());
            }
        };
        report.done(
            "execute",
            t,
            format!(
                "onboard runner over the link, its driver on the simulated JACO serial bus (pty): \
                 {:?} {:.0} ms after the command, fingers at {} mm{}",
                exec.state,
                exec.ms,
                mm(&exec.finger_widths_mm),
                if exec.faults.is_empty() {
                    String::new()
                } else {
                    format!(", faults {}", exec.faults.join(", "))
                }
            ),
        );
        exec.object_detected
    } else {
        let exec = drive_fingers(contact, pose_truth.width, seed)?;
        report.done(
            "execute",
            t,
            format!(
                "in-process driver over the simulated JACO serial bus: {:?} after {:.0} ms \
                 simulated, fingers at {} mm",
                exec.state,
                exec.sim_ms,
                mm(&exec.finger_widths_mm)
            ),
        );
        exec.state == State::ObjectDetected
    };
    let held = detected && held_in_physics;
    report.verdict = Some(held);
    report.notes.push(format!(
        "verdict: {} (driver {}, physics {})",
        if held { "HELD" } else { "NOT HELD" },
        if detected { "detected the object" } else { "did not detect the object" },
        if held_in_physics { "held it" } else { "did not hold it" }
    ));
    Ok(())
}

/// A viewpoint for the pictures: from the camera's side of the object, a little higher.
fn picture_view(est: &crate::pose::ObjectPose) -> ViewDir {
    // The estimated object frame is z up; look from the real camera's azimuth.
    let eye_cam = -est.translation;
    let e = est.rotation.transpose() * eye_cam;
    let az = e.y.atan2(e.x).to_degrees();
    ViewDir::orbit(az + 25.0, 30.0)
}

/// `link.mode`'s name in the configuration file.
fn link_mode_name(mode: LinkMode) -> &'static str {
    match mode {
        LinkMode::Pty => "pty",
        LinkMode::Serial => "serial",
        LinkMode::InProcess => "in-process",
    }
}

fn print_report(
    args: &Args,
    cfg: &PipelineConfig,
    report: &Report,
    skipped: &[&str],
    total_ms: f64,
) -> anyhow::Result<()> {
    if args.json {
        let stages: Vec<serde_json::Value> = report
            .rows
            .iter()
            .map(|r| {
                let (status, why) = match &r.status {
                    StageStatus::Done => ("done", None),
                    StageStatus::NotAvailable(w) => ("not_available", Some(w.clone())),
                    StageStatus::Failed(w) => ("failed", Some(w.clone())),
                };
                serde_json::json!({ "stage": r.name, "ms": r.ms, "status": status, "reason": why, "detail": r.detail })
            })
            .collect();
        let summary = serde_json::json!({
            "category": args.category.name(),
            "seed": args.seed,
            "link": link_mode_name(cfg.link.mode),
            "stages": stages,
            "not_run": skipped,
            "held": report.verdict,
            "total_ms": total_ms,
            "files": report.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "notes": report.notes,
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "transgrasp demo: {} (seed {}), refinement {}",
        args.category.name(),
        args.seed,
        match cfg.link.mode {
            LinkMode::Pty => "on the onboard runner over a pty link",
            LinkMode::Serial => "on a runner over a serial link",
            LinkMode::InProcess => "in process",
        }
    );
    println!("  {:<12} {:>10}  result", "stage", "time (ms)");
    for r in &report.rows {
        let ms = r.ms.map_or("-".to_string(), |m| format!("{m:.1}"));
        let text = match &r.status {
            StageStatus::Done => r.detail.clone(),
            StageStatus::NotAvailable(w) => format!("NOT AVAILABLE: {w}"),
            StageStatus::Failed(w) => format!("FAILED: {w}"),
        };
        println!("  {:<12} {:>10}  {}", r.name, ms, text);
    }
    for s in skipped {
        println!("  {s:<12} {:>10}  not run (an earlier stage stopped the demo)", "-");
    }
    println!("  {:<12} {:>10.1}", "total", total_ms);
    for n in &report.notes {
        println!("note: {n}");
    }
    for f in &report.files {
        println!("wrote {}", f.display());
    }
    Ok(())
}
