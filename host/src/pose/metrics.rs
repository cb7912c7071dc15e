//! NOCS-style pose metrics: rotation error (degrees; for a category symmetric about its z axis
//! only the angle between the z axes counts), translation error (m) and relative scale error,
//! and the share of views within 5 degrees and 5 cm.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use super::ObjectPose;
use crate::shapes::Category;

/// The errors of one estimate against the ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseErrors {
    /// Rotation error (degrees).
    pub rotation_deg: f32,
    /// Translation error (m).
    pub translation_m: f32,
    /// `|s_est / s_true - 1|`.
    pub scale_rel: f32,
}

impl PoseErrors {
    /// Within `deg` degrees and `m` metres.
    pub fn within(&self, deg: f32, m: f32) -> bool {
        self.rotation_deg <= deg && self.translation_m <= m
    }
}

/// Whether a category's shapes are (treated as) symmetric about their z axis, as in NOCS
/// (bottles and bowls; mugs are not, their handle fixes the yaw).
pub fn symmetric_about_z(category: Category) -> bool {
    !matches!(category, Category::Mug)
}

/// Share of a view's object points on a mug's handle from which NOCS's rule counts the handle
/// as seen (and at least [`MIN_HANDLE_POINTS`] points).
pub const MIN_HANDLE_SHARE: f32 = 0.01;
/// Fewest handle points for the handle to count as seen.
pub const MIN_HANDLE_POINTS: usize = 10;

/// NOCS's evaluation scores a mug whose handle the view does not show as symmetric about its
/// axis (its yaw is not observable; `compute_RT_degree_cm_symmetry` with `handle_visibility ==
/// 0`). Whether `handle` of `total` observed object points make the handle seen here.
pub fn handle_seen(handle: usize, total: usize) -> bool {
    handle >= MIN_HANDLE_POINTS && handle as f32 >= MIN_HANDLE_SHARE * total as f32
}

/// How many of the observed `points` (camera frame, metres) lie on `shape`'s handle, placed by
/// its true pose `truth`: what [`handle_seen`] judges.
pub fn handle_points(
    shape: &crate::shapes::GeneratedShape,
    truth: &ObjectPose,
    points: &[[f32; 3]],
) -> usize {
    points
        .iter()
        .filter(|p| {
            let q = truth.camera_to_object(&nalgebra::Vector3::new(p[0], p[1], p[2]));
            shape.semantics(&q).0 == crate::shapes::Part::Handle
        })
        .count()
}

/// Angle of the rotation `a^T b` (degrees).
pub fn rotation_angle_deg(a: &Matrix3<f32>, b: &Matrix3<f32>) -> f32 {
    let r = a.transpose() * b;
    ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Errors of `est` against `truth`.
pub fn pose_errors(est: &ObjectPose, truth: &ObjectPose, symmetric: bool) -> PoseErrors {
    let rotation_deg = if symmetric {
        let a = est.rotation.column(2).normalize();
        let b = truth.rotation.column(2).normalize();
        a.dot(&b).clamp(-1.0, 1.0).acos().to_degrees()
    } else {
        rotation_angle_deg(&est.rotation, &truth.rotation)
    };
    PoseErrors {
        rotation_deg,
        translation_m: (est.translation - truth.translation).norm(),
        scale_rel: (est.scale / truth.scale - 1.0).abs(),
    }
}

/// Summary over many views.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseSummary {
    /// Views.
    pub n: usize,
    /// Share within 5 degrees and 5 cm.
    pub within_5deg_5cm: f32,
    /// Share within 10 degrees and 5 cm.
    pub within_10deg_5cm: f32,
    /// Median rotation error (degrees).
    pub median_rotation_deg: f32,
    /// Median translation error (m).
    pub median_translation_m: f32,
    /// Median relative scale error.
    pub median_scale_rel: f32,
}

fn median(mut v: Vec<f32>) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

impl PoseSummary {
    /// Of the errors `e`.
    pub fn of(e: &[PoseErrors]) -> Self {
        let n = e.len();
        let share = |f: &dyn Fn(&PoseErrors) -> bool| {
            if n == 0 { 0.0 } else { e.iter().filter(|x| f(x)).count() as f32 / n as f32 }
        };
        Self {
            n,
            within_5deg_5cm: share(&|x| x.within(5.0, 0.05)),
            within_10deg_5cm: share(&|x| x.within(10.0, 0.05)),
            median_rotation_deg: median(e.iter().map(|x| x.rotation_deg).collect()),
            median_translation_m: median(e.iter().map(|x| x.translation_m).collect()),
            median_scale_rel: median(e.iter().map(|x| x.scale_rel).collect()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn symmetric_error_ignores_yaw() {
        let a =
            ObjectPose { rotation: Matrix3::identity(), translation: Vector3::zeros(), scale: 0.2 };
        let yawed = Rotation3::from_axis_angle(&Vector3::z_axis(), 1.0).into_inner();
        let b =
            ObjectPose { rotation: yawed, translation: Vector3::new(0.03, 0.0, 0.04), scale: 0.21 };
        let s = pose_errors(&b, &a, true);
        assert!(s.rotation_deg < 1e-3 && (s.translation_m - 0.05).abs() < 1e-6);
        assert!((s.scale_rel - 0.05).abs() < 1e-5);
        let f = pose_errors(&b, &a, false);
        assert!((f.rotation_deg - 1f32.to_degrees()).abs() < 1e-2);
    }

    #[test]
    fn a_handle_counts_as_seen_from_a_share_and_a_count() {
        assert!(handle_seen(40, 4000));
        assert!(!handle_seen(39, 4000), "under 1% of the view");
        assert!(!handle_seen(9, 100), "a share but too few points");
        assert!(handle_seen(10, 100));
        assert!(!handle_seen(0, 0));
    }
}
