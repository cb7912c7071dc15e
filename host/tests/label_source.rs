//! `transgrasp label --source FILE` on a user's scan that is not in the category's canonical
//! frame (turned about z, off the origin, its base on z = 0 as a scanner leaves it): the labels
//! are made on the mesh placed in the frame the model's shapes are generated in, the placement
//! maps the user's file there, and the pipeline fits the source's code on that placed mesh.

use std::path::{Path, PathBuf};

use transgrasp::cli::label::{Args, run};
use transgrasp::grasps_file::GraspsFile;
use transgrasp::shapes::{Category, GeneratedShape};
use transgrasp::transfer::pipeline::CategoryAssets;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

/// The workspace's root (the host crate's parent).
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Largest distance (m) from the generated mug's surface accepted for a placed point: the
/// canonical fit finds the yaw within a few degrees and the axis within a few millimetres.
const PLACED_TOLERANCE: f32 = 0.006;

/// `transgrasp label --category mug --source FILE --count 3 --verify-seeds 1 --score-trials 0`
/// (the default frame, fit), into the system's temporary folder.
fn args(file: &Path) -> Args {
    Args {
        category: "mug".into(),
        source: Some(file.to_path_buf()),
        mesh_frame: transgrasp::cli::MeshFrame::Fit,
        models: root().join("assets/models"),
        gripper: "jaco2-2f".into(),
        count: 3,
        seed: 0,
        out: std::env::temp_dir().join("tg-label-source-unused.json"),
        verify_seeds: 1,
        approach_tries: 16,
        max_candidates: None,
        resolution: 96,
        free_floating: false,
        outer_fraction: 0.5,
        support_clearance: 0.005,
        score_trials: 0,
        max_single_wall_share: None,
        exact_collision: false,
    }
}

#[test]
fn a_users_mug_is_labelled_in_its_canonical_frame_and_the_placement_maps_the_file_there() {
    let dir = std::env::temp_dir().join(format!("tg-label-source-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mug = GeneratedShape::sample(Category::Mug, 5).unwrap();
    let mesh = mug.mesh(64).unwrap();
    let (lo, _) = mesh.bounding_box().unwrap();
    let (s, c) = 1.1f32.sin_cos();
    let moved = mesh
        .map_vertices(|v| [c * v[0] - s * v[1] + 0.031, s * v[0] + c * v[1] - 0.012, v[2] - lo[2]]);
    let file = dir.join("mug-3.obj");
    let mut bytes = Vec::new();
    transgrasp::shapes::dataset::write_obj(&mut bytes, &moved, "a mug as a scanner leaves it")
        .unwrap();
    std::fs::write(&file, bytes).unwrap();
    let labels = dir.join("labels");
    let out = labels.join("mug.json");
    run(Args { out: out.clone(), ..args(&file) }).unwrap();

    let written = GraspsFile::read(&out).unwrap();
    let object = written.header.object.clone().unwrap();
    let placed_from = object.placed_from.clone().expect("the placement in the header");
    assert_eq!(placed_from.file, file.display().to_string());
    // The placement takes the user's file back to where the generator had the mug.
    let motion = |p: [f32; 3]| -> [f32; 3] {
        let (r, t) = (&placed_from.rotation, &placed_from.translation);
        [0, 1, 2].map(|i| {
            (r[i][0] * f64::from(p[0])
                + r[i][1] * f64::from(p[1])
                + r[i][2] * f64::from(p[2])
                + t[i]) as f32
        })
    };
    let off = |p: [f32; 3]| mug.distance(&Vec3::new(p[0], p[1], p[2])).abs();
    let worst = moved.vertices.iter().map(|v| off(motion(*v))).fold(0.0f32, f32::max);
    assert!(worst < PLACED_TOLERANCE, "a placed vertex {worst} m off the mug's surface");
    // The labels are on the placed mesh, which is the mug where the generator had it.
    let placed_path = PathBuf::from(object.mesh.unwrap());
    assert_eq!(placed_path, labels.join("mug-source.obj"));
    let placed = transgrasp::mesh::load_mesh(&placed_path).unwrap();
    let worst = placed.vertices.iter().map(|v| off(*v)).fold(0.0f32, f32::max);
    assert!(worst < PLACED_TOLERANCE, "a vertex of the written source {worst} m off the mug");
    assert!(!written.grasps.is_empty());
    for g in &written.grasps {
        for p in [g.p1, g.p2] {
            let p = p.map(|v| v as f32);
            assert!(off(p) < PLACED_TOLERANCE, "a contact {p:?} {} m off the mug", off(p));
        }
    }
    // The pipeline takes the placed mesh as the source (not a generated mug by the file's
    // name, which ends in digits).
    let assets = CategoryAssets::load(
        Category::Mug,
        &root().join("assets/models"),
        &labels,
        &root().join("assets/onboard"),
        GripperGeometry::JACO2_2F,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert!(assets.notes.first().is_some_and(|n| n.contains("placed from")), "{:?}", assets.notes);

    // `trial` on the user's own file moves the labels back into its coordinates: they hold
    // there as on the placed mesh (the same trials, another frame).
    let held = |mesh: &Path| -> u64 {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_transgrasp"))
            .args(["trial", "--seed", "7", "--json", "--mesh"])
            .arg(mesh)
            .arg("--grasps")
            .arg(&out)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        report["successes"].as_u64().unwrap()
    };
    let on_placed = held(&placed_path);
    assert!(on_placed >= 2, "{on_placed} of {} held on the placed mesh", written.grasps.len());
    assert_eq!(held(&file), on_placed, "the labels on the user's file");

    // The placed source is in its frame already: labelled again, it is labelled as it is.
    let again = dir.join("again").join("mug.json");
    run(Args { source: Some(placed_path.clone()), out: again.clone(), count: 1, ..args(&file) })
        .unwrap();
    let object = GraspsFile::read(&again).unwrap().header.object.unwrap();
    assert!(object.placed_from.is_none(), "{object:?}");
    assert_eq!(object.mesh, Some(placed_path.display().to_string()));
    let _ = std::fs::remove_dir_all(&dir);
}
