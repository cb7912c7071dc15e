//! Diagnosis of the pose search on one generated test view (the view `transgrasp eval --seed
//! SEED` renders for its object INDEX; object points by the renderer's labels, the true up):
//! the estimate's errors (and its signed yaw error, and the camera's azimuth about the axis
//! from the handle: which side of the handle the view sees), its size against the truth and its
//! translation error along and across the up axis, how high it and the truth put the object's
//! origin above the table plane the pipeline's RANSAC finds (and the highest observed point's),
//! the z extent of the estimate's code against the truth's, the decoder's and encoder's
//! timings, and the SDF and free-space costs of STEPS yaws about the true pose.
//!
//! `cargo run --release -p transgrasp --example pose_debug -- CATEGORY INDEX SEED`
//!
//! Environment: STEPS (yaws swept, 12), DUMP (free-space residuals at the truth, and
//! /tmp/view.pgm), RUST_LOG=transgrasp=debug (every hypothesis), and PoseOptions overrides:
//! JOINT, POSE_IT, HUBER, FIT, MARGIN (turns the depth test on), FREE_W, PRE_IT, PRE_H,
//! REFINE_H, YAWS, SEP, PRE_FREE, PRIOR, SUPPORT (the support term's weight; 0 turns it off).
use nalgebra::{Rotation3, Vector3};
use transgrasp::cli::eval::{view_options, view_seed};
use transgrasp::nn::io::ShapeModel;
use transgrasp::pose::metrics::pose_errors;
use transgrasp::pose::{DifPrior, ObjectPose, PoseOptions, pose_costs};
use transgrasp::render::{NoiseModel, Renderer};
use transgrasp::shapes::Category;
use transgrasp::shapes::dataset::build;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let category: Category =
        a.get(1).map_or("mug", |s| s.as_str()).parse().map_err(anyhow::Error::msg)?;
    let index: usize = a.get(2).map_or(Ok(0), |s| s.parse())?;
    let seed: u64 = a.get(3).map_or(Ok(0), |s| s.parse())?;
    let model = ShapeModel::load(std::path::Path::new("assets/models"), category.name())?;
    let p = model
        .test_shapes(category, index + 1)
        .into_iter()
        .nth(index)
        .ok_or_else(|| anyhow::anyhow!("no test shape {index}"))?;
    let shape = build(category, &p)?;
    let mesh = shape.mesh(shape.recommended_resolution(64))?;
    // The view `transgrasp eval --seed SEED` renders for its object `index`.
    let seed = view_seed(seed, index);
    let view =
        Renderer::new(&mesh, shape.size(), view_options(NoiseModel::None))?.render_view(0, seed);
    let pts = view.object_points();
    let gt = ObjectPose::of_view(&view.meta);
    let encoder = model.encoder.as_ref().ok_or_else(|| anyhow::anyhow!("no encoder"))?;
    let canonical: Vec<[f32; 3]> = pts
        .iter()
        .map(|p| {
            let q = gt.to_shape(&Vector3::from(*p));
            [q.x, q.y, q.z]
        })
        .collect();
    let z = encoder.encode(&canonical)?;
    let prior = DifPrior::new(&model.dif);
    let env = |k: &str| std::env::var(k).ok().and_then(|s| s.parse::<f32>().ok());
    let mut opts = PoseOptions::default();
    if let Some(v) = env("JOINT") {
        opts.joint_iterations = v as usize;
    }
    if let Some(v) = env("POSE_IT") {
        opts.pose_iterations = v as usize;
    }
    if let Some(v) = env("HUBER") {
        opts.huber = v;
    }
    if let Some(v) = env("FIT") {
        opts.fit_points = v as usize;
    }
    if let Some(v) = env("MARGIN") {
        opts.free_space_margin = Some(v);
    }
    if let Some(v) = env("FREE_W") {
        opts.free_space_weight = v;
    }
    if let Some(v) = env("PRE_IT") {
        opts.prealign_iterations = v as usize;
    }
    if let Some(v) = env("REFINE_H") {
        opts.refine_hypotheses = v as usize;
    }
    if let Some(v) = env("YAWS") {
        opts.yaw_hypotheses = v as usize;
        opts.prealign_hypotheses = v as usize;
    }
    if let Some(v) = env("PRE_H") {
        opts.prealign_hypotheses = v as usize;
    }
    if let Some(v) = env("SEP") {
        opts.min_yaw_separation = v;
    }
    if let Some(v) = env("PRE_FREE") {
        opts.prealign_free_space = v > 0.0;
    }
    if let Some(v) = env("PRIOR") {
        opts.latent_prior = v;
    }
    if let Some(v) = env("SUPPORT") {
        opts.support_weight = v;
    }
    // The table plane as the pipeline finds it (the view keeps the table's points), to say
    // how high the estimate puts the object.
    let table = transgrasp::pose::plane::find_table(
        &view.cloud.points,
        &transgrasp::pose::plane::RansacOptions::default(),
    )
    .map(|f| f.plane);
    let handle = pts
        .iter()
        .filter(|p| {
            let o = gt.camera_to_object(&Vector3::from(**p));
            shape.semantics(&transgrasp_onboard::Vec3::new(o.x, o.y, o.z)).0
                == transgrasp::shapes::Part::Handle
        })
        .count();
    println!("{} points ({handle} on the handle); test shape {}", pts.len(), p.index);
    let mean = model.mean_code();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .init();
    let up = gt.rotation.column(2).into_owned();
    {
        use transgrasp::pose::ShapePrior;
        let t = std::time::Instant::now();
        let n = prior.surface_samples(&z, 400).len();
        println!("surface samples: {n} in {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        let enc_pts: Vec<[f32; 3]> = canonical.clone();
        let t = std::time::Instant::now();
        let _ = encoder.encode(&enc_pts)?;
        println!("encoder: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        let t = std::time::Instant::now();
        let _ = prior.sdf_grad(&z, &enc_pts[..160]);
        println!("sdf_grad 160: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
        let t = std::time::Instant::now();
        let _ = prior.sdf(&z, &enc_pts[..160]);
        println!("sdf 160: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
        let many: Vec<[f32; 3]> =
            (0..20).flat_map(|_| enc_pts.iter().copied()).take(50_000).collect();
        let t = std::time::Instant::now();
        let _ = prior.sdf(&z, &many);
        println!("sdf {}: {:.2} ms", many.len(), t.elapsed().as_secs_f64() * 1e3);
        let t = std::time::Instant::now();
        let _ = prior.sdf_grad(&z, &many);
        println!("sdf_grad {}: {:.2} ms", many.len(), t.elapsed().as_secs_f64() * 1e3);
    }
    println!("truth yaw_deg {:.1}", gt.rotation[(1, 0)].atan2(gt.rotation[(0, 0)]).to_degrees());
    let est = transgrasp::pose::estimate_pose(
        &prior,
        &transgrasp::transfer::pipeline::EncoderInit(encoder),
        &mean,
        &pts,
        Some(up),
        table.as_ref(),
        &opts,
    )?;
    let rel = gt.rotation.transpose() * est.pose.rotation;
    println!(
        "estimate: {:?} signed yaw {:+.1} deg",
        pose_errors(&est.pose, &gt, false),
        rel[(1, 0)].atan2(rel[(0, 0)]).to_degrees()
    );
    // Where the camera is about the object's axis, from the handle's side (+x): which face of
    // the handle it sees.
    let cam = gt.rotation.transpose() * -gt.translation;
    println!("camera azimuth from the handle {:+.1} deg", cam.y.atan2(cam.x).to_degrees());
    // Where the error lies: along the up axis or across it, and the scale.
    let dt = est.pose.translation - gt.translation;
    println!(
        "size {:.4} m (true {:.4}); translation error {:.1} mm up, {:.1} mm across; table {}",
        est.pose.scale,
        gt.scale,
        dt.dot(&up) * 1e3,
        (dt - up * dt.dot(&up)).norm() * 1e3,
        if table.is_some() { "found" } else { "not found" }
    );
    {
        // The z extent of the estimate's and the truth's codes (shape space): how tall a shape
        // each describes, against the true mesh's extent printed below.
        use transgrasp::pose::ShapePrior;
        let extent = |code: &[f32]| {
            let s = prior.surface_samples(code, 400);
            let lo = s.iter().map(|m| m.point[2]).fold(f32::INFINITY, f32::min);
            let hi = s.iter().map(|m| m.point[2]).fold(f32::NEG_INFINITY, f32::max);
            (lo, hi)
        };
        let ((a, b), (c, d)) = (extent(&est.latent), extent(&z));
        println!(
            "surface z extent (of the size): estimate's code {a:.3} .. {b:.3}, the encoder's code \
             at the truth {c:.3} .. {d:.3}"
        );
    }
    if let Some(t) = &table {
        println!(
            "centre above the table: estimate {:.1} mm, truth {:.1} mm; table normal . up {:.4}",
            t.distance(&est.pose.translation) * 1e3,
            t.distance(&gt.translation) * 1e3,
            t.normal.dot(&up)
        );
        let top =
            pts.iter().map(|p| t.distance(&Vector3::from(*p))).fold(f32::NEG_INFINITY, f32::max);
        let (zlo, zhi) = mesh
            .vertices
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(v[2]), b.max(v[2])));
        println!(
            "highest observed point {:.1} mm above the table; the true mesh spans z {:.1} .. {:.1} mm \
             (object frame), {:.3} .. {:.3} of the size",
            top * 1e3,
            zlo * 1e3,
            zhi * 1e3,
            zlo / gt.scale,
            zhi / gt.scale
        );
    }
    if std::env::var("DUMP").is_ok() {
        use transgrasp::pose::ShapePrior;
        use transgrasp::pose::freespace::ViewMap;
        let view =
            ViewMap::new(&pts.iter().map(|p| Vector3::from(*p)).collect::<Vec<_>>()).unwrap();
        for m in prior.surface_samples(&z, 400) {
            let x = Vector3::from(m.point);
            let p = gt.rotation * x * gt.scale + gt.translation;
            let n = gt.rotation * Vector3::from(m.normal);
            if let Some(r) = view.residual(&p, &n, opts.free_space_margin)
                && r > 0.0
            {
                {
                    let o = x * gt.scale;
                    println!(
                        "r {:.4} at object ({:+.3}, {:+.3}, {:+.3}) radius {:.3} normal ({:+.2}, {:+.2}, {:+.2})",
                        r,
                        o.x,
                        o.y,
                        o.z,
                        (o.x * o.x + o.y * o.y).sqrt(),
                        m.normal[0],
                        m.normal[1],
                        m.normal[2]
                    );
                }
            }
        }
        println!("true bounds {:?}", mesh.bounding_box());
        let marks: Vec<Vector3<f32>> = prior
            .surface_samples(&z, 400)
            .iter()
            .filter_map(|m| {
                let p = gt.rotation * Vector3::from(m.point) * gt.scale + gt.translation;
                let n = gt.rotation * Vector3::from(m.normal);
                view.residual(&p, &n, opts.free_space_margin).map(|_| p)
            })
            .collect();
        std::fs::write("/tmp/view.pgm", view.to_pgm(&marks))?;
    }
    if std::env::var("FINE").is_ok() {
        // Around the truth, 1-degree yaws, at the truth's translation and scale: the cost with
        // the encoder's code at the truth, and with the estimate's code (where each one's
        // minimum lies says whether the code and the yaw trade against each other).
        let (ce, fe) = pose_costs(&prior, &est.latent, &pts, &est.pose, &opts);
        println!("at the estimate: sdf {ce:.3e} free {fe:.3e}");
        for k in -12..=12 {
            let yaw = (k as f32).to_radians();
            let r = gt.rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).into_inner();
            let hyp = ObjectPose { rotation: r, ..gt };
            let (c, f) = pose_costs(&prior, &z, &pts, &hyp, &opts);
            let hyp_e = ObjectPose { rotation: r, ..est.pose };
            let (c2, f2) = pose_costs(&prior, &est.latent, &pts, &hyp_e, &opts);
            // The view mirrored through the hypothesis' xz plane (a mug is mirror symmetric).
            let mirrored: Vec<[f32; 3]> = pts
                .iter()
                .map(|p| {
                    let mut o =
                        hyp_e.rotation.transpose() * (Vector3::from(*p) - hyp_e.translation);
                    o.y = -o.y;
                    let w = hyp_e.rotation * o + hyp_e.translation;
                    [w.x, w.y, w.z]
                })
                .collect();
            let (cm, _) = pose_costs(&prior, &est.latent, &mirrored, &hyp_e, &opts);
            println!(
                "yaw {k:+3} deg: truth's code sdf {c:.3e} free {f:.3e} | estimate's code at its translation, size: sdf {c2:.3e} free {f2:.3e} mirrored sdf {cm:.3e} both {:.3e}",
                c2 + cm
            );
        }
    }
    if std::env::var("SMOOTH").is_ok() {
        // Yaws about the estimate (1 deg steps, +-24), the cost the fit minimises (sdf +
        // free-space weight x free) with the estimate's code, smoothed over +-W deg; the yaw
        // error at each smoothed cost's minimum within +-12 deg.
        let cost: Vec<f32> = (-24..=24)
            .map(|k: i32| {
                let r = est.pose.rotation
                    * Rotation3::from_axis_angle(&Vector3::z_axis(), (k as f32).to_radians())
                        .into_inner();
                let (c, f) = pose_costs(
                    &prior,
                    &est.latent,
                    &pts,
                    &ObjectPose { rotation: r, ..est.pose },
                    &opts,
                );
                c + opts.free_space_weight * f
            })
            .collect();
        let mut line = String::new();
        for w in [0i32, 2, 4, 6, 8] {
            let smoothed = |k: i32| -> f32 {
                (-w..=w).map(|u| cost[(k + u + 24) as usize]).sum::<f32>() / (2 * w + 1) as f32
            };
            let best = (-12..=12).min_by(|a, b| smoothed(*a).total_cmp(&smoothed(*b))).unwrap_or(0);
            let r = est.pose.rotation
                * Rotation3::from_axis_angle(&Vector3::z_axis(), (best as f32).to_radians())
                    .into_inner();
            let rel = gt.rotation.transpose() * r;
            line += &format!(" W{w}: {:+.1}", rel[(1, 0)].atan2(rel[(0, 0)]).to_degrees());
        }
        println!("smoothed yaw error:{line}");
    }
    let steps: usize = std::env::var("STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(12);
    for k in 0..steps {
        let yaw = std::f32::consts::TAU * k as f32 / steps as f32;
        let r = gt.rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).into_inner();
        let hyp = ObjectPose { rotation: r, ..gt };
        let (c, f) = pose_costs(&prior, &z, &pts, &hyp, &opts);
        let (cm, fm) = pose_costs(&prior, &mean, &pts, &hyp, &opts);
        println!(
            "yaw {:>5.0} deg: sdf {:.3e}  free {:.3e}  sum {:.3e} | mean code: sdf {:.3e} free {:.3e} ({:.1} deg)",
            yaw.to_degrees(),
            c,
            f,
            c + opts.free_space_weight * f,
            cm,
            fm,
            pose_errors(&hyp, &gt, false).rotation_deg
        );
    }
    Ok(())
}
