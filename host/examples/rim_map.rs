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
//! --evaluate-only --eval SHAPES`). Then the rims' summary, the spread of their mean template
//! heights over the instances against their own, and the template's own profile near the top:
//! the radii where T changes sign along four directions at each height (T alone: the
//! Deform-Net's last layer zeroed), and how far off it each part's mapped points are (|T|).

use std::collections::BTreeMap;
use std::path::Path;

use transgrasp::nn::data::{sample_test_objects, spec};
use transgrasp::nn::eval::CORRESPONDENCE_TARGET_POINTS;
use transgrasp::nn::fit::{FitConfig, FitTarget, FrozenDecoder};
use transgrasp::nn::io::ShapeModel;
use transgrasp::nn::train::{EXTREME_BAND, extreme_points};
use transgrasp::samples::SampleCounts;
use transgrasp::shapes::{Category, Part, ShapeParams};
use transgrasp_onboard::Vec3;

/// Shape-space distance from the axis within which a bottom point counts as the central floor
/// (inner face) or underside (outer face).
const FLOOR_RADIUS: f32 = 0.08;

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
    // Per instance: the mean template heights of its top and bottom bands (`--fit-extremes`'s).
    let mut extremes: Vec<[f32; 2]> = Vec::new();
    let mut template = model.dif.clone();
    if let Some(last) = template.deform.layers.last_mut() {
        last.weight.iter_mut().for_each(|w| *w = 0.0);
        last.bias.iter_mut().for_each(|b| *b = 0.0);
    }
    let t = template.decoder(&vec![0.0; template.latent_dim])?;
    println!(
        "{category:?}: template-space height z and radius r of each part's target points (mean +- sd)"
    );
    for (k, s) in test.iter().enumerate() {
        let (z, _) = frozen.fit(FitTarget::Dense(&s.samples), &fit)?;
        let dec = model.dif.decoder(&z)?;
        let m = CORRESPONDENCE_TARGET_POINTS.min(s.samples.surface.len());
        let points = &s.samples.surface[..m];
        // Every surface sample mapped once; the measure's target points are the first m.
        let all = dec.to_template(&s.samples.surface);
        let mapped = &all[..m];
        let band_height =
            |band: &[usize]| band.iter().map(|&k| all[k][2]).sum::<f32>() / band.len() as f32;
        extremes.push(extreme_points(&s.samples).each_ref().map(|b| band_height(b)));
        let size = s.shape.size();
        // Per part: template height, radius and |T| of each mapped point.
        let mut by_part: BTreeMap<Part, Vec<[f32; 3]>> = BTreeMap::new();
        let on_template = t.sdf_many(mapped);
        // The central floor's and underside's template heights (the bottom fifth, within
        // FLOOR_RADIUS of the axis: inner face, outer face) and their shape-space heights.
        let (mut floor, mut under) = (Vec::new(), Vec::new());
        for ((p, q), tq) in points.iter().zip(mapped).zip(&on_template) {
            let (part, c) = s.shape.semantics(&Vec3::new(p[0] * size, p[1] * size, p[2] * size));
            if c.height < 0.2 && (p[0] * p[0] + p[1] * p[1]).sqrt() < FLOOR_RADIUS {
                match part {
                    Part::InnerWall => floor.push([q[2], p[2]]),
                    Part::OuterWall => under.push([q[2], p[2]]),
                    _ => {}
                }
            }
            by_part.entry(part).or_default().push([
                q[2],
                (q[0] * q[0] + q[1] * q[1]).sqrt(),
                tq.abs(),
            ]);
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
        println!(
            "test object {k}: {what}, size {:.0} mm; mean |T| at its mapped points {:.4}",
            size * 1e3,
            on_template.iter().map(|v| v.abs()).sum::<f32>() / on_template.len().max(1) as f32
        );
        // NaN (printed as such) when the band has no point: a wide floor fillet.
        let mean2 = |v: &[[f32; 2]], i: usize| v.iter().map(|x| x[i]).sum::<f32>() / v.len() as f32;
        let rim = by_part
            .get(&Part::Rim)
            .map_or(f32::NAN, |v| v.iter().map(|x| x[0]).sum::<f32>() / v.len().max(1) as f32);
        let (f, u) = (mean2(&floor, 0), mean2(&under, 0));
        println!(
            "  template heights: rim {rim:+.4}, floor {f:+.4} ({} points), underside {u:+.4} ({}); rim - floor {:.4}, floor - underside {:.4} (in shape space {:.4})",
            floor.len(),
            under.len(),
            rim - f,
            f - u,
            mean2(&floor, 1) - mean2(&under, 1)
        );
        for (part, v) in &by_part {
            let n = v.len() as f32;
            let mean = |i: usize| v.iter().map(|x| x[i]).sum::<f32>() / n;
            let sd =
                |i: usize, m: f32| (v.iter().map(|x| (x[i] - m).powi(2)).sum::<f32>() / n).sqrt();
            let (mz, mr) = (mean(0), mean(1));
            let top = v.iter().map(|x| x[0]).fold(f32::NEG_INFINITY, f32::max);
            if *part == Part::Rim {
                rims.push([mz, sd(0, mz)]);
            }
            println!(
                "  {:<10} {:>4} points: z {mz:+.4} +- {:.4} (top {top:+.4}), r {mr:.4} +- {:.4}, |T| {:.4}",
                part.name(),
                v.len(),
                sd(0, mz),
                sd(1, mr),
                mean(2)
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
    let n = extremes.len().max(1) as f32;
    let [top, bottom] = [0, 1].map(|i| extremes.iter().map(|e| e[i]).sum::<f32>() / n);
    let sd =
        |i: usize, m: f32| (extremes.iter().map(|e| (e[i] - m).powi(2)).sum::<f32>() / n).sqrt();
    println!(
        "top and bottom bands (within {EXTREME_BAND} of each instance's highest and lowest sample): mean template heights {top:+.4} (sd {:.4}) and {bottom:+.4} (sd {:.4}): `--fit-extremes W,{top:.4},{bottom:.4}`",
        sd(0, top),
        sd(1, bottom)
    );
    println!(
        "the template's surface along +x, +y, -x and -y (radii where T changes sign), by height:"
    );
    const STEPS: usize = 400;
    for k in 0..=16 {
        for (ax, ay, name) in
            [(1.0f32, 0.0f32, "+x"), (0.0, 1.0, "+y"), (-1.0, 0.0, "-x"), (0.0, -1.0, "-y")]
        {
            let z = lo - 0.03 + k as f32 * 0.005;
            let line: Vec<[f32; 3]> = (0..=STEPS)
                .map(|i| {
                    let r = 0.45 * i as f32 / STEPS as f32;
                    [ax * r, ay * r, z]
                })
                .collect();
            let v = t.sdf_many(&line);
            let crossings: Vec<String> = v
                .windows(2)
                .zip(&line)
                .filter(|(w, _)| (w[0] < 0.0) != (w[1] < 0.0))
                .map(|(w, p)| {
                    format!(
                        "{:.3}{}",
                        (p[0] * p[0] + p[1] * p[1]).sqrt(),
                        if w[1] < 0.0 { " in" } else { " out" }
                    )
                })
                .collect();
            println!("  z {z:+.3} {name}: {}", crossings.join(", "));
        }
    }
    Ok(())
}
