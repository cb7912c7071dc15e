//! `transgrasp label --category C [--source MESH] --gripper G --count N --seed S --out FILE
//! [--verify-seeds K] [--resolution R]`: verified grasps on one source instance (see
//! [`crate::label`]).
//!
//! Without `--source` the source is the category's typical generated instance (every generator
//! parameter in the middle of its range, no augmentation), meshed at `--resolution`; its mesh is
//! written beside the labels as `<dir>/<category>-source.obj` and its generator parameters as
//! `<dir>/<category>-source.json`, so that anyone can regenerate it. The labels are computed on
//! the mesh as read back from that file, exactly what `transgrasp trial --mesh` loads. The output
//! is a grasps file (object frame, both representations per grasp, the source's identity and the
//! SHA-256 of its mesh file), one grasp per line.
//!
//! With `--source FILE` (a user's scan, anywhere in its file's coordinates) the labels are made
//! in the category's canonical frame by default (`--mesh-frame fit`), the frame the model's
//! shapes are generated in and in which the pipeline fits the source's latent code: the mesh is
//! cleaned, its bounding box centred and, for a mug, its body's axis put at the origin and its
//! handle along +x by a fit of the category model to the whole mesh
//! ([`crate::pose::place_in_canonical_frame`]). The placed mesh is written as
//! `<dir>/<category>-source.obj` (with a `<category>-source.json` record), the labels are
//! computed on it, and the header's `object.placed_from` names the file and the motion from its
//! coordinates to the labels'. A mesh the placement would move by no more than the fit's
//! precision (3 mm at any vertex: a source this project generated, or one placed before) is
//! labelled as it is. `--mesh-frame file` labels the file in its own coordinates without a fit.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use sha2::{Digest, Sha256};
use transgrasp_sim::decompose::default_cache_dir;
use transgrasp_sim::{DecompositionCache, PreparedObject, VhacdSettings};

use super::{BadInput, MeshFrame};
use crate::grasps_file::{
    Frame, GraspRecord, GraspsFile, GraspsHeader, ObjectIdentity, SourcePlacement,
};
use crate::label::{LabelSettings, Surface, label, load_object_mesh};
use crate::mesh::{UpAxis, clean_mesh, load_mesh};
use crate::nn::io::ShapeModel;
use crate::shapes::{Augmentation, Category, GeneratedShape, ShapeParams};

/// Arguments of `transgrasp label`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Category of the source instance: mug, bottle or bowl.
    #[arg(long)]
    pub category: String,
    /// The source mesh (closed; z up); default: the category's typical generated instance.
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// With --source, the frame the labels are made in: fit (the category's canonical frame,
    /// where the pipeline fits the source's code: the bounding box centred and, for a mug, the
    /// body's axis at the origin and the handle along +x, fitted with the category's model;
    /// the placed mesh is written as DIR/CATEGORY-source.obj) or file (the file's own
    /// coordinates, for a mesh already in that frame).
    #[arg(long, value_enum, default_value_t = MeshFrame::Fit)]
    pub mesh_frame: MeshFrame,
    /// Folder of the trained models (--mesh-frame fit of a mug fits its frame with the model).
    #[arg(long, default_value = "assets/models")]
    pub models: PathBuf,
    /// Gripper preset (jaco2-2f, the Kinova KG-2 the system executes on; franka, the paper's
    /// hand) or TOML file.
    #[arg(long, default_value = "jaco2-2f")]
    pub gripper: String,
    /// Verified grasps wanted.
    #[arg(long, default_value_t = 1000)]
    pub count: usize,
    /// Seed of the sampling and of the verification trials.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output grasps file.
    #[arg(long)]
    pub out: PathBuf,
    /// Physics trials (each with its own pose jitter) a grasp must hold to be kept.
    #[arg(long, default_value_t = 2)]
    pub verify_seeds: u32,
    /// Approach directions tried around each antipodal pair's axis (the first collision-free
    /// one is kept).
    #[arg(long, default_value_t = 16)]
    pub approach_tries: u32,
    /// Largest number of candidates drawn before giving up (default: 200 x --count, at least
    /// 1000).
    #[arg(long)]
    pub max_candidates: Option<usize>,
    /// Meshing resolution of the generated source (cells along its longest side).
    #[arg(long, default_value_t = 96)]
    pub resolution: usize,
    /// Label a free-floating source: every approach, also from below (default: the source
    /// stands on a table through its lowest point and no grasp reaches under it).
    #[arg(long)]
    pub free_floating: bool,
    /// Fraction of the antipodal pairs closed around the body (the line's outermost exit)
    /// rather than across the first wall; the kept share differs (pinches verify less often).
    #[arg(long, default_value_t = 0.5)]
    pub outer_fraction: f32,
    /// How far above the table (m) the opened gripper must stay.
    #[arg(long, default_value_t = 0.005)]
    pub support_clearance: f32,
    /// Robustness trials per label (lift and shake, 4 mm / 4 degree pose jitter); the fraction
    /// held is the label's `score`, which the selection prefers. 0 skips them.
    #[arg(long, default_value_t = 8)]
    pub score_trials: u32,
    /// Largest share of --count that single-wall grasps may take (pinches across a wall,
    /// grasps across a solid part); further verified ones are skipped. Default: no cap.
    #[arg(long)]
    pub max_single_wall_share: Option<f32>,
    /// Test approaches for collision at the grasp pose only, not at every pose within the
    /// trials' placement jitter (the labels of before 2026-12-18 evening; kept grasps may then
    /// start in collision in a re-verification with another seed).
    #[arg(long)]
    pub exact_collision: bool,
}

/// How the generated source instance is made, written to `<category>-source.json`.
#[derive(Debug, Serialize)]
struct SourceRecord {
    category: Category,
    how: &'static str,
    params: ShapeParams,
    augmentation: Augmentation,
    resolution: usize,
    mesh: String,
    mesh_sha256: String,
    triangles: usize,
}

/// The SHA-256 of `bytes`, hex (what a grasps file's `mesh_sha256` holds).
pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// Writes the typical instance of `category` as `<dir>/<category>-source.obj` (+ `.json`).
fn write_generated_source(
    category: Category,
    dir: &Path,
    resolution: usize,
) -> anyhow::Result<(PathBuf, String)> {
    let params = ShapeParams::typical(category);
    let shape = GeneratedShape::new(params.clone(), Augmentation::IDENTITY)
        .with_context(|| format!("cannot build the typical {category}"))?;
    let mesh = shape.mesh(resolution).with_context(|| {
        format!("cannot mesh the typical {category} at resolution {resolution}")
    })?;
    let comment = format!(
        "typical {category} (every generator parameter mid-range), resolution {resolution}; \
         parameters in {category}-source.json"
    );
    let mesh_triangles = mesh.triangles.len();
    write_source(dir, category, &mesh, &comment, |mesh, mesh_sha256| SourceRecord {
        category,
        how: "GeneratedShape::new(<category>Params::typical(), Augmentation::IDENTITY).mesh(resolution)",
        params,
        augmentation: Augmentation::IDENTITY,
        resolution,
        mesh,
        mesh_sha256,
        triangles: mesh_triangles,
    })
}

/// Writes `mesh` as `<dir>/<category>-source.obj` (the `comment` in its header) and the record
/// `record(obj path, obj SHA-256)` as `<dir>/<category>-source.json`;
/// returns the OBJ's path and SHA-256.
fn write_source<R: Serialize>(
    dir: &Path,
    category: Category,
    mesh: &crate::mesh::TriMesh,
    comment: &str,
    record: impl FnOnce(String, String) -> R,
) -> anyhow::Result<(PathBuf, String)> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let obj = dir.join(format!("{category}-source.obj"));
    let mut bytes = Vec::new();
    crate::shapes::dataset::write_obj(&mut bytes, mesh, comment)?;
    std::fs::write(&obj, &bytes).with_context(|| format!("cannot write {}", obj.display()))?;
    let sha = sha256_hex(&bytes);
    let record = record(obj.display().to_string(), sha.clone());
    let json = dir.join(format!("{category}-source.json"));
    std::fs::write(&json, serde_json::to_string_pretty(&record)? + "\n")
        .with_context(|| format!("cannot write {}", json.display()))?;
    Ok((obj, sha))
}

/// What `<category>-source.json` says of a user's mesh placed in the canonical frame.
#[derive(Debug, Serialize)]
struct PlacedSourceRecord<'a> {
    category: Category,
    placed_from: &'a SourcePlacement,
    mesh: String,
    mesh_sha256: String,
    triangles: usize,
}

/// A mesh whose placement moves no point by more than this (m) is already in the canonical
/// frame, as far as the fit can tell (it finds a generated mug's frame within about a
/// millimetre): it is labelled as it is, so that a source this project generated in that
/// frame keeps its exact coordinates.
const ALREADY_PLACED_M: f32 = 0.003;

/// Cleans the user's mesh `path` (SHA-256 `sha`), places it in `category`'s canonical frame
/// ([`crate::pose::place_in_canonical_frame`]; a mug's with its model in `models`) and writes
/// it as `<dir>/<category>-source.obj` (+ `.json`): the written file, its SHA-256 and the
/// placement; `None` (and nothing written) when the mesh is already in that frame (no vertex
/// moved by more than [`ALREADY_PLACED_M`]).
fn write_placed_source(
    category: Category,
    path: &Path,
    sha: &str,
    dir: &Path,
    models: &Path,
) -> anyhow::Result<Option<(PathBuf, String, SourcePlacement)>> {
    let raw = load_mesh(path).map_err(|e| BadInput(e.to_string()))?;
    let (clean, _) = clean_mesh(&raw, path).map_err(|e| BadInput(e.to_string()))?;
    let (placed, motion, how) = if crate::pose::metrics::symmetric_about_z(category) {
        let (placed, motion) = crate::pose::centre_bounding_box(&clean)
            .ok_or_else(|| BadInput(format!("{}: the mesh has no vertex", path.display())))?;
        let t = motion.translation * 1e3;
        let how = format!(
            "bounding box centred, moved by ({:.1}, {:.1}, {:.1}) mm ({category}s are symmetric \
             about their axis: that is their canonical frame)",
            t.x, t.y, t.z
        );
        (placed, motion, how)
    } else {
        let model = ShapeModel::load(models, category.name()).map_err(|e| {
            BadInput(format!(
                "{e}: --mesh-frame fit places a {category} in its canonical frame with the \
                 category's model (train it, or pass --models DIR; --mesh-frame file labels the \
                 file as it is)"
            ))
        })?;
        let encoder = model.encoder.as_ref().ok_or_else(|| {
            BadInput(format!(
                "the {category} model in {} has no Shape Encoder: train it with encoder steps",
                models.display()
            ))
        })?;
        let prior = crate::pose::DifPrior::new(&model.dif);
        let (placed, motion, fit) = crate::pose::place_in_canonical_frame(
            &clean,
            &prior,
            &crate::transfer::pipeline::EncoderInit(encoder),
            &model.mean_code(),
            category,
        )
        .with_context(|| format!("fitting the canonical frame of {}", path.display()))?;
        let how = match fit {
            Some(f) => format!(
                "canonical frame fitted to the whole mesh with the {category} model in {}: {f}",
                models.display()
            ),
            None => "bounding box centred".to_string(),
        };
        (placed, motion, how)
    };
    let moved = clean.largest_vertex_offset(&placed).unwrap_or(f32::INFINITY);
    if moved <= ALREADY_PLACED_M {
        println!(
            "{}: already in the {category}'s canonical frame ({how}; no vertex would move by \
             more than {:.1} mm): labelled as it is",
            path.display(),
            moved * 1e3
        );
        return Ok(None);
    }
    let wide = |v: nalgebra::Vector3<f32>| [0, 1, 2].map(|k| f64::from(v[k]));
    let comment = format!("{} placed in the {category}'s canonical frame: {how}", path.display());
    let placement = SourcePlacement {
        file: path.display().to_string(),
        file_sha256: sha.to_string(),
        rotation: [0, 1, 2].map(|i| wide(motion.rotation.row(i).transpose())),
        translation: wide(motion.translation),
        how,
    };
    let (obj, placed_sha) =
        write_source(dir, category, &placed, &comment, |mesh, mesh_sha256| PlacedSourceRecord {
            category,
            placed_from: &placement,
            mesh,
            mesh_sha256,
            triangles: placed.triangles.len(),
        })?;
    Ok(Some((obj, placed_sha, placement)))
}

/// Rounds to 1e-7 (0.1 um, well inside the file's 1e-4 rotation and 1e-3 form tolerances), so
/// the file prints short numbers.
fn round7(x: f64) -> f64 {
    (x * 1e7).round() / 1e7
}

fn rounded(mut r: GraspRecord) -> GraspRecord {
    for row in &mut r.rotation {
        row.iter_mut().for_each(|v| *v = round7(*v));
    }
    for a in [&mut r.translation, &mut r.p1, &mut r.p2, &mut r.approach] {
        a.iter_mut().for_each(|v| *v = round7(*v));
    }
    r.width = round7(r.width);
    r.depth = round7(r.depth);
    r
}

/// The grasps file as text: pretty header, one grasp per line (a few hundred bytes each).
fn compact_json(file: &GraspsFile) -> anyhow::Result<String> {
    let mut s = String::new();
    let _ = writeln!(s, "{{");
    let _ = writeln!(s, "  \"format\": {},", serde_json::to_string(&file.format)?);
    let _ = writeln!(s, "  \"version\": {},", file.version);
    let header = serde_json::to_string_pretty(&file.header)?.replace('\n', "\n  ");
    let _ = writeln!(s, "  \"header\": {header},");
    let _ = writeln!(s, "  \"grasps\": [");
    for (i, g) in file.grasps.iter().enumerate() {
        let comma = if i + 1 < file.grasps.len() { "," } else { "" };
        let _ = writeln!(s, "    {}{comma}", serde_json::to_string(g)?);
    }
    let _ = writeln!(s, "  ]");
    let _ = writeln!(s, "}}");
    Ok(s)
}

/// Runs `transgrasp label`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let category: Category = args
        .category
        .parse()
        .map_err(|e: crate::shapes::UnknownCategory| BadInput(e.to_string()))?;
    if args.count == 0 {
        return Err(BadInput("--count must be at least 1".into()).into());
    }
    if args.approach_tries == 0 {
        return Err(BadInput("--approach-tries must be at least 1".into()).into());
    }
    if args.verify_seeds == 0 {
        return Err(BadInput("--verify-seeds must be at least 1".into()).into());
    }
    if !(16..=512).contains(&args.resolution) {
        return Err(
            BadInput(format!("--resolution {} is outside 16..=512", args.resolution)).into()
        );
    }
    let gripper = crate::gripper::load(&args.gripper).map_err(|e| BadInput(e.to_string()))?;
    let dir = args.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let started = Instant::now();
    let (mesh_path, mesh_sha, name, placed_from) = match &args.source {
        Some(path) => {
            let bytes = std::fs::read(path)
                .map_err(|e| BadInput(format!("cannot read --source {}: {e}", path.display())))?;
            let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned());
            let name = stem.unwrap_or_else(|| category.to_string());
            let sha = sha256_hex(&bytes);
            let placed = match args.mesh_frame {
                MeshFrame::Fit => write_placed_source(category, path, &sha, dir, &args.models)?,
                MeshFrame::File => None,
            };
            match placed {
                Some((placed, placed_sha, placement)) => {
                    println!(
                        "{}: {}; labelled as {}",
                        path.display(),
                        placement.how,
                        placed.display()
                    );
                    (placed, placed_sha, name, Some(placement))
                }
                None => (path.clone(), sha, name, None),
            }
        }
        None => {
            let (path, sha) = write_generated_source(category, dir, args.resolution)?;
            (path, sha, format!("{category}-typical"), None)
        }
    };
    let (mesh, _) = load_object_mesh(&mesh_path, UpAxis::Z).map_err(BadInput)?;
    let triangles = mesh.triangles.len();
    let surface =
        Surface::new(&mesh).map_err(|e| BadInput(format!("{}: {e}", mesh_path.display())))?;
    let cache = match default_cache_dir() {
        Some(d) => DecompositionCache::with_dir(d),
        None => DecompositionCache::in_memory(),
    };
    let object = PreparedObject::new(mesh, &VhacdSettings::default(), &cache)
        .map_err(|e| BadInput(format!("{}: {e}", mesh_path.display())))?;
    let prepared_s = started.elapsed().as_secs_f64();

    let mut settings = LabelSettings::new(args.count, args.seed);
    settings.verify_seeds = args.verify_seeds;
    settings.approach_tries = args.approach_tries;
    settings.score_trials = args.score_trials;
    if !(0.0..=1.0).contains(&args.outer_fraction) {
        return Err(BadInput(format!(
            "--outer-fraction {} must be between 0 and 1",
            args.outer_fraction
        ))
        .into());
    }
    settings.outer_fraction = args.outer_fraction;
    if let Some(share) = args.max_single_wall_share
        && !(0.0..=1.0).contains(&share)
    {
        return Err(
            BadInput(format!("--max-single-wall-share {share} must be between 0 and 1")).into()
        );
    }
    settings.max_single_wall_share = args.max_single_wall_share;
    settings.jitter_clearance = !args.exact_collision;
    settings.support_clearance = if args.free_floating {
        None
    } else if args.support_clearance.is_finite() {
        Some(args.support_clearance)
    } else {
        return Err(BadInput(format!(
            "--support-clearance {} must be a finite distance in metres",
            args.support_clearance
        ))
        .into());
    };
    if let Some(n) = args.max_candidates {
        if n == 0 {
            return Err(BadInput("--max-candidates must be at least 1".into()).into());
        }
        settings.max_candidates = n;
    }
    let bar = ProgressBar::new(args.count as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} verified ({elapsed}, eta {eta})")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(format!("labelling {category}"));
    let (grasps, stats) = label(&object, &surface, &gripper.geometry, &settings, &|verified, _| {
        bar.set_position(verified as u64)
    })
    .map_err(|e| BadInput(e.to_string()))?;
    bar.finish_and_clear();
    if grasps.len() < args.count {
        eprintln!(
            "warning: only {} of {} grasps verified after {} candidates",
            grasps.len(),
            args.count,
            stats.candidates
        );
    }
    if grasps.is_empty() {
        anyhow::bail!(
            "no grasp on {} held in the physics trials ({} candidates: {} not antipodal, {} of \
             a width outside the stroke, {} in collision, {} simulated in {} trials)",
            mesh_path.display(),
            stats.candidates,
            stats.not_antipodal,
            stats.bad_width,
            stats.in_collision,
            stats.simulated,
            stats.trials
        );
    }

    let mut header = GraspsHeader::new(Frame::Object, &gripper.name);
    header.object = Some(ObjectIdentity {
        category: Some(category.to_string()),
        name: Some(name),
        mesh: Some(mesh_path.display().to_string()),
        mesh_sha256: Some(mesh_sha),
        placed_from,
    });
    header.source = Some(format!(
        "transgrasp label --category {category}{} --gripper {} --count {} --seed {} \
         --verify-seeds {} --score-trials {} --outer-fraction {}{}{}{} (antipodal, cone friction {}, \
         reference protocol; score: lift-shake, 4 mm / 4 deg jitter)",
        args.source
            .as_ref()
            .map(|p| format!(" --source {} --mesh-frame {}", p.display(), args.mesh_frame.name()))
            .unwrap_or_default(),
        args.gripper,
        args.count,
        args.seed,
        args.verify_seeds,
        args.score_trials,
        args.outer_fraction,
        match settings.support_clearance {
            Some(c) => format!(" --support-clearance {c}"),
            None => " --free-floating".into(),
        },
        args.max_single_wall_share
            .map(|s| format!(" --max-single-wall-share {s}"))
            .unwrap_or_default(),
        if args.exact_collision { " --exact-collision" } else { "" },
        settings.cone_friction
    ));
    header.seed = Some(args.seed);
    let records = grasps
        .iter()
        .map(|g| {
            let mut r = rounded(GraspRecord::from_pose_and_points(&g.pose, &g.points));
            r.score = Some(f64::from(g.score));
            r
        })
        .collect();
    let file = GraspsFile::new(header, records);
    file.validate(&args.out.display().to_string()).map_err(|e| anyhow::anyhow!("{e}"))?;
    let text = compact_json(&file)?;
    // What we wrote must read back.
    GraspsFile::from_json_str(&text, &args.out.display().to_string())
        .map_err(|e| anyhow::anyhow!("internal error, the written file does not read back: {e}"))?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(&args.out, text)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let total = started.elapsed().as_secs_f64();
    println!(
        "labelled {} grasps of {} ({} triangles) into {} in {:.1} s (prepare {:.1} s, sampling \
         {:.1} s, physics {:.1} s): {} candidates, {} not antipodal, {} bad width, {} in \
         collision or below the table, {} simulated, {} trials ({:.1} trials/s), {} \
         single-wall grasps over the cap; {} robustness trials in {:.1} s, mean score {:.2}",
        grasps.len(),
        mesh_path.display(),
        triangles,
        args.out.display(),
        total,
        prepared_s,
        stats.sampling_s,
        stats.physics_s,
        stats.candidates,
        stats.not_antipodal,
        stats.bad_width,
        stats.in_collision,
        stats.simulated,
        stats.trials,
        stats.trials as f64 / stats.physics_s.max(1e-9),
        stats.capped,
        stats.score_trials,
        stats.scoring_s,
        grasps.iter().map(|g| f64::from(g.score)).sum::<f64>() / grasps.len() as f64
    );
    Ok(())
}
