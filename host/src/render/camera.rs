//! The pinhole depth camera: intrinsics, presets, and the camera pose.
//!
//! Camera frame: OpenCV (x right, y down, z forward). A pixel `(u, v)` (column, row, integers at
//! pixel centres as in OpenCV) sees the ray through `((u - cx) / fx, (v - cy) / fy, 1)`; depth is
//! the z coordinate of the hit in the camera frame (what a depth camera reports), not the range.

use serde::{Deserialize, Serialize};

use crate::mesh::{cross, dot, normalize, sub};

/// Pinhole intrinsics (pixels).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Focal length along x.
    pub fx: f32,
    /// Focal length along y.
    pub fy: f32,
    /// Principal point, x.
    pub cx: f32,
    /// Principal point, y.
    pub cy: f32,
}

impl Intrinsics {
    /// Intel RealSense D435 at 640x480: fx = fy = 615, cx = 320, cy = 240, the nominal
    /// intrinsics of the D435 colour stream at 640x480, to which depth is aligned in grasping
    /// set-ups (librealsense `rs2::align`). Derivation: Intel's D400-series datasheet gives the
    /// RGB sensor a 69.4 degree horizontal field of view at 1920x1080, so fx = 960 / tan(34.7 deg)
    /// = 1386 there, 924 at 1280x720, and 616 at 640x480 (a 960x720 centre crop of 1280x720
    /// scaled by 2/3). Factory calibrations of single units differ by a few pixels: load the
    /// calibration of a real camera.
    pub fn d435() -> Self {
        Intrinsics { width: 640, height: 480, fx: 615.0, fy: 615.0, cx: 320.0, cy: 240.0 }
    }

    /// The paper's rendering camera: 192 x 192 pixels, 20 degrees field of view (REFERENCE).
    pub fn paper() -> Self {
        Self::from_fov(192, 192, 20.0)
    }

    /// Square pixels, principal point at the centre, horizontal field of view `fov_deg`.
    pub fn from_fov(width: u32, height: u32, fov_deg: f32) -> Self {
        let f = 0.5 * width as f32 / (0.5 * fov_deg.to_radians()).tan();
        Intrinsics { width, height, fx: f, fy: f, cx: 0.5 * width as f32, cy: 0.5 * height as f32 }
    }

    /// The (unnormalised, z = 1) ray direction of pixel `(u, v)` in the camera frame.
    #[inline]
    pub fn ray(&self, u: f32, v: f32) -> [f32; 3] {
        [(u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0]
    }

    /// The pixel a camera-frame point projects to (`None` behind the camera).
    #[inline]
    pub fn project(&self, p: [f32; 3]) -> Option<[f32; 2]> {
        (p[2] > 0.0).then(|| [self.fx * p[0] / p[2] + self.cx, self.fy * p[1] / p[2] + self.cy])
    }

    /// The camera-frame point of pixel `(u, v)` at depth `z`.
    #[inline]
    pub fn back_project(&self, u: f32, v: f32, z: f32) -> [f32; 3] {
        let r = self.ray(u, v);
        [r[0] * z, r[1] * z, z]
    }
}

/// A rigid transform from the object frame to the camera frame: `p_cam = rotation * p_obj +
/// translation` (rotation row-major).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    /// Rotation object -> camera, row-major.
    pub rotation: [[f32; 3]; 3],
    /// Translation object -> camera (metres).
    pub translation: [f32; 3],
}

impl CameraPose {
    /// A camera at `eye` (object frame) looking at `target`, with `up` (object frame) appearing
    /// up in the image (-y of the camera). `up` must not be parallel to the viewing direction.
    pub fn look_at(eye: [f32; 3], target: [f32; 3], up: [f32; 3]) -> Self {
        let forward = normalize(sub(target, eye));
        let mut right = normalize(cross(forward, up));
        if right == [0.0; 3] {
            // Looking straight along `up`: any right vector will do.
            right = normalize(cross(forward, [1.0, 0.0, 0.0]));
        }
        let down = cross(forward, right);
        let rotation = [right, down, forward];
        let translation = [-dot(right, eye), -dot(down, eye), -dot(forward, eye)];
        CameraPose { rotation, translation }
    }

    /// Maps an object-frame point into the camera frame.
    #[inline]
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|i| dot(r[i], p) + self.translation[i])
    }

    /// Maps a camera-frame direction into the object frame.
    #[inline]
    pub fn direction_to_object(&self, d: [f32; 3]) -> [f32; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|j| r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2])
    }

    /// The camera centre in the object frame.
    pub fn eye(&self) -> [f32; 3] {
        let t = self.translation;
        let e = self.direction_to_object(t);
        [-e[0], -e[1], -e[2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance of the pose algebra.
    const POSE_TOLERANCE: f32 = 1e-5;

    #[test]
    fn look_at_puts_the_target_on_the_optical_axis_and_up_up() {
        let pose = CameraPose::look_at([0.8, 0.3, 0.4], [0.0; 3], [0.0, 0.0, 1.0]);
        let c = pose.to_camera([0.0; 3]);
        assert!(c[0].abs() < POSE_TOLERANCE && c[1].abs() < POSE_TOLERANCE);
        assert!((c[2] - (0.64f32 + 0.09 + 0.16).sqrt()).abs() < POSE_TOLERANCE);
        let above = pose.to_camera([0.0, 0.0, 0.1]);
        assert!(above[1] < 0.0, "object +z is image up (camera -y)");
        let e = pose.eye();
        assert!((e[0] - 0.8).abs() + (e[1] - 0.3).abs() + (e[2] - 0.4).abs() < POSE_TOLERANCE);
        let r = pose.rotation;
        assert!((dot(cross(r[0], r[1]), r[2]) - 1.0).abs() < POSE_TOLERANCE, "right-handed");
    }

    #[test]
    fn projection_inverts_back_projection_and_presets_are_right() {
        let k = Intrinsics::d435();
        let p = k.back_project(100.0, 400.0, 0.7);
        let uv = k.project(p).unwrap();
        assert!((uv[0] - 100.0).abs() < 1e-3 && (uv[1] - 400.0).abs() < 1e-3);
        let paper = Intrinsics::paper();
        let half_fov = (96.0 / paper.fx).atan().to_degrees();
        assert!((half_fov - 10.0).abs() < 1e-4);
    }
}
