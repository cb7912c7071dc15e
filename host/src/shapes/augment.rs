//! The paper's shape augmentation: the height scaled by 0.7, 0.8, 1.2 or 1.4; for mugs and bowls
//! also the mouth, i.e. x and y scaled linearly with height from 1 at the bottom to the factor at
//! the top (REFERENCE, "Data").
//!
//! Both maps keep a solid of revolution a solid of revolution: (r, z) -> (r s(z), h z) with s
//! linear in z. A straight profile edge maps to a parabola; edges are split so that the polygon
//! stays within [`super::profile::FILLET_SAGITTA`] of the mapped curve (the deviation of a mapped
//! edge from its chord is at most |dr ds| / 4, so k pieces bring it to |dr ds| / (4 k^2)).
//! The augmented shape *is* that polygon, so its field is as exact as the original's.

use super::Category;
use super::profile::{FILLET_SAGITTA, Polygon};

/// Height factors of the paper's augmentation.
pub const HEIGHT_FACTORS: [f32; 4] = [0.7, 0.8, 1.2, 1.4];
/// Mouth factors of the paper's augmentation (mugs and bowls only).
pub const MOUTH_FACTORS: [f32; 4] = [0.7, 0.8, 1.2, 1.4];

/// One augmentation: a height factor and a mouth factor (1 = unchanged).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augmentation {
    /// Factor on every height (z measured from the bottom).
    pub height: f32,
    /// Factor on x and y at the top; x and y are scaled by a factor that grows linearly from 1
    /// at the bottom to this at the top.
    pub mouth: f32,
}

impl Default for Augmentation {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Augmentation {
    /// No augmentation.
    pub const IDENTITY: Self = Self { height: 1.0, mouth: 1.0 };

    /// The augmentation variants of one base shape, identity first: for mugs and bowls
    /// 1 + 4 height + 4 mouth = 9, for bottles 1 + 4 = 5 (REFERENCE).
    pub fn variants(category: Category) -> Vec<Self> {
        let mut v = vec![Self::IDENTITY];
        v.extend(HEIGHT_FACTORS.iter().map(|&height| Self { height, mouth: 1.0 }));
        if category != Category::Bottle {
            v.extend(MOUTH_FACTORS.iter().map(|&mouth| Self { height: 1.0, mouth }));
        }
        v
    }

    /// True for the identity.
    pub fn is_identity(&self) -> bool {
        *self == Self::IDENTITY
    }

    /// The mouth scale at height z of a shape spanning [z_bottom, z_top] before the map.
    #[inline]
    pub fn radial_scale(&self, z: f32, z_bottom: f32, z_top: f32) -> f32 {
        let span = (z_top - z_bottom).max(f32::MIN_POSITIVE);
        1.0 + (self.mouth - 1.0) * ((z - z_bottom) / span).clamp(0.0, 1.0)
    }

    /// Maps a point (x, y, z) or (r, z) of the original shape: returns (scale on x and y, new z).
    #[inline]
    pub fn map(&self, z: f32, z_bottom: f32, z_top: f32) -> (f32, f32) {
        (self.radial_scale(z, z_bottom, z_top), z_bottom + (z - z_bottom) * self.height)
    }

    /// Maps a profile polygon (r, z) of a shape spanning [z_bottom, z_top], splitting edges so the
    /// result stays within the sagitta tolerance of the exact image.
    pub fn map_polygon(&self, poly: &Polygon, z_bottom: f32, z_top: f32) -> Polygon {
        if self.is_identity() {
            return poly.clone();
        }
        let n = poly.points.len();
        let mut out = Polygon::default();
        for i in 0..n {
            let a = poly.points[i];
            let b = poly.points[(i + 1) % n];
            let ds =
                self.radial_scale(b[1], z_bottom, z_top) - self.radial_scale(a[1], z_bottom, z_top);
            let deviation = ((b[0] - a[0]) * ds).abs() / 4.0;
            let pieces = ((deviation / FILLET_SAGITTA).sqrt().ceil() as usize).clamp(1, 64);
            for k in 0..pieces {
                let t = k as f32 / pieces as f32;
                let r = a[0] + (b[0] - a[0]) * t;
                let z = a[1] + (b[1] - a[1]) * t;
                let (s, z2) = self.map(z, z_bottom, z_top);
                out.points.push([r * s, z2]);
                out.labels.push(poly.labels[i]);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::Part;
    use crate::shapes::profile::{Corner, Profile};

    /// Float tolerance of mapped coordinates (metres).
    const COORD_TOLERANCE: f32 = 1.0e-6;

    #[test]
    fn variants_follow_the_reference_counts() {
        assert_eq!(Augmentation::variants(Category::Mug).len(), 9);
        assert_eq!(Augmentation::variants(Category::Bowl).len(), 9);
        assert_eq!(Augmentation::variants(Category::Bottle).len(), 5);
        assert!(Augmentation::variants(Category::Mug)[0].is_identity());
    }

    #[test]
    fn mouth_scaling_grows_linearly_from_the_bottom() {
        let a = Augmentation { height: 1.2, mouth: 1.4 };
        let (s0, z0) = a.map(0.0, 0.0, 0.1);
        let (s1, z1) = a.map(0.1, 0.0, 0.1);
        let (sm, _) = a.map(0.05, 0.0, 0.1);
        assert!((s0 - 1.0).abs() < COORD_TOLERANCE && (s1 - 1.4).abs() < COORD_TOLERANCE);
        assert!((sm - 1.2).abs() < COORD_TOLERANCE);
        assert!(z0.abs() < COORD_TOLERANCE && (z1 - 0.12).abs() < COORD_TOLERANCE);
    }

    #[test]
    fn mapped_cone_stays_within_tolerance_of_the_exact_image() {
        // A cone r = 0.05 z / 0.1: under the mouth map its side is r = 0.05 (z/0.1)(1 + 0.4 z/0.1).
        let corners = [
            Corner::new(0.0, 0.0, 0.0, Part::Body),
            Corner::new(0.05, 0.1, 0.0, Part::Body),
            Corner::new(0.0, 0.1, 0.0, Part::Body),
        ];
        let poly = Polygon::from_corners(&corners, &[Part::Body; 3]);
        let a = Augmentation { height: 1.0, mouth: 1.4 };
        let mapped = Profile::new(&a.map_polygon(&poly, 0.0, 0.1)).unwrap();
        for k in 1..100 {
            let z = k as f32 / 100.0 * 0.1;
            let u = z / 0.1;
            let r = 0.05 * u * (1.0 + 0.4 * u);
            let d = mapped.distance([r, z]);
            assert!(d.abs() <= FILLET_SAGITTA + COORD_TOLERANCE, "z={z} d={d}");
        }
    }
}
