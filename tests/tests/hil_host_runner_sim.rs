//! The whole chain over pseudo-terminals, three processes in real time: this test is the host
//! (`transgrasp::link::LinkClient`), the onboard runner runs as its own process (`hil-onboard`,
//! the `transgrasp-onboard` binary) with the shipped quantized mug decoder, and the simulated
//! JACO arm as a third (`hil-jaco-sim serve`). The host sets the object (the mug model's mean
//! code), sends source grasps, gets them back refined and ranked, executes the best, and the
//! fingers close on the simulated object; then they release it.

use std::path::Path;
use std::time::Duration;

use transgrasp::grasps_file::GraspsFile;
use transgrasp::link::LinkClient;
use transgrasp::nn::io::ShapeModel;
use transgrasp_protocol::link::{DriverState, SetObject};
use transgrasp_protocol::types::{CategoryId, GraspPoints, Pose};
use transgrasp_tests::{SimProcess, workspace_root};

const SIM: &str = env!("CARGO_BIN_EXE_hil-jaco-sim");
const RUNNER: &str = env!("CARGO_BIN_EXE_hil-onboard");
/// Grasps sent for refinement.
const GRASPS: usize = 8;
/// How long each process serves before it stops on its own (s).
const LIFETIME_S: &str = "60";
/// Refinement of the batch on the runner, debug build included.
const REFINE_TIMEOUT: Duration = Duration::from_secs(45);
/// Each acknowledged request, and each wait for the fingers (generous: a loaded CI machine).
const T: Duration = Duration::from_secs(15);

#[test]
fn host_runner_and_arm_refine_execute_and_release_over_ptys() {
    let root = workspace_root();
    let sim =
        SimProcess::start(Path::new(SIM), &["--duration-s", LIFETIME_S, "--object-width", "0.06"])
            .unwrap_or_else(|e| panic!("{e}"));
    let model_path = root.join("assets/onboard/mug.tgq");
    let runner = SimProcess::start_runner(Path::new(RUNNER), &sim.path, &model_path, LIFETIME_S)
        .unwrap_or_else(|e| panic!("{e}"));

    let mut link = LinkClient::open_serial(&runner.path, 921_600).unwrap();
    let hello = link.hello(T).unwrap_or_else(|e| panic!("{e}; runner: {:?}", runner.lines()));
    assert!(usize::from(hello.limits.max_latent) >= 32, "{hello:?}");

    let model = ShapeModel::load(&root.join("assets/models"), "mug").unwrap();
    let labels = GraspsFile::read(&root.join("assets/labels/mug.json")).unwrap();
    let size =
        transgrasp::mesh::load_mesh(root.join("assets/labels/mug-source.obj")).unwrap().diagonal();
    let object = SetObject {
        object_id: 7,
        category: CategoryId::MUG,
        latent: heapless::Vec::from_slice(&model.mean_code()).unwrap(),
        scale: size,
        pose: Pose::IDENTITY,
    };
    link.set_object(&object, T).unwrap();
    let grasps: Vec<GraspPoints> =
        labels.grasps.iter().take(GRASPS).map(|g| g.to_points().to_wire()).collect();
    let ranked = link.refine(1, object.object_id, &grasps, REFINE_TIMEOUT).unwrap();
    assert_eq!(ranked.len(), GRASPS, "every grasp comes back ranked");
    let mut seen: Vec<u16> = ranked.iter().map(|r| r.source_index).collect();
    seen.sort_unstable();
    assert_eq!(seen, (0..GRASPS as u16).collect::<Vec<_>>(), "each source grasp once");
    for r in &ranked {
        assert!(r.losses.total.is_finite(), "{r:?}");
    }
    // Collision-free grasps rank first (the onboard selection rule).
    let first_colliding = ranked.iter().position(|r| r.collision).unwrap_or(ranked.len());
    assert!(ranked[first_colliding..].iter().all(|r| r.collision), "{ranked:?}");

    link.execute(1, 0, T).unwrap();
    let mut states = Vec::new();
    let held = link
        .wait_status(
            |s| {
                if states.last() != Some(&s.state) {
                    states.push(s.state);
                }
                s.object_detected
            },
            T,
        )
        .unwrap_or_else(|e| {
            panic!(
                "{e}; states {states:?}, last {:?}; runner: {:?}; arm: {:?}",
                link.last_status(),
                runner.lines(),
                sim.lines()
            )
        });
    assert_eq!(held.state, DriverState::Holding, "{held:?}");
    assert!(held.faults.is_empty(), "{held:?}");

    link.release(T).unwrap();
    let open =
        link.wait_status(|s| !s.object_detected && s.state == DriverState::Ready, T).unwrap();
    assert!(open.faults.is_empty(), "{open:?}");
    assert_eq!(link.bad_frames(), 0);
}
