//! The method and the machine together: a generated mug the model never saw, one rendered view,
//! the source labels (made for the JACO2 KG-2, `assets/labels/jaco2-2f/mug.json`) transferred to
//! it, refined by the onboard runner over the host link, and the best one executed by the
//! runner's driver on the simulated arm whose fingers are backed by the physics trial of that
//! grasp on the mug (`jaco-sim serve --mesh --grasp`): the fingers stop on the object, the
//! driver detects it, and physics holds it.
//!
//! Three processes over two ptys. The arm must know its grasp when it starts (its physics trial
//! is the finger contact), so the host first refines the same batch in process with the same
//! onboard core and configuration as the runner, picks with the same rule, and checks that the
//! runner then picks the same grasp; it also checks, in process, that this grasp holds in
//! physics. The mug (test object `MUG` of the model's dataset) is one whose selected grasp
//! holds; the test is about the chain, the success rates are in docs/RESULTS.md.

use std::path::Path;
use std::time::Duration;

use nalgebra::Vector3;
use transgrasp::link::LinkClient;
use transgrasp::pose::ObjectPose;
use transgrasp::render::{Intrinsics, RenderOptions, Renderer};
use transgrasp::shapes::Category;
use transgrasp::shapes::dataset::build;
use transgrasp::transfer::pipeline::CategoryAssets;
use transgrasp_onboard::refine::select_grasp;
use transgrasp_onboard::service::ServiceConfig;
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_protocol::link::{DriverState, SetObject};
use transgrasp_protocol::types::{CategoryId, GraspPoints as WireGrasp, Pose};
use transgrasp_sim::{
    DecompositionCache, GraspPose as SimGrasp, ObjectMesh, PreparedObject, Protocol, TrialSettings,
    VhacdSettings, run_trial,
};
use transgrasp_tests::{SimProcess, workspace_root};

const SIM: &str = env!("CARGO_BIN_EXE_hil-jaco-sim");
const RUNNER: &str = env!("CARGO_BIN_EXE_hil-onboard");
/// Index of the mug among the model's test shapes.
const MUG: usize = 0;
/// Seed of the view and of the candidate choice.
const SEED: u64 = 3;
/// Source grasps transferred and sent.
const CANDIDATES: usize = 24;
const LIFETIME_S: &str = "90";
const T: Duration = Duration::from_secs(15);
const REFINE_TIMEOUT: Duration = Duration::from_secs(60);

#[test]
fn a_transferred_refined_grasp_on_an_unseen_mug_is_held_over_the_whole_chain() {
    let root = workspace_root();
    let gripper = GripperGeometry::JACO2_2F;
    let assets = CategoryAssets::load(
        Category::Mug,
        &root.join("assets/models"),
        &root.join("assets/labels/jaco2-2f"),
        &root.join("assets/onboard"),
        gripper,
    )
    .unwrap_or_else(|e| panic!("{e}"));

    // The unseen mug and one view of it.
    let planned = *assets.model.test_shapes(Category::Mug, MUG + 1).get(MUG).expect("a test mug");
    let shape = build(Category::Mug, &planned).unwrap();
    let mesh = shape.mesh(shape.recommended_resolution(64)).unwrap();
    let size = shape.size();
    let options = RenderOptions {
        intrinsics: Intrinsics::paper(),
        camera_name: "paper".into(),
        ..RenderOptions::default()
    };
    let view = Renderer::new(&mesh, size, options).unwrap().render_view(0, SEED);
    let truth = ObjectPose::of_view(&view.meta);
    let canonical: Vec<[f32; 3]> = view
        .object_points()
        .iter()
        .map(|q| {
            let x = truth.to_shape(&Vector3::from(*q));
            [x.x, x.y, x.z]
        })
        .collect();
    let encoder = assets.model.encoder.as_ref().unwrap();
    let z = encoder.encode(&canonical).unwrap();

    // Transfer, then the in-process refinement the runner will repeat.
    let idx = assets.candidate_indices(CANDIDATES, SEED);
    let transferred = assets.transfer(&idx, &z, size, 40).unwrap().transferred;
    let refine_cfg = ServiceConfig::DEFAULT.refine;
    let refined = assets.refine(&transferred.grasps, &z, size, &refine_cfg).unwrap();
    let chosen = select_grasp(&refined, &refine_cfg.weights).expect("a valid refined grasp");
    let pose = refined[chosen].grasp.to_pose().unwrap();
    let r = pose.rotation;
    let sim_grasp = SimGrasp {
        rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
        translation: [pose.translation.x, pose.translation.y, pose.translation.z],
        width: pose.width,
    };

    // It holds in physics (the arm's contact model runs this very trial).
    let dir = std::env::temp_dir().join(format!("tg-hil-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let obj = dir.join("mug.obj");
    transgrasp::mesh::save_mesh(&mesh, &obj).unwrap();
    let object = PreparedObject::new(
        ObjectMesh::new(mesh.vertices.clone(), mesh.triangles.clone()).unwrap(),
        &VhacdSettings::default(),
        &DecompositionCache::in_memory(),
    )
    .unwrap();
    let protocol = Protocol::from_name("reference").unwrap();
    let outcome =
        run_trial(&object, &gripper, &sim_grasp, &protocol, &TrialSettings::exact(), 0).unwrap();
    assert!(outcome.success, "the selected grasp does not hold in physics: {outcome:?}");
    let grasp_file = dir.join("grasp.json");
    std::fs::write(&grasp_file, serde_json::to_string(&sim_grasp).unwrap()).unwrap();

    // The chain: arm (physics contact), runner, host link.
    let sim = SimProcess::start(
        Path::new(SIM),
        &[
            "--duration-s",
            LIFETIME_S,
            "--mesh",
            obj.to_str().unwrap(),
            "--grasp",
            grasp_file.to_str().unwrap(),
            "--protocol",
            "reference",
        ],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let model = root.join("assets/onboard/mug.tgq");
    let runner = SimProcess::start_runner(Path::new(RUNNER), &sim.path, &model, LIFETIME_S)
        .unwrap_or_else(|e| panic!("{e}"));
    let mut link = LinkClient::open_serial(&runner.path, 921_600).unwrap();
    link.hello(T).unwrap_or_else(|e| panic!("{e}; runner: {:?}", runner.lines()));
    let set = SetObject {
        object_id: 1,
        category: CategoryId::MUG,
        latent: heapless::Vec::from_slice(&z).unwrap(),
        scale: size,
        pose: Pose::IDENTITY,
    };
    link.set_object(&set, T).unwrap();
    let wire: Vec<WireGrasp> = transferred.grasps.iter().map(|g| g.to_wire()).collect();
    let ranked = link.refine(1, 1, &wire, REFINE_TIMEOUT).unwrap();
    assert_eq!(
        usize::from(ranked[0].source_index),
        chosen,
        "the runner picks the grasp the in-process core picks: {:?}",
        &ranked[..ranked.len().min(3)]
    );
    link.execute(1, 0, T).unwrap();
    let held = link
        .wait_status(|s| s.object_detected, T)
        .unwrap_or_else(|e| panic!("{e}; last {:?}; arm: {:?}", link.last_status(), sim.lines()));
    assert_eq!(held.state, DriverState::Holding, "{held:?}");
    assert!(held.faults.is_empty(), "{held:?}");
    link.release(T).unwrap();
    link.wait_status(|s| s.state == DriverState::Ready && !s.object_detected, T).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
