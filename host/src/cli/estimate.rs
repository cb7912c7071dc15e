//! `transgrasp estimate --category mug --cloud X.ply [--gravity X,Y,Z | --table auto] [--top K]
//! [--models DIR] [--labels DIR] [--onboard DIR] [--json] --out grasps.json`: grasps for one
//! segmented partial cloud (camera frame, metres; with `--table auto` the cloud may keep the
//! table, whose plane gives the up direction and is then removed).
//!
//! Prints the time of every stage, the estimated pose and size, and writes the `--top` best
//! grasps in the camera frame (rotation, translation, width, points form, loss, rank) as a
//! grasps file (`frame: camera`), the format `transgrasp trial --pose` reads. The pipeline runs
//! on `--threads` threads (default 1: the timing is that of one core).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use nalgebra::Vector3;
use transgrasp_onboard::grasp::GraspPoints;

use super::{AssetArgs, BadInput};
use crate::cloud::load_cloud;
use crate::grasps_file::{Frame, GraspRecord, GraspsFile, GraspsHeader, ObjectIdentity};
use crate::shapes::Category;
use crate::transfer::pipeline::{
    CategoryAssets, EstimateOptions, EstimateOutput, PipelineError, UpPrior, estimate,
    prepare_cloud,
};

/// Arguments of `transgrasp estimate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Category: mug, bottle or bowl.
    #[arg(long)]
    pub category: Category,
    /// The partial cloud (PLY or PCD), camera frame (OpenCV axes), metres; points NaN in all
    /// three coordinates (an organised cloud's pixels without depth) are dropped.
    #[arg(long)]
    pub cloud: PathBuf,
    /// Gravity in the camera frame, e.g. 0,1,0 for a level camera (OpenCV y down).
    #[arg(long, conflicts_with = "table", value_parser = parse_vec3, allow_hyphen_values = true)]
    pub gravity: Option<[f32; 3]>,
    /// `auto`: find the table plane in the cloud (RANSAC) for the up direction.
    #[arg(long, value_parser = ["auto"])]
    pub table: Option<String>,
    /// Grasps written (best first).
    #[arg(long, default_value_t = 10)]
    pub top: usize,
    /// Source grasps transferred and refined.
    #[arg(long, default_value_t = 100)]
    pub candidates: usize,
    /// Where the models, labels, quantized decoders and gripper come from.
    #[command(flatten)]
    pub assets: AssetArgs,
    /// Surface-extraction resolution for the transfer.
    #[arg(long, default_value_t = 40)]
    pub resolution: usize,
    /// Threads (1 measures one core).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Skip the table and clutter checks.
    #[arg(long)]
    pub no_scene_checks: bool,
    /// Keep the object's stray points (flying pixels, isolated returns) instead of dropping
    /// the ones far from their neighbours before the pose fit.
    #[arg(long)]
    pub keep_stray: bool,
    /// Keep the object points' ranges as measured instead of smoothing each along its view
    /// ray to the median of its neighbours' (a depth camera's noise is along the rays).
    #[arg(long)]
    pub no_smooth: bool,
    /// Density (kg/m^3) the selection weighs the reconstruction with (ceramic by default;
    /// water 1000).
    #[arg(long, default_value_t = crate::transfer::pipeline::ASSUMED_DENSITY_KG_M3)]
    pub density: f32,
    /// The clear grasps whose gravity moment about their closing line is within this (N m)
    /// rank first (measured with the KG-2; `inf`: no such preference).
    #[arg(long, default_value_t = crate::transfer::pipeline::MAX_MOMENT_NM)]
    pub max_moment: f32,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print a JSON summary (pose, timings, counts) on stdout instead of text.
    #[arg(long)]
    pub json: bool,
    /// Output grasps file.
    #[arg(long)]
    pub out: PathBuf,
}

/// Parses `X,Y,Z`.
pub fn parse_vec3(s: &str) -> Result<[f32; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!("`{s}` is not X,Y,Z (three comma-separated numbers)"));
    }
    let mut v = [0.0f32; 3];
    for (o, p) in v.iter_mut().zip(&parts) {
        *o = p.parse::<f32>().map_err(|_| format!("`{p}` in `{s}` is not a number"))?;
    }
    if v.iter().any(|c| !c.is_finite()) || v.iter().all(|c| *c == 0.0) {
        return Err(format!("`{s}` must be finite and non-zero"));
    }
    Ok(v)
}

fn bad(e: PipelineError) -> anyhow::Error {
    match e {
        PipelineError::Cloud(m) | PipelineError::Asset(m) => BadInput(m).into(),
        other => other.into(),
    }
}

/// The grasps file of an estimate's `top` grasps, camera frame.
pub fn grasps_file(
    out: &EstimateOutput,
    category: Category,
    gripper_name: &str,
    top: usize,
    source: String,
    seed: u64,
) -> GraspsFile {
    let mut header = GraspsHeader::new(Frame::Camera, gripper_name);
    header.object = Some(ObjectIdentity {
        category: Some(category.name().to_string()),
        ..ObjectIdentity::default()
    });
    header.source = Some(source);
    header.seed = Some(seed);
    let records = out
        .grasps
        .iter()
        .filter(|g| g.refined.is_valid())
        .take(top)
        .enumerate()
        .filter_map(|(rank, g)| {
            let cam: GraspPoints = g.camera;
            let mut rec = GraspRecord::from_points(&cam).ok()?;
            rec.loss = Some(f64::from(g.refined.loss.total));
            rec.rank = Some(rank as u32);
            Some(rec)
        })
        .collect();
    GraspsFile::new(header, records)
}

/// Runs `transgrasp estimate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.top == 0 || args.candidates == 0 {
        return Err(BadInput("--top and --candidates must be at least 1".into()).into());
    }
    super::check_moment_flags(args.density, args.max_moment)?;
    if !(8..=256).contains(&args.resolution) {
        return Err(BadInput(format!("--resolution {} is outside 8..=256", args.resolution)).into());
    }
    let t_load = Instant::now();
    let cloud = load_cloud(&args.cloud).map_err(|e| BadInput(format!("{e}")))?;
    // The cloud is checked before any model is loaded: a bad cloud fails fast.
    prepare_cloud(&cloud.points, args.seed).map_err(bad)?;
    let spec = crate::gripper::load(&args.assets.gripper).map_err(|e| BadInput(e.to_string()))?;
    let assets = CategoryAssets::load(
        args.category,
        &args.assets.models,
        &crate::transfer::pipeline::labels_dir_for(&args.assets.labels, &spec.name, args.category),
        &args.assets.onboard,
        spec.geometry,
    )
    .map_err(bad)?;
    let load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    let up = match (&args.gravity, &args.table) {
        (Some(g), _) => UpPrior::Gravity(Vector3::new(g[0], g[1], g[2])),
        (None, Some(_)) => UpPrior::TableAuto,
        (None, None) => UpPrior::None,
    };
    let opts = EstimateOptions {
        up,
        candidates: args.candidates,
        resolution: args.resolution,
        scene_checks: !args.no_scene_checks,
        drop_stray: !args.keep_stray,
        smooth_ranges: !args.no_smooth,
        selection: crate::transfer::pipeline::Selection {
            max_moment: args.max_moment,
            density_kg_m3: args.density,
            ..crate::transfer::pipeline::Selection::default()
        },
        seed: args.seed,
        ..EstimateOptions::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.max(1))
        .build()
        .context("building the thread pool")?;
    let t = Instant::now();
    let out = pool.install(|| estimate(&assets, &cloud.points, &opts)).map_err(bad)?;
    let total_ms = t.elapsed().as_secs_f64() * 1e3;
    let source = format!(
        "transgrasp estimate --category {} --cloud {}",
        args.category.name(),
        args.cloud.display()
    );
    let file = grasps_file(&out, args.category, &spec.name, args.top, source, args.seed);
    file.write(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
    let p = &out.pose.pose;
    if args.json {
        let timings: serde_json::Map<String, serde_json::Value> =
            out.timings.iter().map(|(k, v)| ((*k).to_string(), serde_json::json!(v))).collect();
        let summary = serde_json::json!({
            "category": args.category.name(),
            "pose": {
                "rotation": [[p.rotation[(0,0)], p.rotation[(0,1)], p.rotation[(0,2)]],
                             [p.rotation[(1,0)], p.rotation[(1,1)], p.rotation[(1,2)]],
                             [p.rotation[(2,0)], p.rotation[(2,1)], p.rotation[(2,2)]]],
                "translation": [p.translation.x, p.translation.y, p.translation.z],
                "size": p.scale,
                "residual_m": out.pose.residual,
            },
            // The reconstruction as a uniform solid: what the selection's gravity moment uses.
            "reconstruction": out.solid.map(|s| {
                let c = p.object_to_camera(&s.centre);
                serde_json::json!({
                    "volume_m3": s.volume_m3,
                    "centre_of_mass_camera": [c.x, c.y, c.z],
                })
            }),
            "grasps_written": file.grasps.len(),
            "transferred": out.grasps.len(),
            "dropped": out.dropped,
            "scene_rejected": out.scene_rejected,
            "timing_ms": timings,
            "total_ms": total_ms,
            "load_ms": load_ms,
            "refine_decoder": if assets.refines_quantized() { "quantized" } else { "float" },
            "notes": out.notes.iter().chain(&assets.notes).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        for n in assets.notes.iter().chain(&out.notes) {
            println!("note: {n}");
        }
        println!("assets loaded in {load_ms:.0} ms");
        for (k, v) in &out.timings {
            println!("  {k:<14} {v:8.2} ms");
        }
        println!("  {:<14} {total_ms:8.2} ms ({} thread(s))", "total", args.threads.max(1));
        println!(
            "pose: t = [{:.4}, {:.4}, {:.4}] m, size {:.4} m, up (object z) = [{:.3}, {:.3}, {:.3}], \
             residual {:.2} mm",
            p.translation.x,
            p.translation.y,
            p.translation.z,
            p.scale,
            p.rotation[(0, 2)],
            p.rotation[(1, 2)],
            p.rotation[(2, 2)],
            out.pose.residual * 1e3
        );
        println!(
            "{} grasps transferred ({} dropped), {} rejected by scene checks; wrote {} to {}",
            out.grasps.len(),
            out.dropped,
            out.scene_rejected,
            file.grasps.len(),
            args.out.display()
        );
    }
    Ok(())
}
