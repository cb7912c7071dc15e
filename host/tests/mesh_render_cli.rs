//! End-to-end checks of mesh import and rendering: the scanned meshes of `shared/meshes/real`
//! import and get a right SDF sign, `transgrasp render` repeats byte for byte, and bad input
//! exits with code 2 and a message instead of a panic.

use std::path::{Path, PathBuf};
use std::process::Command;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transgrasp::cli::import::{collect_mesh_files, import_one};
use transgrasp::mesh::inside_ray_parity::RayParity;
use transgrasp::mesh::{MeshSdf, TriMesh, UpAxis, save_mesh};

/// Required sign agreement of MeshSdf with ray parity on the scans (issue 2).
const MIN_SIGN_AGREEMENT: f64 = 0.99;
/// Points per mesh of the sign test here (the measurement uses 100k).
const SIGN_POINTS: usize = 3000;
/// Sizes (bounding-box diagonals, metres) the scans must come out with: they span 0.116 m (the
/// 5-HTP pill bottle) to 0.303 m (the serving bowl, 20.8 x 20.9 x 6.9 cm in the folder's README),
/// so this catches unit mistakes (millimetres, centimetres), not the scans' real spread.
const SCAN_SIZE: std::ops::Range<f32> = 0.05..0.5;

fn real_meshes_dir() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/meshes/real");
    d.exists().then_some(d)
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("transgrasp-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn transgrasp(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_transgrasp")).args(args).output().unwrap()
}

#[test]
fn the_seven_scans_import_weld_and_get_the_right_sign() {
    let Some(dir) = real_meshes_dir() else {
        eprintln!("shared/meshes/real not found beside the repository: scan test skipped");
        return;
    };
    let files = collect_mesh_files(&[dir]).unwrap();
    assert_eq!(files.len(), 7, "{files:?}");
    for (k, f) in files.iter().enumerate() {
        let (object, frame, clean, report) = import_one(f, UpAxis::Z).unwrap();
        assert!(clean.vertices_after < clean.vertices_before, "{f:?}: seams welded");
        assert!(
            report.components >= 1 && SCAN_SIZE.contains(&frame.size),
            "{f:?}: {report:?} {frame:?}"
        );
        let (lo, hi) = object.bounding_box().unwrap();
        for a in 0..3 {
            assert!((lo[a] + hi[a]).abs() < 1e-5, "{f:?}: centred");
        }
        let sdf = MeshSdf::new(&object).unwrap();
        let parity = RayParity::new(&object, 5, k as u64).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(k as u64);
        let pad = 0.1 * frame.size;
        let agree = (0..SIGN_POINTS)
            .filter(|_| {
                let p = [0, 1, 2].map(|a| rng.random_range(lo[a] - pad..hi[a] + pad));
                sdf.is_inside(p) == parity.is_inside(p)
            })
            .count();
        assert!(
            agree as f64 >= MIN_SIGN_AGREEMENT * SIGN_POINTS as f64,
            "{f:?}: {agree}/{SIGN_POINTS}"
        );
    }
}

#[test]
fn render_repeats_byte_for_byte_and_writes_pose_json() {
    let dir = temp_dir("render");
    let mesh = dir.join("box.obj");
    save_mesh(&TriMesh::cuboid([0.3, 0.2, 0.05], [0.04, 0.03, 0.05]), &mesh).unwrap();
    let run = |out: &str, seed: &str| {
        let out = dir.join(out);
        let o = transgrasp(&[
            "render",
            "--mesh",
            mesh.to_str().unwrap(),
            "--views",
            "2",
            "--seed",
            seed,
            "--out",
            out.to_str().unwrap(),
            "--table",
            "--noise",
            "realsense",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let (a, b, c) = (run("a", "5"), run("b", "5"), run("c", "6"));
    for name in ["view_000.ply", "view_000.json", "view_001.ply", "view_001.json"] {
        let x = std::fs::read(a.join(name)).unwrap();
        assert_eq!(x, std::fs::read(b.join(name)).unwrap(), "{name}: same seed same bytes");
        assert_ne!(x, std::fs::read(c.join(name)).unwrap(), "{name}: another seed another view");
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("view_000.json")).unwrap()).unwrap();
    assert_eq!(meta["intrinsics"]["width"], 640);
    assert!(meta["object_to_camera"]["rotation"].is_array());
    let cloud = transgrasp::cloud::load_cloud(a.join("view_000.ply")).unwrap();
    assert_eq!(cloud.len() as u64, meta["points"].as_u64().unwrap());
}

#[test]
fn bad_input_exits_with_code_two_and_a_message() {
    let dir = temp_dir("bad");
    let garbage = dir.join("garbage.stl");
    std::fs::write(&garbage, b"not a mesh").unwrap();
    let garbage_ply = dir.join("garbage.ply");
    std::fs::write(&garbage_ply, b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n").unwrap();
    let binary_obj = dir.join("binary.obj");
    std::fs::write(&binary_obj, [0u8, 159, 146, 150, 0, 1, 2, 3]).unwrap();
    let empty = dir.join("empty.obj");
    std::fs::write(&empty, b"").unwrap();
    let nan = dir.join("nan.obj");
    std::fs::write(&nan, b"v 0 0 0\nv NaN 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let flat = dir.join("flat.obj");
    std::fs::write(&flat, b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n").unwrap();
    let out = dir.join("out");
    let out = out.to_str().unwrap();
    let cases: [(PathBuf, &str); 8] = [
        (dir.join("missing.obj"), "cannot read"),
        (dir.join("mesh.fbx"), "unsupported mesh file extension"),
        (garbage, "not a valid STL"),
        (garbage_ply, "not a valid PLY"),
        (binary_obj, "not a valid OBJ"),
        (empty, "no triangles"),
        (nan, "not finite"),
        (flat, "zero area"),
    ];
    for (mesh, needle) in cases {
        for args in [
            vec!["render", "--mesh", mesh.to_str().unwrap(), "--out", out],
            vec!["shapes", "import", "--category", "mug", mesh.to_str().unwrap(), "--out", out],
        ] {
            let o = transgrasp(&args);
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
            assert!(err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
        }
    }
}

#[test]
fn flying_pixels_need_the_realsense_noise_and_a_probability() {
    let dir = temp_dir("flying");
    let mesh = dir.join("box.obj");
    save_mesh(&TriMesh::cuboid([0.3, 0.2, 0.05], [0.04, 0.03, 0.05]), &mesh).unwrap();
    let out = dir.join("out");
    let render = |extra: &[&str]| {
        let mut args =
            vec!["render", "--mesh", mesh.to_str().unwrap(), "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        transgrasp(&args)
    };
    for (extra, needle) in [
        (&["--flying-pixels", "0.3"][..], "add --noise realsense"),
        (&["--noise", "realsense", "--flying-pixels", "2"][..], "from 0 to 1"),
    ] {
        let o = render(extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(needle) && !err.contains("panicked"), "{extra:?}: {err}");
    }
    let o = render(&["--table", "--noise", "realsense", "--flying-pixels", "0.5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn import_writes_object_frame_meshes_and_a_manifest() {
    let dir = temp_dir("import");
    let src = dir.join("src/abc/models");
    std::fs::create_dir_all(&src).unwrap();
    // A y-up box standing on y = 0.
    save_mesh(
        &TriMesh::cuboid([0.0, 0.1, 0.0], [0.03, 0.1, 0.04]),
        src.join("model_normalized.obj"),
    )
    .unwrap();
    let out = dir.join("out");
    let o = transgrasp(&[
        "shapes",
        "import",
        "--category",
        "mug",
        "--up",
        "y",
        dir.join("src").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = transgrasp::mesh::load_mesh(out.join("abc.obj")).unwrap();
    let (lo, hi) = m.bounding_box().unwrap();
    assert!((hi[2] - lo[2] - 0.2).abs() < 1e-5, "y became z");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["meshes"][0]["name"], "abc");
    assert_eq!(manifest["meshes"][0]["watertight"], true);
}
