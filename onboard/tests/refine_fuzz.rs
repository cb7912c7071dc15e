//! Property tests of the refinement entry on hostile input: arbitrary grasps (any bit pattern,
//! NaN and infinities included), arbitrary configurations, fields that return garbage, and
//! quantized models built from arbitrary (CRC-fixed) bytes. Refinement must never panic, must
//! refuse bad configurations with an error, and every grasp it reports as refined must be
//! finite with finite losses.

use proptest::prelude::*;
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::gripper_points::PointCounts;
use transgrasp_onboard::quant::synth::{SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Decoder, Model, crc32};
use transgrasp_onboard::refine::{
    Culling, GraspStatus, NormalDerivative, RefineConfig, RefineError, RefinedGrasp, refine_batch,
    refine_batch_with, select_grasp,
};
use transgrasp_onboard::sdf::Sphere;
use transgrasp_onboard::shapes::Scaled;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

/// Few gripper points and steps keep each case fast in the dev profile.
fn quick_config() -> RefineConfig {
    RefineConfig {
        steps: 3,
        point_counts: PointCounts { palm: 6, per_finger: 8 },
        ..RefineConfig::default()
    }
}

/// Any f32 bit pattern half of the time, else a value in the grasp's metre range.
fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        any::<u32>().prop_map(f32::from_bits),
        -0.2f32..0.2,
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        Just(0.0f32),
    ]
}

fn vec3() -> impl Strategy<Value = Vec3> {
    (float(), float(), float()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

fn grasp() -> impl Strategy<Value = GraspPoints> {
    (vec3(), vec3(), float(), vec3()).prop_map(|(p1, p2, depth, approach)| GraspPoints {
        p1,
        p2,
        depth,
        approach,
    })
}

/// Checks the invariants of one batch's output.
fn check(out: &[RefinedGrasp], config: &RefineConfig) -> Result<(), TestCaseError> {
    for r in out {
        if r.status == GraspStatus::Refined {
            prop_assert!(r.grasp.is_finite(), "{r:?}");
            let l = &r.loss;
            prop_assert!(
                [l.anti, l.touch, l.collision, l.reg, l.total].iter().all(|x| x.is_finite()),
                "{r:?}"
            );
            prop_assert!(r.best_step <= config.steps);
            // The optimiser keeps its best state, so the loss never rises; the palm back-off
            // after the last step may raise it (its losses are taken at the backed-off grasp,
            // whose depth offset adds to L_reg), so the bound holds without it only.
            if config.palm_clearance == 0.0 {
                prop_assert!(r.loss.total <= r.initial_loss.total, "{r:?}");
            }
        }
    }
    if let Some(i) = select_grasp(out, &config.weights) {
        prop_assert!(out.get(i).is_some_and(RefinedGrasp::is_valid));
    }
    Ok(())
}

/// A field returning one of a few hostile answers, chosen by a hash of the point.
struct HostileField {
    seed: u32,
}

impl Sdf for HostileField {
    fn distance(&self, p: &Vec3) -> f32 {
        self.distance_gradient(p).0
    }
    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let h = (p.x.to_bits() ^ p.y.to_bits().rotate_left(7) ^ p.z.to_bits().rotate_left(13))
            .wrapping_mul(0x9E37_79B9)
            ^ self.seed;
        let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
        match h % 16 {
            0 => (f32::NAN, Vec3::zeros()),
            1 => (f32::INFINITY, Vec3::x()),
            2 => (0.0, Vec3::zeros()),
            3 => (-1e30, Vec3::new(1e30, -1e30, 0.0)),
            _ => sphere.distance_gradient(p),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 256,
        // Deterministic: the same cases every run.
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x7261_6e73),
        ..ProptestConfig::default()
    })]

    /// Arbitrary grasps on an exact field: no panic, invariants hold.
    #[test]
    fn arbitrary_grasps_never_panic(grasps in proptest::collection::vec(grasp(), 0..6)) {
        let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
        // With the palm back-off (the default) and without it (the loss bound).
        for config in [quick_config(), RefineConfig { palm_clearance: 0.0, ..quick_config() }] {
            let mut out = vec![RefinedGrasp::default(); grasps.len()];
            let n = refine_batch(&sphere, &GripperGeometry::FRANKA, &grasps, &config, &mut out)
                .expect("a valid config refines any grasps");
            prop_assert_eq!(n, grasps.len());
            check(&out, &config)?;
        }
    }

    /// Arbitrary configuration values: either an error naming the problem, or a run whose
    /// results satisfy the invariants.
    #[test]
    fn arbitrary_configs_are_refused_or_run(
        lr in float(), beta1 in float(), beta2 in float(), eps in float(), h in float(),
        margin in float(), w in proptest::array::uniform4(float()), cull in float(),
        normal_mode in 0u8..3,
    ) {
        let config = RefineConfig {
            learning_rate: lr,
            beta1,
            beta2,
            epsilon: eps,
            hessian_step: h,
            opening_margin: margin,
            weights: transgrasp_onboard::refine::LossWeights {
                anti: w[0], collision: w[1], touch: w[2], reg: w[3],
            },
            normal_derivative: match normal_mode {
                0 => NormalDerivative::ConstantNormal,
                1 => NormalDerivative::ForwardDifferenceHessian,
                _ => NormalDerivative::FiniteDifferenceHessian,
            },
            ..quick_config()
        };
        let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
        let g = GraspPoints {
            p1: Vec3::new(0.0, -0.031, 0.002),
            p2: Vec3::new(0.001, 0.029, 0.0),
            depth: 0.1,
            approach: -Vec3::x(),
        };
        let mut out = [RefinedGrasp::default(); 1];
        let culling = Culling::Lipschitz { constant: cull };
        match refine_batch_with(&sphere, &GripperGeometry::FRANKA, &[g], &config, culling, &mut out) {
            Ok(n) => {
                prop_assert_eq!(n, 1);
                check(&out, &config)?;
            }
            Err(e) => {
                prop_assert!(matches!(e, RefineError::InvalidConfig(_)), "{e:?}");
                prop_assert!(!e.to_string().is_empty());
            }
        }
    }

    /// A field that answers NaN, infinities, zero gradients or huge values at some points.
    #[test]
    fn hostile_fields_mark_grasps_invalid_not_panic(
        seed in any::<u32>(), grasps in proptest::collection::vec(grasp(), 1..4),
    ) {
        let mut grasps = grasps;
        grasps.push(GraspPoints {
            p1: Vec3::new(0.0, -0.03, 0.0),
            p2: Vec3::new(0.0, 0.03, 0.0),
            depth: 0.1,
            approach: -Vec3::x(),
        });
        let config = quick_config();
        let mut out = vec![RefinedGrasp::default(); grasps.len()];
        let field = HostileField { seed };
        refine_batch(&field, &GripperGeometry::FRANKA, &grasps, &config, &mut out)
            .expect("a valid config refines any grasps");
        check(&out, &config)?;
    }

    /// Models from mutated bytes (CRC fixed up, so that the parser's structural checks are what
    /// is exercised), set up and refined on.
    #[test]
    fn refinement_on_models_from_mutated_bytes_never_panics(
        edits in proptest::collection::vec((0usize..8192, any::<u8>()), 1..6),
        latent_scale in float(),
    ) {
        let mut bytes = random_model(3, &SynthShape::siren(16, 4)).expect("model");
        let body = bytes.len() - 4;
        for (at, v) in edits {
            if let Some(b) = bytes.get_mut(at % body) {
                *b = v;
            }
        }
        let crc = crc32(&bytes[..body]);
        bytes[body..].copy_from_slice(&crc.to_le_bytes());
        let Ok(model) = Model::parse(&bytes) else { return Ok(()) };
        let z: Vec<f32> =
            random_latent(4, model.latent_dim()).iter().map(|v| v * latent_scale).collect();
        let Ok(decoder) = Decoder::new(model, &z) else {
            prop_assert!(!latent_scale.is_finite() || z.iter().any(|v| !v.is_finite()));
            return Ok(());
        };
        let field = Scaled { inner: decoder, scale: 0.2 };
        let grasps = [GraspPoints {
            p1: Vec3::new(0.0, -0.03, 0.0),
            p2: Vec3::new(0.0, 0.03, 0.0),
            depth: 0.1,
            approach: -Vec3::x(),
        }];
        let config = quick_config();
        let mut out = [RefinedGrasp::default(); 1];
        refine_batch(&field, &GripperGeometry::FRANKA, &grasps, &config, &mut out)
            .expect("a valid config refines any grasps");
        check(&out, &config)?;
    }
}
