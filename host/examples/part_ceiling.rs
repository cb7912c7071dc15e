//! How much of the part-label agreement of issue 4's correspondence measure is lost to the
//! sampling alone: with the *exact* correspondence (each shape against its own surface, the
//! identity map: `nn::eval::exact_correspondence_agreement`), the fraction of a shape's 2000
//! target samples whose nearest source point carries the same part label, for sources of
//! several sizes. A thin wall (a bowl's 4 mm) puts the other face's points nearer than the own
//! face's when the source is sparse.
//!
//! Run: `cargo run --release -p transgrasp --example part_ceiling -- CATEGORY [SHAPES] [PLAN]`
//! (the first SHAPES held-out test objects, default 16, of the PLAN-shape plan, default 240: the
//! shapes of `train --evaluate-only --eval 16 --plan-shapes 240`).

use transgrasp::nn::data::{sample_test_objects, spec};
use transgrasp::nn::eval::{CORRESPONDENCE_TARGET_POINTS, exact_correspondence_agreement};
use transgrasp::samples::SampleCounts;
use transgrasp::shapes::Category;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let category: Category =
        args.get(1).map(String::as_str).unwrap_or("bowl").parse().map_err(anyhow::Error::msg)?;
    let shapes: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(16);
    let plan: usize = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(240);
    const SOURCES: [usize; 4] = [2000, 4000, 8000, 16000];
    let test = sample_test_objects(
        &spec(category, plan, shapes, 0),
        shapes,
        &SampleCounts::default(),
        0,
        &|| {},
    )?;
    println!(
        "{category:?}, {} test shapes of the {plan}-shape plan, {CORRESPONDENCE_TARGET_POINTS} target points:",
        test.len()
    );
    for n in SOURCES {
        let row = test
            .iter()
            .enumerate()
            .map(|(k, s)| exact_correspondence_agreement(s, n, k as u64))
            .collect::<Result<Vec<f32>, _>>()?;
        let mean = row.iter().sum::<f32>() / row.len().max(1) as f32;
        let worst = row.iter().copied().fold(f32::INFINITY, f32::min);
        println!(
            "  {n:>6} source points: agreement with the exact correspondence mean {mean:.3}, worst shape {worst:.3}"
        );
    }
    Ok(())
}
