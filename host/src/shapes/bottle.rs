//! Bottles: closed solids with body, shoulder, neck and lip (a bead at the top with a closed
//! cap).
//!
//! Round bottles are one revolved profile. Non-round bottles (elliptic and rounded-square
//! bodies, the paper's failure case) sweep the body-and-shoulder profile around a convex core
//! (an ellipse or a rectangle, see [`super::profile::Revolved`]), so every horizontal section
//! of the body is the core grown by the profile's radius at that height: an oval for the
//! ellipse, a rounded rectangle for the rectangle. The field of that sweep is exact wherever
//! the point is not in the vertical column over the core (deep inside the body), where it is a
//! lower bound on the depth. The top of a non-round body is a flat plateau over the core; the
//! round neck is a second component, sunk into the plateau and joined by the union.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use super::augment::Augmentation;
use super::field::Component;
use super::profile::{Core, Corner, Polygon, Profile, Revolved};
use super::{Built, ParamRange, Part, ShapeError};

/// Height (metres).
pub const HEIGHT: ParamRange = ParamRange::new(0.130, 0.190);
/// Body radius: half-width along x.
pub const RADIUS: ParamRange = ParamRange::new(0.025, 0.040);
/// Elliptic bodies: half-width along y / along x.
pub const ELLIPTIC_ASPECT: ParamRange = ParamRange::new(0.45, 0.80);
/// Elliptic bodies: profile radius as a share of the half-width along y.
pub const ELLIPTIC_CORNER: ParamRange = ParamRange::new(0.35, 0.75);
/// Rounded-square bodies: corner radius as a share of the half-width.
pub const SQUARE_CORNER: ParamRange = ParamRange::new(0.15, 0.50);
/// Height of the straight body, fraction of the height.
pub const BODY_FRACTION: ParamRange = ParamRange::new(0.45, 0.72);
/// Height of the shoulder, fraction of the height.
pub const SHOULDER_FRACTION: ParamRange = ParamRange::new(0.06, 0.22);
/// Neck radius as a share of the body's smaller half-width.
pub const NECK_RATIO: ParamRange = ParamRange::new(0.28, 0.85);
/// Height of the lip bead (the top of the neck, the cap included).
pub const LIP_HEIGHT: ParamRange = ParamRange::new(0.006, 0.016);
/// How far the lip bead stands out of the neck.
pub const LIP_THICKNESS: ParamRange = ParamRange::new(0.0012, 0.004);
/// Fillet of the bottom edge.
pub const BOTTOM_FILLET: ParamRange = ParamRange::new(0.002, 0.008);
/// Fillet where body meets shoulder.
pub const SHOULDER_FILLET: ParamRange = ParamRange::new(0.004, 0.030);

/// Probability of an elliptic and of a rounded-square body (the rest are round).
const P_ELLIPTIC: f64 = 0.2;
const P_SQUARE: f64 = 0.2;
/// Shortest neck between shoulder and lip (metres).
const MIN_NECK: f32 = 0.006;
/// How deep a non-round bottle's neck is sunk into the body's plateau (metres).
const NECK_SINK: f32 = 0.004;
/// Fillet of the lip bead's corners.
const LIP_FILLET: f32 = 0.0008;
/// Plateau corner of a non-round body: r of the corner as a share of the profile radius.
const PLATEAU_SHARE: f32 = 0.3;

/// The horizontal cross-section of a bottle's body.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CrossSection {
    /// A circle.
    Round,
    /// An ellipse grown by a disk: half-width `radius` along x, `aspect * radius` along y; the
    /// profile radius is `corner` times the half-width along y.
    Elliptic {
        /// Half-width along y / along x.
        aspect: f32,
        /// Profile radius as a share of the half-width along y.
        corner: f32,
    },
    /// A square with rounded vertical edges of radius `corner * radius`.
    RoundedSquare {
        /// Corner radius as a share of the half-width.
        corner: f32,
    },
}

/// The parameters of a bottle (metres).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BottleParams {
    /// Height.
    pub height: f32,
    /// Half-width of the body along x.
    pub radius: f32,
    /// The body's cross-section.
    pub cross_section: CrossSection,
    /// Height of the straight body, fraction of the height.
    pub body_fraction: f32,
    /// Height of the shoulder, fraction of the height.
    pub shoulder_fraction: f32,
    /// Neck radius as a share of the body's smaller half-width.
    pub neck_ratio: f32,
    /// Height of the lip bead.
    pub lip_height: f32,
    /// How far the lip bead stands out of the neck.
    pub lip_thickness: f32,
    /// Fillet of the bottom edge.
    pub bottom_fillet: f32,
    /// Fillet where body meets shoulder.
    pub shoulder_fillet: f32,
}

impl BottleParams {
    /// Draws parameters uniformly from the ranges (cross-section: round 60%, elliptic 20%,
    /// rounded square 20%); the neck fraction left over is kept at least 6 mm by redrawing.
    pub fn sample(rng: &mut ChaCha8Rng) -> Self {
        loop {
            let u: f64 = rng.random_range(0.0..1.0);
            let cross_section = if u < P_ELLIPTIC {
                CrossSection::Elliptic {
                    aspect: ELLIPTIC_ASPECT.sample(rng),
                    corner: ELLIPTIC_CORNER.sample(rng),
                }
            } else if u < P_ELLIPTIC + P_SQUARE {
                CrossSection::RoundedSquare { corner: SQUARE_CORNER.sample(rng) }
            } else {
                CrossSection::Round
            };
            let p = Self {
                height: HEIGHT.sample(rng),
                radius: RADIUS.sample(rng),
                cross_section,
                body_fraction: BODY_FRACTION.sample(rng),
                shoulder_fraction: SHOULDER_FRACTION.sample(rng),
                neck_ratio: NECK_RATIO.sample(rng),
                lip_height: LIP_HEIGHT.sample(rng),
                lip_thickness: LIP_THICKNESS.sample(rng),
                bottom_fillet: BOTTOM_FILLET.sample(rng),
                shoulder_fillet: SHOULDER_FILLET.sample(rng),
            };
            // The neck must survive the smallest height factor.
            if p.neck_length() * 0.7 >= MIN_NECK {
                return p;
            }
        }
    }

    /// A typical round bottle.
    pub fn typical() -> Self {
        Self {
            height: 0.16,
            radius: 0.032,
            cross_section: CrossSection::Round,
            body_fraction: 0.6,
            shoulder_fraction: 0.14,
            neck_ratio: 0.4,
            lip_height: 0.01,
            lip_thickness: 0.002,
            bottom_fillet: 0.005,
            shoulder_fillet: 0.015,
        }
    }

    fn neck_length(&self) -> f32 {
        self.height * (1.0 - self.body_fraction - self.shoulder_fraction) - self.lip_height
    }

    /// Half-widths of the body along x and y.
    pub fn half_widths(&self) -> [f32; 2] {
        match self.cross_section {
            CrossSection::Elliptic { aspect, .. } => [self.radius, self.radius * aspect],
            _ => [self.radius, self.radius],
        }
    }

    /// Checks every parameter against its range and the joint constraints.
    pub fn validate(&self) -> Result<(), ShapeError> {
        HEIGHT.check("bottle.height", self.height)?;
        RADIUS.check("bottle.radius", self.radius)?;
        match self.cross_section {
            CrossSection::Round => {}
            CrossSection::Elliptic { aspect, corner } => {
                ELLIPTIC_ASPECT.check("bottle.cross_section.aspect", aspect)?;
                ELLIPTIC_CORNER.check("bottle.cross_section.corner", corner)?;
            }
            CrossSection::RoundedSquare { corner } => {
                SQUARE_CORNER.check("bottle.cross_section.corner", corner)?;
            }
        }
        BODY_FRACTION.check("bottle.body_fraction", self.body_fraction)?;
        SHOULDER_FRACTION.check("bottle.shoulder_fraction", self.shoulder_fraction)?;
        NECK_RATIO.check("bottle.neck_ratio", self.neck_ratio)?;
        LIP_HEIGHT.check("bottle.lip_height", self.lip_height)?;
        LIP_THICKNESS.check("bottle.lip_thickness", self.lip_thickness)?;
        BOTTOM_FILLET.check("bottle.bottom_fillet", self.bottom_fillet)?;
        SHOULDER_FILLET.check("bottle.shoulder_fillet", self.shoulder_fillet)?;
        if self.neck_length() < MIN_NECK {
            return Err(ShapeError::InvalidParameter {
                name: "bottle.body_fraction",
                value: self.body_fraction,
                reason: "body, shoulder and lip leave less than 6 mm of neck",
            });
        }
        Ok(())
    }

    /// Builds the components in the object frame.
    pub(crate) fn build(&self, aug: &Augmentation) -> Result<Built, ShapeError> {
        self.validate()?;
        let h = self.height;
        let z_s0 = self.body_fraction * h;
        let z_s1 = z_s0 + self.shoulder_fraction * h;
        let z_l0 = h - self.lip_height;
        let [wx, wy] = self.half_widths();
        let half = 0.5 * h * aug.height;
        let finish = |poly: Polygon| -> Result<Profile, ShapeError> {
            let mut poly = aug.map_polygon(&poly, 0.0, h);
            poly.shift_z(-half);
            Profile::new(&poly).ok_or(ShapeError::Degenerate("bottle"))
        };
        let (core, body_r) = match self.cross_section {
            CrossSection::Round => (Core::Axis, wx),
            CrossSection::Elliptic { corner, .. } => {
                let rc = corner * wy;
                (Core::Ellipse { a: wx - rc, b: wy - rc }, rc)
            }
            CrossSection::RoundedSquare { corner } => {
                let rc = corner * wx;
                (Core::Rectangle { a: wx - rc, b: wy - rc }, rc)
            }
        };
        let [ca, cb] = core.half_extent();
        let lip_corners = |r_neck: f32| {
            let r_lip = r_neck + self.lip_thickness;
            [
                Corner::new(r_neck, z_l0, LIP_FILLET, Part::Lip),
                Corner::new(r_lip, z_l0, LIP_FILLET, Part::Lip),
                Corner::new(r_lip, h, 2.0 * LIP_FILLET, Part::Lip),
                Corner::new(0.0, h, 0.0, Part::Lip),
            ]
        };
        let neck_fillet = (0.5 * (z_l0 - z_s1)).min(0.01);
        let components = if core == Core::Axis {
            let r_neck = self.neck_ratio * wx;
            let mut corners = vec![
                Corner::new(0.0, 0.0, 0.0, Part::Body),
                Corner::new(wx, 0.0, self.bottom_fillet, Part::Body),
                Corner::new(wx, z_s0, self.shoulder_fillet, Part::Shoulder),
                Corner::new(r_neck, z_s1, neck_fillet, Part::Neck),
            ];
            corners.extend(lip_corners(r_neck));
            let labels = [
                Part::Body,
                Part::Body,
                Part::Shoulder,
                Part::Neck,
                Part::Lip,
                Part::Lip,
                Part::Lip,
                Part::Lip,
            ];
            let profile = finish(Polygon::from_corners(&corners, &labels))?;
            vec![Component::Revolved(Revolved { profile, core })]
        } else {
            let plateau = PLATEAU_SHARE * body_r;
            let body_corners = [
                Corner::new(0.0, 0.0, 0.0, Part::Body),
                Corner::new(body_r, 0.0, self.bottom_fillet, Part::Body),
                Corner::new(body_r, z_s0, self.shoulder_fillet, Part::Shoulder),
                Corner::new(plateau, z_s1, body_r, Part::Shoulder),
                Corner::new(0.0, z_s1, 0.0, Part::Shoulder),
            ];
            let body_labels = [Part::Body, Part::Body, Part::Shoulder, Part::Shoulder, Part::Body];
            let body = finish(Polygon::from_corners(&body_corners, &body_labels))?;
            // The neck must stand on the plateau: within the core's inscribed circle grown by
            // the part of the plateau the fillet leaves flat.
            let r_fit = ca.min(cb) + 0.5 * plateau - 0.0005;
            let r_neck = (self.neck_ratio * wy).min(r_fit).max(0.003);
            let base = z_s1 - NECK_SINK.min(0.5 * (z_s1 - z_s0));
            let mut neck_corners = vec![
                Corner::new(0.0, base, 0.0, Part::Neck),
                Corner::new(r_neck, base, 0.0, Part::Neck),
            ];
            neck_corners.extend(lip_corners(r_neck));
            let neck_labels = [Part::Neck, Part::Neck, Part::Lip, Part::Lip, Part::Lip, Part::Lip];
            let neck = finish(Polygon::from_corners(&neck_corners, &neck_labels))?;
            vec![
                Component::Revolved(Revolved { profile: body, core }),
                Component::Revolved(Revolved { profile: neck, core: Core::Axis }),
            ]
        };
        Ok(Built { components })
    }
}
