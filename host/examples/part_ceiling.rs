//! How much of the part-label agreement of issue 4's correspondence measure is lost to the
//! sampling alone: with the *exact* correspondence (each shape against its own surface, the
//! identity map: `nn::eval::exact_correspondence_agreement`), the fraction of a shape's 2000
//! target samples whose nearest source point carries the same part label, for sources of
//! several sizes. A thin wall (a bowl's 4 mm) puts the other face's points nearer than the own
//! face's when the source is sparse.
//!
//! Across instances there is a second ceiling, whatever the map: a target point whose part the
//! source does not have (a bowl's foot against a footless source) can never agree. The example
//! prints it too, for the measure's first source and over every ordered pair.
//!
//! Run: `cargo run --release -p transgrasp --example part_ceiling -- CATEGORY [SHAPES] [PLAN]`
//! (the first SHAPES held-out test objects, default 16, of the PLAN-shape plan, default 240: the
//! shapes of `train --evaluate-only --eval 16 --plan-shapes 240`).

use std::collections::BTreeSet;

use transgrasp::nn::data::{sample_test_objects, spec};
use transgrasp::nn::eval::{CORRESPONDENCE_TARGET_POINTS, exact_correspondence_agreement};
use transgrasp::samples::SampleCounts;
use transgrasp::shapes::{Category, Part};
use transgrasp_onboard::Vec3;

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
    // The parts of each shape's surface samples (the first CORRESPONDENCE_TARGET_POINTS are
    // its target points), and the set of parts its surface has.
    let parts: Vec<Vec<Part>> = test
        .iter()
        .map(|s| {
            let size = s.shape.size();
            s.samples
                .surface
                .iter()
                .map(|p| s.shape.semantics(&Vec3::new(p[0] * size, p[1] * size, p[2] * size)).0)
                .collect()
        })
        .collect();
    let present: Vec<BTreeSet<Part>> = parts.iter().map(|p| p.iter().copied().collect()).collect();
    let ceiling = |src: usize, tgt: usize| {
        let target = &parts[tgt][..CORRESPONDENCE_TARGET_POINTS.min(parts[tgt].len())];
        let has = target.iter().filter(|p| present[src].contains(p)).count();
        has as f32 / target.len().max(1) as f32
    };
    let first: Vec<f32> = (1..test.len()).map(|t| ceiling(0, t)).collect();
    let pairs: Vec<f32> = (0..test.len())
        .flat_map(|s| (0..test.len()).filter(move |&t| t != s).map(move |t| (s, t)))
        .map(|(s, t)| ceiling(s, t))
        .collect();
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    println!(
        "  target points whose part the source has (the ceiling of any map): first source {:.3}, every ordered pair {:.3}",
        mean(&first),
        mean(&pairs)
    );
    Ok(())
}
