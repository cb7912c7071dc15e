//! Training and test data of a category from the shape generators: the dataset plan of
//! [`crate::shapes::dataset`] (base shapes, the paper's augmentation variants, a test split of
//! fresh base shapes), each shape meshed and sampled by [`crate::samples::sample_shape`] in shape
//! space.

use rayon::prelude::*;

use super::{NnError, Result};
use crate::samples::{SampleCounts, ShapeSamples, sample_shape};
use crate::shapes::dataset::{DatasetSpec, PlannedShape, Split, build, plan};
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

/// Generates, meshes and samples the shapes of `split` (in parallel; `progress` is called once
/// per finished shape, from worker threads).
pub fn sample_split(
    spec: &DatasetSpec,
    split: Split,
    counts: &SampleCounts,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SampledShape>> {
    let planned: Vec<PlannedShape> = plan(spec).into_iter().filter(|p| p.split == split).collect();
    planned
        .par_iter()
        .map(|p| {
            let shape = build(spec.category, p)
                .map_err(|e| NnError::Data(format!("shape {}: {e}", p.index)))?;
            let res = shape.recommended_resolution(SAMPLING_RESOLUTION_FLOOR);
            let mesh =
                shape.mesh(res).map_err(|e| NnError::Data(format!("shape {}: {e}", p.index)))?;
            let samples =
                sample_shape(&mesh, &shape, shape.size(), counts, p.base_seed ^ p.index as u64)
                    .map_err(|e| NnError::Data(format!("shape {}: {e}", p.index)))?;
            progress();
            Ok(SampledShape { planned: *p, shape, samples })
        })
        .collect()
}
