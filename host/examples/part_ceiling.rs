//! How much of the part-label agreement of issue 4's correspondence measure is lost to the
//! sampling alone: with the *exact* correspondence (a shape against a second, disjoint sample
//! of itself, the identity map), the fraction of target points whose nearest source sample
//! carries the same part label, for source samples of several sizes. A thin wall (a bowl's 4 mm)
//! puts the other face's samples nearer than the own face's when the samples are sparse.
//!
//! Run: `cargo run --release -p transgrasp --example part_ceiling -- CATEGORY [SHAPES] [PLAN]`
//! (the first SHAPES test shapes, default 16, of the PLAN-shape plan, default 240: the shapes of
//! `train --evaluate-only --eval 16 --plan-shapes 240`).

use rayon::prelude::*;
use transgrasp::nn::data::{sample_split, spec};
use transgrasp::samples::SampleCounts;
use transgrasp::shapes::Category;
use transgrasp::shapes::dataset::Split;
use transgrasp_onboard::Vec3;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let category: Category =
        args.get(1).map(String::as_str).unwrap_or("bowl").parse().map_err(anyhow::Error::msg)?;
    let shapes: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(16);
    let plan: usize = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(240);
    const TARGET: usize = 2000;
    const SOURCES: [usize; 4] = [2000, 4000, 8000, 16000];
    let counts = SampleCounts { surface: 16000 + TARGET, ..SampleCounts::default() };
    let test = sample_split(&spec(category, plan, shapes, 0), Split::Test, &counts, 0, &|| {})?;
    let mut rows = vec![Vec::new(); SOURCES.len()];
    for s in &test {
        let size = s.shape.size();
        let label = |p: &[f32; 3]| s.shape.semantics(&(Vec3::new(p[0], p[1], p[2]) * size)).0;
        let (source, target) = s.samples.surface.split_at(16000);
        let target = &target[..TARGET];
        let target_labels: Vec<_> = target.iter().map(label).collect();
        for (row, &n) in rows.iter_mut().zip(&SOURCES) {
            let src = &source[..n];
            let src_labels: Vec<_> = src.iter().map(label).collect();
            let same = target
                .par_iter()
                .zip(&target_labels)
                .filter(|(p, l)| {
                    let near = src
                        .iter()
                        .enumerate()
                        .map(|(i, q)| (i, (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>()))
                        .min_by(|a, b| a.1.total_cmp(&b.1))
                        .map(|(i, _)| i);
                    near.is_some_and(|i| src_labels[i] == **l)
                })
                .count();
            row.push(same as f32 / TARGET as f32);
        }
    }
    println!(
        "{category:?}, {} test shapes of the {plan}-shape plan, {TARGET} target points:",
        test.len()
    );
    for (row, n) in rows.iter().zip(SOURCES) {
        let mean = row.iter().sum::<f32>() / row.len().max(1) as f32;
        let worst = row.iter().copied().fold(f32::INFINITY, f32::min);
        println!(
            "  {n:>6} source samples: agreement with the exact correspondence mean {mean:.3}, worst shape {worst:.3}"
        );
    }
    Ok(())
}
