//! `transgrasp trial --mesh M --grasps G.json [--protocol reference|lift-shake] [--pose POSE.json]
//! [--seed S] [--gripper G] [--up z|y] [--exact] [--collider auto|convex|mesh] [--json]`: physics
//! trials of a grasps file. The object collides through its convex decomposition, or through its
//! mesh where the decomposition fills a cavity (`auto`, [`transgrasp_sim::PreparedObject::new`]);
//! the report names the collider and the decomposition's overfill.
//!
//! The mesh is read and cleaned and rotated by `--up`, not re-centred (see
//! [`crate::label::load_object_mesh`]): object-frame grasps are in the mesh file's coordinates,
//! as `transgrasp label` writes them; labels that `label --source FILE` made on the scan placed
//! in its category's canonical frame (`object.placed_from`) are moved back into FILE's
//! coordinates when `--mesh` is FILE itself (the same SHA-256). Camera-frame grasps (header
//! `frame: camera`, as `transgrasp estimate` writes them) need `--pose`: the view JSON
//! `transgrasp render` wrote (its `object_to_camera`, which maps render's bounding-box-centred
//! object frame to the camera), and are mapped back into the object frame before the trials. The gripper is the file's
//! (`header.gripper`) unless `--gripper` names another. Each grasp runs one trial seeded by
//! `trial_seed(S, index)` (rayon, thread-count independent); the command prints each outcome and
//! the success rate, or with `--json` one object with `trials`, `successes`, `success_rate`
//! (in [0, 1]) and the per-grasp `outcomes`. It exits 0 when the trials ran, whatever their
//! outcome, and 2 on bad input.

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;
use transgrasp_onboard::Vec3;
use transgrasp_onboard::grasp::{GraspPose, Mat3};
use transgrasp_sim::decompose::default_cache_dir;
use transgrasp_sim::{
    DecompositionCache, ObjectCollider, PreparedObject, Protocol, TrialOutcome, TrialSettings,
    VhacdSettings, run_batch,
};

use super::BadInput;
use crate::grasps_file::{Frame, GraspsFile, SourcePlacement};
use crate::label::{load_object_mesh, to_sim_pose};
use crate::mesh::UpAxis;
use crate::render::CameraPose;

/// Arguments of `transgrasp trial`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The object mesh (.obj, .stl, .ply), closed.
    #[arg(long)]
    pub mesh: PathBuf,
    /// The grasps file (transgrasp-grasps JSON).
    #[arg(long)]
    pub grasps: PathBuf,
    /// Protocol: reference (the paper's: 0.98 N load for 15 s) or lift-shake (gravity on
    /// ceramic, lift 0.2 m and shake).
    #[arg(long, default_value = "reference", value_parser = ["reference", "lift-shake"])]
    pub protocol: String,
    /// The view JSON of `transgrasp render` (object -> camera pose), for camera-frame grasps.
    #[arg(long)]
    pub pose: Option<PathBuf>,
    /// Seed of the trials' pose jitter.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gripper preset or TOML file (default: the grasps file's `header.gripper`).
    #[arg(long)]
    pub gripper: Option<String>,
    /// Up axis of the mesh file: z or y.
    #[arg(long, default_value = "z", value_parser = ["z", "y"])]
    pub up: String,
    /// No pose jitter: replay every grasp exactly.
    #[arg(long)]
    pub exact: bool,
    /// Run every trial to the protocol's end: no early exit once the result is settled.
    #[arg(long)]
    pub full_length: bool,
    /// rapier's CCD substeps per step (default 0: no CCD sweeps; 1 is rapier's default).
    #[arg(long)]
    pub ccd_substeps: Option<usize>,
    /// Stabilization iterations per solver iteration (default 4; 1 is rapier's default).
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..))]
    pub stabilization_iterations: Option<u16>,
    /// What the physics collides the object through: auto (the mesh when the convex
    /// decomposition fills a cavity, as in a bowl; else the decomposition), convex or mesh.
    #[arg(long, default_value = "auto", value_parser = ["auto", "convex", "mesh"])]
    pub collider: String,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct GraspResult {
    index: usize,
    #[serde(flatten)]
    outcome: TrialOutcome,
}

#[derive(Debug, Serialize)]
struct Report {
    mesh: String,
    grasps_file: String,
    gripper: String,
    protocol: String,
    seed: u64,
    frame: Frame,
    collider: ObjectCollider,
    convex_overfill: f32,
    trials: usize,
    successes: usize,
    success_rate: f64,
    elapsed_s: f64,
    trials_per_s: f64,
    outcomes: Vec<GraspResult>,
}

fn read_camera_pose(path: &PathBuf) -> anyhow::Result<CameraPose> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        BadInput(format!(
            "cannot read --pose {}: {e}; pass a view JSON of transgrasp render",
            path.display()
        ))
    })?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| BadInput(format!("--pose {}: not JSON: {e}", path.display())))?;
    let pose = value.get("object_to_camera").ok_or_else(|| {
        BadInput(format!(
            "--pose {}: no `object_to_camera` key; pass the view_NNN.json that transgrasp render \
             wrote beside the cloud",
            path.display()
        ))
    })?;
    let pose: CameraPose = serde_json::from_value(pose.clone()).map_err(|e| {
        BadInput(format!("--pose {}: `object_to_camera` is malformed: {e}", path.display()))
    })?;
    let r = nalgebra::Matrix3::from_fn(|i, j| f64::from(pose.rotation[i][j]));
    let orth = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    let finite = pose.translation.iter().all(|v| v.is_finite());
    if !finite || orth > 1e-3 || (r.determinant() - 1.0).abs() > 1e-3 {
        return Err(BadInput(format!(
            "--pose {}: `object_to_camera` is not a finite rigid transform",
            path.display()
        ))
        .into());
    }
    Ok(pose)
}

/// Maps a camera-frame grasp into the mesh's object frame: `p_render = R^T (p_cam - t)`, then
/// `p_mesh = p_render - shift` (render centres the bounding box, the trial does not).
fn camera_to_object(g: &GraspPose, pose: &CameraPose, shift: [f32; 3]) -> GraspPose {
    let r = Mat3::from_fn(|i, j| pose.rotation[i][j]);
    let t = Vec3::new(pose.translation[0], pose.translation[1], pose.translation[2]);
    let rt = r.transpose();
    GraspPose {
        rotation: rt * g.rotation,
        translation: rt * (g.translation - t) - Vec3::new(shift[0], shift[1], shift[2]),
        width: g.width,
    }
}

/// A grasp in the frame a mesh file was placed in (`p_placed = R p_file + t`, the grasps file's
/// `object.placed_from`) in the file's own coordinates.
fn placed_to_file(g: &GraspPose, placed: &SourcePlacement) -> GraspPose {
    let r = Mat3::from_fn(|i, j| placed.rotation[i][j] as f32);
    let t = Vec3::from_fn(|i, _| placed.translation[i] as f32);
    let rt = r.transpose();
    GraspPose { rotation: rt * g.rotation, translation: rt * (g.translation - t), width: g.width }
}

/// Runs `transgrasp trial`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let up = if args.up == "y" { UpAxis::Y } else { UpAxis::Z };
    let (mesh, frame) = load_object_mesh(&args.mesh, up).map_err(BadInput)?;
    let file = GraspsFile::read(&args.grasps).map_err(|e| BadInput(e.to_string()))?;
    if file.grasps.is_empty() {
        return Err(
            BadInput(format!("{}: the file has no grasp to try", args.grasps.display())).into()
        );
    }
    let camera = match (file.header.frame, &args.pose) {
        (Frame::Camera, Some(p)) => Some(read_camera_pose(p)?),
        (Frame::Camera, None) => {
            return Err(BadInput(format!(
                "{}: the grasps are in the camera frame: pass --pose with the view JSON of \
                 transgrasp render that gives the object -> camera pose",
                args.grasps.display()
            ))
            .into());
        }
        (Frame::Object, Some(_)) => {
            return Err(BadInput(format!(
                "{}: the grasps are already in the object frame: drop --pose",
                args.grasps.display()
            ))
            .into());
        }
        (Frame::Object, None) => None,
    };
    let gripper_name = args.gripper.clone().unwrap_or_else(|| file.header.gripper.clone());
    let gripper = crate::gripper::load(&gripper_name).map_err(|e| {
        BadInput(format!(
            "{e} (the gripper came from {})",
            if args.gripper.is_some() {
                "--gripper".to_string()
            } else {
                format!("header.gripper of {}", args.grasps.display())
            }
        ))
    })?;
    let protocol = Protocol::from_name(&args.protocol).map_err(|e| BadInput(e.to_string()))?;
    let mut settings = if args.exact { TrialSettings::exact() } else { TrialSettings::default() };
    settings.early_exit = !args.full_length;
    if let Some(n) = args.ccd_substeps {
        settings.physics.ccd_substeps = n;
    }
    if let Some(n) = args.stabilization_iterations {
        settings.physics.stabilization_iterations = usize::from(n);
    }

    // Labels of a scan that `transgrasp label` placed in its category's canonical frame, tried
    // on the scan's own file: moved back into the file's coordinates.
    // (The mesh file is hashed only when the grasps name a placement.)
    let placed = file
        .header
        .object
        .as_ref()
        .and_then(|o| o.placed_from.as_ref())
        .filter(|_| file.header.frame == Frame::Object && up == UpAxis::Z)
        .filter(|p| {
            std::fs::read(&args.mesh).is_ok_and(|b| super::label::sha256_hex(&b) == p.file_sha256)
        });
    if let Some(p) = placed {
        eprintln!(
            "{}: the grasps are in the canonical frame {} was placed in ({}); moved back into \
             the file's coordinates",
            args.grasps.display(),
            args.mesh.display(),
            p.how
        );
    }
    let grasps: Vec<transgrasp_sim::GraspPose> = file
        .grasps
        .iter()
        .map(|rec| {
            let pose = rec.to_pose();
            let pose = match (&camera, placed) {
                (Some(c), _) => camera_to_object(&pose, c, frame.translation),
                (None, Some(p)) => placed_to_file(&pose, p),
                (None, None) => pose,
            };
            to_sim_pose(&pose)
        })
        .collect();
    for (i, g) in grasps.iter().enumerate() {
        g.validate().map_err(|e| BadInput(format!("{}: grasp {i}: {e}", args.grasps.display())))?;
    }

    let cache = match default_cache_dir() {
        Some(dir) => DecompositionCache::with_dir(dir),
        None => DecompositionCache::in_memory(),
    };
    let mut object = PreparedObject::new(mesh, &VhacdSettings::default(), &cache)
        .map_err(|e| BadInput(format!("{}: {e}", args.mesh.display())))?;
    if let Some(collider) = ObjectCollider::from_name(&args.collider) {
        object = object.with_collider(collider);
    }
    let started = Instant::now();
    let results = run_batch(&object, &gripper.geometry, &grasps, &protocol, &settings, args.seed);
    let elapsed = started.elapsed().as_secs_f64();
    let mut outcomes = Vec::with_capacity(results.len());
    for (index, r) in results.into_iter().enumerate() {
        let outcome =
            r.map_err(|e| BadInput(format!("{}: grasp {index}: {e}", args.grasps.display())))?;
        outcomes.push(GraspResult { index, outcome });
    }
    let trials = outcomes.len();
    let successes = outcomes.iter().filter(|o| o.outcome.success).count();
    let report = Report {
        mesh: args.mesh.display().to_string(),
        grasps_file: args.grasps.display().to_string(),
        gripper: gripper.name.clone(),
        protocol: protocol.name().to_string(),
        seed: args.seed,
        frame: file.header.frame,
        collider: object.collider(),
        convex_overfill: object.convex_overfill(),
        trials,
        successes,
        success_rate: successes as f64 / trials as f64,
        elapsed_s: elapsed,
        trials_per_s: trials as f64 / elapsed.max(1e-9),
        outcomes,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    for o in &report.outcomes {
        println!(
            "grasp {:4}: {:<17} displacement {:.4} m, closed at {:.4} m, {:.2} s simulated",
            o.index,
            o.outcome.reason.name(),
            o.outcome.displacement_m,
            o.outcome.contact.closed_opening_m,
            o.outcome.simulated_time_s
        );
    }
    println!(
        "{} protocol, gripper {}, seed {}, {} collider (convex overfill {:.3}): {}/{} held, \
         success rate {:.4} ({:.1} trials/s)",
        report.protocol,
        report.gripper,
        report.seed,
        report.collider.name(),
        report.convex_overfill,
        successes,
        trials,
        report.success_rate,
        report.trials_per_s
    );
    Ok(())
}
