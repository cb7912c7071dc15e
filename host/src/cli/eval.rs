//! `transgrasp eval --category mug|bottle|bowl|all [--objects N] [--seed S] [--json F]
//! [--meshes DIR]`: the paper's tables measured on this system, with physics trials.
//!
//! Objects: the held-out test objects of each category's model (base shapes its training
//! never saw, one instance each, the augmentation variants in turn:
//! [`crate::shapes::dataset::test_objects`]), or with `--meshes DIR` every mesh in
//! `DIR/<category>/` (e.g. the real scans in `shared/meshes/real`). Per object one partial view
//! is rendered (the paper's 192 x 192, 20 degree camera, placement as in training) with the
//! table in the cloud.
//!
//! - **Table 1** (ground-truth pose and size; the code from the Shape Encoder on the cloud put
//!   into shape space with the true pose): direct mapping, direct mapping + refine, transfer,
//!   transfer + refine, each on the same `--candidates` source grasps; the refine step is the
//!   onboard refinement on the quantized decoder (`<onboard>/<category>.tgq`; the float decoder
//!   when it is missing, said in the output). Rate: Eq. 6, the mean over objects of successes
//!   over grasps tried (a refined grasp that turned invalid is tried unrefined; an object with
//!   no grasp left counts 0).
//! - **Table 2** (estimated pose from the cloud with the table, `--table auto`): the one grasp
//!   selected among the candidates, mapped to the true object through the true pose and
//!   tried; the rate is the share of objects whose selected grasp holds.
//! - Pose metrics (NOCS style) and the per-stage times of the estimate.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;
use serde::Serialize;
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::{
    DecompositionCache, GraspPose as SimGrasp, ObjectMesh, ObjectTally, PreparedObject, Protocol,
    TrialReason, TrialSettings, VhacdSettings, run_batch, transfer_success_rate,
};

use super::BadInput;
use crate::mesh::{TriMesh, UpAxis, clean_mesh, load_mesh, to_object_frame};
use crate::nn::data::{spec, test_plan_shapes};
use crate::pose::ObjectPose;
use crate::pose::metrics::{PoseErrors, PoseSummary, handle_seen, pose_errors, symmetric_about_z};
use crate::pose::scene::grasp_to_object;
use crate::render::{Intrinsics, NoiseModel, RenderOptions, Renderer};
use crate::shapes::Category;
use crate::shapes::dataset::{build, test_objects};
use crate::transfer::pipeline::{
    CategoryAssets, EstimateOptions, PipelineError, UpPrior, estimate,
};
use crate::transfer::{TransferOptions, direct_mapping};

/// Arguments of `transgrasp eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// mug, bottle, bowl or all (all skips, and names, a category whose model or labels are
    /// missing).
    #[arg(long, default_value = "all")]
    pub category: String,
    /// Objects per category (generated test shapes; with --meshes, at most this many meshes).
    #[arg(long, default_value_t = 10)]
    pub objects: usize,
    /// Seed of the views, candidate choice and trials.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Evaluate on the meshes in DIR/CATEGORY/ (OBJ, STL, PLY; z up, metres) instead.
    #[arg(long)]
    pub meshes: Option<PathBuf>,
    /// With --meshes, the frame a mesh's "true" pose is taken in: fit (the category's
    /// canonical frame, fitted to the whole mesh: a mug's body centred, its handle along +x,
    /// as the model's shapes are, `pose::fit_canonical_frame`; bottles and bowls keep their
    /// bounding box's, which is theirs) or file (the mesh's bounding box, as until 2026-12-23,
    /// which puts a mug's origin between its body and its handle).
    #[arg(long, value_enum, default_value_t = super::MeshFrame::Fit)]
    pub mesh_frame: super::MeshFrame,
    /// Source grasps per object (Table 1 tries each, Table 2 selects one of them).
    #[arg(long, default_value_t = 100)]
    pub candidates: usize,
    /// Where the models, labels, quantized decoders and gripper come from.
    #[command(flatten)]
    pub assets: super::AssetArgs,
    /// Physics protocol: reference or lift-shake.
    #[arg(long, default_value = "reference")]
    pub protocol: String,
    /// Depth noise of the rendered views: none or realsense.
    #[arg(long, default_value = "none", value_parser = ["none", "realsense"])]
    pub noise: String,
    /// With `--noise realsense`: the probability that a pixel on a depth edge takes a mixed
    /// depth between the two surfaces (a flying pixel), 0 to 1.
    #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
    pub flying_pixels: f32,
    /// Camera distance range from the object's centre (m), LO,HI, drawn uniformly per view.
    #[arg(long, default_value = "0.6,1.1", value_parser = parse_distance_range)]
    pub distance: [f32; 2],
    /// Keep the object's stray points (flying pixels) instead of dropping them before the
    /// pose fit (to measure what the filter buys).
    #[arg(long)]
    pub keep_stray: bool,
    /// Keep the object points' ranges as measured instead of smoothing each along its view
    /// ray to its neighbourhood's median (to measure what the smoothing buys).
    #[arg(long)]
    pub no_smooth: bool,
    /// Up prior of Table 2: table (RANSAC on the rendered table), gravity (the true one) or none.
    #[arg(long, default_value = "table", value_parser = ["table", "gravity", "none"])]
    pub prior: String,
    /// Surface-extraction resolution of the transfer.
    #[arg(long, default_value_t = 40)]
    pub resolution: usize,
    /// Cells along the longest side of generated meshes for physics.
    #[arg(long, default_value_t = 64)]
    pub mesh_resolution: usize,
    /// The generated test objects are those of a dataset plan with this many training shapes
    /// (default: the model's own). Models trained on different counts have different test
    /// splits; this puts two models on the same objects. It must be at least the model's
    /// count, so that no test object is one of its training shapes.
    #[arg(long)]
    pub plan_shapes: Option<usize>,
    /// Refinement settings from this file's `[refine]` section (the demo's config format, e.g.
    /// `collision = "sum"`); default: the paper's (the onboard defaults).
    #[arg(long)]
    pub refine_config: Option<PathBuf>,
    /// Clearance (m) the selection asks of the open gripper against the reconstruction.
    #[arg(long, default_value_t = crate::transfer::pipeline::MIN_OPEN_CLEARANCE_M)]
    pub min_clearance: f32,
    /// Grasps whose contacts both lie within this distance (m) of the observed cloud rank
    /// first in Table 2's selection; 0 turns the observed class off.
    #[arg(long, default_value_t = crate::transfer::pipeline::MAX_OBSERVED_GAP_M)]
    pub max_observed_gap: f32,
    /// Clear grasps whose gravity moment about their closing line is within this (N m, the
    /// reconstruction as a solid of `--density`) rank first in Table 2's selection; `inf`
    /// turns that tier off.
    #[arg(long, default_value_t = crate::transfer::pipeline::MAX_MOMENT_NM)]
    pub max_moment: f32,
    /// Density (kg/m^3) the selection weighs the reconstruction with (the trials' ceramic by
    /// default; `--protocol lift-shake` simulates that density).
    #[arg(long, default_value_t = crate::transfer::pipeline::ASSUMED_DENSITY_KG_M3)]
    pub density: f32,
    /// Order of the clear grasps in Table 2's selection: robust (the source label's robustness
    /// score, then the onboard rule), onboard (the onboard rule) or clearance (the most
    /// clearance from the reconstruction first).
    #[arg(long, default_value = "robust", value_parser = ["robust", "onboard", "clearance"])]
    pub select: String,
    /// Skip Table 1 (its trials are most of the time): pose metrics, timings and Table 2 only.
    #[arg(long)]
    pub skip_table1: bool,
    /// Only the pose metrics and timings of the estimate: no physics trials (no Table 1, and
    /// Table 2 is not tried). Seconds per object instead of minutes.
    #[arg(long)]
    pub pose_only: bool,
    /// Table 2 also tries every ranked grasp of the estimate on the true object and writes each
    /// one's selection features (rank, losses, clearance, geometry) with its outcome into the
    /// `--json` output (`selection_study`): the data that a selection rule is judged on.
    #[arg(long)]
    pub study_selection: bool,
    /// Snap every transferred pair antipodal onto the continuous reconstruction
    /// (`transfer::snap_antipodal`; off by default, measured worse after refinement).
    #[arg(long)]
    pub snap: bool,
    /// How the quantized decoder's dense layers multiply: fixed (int16 activations in the
    /// value layers, the default) or float (f32 activations); `onboard::quant::Arithmetic`.
    #[arg(long, default_value = "fixed", value_parser = ["fixed", "float"])]
    pub decoder_arithmetic: String,
    /// The closing direction of each transferred pair: template (the template pair's
    /// direction through the matched points' midpoint, `TransferOptions::keep_closing_direction`,
    /// the default) or matched (the line through the two matched points, the paper's).
    #[arg(long, default_value = "template", value_parser = ["template", "matched"])]
    pub closing_direction: String,
    /// Clearance (m) the transfer backs the palm off the reconstruction by; 0 keeps the
    /// source's depth (the paper's).
    #[arg(long, default_value_t = 0.005)]
    pub palm_clearance: f32,
}

/// One ranked grasp of a Table-2 estimate, tried on the true object (`--study-selection`).
#[derive(Debug, Clone, Serialize)]
struct StudyRow {
    rank: usize,
    valid: bool,
    scene_clear: bool,
    clearance: f32,
    anti: f32,
    touch: f32,
    collision: f32,
    reg: f32,
    total: f32,
    initial_total: f32,
    source_index: usize,
    source_score: f32,
    /// Distance of the farther contact from the observed cloud (m).
    observed_gap: f32,
    /// Distance (m) of the closing line from the reconstruction's centre of mass.
    lever: f32,
    /// The reconstruction's weight (a solid of `--density`) times `lever` (N m).
    moment: f32,
    /// The grasp in the estimated object frame (m): p1, p2, approach, depth.
    p1: [f32; 3],
    p2: [f32; 3],
    approach: [f32; 3],
    depth: f32,
    /// The estimated object size (m).
    size: f32,
    success: bool,
    reason: &'static str,
}

/// One evaluated object.
#[derive(Debug, Clone, Serialize)]
struct ObjectResult {
    category: String,
    name: String,
    table1: BTreeMap<&'static str, (usize, usize)>,
    /// Trial outcomes of Table 1 per method, by reason (held, dropped, initial-collision...).
    table1_reasons: BTreeMap<&'static str, BTreeMap<&'static str, usize>>,
    /// Transfer + refine: the source label of every grasp that failed, with the reason (which
    /// labels a shape defeats).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    table1_failed_labels: Vec<(usize, &'static str)>,
    table2_success: Option<bool>,
    /// The selected grasp's trial outcome (held, dropped, initial-collision (...), or none
    /// selected).
    #[serde(skip_serializing_if = "Option::is_none")]
    table2_outcome: Option<&'static str>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    selection_study: Vec<StudyRow>,
    /// The reconstruction's enclosed volume (m^3) and centre of mass (estimated object frame,
    /// m), with `--study-selection`.
    #[serde(skip_serializing_if = "Option::is_none")]
    reconstructed_solid: Option<(f32, [f32; 3])>,
    /// The true object's volume (m^3), with `--study-selection`.
    #[serde(skip_serializing_if = "Option::is_none")]
    true_volume_m3: Option<f32>,
    pose: Option<PoseErrors>,
    /// The pose errors under NOCS's rule for mugs (symmetric when the view does not show the
    /// handle, [`crate::pose::metrics::handle_seen`]); the same as `pose` otherwise.
    pose_nocs: Option<PoseErrors>,
    /// Share of the view's object points on a generated mug's handle.
    #[serde(skip_serializing_if = "Option::is_none")]
    handle_share: Option<f32>,
    /// Whether the view shows a generated mug's handle by NOCS's rule.
    #[serde(skip_serializing_if = "Option::is_none")]
    handle_seen: Option<bool>,
    notes: Vec<String>,
}

struct EvalObject {
    name: String,
    mesh: TriMesh,
    size: f32,
    /// The generated shape (its parts tell whether a view shows a mug's handle); none for
    /// meshes from files.
    shape: Option<crate::shapes::GeneratedShape>,
    /// How the object's frame was found (meshes from files).
    frame_note: Option<String>,
}

/// Which part of the opened gripper starts in the object, at the grasp's pose without the
/// trial's jitter: the palm, the fingers, or neither (only the jittered pose overlaps).
fn collision_part(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &SimGrasp,
) -> &'static str {
    match transgrasp_sim::trial::overlapping_boxes(object, gripper, grasp) {
        Ok([true, false, false]) => "initial-collision (palm)",
        Ok([false, f1, f2]) if f1 || f2 => "initial-collision (fingers)",
        Ok([true, ..]) => "initial-collision (palm and fingers)",
        _ => "initial-collision (jitter only)",
    }
}

fn sim_grasp(g: &GraspPoints) -> Option<SimGrasp> {
    let p = g.to_pose().ok()?;
    let r = p.rotation;
    Some(SimGrasp {
        rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
        translation: [p.translation.x, p.translation.y, p.translation.z],
        width: p.width.max(1e-4),
    })
}

fn objects_of(
    category: Category,
    args: &Args,
    assets: &CategoryAssets,
) -> anyhow::Result<Vec<EvalObject>> {
    if let Some(dir) = &args.meshes {
        let cat_dir = dir.join(category.name());
        let mut files: Vec<PathBuf> = std::fs::read_dir(&cat_dir)
            .with_context(|| format!("reading {}", cat_dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                matches!(
                    p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref(),
                    Some("obj" | "stl" | "ply")
                )
            })
            .collect();
        files.sort();
        files.truncate(args.objects);
        let mut out = Vec::new();
        for f in files {
            let raw = load_mesh(&f).map_err(|e| BadInput(e.to_string()))?;
            let (clean, _) = clean_mesh(&raw, &f).map_err(|e| BadInput(e.to_string()))?;
            let (mesh, frame) =
                to_object_frame(&clean, UpAxis::Z, &f).map_err(|e| BadInput(e.to_string()))?;
            let name = f.file_stem().and_then(|s| s.to_str()).unwrap_or("mesh").to_string();
            let (mesh, size, frame_note) = if args.mesh_frame == super::MeshFrame::Fit {
                let encoder =
                    assets.model.encoder.as_ref().context("the model has no Shape Encoder")?;
                let (mesh, fit) = crate::pose::canonical_mesh(
                    &mesh,
                    &assets.prior,
                    &crate::transfer::pipeline::EncoderInit(encoder),
                    &assets.mean_code,
                    category,
                )
                .with_context(|| format!("fitting the canonical frame of {}", f.display()))?;
                let note =
                    fit.map(|fit| format!("canonical frame fitted to the whole mesh: {fit}"));
                let size = mesh.diagonal();
                (mesh, size, note)
            } else {
                (mesh, frame.size, None)
            };
            out.push(EvalObject { name, mesh, size, shape: None, frame_note });
        }
        return Ok(out);
    }
    let cfg = &assets.model.config;
    let own = cfg.report.as_ref().map_or(0, |r| r.n_shapes);
    let n_train = test_plan_shapes(category, own, args.plan_shapes).map_err(BadInput)?;
    let seed = cfg.train.as_ref().map_or(0, |t| t.seed);
    let dataset = spec(category, n_train, args.objects, seed);
    let mut out = Vec::new();
    for p in test_objects(&dataset, args.objects) {
        let shape = build(category, &p).with_context(|| format!("test shape {}", p.index))?;
        let mesh = shape
            .mesh(shape.recommended_resolution(args.mesh_resolution))
            .with_context(|| format!("meshing test shape {}", p.index))?;
        out.push(EvalObject {
            name: format!("{}-test-{}", category.name(), p.index),
            mesh,
            size: shape.size(),
            shape: Some(shape),
            frame_note: None,
        });
    }
    Ok(out)
}

/// A probability flag: a finite number from 0 to 1.
pub fn parse_probability(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?} is not a probability: give a number from 0 to 1, e.g. 0.3")),
    }
}

/// A camera distance range `LO,HI` (m): finite, 0.1 to 5 m, LO <= HI.
pub fn parse_distance_range(s: &str) -> Result<[f32; 2], String> {
    let v: Vec<f32> = s.split(',').filter_map(|x| x.trim().parse().ok()).collect();
    match v[..] {
        [lo, hi] if (0.1..=5.0).contains(&lo) && (0.1..=5.0).contains(&hi) && lo <= hi => {
            Ok([lo, hi])
        }
        _ => Err(format!("{s:?}: give LO,HI in metres, 0.1 to 5 with LO <= HI, e.g. 0.6,1.1")),
    }
}

/// The seed of the view `eval --seed seed` renders of its object `k` (also the seed of that
/// object's estimate).
pub fn view_seed(seed: u64, k: usize) -> u64 {
    seed ^ (k as u64).wrapping_mul(0x9E37_79B9)
}

/// The camera of `eval`'s views: the paper's (192 x 192, 20 degrees), the table rendered and
/// kept in the cloud (so the RANSAC prior finds it), depth noise `noise`.
pub fn view_options(noise: NoiseModel) -> RenderOptions {
    RenderOptions {
        intrinsics: Intrinsics::paper(),
        camera_name: "paper".into(),
        noise,
        table: true,
        keep_table: true,
        ..RenderOptions::default()
    }
}

#[allow(clippy::too_many_arguments)]
fn eval_object(
    k: usize,
    obj: &EvalObject,
    category: Category,
    assets: &CategoryAssets,
    args: &Args,
    protocol: &Protocol,
    refine_cfg: &transgrasp_onboard::refine::RefineConfig,
    cache: &DecompositionCache,
    timing: &mut BTreeMap<&'static str, Vec<f64>>,
) -> anyhow::Result<ObjectResult> {
    let seed = view_seed(args.seed, k);
    let mut notes: Vec<String> = obj.frame_note.iter().cloned().collect();
    let mut study = Vec::new();
    let prepared = if args.pose_only {
        None
    } else {
        let t = Instant::now();
        let sim_mesh = ObjectMesh::new(obj.mesh.vertices.clone(), obj.mesh.triangles.clone())
            .map_err(|e| anyhow::anyhow!("{}: {e}", obj.name))?;
        let prepared = PreparedObject::new(sim_mesh, &VhacdSettings::default(), cache)
            .map_err(|e| anyhow::anyhow!("{}: {e}", obj.name))?;
        timing.entry("physics setup").or_default().push(t.elapsed().as_secs_f64() * 1e3);
        Some(prepared)
    };

    let noise = NoiseModel::from_flags(&args.noise, args.flying_pixels).map_err(BadInput)?;
    let mut options = view_options(noise);
    options.views.distance = args.distance;
    let renderer =
        Renderer::new(&obj.mesh, obj.size, options).map_err(|e| anyhow::anyhow!("{e}"))?;
    let view = renderer.render_view(0, seed);
    let object_pts = view.object_points();
    let gt = ObjectPose::of_view(&view.meta);
    let size = obj.size;
    let mut table1 = BTreeMap::new();
    let gripper = assets.gripper;
    let reasons = std::cell::RefCell::new(BTreeMap::new());
    // Per grasp, in input order: its outcome's name and whether it held.
    let outcomes_of = |grasps: &[GraspPoints], s: u64| -> Vec<(&'static str, bool)> {
        let Some(prepared) = &prepared else {
            return Vec::new();
        };
        let poses: Vec<Option<SimGrasp>> = grasps.iter().map(sim_grasp).collect();
        let valid: Vec<SimGrasp> = poses.iter().flatten().copied().collect();
        let mut outcomes =
            run_batch(prepared, &gripper, &valid, protocol, &TrialSettings::default(), s)
                .into_iter()
                .zip(&valid);
        poses
            .iter()
            .map(|p| match p.and_then(|_| outcomes.next()) {
                None => ("no-pose", false),
                Some((Ok(o), pose)) if o.reason == TrialReason::InitialCollision => {
                    (collision_part(prepared, &gripper, pose), false)
                }
                Some((Ok(o), _)) => (o.reason.name(), o.success),
                Some((Err(_), _)) => ("error", false),
            })
            .collect()
    };
    // A method's outcomes into its reasons; its (held, tried).
    let record = |method: &'static str, outcomes: &[(&'static str, bool)]| -> (usize, usize) {
        let mut why = BTreeMap::new();
        for (name, _) in outcomes {
            *why.entry(*name).or_default() += 1;
        }
        reasons.borrow_mut().insert(method, why);
        (outcomes.iter().filter(|(_, ok)| *ok).count(), outcomes.len())
    };
    let tried =
        |method: &'static str, grasps: &[GraspPoints]| record(method, &outcomes_of(grasps, seed));
    let mut failed_labels = Vec::new();

    // Table 1: ground-truth pose.
    let encoder = assets.model.encoder.as_ref().context("the model has no Shape Encoder")?;
    let canonical: Vec<[f32; 3]> = object_pts
        .iter()
        .map(|p| {
            let q = gt.to_shape(&Vector3::new(p[0], p[1], p[2]));
            [q.x, q.y, q.z]
        })
        .collect();
    if args.pose_only || args.skip_table1 {
        // Not asked for, or no physics (Table 1 is all trials).
    } else if canonical.len() >= 30 {
        let t = Instant::now();
        let z = encoder.encode(&canonical).map_err(|e| anyhow::anyhow!("{e}"))?;
        timing.entry("t1 encoder").or_default().push(t.elapsed().as_secs_f64() * 1e3);
        let idx = assets.candidate_indices(args.candidates, seed);
        let src: Vec<GraspPoints> = idx.iter().map(|&i| assets.labels[i]).collect();
        // The same widest grasp as the transfer's (the hand's stroke).
        let direct_opts =
            TransferOptions { max_width: assets.transfer_options.max_width, ..Default::default() };
        let direct = direct_mapping(&src, assets.source_size, size, &direct_opts)?;
        let transferred = assets
            .transfer(&idx, &z, size, args.resolution)
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .transferred;
        let t = Instant::now();
        let refine = |g: &[GraspPoints]| -> anyhow::Result<Vec<GraspPoints>> {
            let r = assets.refine(g, &z, size, refine_cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
            Ok(r.iter().zip(g).map(|(r, g0)| if r.is_valid() { r.grasp } else { *g0 }).collect())
        };
        let direct_r = refine(&direct.grasps)?;
        let transfer_r = refine(&transferred.grasps)?;
        timing.entry("t1 refine (2 sets)").or_default().push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        table1.insert("direct", tried("direct", &direct.grasps));
        table1.insert("direct+refine", tried("direct+refine", &direct_r));
        table1.insert("transfer", tried("transfer", &transferred.grasps));
        let outcomes = outcomes_of(&transfer_r, seed);
        failed_labels = outcomes
            .iter()
            .zip(&transferred.source_index)
            .filter(|((_, ok), _)| !ok)
            .map(|(&(reason, _), &label)| (label, reason))
            .collect();
        table1.insert("transfer+refine", record("transfer+refine", &outcomes));
        timing.entry("t1 trials").or_default().push(t.elapsed().as_secs_f64() * 1e3);
    } else {
        notes.push(format!("only {} object points in view: Table 1 skipped", canonical.len()));
    }

    // Table 2: estimated pose.
    let up = match args.prior.as_str() {
        "gravity" => UpPrior::Gravity(-gt.rotation.column(2).into_owned()),
        "none" => UpPrior::None,
        _ => UpPrior::TableAuto,
    };
    let cloud: &[[f32; 3]] =
        if matches!(up, UpPrior::TableAuto) { &view.cloud.points } else { &object_pts };
    let opts = EstimateOptions {
        up,
        candidates: args.candidates,
        resolution: args.resolution,
        refine: *refine_cfg,
        selection: crate::transfer::pipeline::Selection {
            min_clearance: args.min_clearance,
            max_observed_gap: if args.max_observed_gap > 0.0 {
                args.max_observed_gap
            } else {
                f32::NEG_INFINITY
            },
            order: match args.select.as_str() {
                "clearance" => crate::transfer::pipeline::SelectionOrder::Clearance,
                "onboard" => crate::transfer::pipeline::SelectionOrder::Onboard,
                _ => crate::transfer::pipeline::SelectionOrder::Robust,
            },
            max_moment: args.max_moment,
            density_kg_m3: args.density,
        },
        drop_stray: !args.keep_stray,
        smooth_ranges: !args.no_smooth,
        seed,
        ..EstimateOptions::default()
    };
    let t = Instant::now();
    let mut est_pose = None;
    let mut solid = None;
    let mut t2_outcome = None;
    let (t2, perr) = match estimate(assets, cloud, &opts) {
        Ok(out) => {
            est_pose = Some(out.pose.pose);
            if out.stray_points > 0 {
                notes.push(format!("dropped {} stray (flying-pixel) point(s)", out.stray_points));
            }
            timing.entry("t2 estimate total").or_default().push(t.elapsed().as_secs_f64() * 1e3);
            for (k, v) in &out.timings {
                timing.entry(*k).or_default().push(*v);
            }
            let perr = pose_errors(&out.pose.pose, &gt, symmetric_about_z(category));
            if args.pose_only {
                (None, Some(perr))
            } else {
                let chosen = out.grasps.first().filter(|g| g.refined.is_valid());
                let outcome = match chosen.map(|g| grasp_to_object(&g.camera, &gt)) {
                    Some(g) => outcomes_of(&[g], seed ^ 0x7432).first().copied(),
                    None => {
                        notes.push("no valid grasp selected".into());
                        None
                    }
                };
                t2_outcome = Some(outcome.map_or("none selected", |o| o.0));
                let ok = outcome.is_some_and(|o| o.1);
                if args.study_selection {
                    solid = out.solid.map(|s| (s.volume_m3, [s.centre.x, s.centre.y, s.centre.z]));
                    study = study_selection(
                        &out.grasps,
                        &gt,
                        out.pose.pose.scale,
                        |poses, s| {
                            prepared.as_ref().map(|p| {
                                run_batch(
                                    p,
                                    &gripper,
                                    poses,
                                    protocol,
                                    &TrialSettings::default(),
                                    s,
                                )
                            })
                        },
                        seed ^ 0x5713,
                    );
                }
                (Some(ok), Some(perr))
            }
        }
        Err(PipelineError::Cloud(m)) | Err(PipelineError::Stage { message: m, .. }) => {
            notes.push(format!("estimate failed: {m}"));
            if !args.pose_only {
                t2_outcome = Some("estimate failed");
            }
            (if args.pose_only { None } else { Some(false) }, None)
        }
        Err(e) => return Err(e.into()),
    };
    // NOCS's rule: a mug whose handle is not in view counts as symmetric about its axis.
    let handle_points = obj
        .shape
        .as_ref()
        .filter(|_| category == Category::Mug)
        .map(|shape| crate::pose::metrics::handle_points(shape, &gt, &object_pts));
    let handle_share = handle_points.map(|h| h as f32 / object_pts.len().max(1) as f32);
    let seen = handle_points.map(|h| handle_seen(h, object_pts.len()));
    let pose_nocs = match (&est_pose, seen) {
        (Some(est), Some(false)) => Some(pose_errors(est, &gt, true)),
        _ => perr,
    };
    let true_volume_m3 =
        if study.is_empty() { None } else { prepared.as_ref().map(|p| p.volume()) };
    Ok(ObjectResult {
        category: category.name().into(),
        name: obj.name.clone(),
        table1,
        table1_reasons: reasons.into_inner(),
        table1_failed_labels: failed_labels,
        table2_success: t2,
        table2_outcome: t2_outcome,
        selection_study: study,
        reconstructed_solid: solid,
        true_volume_m3,
        pose: perr,
        pose_nocs,
        handle_share,
        handle_seen: seen,
        notes,
    })
}

/// Tries every valid ranked grasp on the true object (`trials` runs a batch of poses in the
/// true object frame) and records its features with its outcome.
fn study_selection(
    grasps: &[crate::transfer::pipeline::RankedGrasp],
    gt: &ObjectPose,
    size: f32,
    trials: impl Fn(
        &[SimGrasp],
        u64,
    ) -> Option<Vec<Result<transgrasp_sim::TrialOutcome, transgrasp_sim::SimError>>>,
    seed: u64,
) -> Vec<StudyRow> {
    let tried: Vec<(usize, SimGrasp)> = grasps
        .iter()
        .enumerate()
        .filter(|(_, g)| g.refined.is_valid())
        .filter_map(|(i, g)| sim_grasp(&grasp_to_object(&g.camera, gt)).map(|p| (i, p)))
        .collect();
    let poses: Vec<SimGrasp> = tried.iter().map(|(_, p)| *p).collect();
    let Some(outcomes) = trials(&poses, seed) else {
        return Vec::new();
    };
    tried
        .iter()
        .zip(outcomes)
        .map(|(&(i, _), o)| {
            let g = &grasps[i];
            let l = &g.refined.loss;
            let v = |x: Vector3<f32>| [x.x, x.y, x.z];
            StudyRow {
                rank: i,
                valid: g.refined.is_valid(),
                scene_clear: g.scene == crate::pose::scene::SceneVerdict::Clear,
                clearance: g.clearance,
                anti: l.anti,
                touch: l.touch,
                collision: l.collision,
                reg: l.reg,
                total: l.total,
                initial_total: g.refined.initial_loss.total,
                source_index: g.source_index,
                source_score: g.source_score,
                observed_gap: g.observed_gap,
                lever: g.lever,
                moment: g.moment,
                p1: v(g.object.p1),
                p2: v(g.object.p2),
                approach: v(g.object.approach),
                depth: g.object.depth,
                size,
                success: o.as_ref().is_ok_and(|o| o.success),
                reason: match &o {
                    Ok(o) => o.reason.name(),
                    Err(_) => "error",
                },
            }
        })
        .collect()
}

/// The refinement settings of the evaluation: the onboard defaults (the paper's weights and
/// steps), or the `[refine]` section of `--refine-config`.
fn eval_refine_config(args: &Args) -> anyhow::Result<transgrasp_onboard::refine::RefineConfig> {
    match &args.refine_config {
        Some(p) => Ok(crate::config::PipelineConfig::load_file(p)
            .map_err(|e| BadInput(e.to_string()))?
            .refine_config(transgrasp_onboard::refine::RefineConfig::default().seed)),
        None => Ok(transgrasp_onboard::refine::RefineConfig::default()),
    }
}

fn bar(len: usize) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>8} [{elapsed_precise}] {bar:40} {pos}/{len} {msg} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_prefix("eval");
    pb
}

/// Runs `transgrasp eval`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let categories: Vec<Category> = if args.category == "all" {
        Category::ALL.to_vec()
    } else {
        vec![
            args.category
                .parse::<Category>()
                .map_err(|e| BadInput(format!("--category: {e} or all")))?,
        ]
    };
    super::check_moment_flags(args.density, args.max_moment)?;
    if args.objects == 0 || args.candidates == 0 {
        return Err(BadInput("--objects and --candidates must be at least 1".into()).into());
    }
    NoiseModel::from_flags(&args.noise, args.flying_pixels).map_err(BadInput)?;
    let protocol = Protocol::from_name(&args.protocol).map_err(|e| BadInput(e.to_string()))?;
    let refine_cfg = eval_refine_config(&args)?;
    let spec_g = crate::gripper::load(&args.assets.gripper).map_err(|e| BadInput(e.to_string()))?;
    let cache = match transgrasp_sim::decompose::default_cache_dir() {
        Some(d) => DecompositionCache::with_dir(d),
        None => DecompositionCache::in_memory(),
    };
    let mut assets_all = Vec::new();
    // With `--category all`, a category without its assets is skipped (and said so); a
    // category named on its own must have them.
    let mut skipped: Vec<(Category, String)> = Vec::new();
    for &c in &categories {
        let t = Instant::now();
        let loaded = CategoryAssets::load(
            c,
            &args.assets.models,
            &crate::transfer::pipeline::labels_dir_for(&args.assets.labels, &spec_g.name, c),
            &args.assets.onboard,
            spec_g.geometry,
        );
        let mut a = match loaded {
            Ok(a) => a,
            Err(PipelineError::Asset(m)) if args.category == "all" => {
                eprintln!("{}: skipped: {m}", c.name());
                skipped.push((c, m));
                continue;
            }
            Err(PipelineError::Asset(m) | PipelineError::Cloud(m)) => {
                return Err(BadInput(m).into());
            }
            Err(other) => return Err(other.into()),
        };
        eprintln!(
            "{}: assets loaded in {:.1} s ({})",
            c.name(),
            t.elapsed().as_secs_f64(),
            a.notes.join("; ")
        );
        a.transfer_options.antipodal_snap = args.snap;
        a.transfer_options.keep_closing_direction = args.closing_direction == "template";
        a.arithmetic = match args.decoder_arithmetic.as_str() {
            "float" => transgrasp_onboard::quant::Arithmetic::Float,
            _ => transgrasp_onboard::quant::Arithmetic::FixedPointValues,
        };
        a.transfer_options.palm_clearance = match args.palm_clearance {
            0.0 => None,
            c if c.is_finite() && c > 0.0 => Some(c),
            c => {
                return Err(BadInput(format!(
                    "--palm-clearance {c} must be a distance in metres (0 turns it off)"
                ))
                .into());
            }
        };
        let objs = objects_of(c, &args, &a)?;
        assets_all.push((c, a, objs));
    }
    if assets_all.is_empty() {
        return Err(BadInput(format!(
            "no category has its assets: {}",
            skipped
                .iter()
                .map(|(c, m)| format!("{}: {m}", c.name()))
                .collect::<Vec<_>>()
                .join("; ")
        ))
        .into());
    }
    let categories: Vec<Category> = assets_all.iter().map(|(c, _, _)| *c).collect();
    let total: usize = assets_all.iter().map(|(_, _, o)| o.len()).sum();
    let pb = bar(total);
    let mut results = Vec::new();
    let mut timing: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let t_all = Instant::now();
    for (c, assets, objs) in &assets_all {
        for (k, o) in objs.iter().enumerate() {
            pb.set_message(o.name.clone());
            let r =
                eval_object(k, o, *c, assets, &args, &protocol, &refine_cfg, &cache, &mut timing)?;
            results.push(r);
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let wall = t_all.elapsed().as_secs_f64();
    let methods = ["direct", "direct+refine", "transfer", "transfer+refine"];
    let mut table1 = serde_json::Map::new();
    let mut table2 = serde_json::Map::new();
    let mut pose_json = serde_json::Map::new();
    let mut pose_nocs_json = serde_json::Map::new();
    let mut rates: BTreeMap<(&str, Category), f64> = BTreeMap::new();
    for (c, assets, _) in &assets_all {
        let rs: Vec<&ObjectResult> = results.iter().filter(|r| r.category == c.name()).collect();
        let mut m = serde_json::Map::new();
        for meth in methods {
            let tallies: Vec<ObjectTally> = rs
                .iter()
                .filter_map(|r| r.table1.get(meth))
                .map(|&(s, g)| ObjectTally { successes: s, grasps: g.max(1).max(s) })
                .collect();
            let rate = if tallies.is_empty() {
                0.0
            } else {
                transfer_success_rate(&tallies).unwrap_or(0.0)
            };
            rates.insert((meth, *c), rate);
            m.insert(meth.into(), serde_json::json!(rate));
        }
        m.insert(
            "refine_decoder".into(),
            serde_json::json!(if assets.refines_quantized() { "quantized" } else { "float" }),
        );
        table1.insert(c.name().into(), serde_json::Value::Object(m));
        let t2: Vec<bool> = rs.iter().filter_map(|r| r.table2_success).collect();
        let r2 = if t2.is_empty() {
            0.0
        } else {
            t2.iter().filter(|b| **b).count() as f64 / t2.len() as f64
        };
        table2.insert(c.name().into(), serde_json::json!(r2));
        let errs: Vec<PoseErrors> = rs.iter().filter_map(|r| r.pose).collect();
        pose_json.insert(c.name().into(), serde_json::to_value(PoseSummary::of(&errs))?);
        let nocs: Vec<PoseErrors> = rs.iter().filter_map(|r| r.pose_nocs).collect();
        pose_nocs_json.insert(c.name().into(), serde_json::to_value(PoseSummary::of(&nocs))?);
    }
    if !args.pose_only && !args.skip_table1 {
        println!("Table 1: transfer success rate, ground-truth pose (% , Eq. 6 over objects)");
        println!(
            "{:<18} {}",
            "method",
            categories.iter().map(|c| format!("{:>8}", c.name())).collect::<String>() + "     mean"
        );
        for meth in methods {
            let vals: Vec<f64> = categories.iter().map(|c| rates[&(meth, *c)]).collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            println!(
                "{:<18} {}  {:>7.1}",
                meth,
                vals.iter().map(|v| format!("{:>8.1}", 100.0 * v)).collect::<String>(),
                100.0 * mean
            );
        }
        println!("\nTable 1 outcomes by reason (share of the grasps tried, all objects)");
        for c in &categories {
            for meth in methods {
                let mut sum: BTreeMap<&str, usize> = BTreeMap::new();
                for r in results.iter().filter(|r| r.category == c.name()) {
                    for (k, v) in r.table1_reasons.get(meth).into_iter().flatten() {
                        *sum.entry(k).or_default() += v;
                    }
                }
                let total: usize = sum.values().sum();
                let parts: Vec<String> = sum
                    .iter()
                    .map(|(k, v)| format!("{k} {:.1}%", 100.0 * *v as f64 / total.max(1) as f64))
                    .collect();
                println!("  {:<8} {:<16} {}", c.name(), meth, parts.join(", "));
            }
        }
        println!();
    }
    if !args.pose_only {
        println!(
            "Table 2: success of the selected grasp, estimated pose (%, prior: {})",
            args.prior
        );
        let t2v: Vec<f64> =
            categories.iter().map(|c| table2[c.name()].as_f64().unwrap_or(0.0)).collect();
        println!(
            "{:<18} {}  {:>7.1}",
            "transgrasp-rs",
            t2v.iter().map(|v| format!("{:>8.1}", 100.0 * v)).collect::<String>(),
            100.0 * t2v.iter().sum::<f64>() / t2v.len() as f64
        );
        println!();
    }
    println!("Pose (NOCS style; rotation about the axis only for bottle and bowl)");
    let pose_line = |label: &str, s: &PoseSummary, failed: usize| {
        println!(
            "{label:<8} n={:<3} failed {failed}  5deg5cm {:>5.1}%  10deg5cm {:>5.1}%  median rot {:>6.2} deg  trans {:>6.1} mm  scale {:>5.1}%",
            s.n,
            100.0 * s.within_5deg_5cm,
            100.0 * s.within_10deg_5cm,
            s.median_rotation_deg,
            1e3 * s.median_translation_m,
            100.0 * s.median_scale_rel
        );
    };
    for c in &categories {
        let rs: Vec<&ObjectResult> = results.iter().filter(|r| r.category == c.name()).collect();
        let summary = |json: &serde_json::Map<String, serde_json::Value>| -> PoseSummary {
            serde_json::from_value(json[c.name()].clone()).unwrap_or_default()
        };
        let failed = rs.iter().filter(|r| r.pose.is_none()).count();
        pose_line(c.name(), &summary(&pose_json), failed);
        let judged = rs.iter().filter(|r| r.handle_seen.is_some()).count();
        if judged > 0 {
            let hidden = rs.iter().filter(|r| r.handle_seen == Some(false)).count();
            println!(
                "         NOCS's mug rule (symmetric when the view shows no handle: {hidden} of {judged} views):"
            );
            pose_line("", &summary(&pose_nocs_json), failed);
        }
    }
    println!(
        "\nTime per object (ms, mean over objects; estimate stages on {} thread(s))",
        rayon::current_num_threads()
    );
    let mut timing_json = serde_json::Map::new();
    for (k, v) in &timing {
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        println!("  {k:<20} {mean:10.2}");
        timing_json.insert((*k).to_string(), serde_json::json!(mean));
    }
    println!("wall time {wall:.1} s for {} objects", results.len());
    for r in &results {
        for n in &r.notes {
            eprintln!("note: {} {}: {n}", r.category, r.name);
        }
    }
    if let Some(path) = &args.json {
        let mut t1_mean = serde_json::Map::new();
        for meth in methods {
            let vals: Vec<f64> = categories.iter().map(|c| rates[&(meth, *c)]).collect();
            t1_mean.insert(
                meth.into(),
                serde_json::json!(vals.iter().sum::<f64>() / vals.len() as f64),
            );
        }
        let doc = serde_json::json!({
            "table1": table1,
            "table1_mean": t1_mean,
            "table2": table2,
            "pose": pose_json,
            "pose_nocs": pose_nocs_json,
            "timing_ms": timing_json,
            "objects": results,
            "skipped": skipped
                .iter()
                .map(|(c, m)| (c.name().to_string(), serde_json::json!(m)))
                .collect::<serde_json::Map<_, _>>(),
            "command": std::env::args().collect::<Vec<_>>().join(" "),
            "wall_s": wall,
        });
        write_json(path, &doc)?;
    }
    Ok(())
}

fn write_json(path: &Path, doc: &serde_json::Value) -> anyhow::Result<()> {
    let mut s = serde_json::to_string_pretty(doc)?;
    s.push('\n');
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::{parse_distance_range, parse_probability};

    #[test]
    fn a_distance_range_takes_two_ordered_distances_and_names_the_fix_otherwise() {
        assert_eq!(parse_distance_range("0.6,1.1"), Ok([0.6, 1.1]));
        assert_eq!(parse_distance_range("1.5, 1.5"), Ok([1.5, 1.5]));
        for bad in ["1.1,0.6", "0.6", "0.6,1.1,2", "0,1", "1,9", "a,b", "nan,1"] {
            let e = parse_distance_range(bad).unwrap_err();
            assert!(e.contains("LO,HI"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_probability_flag_takes_0_to_1_and_names_the_fix_otherwise() {
        assert_eq!(parse_probability("0.3"), Ok(0.3));
        assert_eq!(parse_probability("0"), Ok(0.0));
        assert_eq!(parse_probability("1"), Ok(1.0));
        for bad in ["1.5", "-0.1", "nan", "inf", "often"] {
            let e = parse_probability(bad).unwrap_err();
            assert!(e.contains("from 0 to 1"), "{bad}: {e}");
        }
    }
}
