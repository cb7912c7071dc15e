//! One refinement of 100 perturbed grasps x 10 steps on the quantized decoder, for counting
//! instructions with callgrind (the setup is outside `refine_batch_with`, so collect only
//! inside it):
//!
//! ```text
//! cargo build --release -p transgrasp-onboard --example refine_profile
//! valgrind --tool=callgrind --toggle-collect='*refine_batch_with*' \
//!     target/release/examples/refine_profile [hessian|forward|constant] [culled|all] [nopalm]
//! ```
//!
//! Instructions per grasp-step = the reported total / 1000. The example prints the field
//! points evaluated per grasp-step and the multiply-accumulates they cost; `nopalm` turns off
//! the palm back-off after the last step (`RefineConfig::palm_clearance = 0`). Model and object
//! size as in the `refine` bench (`$TGQ_MODEL`, `$TGQ_SCALE`, `$TGQ_ARITHMETIC`);
//! `TRANSGRASP_LAYOUT=blocked` for the blocked kernels instead of the point-major ones;
//! `TGQ_FIXTURE=mug|bottle|bowl` for the pipeline's workload of that category (the transferred
//! grasps of `benches/data`, KG-2) instead of the chord grasps.

use transgrasp_onboard::quant::Model;
use transgrasp_onboard::refine::{
    Culling, NormalDerivative, RefineConfig, RefinedGrasp, refine_batch_with,
};
use transgrasp_protocol::gripper::GripperGeometry;

#[path = "../benches/support/mod.rs"]
mod support;

fn main() -> Result<(), String> {
    let mut mode = RefineConfig::DEFAULT.normal_derivative;
    let mut culling = Culling::DEFAULT;
    let mut palm_clearance = RefineConfig::DEFAULT.palm_clearance;
    for arg in std::env::args().skip(1) {
        match arg.as_str() {
            "hessian" => mode = NormalDerivative::FiniteDifferenceHessian,
            "constant" => mode = NormalDerivative::ConstantNormal,
            "forward" => mode = NormalDerivative::ForwardDifferenceHessian,
            "culled" => culling = Culling::DEFAULT,
            "all" => culling = Culling::Off,
            "nopalm" => palm_clearance = 0.0,
            other => {
                return Err(format!(
                    "unknown argument `{other}`: expected hessian|forward|constant, culled|all, nopalm"
                ));
            }
        }
    }
    // `$TGQ_FIXTURE=mug|bottle|bowl`: the pipeline's workload of that category (KG-2) instead
    // of the chord grasps on the Franka.
    let fixture = std::env::var("TGQ_FIXTURE").ok();
    let (bytes, label, synthetic) = match &fixture {
        Some(c) => (support::category_model_bytes(c)?, format!("{c}.tgq, transferred"), false),
        None => support::model_bytes(),
    };
    let model = Model::parse(&bytes).map_err(|e| format!("{label}: {e}"))?;
    let (field, grasps, gripper) = match &fixture {
        Some(c) => {
            let f = support::Fixture::load(c)?;
            (f.field(model)?, f.grasps, GripperGeometry::JACO2_2F)
        }
        None => {
            let (field, grasps) = support::field_and_grasps(model, synthetic);
            (field, grasps, GripperGeometry::FRANKA)
        }
    };
    let counting = transgrasp_onboard::sdf::Counting::new(&field);
    let config =
        RefineConfig { normal_derivative: mode, palm_clearance, ..RefineConfig::default() };
    let mut out = vec![RefinedGrasp::default(); grasps.len()];
    refine_batch_with(&counting, &gripper, &grasps, &config, culling, &mut out)
        .map_err(|e| e.to_string())?;
    // `$TGQ_REPEAT` more runs, timed (without the counting wrapper): min and median.
    let repeat: usize = std::env::var("TGQ_REPEAT").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut times = Vec::with_capacity(repeat);
    let mut again = out.clone();
    for _ in 0..repeat {
        let t = std::time::Instant::now();
        refine_batch_with(&field, &gripper, &grasps, &config, culling, &mut again)
            .map_err(|e| e.to_string())?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    if let (Some(min), Some(median)) = (times.first(), times.get(times.len() / 2)) {
        println!("time of 100 x 10 over {repeat} runs: min {min:.3} ms, median {median:.3} ms");
    }
    let steps = (grasps.len() * config.steps as usize) as f64;
    let v = counting.values.get() as f64 / steps;
    let g = counting.gradients.get() as f64 / steps;
    let m = model.macs_per_point() as f64;
    let valid = out.iter().filter(|r| r.is_valid()).count();
    let improved = out.iter().filter(|r| r.is_valid() && r.best_step > 0).count();
    println!("model: {label}; {} grasps ({valid} valid, {improved} moved)", grasps.len());
    println!("digest: {}", support::digest(&out));
    println!(
        "{mode:?}, {culling:?}: per grasp-step {v:.2} distance + {g:.2} gradient points, {:.0} MAC ({m} per SDF point, 2x with the reverse-mode gradient: the forward pass and its transpose)",
        (v + 2.0 * g) * m
    );
    Ok(())
}
