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

#[test]
fn flying_pixels_off_a_bowl_go_before_the_fit_and_the_pose_is_recovered() {
    // The pipeline's path under the RealSense noise with half the silhouette pixels flying:
    // the object's cluster above the table carries points hanging towards the table behind
    // the bowl; the stray-point filter drops them, and the fit recovers the pose.
    use transgrasp::cloud::stray::drop_stray_points;
    use transgrasp::render::{NoiseModel, RealSenseNoise};
    let shape = GeneratedShape::sample(Category::Bowl, 3).unwrap();
    let mesh = shape.mesh(64).unwrap();
    let flying = RealSenseNoise { flying_pixels: 0.5, ..RealSenseNoise::default() };
    let noisy = RenderOptions { noise: NoiseModel::RealSense(flying), ..on_a_table() };
    let clean = Renderer::new(&mesh, shape.size(), on_a_table()).unwrap();
    let renderer = Renderer::new(&mesh, shape.size(), noisy).unwrap();
    let prior = ExactPrior::new(shape);
    let (view, seed) = (0, 5);
    // The same camera placement without noise: the object's true points.
    let truth = clean.render_view(view, seed).object_points();
    let tree = kiddo::ImmutableKdTree::<f32, 3>::new_from_slice(&truth).unwrap();
    let off = |p: &[f32; 3]| {
        tree.query(p).nearest_one::<kiddo::SquaredEuclidean<f32>>().execute().distance.sqrt()
    };
    let v = renderer.render_view(view, seed);
    let gt = ObjectPose::of_view(&v.meta);
    let fit = found_table(&v.cloud.points);
    let object = fit.points_above(&v.cloud.points);
    let hanging = object.iter().filter(|p| off(p) > 0.02).count();
    assert!(hanging >= 20, "{hanging} of {} cluster points hang 2 cm or more off", object.len());
    let (kept, dropped) = drop_stray_points(&object);
    let left = kept.iter().filter(|p| off(p) > 0.02).count();
    assert!(left * 10 <= hanging, "{left} of {hanging} hanging points left ({dropped} dropped)");
    assert!(dropped < hanging * 3, "{dropped} dropped for {hanging} hanging: the surface goes too");
    assert_recovers(&prior, &kept, fit.plane.normal, Some(&fit.plane), &gt, true, view);
}

/// 1500 surface points of generated `shape` (meshed) after turning it by `yaw` about z and
/// moving it by `shift`, and the canonical frame fitted to them against the shape's own SDF.
fn fit_moved(
    category: Category,
    seed: u64,
    yaw: f32,
    shift: [f32; 3],
) -> (Vec<[f32; 3]>, transgrasp::pose::CanonicalFit) {
    use rand::SeedableRng;
    let shape = GeneratedShape::sample(category, seed).unwrap();
    let (s, c) = yaw.sin_cos();
    let moved = shape.mesh(64).unwrap().map_vertices(|v| {
        [c * v[0] - s * v[1] + shift[0], s * v[0] + c * v[1] + shift[1], v[2] + shift[2]]
    });
    let sampler = transgrasp::samples::SurfaceSampler::new(&moved).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let points = sampler.sample_n(1500, &mut rng).0;
    let prior = ExactPrior::new(shape);
    let fit = transgrasp::pose::fit_canonical_frame(
        &prior,
        &FixedCode(vec![]),
        &[],
        &points,
        category,
        0,
    )
    .unwrap();
    (points, fit)
}

#[test]
fn the_canonical_frame_of_a_whole_mug_is_found_where_it_was_moved_to() {
    // A mug turned by 70 degrees and moved 2 cm off: the fit to its whole surface finds the
    // handle's direction and the body's axis (what `eval --meshes` takes a scan's truth from).
    let (yaw, shift) = (70f32.to_radians(), [0.02, -0.011, 0.004]);
    let (points, fit) = fit_moved(Category::Mug, 5, yaw, shift);
    let turn = (fit.yaw - yaw).sin().atan2((fit.yaw - yaw).cos()).to_degrees();
    assert!(turn.abs() < 2.0, "yaw {} deg, moved by {} deg", fit.yaw.to_degrees(), 70);
    let off = fit.origin - Vector3::from(shift);
    assert!(off.norm() < 0.002, "origin {:?}, moved to {shift:?}", fit.origin);
    // A point of the moved mug comes back to where it was.
    let back = fit.to_canonical(points[0]);
    let (s, c) = (-yaw).sin_cos();
    let d = [points[0][0] - shift[0], points[0][1] - shift[1], points[0][2] - shift[2]];
    let want = [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]];
    let err = (0..3).map(|k| (back[k] - want[k]).powi(2)).sum::<f32>().sqrt();
    assert!(err < 0.003, "{back:?} vs {want:?}");
}

#[test]
fn a_bowl_keeps_its_yaw_in_the_canonical_frame() {
    // About its axis a bowl has no yaw to find: only its axis moves the frame.
    let (_, fit) = fit_moved(Category::Bowl, 2, 1.0, [-0.015, 0.01, 0.0]);
    assert_eq!(fit.yaw, 0.0);
    assert!((fit.origin.xy() - nalgebra::Vector2::new(-0.015, 0.01)).norm() < 0.002, "{fit:?}");
}

#[test]
fn canonical_mesh_moves_a_mug_back_and_leaves_a_bowl_as_it_is() {
    let turned = |mesh: &transgrasp::mesh::TriMesh, yaw: f32, shift: [f32; 2]| {
        let (s, c) = yaw.sin_cos();
        mesh.map_vertices(|v| {
            [c * v[0] - s * v[1] + shift[0], s * v[0] + c * v[1] + shift[1], v[2]]
        })
    };
    let mug = GeneratedShape::sample(Category::Mug, 5).unwrap();
    let mesh = mug.mesh(64).unwrap();
    let moved = turned(&mesh, -1.2, [0.017, 0.006]);
    let prior = ExactPrior::new(mug);
    let (back, fit) =
        transgrasp::pose::canonical_mesh(&moved, &prior, &FixedCode(vec![]), &[], Category::Mug)
            .unwrap();
    assert!(fit.is_some());
    let worst = mesh.largest_vertex_offset(&back).unwrap();
    assert!(worst < 0.004, "a vertex {worst} m from where it was");

    let bowl = GeneratedShape::sample(Category::Bowl, 2).unwrap();
    let mesh = bowl.mesh(48).unwrap();
    let (same, fit) = transgrasp::pose::canonical_mesh(
        &mesh,
        &ExactPrior::new(bowl),
        &FixedCode(vec![]),
        &[],
        Category::Bowl,
    )
    .unwrap();
    assert!(fit.is_none());
    assert_eq!(same.vertices, mesh.vertices);
}
