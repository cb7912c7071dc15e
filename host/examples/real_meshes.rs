//! The issue-2 figures of the mesh side (docs/MEASUREMENTS.md): import of the scanned meshes,
//! sign agreement of `MeshSdf` with ray parity, SDF queries per second, training-sample speed and
//! rendered 640x480 views per second.
//!
//! `cargo run --release -p transgrasp --example real_meshes -- [DIR] [--points N] [--views K]`
//! (DIR defaults to ../shared/meshes/real, N to 100000 sign-test points per mesh, K to 100 views
//! per mesh). Every random draw is seeded: the figures other than timings repeat exactly.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use transgrasp::cli::import::{collect_mesh_files, import_one};
use transgrasp::mesh::inside_ray_parity::RayParity;
use transgrasp::mesh::{MeshSdf, UpAxis, load_mesh};
use transgrasp::render::{NoiseModel, RealSenseNoise, RenderOptions, Renderer};
use transgrasp::samples::{SampleCounts, sample_shape};
use transgrasp_onboard::sdf::{Sdf, Vec3};

/// The bounding box is padded by this fraction of the size on each side for the sign test.
const BOX_PADDING: f32 = 0.1;
/// Rays per ray-parity vote.
const PARITY_RAYS: usize = 5;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut dir = PathBuf::from("../shared/meshes/real");
    let mut points = 100_000usize;
    let mut views = 100usize;
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--points" => {
                points = args.get(i + 1).and_then(|s| s.parse().ok()).unwrap_or(points);
                i += 1;
            }
            "--views" => {
                views = args.get(i + 1).and_then(|s| s.parse().ok()).unwrap_or(views);
                i += 1;
            }
            other => dir = PathBuf::from(other),
        }
        i += 1;
    }
    if !dir.exists() {
        // Run from the workspace root or from host/.
        let alt = Path::new("../../shared/meshes/real");
        if alt.exists() {
            dir = alt.to_path_buf();
        }
    }
    let files = collect_mesh_files(&[dir.clone()])?;
    println!("threads: {}", rayon::current_num_threads());
    println!(
        "| mesh | vertices in | after welding | triangles | watertight | boundary edges | non-manifold edges | components | oriented outward |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let mut imported = Vec::new();
    for f in &files {
        let raw = load_mesh(f)?;
        let (object, frame, clean, report) = import_one(f, UpAxis::Z)?;
        let name = f.file_stem().unwrap_or_default().to_string_lossy().into_owned();
        println!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} |",
            raw.vertices.len(),
            clean.vertices_after,
            clean.triangles_after,
            if report.is_watertight() { "yes" } else { "no" },
            report.boundary_edges,
            report.non_manifold_edges,
            report.components,
            if report.is_outward() { "yes" } else { "no" }
        );
        imported.push((name, object, frame));
    }

    println!(
        "\nsign agreement with ray parity ({PARITY_RAYS} rays, majority) at {points} uniform points in the bounding box padded by {BOX_PADDING} of the size:"
    );
    println!("| mesh | agreement | inside share | MeshSdf queries/s (all threads) | per thread |");
    println!("| --- | --- | --- | --- | --- |");
    let mut all_agree = 0usize;
    let mut all_total = 0usize;
    for (k, (name, object, frame)) in imported.iter().enumerate() {
        let sdf = MeshSdf::new(object)?;
        let parity = RayParity::new(object, PARITY_RAYS, 1000 + k as u64)?;
        let (lo, hi) = object.bounding_box().unwrap_or(([0.0; 3], [0.0; 3]));
        let pad = BOX_PADDING * frame.size;
        let mut rng = ChaCha8Rng::seed_from_u64(k as u64);
        let pts: Vec<[f32; 3]> = (0..points)
            .map(|_| [0, 1, 2].map(|a| rng.random_range(lo[a] - pad..hi[a] + pad)))
            .collect();
        let agree = pts.par_iter().filter(|p| sdf.is_inside(**p) == parity.is_inside(**p)).count();
        let inside = pts.par_iter().filter(|p| sdf.is_inside(**p)).count();
        let q: Vec<Vec3> = pts.iter().map(|p| Vec3::new(p[0], p[1], p[2])).collect();
        let start = Instant::now();
        let sum: f32 = q.par_iter().map(|p| sdf.distance_gradient(p).0).sum();
        let secs = start.elapsed().as_secs_f64();
        let qps = points as f64 / secs;
        std::hint::black_box(sum);
        println!(
            "| {name} | {:.3}% | {:.1}% | {:.0} | {:.0} |",
            100.0 * agree as f64 / points as f64,
            100.0 * inside as f64 / points as f64,
            qps,
            qps / rayon::current_num_threads() as f64
        );
        all_agree += agree;
        all_total += points;
    }
    println!("overall agreement: {:.3}%", 100.0 * all_agree as f64 / all_total as f64);

    println!(
        "\ntraining samples (REFERENCE counts: 4000 surface + 2000 near + 2000 uniform, MeshSdf ground truth):"
    );
    let counts = SampleCounts::default();
    let reps = 20;
    let start = Instant::now();
    for (k, (_, object, frame)) in imported.iter().enumerate() {
        let sdf = MeshSdf::new(object)?;
        for r in 0..reps {
            std::hint::black_box(sample_shape(
                object,
                &sdf,
                frame.size,
                &counts,
                (k * reps + r) as u64,
            )?);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let sets = (imported.len() * reps) as f64;
    println!(
        "{sets} sample sets in {secs:.3} s: {:.1} sets/s, {:.0} SDF samples/s",
        sets / secs,
        sets * (counts.near + counts.uniform) as f64 / secs
    );

    for (label, noise, table) in [
        ("no noise, no table", NoiseModel::None, false),
        ("realsense noise + table", NoiseModel::RealSense(RealSenseNoise::default()), true),
    ] {
        let mut total_views = 0usize;
        let mut total_points = 0usize;
        let start = Instant::now();
        for (_, object, frame) in &imported {
            let options = RenderOptions { noise, table, ..RenderOptions::default() };
            let renderer = Renderer::new(object, frame.size, options)?;
            for v in 0..views {
                total_points += renderer.render_view(v, 7).cloud.len();
                total_views += 1;
            }
        }
        let secs = start.elapsed().as_secs_f64();
        println!(
            "render 640x480 ({label}): {total_views} views in {secs:.2} s = {:.1} views/s, {:.0} object points per view",
            total_views as f64 / secs,
            total_points as f64 / total_views as f64
        );
    }
    Ok(())
}
