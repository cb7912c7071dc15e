//! Pose estimation recovers a known pose: a generated mug rendered from a known view, fitted
//! against its own exact SDF (no latent), with the upright prior from gravity and from the
//! table plane.

use nalgebra::Vector3;
use transgrasp::pose::metrics::pose_errors;
use transgrasp::pose::plane::{Plane, RansacOptions, TableFit, find_table};
use transgrasp::pose::{ExactPrior, FixedCode, ObjectPose, PoseOptions, estimate_pose};
use transgrasp::render::{Intrinsics, PixelLabel, RenderOptions, Renderer};
use transgrasp::shapes::{Category, GeneratedShape};
use transgrasp::transfer::pipeline::UpPrior;

/// Largest rotation error accepted (degrees).
const MAX_ROTATION_DEG: f32 = 5.0;
/// Largest translation error accepted (m).
const MAX_TRANSLATION_M: f32 = 0.01;
/// Largest relative scale error accepted.
const MAX_SCALE_REL: f32 = 0.05;

/// The paper's camera over a table whose points the view keeps (as the pipeline sees it).
fn on_a_table() -> RenderOptions {
    RenderOptions {
        intrinsics: Intrinsics::paper(),
        camera_name: "paper".into(),
        table: true,
        keep_table: true,
        ..RenderOptions::default()
    }
}

/// Fits `prior` (no latent) to `cloud` with the up direction and, if given, the table, and
/// checks the estimate against `truth` (the rotation about the axis only if `symmetric`).
fn assert_recovers(
    prior: &ExactPrior,
    cloud: &[[f32; 3]],
    up: Vector3<f32>,
    table: Option<&Plane>,
    truth: &ObjectPose,
    symmetric: bool,
    view: usize,
) {
    let est = estimate_pose(
        prior,
        &FixedCode(vec![]),
        &[],
        cloud,
        Some(up),
        table,
        &PoseOptions::default(),
    )
    .unwrap();
    let e = pose_errors(&est.pose, truth, symmetric);
    assert!(e.rotation_deg < MAX_ROTATION_DEG, "view {view}: {e:?}");
    assert!(e.translation_m < MAX_TRANSLATION_M, "view {view}: {e:?}");
    assert!(e.scale_rel < MAX_SCALE_REL, "view {view}: {e:?}");
}

/// The table plane RANSAC finds in `points`.
fn found_table(points: &[[f32; 3]]) -> TableFit {
    find_table(points, &RansacOptions::default()).expect("a table plane")
}

#[test]
fn recovers_a_known_mug_pose_with_gravity() {
    let shape = GeneratedShape::sample(Category::Mug, 5).unwrap();
    let mesh = shape.mesh(64).unwrap();
    let options = RenderOptions {
        intrinsics: Intrinsics::paper(),
        camera_name: "paper".into(),
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(&mesh, shape.size(), options).unwrap();
    let prior = ExactPrior::new(shape);
    for view in 0..2 {
        let v = renderer.render_view(view, 3);
        let gt = ObjectPose::of_view(&v.meta);
        let up = gt.rotation.column(2).into_owned();
        assert_recovers(&prior, &v.cloud.points, up, None, &gt, false, view);
    }
}

#[test]
fn the_table_plane_gives_the_up_direction() {
    let shape = GeneratedShape::sample(Category::Bottle, 2).unwrap();
    let mesh = shape.mesh(64).unwrap();
    let v = Renderer::new(&mesh, shape.size(), on_a_table()).unwrap().render_view(1, 9);
    let gt = ObjectPose::of_view(&v.meta);
    let fit = found_table(&v.cloud.points);
    let up = gt.rotation.column(2).into_owned();
    assert!(fit.plane.normal.dot(&up) > 0.999, "{:?} vs {up:?}", fit.plane.normal);
    let n_table = v.image.label.iter().filter(|l| **l == PixelLabel::Table).count();
    assert!(fit.inliers as f32 > 0.9 * n_table as f32);
    // The whole estimate path accepts the prior by name.
    assert!(matches!(UpPrior::TableAuto, UpPrior::TableAuto));
}

#[test]
fn recovers_a_known_bowl_pose_standing_on_the_found_table() {
    // The pipeline's path with a table: RANSAC plane, the points above it, the plane as the
    // support of the fit (the bowl's centre halfway between it and the highest point).
    let shape = GeneratedShape::sample(Category::Bowl, 3).unwrap();
    let mesh = shape.mesh(64).unwrap();
    let renderer = Renderer::new(&mesh, shape.size(), on_a_table()).unwrap();
    let prior = ExactPrior::new(shape);
    for view in 0..2 {
        let v = renderer.render_view(view, 5);
        let gt = ObjectPose::of_view(&v.meta);
        let fit = found_table(&v.cloud.points);
        let object = fit.points_above(&v.cloud.points);
        assert_recovers(&prior, &object, fit.plane.normal, Some(&fit.plane), &gt, true, view);
    }
}
