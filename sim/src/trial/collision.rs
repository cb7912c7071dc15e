//! The initial-collision check: does the opened gripper already overlap the object?
//!
//! The palm box and both finger boxes, at the trial's opening and pose, are tested with parry
//! against the object's convex decomposition (what the physics collides with; it also
//! catches a box wholly inside the object) and against its mesh (whose exact surface the
//! decomposition approximates).

use rapier3d::math::{Pose, Vector};
use rapier3d::parry::query::intersection_test;
use rapier3d::parry::shape::{Cuboid, Shape, SharedShape};

use transgrasp_protocol::gripper::GripperGeometry;

use crate::SimError;

/// The gripper's boxes (palm, finger `-y`, finger `+y`) at `opening`, as poses in the object
/// frame and shapes.
pub(crate) fn gripper_boxes(
    gripper: &GripperGeometry,
    pose: &Pose,
    opening: f32,
) -> [(Pose, Cuboid); 3] {
    let v = |a: [f32; 3]| Vector::new(a[0], a[1], a[2]);
    let finger = Cuboid::new(v(gripper.finger_half_extents));
    [
        (
            *pose * Pose::from_translation(v(gripper.palm.center)),
            Cuboid::new(v(gripper.palm.half_extents)),
        ),
        (*pose * Pose::from_translation(v(gripper.finger_center(0, opening))), finger),
        (*pose * Pose::from_translation(v(gripper.finger_center(1, opening))), finger),
    ]
}

/// Whether any gripper box at `opening` and `pose` overlaps the object.
pub(crate) fn gripper_overlaps(
    compound: &SharedShape,
    trimesh: &SharedShape,
    gripper: &GripperGeometry,
    pose: &Pose,
    opening: f32,
) -> Result<bool, SimError> {
    for (box_pose, cuboid) in gripper_boxes(gripper, pose, opening) {
        for object in [compound, trimesh] {
            let shape: &dyn Shape = &**object;
            let hit = intersection_test(&box_pose, &cuboid, &Pose::IDENTITY, shape)
                .map_err(|_| SimError::Unsupported("parry cannot test a box against this shape"))?;
            if hit.intersecting {
                return Ok(true);
            }
        }
    }
    Ok(false)
}
