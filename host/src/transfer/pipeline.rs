//! The method end to end on one partial cloud: cloud checks, table / gravity, pose + scale +
//! code, surface extraction, transfer of the source labels, onboard refinement (quantized
//! decoder when its `.tgq` is present), scene checks, selection. Every stage is timed.
//!
//! A category's assets ([`CategoryAssets`]) are loaded once: the model
//! (`<models>/<category>.{safetensors,json}`), the source labels (`<labels>/<category>.json`,
//! a grasps file in the source's object frame) with the source's code fitted on dense samples
//! of its shape, and the quantized decoder (`<onboard>/<category>.tgq`, optional).

use std::cmp::Ordering;
use std::path::Path;
use std::time::Instant;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::gripper_points::{GripperPoints, PointCounts};
use transgrasp_onboard::refine::{RefineConfig, RefinedGrasp, refine_batch};
use transgrasp_onboard::shapes::Scaled;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

use super::{
    TargetSurface, TemplateGrasps, TransferOptions, Transferred, clear_palm, snap_grasps,
    source_to_template, transfer,
};
use crate::grasps_file::{Frame, GraspsFile};
use crate::mesh::TriMesh;
use crate::nn::decoder::Decoder;
use crate::nn::encoder::EncoderWeights;
use crate::nn::eval::{SparseField, extract_surface_and_field};
use crate::nn::fit::{FitConfig, FitTarget, FrozenDecoder};
use crate::nn::io::ShapeModel;
use crate::pose::plane::{Plane, RansacOptions, find_table};
use crate::pose::scene::{SceneCheck, SceneVerdict, grasp_to_camera};
use crate::pose::{DifPrior, LatentInit, ObjectPose, PoseEstimate, PoseOptions, estimate_pose};
use crate::samples::{SampleCounts, sample_shape};
use crate::shapes::{Category, GeneratedShape};

/// Errors of the pipeline, each naming the fix.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineError {
    /// The input cloud is unusable.
    #[error("{0}")]
    Cloud(String),
    /// An asset is missing or malformed.
    #[error("{0}")]
    Asset(String),
    /// A stage failed.
    #[error("{stage}: {message}")]
    Stage {
        /// The stage.
        stage: &'static str,
        /// What went wrong.
        message: String,
    },
}

fn stage(stage: &'static str) -> impl Fn(String) -> PipelineError {
    move |message| PipelineError::Stage { stage, message }
}

/// Most points the pipeline works on; larger clouds are subsampled (seeded).
pub const MAX_WORKING_POINTS: usize = 20_000;
/// Fewest finite points accepted.
pub const MIN_CLOUD_POINTS: usize = 50;
/// Largest cloud accepted at all.
pub const MAX_CLOUD_POINTS: usize = 50_000_000;

/// A cloud made usable: finite points, subsampled, with notes of what was done.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedCloud {
    /// The points (camera frame, metres).
    pub points: Vec<[f32; 3]>,
    /// Points in the input.
    pub input_points: usize,
    /// Non-finite points dropped.
    pub dropped_non_finite: usize,
    /// Notes for the user.
    pub notes: Vec<String>,
}

/// Checks and prepares a camera-frame cloud: drops non-finite points, refuses fewer than
/// [`MIN_CLOUD_POINTS`] or more than [`MAX_CLOUD_POINTS`], subsamples above
/// [`MAX_WORKING_POINTS`], refuses points at implausible depths.
pub fn prepare_cloud(points: &[[f32; 3]], seed: u64) -> Result<PreparedCloud, PipelineError> {
    let n = points.len();
    if n == 0 {
        return Err(PipelineError::Cloud(
            "the cloud is empty: segment the object in a depth frame and save its points (camera \
             frame, metres)"
                .into(),
        ));
    }
    if n > MAX_CLOUD_POINTS {
        return Err(PipelineError::Cloud(format!(
            "the cloud has {n} points, more than {MAX_CLOUD_POINTS}: crop it to the object first"
        )));
    }
    let finite: Vec<[f32; 3]> =
        points.iter().filter(|p| p.iter().all(|c| c.is_finite())).copied().collect();
    let dropped = n - finite.len();
    let mut notes = Vec::new();
    if dropped > 0 {
        notes.push(format!("dropped {dropped} non-finite point(s) of {n}"));
    }
    if finite.len() < MIN_CLOUD_POINTS {
        return Err(PipelineError::Cloud(format!(
            "the cloud has {} finite point(s), at least {MIN_CLOUD_POINTS} are needed: move the \
             camera closer or segment more of the object",
            finite.len()
        )));
    }
    let far = finite.iter().filter(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) > 100.0).count();
    if far * 2 > finite.len() {
        return Err(PipelineError::Cloud(format!(
            "{far} of {} points are more than 10 m from the camera: the cloud must be in metres \
             (divide millimetres by 1000)",
            finite.len()
        )));
    }
    let points = if finite.len() > MAX_WORKING_POINTS {
        notes.push(format!("subsampled {} points to {MAX_WORKING_POINTS} (seeded)", finite.len()));
        let mut keep = rand::seq::index::sample(
            &mut ChaCha8Rng::seed_from_u64(seed),
            finite.len(),
            MAX_WORKING_POINTS,
        )
        .into_vec();
        keep.sort_unstable();
        keep.into_iter().map(|i| finite[i]).collect()
    } else {
        finite
    };
    Ok(PreparedCloud { points, input_points: n, dropped_non_finite: dropped, notes })
}

/// Where the up direction comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpPrior {
    /// A gravity vector in the camera frame (up is its opposite).
    Gravity(Vector3<f32>),
    /// The normal of a table plane found in the cloud (RANSAC); the table's points are removed.
    TableAuto,
    /// No prior: full SO(3) search.
    None,
}

/// Everything a category needs, loaded once.
pub struct CategoryAssets {
    /// The category.
    pub category: Category,
    /// The float model.
    pub model: ShapeModel,
    /// The pose prior over its decoder.
    pub prior: DifPrior,
    /// The mean training code (zeros without codes).
    pub mean_code: Vec<f32>,
    /// The source labels (source object frame, metres).
    pub labels: Vec<GraspPoints>,
    /// Each label's robustness score on the source (the labels file's `score`: the fraction of
    /// jittered lift-and-shake trials it held; 1.0 where the file has none).
    pub label_scores: Vec<f32>,
    /// The source's size (m).
    pub source_size: f32,
    /// The source's code.
    pub source_code: Vec<f32>,
    /// All labels on the template.
    pub template: TemplateGrasps,
    /// The quantized decoder file, when present.
    pub quantized: Option<Vec<u8>>,
    /// How the quantized decoder's dense layers multiply (fixed-point value layers by default;
    /// `eval --decoder-arithmetic float` for f32 activations).
    pub arithmetic: transgrasp_onboard::quant::Arithmetic,
    /// The gripper.
    pub gripper: GripperGeometry,
    /// How [`CategoryAssets::transfer`] transfers (the antipodal snap on by default).
    pub transfer_options: TransferOptions,
    /// Notes on how the assets were found.
    pub notes: Vec<String>,
}

/// The generator seed of a generated source's name, `<category>-<seed>` or
/// `<category>-source-<seed>`.
fn generated_seed(name: &str, category: Category) -> Option<u64> {
    let rest = name.strip_prefix(category.name())?.strip_prefix('-')?;
    let digits = rest.strip_prefix("source-").unwrap_or(rest);
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The source instance of a labels file: a generated shape named `<category>-<seed>` or
/// `<category>-source-<seed>` (the generator seed), or a mesh path (object frame; a user's
/// file placed in the canonical frame by `transgrasp label`, `object.placed_from`, is never
/// taken for a generated shape, whatever its name).
fn source_geometry(
    file: &GraspsFile,
    category: Category,
    labels_path: &Path,
) -> Result<(TriMesh, Box<dyn Sdf + Sync>, f32, String), PipelineError> {
    let obj = file.header.object.clone().unwrap_or_default();
    if let Some(name) = obj.name.as_deref().filter(|_| obj.placed_from.is_none())
        && let Some(seed) = generated_seed(name, category)
        && let Ok(shape) = GeneratedShape::sample(category, seed)
    {
        let mesh = shape
            .mesh(shape.recommended_resolution(96))
            .map_err(|e| PipelineError::Asset(format!("source shape {name}: {e}")))?;
        let size = shape.size();
        return Ok((mesh, Box::new(shape), size, format!("generated {name} (seed {seed})")));
    }
    if let Some(mesh_path) = &obj.mesh {
        let mut p = std::path::PathBuf::from(mesh_path);
        if !p.exists()
            && let Some(dir) = labels_path.parent()
        {
            p = dir.join(mesh_path);
        }
        let mesh = crate::mesh::load_mesh(&p).map_err(|e| {
            PipelineError::Asset(format!("source mesh of {}: {e}", labels_path.display()))
        })?;
        let size = mesh.diagonal();
        let sdf = crate::mesh::MeshSdf::new(&mesh)
            .map_err(|e| PipelineError::Asset(format!("source mesh {}: {e}", p.display())))?;
        let what = match &obj.placed_from {
            Some(from) => format!("mesh {} (placed from {}: {})", p.display(), from.file, from.how),
            None => format!("mesh {}", p.display()),
        };
        return Ok((mesh, Box::new(sdf), size, what));
    }
    Err(PipelineError::Asset(format!(
        "{}: the header names no source instance (`object.name` = \"{}-<seed>\" or \
         `object.mesh`): re-run the labelling",
        labels_path.display(),
        category.name()
    )))
}

/// The labels folder of `category` for the gripper named `gripper` (a preset name or a gripper
/// file's `name`): `<labels>/<gripper>/` when it holds `<category>.json` (labels are made for
/// one hand: `assets/labels/jaco2-2f/mug.json`), else `labels` itself.
pub fn labels_dir_for(labels: &Path, gripper: &str, category: Category) -> std::path::PathBuf {
    let own = labels.join(gripper);
    if !gripper.is_empty() && own.join(format!("{}.json", category.name())).is_file() {
        own
    } else {
        labels.to_path_buf()
    }
}

impl CategoryAssets {
    /// The shipped assets of `category` for `gripper`: `assets/models`, the gripper's labels
    /// under `assets/labels`, `assets/onboard` (relative to the working directory, the
    /// repository's root for the examples).
    pub fn load_shipped(
        category: Category,
        gripper: &crate::gripper::GripperSpec,
    ) -> Result<Self, PipelineError> {
        let labels = labels_dir_for(Path::new("assets/labels"), &gripper.name, category);
        Self::load(
            category,
            Path::new("assets/models"),
            &labels,
            Path::new("assets/onboard"),
            gripper.geometry,
        )
    }

    /// Loads the assets of `category` from the three folders.
    pub fn load(
        category: Category,
        models: &Path,
        labels: &Path,
        onboard: &Path,
        gripper: GripperGeometry,
    ) -> Result<Self, PipelineError> {
        let model = ShapeModel::load(models, category.name()).map_err(|e| {
            PipelineError::Asset(format!(
                "{e} (train it with `transgrasp train --category {}` or pass --models DIR)",
                category.name()
            ))
        })?;
        if model.encoder.is_none() {
            return Err(PipelineError::Asset(format!(
                "the {} model in {} has no Shape Encoder: train it with encoder steps",
                category.name(),
                models.display()
            )));
        }
        let labels_path = labels.join(format!("{}.json", category.name()));
        let file = GraspsFile::read(&labels_path).map_err(|e| {
            PipelineError::Asset(format!(
                "{e} (label the source with `transgrasp label` or pass --labels DIR)"
            ))
        })?;
        if file.header.frame != Frame::Object {
            return Err(PipelineError::Asset(format!(
                "{}: source labels must be in the object frame",
                labels_path.display()
            )));
        }
        // The labels hold only for the hand they were verified with.
        if let Ok(spec) = crate::gripper::load(&file.header.gripper)
            && spec.geometry != gripper
        {
            return Err(PipelineError::Asset(format!(
                "{}: the labels were made for the gripper `{}`, not the one configured: pass \
                 --gripper {} (or label the source for your gripper with `transgrasp label \
                 --gripper ...` and pass --labels DIR)",
                labels_path.display(),
                file.header.gripper,
                file.header.gripper
            )));
        }
        let grasps: Vec<GraspPoints> = file.grasps.iter().map(|g| g.to_points()).collect();
        let label_scores: Vec<f32> =
            file.grasps.iter().map(|g| g.score.map_or(1.0, |s| s as f32)).collect();
        if grasps.is_empty() {
            return Err(PipelineError::Asset(format!("{}: no grasp", labels_path.display())));
        }
        let (mesh, sdf, size, what) = source_geometry(&file, category, &labels_path)?;
        let samples = sample_shape(&mesh, &*sdf, size, &SampleCounts::default(), 7)
            .map_err(|e| PipelineError::Asset(format!("source samples: {e}")))?;
        let frozen = FrozenDecoder::new(&model);
        let (source_code, _) = frozen
            .fit(FitTarget::Dense(&samples), &FitConfig::default())
            .map_err(|e| PipelineError::Asset(format!("source code fit: {e}")))?;
        let decoder =
            model.dif.decoder(&source_code).map_err(|e| PipelineError::Asset(e.to_string()))?;
        let template = source_to_template(&decoder, &grasps, size)
            .map_err(|e| PipelineError::Asset(e.to_string()))?;
        let l = model.dif.latent_dim;
        let mean_code = model.mean_code();
        let tgq = onboard.join(format!("{}.tgq", category.name()));
        let mut notes = vec![format!("source: {what}, {} labels", grasps.len())];
        let quantized = match std::fs::read(&tgq) {
            Ok(b) => {
                let check = match transgrasp_onboard::quant::format::Model::parse(&b) {
                    Ok(m) if m.latent_dim() == l => Ok(()),
                    Ok(_) => Err("its latent size differs from the model's".to_string()),
                    Err(e) => Err(format!("{e:?}")),
                };
                match check {
                    Ok(()) => Some(b),
                    Err(why) => {
                        notes.push(format!(
                            "{}: {why}; refinement on the float decoder",
                            tgq.display()
                        ));
                        None
                    }
                }
            }
            Err(_) => {
                notes.push(format!("{} not found: refinement on the float decoder", tgq.display()));
                None
            }
        };
        Ok(Self {
            category,
            prior: DifPrior::new(&model.dif),
            model,
            mean_code,
            labels: grasps,
            label_scores,
            source_size: size,
            source_code,
            template,
            quantized,
            arithmetic: transgrasp_onboard::quant::Arithmetic::default(),
            gripper,
            transfer_options: TransferOptions { max_width: gripper.stroke, ..Default::default() },
            notes,
        })
    }

    /// `n` source grasp indices, seeded (all when there are fewer).
    pub fn candidate_indices(&self, n: usize, seed: u64) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.labels.len()).collect();
        if n < idx.len() {
            idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
            idx.truncate(n);
            idx.sort_unstable();
        }
        idx
    }

    /// The template grasps of the given source indices.
    pub fn template_subset(&self, idx: &[usize]) -> TemplateGrasps {
        TemplateGrasps {
            p1: idx.iter().map(|&i| self.template.p1[i]).collect(),
            p2: idx.iter().map(|&i| self.template.p2[i]).collect(),
            depth: idx.iter().map(|&i| self.template.depth[i]).collect(),
            approach: idx.iter().map(|&i| self.template.approach[i]).collect(),
        }
    }

    /// Whether refinement runs on the quantized decoder.
    pub fn refines_quantized(&self) -> bool {
        self.quantized.is_some()
    }

    /// The refined grasps (object frame under `est`, m) as selection candidates, in input
    /// order: their camera-frame form, the scene verdict of `check`, the open gripper's
    /// clearance from `decoder`'s surface (scaled by `est.scale`) and their source label's score.
    pub fn candidates<S: Sdf + ?Sized>(
        &self,
        refined: &[RefinedGrasp],
        source_index: &[usize],
        est: &ObjectPose,
        decoder: &S,
        field: Option<&SparseField>,
        check: &SceneCheck,
    ) -> Vec<RankedGrasp> {
        let valid: Vec<GraspPoints> =
            refined.iter().filter(|r| r.is_valid()).map(|r| r.grasp).collect();
        let mut clearances =
            open_clearances(decoder, field, est.scale, &self.gripper, &valid).into_iter();
        refined
            .iter()
            .zip(source_index)
            .map(|(r, &si)| {
                let camera = grasp_to_camera(&r.grasp, est);
                let scene = match camera.to_pose() {
                    Ok(p) if r.is_valid() => check.check(&p, &self.gripper),
                    _ => SceneVerdict::Clear,
                };
                let clearance = if r.is_valid() {
                    clearances.next().unwrap_or(f32::NEG_INFINITY)
                } else {
                    f32::NEG_INFINITY
                };
                RankedGrasp {
                    object: r.grasp,
                    camera,
                    refined: *r,
                    scene,
                    clearance,
                    source_index: si,
                    source_score: self.label_scores.get(si).copied().unwrap_or(1.0),
                    observed_gap: f32::INFINITY,
                    lever: f32::NAN,
                    moment: f32::NAN,
                }
            })
            .collect()
    }

    /// The float decoder of code `z`.
    pub fn decoder(&self, z: &[f32]) -> Result<Decoder, PipelineError> {
        self.model.dif.decoder(z).map_err(|e| PipelineError::Asset(e.to_string()))
    }

    /// The quantized decoder of code `z` in this category's arithmetic, when the category has
    /// one.
    fn quantized_decoder(
        &self,
        z: &[f32],
    ) -> Result<Option<transgrasp_onboard::quant::Decoder<'_>>, PipelineError> {
        let Some(bytes) = &self.quantized else { return Ok(None) };
        let err = stage("refine");
        let model = transgrasp_onboard::quant::format::Model::parse(bytes)
            .map_err(|e| err(format!("{e:?}")))?;
        let mut dec = transgrasp_onboard::quant::decoder::Decoder::new(model, z)
            .map_err(|e| err(format!("{e:?}")))?;
        dec.set_arithmetic(self.arithmetic);
        Ok(Some(dec))
    }

    /// Refines `grasps` (object frame, metres, an object of size `size` with code `z`) with the
    /// onboard refinement, on the quantized decoder when present, else on the float decoder.
    pub fn refine(
        &self,
        grasps: &[GraspPoints],
        z: &[f32],
        size: f32,
        config: &RefineConfig,
    ) -> Result<Vec<RefinedGrasp>, PipelineError> {
        let mut out = vec![RefinedGrasp::default(); grasps.len()];
        let err = stage("refine");
        match self.quantized_decoder(z)? {
            Some(dec) => {
                let sdf = Scaled { inner: dec, scale: size };
                for (c_in, c_out) in grasps.chunks(256).zip(out.chunks_mut(256)) {
                    refine_batch(&sdf, &self.gripper, c_in, config, c_out)
                        .map_err(|e| err(e.to_string()))?;
                }
            }
            None => {
                let sdf = Scaled { inner: self.decoder(z)?, scale: size };
                for (c_in, c_out) in grasps.chunks(256).zip(out.chunks_mut(256)) {
                    refine_batch(&sdf, &self.gripper, c_in, config, c_out)
                        .map_err(|e| err(e.to_string()))?;
                }
            }
        }
        Ok(out)
    }

    /// Transfers the source grasps `idx` onto the object with code `z` and size `size`
    /// (surface extraction at `resolution`).
    pub fn transfer(
        &self,
        idx: &[usize],
        z: &[f32],
        size: f32,
        resolution: usize,
    ) -> Result<TransferStage, PipelineError> {
        let t0 = Instant::now();
        let dec = self.decoder(z)?;
        let (mesh, field) = extract_surface_and_field(&dec, resolution)
            .map_err(|e| stage("surface")(e.to_string()))?;
        let t1 = Instant::now();
        let solid = field.solid().map(|(c, v)| SolidEstimate {
            centre: Vec3::new(c[0], c[1], c[2]) * size,
            volume_m3: (v * f64::from(size).powi(3)) as f32,
        });
        let normals = mesh.vertex_normals();
        let surface = TargetSurface::with_normals(&dec, mesh.vertices, normals)
            .map_err(|e| stage("transfer")(e.to_string()))?;
        let mut out = transfer(&self.template_subset(idx), &surface, size, &self.transfer_options)
            .map_err(|e| stage("transfer")(e.to_string()))?;
        if self.transfer_options.antipodal_snap {
            snap_grasps(&mut out.grasps, &dec, size);
        }
        if let Some(c) = self.transfer_options.palm_clearance {
            clear_palm(&mut out.grasps, &dec, Some(&field), size, &self.gripper, c);
        }
        out.source_index = out.source_index.iter().map(|&k| idx[k]).collect();
        let t2 = Instant::now();
        Ok(TransferStage {
            transferred: out,
            field,
            solid,
            surface_ms: (t1 - t0).as_secs_f64() * 1e3,
            transfer_ms: (t2 - t1).as_secs_f64() * 1e3,
        })
    }
}

/// What [`CategoryAssets::transfer`] gives.
#[derive(Debug, Clone)]
pub struct TransferStage {
    /// The transferred grasps.
    pub transferred: Transferred,
    /// The decoder's field as the surface extraction sampled it: its bounds spare later queries
    /// at the same code (the clearance check, the clutter test).
    pub field: SparseField,
    /// The reconstruction as a uniform solid, from the sampled field ([`SparseField::solid`];
    /// `None` if nothing is inside).
    pub solid: Option<SolidEstimate>,
    /// Time of the surface extraction (ms).
    pub surface_ms: f64,
    /// Time of the transfer proper (ms).
    pub transfer_ms: f64,
}

/// The reconstructed surface as a uniform solid: what the selection knows of the object's mass
/// distribution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolidEstimate {
    /// Centre of the enclosed volume (object frame under the estimate, m): the centre of mass
    /// of a uniform object.
    pub centre: Vec3,
    /// Enclosed volume (m^3).
    pub volume_m3: f32,
}

/// The encoder as the pose estimator's code initialisation.
pub struct EncoderInit<'a>(pub &'a EncoderWeights);

impl LatentInit for EncoderInit<'_> {
    fn code(&self, canonical: &[[f32; 3]]) -> Vec<f32> {
        self.0.encode(canonical).unwrap_or_default()
    }
}

/// Settings of one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateOptions {
    /// Up direction source.
    pub up: UpPrior,
    /// Source grasps transferred (candidates).
    pub candidates: usize,
    /// Surface extraction resolution.
    pub resolution: usize,
    /// Pose estimator settings.
    pub pose: PoseOptions,
    /// Refinement settings.
    pub refine: RefineConfig,
    /// Reject grasps that collide with the table or clutter.
    pub scene_checks: bool,
    /// Drop the object's stray points (flying pixels; [`crate::cloud::stray`]) before the
    /// pose fit.
    pub drop_stray: bool,
    /// Move each object point along its view ray to its neighbourhood's median range
    /// ([`crate::cloud::smooth::smooth_ranges`]) before the pose fit.
    pub smooth_ranges: bool,
    /// How the grasps are ranked for the selection.
    pub selection: Selection,
    /// Seed of every random choice.
    pub seed: u64,
}

impl Default for EstimateOptions {
    fn default() -> Self {
        Self {
            up: UpPrior::TableAuto,
            candidates: 100,
            resolution: 40,
            pose: PoseOptions::default(),
            refine: RefineConfig::default(),
            scene_checks: true,
            drop_stray: true,
            smooth_ranges: true,
            selection: Selection::default(),
            seed: 0,
        }
    }
}

/// The settings of [`rank`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Selection {
    /// Clearance (m) the open gripper must keep from the reconstruction to rank first among
    /// its class ([`MIN_OPEN_CLEARANCE_M`] by default).
    pub min_clearance: f32,
    /// Grasps whose two contacts both lie within this distance (m) of the observed cloud rank
    /// before all others ([`MAX_OBSERVED_GAP_M`] by default; negative: no such class).
    pub max_observed_gap: f32,
    /// How the clear grasps are ordered.
    pub order: SelectionOrder,
    /// The clear grasps (those that keep `min_clearance`) whose gravity moment about the
    /// closing line ([`RankedGrasp::moment`], N m) is within this rank before every other
    /// grasp, the observed class included ([`MAX_MOMENT_NM`] by default; infinite: no such
    /// tier, the order of before).
    pub max_moment: f32,
    /// Density (kg/m^3) assumed of the object to weigh the reconstruction with
    /// ([`ASSUMED_DENSITY_KG_M3`] by default).
    pub density_kg_m3: f32,
}

impl Default for Selection {
    fn default() -> Self {
        Self {
            min_clearance: MIN_OPEN_CLEARANCE_M,
            max_observed_gap: MAX_OBSERVED_GAP_M,
            order: SelectionOrder::Robust,
            max_moment: MAX_MOMENT_NM,
            density_kg_m3: ASSUMED_DENSITY_KG_M3,
        }
    }
}

/// Largest distance (m) of a grasp's contacts from the observed cloud for the grasp to rank in
/// the first, observed class ([`RankedGrasp::observed_gap`]). A contact on the seen surface is
/// where the camera put it; one on the reconstructed, unseen side is where the pose and the
/// shape code put it, centimetres off when they are. Measured with `transgrasp eval
/// --skip-table1 --study-selection` (every ranked grasp tried on the true object): on the
/// bowls, grasps with both contacts within 10 mm of the cloud held 63-81% of the time, those
/// beyond 20 mm 0-4%; the gate was chosen on seed 0 (10 objects a category, the selection
/// replayed on the recorded outcomes: Table 2 bowl 20 -> 80%, mug and bottle 100%) and checked
/// on seed 1 (20 a category, replayed: bowl 50 -> 85%, mug 100 -> 95%, bottle 100%; measured:
/// 75 / 95 / 100%); 8 and 15 mm did worse (docs/MEASUREMENTS.md issue 6).
pub const MAX_OBSERVED_GAP_M: f32 = 0.01;

/// Density (kg/m^3) the selection assumes of the object: glazed ceramic, the physics trials'.
pub const ASSUMED_DENSITY_KG_M3: f32 = transgrasp_sim::CERAMIC_DENSITY;

/// Largest gravity moment (N m) about a grasp's closing line for the grasp to rank with the
/// first of the usable ones ([`RankedGrasp::moment`], [`rank`]). The fingers hold a twist about
/// the line they close along only by their contacts' friction, and the lift and the arm's
/// motions accelerate the object's mass about it: under lift-and-shake a bottle's clear grasps
/// held 99% of the time below 0.1 N m and 49% above 1.2 (40 bottles), a mug's 87% below 0.1
/// and 16% from 0.3 to 0.4 (40 mugs). Measured with `transgrasp eval --category C --objects 20
/// --seed S --skip-table1 --study-selection --protocol lift-shake` (each ranked grasp tried on
/// the true object), the limit chosen on seed 2 by replaying the selection on the recorded
/// outcomes (0.2 to 0.5 N m alike: bottle 100% against 90% without, mug 100 and bowl 95% as
/// without; 0.6 / 0.8: bottle 95 / 90%), the middle of that range taken, and checked on seed 3
/// (95 / 95 / 80%, as without) and then measured on new objects (seeds 4 and 5, 40 a category:
/// docs/MEASUREMENTS.md issue 6, "Grasps near the centre of mass").
pub const MAX_MOMENT_NM: f32 = 0.3;

/// How [`rank`] orders the valid, scene-clear grasps that keep the clearance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SelectionOrder {
    /// The most robust source label first (its score: the fraction of jittered lift-and-shake
    /// trials it held on the source), ties by the onboard rule.
    #[default]
    Robust,
    /// The onboard selection rule (`select_grasp`): collision-free by anti + touch, then total.
    Onboard,
    /// The most open-gripper clearance from the reconstruction first.
    Clearance,
}

/// One output grasp.
#[derive(Debug, Clone, PartialEq)]
pub struct RankedGrasp {
    /// Object frame (estimated), metres.
    pub object: GraspPoints,
    /// Camera frame.
    pub camera: GraspPoints,
    /// Refinement result.
    pub refined: RefinedGrasp,
    /// Scene verdict.
    pub scene: SceneVerdict,
    /// Smallest distance (m) from the open gripper (at the opening the execution starts from)
    /// to the reconstructed surface, [`open_clearance`]; negative inside.
    pub clearance: f32,
    /// Index of the source label.
    pub source_index: usize,
    /// The source label's robustness score ([`CategoryAssets::label_scores`]).
    pub source_score: f32,
    /// How far the farther contact lies from the observed cloud (m, camera frame): a contact
    /// on the seen surface is where the camera put it, one on the reconstructed far side is
    /// where the pose and the shape code put it. Infinite where nothing was observed.
    pub observed_gap: f32,
    /// Distance (m) from the closing line (through both contacts) to the reconstruction's centre
    /// of mass ([`SolidEstimate::centre`], [`set_levers`]): the arm that accelerations of the
    /// lift and of the arm's motion twist the object about the fingers with. NaN when unknown.
    pub lever: f32,
    /// The weight of the reconstruction as a solid of the selection's density
    /// ([`Selection::density_kg_m3`], by default [`ASSUMED_DENSITY_KG_M3`]) times
    /// [`Self::lever`] (N m): the moment gravity twists the object with when the closing line
    /// is level and the centre of mass beside it, and the scale of the arm's accelerations'.
    /// NaN when unknown.
    pub moment: f32,
}

/// Smallest clearance the selection asks of the open gripper against the reconstructed
/// surface (m): the reconstruction and the pose are each a few millimetres off the real object,
/// and a grasp whose open finger grazes the reconstruction starts inside the real object as
/// often as not. Measured with `transgrasp eval --skip-table1 --min-clearance M` (Table 2):
/// chosen on seed 0 (10 objects a category), checked on seed 1 (20 objects): 2 / 10 / 20 mm
/// gave JACO2 mugs 60 / 80 / 70%, Franka bottles 75 / 85 / 85%, Franka mugs 40 / 40 / 35%.
pub const MIN_OPEN_CLEARANCE_M: f32 = 0.01;

/// Gripper surface points of the clearance check (denser than refinement's 150).
const CLEARANCE_POINTS: PointCounts = PointCounts { palm: 96, per_finger: 160 };

/// The smallest signed distance (m) from the gripper, opened as the physics trial and the
/// driver open it ([`GripperGeometry::approach_opening`]: twice the grasp width, and at
/// least the width plus the gripper's approach clearance per finger, where the stroke allows), at `grasp` (object frame, m) to the surface of `decoder` scaled by `size`.
/// `NEG_INFINITY` for a grasp without a pose.
pub fn open_clearance<S: Sdf + ?Sized>(
    decoder: &S,
    size: f32,
    gripper: &GripperGeometry,
    grasp: &GraspPoints,
) -> f32 {
    open_clearances(decoder, None, size, gripper, core::slice::from_ref(grasp))
        .first()
        .copied()
        .unwrap_or(f32::NEG_INFINITY)
}

/// [`open_clearance`] of each of `grasps`, with every grasp's points in one decoder batch.
/// With `field` (the same decoder's field, sampled by the surface extraction) only the points
/// whose lower bound is below the least upper bound of their grasp's points are evaluated: the
/// nearest point is always among them, so each minimum is the same (measured: MEASUREMENTS
/// issue 6), for a fraction of the queries.
pub fn open_clearances<S: Sdf + ?Sized>(
    decoder: &S,
    field: Option<&SparseField>,
    size: f32,
    gripper: &GripperGeometry,
    grasps: &[GraspPoints],
) -> Vec<f32> {
    // Per grasp, the range of its points in `x` (empty: no pose or no gripper points).
    let mut spans = Vec::with_capacity(grasps.len());
    let mut x: Vec<Vec3> = Vec::new();
    for grasp in grasps {
        let start = x.len();
        if let Ok(pose) = grasp.to_pose() {
            let opening = gripper.approach_opening(pose.width);
            if let Ok(points) = GripperPoints::<512>::sample(gripper, opening, CLEARANCE_POINTS, 0)
            {
                x.extend(points.points().iter().map(|q| pose.transform_point(q) / size));
            }
        }
        if let Some(field) = field {
            // Keep the points that may be the nearest (and any whose bound is not a number).
            let points: Vec<Vec3> = x.drain(start..).collect();
            let bounds: Vec<(f32, f32)> =
                points.iter().map(|q| field.bounds(&[q.x, q.y, q.z])).collect();
            let least_hi = bounds.iter().map(|b| b.1).fold(f32::INFINITY, f32::min);
            let may_be_nearest = |lo: f32| lo <= least_hi || lo.is_nan();
            x.extend(
                points.into_iter().zip(bounds).filter(|(_, b)| may_be_nearest(b.0)).map(|(q, _)| q),
            );
        }
        spans.push(start..x.len());
    }
    let mut d = vec![0.0f32; x.len()];
    decoder.distance_batch(&x, &mut d);
    spans
        .into_iter()
        .map(|r| match d.get(r) {
            Some(v) if !v.is_empty() => v.iter().copied().fold(f32::INFINITY, f32::min) * size,
            _ => f32::NEG_INFINITY,
        })
        .collect()
}

/// Observed points farther than this (m) from the fitted surface are clutter.
const CLUTTER_DISTANCE: f32 = 0.015;

/// Whether `|sdf| > threshold` at each of `points`, from `field`'s bounds where they decide it
/// and from `decoder` (the field's decoder) elsewhere.
fn sdf_beyond(
    decoder: &Decoder,
    field: &SparseField,
    points: &[[f32; 3]],
    threshold: f32,
) -> Vec<bool> {
    let mut out = vec![false; points.len()];
    let mut open = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let (lo, hi) = field.bounds(p);
        if lo > threshold || hi < -threshold {
            out[i] = true;
        } else if !(lo >= -threshold && hi <= threshold) {
            open.push(i);
        }
    }
    let x: Vec<[f32; 3]> = open.iter().map(|&i| points[i]).collect();
    for (&i, v) in open.iter().zip(decoder.sdf_many(&x)) {
        out[i] = v.abs() > threshold;
    }
    out
}

/// The output of [`estimate`].
#[derive(Debug, Clone)]
pub struct EstimateOutput {
    /// The prepared cloud's notes.
    pub notes: Vec<String>,
    /// The table, when found (camera frame).
    pub table: Option<Plane>,
    /// The pose estimate.
    pub pose: PoseEstimate,
    /// Grasps in rank order (0 = selected): valid and scene-clear first, by the selection rule.
    pub grasps: Vec<RankedGrasp>,
    /// Transferred grasps dropped as degenerate.
    pub dropped: usize,
    /// Grasps rejected by the scene checks.
    pub scene_rejected: usize,
    /// The object's stray points dropped before the pose fit ([`EstimateOptions::drop_stray`]).
    pub stray_points: usize,
    /// The reconstruction as a solid (object frame under `pose`; [`TransferStage::solid`]).
    pub solid: Option<SolidEstimate>,
    /// Per-stage wall time (ms), in order.
    pub timings: Vec<(&'static str, f64)>,
}

/// Runs the method on one camera-frame cloud.
pub fn estimate(
    assets: &CategoryAssets,
    cloud: &[[f32; 3]],
    opts: &EstimateOptions,
) -> Result<EstimateOutput, PipelineError> {
    let mut timings = Vec::new();
    let t = Instant::now();
    let prepared = prepare_cloud(cloud, opts.seed)?;
    timings.push(("cloud", t.elapsed().as_secs_f64() * 1e3));

    let t = Instant::now();
    let mut notes = prepared.notes.clone();
    let (object_points, up, table) = match opts.up {
        UpPrior::Gravity(g) => {
            let n = g.norm();
            if !(n.is_finite() && n > 0.0) {
                return Err(PipelineError::Cloud(format!(
                    "--gravity {:?} is not a finite non-zero vector",
                    [g.x, g.y, g.z]
                )));
            }
            (prepared.points.clone(), Some(-g / n), None)
        }
        UpPrior::None => (prepared.points.clone(), None, None),
        UpPrior::TableAuto => {
            let fit = find_table(
                &prepared.points,
                &RansacOptions { seed: opts.seed, ..RansacOptions::default() },
            );
            match fit {
                Some(f) => {
                    let keep = f.points_above(&prepared.points);
                    notes.push(format!(
                        "table plane: {} inliers, {} object points",
                        f.inliers,
                        keep.len()
                    ));
                    if keep.len() < MIN_CLOUD_POINTS {
                        return Err(PipelineError::Cloud(format!(
                            "only {} points lie above the table plane: the object is not in view",
                            keep.len()
                        )));
                    }
                    (keep, Some(f.plane.normal), Some(f.plane))
                }
                None => {
                    return Err(PipelineError::Cloud(
                        "--table auto found no table plane in the cloud (a segmented cloud has \
                         none): pass --gravity X,Y,Z (camera frame) or leave both out for a \
                         full-rotation search"
                            .into(),
                    ));
                }
            }
        }
    };
    timings.push(("table/gravity", t.elapsed().as_secs_f64() * 1e3));

    let t = Instant::now();
    let (object_points, stray) = if opts.drop_stray {
        crate::cloud::stray::drop_stray_points(&object_points)
    } else {
        (object_points, 0)
    };
    if stray > 0 {
        notes.push(format!("dropped {stray} stray (flying-pixel) point(s) off the object"));
    }
    if object_points.len() < MIN_CLOUD_POINTS {
        return Err(PipelineError::Cloud(format!(
            "only {} object points are left once the stray ones go: move the camera closer",
            object_points.len()
        )));
    }
    timings.push(("stray points", t.elapsed().as_secs_f64() * 1e3));

    let t = Instant::now();
    let object_points = if opts.smooth_ranges {
        crate::cloud::smooth::smooth_ranges(&object_points)
    } else {
        object_points
    };
    timings.push(("range smoothing", t.elapsed().as_secs_f64() * 1e3));

    let t = Instant::now();
    let encoder = assets
        .model
        .encoder
        .as_ref()
        .ok_or_else(|| PipelineError::Asset("the model has no Shape Encoder".into()))?;
    let pose = estimate_pose(
        &assets.prior,
        &EncoderInit(encoder),
        &assets.mean_code,
        &object_points,
        up,
        table.as_ref(),
        &PoseOptions { seed: opts.seed, ..opts.pose }.for_category(assets.category),
    )
    .map_err(|e| stage("pose")(e.to_string()))?;
    timings.push(("pose+latent", t.elapsed().as_secs_f64() * 1e3));

    let idx = assets.candidate_indices(opts.candidates, opts.seed);
    let stage = assets.transfer(&idx, &pose.latent, pose.pose.scale, opts.resolution)?;
    let transferred = &stage.transferred;
    timings.push(("surface", stage.surface_ms));
    timings.push(("transfer", stage.transfer_ms));

    let t = Instant::now();
    let refined =
        assets.refine(&transferred.grasps, &pose.latent, pose.pose.scale, &opts.refine)?;
    timings.push(("refine", t.elapsed().as_secs_f64() * 1e3));

    let t = Instant::now();
    let est: ObjectPose = pose.pose;
    let decoder = assets.decoder(&pose.latent)?;
    let check = if opts.scene_checks {
        // Clutter: observed points off the table and far from the fitted surface.
        let x: Vec<[f32; 3]> = object_points
            .iter()
            .map(|p| {
                let q = est.to_shape(&Vector3::new(p[0], p[1], p[2]));
                [q.x, q.y, q.z]
            })
            .collect();
        let d = sdf_beyond(&decoder, &stage.field, &x, CLUTTER_DISTANCE / est.scale);
        let clutter: Vec<[f32; 3]> =
            object_points.iter().zip(&d).filter(|(_, far)| **far).map(|(p, _)| *p).collect();
        SceneCheck::new(table, &clutter).with_object(&object_points)
    } else {
        SceneCheck::new(None, &[])
    };
    let mut grasps = assets.candidates(
        &refined,
        &transferred.source_index,
        &est,
        &decoder,
        Some(&stage.field),
        &check,
    );
    set_observed_gaps(&mut grasps, &object_points);
    set_levers(&mut grasps, stage.solid.as_ref(), opts.selection.density_kg_m3);
    let scene_rejected = grasps.iter().filter(|g| g.scene != SceneVerdict::Clear).count();
    timings.push(("scene", t.elapsed().as_secs_f64() * 1e3));

    let t = Instant::now();
    rank(&mut grasps, &opts.refine, &opts.selection);
    timings.push(("select", t.elapsed().as_secs_f64() * 1e3));
    Ok(EstimateOutput {
        notes,
        table,
        pose,
        grasps,
        dropped: transferred.dropped.total(),
        scene_rejected,
        stray_points: stray,
        solid: stage.solid,
        timings,
    })
}

/// Sets each grasp's [`RankedGrasp::lever`] and [`RankedGrasp::moment`] from the
/// reconstruction's `solid` of density `density_kg_m3` (NaN for every grasp without one).
pub fn set_levers(grasps: &mut [RankedGrasp], solid: Option<&SolidEstimate>, density_kg_m3: f32) {
    const GRAVITY_MPS2: f32 = 9.81;
    for g in grasps {
        (g.lever, g.moment) = match solid {
            Some(s) => {
                let lever = distance_to_line(&s.centre, &g.object.p1, &g.object.p2);
                (lever, density_kg_m3 * s.volume_m3 * GRAVITY_MPS2 * lever)
            }
            None => (f32::NAN, f32::NAN),
        };
    }
}

/// Distance from `c` to the line through `a` and `b` (to `a` when they coincide).
fn distance_to_line(c: &Vec3, a: &Vec3, b: &Vec3) -> f32 {
    let (w, u) = (c - a, b - a);
    let n = u.norm();
    if n > 0.0 { w.cross(&u).norm() / n } else { w.norm() }
}

/// Sets each grasp's [`RankedGrasp::observed_gap`]: the distance from its farther contact to
/// the nearest of the observed `points` (camera frame).
pub fn set_observed_gaps(grasps: &mut [RankedGrasp], points: &[[f32; 3]]) {
    if points.is_empty() {
        return;
    }
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(points) else {
        return;
    };
    let gap = |p: &Vec3| {
        tree.query(&[p.x, p.y, p.z])
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute()
            .distance
            .sqrt()
    };
    for g in grasps {
        g.observed_gap = gap(&g.camera.p1).max(gap(&g.camera.p2));
    }
}

/// Orders grasps. First the valid, scene-clear grasps whose open gripper clears the
/// reconstruction by `min_clearance` (default [`MIN_OPEN_CLEARANCE_M`]), by `order` (default:
/// the most robust source label first, then the onboard selection rule `select_grasp`:
/// collision-free by anti + touch, then by total); then the valid scene-clear ones that do not
/// (most clearance first); then the scene-rejected and the invalid, by the onboard rule. Before
/// all of them, in the same order among themselves, the valid scene-clear grasps whose contacts
/// both lie within `max_observed_gap` of the observed cloud (default [`MAX_OBSERVED_GAP_M`]).
/// And before all that, in the same order, the clear grasps of the first class whose gravity
/// moment about the closing line is known and within `max_moment` (default [`MAX_MOMENT_NM`];
/// infinite: no such tier).
pub fn rank(grasps: &mut Vec<RankedGrasp>, cfg: &RefineConfig, selection: &Selection) {
    let Selection { min_clearance, max_observed_gap, order, max_moment, .. } = *selection;
    let class = |g: &RankedGrasp| {
        if !g.refined.is_valid() {
            3
        } else if g.scene != SceneVerdict::Clear {
            2
        } else if g.clearance.is_nan() || g.clearance < min_clearance {
            1
        } else {
            0
        }
    };
    let mut pool: Vec<RankedGrasp> = std::mem::take(grasps);
    for c in 0..4 {
        let mut group: Vec<RankedGrasp> = pool.iter().filter(|g| class(g) == c).cloned().collect();
        if c == 1 || (c == 0 && order == SelectionOrder::Clearance) {
            // Too close to the reconstruction, or asked for: the most clearance first.
            group.sort_by(|a, b| b.clearance.total_cmp(&a.clearance));
        } else if c < 3 {
            // Collision-free first by anti + touch, then by total: select_grasp's rule as a sort
            // (after the source score where asked, in the clear class).
            let w = cfg.weights;
            let by_score = c == 0 && order == SelectionOrder::Robust;
            group.sort_by(|a, b| {
                let key = |g: &RankedGrasp| {
                    let l = &g.refined.loss;
                    (
                        l.collision != 0.0,
                        if l.collision == 0.0 { l.grasp_quality(&w) } else { l.total },
                    )
                };
                let (ka, kb) = (key(a), key(b));
                let score = if by_score {
                    b.source_score.total_cmp(&a.source_score)
                } else {
                    Ordering::Equal
                };
                score.then(ka.0.cmp(&kb.0)).then(ka.1.total_cmp(&kb.1))
            });
        }
        grasps.extend(group);
    }
    pool.clear();
    // Stable sorts, each part in the order above: the observed class first; then, with a
    // finite moment limit, the clear grasps within it before all others (an unknown moment is
    // not within it: without the reconstruction's solid, the order of before).
    let observed = |g: &RankedGrasp| {
        g.refined.is_valid() && g.scene == SceneVerdict::Clear && g.observed_gap <= max_observed_gap
    };
    grasps.sort_by_key(|g| !observed(g));
    if max_moment.is_finite() {
        grasps.sort_by_key(|g| !(class(g) == 0 && g.moment <= max_moment));
    }
}

#[cfg(test)]
mod tests {
    use transgrasp_onboard::shapes::Cylinder;

    use super::*;

    /// A grasp across a 4 cm vertical cylinder at mid height, approaching along +x, the
    /// contact line `depth` from the gripper origin.
    fn across(depth: f32) -> GraspPoints {
        GraspPoints {
            p1: Vec3::new(0.0, -0.02, 0.0),
            p2: Vec3::new(0.0, 0.02, 0.0),
            depth,
            approach: Vec3::new(1.0, 0.0, 0.0),
        }
    }

    #[test]
    fn only_a_generated_sources_own_names_give_a_generator_seed() {
        assert_eq!(generated_seed("mug-7", Category::Mug), Some(7));
        assert_eq!(generated_seed("mug-source-12", Category::Mug), Some(12));
        // A user's file whose name ends in digits is not a generated shape.
        for name in ["mug-source", "mug_01", "mug-scan-3", "mugs-3", "mug-", "bowl-3"] {
            assert_eq!(generated_seed(name, Category::Mug), None, "{name}");
        }
    }

    #[test]
    fn the_open_gripper_clears_a_cylinder_by_the_opening_beyond_its_radius() {
        let cyl =
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.02, half_height: 0.05 };
        let franka = GripperGeometry::FRANKA;
        // Opened to 8 cm (twice 4 cm, the stroke): the inner faces 2 cm from the surface.
        let c = open_clearance(&cyl, 1.0, &franka, &across(franka.tcp_z));
        assert!((0.015..=0.0205).contains(&c), "{c}");
        // The palm driven 7 cm past the contact line is inside the cylinder.
        let deep = open_clearance(&cyl, 1.0, &franka, &across(franka.tcp_z - 0.07));
        assert!(deep < 0.0, "{deep}");
        // The same object in shape units (size 0.1 m): the same clearance in metres.
        let scaled = Cylinder { radius: 0.2, half_height: 0.5, ..cyl };
        let s = open_clearance(&scaled, 0.1, &franka, &across(franka.tcp_z));
        assert!((s - c).abs() < 1e-4, "{s} vs {c}");
    }

    #[test]
    fn the_fields_bounds_spare_queries_and_keep_every_clearance() {
        // A cylinder in shape units (size 0.1 m), its field sampled as the surface extraction
        // samples the decoder's; grasps across it at depths from clear to the palm inside.
        let cyl =
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.2, half_height: 0.4 };
        let grid = crate::mesh::marching::Grid::new([-0.5; 3], [0.5; 3], 40).unwrap();
        let field = crate::nn::eval::sparse_field(
            |pts: &[[f32; 3]]| {
                let x: Vec<Vec3> = pts.iter().map(|p| Vec3::new(p[0], p[1], p[2])).collect();
                let mut d = vec![0.0; x.len()];
                cyl.distance_batch(&x, &mut d);
                d
            },
            &grid,
            1.0,
        );
        let gripper = GripperGeometry::JACO2_2F;
        let grasps: Vec<GraspPoints> = (0..24)
            .map(|i| {
                let a = i as f32 * 0.7;
                let mut g = across(gripper.tcp_z - 0.015 * (i % 6) as f32);
                g.approach = Vec3::new(a.cos(), a.sin(), 0.0);
                g.p1 = Vec3::new(a.sin() * 0.02, -a.cos() * 0.02, 0.001 * i as f32);
                g.p2 = -g.p1;
                g
            })
            .collect();
        let counted = std::cell::Cell::new(0usize);
        struct Counting<'a>(&'a Cylinder, &'a std::cell::Cell<usize>);
        impl Sdf for Counting<'_> {
            fn distance(&self, p: &Vec3) -> f32 {
                self.1.set(self.1.get() + 1);
                self.0.distance(p)
            }
            fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
                self.0.distance_gradient(p)
            }
        }
        let all = open_clearances(&Counting(&cyl, &counted), None, 0.1, &gripper, &grasps);
        let queried_all = counted.replace(0);
        let bounded =
            open_clearances(&Counting(&cyl, &counted), Some(&field), 0.1, &gripper, &grasps);
        assert_eq!(all, bounded);
        assert!(all.iter().any(|c| *c < 0.0) && all.iter().any(|c| *c > 0.0), "{all:?}");
        assert!(counted.get() * 2 < queried_all, "{} of {queried_all} points", counted.get());
    }

    fn candidate(
        id: usize,
        score: f32,
        anti: f32,
        clearance: f32,
        scene: SceneVerdict,
    ) -> RankedGrasp {
        let g = across(0.1);
        let loss = transgrasp_onboard::refine::LossTerms {
            anti,
            touch: 0.0,
            collision: 0.0,
            reg: 0.0,
            total: anti,
        };
        RankedGrasp {
            object: g,
            camera: g,
            refined: RefinedGrasp {
                grasp: g,
                pose: g.to_pose().ok(),
                loss,
                initial_loss: loss,
                best_step: 0,
                status: transgrasp_onboard::refine::GraspStatus::Refined,
            },
            scene,
            clearance,
            source_index: id,
            source_score: score,
            observed_gap: f32::INFINITY,
            lever: f32::NAN,
            moment: f32::NAN,
        }
    }

    #[test]
    fn the_robust_order_puts_the_best_scored_clear_grasp_first_and_the_onboard_rule_breaks_ties() {
        let cfg = RefineConfig::default();
        let clear = SceneVerdict::Clear;
        let pool = vec![
            candidate(0, 0.5, 0.01, 0.02, clear),
            candidate(1, 1.0, 0.30, 0.02, clear),
            candidate(2, 1.0, 0.10, 0.02, clear),
            // The best score, but too close to the reconstruction: after every clear grasp.
            candidate(3, 1.0, 0.00, 0.001, clear),
            // Through the table: last.
            candidate(4, 1.0, 0.00, 0.05, SceneVerdict::BelowTable(0.01)),
        ];
        let order = |o: SelectionOrder| {
            let mut g = pool.clone();
            rank(&mut g, &cfg, &Selection { order: o, ..Selection::default() });
            g.iter().map(|g| g.source_index).collect::<Vec<_>>()
        };
        assert_eq!(order(SelectionOrder::Robust), [2, 1, 0, 3, 4]);
        assert_eq!(order(SelectionOrder::Onboard), [0, 2, 1, 3, 4]);
    }

    #[test]
    fn clear_grasps_within_the_moment_limit_rank_first_the_rest_in_their_own_order() {
        let cfg = RefineConfig::default();
        let clear = SceneVerdict::Clear;
        let with_moment = |mut g: RankedGrasp, m: f32| {
            g.moment = m;
            g
        };
        let seen = |mut g: RankedGrasp| {
            g.observed_gap = 0.004;
            g
        };
        let pool = vec![
            // The best score, but 0.9 N m about its closing line: after the clear grasps within
            // the limit.
            with_moment(candidate(0, 1.0, 0.01, 0.02, clear), 0.9),
            with_moment(candidate(1, 0.5, 0.10, 0.02, clear), 0.2),
            // Unknown moment: not in the first tier, where it was among the rest.
            candidate(2, 0.4, 0.10, 0.02, clear),
            // Seen, but beyond the limit: after the clear grasps within it, first of the rest.
            seen(with_moment(candidate(3, 0.9, 0.01, 0.02, clear), 0.6)),
            // Within the limit but too close to the reconstruction: where it was, after every
            // clear grasp (an open finger that grazes the reconstruction starts in the object
            // as often as not).
            with_moment(candidate(4, 1.0, 0.00, 0.001, clear), 0.01),
            // Through the table: last, whatever its moment.
            with_moment(candidate(5, 1.0, 0.00, 0.05, SceneVerdict::BelowTable(0.01)), 0.0),
        ];
        let order = |max_moment: f32| {
            let mut g = pool.clone();
            rank(&mut g, &cfg, &Selection { max_moment, ..Selection::default() });
            g.iter().map(|g| g.source_index).collect::<Vec<_>>()
        };
        assert_eq!(order(MAX_MOMENT_NM), [1, 3, 0, 2, 4, 5]);
        // Without the limit: the observed class, then the robust order.
        assert_eq!(order(f32::INFINITY), [3, 0, 1, 2, 4, 5]);
    }

    #[test]
    fn the_lever_is_the_centre_of_mass_distance_from_the_closing_line() {
        // Contacts at x = -+0.04 on the line y = 0.03, z = 0: the centre of mass at the origin
        // lies 0.03 m off it.
        let mut g = candidate(0, 1.0, 0.0, 0.02, SceneVerdict::Clear);
        g.object.p1 = Vec3::new(-0.04, 0.03, 0.0);
        g.object.p2 = Vec3::new(0.04, 0.03, 0.0);
        let solid = SolidEstimate { centre: Vec3::zeros(), volume_m3: 1e-4 };
        let mut grasps = vec![g];
        set_levers(&mut grasps, Some(&solid), ASSUMED_DENSITY_KG_M3);
        assert!((grasps[0].lever - 0.03).abs() < 1e-6, "{}", grasps[0].lever);
        // 0.24 kg of ceramic, 2.35 N, 3 cm off the line.
        let expected = ASSUMED_DENSITY_KG_M3 * 1e-4 * 9.81 * 0.03;
        assert!((grasps[0].moment - expected).abs() < 1e-5, "{}", grasps[0].moment);
        set_levers(&mut grasps, None, ASSUMED_DENSITY_KG_M3);
        assert!(grasps[0].lever.is_nan() && grasps[0].moment.is_nan());
    }

    #[test]
    fn grasps_on_the_observed_surface_rank_first_in_their_own_order() {
        let cfg = RefineConfig::default();
        let clear = SceneVerdict::Clear;
        let seen = |mut g: RankedGrasp| {
            g.observed_gap = 0.004;
            g
        };
        let pool = vec![
            candidate(0, 0.5, 0.01, 0.02, clear),
            seen(candidate(1, 0.2, 0.30, 0.02, clear)),
            // Seen, but too close to the reconstruction: after the seen clear one.
            seen(candidate(2, 1.0, 0.00, 0.001, clear)),
            candidate(3, 1.0, 0.10, 0.02, clear),
            // Seen but through the table: never ahead of a scene-clear grasp.
            seen(candidate(4, 1.0, 0.00, 0.05, SceneVerdict::BelowTable(0.01))),
        ];
        let mut g = pool.clone();
        rank(&mut g, &cfg, &Selection::default());
        assert_eq!(g.iter().map(|g| g.source_index).collect::<Vec<_>>(), [1, 2, 3, 0, 4]);
        // Without the observed class: the robust order.
        let mut g = pool;
        rank(&mut g, &cfg, &Selection { max_observed_gap: -1.0, ..Selection::default() });
        assert_eq!(g.iter().map(|g| g.source_index).collect::<Vec<_>>(), [3, 0, 1, 2, 4]);
    }

    #[test]
    fn labels_are_looked_up_in_the_grippers_own_folder_first() {
        let dir =
            std::env::temp_dir().join(format!("transgrasp-labels-dir-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("jaco2-2f")).unwrap();
        std::fs::write(dir.join("jaco2-2f/mug.json"), "{}").unwrap();
        let own = labels_dir_for(&dir, "jaco2-2f", Category::Mug);
        // No bottle file of its own: the shared folder.
        let bottle = labels_dir_for(&dir, "jaco2-2f", Category::Bottle);
        let franka = labels_dir_for(&dir, "franka", Category::Mug);
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(own, dir.join("jaco2-2f"));
        assert_eq!(bottle, dir);
        assert_eq!(franka, dir);
    }
}
