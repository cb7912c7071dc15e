//! `transgrasp shapes`: generate category datasets and measure them.
//!
//! - `shapes generate --category mug --count N --seed S --out DIR [--resolution R]` writes one
//!   OBJ per shape and `manifest.json` (parameters, seeds, augmentation, train/test split).
//! - `shapes check --category mug --count 100` meshes that many shapes of a dataset plan and
//!   prints the figures of docs/MEASUREMENTS.md: topology, sign agreement with the mesh's inside
//!   test, near-surface distance error and throughput. It fails when a figure misses its bound.
//!
//! New variants (e.g. `import`) are added to [`ShapesCommand`] with their own `Args` struct and
//! a match arm in [`run`].

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use super::BadInput;
use crate::shapes::check::{self, CheckOptions, ShapeCheck};
use crate::shapes::dataset::{self, AUTO_RESOLUTION_FLOOR, DatasetSpec};
use crate::shapes::{Category, GeneratedShape};

/// Smallest and largest resolution accepted on the command line.
const RESOLUTION_RANGE: std::ops::RangeInclusive<usize> = 8..=1024;
/// Half-width of the near-surface band, as a share of the size.
pub const NEAR_BAND: f32 = 0.005;
/// Required sign agreement with the mesh inside test (issue 2).
pub const MIN_SIGN_AGREEMENT: f64 = 0.999;
/// Largest near-surface |SDF - mesh distance| as a share of the size (issue 2).
pub const MAX_NEAR_ERROR: f32 = 0.005;

/// Arguments of `transgrasp shapes`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub command: ShapesCommand,
}

/// The `shapes` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum ShapesCommand {
    /// Generate a dataset of category shapes (OBJ meshes and a manifest).
    Generate(GenerateArgs),
    /// Mesh shapes and measure their SDF against the mesh (the MEASUREMENTS.md figures).
    Check(CheckArgs),
    /// Import meshes (OBJ/STL/PLY files or folders): weld, report, move into the object frame.
    Import(super::import::ImportArgs),
}

/// Arguments of `transgrasp shapes generate`.
#[derive(Debug, clap::Args)]
pub struct GenerateArgs {
    /// Category: mug, bottle or bowl.
    #[arg(long)]
    pub category: Category,
    /// Number of shapes (after augmentation); default REFERENCE's train + test count
    /// (mug 900, bottle 1090, bowl 963).
    #[arg(long)]
    pub count: Option<usize>,
    /// Number of test shapes; default REFERENCE's share (mug 135 of 900, bottle 150 of 1090,
    /// bowl 162 of 963), rounded.
    #[arg(long)]
    pub test: Option<usize>,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Mesh resolution: cells along the longest side of each shape; default: per shape, the
    /// resolution that resolves its thinnest wall (at least 96).
    #[arg(long)]
    pub resolution: Option<usize>,
    /// Do not apply the paper's augmentation (every shape is then a fresh base shape).
    #[arg(long)]
    pub no_augment: bool,
}

/// Arguments of `transgrasp shapes check`.
#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// Category: mug, bottle or bowl.
    #[arg(long)]
    pub category: Category,
    /// Number of shapes (of the dataset plan with this seed, augmentation included).
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Mesh resolution (default: automatic per shape, as `generate`).
    #[arg(long)]
    pub resolution: Option<usize>,
    /// Uniform and near-surface points per shape.
    #[arg(long, default_value_t = 10_000)]
    pub points: usize,
    /// SDF samples per shape for the throughput figure.
    #[arg(long, default_value_t = 200_000)]
    pub throughput_samples: usize,
}

/// Runs `transgrasp shapes`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        ShapesCommand::Generate(a) => generate(a),
        ShapesCommand::Check(a) => check_command(a),
        ShapesCommand::Import(a) => super::import::run(a),
    }
}

fn check_resolution(resolution: Option<usize>) -> anyhow::Result<()> {
    if let Some(r) = resolution
        && !RESOLUTION_RANGE.contains(&r)
    {
        return Err(BadInput(format!(
            "--resolution {r} is out of range: use {} to {} cells along the longest side",
            RESOLUTION_RANGE.start(),
            RESOLUTION_RANGE.end()
        ))
        .into());
    }
    Ok(())
}

fn progress_bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

fn generate(a: GenerateArgs) -> anyhow::Result<()> {
    check_resolution(a.resolution)?;
    let (ref_train, ref_test) = dataset::reference_split(a.category);
    let count = a.count.unwrap_or(ref_train + ref_test);
    if count == 0 {
        return Err(BadInput("--count must be at least 1".into()).into());
    }
    let test = a.test.unwrap_or_else(|| {
        ((count as f64) * ref_test as f64 / (ref_train + ref_test) as f64).round() as usize
    });
    if test > count {
        return Err(
            BadInput(format!("--test {test} is larger than --count {count}; lower it")).into()
        );
    }
    if a.out.exists() && !a.out.is_dir() {
        return Err(BadInput(format!(
            "--out {} exists and is not a folder; pass a folder path",
            a.out.display()
        ))
        .into());
    }
    let spec = DatasetSpec {
        category: a.category,
        count,
        test,
        seed: a.seed,
        resolution: a.resolution,
        augment: !a.no_augment,
    };
    let bar = progress_bar(count, &format!("{} shapes", a.category));
    let start = Instant::now();
    let manifest = dataset::generate_dataset(&spec, &a.out, &|| bar.inc(1))
        .with_context(|| format!("generating {} shapes into {}", a.category, a.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} {} shapes ({} train, {} test) and {} to {} in {:.1} s ({:.2} shapes/s)",
        manifest.shapes.len(),
        a.category,
        manifest.train,
        manifest.test,
        dataset::MANIFEST_FILE,
        a.out.display(),
        secs,
        manifest.shapes.len() as f64 / secs.max(1.0e-9)
    );
    Ok(())
}

fn check_command(a: CheckArgs) -> anyhow::Result<()> {
    check_resolution(a.resolution)?;
    if a.count == 0 || a.points == 0 {
        return Err(BadInput("--count and --points must be at least 1".into()).into());
    }
    let spec = DatasetSpec {
        category: a.category,
        count: a.count,
        test: 0,
        seed: a.seed,
        resolution: a.resolution,
        augment: true,
    };
    let planned = dataset::plan(&spec);
    // 1. Build and mesh every shape on one thread: shapes per second per core.
    let bar = progress_bar(planned.len(), "meshing");
    let start = Instant::now();
    let mut built: Vec<(GeneratedShape, crate::mesh::TriMesh, usize)> = Vec::new();
    let mut build_secs = 0.0;
    for p in &planned {
        let t0 = Instant::now();
        let shape = dataset::build(a.category, p)
            .with_context(|| format!("building {} shape {}", a.category, p.index))?;
        build_secs += t0.elapsed().as_secs_f64();
        let res =
            a.resolution.unwrap_or_else(|| shape.recommended_resolution(AUTO_RESOLUTION_FLOOR));
        let mesh =
            shape.mesh(res).with_context(|| format!("meshing {} shape {}", a.category, p.index))?;
        built.push((shape, mesh, res));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mesh_secs = start.elapsed().as_secs_f64();
    // 2. SDF throughput on one thread.
    let mut samples = 0usize;
    let (mut dist_secs, mut grad_secs) = (0.0, 0.0);
    let mut checksum = 0.0;
    for (i, (shape, _, _)) in built.iter().enumerate() {
        let (rate, c) = check::distance_throughput(shape, a.throughput_samples, i as u64);
        dist_secs += a.throughput_samples as f64 / rate;
        checksum += c;
        let (rate, c) = check::gradient_throughput(shape, a.throughput_samples, i as u64);
        grad_secs += a.throughput_samples as f64 / rate;
        checksum += c;
        samples += a.throughput_samples;
    }
    // 3. Checks against the meshes, in parallel.
    let opts = |i: usize| CheckOptions {
        uniform_points: a.points,
        near_points: a.points,
        near_band: NEAR_BAND,
        seed: a.seed.wrapping_mul(1_000_003).wrapping_add(i as u64),
    };
    let bar = progress_bar(built.len(), "checking");
    let checks: Vec<anyhow::Result<ShapeCheck>> = built
        .par_iter()
        .enumerate()
        .map(|(i, (shape, mesh, _))| {
            let r = check::check_shape(shape, mesh, &opts(i))
                .with_context(|| format!("checking {} shape {i}", a.category));
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    let checks: Vec<ShapeCheck> = checks.into_iter().collect::<anyhow::Result<_>>()?;

    let n = checks.len();
    let closed = checks.iter().filter(|c| c.topology.is_closed_manifold()).count();
    let agree: usize = checks.iter().map(|c| c.sign_agree).sum();
    let total: usize = checks.iter().map(|c| c.sign_total).sum();
    let worst_agree =
        checks.iter().map(|c| c.sign_agree as f64 / c.sign_total as f64).fold(1.0, f64::min);
    let near_agree: usize = checks.iter().map(|c| c.near_sign_agree).sum();
    let near_total: usize = checks.iter().map(|c| c.near_total).sum();
    let near_max = checks.iter().map(|c| c.near_max_error).fold(0.0f32, f32::max);
    let near_mean = checks.iter().map(|c| c.near_mean_error as f64).sum::<f64>() / n as f64;
    let sizes: Vec<f32> = built.iter().map(|(s, _, _)| s.size()).collect();
    let (smin, smax) =
        sizes.iter().fold((f32::INFINITY, 0.0f32), |(a, b), &s| (a.min(s), b.max(s)));
    let smean = sizes.iter().map(|&s| s as f64).sum::<f64>() / n as f64;
    let tris: usize = built.iter().map(|(_, m, _)| m.triangles.len()).sum();
    let (rmin, rmax) =
        built.iter().fold((usize::MAX, 0), |(a, b), (_, _, r)| (a.min(*r), b.max(*r)));
    println!(
        "category {}: {n} shapes (seed {}, augmentation variants included)",
        a.category, a.seed
    );
    println!("  size (bounding-box diagonal): {smin:.4} - {smax:.4} m, mean {smean:.4} m");
    println!(
        "  resolution {rmin} - {rmax} cells, {:.0} triangles per mesh on average",
        tris as f64 / n as f64
    );
    println!("  watertight + edge-manifold + outward (positive volume): {closed} / {n}");
    println!(
        "  sign agreement with the mesh inside test (parry ORIENTED), {} uniform points per shape: {:.4}% (worst shape {:.4}%)",
        a.points,
        100.0 * agree as f64 / total as f64,
        100.0 * worst_agree
    );
    println!(
        "  near surface (|offset| <= {:.1}% of size), {} points per shape: |SDF - mesh distance| max {:.4}% of size, mean {:.5}%; sign agreement {:.3}%",
        100.0 * NEAR_BAND,
        a.points,
        100.0 * near_max,
        100.0 * near_mean,
        100.0 * near_agree as f64 / near_total as f64
    );
    println!(
        "  throughput (1 thread): {:.2} shapes/s built + meshed ({:.1} ms build, {:.0} ms mesh per shape); SDF distance {:.2} M samples/s, distance + gradient {:.2} M samples/s (checksum {checksum:.3})",
        n as f64 / mesh_secs,
        1000.0 * build_secs / n as f64,
        1000.0 * (mesh_secs - build_secs) / n as f64,
        samples as f64 / dist_secs / 1.0e6,
        samples as f64 / grad_secs / 1.0e6
    );
    let sign_ok = agree as f64 / total as f64 >= MIN_SIGN_AGREEMENT;
    if closed != n || !sign_ok || near_max > MAX_NEAR_ERROR {
        anyhow::bail!(
            "{} shapes miss a bound: {closed}/{n} closed manifolds, sign agreement {:.4}% (need {:.1}%), near error {:.4}% (need <= {:.1}%)",
            a.category,
            100.0 * agree as f64 / total as f64,
            100.0 * MIN_SIGN_AGREEMENT,
            100.0 * near_max,
            100.0 * MAX_NEAR_ERROR
        );
    }
    Ok(())
}
