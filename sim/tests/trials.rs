//! Physics grasp trials on analytic objects: what must hold, what must fail, determinism.

use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::trial::OVERFILL_LIMIT;
use transgrasp_sim::trial::{LiftShakeProtocol, ReferenceProtocol, ShakeKind, ShakeMotion};
use transgrasp_sim::{
    DecompositionCache, GraspPose, ObjectCollider, ObjectMesh, PreparedObject, Protocol,
    TrialReason, TrialSettings, VhacdSettings, run_batch, run_trial,
};

/// Distance from the gripper origin to the object's centre along the approach axis (m): the
/// Franka fingers span z = 0.066..0.112, so the object's centre sits near their middle while
/// the palm (top face z = 0.066) stays clear of a 25-30 mm half-width object.
const GRASP_DEPTH: f32 = 0.1;
/// A held object under the reference load barely moves (m).
const HELD_DISPLACEMENT: f32 = 0.01;
/// Grip force once closed is the gripper's force limit, within the solver's accuracy (N).
const GRIP_FORCE_TOLERANCE: f32 = 0.15;
/// The stiff contacts keep the fingers within this of the surface (m).
const MAX_PENETRATION: f32 = 2e-3;

fn prepare(mesh: ObjectMesh) -> PreparedObject {
    PreparedObject::new(mesh, &VhacdSettings::default(), &DecompositionCache::in_memory()).unwrap()
}

fn box_object() -> PreparedObject {
    prepare(ObjectMesh::cuboid([0.025, 0.025, 0.05]))
}

fn cylinder_object() -> PreparedObject {
    prepare(ObjectMesh::cylinder(0.03, 0.05, 32))
}

/// A horizontal grasp approaching the object centre along `-x`, closing along y.
fn side_grasp(width: f32, offset: [f32; 3]) -> GraspPose {
    let z = [-1.0, 0.0, 0.0];
    let y = [0.0, 1.0, 0.0];
    let x = [0.0, 0.0, 1.0]; // y x z
    GraspPose::from_axes(x, y, z, [GRASP_DEPTH + offset[0], offset[1], offset[2]], width)
}

fn short_reference() -> Protocol {
    // The load test, shortened to 2 s (the early exit would end most holds after 1.5 s anyway).
    Protocol::Reference(ReferenceProtocol { load_duration_s: 2.0, ..ReferenceProtocol::default() })
}

#[test]
fn centred_antipodal_grasp_on_a_box_holds() {
    let object = box_object();
    let gripper = GripperGeometry::FRANKA;
    let out = run_trial(
        &object,
        &gripper,
        &side_grasp(0.05, [0.0; 3]),
        &Protocol::reference(),
        &TrialSettings::default(),
        1,
    )
    .unwrap();
    assert_eq!(out.reason, TrialReason::Held, "{out:?}");
    assert!(out.success);
    assert!(out.displacement_m < HELD_DISPLACEMENT, "{out:?}");
    assert_eq!(out.contact.touching_after_close, [true, true]);
    assert!(out.contact.max_penetration_m < MAX_PENETRATION, "{out:?}");
    for force in out.contact.grip_force_n {
        assert!(
            (force - gripper.max_force).abs() < GRIP_FORCE_TOLERANCE * gripper.max_force,
            "{out:?}"
        );
    }
    // The opening closed onto the box's 50 mm.
    assert!((out.contact.closed_opening_m - 0.05).abs() < MAX_PENETRATION * 2.0, "{out:?}");
}

#[test]
fn centred_antipodal_grasp_on_a_cylinder_holds_without_early_exit() {
    let object = cylinder_object();
    let settings = TrialSettings { early_exit: false, ..TrialSettings::default() };
    let out = run_trial(
        &object,
        &GripperGeometry::FRANKA,
        &side_grasp(0.06, [0.0; 3]),
        &short_reference(),
        &settings,
        2,
    )
    .unwrap();
    assert_eq!(out.reason, TrialReason::Held, "{out:?}");
    assert!(!out.ended_early);
    assert!(out.displacement_m < HELD_DISPLACEMENT, "{out:?}");
}

#[test]
fn grasp_beside_the_object_makes_no_contact() {
    let object = box_object();
    // Centred 0.2 m above the box: the fingers close on air.
    let out = run_trial(
        &object,
        &GripperGeometry::FRANKA,
        &side_grasp(0.05, [0.0, 0.0, 0.2]),
        &short_reference(),
        &TrialSettings::default(),
        3,
    )
    .unwrap();
    assert_eq!(out.reason, TrialReason::NoContact, "{out:?}");
    assert!(!out.success);
    assert!(out.contact.closed_opening_m < 0.001, "{out:?}");
}

#[test]
fn grasp_starting_in_collision_fails_unsimulated() {
    let object = box_object();
    // Shifted 30 mm along the closing axis: the -y finger, open at 80 mm, sits inside the box.
    let out = run_trial(
        &object,
        &GripperGeometry::FRANKA,
        &side_grasp(0.05, [0.0, 0.03, 0.0]),
        &Protocol::reference(),
        &TrialSettings::default(),
        5,
    )
    .unwrap();
    assert_eq!(out.reason, TrialReason::InitialCollision);
    assert_eq!(out.steps, 0);
    // Too deep: the palm overlaps the box.
    let out = run_trial(
        &object,
        &GripperGeometry::FRANKA,
        &side_grasp(0.05, [-0.02, 0.0, 0.0]),
        &Protocol::reference(),
        &TrialSettings::default(),
        5,
    )
    .unwrap();
    assert_eq!(out.reason, TrialReason::InitialCollision);
}

#[test]
fn a_grasp_free_only_without_the_jitter_is_caught_by_the_jittered_overlap_test() {
    use transgrasp_sim::PoseJitter;
    use transgrasp_sim::trial::{gripper_overlaps, gripper_overlaps_within};
    let object = box_object();
    let gripper = GripperGeometry::FRANKA;
    let jitter = TrialSettings::default().jitter;
    // The palm's top face (z = 0.066) 0.3 mm short of the box's face: free as placed, but the
    // default jitter (0.5 mm, 0.5 degrees) can push it in.
    let grazing = side_grasp(0.05, [-0.0087, 0.0, 0.0]);
    assert!(!gripper_overlaps(&object, &gripper, &grazing).unwrap());
    assert!(!gripper_overlaps_within(&object, &gripper, &grazing, &PoseJitter::NONE).unwrap());
    assert!(gripper_overlaps_within(&object, &gripper, &grazing, &jitter).unwrap());
    let starts_in_collision = (0..32)
        .filter(|&seed| {
            let out = run_trial(
                &object,
                &gripper,
                &grazing,
                &short_reference(),
                &TrialSettings::default(),
                seed,
            )
            .unwrap();
            out.reason == TrialReason::InitialCollision
        })
        .count();
    assert!(starts_in_collision > 0, "no jittered trial of the grazing grasp started in the box");
    // 5 mm of clearance: free under any jitter of that size.
    let clear = side_grasp(0.05, [-0.004, 0.0, 0.0]);
    assert!(!gripper_overlaps_within(&object, &gripper, &clear, &jitter).unwrap());
    let bad = PoseJitter { translation_m: f32::NAN, rotation_rad: 0.0 };
    assert!(gripper_overlaps_within(&object, &gripper, &clear, &bad).is_err());
}

/// A wide open cup (a bowl's cross-section: 16 cm across, 4 mm wall) and a JACO2 pinch of its
/// rim from above, the contact 10 mm below the rim's top.
fn rim_pinch_on_a_wide_cup() -> (PreparedObject, GraspPose) {
    let object = prepare(ObjectMesh::cup(0.08, 0.03, 0.004, 0.006, 128));
    // Closing along +x (radial) at the wall's middle, approaching along -z.
    let contact_z = 0.03 - 0.01;
    let tcp = GripperGeometry::JACO2_2F.tcp_z;
    let grasp = GraspPose::from_axes(
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0],
        [0.078, 0.0, contact_z + tcp],
        0.004,
    );
    (object, grasp)
}

#[test]
fn convex_objects_collide_through_their_parts_and_a_cup_through_its_mesh() {
    for object in [box_object(), cylinder_object()] {
        assert_eq!(object.collider(), ObjectCollider::Convex, "{object:?}");
        assert!(object.convex_overfill() <= OVERFILL_LIMIT, "{object:?}");
    }
    let (cup, _) = rim_pinch_on_a_wide_cup();
    assert!(cup.convex_overfill() > OVERFILL_LIMIT, "{cup:?}");
    assert_eq!(cup.collider(), ObjectCollider::Mesh, "{cup:?}");
    let forced = cup.with_collider(ObjectCollider::Convex);
    assert_eq!(forced.collider(), ObjectCollider::Convex);
}

#[test]
fn a_rim_pinch_holds_on_the_mesh_collider_and_a_finger_in_the_wall_is_a_collision() {
    let (cup, grasp) = rim_pinch_on_a_wide_cup();
    let gripper = GripperGeometry::JACO2_2F;
    let out =
        run_trial(&cup, &gripper, &grasp, &short_reference(), &TrialSettings::exact(), 3).unwrap();
    assert_eq!(out.reason, TrialReason::Held, "{out:?}");
    assert!(out.displacement_m < HELD_DISPLACEMENT, "{out:?}");
    // The fingers closed on the 4 mm wall.
    assert!((out.contact.closed_opening_m - 0.004).abs() < MAX_PENETRATION, "{out:?}");
    // Moved 9 mm outwards, the inner finger (opened to 4 + 2 x 8 = 20 mm) cuts the wall.
    let mut into_wall = grasp;
    into_wall.translation[0] += 0.009;
    let out = run_trial(&cup, &gripper, &into_wall, &short_reference(), &TrialSettings::exact(), 3)
        .unwrap();
    assert_eq!(out.reason, TrialReason::InitialCollision, "{out:?}");
}

#[test]
fn grasp_wider_than_the_stroke_is_too_wide() {
    let object = prepare(ObjectMesh::cuboid([0.025, 0.05, 0.05]));
    let out = run_trial(
        &object,
        &GripperGeometry::FRANKA,
        &side_grasp(0.1, [0.0; 3]),
        &Protocol::reference(),
        &TrialSettings::default(),
        6,
    )
    .unwrap();
    assert_eq!(out.reason, TrialReason::TooWide);
}

/// Lift-shake shortened: one translation and one rotation.
fn short_lift_shake(density: f32) -> Protocol {
    Protocol::LiftShake(LiftShakeProtocol {
        density_kg_m3: density,
        shake: vec![
            ShakeMotion {
                kind: ShakeKind::Translate,
                axis: [0.0, 0.0, 1.0],
                amplitude: 0.03,
                frequency_hz: 2.0,
                cycles: 1,
            },
            ShakeMotion {
                kind: ShakeKind::Rotate,
                axis: [1.0, 0.0, 0.0],
                amplitude: 0.3,
                frequency_hz: 1.0,
                cycles: 1,
            },
        ],
        ..LiftShakeProtocol::default()
    })
}

#[test]
fn lift_shake_holds_a_ceramic_cylinder_and_drops_it_with_a_weak_grip() {
    let object = cylinder_object();
    // 2400 kg/m^3 x 0.28 L = 0.68 kg: 6.7 N. The Franka's 2 x 1.0 x 70 N holds it.
    let held = run_trial(
        &object,
        &GripperGeometry::FRANKA,
        &side_grasp(0.06, [0.0; 3]),
        &short_lift_shake(2400.0),
        &TrialSettings::default(),
        7,
    )
    .unwrap();
    assert_eq!(held.reason, TrialReason::Held, "{held:?}");
    // A weak grip: friction x force x 2 fingers = 0.5 x 4 N x 2 = 4 N < 6.7 N: it slips out.
    let weak = GripperGeometry { max_force: 4.0, friction: 0.5, ..GripperGeometry::FRANKA };
    let out = run_trial(
        &object,
        &weak,
        &side_grasp(0.06, [0.0; 3]),
        &short_lift_shake(2400.0),
        &TrialSettings::default(),
        7,
    )
    .unwrap();
    assert!(!out.success, "{out:?}");
    assert!(matches!(out.reason, TrialReason::Dropped | TrialReason::Slipped), "{out:?}");
    // The same weak grip holds a light (foam, 100 kg/m^3: 0.28 N) cylinder.
    let light = run_trial(
        &object,
        &weak,
        &side_grasp(0.06, [0.0; 3]),
        &short_lift_shake(100.0),
        &TrialSettings::default(),
        7,
    )
    .unwrap();
    assert_eq!(light.reason, TrialReason::Held, "{light:?}");
}

#[test]
fn same_seed_same_outcome_bits() {
    let object = cylinder_object();
    let grasp = side_grasp(0.06, [0.005, 0.004, 0.01]);
    let settings = TrialSettings::default();
    let a = run_trial(&object, &GripperGeometry::FRANKA, &grasp, &short_reference(), &settings, 42)
        .unwrap();
    let b = run_trial(&object, &GripperGeometry::FRANKA, &grasp, &short_reference(), &settings, 42)
        .unwrap();
    assert_eq!(a, b);
    assert_eq!(a.displacement_m.to_bits(), b.displacement_m.to_bits());
    assert_eq!(a.contact.max_penetration_m.to_bits(), b.contact.max_penetration_m.to_bits());
    // Another seed jitters the pose differently: another trajectory.
    let c = run_trial(&object, &GripperGeometry::FRANKA, &grasp, &short_reference(), &settings, 43)
        .unwrap();
    assert_ne!(a.displacement_from_start_m.to_bits(), c.displacement_from_start_m.to_bits());
}

#[test]
fn batch_outcomes_do_not_depend_on_the_thread_count() {
    let object = box_object();
    let grasps: Vec<GraspPose> = (0..4)
        .map(|i| side_grasp(0.05, [0.0, 0.0, -0.02 + 0.01 * i as f32]))
        .chain([side_grasp(0.05, [0.0, 0.03, 0.0])])
        .collect();
    let run = |threads| {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| {
            run_batch(
                &object,
                &GripperGeometry::FRANKA,
                &grasps,
                &short_reference(),
                &TrialSettings::default(),
                9,
            )
        })
    };
    let one: Vec<_> = run(1).into_iter().map(Result::unwrap).collect();
    let two: Vec<_> = run(2).into_iter().map(Result::unwrap).collect();
    assert_eq!(one, two);
    assert_eq!(one[4].reason, TrialReason::InitialCollision);
    assert!(one[..4].iter().all(|o| o.success), "{one:?}");
}

#[test]
fn bad_inputs_are_errors_not_outcomes() {
    let object = box_object();
    let mut grasp = side_grasp(0.05, [0.0; 3]);
    grasp.rotation[0][0] = 2.0;
    assert!(
        run_trial(
            &object,
            &GripperGeometry::FRANKA,
            &grasp,
            &Protocol::reference(),
            &TrialSettings::default(),
            0
        )
        .is_err()
    );
    let grasp = side_grasp(-0.01, [0.0; 3]);
    assert!(
        run_trial(
            &object,
            &GripperGeometry::FRANKA,
            &grasp,
            &Protocol::reference(),
            &TrialSettings::default(),
            0
        )
        .is_err()
    );
    let bad_gripper = GripperGeometry { max_force: -1.0, ..GripperGeometry::FRANKA };
    assert!(
        run_trial(
            &object,
            &bad_gripper,
            &side_grasp(0.05, [0.0; 3]),
            &Protocol::reference(),
            &TrialSettings::default(),
            0
        )
        .is_err()
    );
    assert!(Protocol::from_name("wobble").is_err());
}
