//! Datasets of generated shapes: the plan (which base shape, which augmentation, which split),
//! the OBJ files and the manifest.
//!
//! Shape i of a dataset with seed S is base shape b under augmentation variant v; base shape b
//! draws its parameters with the seed `base_seed(S, b)`, so [`super::generate`] with that seed
//! rebuilds it. The variants of a base shape are consecutive (identity, four heights, and for
//! mugs and bowls four mouths, as in REFERENCE) and never straddle the split: the test shapes
//! start at a fresh base shape. The same seed and counts give the same bytes.

use std::io::Write;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::{Augmentation, Category, GeneratedShape, ShapeError, ShapeParams};
use crate::mesh::TriMesh;

/// The manifest's format tag.
pub const MANIFEST_FORMAT: &str = "transgrasp-shapes/1";
/// The manifest's file name in the output folder.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Lowest automatic resolution (cells along the longest side).
pub const AUTO_RESOLUTION_FLOOR: usize = 96;

/// REFERENCE's train / test counts after augmentation.
pub fn reference_split(category: Category) -> (usize, usize) {
    match category {
        Category::Mug => (765, 135),
        Category::Bottle => (940, 150),
        Category::Bowl => (801, 162),
    }
}

/// The seed of base shape `base` of a dataset seeded with `seed` (SplitMix64 of both, so
/// neighbouring seeds and bases give unrelated streams).
pub fn base_seed(seed: u64, base: usize) -> u64 {
    splitmix64(seed ^ splitmix64(base as u64 ^ 0x5348_4150_4553_0001))
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Which split a shape belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training set.
    Train,
    /// Test set (unseen instances).
    Test,
}

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DatasetSpec {
    /// The category.
    pub category: Category,
    /// Total number of shapes (after augmentation).
    pub count: usize,
    /// How many of them are test shapes.
    pub test: usize,
    /// The dataset seed.
    pub seed: u64,
    /// Cells along the longest side; `None` picks per shape the resolution that resolves its
    /// thinnest wall ([`GeneratedShape::recommended_resolution`], at least 96).
    pub resolution: Option<usize>,
    /// Apply the paper's augmentation variants; without it every shape is a fresh base shape.
    pub augment: bool,
}

impl DatasetSpec {
    /// REFERENCE's counts for `category` with augmentation.
    pub fn reference(category: Category, seed: u64) -> Self {
        let (train, test) = reference_split(category);
        Self { category, count: train + test, test, seed, resolution: None, augment: true }
    }
}

/// One planned shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedShape {
    /// Index in the dataset.
    pub index: usize,
    /// Base shape index.
    pub base: usize,
    /// Seed of the base shape's parameters.
    pub base_seed: u64,
    /// Augmentation variant.
    pub augmentation: Augmentation,
    /// Split.
    pub split: Split,
}

/// The augmentation variants of `spec`'s shapes: the paper's, or the identity alone.
fn variants_of(spec: &DatasetSpec) -> Vec<Augmentation> {
    if spec.augment { Augmentation::variants(spec.category) } else { vec![Augmentation::IDENTITY] }
}

/// The plan of a dataset: base shape, augmentation and split of every shape.
pub fn plan(spec: &DatasetSpec) -> Vec<PlannedShape> {
    let variants = variants_of(spec);
    let v = variants.len();
    let train = spec.count.saturating_sub(spec.test);
    let train_bases = train.div_ceil(v);
    (0..spec.count)
        .map(|index| {
            let (split, local, first_base) = if index < train {
                (Split::Train, index, 0)
            } else {
                (Split::Test, index - train, train_bases)
            };
            let base = first_base + local / v;
            PlannedShape {
                index,
                base,
                base_seed: base_seed(spec.seed, base),
                augmentation: variants[local % v],
                split,
            }
        })
        .collect()
}

/// The first `n` held-out test objects of `spec`'s category, seed and training-set size
/// (`spec.count - spec.test`; `spec.test` itself does not matter): one per held-out base shape,
/// so every object is another instance, with the augmentation variants taken in turn (object
/// `k` is base `train_bases + k` in variant `k mod variants`; object 0 is unaugmented). The test
/// split of [`plan`] lists each base's variants together, so its first ten shapes were the nine
/// variants of one base and the identity of the next: two instances, not ten. Every measure
/// on held-out shapes (`transgrasp eval`'s tables, `train --eval`) takes its objects from here.
pub fn test_objects(spec: &DatasetSpec, n: usize) -> Vec<PlannedShape> {
    let v = variants_of(spec).len().max(1);
    let train = spec.count.saturating_sub(spec.test);
    let full = DatasetSpec { count: train + n * v, test: n * v, ..*spec };
    let test: Vec<PlannedShape> =
        plan(&full).into_iter().filter(|p| p.split == Split::Test).collect();
    (0..n).filter_map(|k| test.get(k * v + k % v).copied()).collect()
}

/// One shape of the manifest.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShapeEntry {
    /// Index in the dataset.
    pub index: usize,
    /// Mesh file, relative to the manifest.
    pub file: String,
    /// Split.
    pub split: Split,
    /// Base shape index.
    pub base: usize,
    /// Seed of the base shape's parameters (`shapes::generate(category, base_seed)`).
    pub base_seed: u64,
    /// Augmentation applied.
    pub augmentation: Augmentation,
    /// Generator parameters.
    pub params: ShapeParams,
    /// Bounding-box diagonal (metres).
    pub size: f32,
    /// Bounding box minimum (object frame, metres).
    pub bounds_min: [f32; 3],
    /// Bounding box maximum.
    pub bounds_max: [f32; 3],
    /// Mesh resolution (cells along the longest side).
    pub resolution: usize,
    /// Mesh vertex count.
    pub vertices: usize,
    /// Mesh triangle count.
    pub triangles: usize,
}

/// The manifest of a generated dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: String,
    /// The category.
    pub category: Category,
    /// The dataset seed.
    pub seed: u64,
    /// Number of training shapes.
    pub train: usize,
    /// Number of test shapes.
    pub test: usize,
    /// Whether the augmentation variants were applied.
    pub augment: bool,
    /// The requested resolution (`None`: automatic per shape).
    pub resolution: Option<usize>,
    /// Every shape, in index order.
    pub shapes: Vec<ShapeEntry>,
}

/// Why a dataset could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// A shape could not be built or meshed.
    #[error("shape {index}: {source}")]
    Shape {
        /// Index of the shape.
        index: usize,
        /// The cause.
        source: ShapeError,
    },
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// Builds planned shape `p` of `category`.
pub fn build(category: Category, p: &PlannedShape) -> Result<GeneratedShape, ShapeError> {
    let base = GeneratedShape::sample(category, p.base_seed)?;
    GeneratedShape::new(base.params().clone(), p.augmentation)
}

/// Writes `mesh` as a Wavefront OBJ (vertices with 6 decimals, i.e. micrometres, and 1-based
/// faces): the same mesh gives the same bytes.
pub fn write_obj<W: Write>(mut w: W, mesh: &TriMesh, comment: &str) -> std::io::Result<()> {
    let mut buf = String::with_capacity(mesh.vertices.len() * 36 + mesh.triangles.len() * 24);
    use std::fmt::Write as _;
    for line in comment.lines() {
        let _ = writeln!(buf, "# {line}");
    }
    for v in &mesh.vertices {
        let _ = writeln!(buf, "v {:.6} {:.6} {:.6}", v[0], v[1], v[2]);
    }
    for t in &mesh.triangles {
        let _ = writeln!(buf, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    w.write_all(buf.as_bytes())
}

/// Generates the dataset of `spec` into `out` (created if missing): one OBJ per shape and
/// [`MANIFEST_FILE`]. `progress` is called once per finished shape (from worker threads).
pub fn generate_dataset(
    spec: &DatasetSpec,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<Manifest, DatasetError> {
    std::fs::create_dir_all(out)
        .map_err(|source| DatasetError::Write { path: out.to_path_buf(), source })?;
    let planned = plan(spec);
    let width = spec.count.saturating_sub(1).to_string().len().max(4);
    let shapes: Result<Vec<ShapeEntry>, DatasetError> = planned
        .par_iter()
        .map(|p| {
            let shape_err = |source| DatasetError::Shape { index: p.index, source };
            let shape = build(spec.category, p).map_err(shape_err)?;
            let resolution = spec
                .resolution
                .unwrap_or_else(|| shape.recommended_resolution(AUTO_RESOLUTION_FLOOR));
            let mesh = shape.mesh(resolution).map_err(shape_err)?;
            let file = format!("{}_{:0width$}.obj", spec.category, p.index);
            let path = out.join(&file);
            let comment = format!(
                "transgrasp generated {} {} (seed {}, base {}, height x{}, mouth x{})\nobject frame: metres, z up",
                spec.category,
                p.index,
                spec.seed,
                p.base,
                p.augmentation.height,
                p.augmentation.mouth
            );
            let f = std::fs::File::create(&path)
                .map_err(|source| DatasetError::Write { path: path.clone(), source })?;
            write_obj(std::io::BufWriter::new(f), &mesh, &comment)
                .map_err(|source| DatasetError::Write { path: path.clone(), source })?;
            progress();
            let (lo, hi) = shape.bounds();
            Ok(ShapeEntry {
                index: p.index,
                file,
                split: p.split,
                base: p.base,
                base_seed: p.base_seed,
                augmentation: p.augmentation,
                params: shape.params().clone(),
                size: shape.size(),
                bounds_min: lo,
                bounds_max: hi,
                resolution,
                vertices: mesh.vertices.len(),
                triangles: mesh.triangles.len(),
            })
        })
        .collect();
    let shapes = shapes?;
    let train = shapes.iter().filter(|s| s.split == Split::Train).count();
    let manifest = Manifest {
        format: MANIFEST_FORMAT.to_string(),
        category: spec.category,
        seed: spec.seed,
        train,
        test: shapes.len() - train,
        augment: spec.augment,
        resolution: spec.resolution,
        shapes,
    };
    let path = out.join(MANIFEST_FILE);
    let json = serde_json::to_string_pretty(&manifest).map_err(|e| DatasetError::Write {
        path: path.clone(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&path, json + "\n").map_err(|source| DatasetError::Write { path, source })?;
    Ok(manifest)
}
