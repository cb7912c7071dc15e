//! Scene awareness (beyond the paper, which ignores the table): a grasp is rejected when a
//! point of its gripper (palm and fingers, opened to the grasp width plus a margin) goes below
//! the table plane, or comes within a radius of an observed point that is not the object
//! (clutter: points of the cloud far from the fitted object surface, and off the table).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;
use transgrasp_onboard::Vec3;
use transgrasp_onboard::grasp::{GraspPoints, GraspPose};
use transgrasp_onboard::gripper_points::{GripperPoints, MAX_GRIPPER_POINTS, PointCounts};
use transgrasp_onboard::sdf::Sdf;
use transgrasp_onboard::shapes::Cuboid;
use transgrasp_protocol::gripper::GripperGeometry;

use super::ObjectPose;
use super::plane::Plane;

/// What the scene check decided.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum SceneVerdict {
    /// No conflict.
    Clear,
    /// A gripper point is this far (m) below the table.
    BelowTable(f32),
    /// A gripper point is this close (m) to a non-object point.
    HitsClutter(f32),
    /// An observed object point lies this deep (m) inside the opened gripper's palm or a
    /// finger: the reconstruction put the object elsewhere, the camera saw it there.
    HitsObject(f32),
}

/// The scene around the object, camera frame.
pub struct SceneCheck {
    table: Option<Plane>,
    clutter: Option<ImmutableKdTree<f32, 3>>,
    /// A gripper point may be this far below the table plane before the grasp is rejected (m).
    pub table_clearance: f32,
    /// A gripper point closer than this to a clutter point rejects the grasp (m).
    pub clutter_radius: f32,
    /// Finger opening margin over the grasp width (m).
    pub opening_margin: f32,
    /// Gripper points sampled.
    pub counts: PointCounts,
    /// Observed object points (camera frame; at most [`MAX_OBJECT_POINTS`], evenly strided).
    object: Vec<Vec3>,
    /// An observed object point deeper than this inside a gripper box rejects the grasp (m):
    /// the depth noise of the view's surface points.
    pub object_margin: f32,
}

/// Observed object points [`SceneCheck::with_object`] keeps (evenly strided): about 1 ms for
/// 100 grasps.
pub const MAX_OBJECT_POINTS: usize = 1024;

impl std::fmt::Debug for SceneCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneCheck")
            .field("table", &self.table)
            .field("clutter", &self.clutter.is_some())
            .field("object_points", &self.object.len())
            .finish()
    }
}

impl SceneCheck {
    /// A check against an optional `table` and `clutter` points (camera frame).
    pub fn new(table: Option<Plane>, clutter: &[[f32; 3]]) -> Self {
        let clutter = if clutter.is_empty() {
            None
        } else {
            ImmutableKdTree::<f32, 3>::new_from_slice(clutter).ok()
        };
        Self {
            table,
            clutter,
            table_clearance: 0.002,
            clutter_radius: 0.005,
            opening_margin: 0.01,
            counts: PointCounts::PAPER,
            object: Vec::new(),
            object_margin: 0.002,
        }
    }

    /// Also rejects grasps whose opened gripper holds observed object points (camera frame;
    /// non-finite points are skipped, at most [`MAX_OBJECT_POINTS`] kept, evenly strided).
    pub fn with_object(mut self, points: &[[f32; 3]]) -> Self {
        let finite: Vec<Vec3> = points
            .iter()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .map(|p| Vec3::new(p[0], p[1], p[2]))
            .collect();
        let stride = finite.len().div_ceil(MAX_OBJECT_POINTS).max(1);
        self.object = finite.into_iter().step_by(stride).collect();
        self
    }

    /// True when there is nothing to check against.
    pub fn is_empty(&self) -> bool {
        self.table.is_none() && self.clutter.is_none() && self.object.is_empty()
    }

    /// How deep (m) the deepest observed object point lies inside the palm or a finger of the
    /// gripper at `pose` opened to `opening` (0 when none is inside).
    fn object_depth(&self, pose: &GraspPose, gripper: &GripperGeometry, opening: f32) -> f32 {
        use transgrasp_protocol::gripper::{BoxShape, Finger};
        let cuboid =
            |b: BoxShape| Cuboid { center: b.center.into(), half_extents: b.half_extents.into() };
        let boxes = [
            cuboid(gripper.palm),
            cuboid(gripper.finger_box(Finger::Negative, opening)),
            cuboid(gripper.finger_box(Finger::Positive, opening)),
        ];
        let rt = pose.rotation.transpose();
        let mut deepest = 0.0f32;
        for p in &self.object {
            let q = rt * (p - pose.translation);
            for b in &boxes {
                deepest = deepest.max(-b.distance(&q));
            }
        }
        deepest
    }

    /// Checks a camera-frame gripper pose.
    pub fn check(&self, pose: &GraspPose, gripper: &GripperGeometry) -> SceneVerdict {
        if self.is_empty() {
            return SceneVerdict::Clear;
        }
        let opening = gripper
            .clamp_opening(pose.width + self.opening_margin)
            .max(gripper.approach_opening(pose.width));
        let Ok(points) =
            GripperPoints::<MAX_GRIPPER_POINTS>::sample(gripper, opening, self.counts, 0)
        else {
            return SceneVerdict::Clear;
        };
        let mut worst_table = 0.0f32;
        let mut nearest = f32::INFINITY;
        for q in points.points() {
            let p = pose.transform_point(q);
            if let Some(t) = &self.table {
                let d = t.distance(&Vector3::new(p.x, p.y, p.z));
                worst_table = worst_table.min(d);
            }
            if let Some(tree) = &self.clutter {
                let r =
                    tree.query(&[p.x, p.y, p.z]).nearest_one::<SquaredEuclidean<f32>>().execute();
                nearest = nearest.min(r.distance.sqrt());
            }
        }
        if worst_table < -self.table_clearance {
            return SceneVerdict::BelowTable(-worst_table);
        }
        if nearest < self.clutter_radius {
            return SceneVerdict::HitsClutter(nearest);
        }
        // Only for grasps the table and the clutter let through.
        let inside = self.object_depth(pose, gripper, opening);
        if inside > self.object_margin {
            SceneVerdict::HitsObject(inside)
        } else {
            SceneVerdict::Clear
        }
    }
}

/// An object-frame grasp (m) in the camera frame under `pose`.
pub fn grasp_to_camera(g: &GraspPoints, pose: &ObjectPose) -> GraspPoints {
    let r = pose.rotation;
    let t = pose.translation;
    let map = |p: &Vec3| r * p + t;
    GraspPoints { p1: map(&g.p1), p2: map(&g.p2), depth: g.depth, approach: r * g.approach }
}

/// A camera-frame grasp in the object frame (m) under `pose`.
pub fn grasp_to_object(g: &GraspPoints, pose: &ObjectPose) -> GraspPoints {
    let rt = pose.rotation.transpose();
    let t = pose.translation;
    let map = |p: &Vec3| rt * (p - t);
    GraspPoints { p1: map(&g.p1), p2: map(&g.p2), depth: g.depth, approach: rt * g.approach }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gripper_through_the_table_is_rejected_and_one_above_is_not() {
        // Table y = 0.1 (camera y down), normal up (-y).
        let table = Plane { normal: Vector3::new(0.0, -1.0, 0.0), offset: 0.1 };
        let check = SceneCheck::new(Some(table), &[]);
        let gripper = GripperGeometry::FRANKA;
        // Approach straight down (+y) with the contacts 1 cm above the table: the fingertips
        // (beyond the contact line) go through it.
        let low = GraspPoints {
            p1: Vec3::new(-0.03, 0.09, 0.8),
            p2: Vec3::new(0.03, 0.09, 0.8),
            depth: 0.5 * (gripper.finger_base_z + gripper.finger_tip_z),
            approach: Vec3::new(0.0, 1.0, 0.0),
        };
        assert!(matches!(
            check.check(&low.to_pose().unwrap(), &gripper),
            SceneVerdict::BelowTable(_)
        ));
        let high =
            GraspPoints { p1: Vec3::new(-0.03, 0.0, 0.8), p2: Vec3::new(0.03, 0.0, 0.8), ..low };
        assert_eq!(check.check(&high.to_pose().unwrap(), &gripper), SceneVerdict::Clear);
        // Clutter filling a 16 cm cube around the grasp on a 4 mm grid: every gripper point
        // is within half a cell diagonal (3.5 mm) of one.
        let mut grid = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                for k in 0..40 {
                    let c = |n: i32| -0.08 + 0.004 * n as f32;
                    grid.push([c(i), c(j), 0.8 + c(k)]);
                }
            }
        }
        let clutter = SceneCheck::new(None, &grid);
        assert!(matches!(
            clutter.check(&high.to_pose().unwrap(), &gripper),
            SceneVerdict::HitsClutter(_)
        ));
    }

    #[test]
    fn observed_object_points_inside_the_open_gripper_reject_it_and_the_grasped_part_does_not() {
        let gripper = GripperGeometry::FRANKA;
        let grasp = GraspPoints {
            p1: Vec3::new(-0.03, 0.0, 0.8),
            p2: Vec3::new(0.03, 0.0, 0.8),
            depth: 0.5 * (gripper.finger_base_z + gripper.finger_tip_z),
            approach: Vec3::new(0.0, 1.0, 0.0),
        };
        let pose = grasp.to_pose().unwrap();
        // The part being grasped, between the pads (and its contacts, within the margin).
        let between: Vec<[f32; 3]> =
            (-6..=6).map(|k| [0.005 * k as f32, 0.0, 0.8 + 0.002 * k as f32]).collect();
        let check = SceneCheck::new(None, &[]).with_object(&between);
        assert!(!check.is_empty());
        assert_eq!(check.check(&pose, &gripper), SceneVerdict::Clear);
        // A wall the reconstruction missed, through the middle of the +y finger.
        let opening = gripper
            .clamp_opening(pose.width + check.opening_margin)
            .max(gripper.approach_opening(pose.width));
        let [x, y, z] =
            gripper.finger_box(transgrasp_protocol::gripper::Finger::Positive, opening).center;
        let inside = pose.transform_point(&Vec3::new(x, y, z));
        let mut seen = between.clone();
        seen.push([inside.x, inside.y, inside.z]);
        let check = SceneCheck::new(None, &[]).with_object(&seen);
        assert!(matches!(check.check(&pose, &gripper), SceneVerdict::HitsObject(d) if d > 0.002));
        // Non-finite points are ignored, not a rejection.
        let check = SceneCheck::new(None, &[]).with_object(&[[f32::NAN, 0.0, 0.8]]);
        assert!(check.is_empty());
    }
}
