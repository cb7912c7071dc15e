//! Diagnoses the reference protocol on a 50 x 50 x 80 mm box: antipodal Franka grasps across
//! the x faces at random heights, approaches and depths along the fingers (what
//! `transgrasp label` draws on a box); prints each outcome, then the per-step trace of the
//! first failure every 10 steps.
//!
//! Run: `cargo run --release -p transgrasp-sim --example trace [-- N SEED]`; the environment
//! variables CONTACT_HZ, ITERS, DT and DRIVE_MASS override the physics settings, and QUIET
//! prints only the tally of outcomes.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::{
    DecompositionCache, GraspPose, ObjectMesh, PreparedObject, Protocol, TrialSettings,
    VhacdSettings, run_trial, run_trial_traced,
};

fn main() -> Result<(), transgrasp_sim::SimError> {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(20);
    let seed: u64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(1);
    let half: Vec<f32> = std::env::var("BOX")
        .unwrap_or_else(|_| "0.025,0.025,0.04".into())
        .split(',')
        .filter_map(|v| v.parse().ok())
        .collect();
    let half = [half[0], half[1], half[2]];
    let object = PreparedObject::new(
        ObjectMesh::cuboid(half),
        &VhacdSettings::default(),
        &DecompositionCache::in_memory(),
    )?;
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f32>().ok());
    let gripper = GripperGeometry::FRANKA;
    let protocol = Protocol::reference();
    let mut settings = TrialSettings::exact();
    if let Some(f) = env("CONTACT_HZ") {
        settings.physics.contact_natural_frequency_hz = f;
    }
    if let Some(f) = env("ITERS") {
        settings.physics.solver_iterations = f as usize;
    }
    if let Some(f) = env("DT") {
        settings.physics.dt = f;
    }
    if let Some(m) = env("DRIVE_MASS") {
        settings.physics.drive_mass_kg = m;
    }
    let quiet = std::env::var("QUIET").is_ok();
    let mut tally = std::collections::BTreeMap::new();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut failure = None;
    for i in 0..n {
        // Contacts on x = -0.025 and x = +0.025 at (y, z); closing axis +x.
        let y0 = rng.random_range(-0.8 * half[1]..0.8 * half[1]);
        let z0 = rng.random_range(-0.8 * half[2]..0.8 * half[2]);
        let theta = rng.random_range(0.0f32..std::f32::consts::TAU);
        let frac = rng.random_range(0.2f32..0.8);
        let depth = gripper.finger_base_z + frac * gripper.finger_length();
        // Approach in the y-z plane.
        let approach = [0.0, theta.cos(), theta.sin()];
        let closing = [1.0, 0.0, 0.0];
        let x = [
            closing[1] * approach[2] - closing[2] * approach[1],
            closing[2] * approach[0] - closing[0] * approach[2],
            closing[0] * approach[1] - closing[1] * approach[0],
        ];
        let centre = [0.0, y0, z0];
        let t = [0, 1, 2].map(|k| centre[k] - depth * approach[k]);
        let grasp = GraspPose::from_axes(x, closing, approach, t, 2.0 * half[0]);
        let o = run_trial(&object, &gripper, &grasp, &protocol, &settings, 1)?;
        *tally.entry(format!("{:?}", o.reason)).or_insert(0) += 1;
        if !quiet {
            println!(
                "{i:3} y={y0:+.3} z={z0:+.3} theta={:5.1} depth={depth:.3}: {:?} disp={:.4} force={:?} closed={:.4} t={:.2}",
                theta.to_degrees(),
                o.reason,
                o.displacement_m,
                o.contact.grip_force_n,
                o.contact.closed_opening_m,
                o.simulated_time_s
            );
        }
        if !o.success && failure.is_none() && o.steps > 0 {
            failure = Some(grasp);
        }
    }
    println!("{tally:?}");
    if let Some(grasp) = failure.filter(|_| !quiet) {
        println!("trace of the first simulated failure:");
        let mut k = 0;
        run_trial_traced(&object, &gripper, &grasp, &protocol, &settings, 1, &mut |s| {
            if k % 10 == 0 {
                println!(
                    "{:6.3} {:?} com=({:+.4},{:+.4},{:+.4}) v=({:+.3},{:+.3},{:+.3}) open={:.4} touch={:?} force=({:.1},{:.1})",
                    s.time_s,
                    s.phase,
                    s.object_com[0],
                    s.object_com[1],
                    s.object_com[2],
                    s.object_velocity[0],
                    s.object_velocity[1],
                    s.object_velocity[2],
                    s.opening_m,
                    s.touching,
                    s.finger_force_n[0],
                    s.finger_force_n[1]
                );
            }
            k += 1;
        })?;
    }
    Ok(())
}
