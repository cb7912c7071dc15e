//! `transgrasp render --mesh M --views K --seed S --out DIR [--camera d435|paper] [--table]
//! [--keep-table] [--noise none|realsense [--flying-pixels P]] [--up z|y] [--ascii]`: partial views of a mesh.
//!
//! The mesh is loaded, welded and brought into the object frame first (z up, centred on its
//! bounding box); each view `i` writes `DIR/view_iii.ply` (the segmented cloud in the camera
//! frame, OpenCV axes, binary little-endian unless `--ascii`) and `DIR/view_iii.json` (the
//! ground-truth object pose object -> camera, size, intrinsics, noise, seed, camera placement).
//! Same arguments, same bytes.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

use super::BadInput;
use crate::cloud::{CloudFormat, encode_cloud};
use crate::mesh::{UpAxis, clean_mesh, load_mesh, to_object_frame};
use crate::render::{Intrinsics, NoiseModel, RenderOptions, Renderer};

/// Arguments of `transgrasp render`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The mesh (.obj, .stl, .ply).
    #[arg(long)]
    pub mesh: PathBuf,
    /// Number of views.
    #[arg(long, default_value_t = 1)]
    pub views: usize,
    /// Seed of the view placement and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Camera: d435 (640x480, fx = fy = 615) or paper (192x192, 20 degrees).
    #[arg(long, default_value = "d435", value_parser = ["d435", "paper"])]
    pub camera: String,
    /// Render a table under the object (segmented out of the cloud unless --keep-table).
    #[arg(long)]
    pub table: bool,
    /// Keep the table's points in the cloud.
    #[arg(long, requires = "table")]
    pub keep_table: bool,
    /// Depth noise: none or realsense (z-dependent Gaussian, dropout at silhouette edges).
    #[arg(long, default_value = "none", value_parser = ["none", "realsense"])]
    pub noise: String,
    /// With `--noise realsense`: the probability that a pixel on a depth edge takes a mixed
    /// depth between the two surfaces (a flying pixel), 0 to 1.
    #[arg(long, default_value_t = 0.0, value_parser = super::eval::parse_probability)]
    pub flying_pixels: f32,
    /// Up axis of the mesh file: z or y.
    #[arg(long, default_value = "z", value_parser = ["z", "y"])]
    pub up: String,
    /// Write ascii PLY instead of binary.
    #[arg(long)]
    pub ascii: bool,
}

/// Views above this need an explicit confirmation of intent (a typo guard).
const MAX_VIEWS: usize = 100_000;

/// Runs `transgrasp render`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.views == 0 || args.views > MAX_VIEWS {
        return Err(BadInput(format!(
            "--views {} is out of range: use 1 to {MAX_VIEWS}",
            args.views
        ))
        .into());
    }
    let up = if args.up == "y" { UpAxis::Y } else { UpAxis::Z };
    let raw = load_mesh(&args.mesh).map_err(|e| BadInput(e.to_string()))?;
    let (clean, _) = clean_mesh(&raw, &args.mesh).map_err(|e| BadInput(e.to_string()))?;
    let (object, frame) =
        to_object_frame(&clean, up, &args.mesh).map_err(|e| BadInput(e.to_string()))?;
    let (intrinsics, camera_name) = match args.camera.as_str() {
        "paper" => (Intrinsics::paper(), "paper"),
        _ => (Intrinsics::d435(), "d435"),
    };
    let noise = NoiseModel::from_flags(&args.noise, args.flying_pixels).map_err(BadInput)?;
    let options = RenderOptions {
        intrinsics,
        camera_name: camera_name.into(),
        noise,
        table: args.table,
        keep_table: args.keep_table,
        ..RenderOptions::default()
    };
    let renderer =
        Renderer::new(&object, frame.size, options).map_err(|e| BadInput(e.to_string()))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let format = if args.ascii { CloudFormat::PlyAscii } else { CloudFormat::PlyBinary };
    let start = Instant::now();
    let mut total_points = 0;
    for i in 0..args.views {
        let view = renderer.render_view(i, args.seed);
        total_points += view.cloud.len();
        let ply = args.out.join(format!("view_{i:03}.ply"));
        std::fs::write(&ply, encode_cloud(&view.cloud, format))
            .with_context(|| format!("cannot write {}", ply.display()))?;
        let json = args.out.join(format!("view_{i:03}.json"));
        let mut text = serde_json::to_string_pretty(&view.meta)?;
        text.push('\n');
        std::fs::write(&json, text).with_context(|| format!("cannot write {}", json.display()))?;
        if view.cloud.is_empty() {
            eprintln!("warning: view {i} saw no point of the object");
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "rendered {} view(s) of {} (size {:.4} m) into {}: {:.1} points per view, {:.1} views/s",
        args.views,
        args.mesh.display(),
        frame.size,
        args.out.display(),
        total_points as f64 / args.views as f64,
        args.views as f64 / secs.max(1e-9)
    );
    Ok(())
}
