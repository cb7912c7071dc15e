//! One reference-protocol trial of a centred antipodal Franka grasp on a 50 mm box, without
//! early exit (2 s load): prints the outcome, grip forces, penetration and wall time.
//!
//! Run: `cargo run --release -p transgrasp-sim --example explore`.

use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::trial::ReferenceProtocol;
use transgrasp_sim::{
    DecompositionCache, GraspPose, ObjectMesh, PreparedObject, Protocol, TrialSettings,
    VhacdSettings, run_trial,
};

fn main() -> Result<(), transgrasp_sim::SimError> {
    let object = PreparedObject::new(
        ObjectMesh::cuboid([0.025, 0.025, 0.05]),
        &VhacdSettings::default(),
        &DecompositionCache::in_memory(),
    )?;
    let grasp = GraspPose::from_axes(
        [0.0, 0.0, 1.0],
        [0.0, 1.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.1, 0.0, 0.0],
        0.05,
    );
    let settings = TrialSettings { early_exit: false, ..TrialSettings::exact() };
    let protocol =
        Protocol::Reference(ReferenceProtocol { load_duration_s: 2.0, ..Default::default() });
    let started = std::time::Instant::now();
    let o = run_trial(&object, &GripperGeometry::FRANKA, &grasp, &protocol, &settings, 1)?;
    println!(
        "{:?} displacement={:.4} m closed={:.4} m force={:?} N penetration={:.5} m simulated={:.2} s wall={:?}",
        o.reason,
        o.displacement_m,
        o.contact.closed_opening_m,
        o.contact.grip_force_n,
        o.contact.max_penetration_m,
        o.simulated_time_s,
        started.elapsed()
    );
    Ok(())
}
