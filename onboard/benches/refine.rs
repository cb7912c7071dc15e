//! Refinement of one batch of 100 grasps x 10 Adam steps (the paper's setting: 150 gripper
//! points, weights 100 / 10 / 20 / 200, lr 1e-3), Franka gripper, on
//! - an analytic sphere (the cost of refinement itself: geometry, gradients, Adam), with the
//!   finite-difference Hessian and with the constant-normal approximation;
//! - the quantized decoder (a random `quant::synth` SIREN model, 64 wide, latent 32, scaled
//!   from shape space to a 0.2 m object), both normal options: the cost on the onboard field.
//!
//! Run: `cargo bench -p transgrasp-onboard --bench refine`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::gripper_points::SplitMix64;
use transgrasp_onboard::quant::synth::{SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Decoder, Model};
use transgrasp_onboard::refine::{NormalDerivative, RefineConfig, RefinedGrasp, refine_batch};
use transgrasp_onboard::sdf::Sphere;
use transgrasp_onboard::shapes::Scaled;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

const GRASPS: usize = 100;

/// 100 near-antipodal grasps on a sphere of radius `r` at the origin: random closing
/// directions, approaches perpendicular to them, contacts perturbed by up to 3 mm.
fn grasps(r: f32, seed: u64) -> Vec<GraspPoints> {
    let mut rng = SplitMix64::new(seed);
    let mut unit = |rng: &mut SplitMix64| loop {
        let v = Vec3::new(rng.next_f32() - 0.5, rng.next_f32() - 0.5, rng.next_f32() - 0.5);
        if v.norm() > 0.1 {
            return v.normalize();
        }
    };
    (0..GRASPS)
        .map(|_| {
            let y = unit(&mut rng);
            let a = unit(&mut rng);
            let v = (a - y * a.dot(&y)).normalize();
            let mut jitter = || (unit(&mut rng)) * 0.003 * rng.next_f32();
            GraspPoints {
                p1: -y * r + jitter(),
                p2: y * r + jitter(),
                depth: 0.066 + r + 0.005,
                approach: v,
            }
        })
        .collect()
}

fn bench_on<S: Sdf>(c: &mut Criterion, name: &str, sdf: &S, grasps: &[GraspPoints]) {
    let gripper = GripperGeometry::FRANKA;
    let mut out = vec![RefinedGrasp::default(); grasps.len()];
    for (label, mode) in [
        ("hessian", NormalDerivative::FiniteDifferenceHessian),
        ("constant_normal", NormalDerivative::ConstantNormal),
    ] {
        let config = RefineConfig { normal_derivative: mode, ..RefineConfig::default() };
        refine_batch(sdf, &gripper, grasps, &config, &mut out).expect("refine");
        let valid = out.iter().filter(|r| r.is_valid()).count();
        eprintln!("{name}/{label}: {valid} of {} grasps valid", grasps.len());
        c.bench_function(&format!("refine_100x10/{name}/{label}"), |b| {
            b.iter(|| {
                refine_batch(black_box(sdf), &gripper, black_box(grasps), &config, &mut out)
                    .expect("refine")
            })
        });
    }
}

fn refine_benches(c: &mut Criterion) {
    let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
    bench_on(c, "sphere", &sphere, &grasps(0.03, 1));

    let bytes = random_model(64, &SynthShape::siren(64, 32)).expect("model");
    let model = Model::parse(&bytes).expect("parse");
    let z = random_latent(7, 32);
    let decoder = Decoder::new(model, &z).expect("setup");
    let field = Scaled { inner: decoder, scale: 0.2 };
    bench_on(c, "quant64", &field, &grasps(0.03, 2));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = refine_benches
}
criterion_main!(benches);
