//! Does the physics trial discriminate? On one source mesh and its labels file, runs the
//! reference protocol (with the default pose jitter) on:
//!
//! 1. `N` grasps of uniformly random orientation aimed at the object's centre: the contact
//!    line's midpoint starts at the mesh's bounding-box centre, at mid-finger depth, and the
//!    gripper backs off along its approach in 1 mm steps until it no longer overlaps the
//!    object (width half the stroke);
//! 2. the labelled grasps pushed 10 mm along their approach into the object, those of them
//!    that then overlap the object (start in collision), replayed exactly (no jitter, which
//!    could move a grasp out of the overlap);
//! 3. the labelled grasps on the same object made 500 times heavier, under a load (490 N)
//!    above what friction x grip force can hold (2 fingers x 1.0 x 70 N = 140 N);
//! 4. the labelled grasps as they are.
//!
//! Run: `cargo run --release -p transgrasp --example discrimination -- MESH LABELS [N] [SEED]`
//! (`STAB=N` sets the physics' stabilization iterations; `FRICTION=MU` the finger pads'
//! friction coefficient instead of the gripper file's; `PROTOCOL=lift-shake` runs the
//! stricter protocol instead of the reference one; `TABLE=C` puts the object on a table, as
//! labels made with a support are (`label` without `--free-floating`): a random grasp whose
//! opened palm or fingers reach below the mesh's lowest point plus `C` metres, at its
//! backed-off pose, cannot be executed and fails as starting in collision, the test the
//! labeller applies to its own candidates).

use std::path::PathBuf;
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transgrasp::grasps_file::GraspsFile;
use transgrasp::label::{gripper_lowest_z, load_object_mesh, to_sim_pose};
use transgrasp::mesh::UpAxis;
use transgrasp_sim::trial::{ReferenceProtocol, gripper_overlaps};
use transgrasp_sim::{
    DecompositionCache, GraspPose, PreparedObject, Protocol, TrialSettings, VhacdSettings,
    run_batch,
};

fn rate(
    name: &str,
    outcomes: &[Result<transgrasp_sim::TrialOutcome, transgrasp_sim::SimError>],
    started: Instant,
) {
    let ok = outcomes.iter().filter(|o| o.as_ref().is_ok_and(|o| o.success)).count();
    let mut reasons = std::collections::BTreeMap::new();
    for o in outcomes.iter().flatten() {
        *reasons.entry(o.reason.name()).or_insert(0) += 1;
    }
    println!(
        "{name}: {ok} / {} held ({:.1}%) in {:.1} s; {reasons:?}",
        outcomes.len(),
        100.0 * ok as f64 / outcomes.len().max(1) as f64,
        started.elapsed().as_secs_f64()
    );
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 3, "usage: discrimination MESH LABELS [N] [SEED]");
    let (mesh, _) =
        load_object_mesh(&PathBuf::from(&args[1]), UpAxis::Z).map_err(anyhow::Error::msg)?;
    let file = GraspsFile::read(&PathBuf::from(&args[2]))?;
    let n: usize = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(1000);
    let seed: u64 = args.get(4).and_then(|a| a.parse().ok()).unwrap_or(3);
    let mut gripper = transgrasp::gripper::load(&file.header.gripper)?.geometry;
    // FRICTION=MU: the finger pads' friction coefficient instead of the gripper file's (how much
    // of each figure the friction cone decides).
    if let Some(mu) = std::env::var("FRICTION").ok().and_then(|v| v.parse::<f32>().ok()) {
        anyhow::ensure!(mu > 0.0 && mu <= 5.0, "FRICTION={mu}: give a coefficient in (0, 5]");
        gripper.friction = mu;
    }
    let (lo, hi) = mesh.vertices.iter().fold(([f32::MAX; 3], [f32::MIN; 3]), |(lo, hi), v| {
        ([0, 1, 2].map(|i| lo[i].min(v[i])), [0, 1, 2].map(|i| hi[i].max(v[i])))
    });
    let centre = [0, 1, 2].map(|i| 0.5 * (lo[i] + hi[i]));
    let object =
        PreparedObject::new(mesh, &VhacdSettings::default(), &DecompositionCache::in_memory())?;
    let protocol = match std::env::var("PROTOCOL").as_deref() {
        Ok("lift-shake") => Protocol::lift_shake(),
        Ok("reference") | Err(_) => Protocol::reference(),
        Ok(other) => anyhow::bail!("PROTOCOL={other}: expected reference or lift-shake"),
    };
    let mut settings = TrialSettings::default();
    // STAB=N: the physics' stabilization iterations (to compare with rapier's default, 1).
    if let Some(n) = std::env::var("STAB").ok().and_then(|v| v.parse().ok()) {
        settings.physics.stabilization_iterations = n;
    }

    // 1. Random orientations aimed at the centre.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let depth = 0.5 * (gripper.finger_base_z + gripper.finger_tip_z);
    let random: Vec<GraspPose> = (0..n)
        .map(|_| {
            // A uniformly random rotation from a unit quaternion (Shoemake).
            let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
            let tau = std::f32::consts::TAU;
            let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
            let q = [
                a * (tau * u2).sin(),
                a * (tau * u2).cos(),
                b * (tau * u3).sin(),
                b * (tau * u3).cos(),
            ];
            let [x, y, z, w] = q;
            let m =
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
                    .to_rotation_matrix();
            let r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)]));
            let mut g = GraspPose {
                rotation: r,
                translation: [0, 1, 2].map(|i| centre[i] - depth * r[i][2]),
                width: 0.5 * gripper.stroke,
            };
            for _ in 0..500 {
                if !gripper_overlaps(&object, &gripper, &g).unwrap_or(true) {
                    break;
                }
                for i in 0..3 {
                    g.translation[i] -= 0.001 * r[i][2];
                }
            }
            g
        })
        .collect();
    // TABLE=C: the random grasps in the labels' world, the object standing on a table.
    let table: Option<f32> = match std::env::var("TABLE") {
        Err(_) => None,
        Ok(v) => Some(v.parse().map_err(|_| {
            anyhow::anyhow!("TABLE={v}: give the clearance above the table in metres, e.g. 0")
        })?),
    };
    let started = Instant::now();
    let mut outcomes = run_batch(&object, &gripper, &random, &protocol, &settings, seed);
    if let Some(clearance) = table {
        let support = lo[2] + clearance;
        let mut below = 0usize;
        for (g, o) in random.iter().zip(outcomes.iter_mut()) {
            let pose = transgrasp_onboard::grasp::GraspPose {
                rotation: transgrasp_onboard::grasp::Mat3::from_fn(|i, j| g.rotation[i][j]),
                translation: transgrasp_onboard::sdf::Vec3::new(
                    g.translation[0],
                    g.translation[1],
                    g.translation[2],
                ),
                width: g.width,
            };
            if gripper_lowest_z(&gripper, &pose, gripper.approach_opening(g.width)) < support {
                below += 1;
                if let Ok(o) = o {
                    o.success = false;
                    o.reason = transgrasp_sim::TrialReason::InitialCollision;
                }
            }
        }
        println!("random grasps reaching below the table ({clearance} m above it): {below}");
    }
    rate("random orientation at the centre", &outcomes, started);

    let labels: Vec<GraspPose> = file.grasps.iter().map(|g| to_sim_pose(&g.to_pose())).collect();
    // 2. Pushed into the object.
    let pushed: Vec<GraspPose> = labels
        .iter()
        .map(|g| {
            let mut g = *g;
            for i in 0..3 {
                g.translation[i] += 0.01 * g.rotation[i][2];
            }
            g
        })
        .filter(|g| gripper_overlaps(&object, &gripper, g).unwrap_or(false))
        .collect();
    let started = Instant::now();
    rate(
        "labels pushed 10 mm in (start in collision)",
        &run_batch(&object, &gripper, &pushed, &protocol, &TrialSettings::exact(), seed),
        started,
    );

    // 3. Heavier than the grip can hold.
    let heavy = Protocol::Reference(ReferenceProtocol {
        load_n: 490.0,
        object_mass_kg: 50.0,
        ..Default::default()
    });
    let started = Instant::now();
    rate(
        "labels, 50 kg object under 490 N",
        &run_batch(&object, &gripper, &labels, &heavy, &settings, seed),
        started,
    );

    // 4. As labelled.
    let started = Instant::now();
    rate(
        "labels as they are",
        &run_batch(&object, &gripper, &labels, &protocol, &settings, seed),
        started,
    );
    Ok(())
}
