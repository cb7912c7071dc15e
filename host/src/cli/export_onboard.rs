//! `transgrasp export-onboard`: quantize a category's trained DIF-Decoder for the onboard core.
//!
//! Reads `<models>/<category>.safetensors` + `.json` (`--models`, default `assets/models`; or
//! `--model PATH`, the JSON beside it), writes the `.tgq` image (`onboard/FORMAT.md`), prints each layer's quantization error
//! and the quantized-vs-float agreement near the surface for a fitted latent code.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;

use super::BadInput;
use crate::export::{
    ActivationName, ExportConfig, Exported, FloatModel, NetConfig, compare, quantize,
};

/// Arguments of `export-onboard`.
#[derive(Debug, Parser)]
pub struct Args {
    /// Category whose model to export (reads MODELS/CATEGORY.safetensors + .json).
    #[arg(long, default_value = "mug")]
    pub category: String,
    /// Folder of the trained models.
    #[arg(long, default_value = "assets/models")]
    pub models: PathBuf,
    /// Model weights to read instead of the category's file in --models (the config is the
    /// same path with a .json extension).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Output image [default: assets/onboard/CATEGORY.tgq].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Points for the quantized-vs-float check (0 skips it).
    #[arg(long, default_value_t = 4000)]
    pub check_points: usize,
    /// Seed of the check's points (and of --synthetic's weights).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Export a random model in the trained regime instead of a file (measures the export
    /// without a trained model): sine, relu or softplus.
    #[arg(long, value_enum)]
    pub synthetic: Option<SyntheticActivation>,
    /// Hidden width of --synthetic's nets (three hidden layers each).
    #[arg(long, default_value_t = 64)]
    pub width: usize,
    /// Latent size of --synthetic.
    #[arg(long, default_value_t = 32)]
    pub latent_dim: usize,
}

/// Activations of `--synthetic`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SyntheticActivation {
    /// SIREN, w0 = 30 folded.
    Sine,
    /// ReLU.
    Relu,
    /// Softplus, beta = 100.
    Softplus,
}

/// Runs the export.
pub fn run(args: Args) -> anyhow::Result<()> {
    let model = match args.synthetic {
        Some(act) => {
            let activation = match act {
                SyntheticActivation::Sine => ActivationName::Sine,
                SyntheticActivation::Relu => ActivationName::Relu,
                SyntheticActivation::Softplus => ActivationName::Softplus,
            };
            let net = NetConfig {
                hidden: vec![args.width; 3],
                activation,
                beta: 100.0,
                condition_all: false,
                level: false,
            };
            let config =
                ExportConfig { latent_dim: args.latent_dim, template: net.clone(), deform: net };
            FloatModel::random(&config, args.seed)
        }
        None => load(&args)?,
    };
    let exported = quantize(&model).map_err(|e| BadInput(e.to_string()))?;
    print_report(&exported);

    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("assets/onboard/{}.tgq", args.category)));
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&out, &exported.bytes).with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {} ({} bytes)", out.display(), exported.bytes.len());

    if args.check_points > 0 {
        let z = model.check_latent();
        let acc = compare(&model, &exported.bytes, &z, args.check_points, args.seed)?;
        println!(
            "quantized vs float ({} latent, {} surface points): |dSDF| mean {:.2e} max {:.2e} on the band, {:.2e} in the box; normal angle median {:.3} deg, p95 {:.3} deg",
            if model.latents.is_empty() { "zero" } else { "first fitted" },
            acc.surface_points,
            acc.band_mean_abs_sdf,
            acc.band_max_abs_sdf,
            acc.box_mean_abs_sdf,
            acc.normal_median_deg,
            acc.normal_p95_deg
        );
    }
    Ok(())
}

fn load(args: &Args) -> anyhow::Result<FloatModel> {
    let weights = args
        .model
        .clone()
        .unwrap_or_else(|| args.models.join(format!("{}.safetensors", args.category)));
    let config = weights.with_extension("json");
    for p in [&weights, &config] {
        if !p.exists() {
            return Err(BadInput(format!(
                "{} not found: train the category first (`transgrasp train --category {}`), or pass --models DIR or --model PATH",
                p.display(),
                args.category
            ))
            .into());
        }
    }
    let model = FloatModel::load(&weights, &config)
        .map_err(|e| BadInput(e.to_string()))
        .with_context(|| format!("reading {}", weights.display()))?;
    Ok(model)
}

fn print_report(exported: &Exported) {
    println!(
        "{:<9} {:>5} {:>9}  {:<24} {:>12} {:>12}",
        "net", "layer", "shape", "storage", "max|dW|", "rel rms dW"
    );
    for l in &exported.layers {
        println!(
            "{:<9} {:>5} {:>9}  {:<24} {:>12.3e} {:>12.3e}",
            l.net.to_string(),
            l.index,
            format!("{}x{}", l.out_dim, l.in_dim),
            l.storage,
            l.max_abs_error,
            l.rel_rms_error
        );
    }
}
