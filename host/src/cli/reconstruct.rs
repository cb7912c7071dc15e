//! `transgrasp reconstruct --category mug --cloud X.ply --out mesh.obj`: the complete shape of an
//! object from one partial cloud in shape space (object frame divided by the object size), by the
//! category's Shape Encoder (or, with `--fit`, latent fitting on the cloud's points, starting
//! from the encoder's code), then surface extraction of the decoder. Writes an OBJ in shape space
//! (or scaled back to metres with `--size`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;

use super::BadInput;
use crate::cloud::load_cloud;
use crate::nn::eval::{SURFACE_RESOLUTION, extract_surface};
use crate::nn::fit::{FitConfig, FitTarget, FrozenDecoder};
use crate::nn::io::ShapeModel;
use crate::shapes::Category;
use crate::shapes::dataset::write_obj;

/// Arguments of `transgrasp reconstruct`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Category: mug, bottle or bowl.
    #[arg(long)]
    pub category: Category,
    /// Partial cloud (PLY or PCD) in shape space.
    #[arg(long)]
    pub cloud: PathBuf,
    /// Output mesh (OBJ).
    #[arg(long)]
    pub out: PathBuf,
    /// Folder of the model files.
    #[arg(long, default_value = "assets/models")]
    pub models: PathBuf,
    /// Fit the latent code to the cloud's points instead of using the encoder alone.
    #[arg(long)]
    pub fit: bool,
    /// Surface-extraction cells per side of the shape-space box.
    #[arg(long, default_value_t = SURFACE_RESOLUTION)]
    pub resolution: usize,
    /// Multiply the output by this object size (metres) instead of writing shape space.
    #[arg(long)]
    pub size: Option<f32>,
}

/// Runs `transgrasp reconstruct`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if !(4..=512).contains(&args.resolution) {
        return Err(BadInput(format!("--resolution {} is outside 4..=512", args.resolution)).into());
    }
    let name = args.category.name();
    let model = ShapeModel::load(&args.models, name).with_context(|| {
        format!(
            "loading the {name} model from {} (train it with `transgrasp train --category {name}`)",
            args.models.display()
        )
    })?;
    let cloud = load_cloud(&args.cloud)
        .map_err(|e| BadInput(format!("reading {}: {e}", args.cloud.display())))?;
    if cloud.points.is_empty() {
        return Err(BadInput(format!("{} holds no points", args.cloud.display())).into());
    }
    // Shape space is the object frame divided by the object size: everything lies in
    // [-0.5, 0.5]^3. A cloud far outside it is in metres or in the camera frame.
    let extent = cloud.points.iter().flatten().fold(0.0f32, |m, v| m.max(v.abs()));
    if !extent.is_finite() || extent > 1.0 {
        return Err(BadInput(format!(
            "{} reaches {extent} from the origin: the cloud must be in shape space (object frame \
             divided by the object size, inside [-0.5, 0.5]^3)",
            args.cloud.display()
        ))
        .into());
    }
    let t0 = Instant::now();
    let mut z = match &model.encoder {
        Some(e) => e.encode(&cloud.points)?,
        None if args.fit => vec![0.0; model.dif.latent_dim],
        None => {
            return Err(BadInput(format!(
                "the {name} model has no Shape Encoder: pass --fit to fit the code"
            ))
            .into());
        }
    };
    if args.fit {
        let mut frozen = FrozenDecoder::new(&model);
        frozen.set_initial(&z);
        z = frozen.fit(FitTarget::Surface(&cloud.points), &FitConfig::for_model(&model))?.0;
    }
    let decoder = model.dif.decoder(&z)?;
    let mut mesh = extract_surface(&decoder, args.resolution)?;
    let elapsed = t0.elapsed();
    if mesh.triangles.is_empty() {
        anyhow::bail!(
            "the decoded shape has no surface inside the shape-space box (is the cloud in shape space?)"
        );
    }
    if let Some(s) = args.size {
        if !(s > 0.0 && s.is_finite()) {
            return Err(BadInput(format!("--size {s} must be a positive number of metres")).into());
        }
        mesh.vertices.iter_mut().for_each(|v| v.iter_mut().for_each(|c| *c *= s));
    }
    let file = std::fs::File::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    write_obj(
        std::io::BufWriter::new(file),
        &mesh,
        &format!("transgrasp reconstruct --category {name}"),
    )
    .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}: {} vertices, {} triangles in {:.1} ms (code {} + surface at {}^3)",
        args.out.display(),
        mesh.vertices.len(),
        mesh.triangles.len(),
        elapsed.as_secs_f64() * 1e3,
        if args.fit { "fit" } else { "encoder" },
        args.resolution
    );
    Ok(())
}
