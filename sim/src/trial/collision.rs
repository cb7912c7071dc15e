//! The initial-collision check: does the opened gripper already overlap the object?
//!
//! The palm box and both finger boxes, at the trial's opening and pose, are tested against the
//! object's convex parts (what the physics collides with; a box wholly inside a part counts)
//! and against the triangles of its mesh (whose exact surface the parts approximate), with an
//! exact separating-axis test written here rather than parry's queries: parry 0.31's GJK
//! between a cuboid and a small shape depends on the argument order and reports false
//! overlaps (measured with a 1 mm triangle, and a 1.5 mm prism on it, 3.3 mm outside a
//! Franka finger box: `distance(triangle, box)` is 0 and `intersection_test(prism, box)` is
//! true, while the other order is right; composite queries hit thousands of such triangles
//! around a thin wall), which rejected nearly every rim grasp on mugs and bowls.

use rapier3d::math::{Pose, Vector};
use rapier3d::parry::query::PointQuery;
use rapier3d::parry::shape::{Cuboid, SharedShape, TriMesh};

use transgrasp_protocol::gripper::GripperGeometry;

use crate::SimError;
use crate::decompose::ConvexHull;
use crate::object::ObjectMesh;

/// Most probes [`overfill`] takes (every k-th vertex beyond that).
const OVERFILL_MAX_PROBES: usize = 20_000;

/// The gripper's boxes (palm, finger `-y`, finger `+y`) at `opening`, as poses in the object
/// frame and shapes.
pub(crate) fn gripper_boxes(
    gripper: &GripperGeometry,
    pose: &Pose,
    opening: f32,
) -> [(Pose, Cuboid); 3] {
    inflated_gripper_boxes(gripper, pose, opening, 0.0, 0.0)
}

/// [`gripper_boxes`] with each box grown by the farthest any of its points moves under a pose
/// perturbation of at most `translation` (m) and `rotation` (rad, about an axis through the
/// gripper origin): `translation + rotation * r`, `r` the distance from the origin to the box's
/// farthest corner (a rotation by `a` moves a point at distance `r` by `2 r sin(a/2) <= a r`).
/// Every perturbed box lies inside its grown box, so a gripper whose grown boxes are free is
/// free at every such pose.
pub(crate) fn inflated_gripper_boxes(
    gripper: &GripperGeometry,
    pose: &Pose,
    opening: f32,
    translation: f32,
    rotation: f32,
) -> [(Pose, Cuboid); 3] {
    let v = |a: [f32; 3]| Vector::new(a[0], a[1], a[2]);
    let grown = |centre: Vector, half: Vector| {
        let corner = centre.abs() + half;
        let margin = translation.max(0.0) + rotation.abs() * corner.length();
        (*pose * Pose::from_translation(centre), Cuboid::new(half + Vector::splat(margin)))
    };
    let finger = v(gripper.finger_half_extents);
    [
        grown(v(gripper.palm.center), v(gripper.palm.half_extents)),
        grown(v(gripper.finger_center(0, opening)), finger),
        grown(v(gripper.finger_center(1, opening)), finger),
    ]
}

/// A convex part prepared for exact box tests: its bounding box, triangles and face planes.
#[derive(Debug, Clone)]
pub(crate) struct HullTest {
    min: Vector,
    max: Vector,
    triangles: Vec<[Vector; 3]>,
    /// Outward face planes `(n, d)`: inside is `n . p <= d` for all.
    planes: Vec<(Vector, f32)>,
}

impl HullTest {
    pub(crate) fn new(hull: &ConvexHull) -> Option<Self> {
        let points: Vec<Vector> =
            hull.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect();
        let first = *points.first()?;
        let (min, max) = points.iter().fold((first, first), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
        let centre = points.iter().copied().sum::<Vector>() / points.len() as f32;
        let mut triangles = Vec::with_capacity(hull.triangles.len());
        let mut planes = Vec::with_capacity(hull.triangles.len());
        for t in &hull.triangles {
            let [a, b, c] = t.map(|k| points.get(k as usize).copied().unwrap_or(first));
            triangles.push([a, b, c]);
            let n = (b - a).cross(c - a);
            let len = n.length();
            if len > 0.0 {
                // Orient outwards, away from the centre of the vertices.
                let n = if n.dot(a - centre) < 0.0 { -n / len } else { n / len };
                planes.push((n, n.dot(a)));
            }
        }
        Some(Self { min, max, triangles, planes })
    }

    /// Whether `p` is inside the part (or on its boundary).
    fn contains(&self, p: Vector) -> bool {
        !(p.cmplt(self.min).any() || p.cmpgt(self.max).any())
            && self.planes.iter().all(|(n, d)| n.dot(p) <= *d)
    }

    /// Whether the box of half extents `h` at `box_pose` overlaps the part: one of its
    /// triangles cuts the box, or the box's centre is inside it (box wholly inside).
    fn overlaps_box(&self, box_pose: &Pose, h: Vector, aabb_min: Vector, aabb_max: Vector) -> bool {
        if self.max.cmplt(aabb_min).any() || self.min.cmpgt(aabb_max).any() {
            return false;
        }
        let centre = box_pose.translation;
        if self.planes.iter().all(|(n, d)| n.dot(centre) <= *d) {
            return true;
        }
        self.triangles
            .iter()
            .any(|t| box_overlaps_triangle(h, t.map(|v| box_pose.inverse_transform_point(v))))
    }
}

/// The share of the points `probe` outside the surface of `mesh` (one per vertex along its
/// area-weighted normal; at most [`OVERFILL_MAX_PROBES`], evenly spread over the vertex list)
/// that lie inside one of `parts`: 0 for a decomposition that fits, large where a part fills a
/// cavity or bridges a gap.
pub(crate) fn overfill(mesh: &ObjectMesh, parts: &[HullTest], probe: f32) -> f32 {
    let v = |a: [f32; 3]| Vector::new(a[0], a[1], a[2]);
    let mut normals = vec![Vector::ZERO; mesh.vertices.len()];
    for t in &mesh.triangles {
        let [a, b, c] =
            t.map(|k| mesh.vertices.get(k as usize).copied().map(v).unwrap_or_default());
        let n = (b - a).cross(c - a);
        for k in t {
            if let Some(slot) = normals.get_mut(*k as usize) {
                *slot += n;
            }
        }
    }
    let stride = mesh.vertices.len().div_ceil(OVERFILL_MAX_PROBES).max(1);
    let (mut probes, mut covered) = (0usize, 0usize);
    for (p, n) in mesh.vertices.iter().zip(&normals).step_by(stride) {
        let Some(n) = n.try_normalize() else { continue };
        probes += 1;
        let q = v(*p) + n * probe;
        if parts.iter().any(|part| part.contains(q)) {
            covered += 1;
        }
    }
    if probes == 0 { 0.0 } else { covered as f32 / probes as f32 }
}

/// Whether any gripper box at `opening` and `pose` overlaps the object: its convex parts (the
/// physics' collider; none when the mesh is) or its mesh (a triangle cuts the box, or the
/// box's centre is inside the oriented mesh).
pub(crate) fn gripper_overlaps(
    parts: &[HullTest],
    trimesh: &SharedShape,
    gripper: &GripperGeometry,
    pose: &Pose,
    opening: f32,
) -> Result<bool, SimError> {
    boxes_overlap(parts, trimesh, gripper_boxes(gripper, pose, opening))
}

/// Whether any of `boxes` overlaps the object (the test of [`gripper_overlaps`]).
pub(crate) fn boxes_overlap(
    parts: &[HullTest],
    trimesh: &SharedShape,
    boxes: impl IntoIterator<Item = (Pose, Cuboid)>,
) -> Result<bool, SimError> {
    let mesh = trimesh
        .as_trimesh()
        .ok_or(SimError::Unsupported("the object's mesh shape is not a triangle mesh"))?;
    for (box_pose, cuboid) in boxes {
        let aabb = cuboid.aabb(&box_pose);
        let (lo, hi) = (aabb.mins, aabb.maxs);
        if parts.iter().any(|p| p.overlaps_box(&box_pose, cuboid.half_extents, lo, hi))
            || box_overlaps_mesh(mesh, &box_pose, &cuboid)
            || (mesh.pseudo_normals().is_some()
                && mesh.project_local_point(box_pose.translation, true).is_inside)
        {
            return Ok(true);
        }
    }
    Ok(false)
}

/// Whether the box `cuboid` at `box_pose` overlaps a triangle of `mesh` (separating axes).
fn box_overlaps_mesh(mesh: &TriMesh, box_pose: &Pose, cuboid: &Cuboid) -> bool {
    let aabb = cuboid.aabb(box_pose);
    mesh.bvh().intersect_aabb(&aabb).any(|i| {
        let t = mesh.triangle(i);
        let local = [t.a, t.b, t.c].map(|v| box_pose.inverse_transform_point(v));
        box_overlaps_triangle(cuboid.half_extents, local)
    })
}

/// Whether the triangle `v` (in the box's frame) overlaps the box of half extents `h` centred
/// at the origin, with some positive depth: the 13 separating axes of Akenine-Moller (the box's
/// 3 face normals, the triangle's normal, and the 9 cross products of their edges). Touching
/// (zero depth along some axis) is not an overlap.
pub(crate) fn box_overlaps_triangle(h: Vector, v: [Vector; 3]) -> bool {
    let separated = |axis: Vector| {
        let r = h.x * axis.x.abs() + h.y * axis.y.abs() + h.z * axis.z.abs();
        let p = [v[0].dot(axis), v[1].dot(axis), v[2].dot(axis)];
        let lo = p[0].min(p[1]).min(p[2]);
        let hi = p[0].max(p[1]).max(p[2]);
        lo >= r || hi <= -r
    };
    let edges = [v[1] - v[0], v[2] - v[1], v[0] - v[2]];
    let axes = [Vector::X, Vector::Y, Vector::Z];
    if axes.iter().any(|&a| separated(a)) {
        return false;
    }
    let normal = edges[0].cross(edges[1]);
    if normal.length_squared() > 0.0 && separated(normal) {
        return false;
    }
    for a in axes {
        for e in edges {
            let axis = a.cross(e);
            // A zero cross product (edge along a box axis) is no axis: the face tests cover it.
            if axis.length_squared() > 1e-20 && separated(axis) {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f32, y: f32, z: f32) -> Vector {
        Vector::new(x, y, z)
    }

    #[test]
    fn a_small_triangle_beside_a_finger_box_does_not_overlap_it() {
        // The case parry's GJK gets wrong: a 1 mm triangle 3.3 mm outside a finger box.
        let h = v(0.011, 0.01, 0.023);
        let t = [
            v(0.008697168, 0.013122473, 0.015021565),
            v(0.008213658, 0.013264106, 0.016173402),
            v(0.008219676, 0.013065971, 0.015047154),
        ];
        assert!(!box_overlaps_triangle(h, t));
        // Moved 3.2 mm towards the box, it cuts the face.
        let moved = t.map(|p| p - v(0.0, 0.0032, 0.0));
        assert!(box_overlaps_triangle(h, moved));
    }

    #[test]
    fn separating_axes_cover_faces_edges_and_the_triangle_plane() {
        let h = v(1.0, 1.0, 1.0);
        // Wholly inside.
        assert!(box_overlaps_triangle(h, [v(0.1, 0.0, 0.0), v(0.0, 0.1, 0.0), v(0.0, 0.0, 0.1)]));
        // A large triangle whose plane cuts the box though no vertex is inside.
        assert!(box_overlaps_triangle(
            h,
            [v(-5.0, -5.0, 0.5), v(5.0, -5.0, 0.5), v(0.0, 5.0, 0.5)]
        ));
        // Its plane beyond the top face.
        assert!(!box_overlaps_triangle(
            h,
            [v(-5.0, -5.0, 1.5), v(5.0, -5.0, 1.5), v(0.0, 5.0, 1.5)]
        ));
        // Beside a vertical edge of the box: every face slab overlaps the triangle's extent, and
        // its plane x + y = 2.2 separates it.
        let t = [v(2.2, 0.0, -3.0), v(0.0, 2.2, -3.0), v(1.1, 1.1, 3.0)];
        assert!(!box_overlaps_triangle(h, t));
        let closer = t.map(|p| p - v(0.3, 0.3, 0.0));
        assert!(box_overlaps_triangle(h, closer));
        // Touching a face is not an overlap.
        assert!(!box_overlaps_triangle(h, [v(1.0, 0.0, 0.0), v(2.0, 0.5, 0.0), v(2.0, -0.5, 0.0)]));
    }
}
