//! Camera placement around the object, as in the reference: distance 0.6-1.1 m, elevation
//! 5-55 degrees above the table, azimuth 0-360 degrees, the camera looking at the object's
//! bounding-box centre (the object frame's origin) with the object's +z up in the image.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::camera::CameraPose;

/// The ranges views are drawn from (uniformly).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ViewSampler {
    /// Camera distance from the object centre (metres).
    pub distance: [f32; 2],
    /// Elevation above the horizontal plane (degrees).
    pub elevation_deg: [f32; 2],
    /// Azimuth around the object's z axis (degrees, from +x towards +y).
    pub azimuth_deg: [f32; 2],
}

impl Default for ViewSampler {
    fn default() -> Self {
        ViewSampler { distance: [0.6, 1.1], elevation_deg: [5.0, 55.0], azimuth_deg: [0.0, 360.0] }
    }
}

/// One camera placement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct View {
    /// Distance from the object centre (metres).
    pub distance: f32,
    /// Elevation (degrees).
    pub elevation_deg: f32,
    /// Azimuth (degrees).
    pub azimuth_deg: f32,
}

impl View {
    /// The camera centre in the object frame.
    pub fn eye(&self) -> [f32; 3] {
        let (el, az) = (self.elevation_deg.to_radians(), self.azimuth_deg.to_radians());
        [
            self.distance * el.cos() * az.cos(),
            self.distance * el.cos() * az.sin(),
            self.distance * el.sin(),
        ]
    }

    /// The camera pose (object -> camera) looking at the origin, +z up.
    pub fn pose(&self) -> CameraPose {
        CameraPose::look_at(self.eye(), [0.0; 3], [0.0, 0.0, 1.0])
    }
}

impl ViewSampler {
    /// Draws a view.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> View {
        let mut draw = |r: [f32; 2]| if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] };
        View {
            distance: draw(self.distance),
            elevation_deg: draw(self.elevation_deg),
            azimuth_deg: draw(self.azimuth_deg),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn views_fall_in_range_and_look_at_the_object() {
        let s = ViewSampler::default();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..200 {
            let v = s.sample(&mut rng);
            assert!((0.6..1.1).contains(&v.distance));
            assert!((5.0..55.0).contains(&v.elevation_deg));
            assert!((0.0..360.0).contains(&v.azimuth_deg));
            let c = v.pose().to_camera([0.0; 3]);
            assert!(c[0].abs() < 1e-5 && c[1].abs() < 1e-5 && (c[2] - v.distance).abs() < 1e-5);
        }
    }
}
