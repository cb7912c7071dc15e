//! The per-cloud time of `transgrasp estimate`, stage by stage, over many runs in one process
//! (for `perf record` and for A/B timing of a change): the first OBJECTS generated test objects
//! of the shipped model's test split, one view each as `transgrasp eval --seed SEED` renders
//! it (table kept, so the RANSAC prior runs), each estimated REPEAT times on one thread.
//!
//! `cargo run --release -p transgrasp --example estimate_profile -- [CATEGORY] [OBJECTS]
//! [REPEAT] [SEED]` (defaults mug 10 3 0). Prints the mean per stage over all runs (and the mean
//! of each object's fastest run), and the mean, minimum and median of the total; the first run of each object is timed too (the prior's
//! surface samples are cached after the first cloud, as in `eval`). `NOPALM=1` turns the
//! refinement's palm back-off off (`RefineConfig::palm_clearance = 0`), `NOSPLIT=1` the pose's
//! yaw double-well split (`PoseOptions::yaw_well_depth = 0`), `KEEPSTRAY=1` the stray-point
//! filter (`EstimateOptions::drop_stray = false`), `NOSMOOTH=1` the range smoothing
//! (`smooth_ranges = false`), to see their costs.
use std::collections::BTreeMap;
use std::time::Instant;

use transgrasp::cli::eval::{view_options, view_seed};
use transgrasp::gripper;
use transgrasp::render::{NoiseModel, Renderer};
use transgrasp::shapes::Category;
use transgrasp::shapes::dataset::build;
use transgrasp::transfer::pipeline::{CategoryAssets, EstimateOptions, UpPrior, estimate};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let category: Category =
        a.get(1).map_or("mug", |s| s.as_str()).parse().map_err(anyhow::Error::msg)?;
    let objects: usize = a.get(2).map_or(Ok(10), |s| s.parse())?;
    let repeat: usize = a.get(3).map_or(Ok(3), |s| s.parse())?;
    let seed: u64 = a.get(4).map_or(Ok(0), |s| s.parse())?;
    let g = gripper::load("jaco2-2f")?;
    let assets = CategoryAssets::load_shipped(category, &g)?;
    let mut clouds = Vec::new();
    let test = assets.model.test_shapes(category, objects);
    for (k, p) in test.iter().enumerate() {
        let shape = build(category, p)?;
        let mesh = shape.mesh(shape.recommended_resolution(64))?;
        let view_seed = view_seed(seed, k);
        let options = view_options(NoiseModel::None);
        let view = Renderer::new(&mesh, shape.size(), options)?.render_view(0, view_seed);
        clouds.push((view.cloud.points.clone(), view_seed));
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut stages: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let mut totals = Vec::new();
    for (cloud, view_seed) in &clouds {
        let mut opts = EstimateOptions {
            up: UpPrior::TableAuto,
            seed: *view_seed,
            ..EstimateOptions::default()
        };
        if std::env::var_os("NOPALM").is_some() {
            opts.refine.palm_clearance = 0.0;
        }
        if std::env::var_os("NOSPLIT").is_some() {
            opts.pose.yaw_well_depth = 0.0;
        }
        if std::env::var_os("KEEPSTRAY").is_some() {
            opts.drop_stray = false;
        }
        if std::env::var_os("NOSMOOTH").is_some() {
            opts.smooth_ranges = false;
        }
        for _ in 0..repeat {
            let t = Instant::now();
            let out = pool.install(|| estimate(&assets, cloud, &opts))?;
            totals.push(t.elapsed().as_secs_f64() * 1e3);
            for (s, ms) in out.timings {
                stages.entry(s).or_default().push(ms);
            }
        }
    }
    println!("{} on {} clouds x {repeat} runs, one thread (ms):", category.name(), clouds.len());
    // Per stage: the mean, and the mean over objects of each object's fastest run (steadier
    // on a shared machine).
    for (s, v) in &stages {
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        let fastest: f64 = v
            .chunks(repeat.max(1))
            .map(|runs| runs.iter().copied().fold(f64::INFINITY, f64::min))
            .sum::<f64>()
            / clouds.len().max(1) as f64;
        println!("  {s:<14} {mean:8.2}  (fastest {fastest:.2})");
    }
    let mean = totals.iter().sum::<f64>() / totals.len().max(1) as f64;
    totals.sort_by(f64::total_cmp);
    let median = totals.get(totals.len() / 2).copied().unwrap_or(f64::NAN);
    let min = totals.first().copied().unwrap_or(f64::NAN);
    println!("  {:<14} {mean:8.2} (min {min:.2}, median {median:.2})", "total");
    Ok(())
}
