//! Category shape generators: mugs, bottles and bowls with exact signed distance fields,
//! watertight meshes and ground-truth part semantics.
//!
//! Every shape lives in the object frame of ARCHITECTURE.md: metres, z up, origin at the centre
//! of the bounding box (for mugs the body's centre, the handle excluded, which sits along +x in
//! the plane y = 0); its size is the bounding-box diagonal (handle included).
//!
//! # How shapes are built
//! A shape is a union of components ([`field`]): profiles in (r, z) swept around the z axis or
//! around a convex core ([`profile`]: exact distance to a revolved 2D polygon) and, for mugs, a
//! handle tube ([`tube`]: exact distance to a planar curve swept with a stadium cross-section).
//! The field is exact outside and near the surface; where it is only a bound (deep inside, near
//! junctions of components and in the column over a non-round core) is stated in [`field`] and
//! [`profile::Revolved`].
//!
//! # Parameter distributions
//! Each parameter is drawn uniformly from its range (metres unless stated); derived quantities
//! are clamped so that every draw is a valid solid (a finger hole in each handle, a neck that
//! fits the body). Ranges cover REFERENCE's sizes (mug diagonal ~0.195 m, bowl 0.185-0.238 m,
//! bottle 0.176-0.202 m) and the real scans in `shared/meshes/real` (mugs 0.20-0.23 m,
//! bowls 0.22-0.30 m; the two pill bottles, 0.12 m, are smaller than any REFERENCE bottle and
//! are covered in proportion, not in size: networks see shape space).
//!
//! | category | parameter | range |
//! | --- | --- | --- |
//! | mug | height | 0.080 - 0.115 |
//! | mug | outer radius at the rim | 0.038 - 0.062 |
//! | mug | taper (bottom radius / rim radius) | 0.80 - 1.05 |
//! | mug | wall thickness | 0.0035 - 0.006 |
//! | mug | bottom thickness | 0.005 - 0.010 |
//! | mug | outer bottom fillet / inner floor fillet | 0.002 - 0.008 / 0.003 - 0.010 |
//! | mug | handle upper / lower attachment (fraction of height) | 0.68 - 0.86 / 0.14 - 0.40 |
//! | mug | handle reach beyond the wall | 0.022 - 0.048 (at least 2 radius + 0.012) |
//! | mug | handle tube radius / flat half-width | 0.004 - 0.0075 / 0 - 0.006 |
//! | mug | handle squareness (0 slanted D, 1 square C) | 0 - 1 |
//! | bottle | height | 0.130 - 0.190 |
//! | bottle | body radius (half-width along x) | 0.025 - 0.040 |
//! | bottle | cross-section | round 60%, elliptic 20%, rounded square 20% |
//! | bottle | elliptic aspect (y / x) / corner (share of y) | 0.45 - 0.80 / 0.35 - 0.75 |
//! | bottle | rounded-square corner (share of radius) | 0.15 - 0.50 |
//! | bottle | body height / shoulder height (fractions of height) | 0.45 - 0.72 / 0.06 - 0.22 |
//! | bottle | neck radius (share of the smaller half-width) | 0.28 - 0.85 |
//! | bottle | lip height / lip thickness | 0.006 - 0.016 / 0.0012 - 0.004 |
//! | bottle | bottom fillet / shoulder fillet | 0.002 - 0.008 / 0.004 - 0.030 |
//! | bowl | rim outer radius | 0.062 - 0.105 |
//! | bowl | height (foot included) | 0.045 - 0.085 |
//! | bowl | base radius (share of the rim radius) | 0.35 - 0.60 |
//! | bowl | wall thickness | 0.003 - 0.006 |
//! | bowl | bend height (share of the wall height) / bend radius (share from base to rim) | 0.30 - 0.50 / bend + 0.15 - 0.95 |
//! | bowl | base fillet / bend fillet | 0.010 - 0.030 / 0.020 - 0.060 |
//! | bowl | foot ring | present 60%: height 0.003 - 0.008, radius 0.60 - 0.95 of the flat base, width 0.003 - 0.006 |
//!
//! The augmentation ([`augment`]) follows the paper: height x0.7/0.8/1.2/1.4, and for mugs and
//! bowls the mouth x0.7/0.8/1.2/1.4. Augmented shapes keep metres (their size changes with the
//! factor); shape space divides by the size.
//!
//! # Semantics
//! [`GeneratedShape::semantics`] labels a surface point with the part it lies on ([`Part`]) and
//! canonical coordinates ([`CanonicalCoords`]): the height fraction in the bounding box and the
//! angle around the z axis (0 towards +x, where the mug handle is).

pub mod augment;
pub mod bottle;
pub mod bowl;
pub mod check;
pub mod dataset;
pub mod field;
pub mod mug;
pub mod profile;
pub mod tube;

use std::fmt;
use std::str::FromStr;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transgrasp_onboard::{Sdf, Vec3};

pub use augment::Augmentation;
pub use bottle::{BottleParams, CrossSection};
pub use bowl::{BowlParams, FootParams};
pub use field::{Component, ShapeField};
pub use mug::{HandleParams, MugParams};

use crate::mesh::TriMesh;
use crate::mesh::marching::{self, Grid, MarchError};

/// An object category.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Category {
    /// Mugs: a revolved shell with a handle.
    Mug,
    /// Bottles: a closed revolved (or non-round) body with shoulder, neck and lip.
    Bottle,
    /// Bowls: a revolved shell, optionally on a foot ring.
    Bowl,
}

impl Category {
    /// Every category.
    pub const ALL: [Category; 3] = [Category::Mug, Category::Bottle, Category::Bowl];

    /// The lowercase name (`mug`, `bottle`, `bowl`).
    pub fn name(&self) -> &'static str {
        match self {
            Category::Mug => "mug",
            Category::Bottle => "bottle",
            Category::Bowl => "bowl",
        }
    }

    /// The part labels shapes of this category use.
    pub fn parts(&self) -> &'static [Part] {
        match self {
            Category::Mug => {
                &[Part::OuterWall, Part::InnerWall, Part::Bottom, Part::Rim, Part::Handle]
            }
            Category::Bottle => &[Part::Body, Part::Shoulder, Part::Neck, Part::Lip],
            Category::Bowl => &[Part::OuterWall, Part::InnerWall, Part::Rim, Part::Foot],
        }
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A category name that is not one of `mug`, `bottle`, `bowl`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown category '{0}': expected one of mug, bottle, bowl")]
pub struct UnknownCategory(pub String);

impl FromStr for Category {
    type Err = UnknownCategory;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "mug" | "mugs" => Ok(Category::Mug),
            "bottle" | "bottles" => Ok(Category::Bottle),
            "bowl" | "bowls" => Ok(Category::Bowl),
            _ => Err(UnknownCategory(s.to_string())),
        }
    }
}

/// The part of a shape a surface point lies on.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Part {
    /// Mug and bowl: the outside of the wall (for bowls also the underside without a foot ring).
    OuterWall,
    /// Mug and bowl: the inside of the cavity, its floor included.
    InnerWall,
    /// Mug: the underside and its fillet.
    Bottom,
    /// Mug and bowl: the rounded top edge of the wall.
    Rim,
    /// Mug: the handle.
    Handle,
    /// Bottle: the body (side wall and underside).
    Body,
    /// Bottle: the shoulder between body and neck.
    Shoulder,
    /// Bottle: the neck.
    Neck,
    /// Bottle: the lip bead and the closed top (cap).
    Lip,
    /// Bowl: the foot ring.
    Foot,
}

impl Part {
    /// The snake_case name.
    pub fn name(&self) -> &'static str {
        match self {
            Part::OuterWall => "outer_wall",
            Part::InnerWall => "inner_wall",
            Part::Bottom => "bottom",
            Part::Rim => "rim",
            Part::Handle => "handle",
            Part::Body => "body",
            Part::Shoulder => "shoulder",
            Part::Neck => "neck",
            Part::Lip => "lip",
            Part::Foot => "foot",
        }
    }
}

impl fmt::Display for Part {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Canonical coordinates of a point on a shape, comparable across instances of a category.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CanonicalCoords {
    /// Height fraction in the bounding box: 0 at the bottom, 1 at the top.
    pub height: f32,
    /// Angle around the z axis in radians, in (-pi, pi]: 0 towards +x (the mug handle's side),
    /// pi/2 towards +y.
    pub angle: f32,
    /// For handle points: the position along the handle's centreline, 0 at the upper
    /// attachment, 1 at the lower; `None` elsewhere.
    pub along_handle: Option<f32>,
}

/// The generator parameters of one shape.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "category", rename_all = "lowercase")]
pub enum ShapeParams {
    /// A mug.
    Mug(MugParams),
    /// A bottle.
    Bottle(BottleParams),
    /// A bowl.
    Bowl(BowlParams),
}

impl ShapeParams {
    /// The category of these parameters.
    pub fn category(&self) -> Category {
        match self {
            ShapeParams::Mug(_) => Category::Mug,
            ShapeParams::Bottle(_) => Category::Bottle,
            ShapeParams::Bowl(_) => Category::Bowl,
        }
    }

    /// The category's typical instance: every generator parameter mid-range (the shipped
    /// labels' source shape).
    pub fn typical(category: Category) -> Self {
        match category {
            Category::Mug => ShapeParams::Mug(MugParams::typical()),
            Category::Bottle => ShapeParams::Bottle(BottleParams::typical()),
            Category::Bowl => ShapeParams::Bowl(BowlParams::typical()),
        }
    }

    /// Parameters drawn from the category's distribution with `rng`.
    pub fn sample(category: Category, rng: &mut ChaCha8Rng) -> Self {
        match category {
            Category::Mug => ShapeParams::Mug(MugParams::sample(rng)),
            Category::Bottle => ShapeParams::Bottle(BottleParams::sample(rng)),
            Category::Bowl => ShapeParams::Bowl(BowlParams::sample(rng)),
        }
    }
}

/// Why a shape could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ShapeError {
    /// A parameter is outside what makes a valid solid.
    #[error("parameter {name} = {value} is invalid: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f32,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The augmentation factors are not positive and finite, or not allowed for the category.
    #[error("augmentation (height {height}, mouth {mouth}) is invalid for a {category}: {reason}")]
    InvalidAugmentation {
        /// The category.
        category: Category,
        /// Height factor.
        height: f32,
        /// Mouth factor.
        mouth: f32,
        /// What is wrong.
        reason: &'static str,
    },
    /// The profile outline degenerated (an internal error: the parameters passed validation).
    #[error("the {0} profile degenerated; this is a bug in the generator")]
    Degenerate(&'static str),
    /// Meshing failed.
    #[error(transparent)]
    Mesh(#[from] MarchError),
}

/// A uniform parameter range `[min, max]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamRange {
    /// Smallest value.
    pub min: f32,
    /// Largest value.
    pub max: f32,
}

impl ParamRange {
    /// The range `[min, max]`.
    pub const fn new(min: f32, max: f32) -> Self {
        Self { min, max }
    }

    /// A uniform draw.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> f32 {
        let u: f32 = rng.random_range(0.0..1.0);
        self.min + (self.max - self.min) * u
    }

    /// Checks `value` lies in the range.
    pub fn check(&self, name: &'static str, value: f32) -> Result<f32, ShapeError> {
        if value.is_finite() && value >= self.min && value <= self.max {
            Ok(value)
        } else {
            Err(ShapeError::InvalidParameter {
                name,
                value,
                reason: "outside its documented range",
            })
        }
    }
}

/// The geometry a category builder returns, in the final object frame.
#[derive(Debug, Clone)]
pub(crate) struct Built {
    pub components: Vec<Component>,
}

/// A generated category instance: parameters, augmentation and its exact field.
#[derive(Debug, Clone)]
pub struct GeneratedShape {
    params: ShapeParams,
    augmentation: Augmentation,
    field: ShapeField,
}

/// Margin of the meshing grid around the bounding box, in cells.
const MESH_MARGIN_CELLS: f32 = 2.0;

impl GeneratedShape {
    /// Builds the shape of `params` under `augmentation`.
    pub fn new(params: ShapeParams, augmentation: Augmentation) -> Result<Self, ShapeError> {
        let category = params.category();
        let (h, m) = (augmentation.height, augmentation.mouth);
        let bad =
            |reason| ShapeError::InvalidAugmentation { category, height: h, mouth: m, reason };
        if !(h.is_finite() && m.is_finite() && h > 0.0 && m > 0.0) {
            return Err(bad("factors must be positive and finite"));
        }
        if !(0.5..=2.0).contains(&h) || !(0.5..=2.0).contains(&m) {
            return Err(bad("factors must lie in [0.5, 2]"));
        }
        if category == Category::Bottle && m != 1.0 {
            return Err(bad("bottles take no mouth scaling (the paper scales mugs' and bowls')"));
        }
        let built = match &params {
            ShapeParams::Mug(p) => p.build(&augmentation)?,
            ShapeParams::Bottle(p) => p.build(&augmentation)?,
            ShapeParams::Bowl(p) => p.build(&augmentation)?,
        };
        Ok(Self { params, augmentation, field: ShapeField::new(built.components) })
    }

    /// A shape of `category` drawn from its distribution with `seed` (no augmentation).
    pub fn sample(category: Category, seed: u64) -> Result<Self, ShapeError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Self::new(ShapeParams::sample(category, &mut rng), Augmentation::IDENTITY)
    }

    /// The category.
    pub fn category(&self) -> Category {
        self.params.category()
    }

    /// The generator parameters.
    pub fn params(&self) -> &ShapeParams {
        &self.params
    }

    /// The augmentation applied.
    pub fn augmentation(&self) -> Augmentation {
        self.augmentation
    }

    /// The exact signed distance field (object frame, metres).
    pub fn sdf(&self) -> &ShapeField {
        &self.field
    }

    /// Bounding box `(min, max)` in the object frame.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        self.field.bounds()
    }

    /// The size: the bounding-box diagonal (metres).
    pub fn size(&self) -> f32 {
        let (lo, hi) = self.bounds();
        ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt()
    }

    /// The grid `mesh(resolution)` samples: `resolution` cells along the longest side of the
    /// bounding box, plus a margin of two cells on every side.
    pub fn mesh_grid(&self, resolution: usize) -> Result<Grid, MarchError> {
        let (lo, hi) = self.bounds();
        let longest = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max);
        let cell = longest / resolution.max(1) as f32;
        let pad = MESH_MARGIN_CELLS * cell;
        Grid::with_cell(
            [lo[0] - pad, lo[1] - pad, lo[2] - pad],
            [hi[0] + pad, hi[1] + pad, hi[2] + pad],
            cell,
        )
    }

    /// A watertight, edge-manifold, outward-oriented mesh of the zero level set (marching
    /// tetrahedra, see [`marching`]) with `resolution` cells along the longest side. Walls
    /// thinner than about 1.5 cells may break up: [`GeneratedShape::min_feature`] tells the
    /// thinnest wall, and [`GeneratedShape::recommended_resolution`] a resolution that resolves it.
    pub fn mesh(&self, resolution: usize) -> Result<TriMesh, ShapeError> {
        let grid = self.mesh_grid(resolution)?;
        Ok(marching::march_sdf(&self.field, &grid, Some(1.0))?)
    }

    /// The thinnest wall of the shape (metres): the wall thickness for mugs and bowls (shrunk by
    /// a mouth factor below 1), the lip thickness for bottles (how far the lip bead stands out
    /// of the neck: a ring that thin, with 0.8 mm fillets, is what a coarse grid loses first;
    /// counting it twice, as the bead's diameter, left tall bottles at 2.2 mm cells for a 2 mm
    /// bead and 0.1% of uniform points with the wrong mesh sign).
    pub fn min_feature(&self) -> f32 {
        let mouth = self.augmentation.mouth.min(1.0);
        match &self.params {
            ShapeParams::Mug(p) => p.wall * mouth,
            ShapeParams::Bowl(p) => p.wall * mouth,
            ShapeParams::Bottle(p) => p.lip_thickness,
        }
    }

    /// The smallest resolution whose cells are at most 2/3 of [`GeneratedShape::min_feature`]
    /// (1/2 for bowls: their wide, thin rounded rim needs the finer cells to stay within 0.5% of
    /// the size near the surface, measured in MEASUREMENTS.md), and at least `floor`.
    pub fn recommended_resolution(&self, floor: usize) -> usize {
        let (lo, hi) = self.bounds();
        let longest = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max);
        let cell_per_feature = match self.params {
            ShapeParams::Bowl(_) => 0.5,
            _ => 2.0 / 3.0,
        };
        let needed = (longest / (self.min_feature() * cell_per_feature)).ceil() as usize;
        needed.max(floor)
    }

    /// Part label and canonical coordinates of a (surface) point.
    pub fn semantics(&self, p: &Vec3) -> (Part, CanonicalCoords) {
        let hit = self.field.query([p.x, p.y, p.z]);
        let (lo, hi) = self.bounds();
        let height = ((p.z - lo[2]) / (hi[2] - lo[2]).max(f32::MIN_POSITIVE)).clamp(0.0, 1.0);
        let angle = p.y.atan2(p.x);
        let along_handle = match self.field.components().nth(hit.component) {
            Some(Component::Tube(t)) => Some(t.query([p.x, p.y, p.z]).along),
            _ => None,
        };
        (hit.part, CanonicalCoords { height, angle, along_handle })
    }
}

impl Sdf for GeneratedShape {
    fn distance(&self, p: &Vec3) -> f32 {
        self.field.distance(p)
    }
    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        self.field.distance_gradient(p)
    }
}

/// A shape of `category` drawn with `seed` (shorthand for [`GeneratedShape::sample`]).
pub fn generate(category: Category, seed: u64) -> Result<GeneratedShape, ShapeError> {
    GeneratedShape::sample(category, seed)
}

#[cfg(test)]
mod tests;
