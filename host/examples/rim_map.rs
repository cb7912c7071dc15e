//! Where each held-out instance's parts land in template space: for the first SHAPES test
//! objects of a category, the code fitted to dense samples as the evaluation fits it, the
//! target points of the correspondence measure mapped by `x + D(z, x)`, and per part their
//! template-space height (z) and radius from the axis (mean and spread), with the instance's
//! wall thickness, height and foot. Instances whose rim (or floor) lands at different template
//! heights cannot agree there, whatever the nearest-point rule.
//!
//! Run: `cargo run --release -p transgrasp --example rim_map -- CATEGORY [SHAPES]
//! [FIT_LATENT_WEIGHT] [MODELS]` (the model in MODELS, default `assets/models`, fitted with its
//! training's latent weight unless given; the 240-shape plan's test objects, as `train
//! --evaluate-only --eval SHAPES`). The last line sums it up: the spread of the rims' mean
//! template heights over the instances against their own.

use std::collections::BTreeMap;
use std::path::Path;

use transgrasp::nn::data::{sample_test_objects, spec};
use transgrasp::nn::eval::CORRESPONDENCE_TARGET_POINTS;
use transgrasp::nn::fit::{FitConfig, FitTarget, FrozenDecoder};
use transgrasp::nn::io::ShapeModel;
use transgrasp::samples::SampleCounts;
use transgrasp::shapes::{Category, ShapeParams};
use transgrasp_onboard::Vec3;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let category: Category =
        args.get(1).map(String::as_str).unwrap_or("bowl").parse().map_err(anyhow::Error::msg)?;
    let shapes: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(16);
    let dir = args.get(4).map_or("assets/models", String::as_str);
    let model = ShapeModel::load(Path::new(dir), category.name())?;
    let mut fit = FitConfig::for_model(&model);
    if let Some(w) = args.get(3).and_then(|a| a.parse().ok()).filter(|w: &f32| *w > 0.0) {
        fit.latent_weight = w;
    }
    let test = sample_test_objects(
        &spec(category, 240, shapes, 0),
        shapes,
        &SampleCounts::default(),
        0,
        &|| {},
    )?;
    let frozen = FrozenDecoder::new(&model);
    // Per instance: the rim's mean template height and its own spread.
    let mut rims: Vec<[f32; 2]> = Vec::new();
    println!(
        "{category:?}: template-space height z and radius r of each part's target points (mean +- sd)"
    );
    for (k, s) in test.iter().enumerate() {
        let (z, _) = frozen.fit(FitTarget::Dense(&s.samples), &fit)?;
        let dec = model.dif.decoder(&z)?;
        let m = CORRESPONDENCE_TARGET_POINTS.min(s.samples.surface.len());
        let points = &s.samples.surface[..m];
        let mapped = dec.to_template(points);
        let size = s.shape.size();
        let mut by_part: BTreeMap<String, Vec<[f32; 2]>> = BTreeMap::new();
        for (p, q) in points.iter().zip(&mapped) {
            let part = s.shape.semantics(&Vec3::new(p[0] * size, p[1] * size, p[2] * size)).0;
            by_part
                .entry(format!("{part:?}"))
                .or_default()
                .push([q[2], (q[0] * q[0] + q[1] * q[1]).sqrt()]);
        }
        let what = match s.shape.params() {
            ShapeParams::Bowl(b) => format!(
                "wall {:.1} mm, height {:.0} mm, rim radius {:.0} mm, {}",
                b.wall * 1e3,
                b.height * 1e3 * s.shape.augmentation().height,
                b.rim_radius * 1e3 * s.shape.augmentation().mouth,
                if b.foot.is_some() { "foot" } else { "no foot" }
            ),
            other => format!("{:?}", other.category()),
        };
        println!("test object {k}: {what}, size {:.0} mm", size * 1e3);
        for (part, v) in &by_part {
            let n = v.len() as f32;
            let mean = |i: usize| v.iter().map(|x| x[i]).sum::<f32>() / n;
            let sd =
                |i: usize, m: f32| (v.iter().map(|x| (x[i] - m).powi(2)).sum::<f32>() / n).sqrt();
            let (mz, mr) = (mean(0), mean(1));
            let top = v.iter().map(|x| x[0]).fold(f32::NEG_INFINITY, f32::max);
            if part == "Rim" {
                rims.push([mz, sd(0, mz)]);
            }
            println!(
                "  {part:<10} {:>4} points: z {mz:+.4} +- {:.4} (top {top:+.4}), r {mr:.4} +- {:.4}",
                v.len(),
                sd(0, mz),
                sd(1, mr)
            );
        }
    }
    let n = rims.len().max(1) as f32;
    let mean = rims.iter().map(|r| r[0]).sum::<f32>() / n;
    let between = (rims.iter().map(|r| (r[0] - mean).powi(2)).sum::<f32>() / n).sqrt();
    let within = rims.iter().map(|r| r[1]).sum::<f32>() / n;
    let (lo, hi) =
        rims.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |a, r| (a.0.min(r[0]), a.1.max(r[0])));
    println!(
        "rims' mean template height over {} instances: {mean:+.4}, sd between instances {between:.4} (range {lo:+.4} .. {hi:+.4}), mean sd within one {within:.4}",
        rims.len()
    );
    Ok(())
}
