use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::trial::ReferenceProtocol;
use transgrasp_sim::*;
fn main() {
    let object = PreparedObject::new(ObjectMesh::cuboid([0.025, 0.025, 0.05]), &VhacdSettings::default(), &DecompositionCache::in_memory()).unwrap();
    let g = GraspPose::from_axes([0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.1, 0.0, 0.0], 0.05);
    for load in [0.98f32] { let hz = 1000.0f32;
        for dt in [1.0 / 240.0f32] {
            for iters in [4usize] {
                let mut s = TrialSettings::exact();
                s.physics.contact_natural_frequency_hz = hz;
                s.physics.dt = dt;
                s.physics.solver_iterations = iters;
                s.early_exit = false;
                let p = Protocol::Reference(ReferenceProtocol { load_duration_s: 3.0, load_n: load, ..Default::default() });
                let t = std::time::Instant::now();
                let o = run_trial(&object, &GripperGeometry::FRANKA, &g, &p, &s, 1).unwrap();
                println!("load={load} hz={hz} dt=1/{:.0} it={iters} {:?} disp={:.4} start={:.4} open={:.4} F={:?} pen={:.5} t={:.2}s wall={:?}", 1.0/dt, o.reason, o.displacement_m, o.displacement_from_start_m, o.contact.closed_opening_m, o.contact.grip_force_n, o.contact.max_penetration_m, o.simulated_time_s, t.elapsed());
            }
        }
    }
}
