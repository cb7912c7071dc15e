//! Training and test data of a category from the shape generators: the dataset plan of
//! [`crate::shapes::dataset`] (base shapes, the paper's augmentation variants, a test split of
//! fresh base shapes), each shape meshed and sampled by [`crate::samples::sample_shape`] in shape
//! space, plus partial views rendered by [`crate::render`] with the paper's camera (192 x 192
//! pixels, 20 degrees, distance 0.6-1.1 m, elevation 5-55 degrees, any azimuth), noise-free,
//! mapped back to shape space.

use rayon::prelude::*;

use super::encoder::subsample;
use super::{NnError, Result};
use crate::render::{Intrinsics, RenderOptions, Renderer};
use crate::samples::{SampleCounts, ShapeSamples, sample_shape};
use crate::shapes::dataset::{DatasetSpec, PlannedShape, Split, build, plan, test_objects};
use crate::shapes::{Category, GeneratedShape};

/// One shape of a category dataset with its samples.
#[derive(Debug, Clone)]
pub struct SampledShape {
    /// Where it sits in the dataset plan.
    pub planned: PlannedShape,
    /// The generated shape (object frame, metres).
    pub shape: GeneratedShape,
    /// Its samples in shape space.
    pub samples: ShapeSamples,
    /// Rendered partial views in shape space (at most [`VIEW_POINTS`] points each).
    pub views: Vec<Vec<[f32; 3]>>,
}

/// Points kept per rendered view.
pub const VIEW_POINTS: usize = 1024;

/// `n` rendered partial views of the object-frame `mesh` of bounding-box diagonal `size`
/// (metres), in shape space, seeded.
pub fn render_views(
    mesh: &crate::mesh::TriMesh,
    size: f32,
    n: usize,
    seed: u64,
) -> Result<Vec<Vec<[f32; 3]>>> {
    if n == 0 {
        return Ok(Vec::new());
    }
    let options = RenderOptions {
        intrinsics: Intrinsics::paper(),
        camera_name: "paper".into(),
        ..RenderOptions::default()
    };
    let renderer =
        Renderer::new(mesh, size, options).map_err(|e| NnError::Data(format!("rendering: {e}")))?;
    Ok((0..n)
        .map(|i| {
            let v = renderer.render_view(i, seed);
            let pose = v.meta.object_to_camera;
            let t = pose.translation;
            let pts: Vec<[f32; 3]> = v
                .cloud
                .points
                .iter()
                .map(|p| {
                    pose.direction_to_object([p[0] - t[0], p[1] - t[1], p[2] - t[2]])
                        .map(|c| c / size)
                })
                .collect();
            subsample(&pts, VIEW_POINTS.min(pts.len()), seed ^ i as u64)
        })
        .filter(|v| !v.is_empty())
        .collect())
}

/// Cells along the longest side when meshing a generated shape for sampling: enough for the
/// thinnest walls of the generators (they ask for 2/3 of a wall per cell, at least 96).
pub const SAMPLING_RESOLUTION_FLOOR: usize = 96;

/// The dataset spec of `n_train` training and `n_test` test shapes of `category` (augmented as in
/// the paper) with `seed`.
pub fn spec(category: Category, n_train: usize, n_test: usize, seed: u64) -> DatasetSpec {
    DatasetSpec {
        category,
        count: n_train + n_test,
        test: n_test,
        seed,
        resolution: None,
        augment: true,
    }
}

/// The training-set size whose plan's test split to measure a model trained on `own` shapes
/// on: `requested` (another model's count, to put both on the same objects) or its own. Refused
/// when `requested` is smaller than `own`: that plan's test shapes are among the model's
/// training shapes. The error says so and names the fix.
pub fn test_plan_shapes(
    category: Category,
    own: usize,
    requested: Option<usize>,
) -> std::result::Result<usize, String> {
    match requested {
        Some(n) if n < own => Err(format!(
            "--plan-shapes {n}: the {category} model was trained on {own} shapes, so the test \
             shapes of a smaller plan are among its training shapes; give at least {own}"
        )),
        Some(n) => Ok(n),
        None => Ok(own),
    }
}

/// Generates, meshes, samples and renders (`n_views` views) the shapes of `split`, in parallel;
/// `progress` is called once per finished shape, from worker threads.
pub fn sample_split(
    spec: &DatasetSpec,
    split: Split,
    counts: &SampleCounts,
    n_views: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SampledShape>> {
    let planned: Vec<PlannedShape> = plan(spec).into_iter().filter(|p| p.split == split).collect();
    sample_planned(spec.category, &planned, counts, n_views, progress)
}

/// The first `n` held-out test objects ([`test_objects`]: each another base shape), sampled as
/// [`sample_split`] does.
pub fn sample_test_objects(
    spec: &DatasetSpec,
    n: usize,
    counts: &SampleCounts,
    n_views: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SampledShape>> {
    sample_planned(spec.category, &test_objects(spec, n), counts, n_views, progress)
}

/// Generates, meshes, samples and renders (`n_views` views) the `planned` shapes of `category`,
/// in parallel; `progress` is called once per finished shape, from worker threads.
pub fn sample_planned(
    category: Category,
    planned: &[PlannedShape],
    counts: &SampleCounts,
    n_views: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SampledShape>> {
    planned
        .par_iter()
        .map(|p| {
            let what = format!("shape {}", p.index);
            let shape = build(category, p).map_err(|e| NnError::Data(format!("{what}: {e}")))?;
            let (mesh, samples) =
                mesh_and_sample(&shape, counts, p.base_seed ^ p.index as u64, &what)?;
            let views = render_views(
                &mesh,
                shape.size(),
                n_views,
                p.base_seed ^ p.index as u64 ^ 0x7669_6577,
            )?;
            progress();
            Ok(SampledShape { planned: *p, shape, samples, views })
        })
        .collect()
}

/// `shape` meshed at its recommended resolution and sampled in shape space with `seed`
/// (errors name it as `what`).
pub fn mesh_and_sample(
    shape: &GeneratedShape,
    counts: &SampleCounts,
    seed: u64,
    what: &str,
) -> Result<(crate::mesh::TriMesh, ShapeSamples)> {
    let res = shape.recommended_resolution(SAMPLING_RESOLUTION_FLOOR);
    let mesh = shape.mesh(res).map_err(|e| NnError::Data(format!("{what}: {e}")))?;
    let samples = sample_shape(&mesh, shape, shape.size(), counts, seed)
        .map_err(|e| NnError::Data(format!("{what}: {e}")))?;
    Ok((mesh, samples))
}

/// A mesh that is not one of the generators' shapes (a scan), sampled for the reconstruction
/// measurements: no part labels, so no correspondence figures.
#[derive(Debug, Clone)]
pub struct MeshShape {
    /// File stem.
    pub name: String,
    /// Samples in shape space (ground truth from the mesh's signed distance).
    pub samples: ShapeSamples,
    /// Rendered partial views in shape space.
    pub views: Vec<Vec<[f32; 3]>>,
}

/// Moves an imported mesh (object frame) into the frame it is measured in, e.g. its category's
/// canonical frame ([`crate::pose::canonical_mesh`]).
pub type MeshPlacement<'a> =
    &'a dyn Fn(&crate::mesh::TriMesh) -> std::result::Result<crate::mesh::TriMesh, String>;

/// Imports every mesh under `dir` (OBJ / STL / PLY, z up: welded, cleaned, moved into the object
/// frame centred on its bounding box, then by `place` if given), samples it and renders
/// `n_views` views, seeded.
pub fn sample_mesh_folder(
    dir: &std::path::Path,
    counts: &SampleCounts,
    n_views: usize,
    seed: u64,
    place: Option<MeshPlacement<'_>>,
) -> Result<Vec<MeshShape>> {
    let files = crate::cli::import::collect_mesh_files(&[dir.to_path_buf()])
        .map_err(|e| NnError::Data(format!("{}: {e:#}", dir.display())))?;
    if files.is_empty() {
        return Err(NnError::Data(format!("{} holds no .obj, .stl or .ply mesh", dir.display())));
    }
    files
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let (object, frame, _, _) =
                crate::cli::import::import_one(f, crate::mesh::UpAxis::Z)
                    .map_err(|e| NnError::Data(format!("{}: {e:#}", f.display())))?;
            let (object, size) = match place {
                Some(place) => {
                    let placed = place(&object)
                        .map_err(|e| NnError::Data(format!("{}: {e}", f.display())))?;
                    let size = placed.diagonal();
                    (placed, size)
                }
                None => (object, frame.size),
            };
            let sdf = crate::mesh::MeshSdf::new(&object)
                .map_err(|e| NnError::Data(format!("{}: {e}", f.display())))?;
            let s = seed ^ (k as u64).wrapping_mul(0x9e37_79b9);
            let samples = sample_shape(&object, &sdf, size, counts, s)
                .map_err(|e| NnError::Data(format!("{}: {e}", f.display())))?;
            let views = render_views(&object, size, n_views, s ^ 0x7669_6577)?;
            let name = f.file_stem().unwrap_or_default().to_string_lossy().into_owned();
            Ok(MeshShape { name, samples, views })
        })
        .collect()
}
