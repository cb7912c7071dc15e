//! `transgrasp train --category mug|bottle|bowl [--quick] [--seed S] [--out DIR]`: generates the
//! category's training shapes, trains the DIF-Decoder (auto-decoder) and the Shape Encoder, and
//! writes `<out>/<category>.safetensors` + `<out>/<category>.json` (config, loss curves, times,
//! the command line). With `--eval N` it then measures the model on N held-out shapes and writes
//! `<out>/<category>.eval.json`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use super::BadInput;
use crate::nn::data::{
    MeshPlacement, sample_mesh_folder, sample_split, sample_test_objects, spec, test_plan_shapes,
};
use crate::nn::eval::{SURFACE_RESOLUTION, evaluate, evaluate_meshes, evaluation_steps};
use crate::nn::fit::{ExtremeTarget, FitConfig};
use crate::nn::io::ShapeModel;
use crate::nn::train::{
    EarlyWeight, GradientMethod, Progress, TrainConfig, default_model_config, train_model,
};
use crate::samples::SampleCounts;
use crate::shapes::Category;
use crate::shapes::dataset::{DatasetSpec, Split};

/// Arguments of `transgrasp train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Category: mug, bottle or bowl.
    #[arg(long)]
    pub category: Category,
    /// A few-minute run (fewer shapes and steps) to check the pipeline.
    #[arg(long)]
    pub quick: bool,
    /// Seed of the dataset and of every training draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder of the model files.
    #[arg(long, default_value = "assets/models")]
    pub out: PathBuf,
    /// Training shapes (after augmentation); default 240 (quick: 40).
    #[arg(long)]
    pub shapes: Option<usize>,
    /// DIF-Decoder steps; default 2400, 9600 for bottles (quick: 300).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Encoder steps; default 1500, 3000 for bottles (quick: 150).
    #[arg(long)]
    pub encoder_steps: Option<usize>,
    /// Weight of the latent penalty mean(z^2) (default: the config's).
    #[arg(long)]
    pub latent_weight: Option<f32>,
    /// Adam learning rate of the DIF-Decoder networks (default: the config's).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Weight of the template normal consistency term, 1 - cos(grad T(x + D), n) on the
    /// surface (default 100, REFERENCE's; 1 for bowls, measured).
    #[arg(long)]
    pub template_normal_weight: Option<f32>,
    /// Another template normal weight for the first fraction of the decoder's steps, WEIGHT,UNTIL
    /// (e.g. 30,0.5: x30 for the first half, then `--template-normal-weight`'s); default none.
    #[arg(long, value_delimiter = ',', value_name = "WEIGHT,UNTIL")]
    pub template_normal_early: Option<Vec<f32>>,
    /// Weight of the deformation smoothness term, the norm of D's Jacobian (default 5, 4 for
    /// bowls: REFERENCE's).
    #[arg(long)]
    pub deform_smooth_weight: Option<f32>,
    /// Weight of the template eikonal term, | |grad T(x + D)| - 1 | on every point (default 0).
    #[arg(long)]
    pub template_eikonal_weight: Option<f32>,
    /// The gradient norm the template eikonal term asks of T (default 1, a distance field;
    /// 0.5 asks for a template whose walls are twice as thick as the instances').
    #[arg(long)]
    pub template_eikonal_target: Option<f32>,
    /// The evaluation's latent fitting: weight of mean(z^2) (default: the model's training
    /// weight, 1e4). Evaluation only (`--eval`, `--meshes`); lower trusts dense samples more
    /// (MEASUREMENTS issue 4: the bowl's part agreement 0.891 at 1e4, 0.923 at 100).
    #[arg(long)]
    pub fit_latent_weight: Option<f32>,
    /// The evaluation's latent fitting: weight of training's normal term, 1 - cos(grad sdf,
    /// n) on the dense samples' surface points (default: the model's training weight, 100; 0:
    /// the SDF alone, as before 2026-12-25). Evaluation only (MEASUREMENTS issue 4: the bowl's
    /// part agreement 0.891 with the SDF alone, 0.916 with the normals).
    #[arg(long)]
    pub fit_normal_weight: Option<f32>,
    /// The evaluation's latent fitting: pull each dense target's top and bottom (its surface
    /// points within 0.01 of its highest and lowest) to these template heights, WEIGHT,TOP,BOTTOM
    /// (squared distances of their mean x_z + D_z; default none). Evaluation only; `cargo run
    /// --example rim_map` prints where they land unpulled
    #[arg(long, value_delimiter = ',', value_name = "WEIGHT,TOP[,BOTTOM]")]
    pub fit_extremes: Option<Vec<f32>>,
    /// The evaluation's correspondence: also measure it with every target's code fitted again
    /// for each of its sources, aligned to that source's map in template space, with this
    /// weight on the two maps' Chamfer distance (default none; the report's
    /// `part_agreement_aligned`; one more fit per ordered pair, ~5 minutes for 16 shapes),
    /// and optionally the weight of the normals in its nearest-point searches (default 0, the
    /// positions alone; 0.1 keeps a thin wall's faces apart). Evaluation only
    #[arg(long, value_delimiter = ',', value_name = "WEIGHT[,FACING]")]
    pub fit_align: Option<Vec<f32>>,
    /// Weight of a deformation-offset term, mean |D(z, x)|^2 on every point (default 0;
    /// REFERENCE has none).
    #[arg(long)]
    pub deform_offset_weight: Option<f32>,
    /// Weight of an extremes-consistency term: the variance over a step's shapes of the mean
    /// template height of each one's topmost (and lowest) surface points, x_z + D_z (default 0;
    /// REFERENCE has none): against rims that land at different template heights
    #[arg(long)]
    pub extreme_weight: Option<f32>,
    /// Weight of a pairwise alignment term: for each of a step's shapes and the next, the
    /// two-sided template-space Chamfer distance (squared) between their mapped surfaces
    /// (default 0; REFERENCE has none): the training form of --fit-align
    #[arg(long)]
    pub pair_align_weight: Option<f32>,
    /// Standard deviations of the training samples' near-surface noise, tight and wide, in
    /// shape-space units (fractions of the object size; default 0.008,0.025). Training only
    /// (the measurements keep the default). A bowl's 4 mm wall is about 0.017: tighter noise
    /// did not improve its correspondence (MEASUREMENTS issue 4).
    #[arg(long, value_delimiter = ',', value_name = "TIGHT,WIDE")]
    pub near_sigma: Option<Vec<f32>>,
    /// Width of every hidden layer of the Template-Net and the Deform-Net (default 32, three
    /// layers each; the models shipped before 2026-12-22 were 64 wide). A narrower model costs the pose fit, the surface and the onboard
    /// refinement about width^2 less per point.
    #[arg(long)]
    pub width: Option<usize>,
    /// Width of the Template-Net's hidden layers alone (default --width's): a template with
    /// more room for thin walls and rims than the deformation has to slide with
    #[arg(long)]
    pub template_width: Option<usize>,
    /// SIREN frequency w0 of the Deform-Net's sine layers (default 30, REFERENCE's): a lower
    /// one limits the deformation to smoother, lower-frequency fields.
    #[arg(long)]
    pub deform_w0: Option<f32>,
    /// SIREN frequency w0 of the Template-Net's sine layers (default 30, REFERENCE's).
    #[arg(long)]
    pub template_w0: Option<f32>,
    /// The code conditions every Deform-Net layer (a per-object bias each), not only the first.
    #[arg(long)]
    pub deform_condition_all: bool,
    /// A per-object level offset of the SDF from the code, sdf = T(x + D) + c(z) (a wall
    /// thinner or thicker than the template's without a deformation across it).
    #[arg(long)]
    pub level_offset: bool,
    /// With `--evaluate-only`: take the held-out shapes of a dataset plan with this many
    /// training shapes (at least the model's own, so that none is a training shape), to
    /// measure two models trained on different counts on the same shapes.
    #[arg(long)]
    pub plan_shapes: Option<usize>,
    /// Measure on this many held-out shapes after training (0: skip).
    #[arg(long, default_value_t = 0)]
    pub eval: usize,
    /// Do not train: load `<out>/<category>` and measure it on `--eval` held-out shapes of the
    /// dataset it was trained on (same seed and training-set size).
    #[arg(long)]
    pub evaluate_only: bool,
    /// With `--evaluate-only`: also measure reconstruction on the meshes (OBJ / STL / PLY, z up,
    /// metres) in this folder, e.g. ../shared/meshes/real/mug; writes `<out>/<category>.real.json`.
    #[arg(long)]
    pub meshes: Option<PathBuf>,
    /// With --meshes, the frame each mesh is measured in: fit (its category's canonical frame,
    /// fitted to the whole mesh, `pose::canonical_mesh`, as `eval --meshes` does) or file (its
    /// bounding box's, as until 2026-12-23).
    #[arg(long, value_enum, default_value_t = super::MeshFrame::Fit)]
    pub mesh_frame: super::MeshFrame,
    /// Surface-extraction cells per side for the measurements.
    #[arg(long, default_value_t = SURFACE_RESOLUTION)]
    pub resolution: usize,
    /// How the normal and eikonal terms get the SDF's input gradient: `tangent` (exact,
    /// forward-mode tangents; the default) or `fd` (central finite differences of step
    /// `--fd-step`). The template-normal and smoothness terms always use tangents.
    #[arg(long, value_enum, default_value_t = GradientChoice::Tangent)]
    pub gradient: GradientChoice,
    /// Step of `--gradient fd` (shape-space units; the shapes fit in [-0.5, 0.5]^3).
    #[arg(long, default_value_t = 1e-3)]
    pub fd_step: f32,
}

/// `--gradient`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GradientChoice {
    /// Exact forward-mode tangents.
    Tangent,
    /// Central finite differences.
    Fd,
}

/// The default model of `category`, its DIF-Decoder's hidden layers `[deform, template]`
/// wide and its sine layers' frequencies `[deform, template]` w0 where given (`--width`,
/// `--template-width`, `--deform-w0`, `--template-w0`).
fn model_config(
    category: &str,
    width: [Option<usize>; 2],
    w0: [Option<f32>; 2],
) -> anyhow::Result<crate::nn::io::ModelConfig> {
    let mut config = default_model_config(category);
    let [deform_width, template_width] = width;
    for (flag, width, mlp) in [
        ("--width", deform_width, &mut config.deform.mlp),
        ("--template-width", template_width, &mut config.template.mlp),
    ] {
        if let Some(w) = width {
            if !(4..=transgrasp_onboard::quant::format::MAX_WIDTH).contains(&w) {
                return Err(BadInput(format!(
                    "{flag} {w}: give a width from 4 to {} (the onboard format's widest layer)",
                    transgrasp_onboard::quant::format::MAX_WIDTH
                ))
                .into());
            }
            mlp.hidden = vec![w; mlp.hidden.len()];
        }
    }
    let [deform_w0, template_w0] = w0;
    for (flag, w0, mlp) in [
        ("--deform-w0", deform_w0, &mut config.deform.mlp),
        ("--template-w0", template_w0, &mut config.template.mlp),
    ] {
        if let Some(w0) = w0 {
            if !(0.5..=100.0).contains(&w0) {
                return Err(BadInput(format!(
                    "{flag} {w0}: give a SIREN frequency from 0.5 to 100 (default 30)"
                ))
                .into());
            }
            mlp.w0 = w0;
        }
    }
    Ok(config)
}

/// The network-shape flags given (`--evaluate-only` takes the networks from the model file,
/// so there they would be silently ignored).
fn architecture_flags(args: &Args) -> Vec<&'static str> {
    [
        ("--width", args.width.is_some()),
        ("--template-width", args.template_width.is_some()),
        ("--deform-w0", args.deform_w0.is_some()),
        ("--template-w0", args.template_w0.is_some()),
        ("--deform-condition-all", args.deform_condition_all),
        ("--level-offset", args.level_offset),
    ]
    .into_iter()
    .filter_map(|(flag, given)| given.then_some(flag))
    .collect()
}

/// `--template-normal-early WEIGHT,UNTIL`, checked.
fn early_weight(v: Option<&[f32]>) -> anyhow::Result<Option<EarlyWeight>> {
    match v {
        None => Ok(None),
        Some(&[weight, until])
            if weight.is_finite() && weight >= 0.0 && (0.0..=1.0).contains(&until) =>
        {
            Ok(Some(EarlyWeight { weight, until }))
        }
        Some(v) => Err(BadInput(format!(
            "--template-normal-early {v:?}: give WEIGHT,UNTIL, a finite weight >= 0 and the \
             fraction of the steps it holds for, in [0, 1] (e.g. 30,0.5)"
        ))
        .into()),
    }
}

/// The training samples' counts, with `--near-sigma` if given.
fn training_counts(near_sigma: Option<&[f32]>) -> anyhow::Result<SampleCounts> {
    let mut counts = SampleCounts::default();
    match near_sigma {
        None => {}
        Some(&[tight, wide])
            if tight > 0.0 && wide > 0.0 && tight.is_finite() && wide.is_finite() =>
        {
            counts.near_sigma = [tight, wide];
        }
        Some(v) => {
            return Err(BadInput(format!(
                "--near-sigma {v:?}: give two positive finite standard deviations, TIGHT,WIDE \
                 (fractions of the object size, e.g. 0.008,0.025)"
            ))
            .into());
        }
    }
    Ok(counts)
}

/// Measures `model` on `n_test` held-out shapes of `dataset` and writes `<out>/<name>.eval.json`.
fn run_eval(model: &ShapeModel, dataset: &DatasetSpec, args: &Args) -> anyhow::Result<()> {
    let name = args.category.name();
    let counts = SampleCounts::default();
    let pb = bar(args.eval, "test shapes");
    let test = sample_test_objects(dataset, args.eval, &counts, 1, &|| pb.inc(1))
        .with_context(|| format!("generating the {name} test shapes"))?;
    pb.finish();
    let fit = args.eval_fit(model)?;
    let pb = bar(evaluation_steps(test.len(), &fit), "evaluate");
    let report = evaluate(model, &test, &fit, args.resolution, args.seed, &mut || pb.inc(1))?;
    pb.finish();
    write_report(&args.out.join(format!("{name}.eval.json")), &report)
}

/// Measures `model`'s reconstruction on the meshes in `dir`, writes `<out>/<name>.real.json`.
fn run_mesh_eval(model: &ShapeModel, dir: &std::path::Path, args: &Args) -> anyhow::Result<()> {
    let name = args.category.name();
    if !dir.is_dir() {
        return Err(BadInput(format!("--meshes {} is not a folder", dir.display())).into());
    }
    // Each scan in its category's canonical frame, where the model's shapes are (a mug's body
    // centred, its handle along +x; a scan's bounding box puts a mug's origin 17-19 mm off).
    // (Made only when asked for: the prior copies the decoder's weights.)
    let canonical = match args.mesh_frame {
        super::MeshFrame::Fit => Some((
            crate::pose::DifPrior::new(&model.dif),
            model.encoder.as_ref().context("the model has no Shape Encoder")?,
            model.mean_code(),
        )),
        super::MeshFrame::File => None,
    };
    let place = canonical.as_ref().map(|(prior, encoder, mean)| {
        move |mesh: &crate::mesh::TriMesh| {
            crate::pose::canonical_mesh(
                mesh,
                prior,
                &crate::transfer::pipeline::EncoderInit(encoder),
                mean,
                args.category,
            )
            .map(|(m, _)| m)
            .map_err(|e| format!("fitting its canonical frame: {e}"))
        }
    });
    let place = place.as_ref().map(|p| p as MeshPlacement<'_>);
    let meshes = sample_mesh_folder(dir, &SampleCounts::default(), 1, args.seed, place)
        .with_context(|| format!("sampling the meshes in {}", dir.display()))?;
    let pb = bar(meshes.len(), "meshes");
    let report = evaluate_meshes(
        model,
        &meshes,
        &args.eval_fit(model)?,
        args.resolution,
        args.seed,
        &mut || pb.inc(1),
    )?;
    pb.finish();
    write_report(&args.out.join(format!("{name}.real.json")), &report)
}

/// Writes a measurement report as pretty JSON to `path` and prints it.
fn write_report(path: &std::path::Path, report: &impl serde::Serialize) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(report)?;
    std::fs::write(path, json.clone() + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!("{json}");
    Ok(())
}

/// DIF-Decoder steps of a bottle model (the other categories keep `TrainConfig`'s).
const BOTTLE_STEPS: usize = 9600;
/// Shape Encoder steps of a bottle model.
const BOTTLE_ENCODER_STEPS: usize = 3000;

/// Rendered partial views per training shape for the encoder (REFERENCE renders 100).
const VIEWS_PER_SHAPE: usize = 12;

fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{elapsed_precise}] {bar:40} {pos}/{len} {msg} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Runs `transgrasp train`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let t_all = Instant::now();
    let mut cfg = if args.quick { TrainConfig::quick() } else { TrainConfig::default() };
    cfg.seed = args.seed;
    if let Some(s) = args.steps {
        cfg.steps = s;
    } else if args.category == Category::Bottle && !args.quick {
        // The bottle's part boundaries (shoulder, neck) correspond better the longer the
        // decoder trains: part agreement on 16 held-out instances 0.934 / 0.941 / 0.951 at
        // 2400 / 4800 / 9600 steps (docs/MEASUREMENTS.md issue 4, 2026-12-23), about ten
        // minutes on two cores.
        cfg.steps = BOTTLE_STEPS;
    }
    if let Some(s) = args.encoder_steps {
        cfg.encoder_steps = s;
    } else if args.category == Category::Bottle && !args.quick {
        // The longer-trained decoder's codes take the encoder longer to regress: its Chamfer-L1
        // on one view 0.0146 at 1500 steps, 0.0110 at 3000 (the 2400-step decoder's: 0.0118).
        cfg.encoder_steps = BOTTLE_ENCODER_STEPS;
    }
    if let Some(w) = args.latent_weight {
        if !(w >= 0.0 && w.is_finite()) {
            return Err(
                BadInput(format!("--latent-weight {w} must be a non-negative number")).into()
            );
        }
        cfg.weights.latent = w;
    }
    if let Some(lr) = args.lr {
        if !(lr > 0.0 && lr.is_finite()) {
            return Err(BadInput(format!("--lr {lr} must be a positive number")).into());
        }
        cfg.lr = lr;
    }
    cfg.gradient = match args.gradient {
        GradientChoice::Tangent => GradientMethod::Tangent,
        GradientChoice::Fd => {
            if !(args.fd_step > 0.0 && args.fd_step <= 0.05) {
                return Err(BadInput(format!(
                    "--fd-step {}: must be in (0, 0.05] (shape-space units; 1e-3 is the default)",
                    args.fd_step
                ))
                .into());
            }
            GradientMethod::FiniteDifference { h: args.fd_step }
        }
    };
    if args.category == Category::Bowl {
        // REFERENCE: deformation smoothness 4 for bowls, 5 otherwise.
        cfg.weights.deform_smooth = 4.0;
        // Template normal consistency 1 for bowls (REFERENCE's 100 elsewhere): measured on
        // the bowl (docs/MEASUREMENTS.md issue 4, 2026-12-22/23, weights 0 - 300), part
        // agreement 0.758 (100) -> 0.917 (1), over every pair of test shapes 0.711 -> 0.908,
        // Chamfer-L1 0.0128 -> 0.0114, Table 1 transfer + refine as good. A thin wall's two
        // faces need not map to the template's normals as tightly as they need to keep apart.
        cfg.weights.template_normal = 1.0;
    }
    for (flag, weight, slot, default) in [
        (
            "--template-normal-weight",
            args.template_normal_weight,
            &mut cfg.weights.template_normal,
            "100",
        ),
        ("--deform-smooth-weight", args.deform_smooth_weight, &mut cfg.weights.deform_smooth, "5"),
        (
            "--template-eikonal-weight",
            args.template_eikonal_weight,
            &mut cfg.weights.template_eikonal,
            "0",
        ),
        ("--deform-offset-weight", args.deform_offset_weight, &mut cfg.weights.deform_offset, "0"),
        ("--extreme-weight", args.extreme_weight, &mut cfg.weights.extreme_consistency, "0"),
        ("--pair-align-weight", args.pair_align_weight, &mut cfg.weights.pair_alignment, "0"),
    ] {
        if let Some(w) = weight {
            if !(w.is_finite() && w >= 0.0) {
                return Err(BadInput(format!(
                    "{flag} {w}: give a finite weight >= 0 ({default} is the default)"
                ))
                .into());
            }
            *slot = w;
        }
    }
    cfg.weights.template_eikonal_target = template_eikonal_target(args.template_eikonal_target)?;
    cfg.weights.template_normal_early = early_weight(args.template_normal_early.as_deref())?;
    fit_latent_weight(args.fit_latent_weight)?;
    fit_normal_weight(args.fit_normal_weight)?;
    fit_extremes(args.fit_extremes.as_deref())?;
    fit_align(args.fit_align.as_deref())?;
    if args.evaluate_only {
        let fixed = architecture_flags(&args);
        if !fixed.is_empty() {
            return Err(BadInput(format!(
                "{}: with --evaluate-only the networks are the model file's (in --out); drop \
                 them, or train a model with them first",
                fixed.join(", ")
            ))
            .into());
        }
        if args.eval == 0 && args.meshes.is_none() {
            return Err(BadInput(
                "--evaluate-only needs --eval N (N held-out shapes) or --meshes DIR".into(),
            )
            .into());
        }
        let name = args.category.name();
        let model = ShapeModel::load(&args.out, name)
            .with_context(|| format!("loading the {name} model from {}", args.out.display()))?;
        let n_train = model.config.report.as_ref().map_or(0, |r| r.n_shapes);
        let seed = model.config.train.as_ref().map_or(args.seed, |t| t.seed);
        if n_train == 0 {
            return Err(BadInput(format!("{name}.json records no training-set size")).into());
        }
        if let Some(dir) = &args.meshes {
            run_mesh_eval(&model, dir, &args)?;
        }
        if args.eval == 0 {
            return Ok(());
        }
        let plan = test_plan_shapes(args.category, n_train, args.plan_shapes).map_err(BadInput)?;
        return run_eval(&model, &spec(args.category, plan, args.eval, seed), &args);
    }
    let n_train = args.shapes.unwrap_or(if args.quick { 40 } else { 240 });
    if n_train == 0 {
        return Err(BadInput("--shapes must be at least 1".into()).into());
    }
    let n_test = args.eval.max(1);
    if !(4..=512).contains(&args.resolution) {
        return Err(BadInput(format!("--resolution {} is outside 4..=512", args.resolution)).into());
    }
    let name = args.category.name();
    let dataset = spec(args.category, n_train, n_test, args.seed);
    let counts = training_counts(args.near_sigma.as_deref())?;

    let t0 = Instant::now();
    let pb = bar(n_train, "shapes");
    let data = sample_split(&dataset, Split::Train, &counts, VIEWS_PER_SHAPE, &|| {
        pb.inc(1);
    })
    .with_context(|| format!("generating the {name} training shapes"))?;
    pb.finish();
    let data_seconds = t0.elapsed().as_secs_f64();
    let samples: Vec<_> = data.iter().map(|s| s.samples.clone()).collect();
    let views: Vec<_> = data.iter().map(|s| s.views.clone()).collect();

    let dec_bar = bar(cfg.steps, "decoder");
    let enc_bar = bar(cfg.encoder_steps, "encoder");
    let mut progress = |p: Progress| match p {
        Progress::Decoder { step, loss, .. } => {
            dec_bar.set_position(step as u64);
            if step % 10 == 0 {
                dec_bar.set_message(format!("loss {loss:.2}"));
            }
        }
        Progress::Encoder { step, loss, .. } => {
            enc_bar.set_position(step as u64);
            if step % 10 == 0 {
                enc_bar.set_message(format!("L1x100 {loss:.3}"));
            }
        }
    };
    let mut config = model_config(
        name,
        [args.width, args.template_width.or(args.width)],
        [args.deform_w0, args.template_w0],
    )?;
    config.deform.condition_all = args.deform_condition_all;
    config.deform.level = args.level_offset;
    let mut model = train_model(name, &config, &samples, &views, &cfg, &mut progress)
        .with_context(|| format!("training the {name} model"))?;
    dec_bar.finish();
    enc_bar.finish();
    if let Some(r) = model.config.report.as_mut() {
        r.command = std::env::args().collect::<Vec<_>>().join(" ");
    }
    model
        .save(&args.out)
        .with_context(|| format!("writing the {name} model to {}", args.out.display()))?;
    println!(
        "{name}: {n_train} shapes sampled in {data_seconds:.0} s, decoder {:.0} s, encoder {:.0} s, total {:.0} s -> {}",
        model.config.report.as_ref().map_or(0.0, |r| r.decoder_seconds),
        model.config.report.as_ref().map_or(0.0, |r| r.encoder_seconds),
        t_all.elapsed().as_secs_f64(),
        args.out.join(format!("{name}.safetensors")).display()
    );

    if args.eval > 0 {
        run_eval(&model, &dataset, &args)?;
    }
    Ok(())
}

impl Args {
    /// [`eval_fit`] with this command line's `--fit-*` flags.
    fn eval_fit(&self, model: &ShapeModel) -> anyhow::Result<FitConfig> {
        eval_fit(
            model,
            self.fit_latent_weight,
            self.fit_normal_weight,
            self.fit_extremes.as_deref(),
            self.fit_align.as_deref(),
        )
    }
}

/// The evaluation's fitting: the model's training balance ([`FitConfig::for_model`]: its SDF,
/// normal and latent weights; the dense samples carry their surface normals), with
/// `--fit-latent-weight` and `--fit-normal-weight` (finite, >= 0) in place of those if given,
/// and `--fit-extremes`' pull if given.
fn eval_fit(
    model: &ShapeModel,
    latent_weight: Option<f32>,
    normal_weight: Option<f32>,
    extremes: Option<&[f32]>,
    align: Option<&[f32]>,
) -> anyhow::Result<FitConfig> {
    let mut fit = FitConfig::for_model(model);
    fit.extremes = fit_extremes(extremes)?;
    if let Some((w, facing)) = fit_align(align)? {
        fit.align_weight = w;
        fit.align_facing = facing;
    }
    if let Some(w) = fit_latent_weight(latent_weight)? {
        fit.latent_weight = w;
    }
    if let Some(w) = fit_normal_weight(normal_weight)? {
        fit.normal_weight = w;
    }
    Ok(fit)
}

/// `--fit-extremes WEIGHT,TOP,BOTTOM`, checked.
fn fit_extremes(v: Option<&[f32]>) -> anyhow::Result<Option<ExtremeTarget>> {
    match v {
        None => Ok(None),
        Some(&[weight, top]) if weight.is_finite() && weight >= 0.0 && top.is_finite() => {
            Ok(Some(ExtremeTarget { weight, top, bottom: None }))
        }
        Some(&[weight, top, bottom])
            if weight.is_finite() && weight >= 0.0 && top.is_finite() && bottom.is_finite() =>
        {
            Ok(Some(ExtremeTarget { weight, top, bottom: Some(bottom) }))
        }
        Some(v) => Err(BadInput(format!(
            "--fit-extremes {v:?}: give WEIGHT,TOP[,BOTTOM], a finite weight >= 0 and one or \
             two finite template heights (e.g. 1e4,0.105 or 1e4,0.105,-0.17)"
        ))
        .into()),
    }
}

/// `--fit-align WEIGHT[,FACING]`, checked: both finite and >= 0 (the facing 0 if not given).
fn fit_align(v: Option<&[f32]>) -> anyhow::Result<Option<(f32, f32)>> {
    let note = "e.g. 1e7 or 1e7,0.1; without the flag there are no aligned fits";
    match v {
        None => Ok(None),
        Some(&[w]) => Ok(fit_weight("--fit-align", Some(w), note)?.map(|w| (w, 0.0))),
        Some(&[w, facing]) => {
            let w = fit_weight("--fit-align", Some(w), note)?.unwrap_or(0.0);
            let facing = fit_weight("--fit-align's FACING", Some(facing), note)?.unwrap_or(0.0);
            Ok(Some((w, facing)))
        }
        Some(v) => {
            Err(BadInput(format!("--fit-align {v:?}: give WEIGHT or WEIGHT,FACING ({note})"))
                .into())
        }
    }
}

/// `--fit-normal-weight`, checked: finite and >= 0.
fn fit_normal_weight(w: Option<f32>) -> anyhow::Result<Option<f32>> {
    fit_weight(
        "--fit-normal-weight",
        w,
        "the model's training weight is the default; 0 fits the SDF alone",
    )
}

/// `--fit-latent-weight`, checked: finite and >= 0 (checked before training, so that a bad
/// value does not wait for the evaluation after it).
fn fit_latent_weight(w: Option<f32>) -> anyhow::Result<Option<f32>> {
    fit_weight("--fit-latent-weight", w, "the model's training weight is the default")
}

/// An evaluation fit weight `flag` checked: finite and >= 0 (`note` in the message, in
/// brackets: what the default is).
fn fit_weight(flag: &str, w: Option<f32>, note: &str) -> anyhow::Result<Option<f32>> {
    match w {
        Some(w) if !(w.is_finite() && w >= 0.0) => {
            Err(BadInput(format!("{flag} {w}: give a finite weight >= 0 ({note})")).into())
        }
        w => Ok(w),
    }
}

/// `--template-eikonal-target`: a finite gradient norm > 0, 1 without the flag.
fn template_eikonal_target(g: Option<f32>) -> anyhow::Result<f32> {
    match g {
        None => Ok(1.0),
        Some(g) if g.is_finite() && g > 0.0 => Ok(g),
        Some(g) => Err(BadInput(format!(
            "--template-eikonal-target {g}: give a finite gradient norm > 0 (1 is the default)"
        ))
        .into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_evaluations_fit_weights_are_the_models_unless_given_and_a_bad_one_names_the_flag() {
        let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/models"));
        let model = ShapeModel::load(dir, "bowl").unwrap();
        let weights = model.config.train.as_ref().map(|t| t.weights.clone()).unwrap();
        let fit = eval_fit(&model, None, None, None, None).unwrap();
        assert_eq!((fit.latent_weight, fit.normal_weight), (weights.latent, weights.normal));
        assert!(fit.normal_weight > 0.0);
        assert_eq!(eval_fit(&model, Some(100.0), None, None, None).unwrap().latent_weight, 100.0);
        assert_eq!(eval_fit(&model, Some(0.0), None, None, None).unwrap().latent_weight, 0.0);
        assert_eq!(eval_fit(&model, None, Some(0.0), None, None).unwrap().normal_weight, 0.0);
        for bad in [-1.0, f32::NAN, f32::INFINITY] {
            let err = eval_fit(&model, Some(bad), None, None, None).unwrap_err();
            assert!(err.downcast_ref::<BadInput>().is_some(), "{bad}: {err}");
            assert!(err.to_string().contains("--fit-latent-weight"), "{bad}: {err}");
            let err = eval_fit(&model, None, Some(bad), None, None).unwrap_err();
            assert!(err.downcast_ref::<BadInput>().is_some(), "{bad}: {err}");
            assert!(err.to_string().contains("--fit-normal-weight"), "{bad}: {err}");
            let err = eval_fit(&model, None, None, None, Some(&[bad])).unwrap_err();
            assert!(err.to_string().contains("--fit-align"), "{bad}: {err}");
        }
        assert_eq!(fit.align_weight, 0.0);
        assert_eq!(eval_fit(&model, None, None, None, Some(&[1e7])).unwrap().align_weight, 1e7);
        let facing = eval_fit(&model, None, None, None, Some(&[1e7, 0.1])).unwrap();
        assert_eq!((facing.align_weight, facing.align_facing), (1e7, 0.1));
        for bad in [&[1e7, -1.0][..], &[1e7, f32::NAN], &[1.0, 2.0, 3.0]] {
            let err = eval_fit(&model, None, None, None, Some(bad)).unwrap_err();
            assert!(err.to_string().contains("--fit-align"), "{bad:?}: {err}");
        }
        assert_eq!(fit.extremes, None);
        let pulled = eval_fit(&model, None, None, Some(&[1e4, 0.1, -0.17]), None).unwrap();
        let pulled = pulled.extremes;
        assert_eq!(pulled, Some(ExtremeTarget { weight: 1e4, top: 0.1, bottom: Some(-0.17) }));
        let top_only = eval_fit(&model, None, None, Some(&[1e4, 0.1]), None).unwrap().extremes;
        assert_eq!(top_only, Some(ExtremeTarget { weight: 1e4, top: 0.1, bottom: None }));
        for bad in [&[1e4][..], &[-1.0, 0.1, -0.17], &[1e4, f32::NAN, -0.17], &[1e4, 0.1, 0.2, 0.3]]
        {
            let err = eval_fit(&model, None, None, Some(bad), None).unwrap_err();
            assert!(err.to_string().contains("WEIGHT,TOP[,BOTTOM]"), "{bad:?}: {err}");
        }
    }

    #[test]
    fn the_template_eikonal_target_is_a_positive_norm_and_a_bad_one_names_the_fix() {
        assert_eq!(template_eikonal_target(None).unwrap(), 1.0);
        assert_eq!(template_eikonal_target(Some(0.5)).unwrap(), 0.5);
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let err = template_eikonal_target(Some(bad)).unwrap_err();
            assert!(err.downcast_ref::<BadInput>().is_some(), "{bad}: {err}");
            assert!(err.to_string().contains("--template-eikonal-target"), "{bad}: {err}");
        }
    }

    #[test]
    fn near_sigma_takes_two_positive_finite_deviations_and_names_the_fix_otherwise() {
        assert_eq!(training_counts(None).unwrap(), SampleCounts::default());
        assert_eq!(early_weight(None).unwrap(), None);
        assert_eq!(
            early_weight(Some(&[30.0, 0.5])).unwrap(),
            Some(EarlyWeight { weight: 30.0, until: 0.5 })
        );
        for bad in [&[30.0][..], &[30.0, 1.5], &[-1.0, 0.5], &[f32::NAN, 0.5]] {
            let err = early_weight(Some(bad)).unwrap_err();
            assert!(err.to_string().contains("WEIGHT,UNTIL"), "{bad:?}: {err}");
        }
        assert_eq!(training_counts(Some(&[0.003, 0.02])).unwrap().near_sigma, [0.003, 0.02]);
        for bad in
            [&[0.01][..], &[0.01, 0.02, 0.03], &[0.0, 0.02], &[-0.01, 0.02], &[0.01, f32::NAN]]
        {
            let err = training_counts(Some(bad)).unwrap_err();
            assert!(err.downcast_ref::<BadInput>().is_some(), "{bad:?}: {err}");
            assert!(err.to_string().contains("TIGHT,WIDE"), "{bad:?}: {err}");
        }
    }

    #[test]
    fn network_flags_are_listed_for_the_evaluate_only_refusal() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: Args,
        }
        let parse = |extra: &[&str]| {
            let mut argv = vec!["train", "--category", "bowl", "--evaluate-only", "--eval", "4"];
            argv.extend_from_slice(extra);
            <Cli as clap::Parser>::try_parse_from(argv).unwrap().args
        };
        assert!(architecture_flags(&parse(&[])).is_empty());
        assert!(architecture_flags(&parse(&["--fit-latent-weight", "100"])).is_empty());
        assert_eq!(
            architecture_flags(&parse(&[
                "--width",
                "16",
                "--template-width",
                "8",
                "--level-offset"
            ])),
            ["--width", "--template-width", "--level-offset"]
        );
        assert_eq!(
            architecture_flags(&parse(&["--deform-condition-all", "--template-w0", "20"])),
            ["--template-w0", "--deform-condition-all"]
        );
    }

    #[test]
    fn width_and_frequencies_reach_the_model_config_and_bad_ones_name_the_range() {
        let config = model_config("bowl", [Some(16); 2], [Some(10.0), None]).unwrap();
        assert_eq!(config.deform.mlp.hidden, vec![16; 3]);
        assert_eq!(config.template.mlp.hidden, vec![16; 3]);
        assert_eq!((config.deform.mlp.w0, config.template.mlp.w0), (10.0, 30.0));
        let config = model_config("mug", [None, Some(48)], [None, Some(45.0)]).unwrap();
        assert_eq!((config.deform.mlp.w0, config.template.mlp.w0), (30.0, 45.0));
        assert_eq!((config.deform.mlp.hidden[0], config.template.mlp.hidden), (32, vec![48; 3]));
        for (width, w0, names) in [
            ([Some(2); 2], [None, None], "--width 2: give a width from 4 to"),
            ([None, Some(1000)], [None, None], "--template-width 1000"),
            ([None; 2], [Some(0.0), None], "--deform-w0"),
            ([None; 2], [None, Some(f32::NAN)], "--template-w0"),
            ([None; 2], [Some(500.0), None], "from 0.5 to 100"),
        ] {
            let err = model_config("mug", width, w0).unwrap_err();
            assert!(err.downcast_ref::<BadInput>().is_some(), "{width:?} {w0:?}: {err}");
            assert!(err.to_string().contains(names), "{width:?} {w0:?}: {err}");
        }
    }
}
