//! Backing a grasp's palm off the object.
//!
//! A grasp keeps the depth `d` (contact line to gripper origin) it came with; on an object
//! wider or longer than the one it was made for, the palm beyond the contact line starts inside
//! it, and the refinement, which moves a grasp by millimetres, does not move it out (its
//! `L_collision` is a mean over 150 gripper points, of which the palm is one face). Measured on
//! the generated bottles: 24% of the transferred grasps started with the palm in the bottle
//! before the transfer backed them off, and the refinement put 4% back in. [`clear_palm`]
//! moves the gripper back along its approach (a larger `d`: the contacts further out along the
//! fingers) until the palm's face towards the fingers clears the field by a margin. The host
//! runs it after the transfer; the refinement runs it after its last step on palms nearer the
//! object than a trigger ([`clear_palm_within`], [`crate::refine::RefineConfig::palm_trigger`]).

use transgrasp_protocol::gripper::GripperGeometry;

use crate::Vec3;
use crate::bounds::KnownDistances;
use crate::grasp::GraspPoints;
use crate::sdf::Sdf;

/// Samples of the palm's face across its x and y extents.
pub const FACE_SAMPLES: (usize, usize) = (7, 11);
/// `FACE_SAMPLES.0 x FACE_SAMPLES.1`.
pub const FACE_POINTS: usize = FACE_SAMPLES.0 * FACE_SAMPLES.1;
/// Rounds of the depth correction (each moves by the clearance still missing).
pub const ROUNDS: usize = 3;
/// The Lipschitz bound by which a later round skips the face points an earlier one measured
/// far enough away: a point at distance `s` is still at least `s - 2 m` away after the face
/// moved by `m` (the refinement's culling constant, [`crate::refine::Culling::DEFAULT`]: a
/// learned field's gradient norm may exceed 1). Exact where the bound holds; the rounds after
/// the first then measure only the few points near the object.
pub const FACE_LIPSCHITZ: f32 = 2.0;
/// Known distances [`clear_palm_known`] keeps (the refinement's gripper points); beyond them
/// the rest are ignored (they only spare queries).
const MAX_KNOWN: usize = crate::gripper_points::MAX_GRIPPER_POINTS;
/// Farthest along the fingers the contacts may move, as a fraction of the finger length from
/// its base (labels lie within 0.2-0.8).
pub const MAX_DEPTH_FRACTION: f32 = 0.85;

/// The points of the palm's face towards the fingers (gripper frame) that [`clear_palm`]
/// measures: [`FACE_SAMPLES`] across its extents.
pub fn palm_face(gripper: &GripperGeometry) -> [Vec3; FACE_POINTS] {
    let [hx, hy, _] = gripper.palm.half_extents;
    let face_z = face_z(gripper);
    let (nx, ny) = FACE_SAMPLES;
    let mut face = [Vec3::zeros(); FACE_POINTS];
    for (k, f) in face.iter_mut().enumerate() {
        let u = (k / ny) as f32 / (nx - 1) as f32 * 2.0 - 1.0;
        let w = (k % ny) as f32 / (ny - 1) as f32 * 2.0 - 1.0;
        *f = Vec3::new(u * hx, w * hy, face_z);
    }
    face
}

/// Moves `grasp` back along its approach until the palm's face towards the fingers is at least
/// `clearance` (m) outside `sdf` (a field in metres, in the grasp's frame), or the contacts
/// reach [`MAX_DEPTH_FRACTION`] of the fingers. Returns whether the depth changed. A
/// non-positive or non-finite clearance, a degenerate grasp or a non-finite field leave the
/// grasp as it is. No allocation; never panics.
pub fn clear_palm<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    grasp: &mut GraspPoints,
    clearance: f32,
) -> bool {
    clear_palm_within(sdf, gripper, grasp, clearance, clearance)
}

/// [`clear_palm`] for grasps whose palm face comes nearer than `trigger` (m) only: a palm
/// farther than that stays where it is, one nearer is backed off to `clearance`. A trigger of 0
/// moves only palms that start inside the field.
pub fn clear_palm_within<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    grasp: &mut GraspPoints,
    trigger: f32,
    clearance: f32,
) -> bool {
    clear_palm_known(sdf, gripper, grasp, trigger, clearance, &[], &[])
}

/// [`clear_palm_within`] given distances the caller has already measured: `sdf` is
/// `known_distances[i]` at `known_points[i]` (same frame; NaN: not known). By the
/// [`FACE_LIPSCHITZ`] bound a face point within `(s - trigger) / FACE_LIPSCHITZ` of a point
/// measured `s` away is clear of the trigger, so the first round measures only the face points
/// no known point clears: the same depth as [`clear_palm_within`] wherever the bound holds,
/// from fewer queries (the refinement passes its gripper points' last distances, most of
/// which lie on the palm and the finger bases around the face).
pub fn clear_palm_known<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    grasp: &mut GraspPoints,
    trigger: f32,
    clearance: f32,
    known_points: &[Vec3],
    known_distances: &[f32],
) -> bool {
    if !(clearance.is_finite() && clearance > 0.0 && trigger.is_finite() && trigger <= clearance) {
        return false;
    }
    let face = palm_face(gripper);
    let max_depth = gripper.finger_base_z + MAX_DEPTH_FRACTION * gripper.finger_length();
    let start = grasp.depth;
    // Each face point's distance at the last round (a lower bound once it is skipped).
    let mut distance = [f32::NEG_INFINITY; FACE_POINTS];
    // The points measured this round, compacted: their index and where they are.
    let mut which = [0usize; FACE_POINTS];
    let mut world = [Vec3::zeros(); FACE_POINTS];
    let mut measured = [0.0f32; FACE_POINTS];
    let known = near_face(gripper, grasp, known_points, known_distances, trigger);
    let mut moved = 0.0f32;
    for round in 0..ROUNDS {
        let Ok(pose) = grasp.to_pose() else { break };
        let limit = if round == 0 { trigger } else { clearance };
        // The face moved `moved` along the approach since the last round: a point that was
        // farther than `limit + FACE_LIPSCHITZ * moved` is still clear of `limit`.
        let mut n = 0;
        for (k, (q, d)) in face.iter().zip(distance.iter_mut()).enumerate() {
            *d -= FACE_LIPSCHITZ * moved;
            let p = pose.transform_point(q);
            if round == 0 && known.proves(&p) {
                // At least `limit` away: a lower bound, like a measured distance.
                *d = limit;
            }
            // Measured unless proven clear (NEG_INFINITY: not yet measured; NaN: never here).
            let clear = *d >= limit;
            if !clear && let (Some(w), Some(i)) = (world.get_mut(n), which.get_mut(n)) {
                (*w, *i) = (p, k);
                n += 1;
            }
        }
        let (Some(pts), Some(out)) = (world.get(..n), measured.get_mut(..n)) else { break };
        sdf.distance_batch(pts, out);
        for (&k, &v) in which.iter().zip(out.iter()) {
            if let Some(d) = distance.get_mut(k) {
                *d = v;
            }
        }
        // The nearest measured point (infinite when none was: all are clear); the skipped
        // ones are all at least `limit` away.
        let nearest = out.iter().fold(f32::INFINITY, |m, &v| m.min(v));
        if !nearest.is_finite() || nearest >= limit || grasp.depth >= max_depth {
            break;
        }
        let depth = (grasp.depth + clearance - nearest).min(max_depth);
        moved = depth - grasp.depth;
        grasp.depth = depth;
    }
    grasp.depth != start
}

/// The height of the palm's face towards the fingers (gripper frame).
fn face_z(gripper: &GripperGeometry) -> f32 {
    let [_, _, centre_z] = gripper.palm.center;
    let [_, _, hz] = gripper.palm.half_extents;
    centre_z + hz
}

/// The known pairs that can prove some point of the palm's face (at `grasp`'s pose) clear of
/// `trigger`: those whose reach `(s - trigger) / FACE_LIPSCHITZ` comes within the face
/// rectangle (a relative slack of 1e-3 keeps rounding from dropping one at the edge), in
/// their order. The face's proof search then scans a few dozen pairs, not all 150.
fn near_face(
    gripper: &GripperGeometry,
    grasp: &GraspPoints,
    points: &[Vec3],
    distances: &[f32],
    trigger: f32,
) -> KnownDistances<MAX_KNOWN> {
    let mut known = KnownDistances::new(trigger, FACE_LIPSCHITZ);
    let Ok(pose) = grasp.to_pose() else { return known };
    let [hx, hy, _] = gripper.palm.half_extents;
    let face_z = face_z(gripper);
    for (q, &s) in points.iter().zip(distances) {
        let reach = (s - trigger) / FACE_LIPSCHITZ;
        // NaN and non-positive reaches prove nothing.
        if reach.is_nan() || reach <= 0.0 {
            continue;
        }
        let g = pose.inverse_transform_point(q);
        let (ex, ey, ez) = ((g.x.abs() - hx).max(0.0), (g.y.abs() - hy).max(0.0), g.z - face_z);
        if ex * ex + ey * ey + ez * ez <= reach * reach * 1.001 {
            known.push(q, s);
        }
    }
    known
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::Cylinder;

    /// A grasp across a vertical cylinder of radius `r` at mid height, approaching along +x,
    /// the contact line `depth` from the gripper origin.
    fn across(r: f32, depth: f32) -> GraspPoints {
        GraspPoints {
            p1: Vec3::new(0.0, -r, 0.0),
            p2: Vec3::new(0.0, r, 0.0),
            depth,
            approach: Vec3::new(1.0, 0.0, 0.0),
        }
    }

    fn palm_face_x(gripper: &GripperGeometry, g: &GraspPoints) -> f32 {
        // The approach is +x: the palm face sits `depth - face_z` before the contact line.
        let [_, _, cz] = gripper.palm.center;
        let [_, _, hz] = gripper.palm.half_extents;
        -(g.depth - (cz + hz))
    }

    #[test]
    fn the_palm_is_backed_off_a_wide_cylinder_until_it_clears_it() {
        let kg2 = GripperGeometry::JACO2_2F;
        let cyl =
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.04, half_height: 0.1 };
        // Contacts at the finger base: the palm face is inside the 4 cm cylinder.
        let mut g = across(0.04, kg2.finger_base_z + 0.002);
        assert!(palm_face_x(&kg2, &g) > -0.04, "the test must start with the palm inside");
        assert!(clear_palm(&cyl, &kg2, &mut g, 0.005));
        // The face now clears the cylinder's side (x = -0.04) by the clearance.
        let face = palm_face_x(&kg2, &g);
        assert!((-0.0455..=-0.0449).contains(&face), "{face}");
        // Already clear: nothing moves.
        let before = g;
        assert!(!clear_palm(&cyl, &kg2, &mut g, 0.005));
        assert_eq!(g, before);
    }

    #[test]
    fn a_trigger_of_zero_moves_only_a_palm_inside_the_object() {
        let kg2 = GripperGeometry::JACO2_2F;
        let cyl =
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.04, half_height: 0.1 };
        let [_, _, cz] = kg2.palm.center;
        let [_, _, hz] = kg2.palm.half_extents;
        // The palm face 2 mm outside the cylinder: near, but not inside.
        let mut near = across(0.04, cz + hz + 0.042);
        let before = near;
        assert!(!clear_palm_within(&cyl, &kg2, &mut near, 0.0, 0.005));
        assert_eq!(near, before);
        assert!(clear_palm(&cyl, &kg2, &mut near, 0.005), "the plain back-off moves it");
        // 2 mm inside: backed off to the full clearance.
        let mut inside = across(0.04, cz + hz + 0.038);
        assert!(clear_palm_within(&cyl, &kg2, &mut inside, 0.0, 0.005));
        let face = palm_face_x(&kg2, &inside);
        assert!((-0.0455..=-0.0449).contains(&face), "{face}");
    }

    #[test]
    fn the_contacts_stay_on_the_fingers_and_bad_inputs_change_nothing() {
        let kg2 = GripperGeometry::JACO2_2F;
        // A cylinder far wider than the fingers are long: the depth stops at the limit.
        let wide =
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.5, half_height: 0.1 };
        let mut g = across(0.5, kg2.finger_base_z);
        assert!(clear_palm(&wide, &kg2, &mut g, 0.005));
        let limit = kg2.finger_base_z + MAX_DEPTH_FRACTION * kg2.finger_length();
        assert!((g.depth - limit).abs() < 1e-6, "{} vs {limit}", g.depth);
        for clearance in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let mut g = across(0.04, kg2.finger_base_z);
            let before = g;
            assert!(!clear_palm(&wide, &kg2, &mut g, clearance));
            assert_eq!(g, before);
        }
        let mut degenerate = GraspPoints { p2: Vec3::new(0.0, -0.04, 0.0), ..across(0.04, 0.1) };
        let before = degenerate;
        assert!(!clear_palm(&wide, &kg2, &mut degenerate, 0.005));
        assert_eq!(degenerate, before);
    }

    /// The back-off measuring every face point in every round; returns the points measured.
    fn every_point_every_round<S: Sdf>(
        sdf: &S,
        gripper: &GripperGeometry,
        grasp: &mut GraspPoints,
        trigger: f32,
        clearance: f32,
    ) -> usize {
        let mut measured = 0;
        let face = palm_face(gripper);
        let max_depth = gripper.finger_base_z + MAX_DEPTH_FRACTION * gripper.finger_length();
        for round in 0..ROUNDS {
            let pose = grasp.to_pose().unwrap();
            measured += FACE_POINTS;
            let nearest = face
                .iter()
                .map(|q| sdf.distance(&pose.transform_point(q)))
                .fold(f32::INFINITY, f32::min);
            let limit = if round == 0 { trigger } else { clearance };
            if nearest >= limit || grasp.depth >= max_depth {
                break;
            }
            grasp.depth = (grasp.depth + clearance - nearest).min(max_depth);
        }
        measured
    }

    #[test]
    fn later_rounds_measure_only_the_points_near_the_object_and_end_where_all_would() {
        let kg2 = GripperGeometry::JACO2_2F;
        // A cylinder seen at a slant, so that the face's points are at many distances.
        let cyl = Cylinder {
            center: Vec3::zeros(),
            axis: Vec3::new(0.3, 0.0, 1.0).normalize(),
            radius: 0.04,
            half_height: 0.1,
        };
        let (mut all, mut bounded) = (0, 0);
        for (k, (depth, tilt)) in
            [(0.0, 0.0), (0.004, 0.3), (0.012, -0.5), (0.02, 0.8), (-0.01, 0.2)].iter().enumerate()
        {
            let mut g = across(0.04, kg2.finger_base_z + depth);
            g.approach = Vec3::new(1.0, 0.0, *tilt).normalize();
            let mut reference = g;
            all += every_point_every_round(&cyl, &kg2, &mut reference, 0.005, 0.005);
            let counting = crate::sdf::Counting::new(&cyl);
            let moved = clear_palm(&counting, &kg2, &mut g, 0.005);
            assert_eq!(g, reference, "case {k}");
            assert_eq!(moved, reference.depth != kg2.finger_base_z + depth, "case {k}");
            bounded += counting.points();
        }
        assert!(bounded < all, "the later rounds measured {bounded} points, every point {all}");
    }

    #[test]
    fn known_distances_spare_the_face_queries_and_give_the_same_depth() {
        use crate::gripper_points::{GripperPoints, MAX_GRIPPER_POINTS, PointCounts};
        let kg2 = GripperGeometry::JACO2_2F;
        let cyl =
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.04, half_height: 0.1 };
        let sampled =
            GripperPoints::<MAX_GRIPPER_POINTS>::sample(&kg2, 0.09, PointCounts::PAPER, 3).unwrap();
        // A palm far from the cylinder, one near it, one inside it, one tilted; the known
        // distances are the refinement's: its gripper points posed at the grasp.
        let [_, _, cz] = kg2.palm.center;
        let [_, _, hz] = kg2.palm.half_extents;
        let cases = [(0.07, 0.0), (0.043, 0.0), (0.03, 0.0), (0.06, 0.4)];
        let mut spared = 0;
        for (n, &(gap, tilt)) in cases.iter().enumerate() {
            let mut g = across(0.04, cz + hz + gap);
            g.approach = Vec3::new(1.0, 0.0, tilt).normalize();
            let pose = g.to_pose().unwrap();
            let points: std::vec::Vec<Vec3> =
                sampled.points().iter().map(|q| pose.transform_point(q)).collect();
            let distances: std::vec::Vec<f32> = points.iter().map(|p| cyl.distance(p)).collect();
            let mut reference = g;
            let plain = crate::sdf::Counting::new(&cyl);
            let moved_plain = clear_palm(&plain, &kg2, &mut reference, 0.005);
            let known = crate::sdf::Counting::new(&cyl);
            let moved = clear_palm_known(&known, &kg2, &mut g, 0.005, 0.005, &points, &distances);
            assert_eq!((g, moved), (reference, moved_plain), "case {n}");
            assert!(known.points() <= plain.points(), "case {n}");
            spared += plain.points() - known.points();
        }
        assert!(spared > 0);
        // A face measured already (here: its own points) needs no query at all.
        let mut far = across(0.04, cz + hz + 0.07);
        let pose = far.to_pose().unwrap();
        let points: std::vec::Vec<Vec3> =
            palm_face(&kg2).iter().map(|q| pose.transform_point(q)).collect();
        let distances: std::vec::Vec<f32> = points.iter().map(|p| cyl.distance(p)).collect();
        let counting = crate::sdf::Counting::new(&cyl);
        assert!(!clear_palm_known(&counting, &kg2, &mut far, 0.005, 0.005, &points, &distances));
        assert_eq!(counting.points(), 0);
        // Unknown (NaN) distances prove nothing.
        let nan = std::vec![f32::NAN; points.len()];
        let counting = crate::sdf::Counting::new(&cyl);
        clear_palm_known(&counting, &kg2, &mut far, 0.005, 0.005, &points, &nan);
        assert_eq!(counting.points(), FACE_POINTS);
    }
}
