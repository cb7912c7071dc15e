//! Quantized (`.tgq`, onboard) against float (host) DIF-Decoder of a trained category model:
//!
//! 1. accuracy: for each of the model's fitted latent codes (up to `--shapes`), the mean
//!    |SDF difference| on the float surface band (|sdf| < 0.01, shape units: % of the object
//!    size = 100 x the value) and the median normal angle, through `export::compare`;
//! 2. speed: refinement of 100 perturbed chord grasps x 10 Adam steps (paper settings, Franka
//!    gripper, default culling) through the host's float decoder (`nn::decoder::Decoder`) and
//!    through the quantized decoder, interleaved in the same run, one thread, `--reps`
//!    repetitions; medians and the ratio; and how far the refined grasps of the two agree.
//!
//! Run: `cargo run --release -p transgrasp --example quant_vs_float -- --category mug`
//! (`--models DIR`, default assets/models; `--scale` object size in metres, default 0.15;
//! `--transferred`: the pipeline's workload of the onboard `refine` bench instead of chord
//! grasps).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Parser;
use transgrasp::export::{FloatModel, compare, quantize};
use transgrasp::nn::io::ShapeModel;
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::quant::{Decoder, Model};
use transgrasp_onboard::refine::{RefineConfig, RefinedGrasp, refine_batch, select_grasp};
use transgrasp_onboard::shapes::Scaled;
use transgrasp_protocol::gripper::GripperGeometry;

// The onboard benches' support: the chord grasps and the pipeline's workload fixtures.
#[path = "../../onboard/benches/support/mod.rs"]
mod support;

#[derive(Debug, Parser)]
struct Args {
    /// Category.
    #[arg(long, default_value = "mug")]
    category: String,
    /// Folder of the trained models.
    #[arg(long, default_value = "assets/models")]
    models: PathBuf,
    /// Latent codes (fitted training shapes) to compare on.
    #[arg(long, default_value_t = 8)]
    shapes: usize,
    /// Uniform points per shape for the accuracy check (those projected onto the surface band
    /// are compared).
    #[arg(long, default_value_t = 4000)]
    points: usize,
    /// Object size in metres of one shape-space unit, for refinement.
    #[arg(long, default_value_t = 0.15)]
    scale: f32,
    /// Timing repetitions (each runs both decoders once).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Seed of the points and grasps.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Refine the pipeline's workload instead of chord grasps: the grasps the transfer put on a
    /// test object of `--category`, at the code and size its pose fit found, KG-2
    /// (`onboard/benches/data/transferred-<category>.txt`, the onboard `refine` bench's).
    #[arg(long)]
    transferred: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (st, js) = transgrasp::nn::io::model_paths(&args.models, &args.category);
    let float = FloatModel::load(&st, &js).with_context(|| format!("reading {}", st.display()))?;
    let shape = ShapeModel::load(&args.models, &args.category)
        .with_context(|| format!("reading {}", st.display()))?;
    let exported = quantize(&float)?;
    let model = Model::parse(&exported.bytes)?;
    println!(
        "{}: latent {}, {} MAC per SDF point, image {} bytes",
        args.category,
        model.latent_dim(),
        model.macs_per_point(),
        exported.bytes.len()
    );
    if float.latents.is_empty() {
        bail!("the model has no fitted latent codes to compare on");
    }

    // 1. Accuracy.
    let mut band = Vec::new();
    let mut normal = Vec::new();
    for (i, z) in float.latents.iter().take(args.shapes).enumerate() {
        let acc = compare(&float, &exported.bytes, z, args.points, args.seed ^ i as u64)?;
        println!(
            "shape {i}: {} band points, |dSDF| mean {:.3}% max {:.3}% of the object size, normal angle median {:.3} deg p95 {:.3} deg",
            acc.surface_points,
            100.0 * acc.band_mean_abs_sdf,
            100.0 * acc.band_max_abs_sdf,
            acc.normal_median_deg,
            acc.normal_p95_deg
        );
        band.push(f64::from(acc.band_mean_abs_sdf));
        normal.push(f64::from(acc.normal_median_deg));
    }
    println!(
        "over {} shapes: mean |dSDF| on the band {:.3}% of the object size (worst shape {:.3}%), median normal angle {:.3} deg (worst shape {:.3} deg)",
        band.len(),
        100.0 * band.iter().sum::<f64>() / band.len() as f64,
        100.0 * band.iter().copied().fold(0.0, f64::max),
        median(normal.clone()),
        normal.iter().copied().fold(0.0, f64::max)
    );

    // 2. Speed and agreement of refinement: chord grasps on shape 0, or the pipeline's
    // workload.
    let (z, scale, gripper, fixture_grasps) = if args.transferred {
        let f = support::Fixture::load(&args.category).map_err(anyhow::Error::msg)?;
        if f.category != args.category {
            bail!("the {} fixture is of category {}", args.category, f.category);
        }
        println!(
            "workload: {} grasps transferred onto a test {} ({:.4} m), KG-2",
            f.grasps.len(),
            f.category,
            f.size
        );
        (f.latent, f.size, GripperGeometry::JACO2_2F, Some(f.grasps))
    } else {
        (float.latents[0].clone(), args.scale, GripperGeometry::FRANKA, None)
    };
    let fdec = shape.dif.decoder(&z)?;
    let qdec = Decoder::new(model, &z)?;
    let ffield = Scaled { inner: fdec, scale };
    let qfield = Scaled { inner: qdec, scale };
    let grasps = fixture_grasps
        .unwrap_or_else(|| support::perturbed_grasps(&ffield, 0.9 * scale, args.seed ^ 11));
    if grasps.is_empty() {
        bail!("no chord grasps found on shape 0 at scale {scale}");
    }
    let config = RefineConfig::default();
    let mut fout = vec![RefinedGrasp::default(); grasps.len()];
    let mut qout = fout.clone();
    let (mut tf, mut tq) = (Vec::new(), Vec::new());
    for _ in 0..args.reps.max(1) {
        let t = Instant::now();
        refine_batch(&ffield, &gripper, &grasps, &config, &mut fout)?;
        tf.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        refine_batch(&qfield, &gripper, &grasps, &config, &mut qout)?;
        tq.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (mf, mq) = (median(tf), median(tq));
    println!(
        "refinement of {} grasps x {} steps, one thread: float {mf:.2} ms, quantized {mq:.2} ms (median of {}), quantized {:.2}x faster",
        grasps.len(),
        config.steps,
        args.reps.max(1),
        mf / mq
    );
    let both: Vec<(&RefinedGrasp, &RefinedGrasp)> =
        fout.iter().zip(&qout).filter(|(f, q)| f.is_valid() && q.is_valid()).collect();
    let moved = |r: &RefinedGrasp, g: &GraspPoints| {
        f64::from((r.grasp.p1 - g.p1).norm().max((r.grasp.p2 - g.p2).norm()))
    };
    let diffs: Vec<f64> = both
        .iter()
        .map(|(f, q)| {
            f64::from((f.grasp.p1 - q.grasp.p1).norm().max((f.grasp.p2 - q.grasp.p2).norm()))
        })
        .collect();
    let fm: Vec<f64> = fout.iter().zip(&grasps).map(|(r, g)| moved(r, g)).collect();
    println!(
        "{} grasps valid in both; refined contacts differ by median {:.3} mm (max {:.3} mm); float refinement moved contacts by median {:.3} mm; same kept step in {} of {}",
        both.len(),
        1e3 * median(diffs.clone()),
        1e3 * diffs.iter().copied().fold(0.0, f64::max),
        1e3 * median(fm),
        both.iter().filter(|(f, q)| f.best_step == q.best_step).count(),
        both.len()
    );
    println!(
        "mean L_anti before / after: float {:.4} / {:.4}, quantized {:.4} / {:.4}; selected grasp float {:?}, quantized {:?}",
        both.iter().map(|(f, _)| f.initial_loss.anti).sum::<f32>() / both.len().max(1) as f32,
        both.iter().map(|(f, _)| f.loss.anti).sum::<f32>() / both.len().max(1) as f32,
        both.iter().map(|(_, q)| q.initial_loss.anti).sum::<f32>() / both.len().max(1) as f32,
        both.iter().map(|(_, q)| q.loss.anti).sum::<f32>() / both.len().max(1) as f32,
        select_grasp(&fout, &config.weights),
        select_grasp(&qout, &config.weights)
    );
    Ok(())
}
