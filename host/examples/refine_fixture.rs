//! Writes the refinement workload of the pipeline as fixtures for the onboard `refine` bench:
//! for each category, the first generated test object of the shipped model's test split, one
//! view as `transgrasp eval --seed SEED` renders it (table kept), estimated as `transgrasp
//! estimate` does (KG-2, `jaco2-2f`), up to the transfer: the code and size the pose fit found
//! and the transferred grasps (object frame, metres) that the refinement stage then refines.
//!
//! `cargo run --release -p transgrasp --example refine_fixture -- [OUT_DIR] [SEED]` (defaults
//! `onboard/benches/data` and 0). The files are plain text (`Fixture` in
//! `onboard/benches/support/mod.rs` writes and reads them), so that the onboard crate reads them
//! without a JSON dependency.

use std::path::PathBuf;

use anyhow::{Context, bail};
use transgrasp::cli::eval::{view_options, view_seed};
use transgrasp::gripper;
use transgrasp::render::{NoiseModel, Renderer};
use transgrasp::shapes::Category;
use transgrasp::shapes::dataset::build;
use transgrasp::transfer::pipeline::{CategoryAssets, EstimateOptions, UpPrior, estimate};
use transgrasp_protocol::gripper::GripperGeometry;

// The onboard benches' support: the fixture format and the digest `refine_profile` prints.
#[path = "../../onboard/benches/support/mod.rs"]
mod support;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let out_dir = PathBuf::from(a.get(1).map_or("onboard/benches/data", |s| s.as_str()));
    let seed: u64 = a.get(2).map_or(Ok(0), |s| s.parse())?;
    let g = gripper::load("jaco2-2f")?;
    if g.geometry != GripperGeometry::JACO2_2F {
        bail!("gripper file jaco2-2f differs from GripperGeometry::JACO2_2F, which the bench uses");
    }
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    for category in [Category::Mug, Category::Bottle, Category::Bowl] {
        let assets = CategoryAssets::load_shipped(category, &g)?;
        let Some(p) = assets.model.test_shapes(category, 1).into_iter().next() else {
            bail!("{}: the dataset plan has no test shape", category.name());
        };
        let shape = build(category, &p)?;
        let mesh = shape.mesh(shape.recommended_resolution(64))?;
        let view_seed = view_seed(seed, 0);
        let view = Renderer::new(&mesh, shape.size(), view_options(NoiseModel::None))?
            .render_view(0, view_seed);
        let opts = EstimateOptions {
            up: UpPrior::TableAuto,
            seed: view_seed,
            ..EstimateOptions::default()
        };
        let est = estimate(&assets, &view.cloud.points, &opts)?;
        let (z, size) = (&est.pose.latent, est.pose.pose.scale);
        let idx = assets.candidate_indices(opts.candidates, opts.seed);
        let stage = assets.transfer(&idx, z, size, opts.resolution)?;
        let grasps = &stage.transferred.grasps;

        let fixture = support::Fixture {
            category: category.name().to_string(),
            size,
            latent: z.clone(),
            grasps: grasps.clone(),
        };
        let text = fixture.to_text(&format!(
            "{} test shape {} (base {}), view seed {view_seed}, estimated code and size, {} \
             transferred grasps (object frame, m), written by `cargo run --release -p transgrasp \
             --example refine_fixture`",
            category.name(),
            p.index,
            p.base,
            grasps.len()
        ));
        // The refinement stage on exactly this input, and the digest `refine_profile` prints
        // for the fixture (`TGQ_FIXTURE=<category>`), to check that the bench refines it alike.
        let refined = assets.refine(grasps, z, size, &opts.refine)?;
        println!("{}: digest: {}", category.name(), support::digest(&refined));
        let path = out_dir.join(format!("transferred-{}.txt", category.name()));
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        println!(
            "{}: {} grasps, size {size:.4} m, refine stage in the estimate {:.1} ms -> {}",
            category.name(),
            grasps.len(),
            est.timings.iter().find(|(s, _)| *s == "refine").map_or(f64::NAN, |t| t.1),
            path.display()
        );
    }
    Ok(())
}
