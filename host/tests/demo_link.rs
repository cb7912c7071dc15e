//! The demo's link mode (`transgrasp::cli::demo::link`): the onboard runner as a child process
//! (`transgrasp onboard`) over a pty, its actuator bus the simulated JACO arm served on a second
//! pty by a thread. Its refinement of the shipped mug labels, sent in two batches, is the
//! in-process refinement's to rounding; executing a grasp of the first batch (sent again, as
//! the runner holds its last batch only) closes the fingers on the object and the runner
//! reports it held.

use std::path::{Path, PathBuf};

use transgrasp::cli::demo::link::{LinkSession, LinkSettings, RunnerCommand};
use transgrasp::grasps_file::GraspsFile;
use transgrasp::nn::io::ShapeModel;
use transgrasp::shapes::Category;
use transgrasp::transfer::pipeline::CategoryAssets;
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::service::ServiceConfig;
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_protocol::link::DriverState;
use transgrasp_protocol::types::MAX_GRASPS_PER_BATCH;
use transgrasp_sim::bus::ObjectBetweenFingers;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn the_runner_over_a_pty_refines_as_in_process_and_executes() {
    let root = root();
    let labels = GraspsFile::read(&root.join("assets/labels/jaco2-2f/mug.json")).unwrap();
    // Two batches: the second one partly filled.
    let n = MAX_GRASPS_PER_BATCH + 6;
    let grasps: Vec<GraspPoints> = labels.grasps.iter().take(n).map(|g| g.to_points()).collect();
    assert_eq!(grasps.len(), n);
    let latent = ShapeModel::load(&root.join("assets/models"), "mug").unwrap().mean_code();
    let size =
        transgrasp::mesh::load_mesh(root.join("assets/labels/mug-source.obj")).unwrap().diagonal();

    let runner = RunnerCommand::transgrasp(env!("CARGO_BIN_EXE_transgrasp"));
    let model = root.join("assets/onboard/mug.tgq");
    let mut session =
        LinkSession::start(&runner, &model, Category::Mug, 3, LinkSettings::default()).unwrap();
    let linked = session.refine(Category::Mug, &grasps, &latent, size).unwrap();
    assert_eq!(linked.len(), n);

    // The same refinement in this process: the runner's settings, gripper and quantized decoder.
    let assets = CategoryAssets::load(
        Category::Mug,
        &root.join("assets/models"),
        &root.join("assets/labels/jaco2-2f"),
        &root.join("assets/onboard"),
        GripperGeometry::JACO2_2F,
    )
    .unwrap();
    assert!(assets.refines_quantized());
    let local = assets.refine(&grasps, &latent, size, &ServiceConfig::DEFAULT.refine).unwrap();
    let mut valid = 0;
    for (k, (l, r)) in linked.iter().zip(&local).enumerate() {
        assert_eq!(l.is_valid(), r.is_valid(), "grasp {k}");
        let (Some(lp), Some(rp)) = (l.pose, r.pose) else { continue };
        valid += 1;
        assert!((lp.translation - rp.translation).norm() < 1e-5, "grasp {k}: {lp:?} vs {rp:?}");
        assert!((lp.rotation - rp.rotation).norm() < 1e-4, "grasp {k}");
        assert!((lp.width - rp.width).abs() < 1e-5, "grasp {k}");
        assert!((l.loss.total - r.loss.total).abs() <= 1e-5 * r.loss.total.abs().max(1.0));
        // The points made from the link's pose give that pose back.
        let back = l.grasp.to_pose().unwrap();
        assert!((back.translation - lp.translation).norm() < 1e-5, "grasp {k}");
    }
    assert!(valid > n / 2, "{valid} of {n} grasps refined");

    // A grasp of the first batch: the runner holds the second, so it is sent again.
    let index = linked[..MAX_GRASPS_PER_BATCH]
        .iter()
        .position(|r| r.is_valid() && r.loss.collision == 0.0)
        .expect("a collision-free grasp in the first batch");
    let width = linked[index].pose.unwrap().width;
    let exec = session.execute(index, Box::new(ObjectBetweenFingers::new(width))).unwrap();
    assert!(exec.object_detected, "state {:?}, faults {:?}", exec.state, exec.faults);
    assert_eq!(exec.state, DriverState::Holding);
    assert!(exec.faults.is_empty(), "{:?}", exec.faults);
    // The fingers stopped on the object, not at their target inside it.
    for w in &exec.finger_widths_mm {
        assert!((w - width * 1e3).abs() < 5.0, "finger at {w} mm on a {} mm object", width * 1e3);
    }
}

#[test]
fn a_missing_model_names_the_fix() {
    let runner = RunnerCommand::transgrasp(env!("CARGO_BIN_EXE_transgrasp"));
    let e = LinkSession::start(
        &runner,
        Path::new("/nonexistent/mug.tgq"),
        Category::Mug,
        0,
        LinkSettings::default(),
    )
    .err()
    .expect("no model, no session");
    let text = format!("{e:#}");
    assert!(text.contains("export-onboard") && text.contains("--in-process"), "{text}");
}
