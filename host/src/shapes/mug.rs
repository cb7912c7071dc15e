//! Mugs: a revolved shell (tapered wall of constant thickness, rounded rim, closed bottom with
//! filleted corners) and a handle tube attached along +x.
//!
//! The handle's centreline is a cubic Bezier in the plane y = 0 from the upper to the lower
//! attachment; its ends are buried in the wall, placed so that the tube's round end stays
//! outside the cavity (the end sits `radius * sqrt(1 + slope^2)` plus a clearance outside the
//! inner wall, slope being the inner wall's slope there). Its cross-section is a stadium
//! (radius, flat half-width): round, oval or flat handles.

use rand_chacha::ChaCha8Rng;

use super::augment::Augmentation;
use super::field::Component;
use super::profile::{Core, Corner, Profile, Revolved, Shell};
use super::tube::Tube;
use super::{Built, ParamRange, Part, ShapeError};

/// Height (metres).
pub const HEIGHT: ParamRange = ParamRange::new(0.080, 0.115);
/// Outer radius at the rim.
pub const RIM_RADIUS: ParamRange = ParamRange::new(0.038, 0.062);
/// Bottom radius / rim radius.
pub const TAPER: ParamRange = ParamRange::new(0.80, 1.05);
/// Wall thickness.
pub const WALL: ParamRange = ParamRange::new(0.0035, 0.006);
/// Bottom thickness.
pub const BOTTOM: ParamRange = ParamRange::new(0.004, 0.009);
/// Fillet of the outer bottom edge.
pub const BOTTOM_FILLET: ParamRange = ParamRange::new(0.002, 0.008);
/// Fillet between the inner wall and the floor.
pub const FLOOR_FILLET: ParamRange = ParamRange::new(0.002, 0.008);
/// Upper handle attachment, fraction of the height.
pub const HANDLE_UPPER: ParamRange = ParamRange::new(0.62, 0.86);
/// Lower handle attachment, fraction of the height.
pub const HANDLE_LOWER: ParamRange = ParamRange::new(0.14, 0.45);
/// How far the handle's outer surface reaches beyond the wall (at mid height).
pub const HANDLE_REACH: ParamRange = ParamRange::new(0.022, 0.048);
/// Tube radius of the handle.
pub const HANDLE_RADIUS: ParamRange = ParamRange::new(0.004, 0.0075);
/// Flat half-width of the handle's cross-section along y.
pub const HANDLE_HALF_WIDTH: ParamRange = ParamRange::new(0.0, 0.006);
/// Handle squareness: 1 gives horizontal arms (a square C), 0 slanted arms (a D).
pub const HANDLE_SQUARENESS: ParamRange = ParamRange::new(0.0, 1.0);

/// Gap between the tube's end and the cavity (metres).
const HANDLE_CLEARANCE: f32 = 0.0005;
/// Smallest finger hole kept under every augmentation (metres).
const MIN_HOLE: f32 = 0.006;
/// The smallest height and mouth factor of the augmentation, which the handle must survive.
const MIN_FACTOR: f32 = 0.7;
/// Segments of the handle's centreline polyline.
const HANDLE_SEGMENTS: usize = 48;
/// Redraws before giving up on the constraints (never reached in practice: about a third of
/// draws are accepted).
const MAX_DRAWS: usize = 10_000;

/// The handle of a mug.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HandleParams {
    /// Upper attachment height, fraction of the mug's height.
    pub upper: f32,
    /// Lower attachment height, fraction of the mug's height.
    pub lower: f32,
    /// Reach of the handle's outer surface beyond the wall at mid height (metres).
    pub reach: f32,
    /// Tube radius (metres).
    pub radius: f32,
    /// Flat half-width of the cross-section along y (metres; 0 for a round tube).
    pub half_width: f32,
    /// 1 for horizontal arms, 0 for slanted arms.
    pub squareness: f32,
}

/// The parameters of a mug (metres). Distribution: see the module constants and the table in
/// [`crate::shapes`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MugParams {
    /// Height.
    pub height: f32,
    /// Outer radius at the rim.
    pub rim_radius: f32,
    /// Bottom radius / rim radius.
    pub taper: f32,
    /// Wall thickness.
    pub wall: f32,
    /// Bottom thickness.
    pub bottom: f32,
    /// Fillet of the outer bottom edge.
    pub bottom_fillet: f32,
    /// Fillet between inner wall and floor.
    pub floor_fillet: f32,
    /// The handle.
    pub handle: HandleParams,
}

impl MugParams {
    /// Draws parameters uniformly from the ranges, redrawing combinations that would not give a
    /// valid mug under every augmentation (a cavity at least 12 mm in radius, a handle that stays
    /// between rim and floor and keeps a finger hole at height and mouth factor 0.7).
    pub fn sample(rng: &mut ChaCha8Rng) -> Self {
        let mut last = Self::draw(rng);
        for _ in 0..MAX_DRAWS {
            if last.constraint_violation().is_none() {
                return last;
            }
            last = Self::draw(rng);
        }
        // Unreachable in practice; a fixed valid mug keeps the function total.
        Self::typical()
    }

    fn draw(rng: &mut ChaCha8Rng) -> Self {
        Self {
            height: HEIGHT.sample(rng),
            rim_radius: RIM_RADIUS.sample(rng),
            taper: TAPER.sample(rng),
            wall: WALL.sample(rng),
            bottom: BOTTOM.sample(rng),
            bottom_fillet: BOTTOM_FILLET.sample(rng),
            floor_fillet: FLOOR_FILLET.sample(rng),
            handle: HandleParams {
                upper: HANDLE_UPPER.sample(rng),
                lower: HANDLE_LOWER.sample(rng),
                reach: HANDLE_REACH.sample(rng),
                radius: HANDLE_RADIUS.sample(rng),
                half_width: HANDLE_HALF_WIDTH.sample(rng),
                squareness: HANDLE_SQUARENESS.sample(rng),
            },
        }
    }

    /// A typical mug (the middle of every range).
    pub fn typical() -> Self {
        Self {
            height: 0.095,
            rim_radius: 0.045,
            taper: 0.95,
            wall: 0.0045,
            bottom: 0.006,
            bottom_fillet: 0.004,
            floor_fillet: 0.004,
            handle: HandleParams {
                upper: 0.78,
                lower: 0.30,
                reach: 0.035,
                radius: 0.0055,
                half_width: 0.002,
                squareness: 0.6,
            },
        }
    }

    /// Checks every parameter against its range and the joint constraints.
    pub fn validate(&self) -> Result<(), ShapeError> {
        HEIGHT.check("mug.height", self.height)?;
        RIM_RADIUS.check("mug.rim_radius", self.rim_radius)?;
        TAPER.check("mug.taper", self.taper)?;
        WALL.check("mug.wall", self.wall)?;
        BOTTOM.check("mug.bottom", self.bottom)?;
        BOTTOM_FILLET.check("mug.bottom_fillet", self.bottom_fillet)?;
        FLOOR_FILLET.check("mug.floor_fillet", self.floor_fillet)?;
        let h = &self.handle;
        HANDLE_UPPER.check("mug.handle.upper", h.upper)?;
        HANDLE_LOWER.check("mug.handle.lower", h.lower)?;
        HANDLE_REACH.check("mug.handle.reach", h.reach)?;
        HANDLE_RADIUS.check("mug.handle.radius", h.radius)?;
        HANDLE_HALF_WIDTH.check("mug.handle.half_width", h.half_width)?;
        HANDLE_SQUARENESS.check("mug.handle.squareness", h.squareness)?;
        match self.constraint_violation() {
            None => Ok(()),
            Some((name, value, reason)) => {
                Err(ShapeError::InvalidParameter { name, value, reason })
            }
        }
    }

    fn constraint_violation(&self) -> Option<(&'static str, f32, &'static str)> {
        let h = &self.handle;
        let (z_u, z_l) = (h.upper * self.height, h.lower * self.height);
        if self.rim_radius * self.taper - self.wall < 0.012 {
            return Some(("mug.taper", self.taper, "the cavity must be at least 12 mm in radius"));
        }
        if (self.height - z_u) * MIN_FACTOR < h.radius + self.wall + 0.001 {
            return Some(("mug.handle.upper", h.upper, "the handle must stay below the rim"));
        }
        if z_l * MIN_FACTOR - h.radius < self.bottom + self.floor_fillet + 0.001 {
            return Some(("mug.handle.lower", h.lower, "the handle must stay above the floor"));
        }
        if (z_u - z_l) * MIN_FACTOR < 2.0 * h.radius + MIN_HOLE {
            return Some(("mug.handle.lower", h.lower, "the handle needs a finger hole"));
        }
        if h.reach * MIN_FACTOR < 2.0 * h.radius + MIN_HOLE {
            return Some(("mug.handle.reach", h.reach, "the handle needs a finger hole"));
        }
        None
    }

    /// Builds the components in the object frame.
    pub(crate) fn build(&self, aug: &Augmentation) -> Result<Built, ShapeError> {
        self.validate()?;
        let height = self.height;
        let r_top = self.rim_radius;
        let r_bot = self.rim_radius * self.taper;
        let outer = [
            Corner::new(r_bot, 0.0, self.bottom_fillet, Part::Bottom),
            Corner::new(r_top, height, 0.0, Part::Rim),
        ];
        let shell = Shell {
            outer: &outer,
            outer_labels: &[Part::OuterWall],
            wall: self.wall,
            bottom: self.bottom,
            underside: Part::Bottom,
            rim: Part::Rim,
            inner: Part::InnerWall,
            rim_fillet: 0.45 * self.wall,
            floor_fillet: self.floor_fillet,
        };
        let poly = shell.polygon().ok_or(ShapeError::Degenerate("mug body"))?;
        let mut poly = aug.map_polygon(&poly, 0.0, height);
        let half = 0.5 * height * aug.height;
        poly.shift_z(-half);
        let profile = Profile::new(&poly).ok_or(ShapeError::Degenerate("mug body"))?;
        let body = Revolved { profile, core: Core::Axis };

        // The wall before augmentation: outer radius and inner radius at height z.
        let d_r = r_top - r_bot;
        let cos_wall = height / (height * height + d_r * d_r).sqrt();
        let r_out = |z: f32| r_bot + d_r * z / height;
        let r_in = |z: f32| r_out(z) - self.wall / cos_wall;
        // After augmentation: radius scale and new height.
        let mapped = |z: f32| aug.map(z, 0.0, height);
        let hd = &self.handle;
        let end_point = |z: f32| {
            let (s, z2) = mapped(z);
            let ds = (aug.mouth - 1.0) / height;
            let slope = (d_r / height * s + r_in(z) * ds) / aug.height;
            let x = r_in(z) * s + hd.radius * (1.0 + slope * slope).sqrt() + HANDLE_CLEARANCE;
            [x, z2 - half]
        };
        let (z_u, z_l) = (hd.upper * height, hd.lower * height);
        let p0 = end_point(z_u);
        let p3 = end_point(z_l);
        let z_mid = 0.5 * (z_u + z_l);
        let (s_mid, _) = mapped(z_mid);
        let x_target = (r_out(z_mid) + hd.reach) * s_mid - hd.radius;
        let x_ctrl = (8.0 * x_target - p0[0] - p3[0]) / 6.0;
        let drop = (1.0 - hd.squareness) * 0.3 * (p0[1] - p3[1]);
        let p1 = [x_ctrl, p0[1] - drop];
        let p2 = [x_ctrl, p3[1] + drop];
        let centreline: Vec<[f32; 2]> = (0..=HANDLE_SEGMENTS)
            .map(|k| {
                let t = k as f32 / HANDLE_SEGMENTS as f32;
                let u = 1.0 - t;
                let (b0, b1, b2, b3) = (u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t);
                [
                    b0 * p0[0] + b1 * p1[0] + b2 * p2[0] + b3 * p3[0],
                    b0 * p0[1] + b1 * p1[1] + b2 * p2[1] + b3 * p3[1],
                ]
            })
            .collect();
        let handle = Tube::new(centreline, hd.radius, hd.half_width * s_mid)
            .ok_or(ShapeError::Degenerate("mug handle"))?;
        Ok(Built { components: vec![Component::Revolved(body), Component::Tube(handle)] })
    }
}
