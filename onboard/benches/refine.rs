//! Refinement of one batch of 100 grasps x 10 Adam steps (the paper's setting: 150 gripper
//! points, weights 100 / 10 / 20 / 200, lr 1e-3), Franka gripper, one thread, on
//! - the quantized decoder of `assets/onboard/mug.tgq` (or `$TGQ_MODEL`; a synthetic 64-wide
//!   SIREN when neither exists), zero latent, scaled to a `$TGQ_SCALE` (0.15) m object, with
//!   100 chord grasps perturbed by up to 3 mm: the normal-derivative options, gripper point
//!   culling on (the default) and off;
//! - the pipeline's workload: for each of mug, bottle and bowl, the grasps the transfer put on
//!   a generated test object at the code and size its pose fit found (KG-2, the fixtures in
//!   `benches/data`, written by the host's `refine_fixture` example), default options;
//! - an analytic sphere: the cost of refinement itself (geometry, gradients, Adam).
//!
//! Before timing, each configuration prints the field points it evaluates per grasp-step
//! (distances only / with gradient) and the multiply-accumulates that makes.
//!
//! Run: `cargo bench -p transgrasp-onboard --bench refine`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::quant::{Arithmetic, Model};
use transgrasp_onboard::refine::{
    Culling, NormalDerivative, RefineConfig, RefinedGrasp, refine_batch_with,
};
use transgrasp_onboard::sdf::Sphere;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

#[path = "support/mod.rs"]
mod support;

const OPTIONS: [(&str, NormalDerivative, Culling); 5] = [
    ("forward_hessian/culled", NormalDerivative::ForwardDifferenceHessian, Culling::DEFAULT),
    ("hessian/culled", NormalDerivative::FiniteDifferenceHessian, Culling::DEFAULT),
    ("hessian/all_points", NormalDerivative::FiniteDifferenceHessian, Culling::Off),
    ("constant_normal/culled", NormalDerivative::ConstantNormal, Culling::DEFAULT),
    ("constant_normal/all_points", NormalDerivative::ConstantNormal, Culling::Off),
];

fn bench_on<S: Sdf>(
    c: &mut Criterion,
    name: &str,
    sdf: &S,
    grasps: &[GraspPoints],
    macs_per_point: Option<usize>,
) {
    bench_with(c, name, sdf, &GripperGeometry::FRANKA, grasps, macs_per_point, &OPTIONS);
}

fn bench_with<S: Sdf>(
    c: &mut Criterion,
    name: &str,
    sdf: &S,
    gripper: &GripperGeometry,
    grasps: &[GraspPoints],
    macs_per_point: Option<usize>,
    options: &[(&str, NormalDerivative, Culling)],
) {
    let mut out = vec![RefinedGrasp::default(); grasps.len()];
    for &(label, mode, culling) in options {
        let config = RefineConfig { normal_derivative: mode, ..RefineConfig::default() };
        let counting = transgrasp_onboard::sdf::Counting::new(sdf);
        refine_batch_with(&counting, gripper, grasps, &config, culling, &mut out).expect("refine");
        let valid = out.iter().filter(|r| r.is_valid()).count();
        let steps = (grasps.len() * config.steps as usize) as f64;
        let (v, g) =
            (counting.values.get() as f64 / steps, counting.gradients.get() as f64 / steps);
        let macs = macs_per_point.map_or(String::new(), |m| {
            format!(", {:.0} MAC per grasp-step", (v + 2.0 * g) * m as f64)
        });
        eprintln!(
            "{name}/{label}: {valid} of {} grasps valid; per grasp-step {v:.1} distance + {g:.1} gradient points{macs}",
            grasps.len()
        );
        c.bench_function(&format!("refine_100x10/{name}/{label}"), |b| {
            b.iter(|| {
                refine_batch_with(
                    black_box(sdf),
                    gripper,
                    black_box(grasps),
                    &config,
                    culling,
                    &mut out,
                )
                .expect("refine")
            })
        });
    }
}

fn refine_benches(c: &mut Criterion) {
    let (bytes, label, synthetic) = support::model_bytes();
    let model = Model::parse(&bytes).expect("parse");
    eprintln!("model: {label}, {} MAC per point (SDF only)", model.macs_per_point());
    let (field, grasps) = support::field_and_grasps(model, synthetic);
    assert_eq!(grasps.len(), support::GRASPS, "chord grasps on the model");
    bench_on(c, "quant", &field, &grasps, Some(model.macs_per_point()));
    if field.inner.point_major() {
        // The same arithmetic through the blocked kernels (what the point-major ones bought).
        let mut blocked = field.clone();
        blocked.inner.set_point_major(false);
        bench_on(c, "quant_blocked", &blocked, &grasps, Some(model.macs_per_point()));
    }
    let mut float = field.clone();
    float.inner.set_arithmetic(Arithmetic::Float);
    bench_on(c, "quant_f32", &float, &grasps, Some(model.macs_per_point()));

    // The pipeline's own workload: the grasps the transfer put on a test object of each
    // category, at the code and size its pose fit found, KG-2 (`host/examples/refine_fixture.rs`).
    for category in ["mug", "bottle", "bowl"] {
        let fixture = support::Fixture::load(category).expect("fixture");
        let bytes = support::category_model_bytes(category).expect("model");
        let model = Model::parse(&bytes).expect("parse");
        let field = fixture.field(model).expect("latent");
        bench_with(
            c,
            &format!("transferred_{category}"),
            &field,
            &GripperGeometry::JACO2_2F,
            &fixture.grasps,
            Some(model.macs_per_point()),
            &OPTIONS[..2],
        );
    }

    let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
    let grasps = support::perturbed_grasps(&sphere, 0.05, 1);
    bench_on(c, "sphere", &sphere, &grasps, None);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = refine_benches
}
criterion_main!(benches);
