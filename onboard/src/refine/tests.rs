use super::objective::Scratch;
use super::*;
use crate::sdf::Sphere;
use crate::shapes::{Cuboid, Cylinder};

/// Relative tolerance of the analytic gradient against central differences of the loss.
const GRADIENT_RELATIVE_TOLERANCE: f32 = 0.02;
/// Step of the finite differences of the total loss.
const LOSS_FD_STEP: f32 = 2e-4;

fn franka() -> GripperGeometry {
    GripperGeometry::FRANKA
}

fn mid_depth() -> f32 {
    0.5 * (franka().finger_base_z + franka().finger_tip_z)
}

/// An antipodal grasp across `center` along `axis`, half width `r`, approaching along
/// `approach`.
fn antipodal(center: Vec3, axis: Vec3, r: f32, approach: Vec3, depth: f32) -> GraspPoints {
    let y = axis.normalize();
    GraspPoints { p1: center - y * r, p2: center + y * r, depth, approach: approach.normalize() }
}

fn loss_at<S: Sdf>(obj: &GraspObjective<'_, S>, p: &[f32; PARAMS]) -> f32 {
    obj.evaluate(p, None).unwrap().total
}

fn gradient_check<S: Sdf>(sdf: &S, g: &GraspPoints, params: [f32; PARAMS]) {
    for mode in
        [NormalDerivative::FiniteDifferenceHessian, NormalDerivative::ForwardDifferenceHessian]
    {
        let config = RefineConfig { normal_derivative: mode, ..RefineConfig::default() };
        gradient_check_with(sdf, g, params, &config);
    }
}

fn gradient_check_with<S: Sdf>(
    sdf: &S,
    g: &GraspPoints,
    params: [f32; PARAMS],
    config: &RefineConfig,
) {
    let obj = GraspObjective::new(sdf, &franka(), g, config).unwrap();
    let mut grad = [0.0; PARAMS];
    let terms = obj.evaluate(&params, Some(&mut grad)).unwrap();
    assert!(terms.collision > 0.0, "the check must exercise the collision term: {terms:?}");
    assert!(terms.anti > 1e-3 && terms.touch > 1e-4 && terms.reg > 0.0, "{terms:?}");
    let mut fd = [0.0; PARAMS];
    for i in 0..PARAMS {
        let mut plus = params;
        let mut minus = params;
        plus[i] += LOSS_FD_STEP;
        minus[i] -= LOSS_FD_STEP;
        fd[i] = (loss_at(&obj, &plus) - loss_at(&obj, &minus)) / (2.0 * LOSS_FD_STEP);
    }
    let scale = fd.iter().map(|x| x * x).sum::<f32>().sqrt();
    for i in 0..PARAMS {
        assert!(
            (grad[i] - fd[i]).abs() <= GRADIENT_RELATIVE_TOLERANCE * scale,
            "param {i}: analytic {} vs finite difference {} (scale {scale})\n{grad:?}\n{fd:?}",
            grad[i],
            fd[i]
        );
    }
}

#[test]
fn analytic_gradient_matches_finite_differences() {
    // Objects wider than the stroke, approached shallowly: the palm and both fingers dip
    // into them, so every term (and the chain rule through Algorithm 2) is active.
    let sphere = Sphere { center: Vec3::new(0.0, 0.0, 0.0), radius: 0.045 };
    let g = antipodal(
        sphere.center + Vec3::new(0.0, 0.0, 0.004),
        Vec3::new(0.1, 1.0, 0.05),
        0.046,
        Vec3::new(0.1, 0.0, -1.0),
        0.066 + 0.02,
    );
    let params = [0.002, -0.001, 0.003, -0.002, 0.001, 0.0015, 0.001, 0.02, -0.03, 0.01];
    gradient_check(&sphere, &g, params);

    // A lying cylinder (smooth away from its caps and axis), approached from above.
    let cylinder =
        Cylinder { center: Vec3::zeros(), axis: Vec3::x(), radius: 0.045, half_height: 0.3 };
    let g = antipodal(
        Vec3::new(0.01, 0.0, 0.003),
        Vec3::new(0.0, 1.0, 0.1),
        0.046,
        Vec3::new(0.0, 0.05, -1.0),
        0.066 + 0.025,
    );
    let params = [0.001, 0.002, -0.001, 0.0015, -0.002, 0.001, -0.001, -0.01, 0.02, 0.015];
    gradient_check(&cylinder, &g, params);
}

fn refine(sdf: &dyn Sdf, g: &GraspPoints, config: &RefineConfig) -> RefinedGrasp {
    let r = refine_grasp(sdf, &franka(), g, config).unwrap();
    assert!(r.is_valid(), "{r:?}");
    r
}

/// Depth that keeps the palm (top face at z = 0.066) 5 mm clear of objects reaching 0.03 m
/// towards it, with the contacts inside the finger band.
const CLEAR_DEPTH: f32 = 0.066 + 0.035;

fn perturbed_shapes() -> (Sphere, Cuboid, Cylinder) {
    (
        Sphere { center: Vec3::zeros(), radius: 0.03 },
        Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.025, 0.05) },
        Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.025, half_height: 0.05 },
    )
}

/// Antipodal grasps across y, approached along -x, with both contacts pushed 2.5-3 mm off
/// the surface and a little sideways.
fn perturbed(r: f32) -> GraspPoints {
    let mut g = antipodal(Vec3::zeros(), Vec3::y(), r, -Vec3::x(), CLEAR_DEPTH);
    g.p1 += Vec3::new(0.001, -0.003, 0.0015);
    g.p2 += Vec3::new(-0.0005, 0.0025, -0.001);
    g
}

/// With the paper's weights refinement never returns a worse state than its input (the
/// best evaluated state is kept), and strictly improves grasps whose contacts are pushed
/// sideways along the surface (the antipodal term's gradient outweighs the regulariser's).
#[test]
fn refinement_lowers_the_loss_of_perturbed_grasps() {
    let (sphere, cube, cylinder) = perturbed_shapes();
    let shapes: [(&dyn Sdf, f32); 3] = [(&sphere, 0.03), (&cube, 0.025), (&cylinder, 0.025)];
    for (sdf, r) in shapes {
        let out = refine(sdf, &perturbed(r), &RefineConfig::default());
        assert!(out.loss.total <= out.initial_loss.total, "{out:?}");
        assert_eq!(out.loss.collision, 0.0);
    }
    // Sideways perturbations on the sphere and the cylinder (curved: the normals tilt).
    let curved: [(&dyn Sdf, f32); 2] = [(&sphere, 0.03), (&cylinder, 0.025)];
    for (sdf, r) in curved {
        let mut g = antipodal(Vec3::zeros(), Vec3::y(), r, -Vec3::x(), CLEAR_DEPTH);
        g.p1 = Vec3::new(0.0, -libm::sqrtf(r * r - 0.009 * 0.009), 0.009);
        let out = refine(sdf, &g, &RefineConfig::default());
        assert!(
            out.loss.total < out.initial_loss.total && out.loss.anti < out.initial_loss.anti,
            "{:?} -> {:?}",
            out.initial_loss,
            out.loss
        );
    }
}

/// With the paper's Euclidean regulariser, whose gradient (200 per unit offset) outweighs
/// L_touch's (20), L_touch cannot pull a contact back along its normal (and L_anti does not
/// see that motion): the kept state is the input. With the squared regulariser the contacts
/// return to the surface.
#[test]
fn with_a_squared_regulariser_contacts_return_to_the_surface() {
    /// Within two Adam steps of this learning rate.
    const ON_SURFACE: f32 = 1e-3;
    let (sphere, cube, cylinder) = perturbed_shapes();
    let shapes: [(&dyn Sdf, f32); 3] = [(&sphere, 0.03), (&cube, 0.025), (&cylinder, 0.025)];
    let config = RefineConfig {
        reg_norm: RegNorm::Squared,
        learning_rate: 5e-4,
        steps: 30,
        ..RefineConfig::default()
    };
    for (sdf, r) in shapes {
        let paper = refine(sdf, &perturbed(r), &RefineConfig::default());
        assert_eq!(paper.best_step, 0, "paper weights keep the input: {paper:?}");
        let out = refine(sdf, &perturbed(r), &config);
        assert!(
            out.loss.touch < 0.5 * out.initial_loss.touch,
            "{:?} -> {:?}",
            out.initial_loss,
            out.loss
        );
        for p in [out.grasp.p1, out.grasp.p2] {
            let d = sdf.distance(&p);
            assert!(d.abs() < ON_SURFACE, "{p:?} is {d} from the surface");
        }
    }
}

#[test]
fn a_grasp_in_collision_is_pushed_out() {
    // A block reaching x = 0.02 towards a gripper approaching along -x; the depth puts the
    // palm's top face (z = 0.066) 15 mm inside it.
    let block = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.03, 0.1) };
    let g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), 0.066 + 0.005);
    let point_counts = PointCounts { palm: 100, per_finger: 30 };
    let paper = refine(&block, &g, &RefineConfig { point_counts, ..RefineConfig::default() });
    assert!(paper.initial_loss.collision > 0.0, "{:?}", paper.initial_loss);
    // The mean collision loss (weight 10, a few points inside) cannot pay for the
    // regulariser and the contacts' jitter that Adam's first step brings:
    assert_eq!(paper.best_step, 0, "{paper:?}");
    // Summed over the points with a squared regulariser, it pushes the gripper out.
    let config = RefineConfig {
        steps: 30,
        point_counts,
        reg_norm: RegNorm::Squared,
        collision_reduction: CollisionReduction::Sum,
        ..RefineConfig::default()
    };
    let r = refine(&block, &g, &config);
    assert!(
        r.loss.collision < 0.5 * r.initial_loss.collision,
        "{:?} -> {:?}",
        r.initial_loss,
        r.loss
    );
    assert!(r.grasp.depth > g.depth, "the gripper backs off: {} -> {}", g.depth, r.grasp.depth);
}

#[test]
fn both_normal_derivatives_reduce_the_antipodal_loss() {
    // A cylinder lying along x, gripped across y by a chord that misses the axis and is
    // skewed along it: both the direction and the normals carry an antipodal gradient.
    let r = 0.025f32;
    let cylinder = Cylinder { center: Vec3::zeros(), axis: Vec3::x(), radius: r, half_height: 0.1 };
    let (o1, o2) = (0.008f32, -0.003f32);
    let g = GraspPoints {
        p1: Vec3::new(0.004, -libm::sqrtf(r * r - o1 * o1), o1),
        p2: Vec3::new(-0.003, libm::sqrtf(r * r - o2 * o2), o2),
        depth: CLEAR_DEPTH,
        approach: -Vec3::z(),
    };
    let mut refined = [0.0f32; 2];
    for (k, mode) in [NormalDerivative::FiniteDifferenceHessian, NormalDerivative::ConstantNormal]
        .into_iter()
        .enumerate()
    {
        // (the forward-difference Hessian follows the central one's path: the gradient check)
        let config = RefineConfig { normal_derivative: mode, ..RefineConfig::default() };
        let out = refine(&cylinder, &g, &config);
        assert!(
            out.loss.anti < out.initial_loss.anti,
            "{mode:?}: {:?} -> {:?}",
            out.initial_loss,
            out.loss
        );
        refined[k] = out.loss.anti;
    }
    assert_ne!(refined[0], refined[1], "the two options take different paths");
}

/// On a sphere `n1 - n2 = (p1 - p2) / r` is always parallel to `unit(p1 - p2)`: the
/// constant-normal approximation has no antipodal gradient at all, only the Hessian option
/// improves an off-centre chord.
#[test]
fn on_a_sphere_only_the_hessian_option_sees_an_off_centre_chord() {
    let r = 0.03f32;
    let sphere = Sphere { center: Vec3::zeros(), radius: r };
    let (o1, o2) = (0.008f32, -0.003f32);
    let g = GraspPoints {
        p1: Vec3::new(0.0, -libm::sqrtf(r * r - o1 * o1), o1),
        p2: Vec3::new(0.0, libm::sqrtf(r * r - o2 * o2), o2),
        depth: CLEAR_DEPTH,
        approach: -Vec3::x(),
    };
    let exact = refine(&sphere, &g, &RefineConfig::default());
    assert!(exact.loss.anti < exact.initial_loss.anti, "{exact:?}");
    let config = RefineConfig {
        normal_derivative: NormalDerivative::ConstantNormal,
        ..RefineConfig::default()
    };
    let approx = refine(&sphere, &g, &config);
    assert_eq!(approx.best_step, 0, "{approx:?}");
}

/// Culling changes the cost, not the result: refined grasps are identical with and without
/// it, while far fewer points are evaluated.
#[test]
fn culling_gives_the_same_refinement_for_less_work() {
    let block = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.03, 0.1) };
    let (sphere, _, cylinder) = perturbed_shapes();
    let colliding = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), 0.066 + 0.005);
    let margin = RefineConfig { collision_margin: 0.004, ..RefineConfig::default() };
    let cases: [(&dyn Sdf, GraspPoints, RefineConfig); 5] = [
        (&sphere, perturbed(0.03), RefineConfig::default()),
        (&cylinder, perturbed(0.025), RefineConfig::default()),
        (&sphere, perturbed(0.03), margin),
        (&cylinder, perturbed(0.025), margin),
        (
            &block,
            colliding,
            RefineConfig {
                steps: 30,
                reg_norm: RegNorm::Squared,
                collision_reduction: CollisionReduction::Sum,
                ..RefineConfig::default()
            },
        ),
    ];
    for (case, (sdf, g, config)) in cases.into_iter().enumerate() {
        let count = |culling: Culling| {
            let field = crate::sdf::Counting::new(sdf);
            let r = refine_grasp_with(&field, &franka(), &g, &config, culling).unwrap();
            (r, field.points())
        };
        let (full, full_points) = count(Culling::Off);
        let (culled, culled_points) = count(Culling::DEFAULT);
        assert!(full.is_valid());
        assert_eq!(full, culled);
        // The 30-step case moves the gripper by centimetres: fewer points are culled.
        let factor = if case < 4 { 2 } else { 1 };
        assert!(
            culled_points * factor < full_points,
            "case {case}: culling evaluated {culled_points} of {full_points} points"
        );
    }
    let bad = Culling::Lipschitz { constant: f32::NAN };
    assert!(matches!(
        refine_grasp_with(&sphere, &franka(), &perturbed(0.03), &RefineConfig::default(), bad),
        Err(RefineError::InvalidConfig(_))
    ));
}

/// Reused buffers give what fresh ones do: the losses, gradients and anchors of a sequence
/// of evaluations through one scratch equal those of fresh buffers each time, through
/// states whose batches grow and shrink (so that stale slots would show).
#[test]
fn a_reused_scratch_gives_what_fresh_buffers_give() {
    let block = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.03, 0.1) };
    let g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), 0.066 + 0.005);
    let config = RefineConfig::default();
    let mut reused = GraspObjective::new(&block, &franka(), &g, &config).unwrap();
    let mut fresh = reused.clone();
    let mut scratch = Scratch::new();
    let mut sizes = std::vec::Vec::new();
    for k in 0..12 {
        let mut params = [0.0f32; PARAMS];
        // The depth in and out: the palm in the block, then clear of it, then in again.
        params[6] = [0.0, 0.03, -0.01, 0.05, 0.0, 0.02][k % 6];
        params[0] = 0.001 * k as f32;
        let (mut ga, mut gb) = ([0.0f32; PARAMS], [0.0f32; PARAMS]);
        let with_gradient = k % 3 != 2;
        let a = reused.evaluate_and_reanchor_with(
            &params,
            with_gradient.then_some(&mut ga),
            &mut scratch,
        );
        let b = fresh.evaluate_and_reanchor(&params, with_gradient.then_some(&mut gb));
        assert_eq!(a, b, "evaluation {k}");
        assert_eq!(ga, gb, "evaluation {k}");
        assert_eq!(
            reused.anchors.distance.map(f32::to_bits),
            fresh.anchors.distance.map(f32::to_bits)
        );
        sizes.push(scratch.n);
    }
    assert!(sizes.iter().max() > sizes.iter().min(), "batches {sizes:?}");
}

#[test]
fn invalid_grasps_are_marked_not_propagated() {
    let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
    let good = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), mid_depth());
    let mut nan = good;
    nan.p1.x = f32::NAN;
    let mut degenerate = good;
    degenerate.p2 = degenerate.p1;
    let mut parallel = good;
    parallel.approach = Vec3::y();
    let grasps = [nan, good, degenerate, parallel];
    let mut out = [RefinedGrasp::default(); 4];
    let n = refine_batch(&sphere, &franka(), &grasps, &RefineConfig::default(), &mut out).unwrap();
    assert_eq!(n, 4);
    assert_eq!(out[0].status, GraspStatus::Invalid(InvalidReason::NonFiniteGrasp));
    assert!(out[1].is_valid());
    assert_eq!(out[2].status, GraspStatus::Invalid(InvalidReason::Degenerate));
    assert_eq!(out[3].status, GraspStatus::Invalid(InvalidReason::Degenerate));
    assert_eq!(select_grasp(&out, &LossWeights::PAPER), Some(1));

    // A field that returns NaN everywhere.
    struct NanField;
    impl Sdf for NanField {
        fn distance(&self, _: &Vec3) -> f32 {
            f32::NAN
        }
        fn distance_gradient(&self, _: &Vec3) -> (f32, Vec3) {
            (f32::NAN, Vec3::zeros())
        }
    }
    let r = refine_grasp(&NanField, &franka(), &good, &RefineConfig::default()).unwrap();
    assert_eq!(r.status, GraspStatus::Invalid(InvalidReason::NonFiniteField));

    // Batch and buffer limits.
    let mut small = [RefinedGrasp::default(); 1];
    assert!(matches!(
        refine_batch(&sphere, &franka(), &grasps, &RefineConfig::default(), &mut small),
        Err(RefineError::OutputTooSmall { .. })
    ));
    let bad = RefineConfig { learning_rate: f32::NAN, ..RefineConfig::default() };
    assert!(matches!(
        refine_batch(&sphere, &franka(), &grasps, &bad, &mut out),
        Err(RefineError::InvalidConfig(_))
    ));
}

#[test]
fn the_kept_state_is_the_one_whose_loss_was_evaluated() {
    let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
    let mut g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), mid_depth());
    g.p1 += Vec3::new(0.0, -0.002, 0.001);
    let config = RefineConfig::default();
    let r = refine(&sphere, &g, &config);
    // Re-evaluating the returned grasp from scratch gives the reported losses (except the
    // regulariser, which is measured from the input).
    let obj = GraspObjective::new(&sphere, &franka(), &r.grasp, &config).unwrap();
    let fresh = obj.evaluate(&[0.0; PARAMS], None).unwrap();
    const SAME_LOSS: f32 = 1e-5;
    assert!((fresh.anti - r.loss.anti).abs() < SAME_LOSS);
    assert!((fresh.touch - r.loss.touch).abs() < SAME_LOSS);
    assert!((fresh.collision - r.loss.collision).abs() < SAME_LOSS);
    assert!(r.best_step <= config.steps);
}

#[test]
fn selection_prefers_collision_free_then_quality() {
    let mk = |anti: f32, touch: f32, collision: f32, total: f32| RefinedGrasp {
        loss: LossTerms { anti, touch, collision, reg: 0.0, total },
        status: GraspStatus::Refined,
        ..RefinedGrasp::default()
    };
    let w = LossWeights::PAPER;
    let results = [mk(0.01, 0.0, 0.001, 1.0), mk(0.2, 0.0, 0.0, 30.0), mk(0.1, 0.001, 0.0, 20.0)];
    assert_eq!(select_grasp(&results, &w), Some(2));
    let colliding = [mk(0.01, 0.0, 0.01, 5.0), mk(0.0, 0.0, 0.02, 3.0)];
    assert_eq!(select_grasp(&colliding, &w), Some(1));
    assert_eq!(select_grasp(&[RefinedGrasp::default()], &w), None);
}

#[test]
fn the_kept_state_is_one_the_hand_can_open_round() {
    // A sphere 1 mm wider than the Franka's 8 cm stroke, the contacts 3 mm inside it: with
    // the squared regulariser the contacts return to the surface (the test above), which
    // here is wider than the hand; the states on the way out are narrower and better.
    let stroke = franka().stroke;
    let sphere = Sphere { center: Vec3::zeros(), radius: 0.5 * stroke + 0.0005 };
    let g = antipodal(Vec3::zeros(), Vec3::y(), 0.5 * stroke - 0.0025, Vec3::z(), mid_depth());
    let config = RefineConfig {
        reg_norm: RegNorm::Squared,
        learning_rate: 5e-4,
        steps: 30,
        ..RefineConfig::default()
    };
    let r = refine(&sphere, &g, &config);
    assert!(r.grasp.width() <= stroke, "kept {} m, stroke {stroke} m: {r:?}", r.grasp.width());
    assert!(r.best_step > 0 && r.loss.total < r.initial_loss.total, "{r:?}");
}

#[test]
fn a_collision_margin_makes_points_near_the_surface_pay() {
    // A block whose face is 1 mm outside the fingers' inner faces at the opening: clear for
    // the paper's loss, inside a 3 mm margin.
    let config = RefineConfig { collision_margin: 0.003, ..RefineConfig::default() };
    let g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), CLEAR_DEPTH);
    let opening = GraspObjective::<Cuboid>::opening(&franka(), &g, &config);
    let block =
        Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.5 * opening - 0.001, 0.1) };
    let terms = |c: &RefineConfig| {
        GraspObjective::new(&block, &franka(), &g, c)
            .unwrap()
            .evaluate(&[0.0; PARAMS], None)
            .unwrap()
    };
    assert_eq!(terms(&RefineConfig::default()).collision, 0.0);
    assert!(terms(&config).collision > 0.0, "{:?}", terms(&config));
    // A margin out of range is refused.
    let too_large = RefineConfig { collision_margin: 0.2, ..RefineConfig::default() };
    assert!(matches!(
        refine_grasp(&block, &franka(), &g, &too_large),
        Err(RefineError::InvalidConfig(_))
    ));
    let nan = RefineConfig { collision_margin: f32::NAN, ..RefineConfig::default() };
    assert!(matches!(
        refine_grasp(&block, &franka(), &g, &nan),
        Err(RefineError::InvalidConfig(_))
    ));
}
