//! Bowls: a revolved shell whose wall bends once between a flat base and the rim (a convex
//! outline: two straight pieces joined by a large fillet, with another at the base), a rounded
//! rim, and optionally a foot ring under the base.
//!
//! The foot ring is a second component (a rounded rectangle in (r, z) swept around the axis)
//! whose top is sunk into the base; the union with the shell is exact outside (see
//! [`super::field`]).

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use super::augment::Augmentation;
use super::field::Component;
use super::profile::{Core, Corner, Polygon, Profile, Revolved, Shell};
use super::{Built, ParamRange, Part, ShapeError};

/// Outer radius at the rim (metres).
pub const RIM_RADIUS: ParamRange = ParamRange::new(0.062, 0.105);
/// Height, foot included.
pub const HEIGHT: ParamRange = ParamRange::new(0.045, 0.085);
/// Base radius as a share of the rim radius.
pub const BASE_RATIO: ParamRange = ParamRange::new(0.35, 0.60);
/// Wall (and base) thickness.
pub const WALL: ParamRange = ParamRange::new(0.003, 0.006);
/// Height of the bend as a share of the wall's height.
pub const BEND_HEIGHT: ParamRange = ParamRange::new(0.30, 0.50);
/// Radius of the bend, as a share of the way from the base radius to the rim radius, above
/// the bend height (so the outline stays convex): drawn from [bend height + 0.15, 0.95].
pub const BEND_RADIUS_MARGIN: f32 = 0.15;
/// Upper end of the bend radius share.
pub const BEND_RADIUS_MAX: f32 = 0.95;
/// Fillet at the base corner.
pub const BASE_FILLET: ParamRange = ParamRange::new(0.010, 0.030);
/// Fillet at the bend.
pub const BEND_FILLET: ParamRange = ParamRange::new(0.020, 0.060);
/// Foot ring height.
pub const FOOT_HEIGHT: ParamRange = ParamRange::new(0.003, 0.008);
/// Foot ring outer radius as a share of the flat part of the base.
pub const FOOT_RADIUS: ParamRange = ParamRange::new(0.60, 0.95);
/// Foot ring width.
pub const FOOT_WIDTH: ParamRange = ParamRange::new(0.003, 0.006);

/// Probability of a foot ring.
const P_FOOT: f64 = 0.6;
/// How deep the foot ring is sunk into the base, as a share of the wall thickness.
const FOOT_SINK: f32 = 0.5;

/// A bowl's foot ring.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FootParams {
    /// Height of the ring below the base.
    pub height: f32,
    /// Outer radius as a share of the flat part of the base.
    pub radius: f32,
    /// Width of the ring.
    pub width: f32,
}

/// The parameters of a bowl (metres).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BowlParams {
    /// Outer radius at the rim.
    pub rim_radius: f32,
    /// Height, foot included.
    pub height: f32,
    /// Base radius as a share of the rim radius.
    pub base_ratio: f32,
    /// Wall thickness.
    pub wall: f32,
    /// Height of the bend as a share of the wall's height.
    pub bend_height: f32,
    /// Radius of the bend as a share from base radius to rim radius.
    pub bend_radius: f32,
    /// Fillet at the base corner.
    pub base_fillet: f32,
    /// Fillet at the bend.
    pub bend_fillet: f32,
    /// The optional foot ring.
    pub foot: Option<FootParams>,
}

impl BowlParams {
    /// Draws parameters uniformly from the ranges (a foot ring with probability 0.6).
    pub fn sample(rng: &mut ChaCha8Rng) -> Self {
        let bend_height = BEND_HEIGHT.sample(rng);
        let bend_radius =
            ParamRange::new(bend_height + BEND_RADIUS_MARGIN, BEND_RADIUS_MAX).sample(rng);
        let has_foot = rng.random_bool(P_FOOT);
        let mut p = Self {
            rim_radius: RIM_RADIUS.sample(rng),
            height: HEIGHT.sample(rng),
            base_ratio: BASE_RATIO.sample(rng),
            wall: WALL.sample(rng),
            bend_height,
            bend_radius,
            base_fillet: BASE_FILLET.sample(rng),
            bend_fillet: BEND_FILLET.sample(rng),
            foot: None,
        };
        let foot = FootParams {
            height: FOOT_HEIGHT.sample(rng),
            radius: FOOT_RADIUS.sample(rng),
            width: FOOT_WIDTH.sample(rng),
        };
        if has_foot {
            p.foot = Some(foot);
        }
        p
    }

    /// A typical bowl with a foot ring.
    pub fn typical() -> Self {
        Self {
            rim_radius: 0.08,
            height: 0.065,
            base_ratio: 0.45,
            wall: 0.004,
            bend_height: 0.4,
            bend_radius: 0.75,
            base_fillet: 0.02,
            bend_fillet: 0.04,
            foot: Some(FootParams { height: 0.005, radius: 0.8, width: 0.004 }),
        }
    }

    /// Checks every parameter against its range and the convexity constraint.
    pub fn validate(&self) -> Result<(), ShapeError> {
        RIM_RADIUS.check("bowl.rim_radius", self.rim_radius)?;
        HEIGHT.check("bowl.height", self.height)?;
        BASE_RATIO.check("bowl.base_ratio", self.base_ratio)?;
        WALL.check("bowl.wall", self.wall)?;
        BEND_HEIGHT.check("bowl.bend_height", self.bend_height)?;
        ParamRange::new(self.bend_height + BEND_RADIUS_MARGIN, BEND_RADIUS_MAX)
            .check("bowl.bend_radius", self.bend_radius)?;
        BASE_FILLET.check("bowl.base_fillet", self.base_fillet)?;
        BEND_FILLET.check("bowl.bend_fillet", self.bend_fillet)?;
        if let Some(f) = &self.foot {
            FOOT_HEIGHT.check("bowl.foot.height", f.height)?;
            FOOT_RADIUS.check("bowl.foot.radius", f.radius)?;
            FOOT_WIDTH.check("bowl.foot.width", f.width)?;
        }
        Ok(())
    }

    /// Builds the components in the object frame.
    pub(crate) fn build(&self, aug: &Augmentation) -> Result<Built, ShapeError> {
        self.validate()?;
        let h = self.height;
        let z0 = self.foot.map_or(0.0, |f| f.height);
        let wall_height = h - z0;
        let r_base = self.base_ratio * self.rim_radius;
        let r_bend = r_base + (self.rim_radius - r_base) * self.bend_radius;
        let z_bend = z0 + self.bend_height * wall_height;
        let outer = [
            Corner::new(r_base, z0, self.base_fillet, Part::OuterWall),
            Corner::new(r_bend, z_bend, self.bend_fillet, Part::OuterWall),
            Corner::new(self.rim_radius, h, 0.0, Part::Rim),
        ];
        let shell = Shell {
            outer: &outer,
            outer_labels: &[Part::OuterWall, Part::OuterWall],
            wall: self.wall,
            bottom: self.wall,
            underside: Part::OuterWall,
            rim: Part::Rim,
            inner: Part::InnerWall,
            rim_fillet: 0.45 * self.wall,
            floor_fillet: (self.base_fillet - self.wall).max(0.0),
        };
        let poly = shell.polygon().ok_or(ShapeError::Degenerate("bowl body"))?;
        // The flat part of the underside ends where the base fillet starts.
        let flat = poly
            .points
            .iter()
            .filter(|p| (p[1] - z0).abs() < 1.0e-7)
            .map(|p| p[0])
            .fold(0.0f32, f32::max);
        let half = 0.5 * h * aug.height;
        let finish = |poly: &Polygon| -> Result<Profile, ShapeError> {
            let mut poly = aug.map_polygon(poly, 0.0, h);
            poly.shift_z(-half);
            Profile::new(&poly).ok_or(ShapeError::Degenerate("bowl"))
        };
        let mut components =
            vec![Component::Revolved(Revolved { profile: finish(&poly)?, core: Core::Axis })];
        if let Some(f) = &self.foot {
            let r_out = f.radius * flat;
            let r_in = r_out - f.width;
            if r_in <= 0.002 {
                return Err(ShapeError::InvalidParameter {
                    name: "bowl.foot.width",
                    value: f.width,
                    reason: "the foot ring is wider than the flat base",
                });
            }
            let top = z0 + FOOT_SINK * self.wall;
            let fillet = 0.4 * f.width.min(f.height);
            let corners = [
                Corner::new(r_in, 0.0, fillet, Part::Foot),
                Corner::new(r_out, 0.0, fillet, Part::Foot),
                Corner::new(r_out, top, 0.0, Part::Foot),
                Corner::new(r_in, top, 0.0, Part::Foot),
            ];
            let ring = Polygon::from_corners(&corners, &[Part::Foot; 4]);
            components
                .push(Component::Revolved(Revolved { profile: finish(&ring)?, core: Core::Axis }));
        }
        Ok(Built { components })
    }
}
