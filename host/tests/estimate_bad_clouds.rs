//! `transgrasp estimate` on bad clouds fails (exit code 2) or degrades with a clear message:
//! empty, non-finite, 3 points; 10^7 points are subsampled.

use std::path::PathBuf;
use std::process::Command;

use transgrasp::transfer::pipeline::{MAX_WORKING_POINTS, prepare_cloud};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tg-estimate-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn ply(points: &[[&str; 3]]) -> String {
    let mut s = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    );
    for p in points {
        s.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
    }
    s
}

fn run_estimate(name: &str, text: &str) -> (i32, String) {
    let dir = tmp(name);
    let cloud = dir.join("cloud.ply");
    std::fs::write(&cloud, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_transgrasp"))
        .args(["estimate", "--category", "mug", "--gravity", "0,1,0", "--cloud"])
        .arg(&cloud)
        .arg("--out")
        .arg(dir.join("grasps.json"))
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn empty_cloud_is_refused_with_a_fix() {
    let (code, err) = run_estimate("empty", &ply(&[]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("empty"), "{err}");
}

#[test]
fn non_finite_points_are_refused_by_the_reader_and_dropped_in_memory() {
    let (code, err) = run_estimate("nan", &ply(&[["nan", "0", "0.5"], ["0", "0", "0.5"]]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not finite"), "{err}");
    let mut pts = vec![[0.01f32, 0.02, 0.6]; 100];
    pts[3] = [f32::NAN, 0.0, 0.6];
    let p = prepare_cloud(&pts, 0).unwrap();
    assert_eq!(p.points.len(), 99);
    assert!(p.notes[0].contains("non-finite"));
}

#[test]
fn three_points_are_too_few() {
    let (code, err) = run_estimate(
        "three",
        &ply(&[["0", "0", "0.5"], ["0.01", "0", "0.5"], ["0", "0.01", "0.5"]]),
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("at least"), "{err}");
}

#[test]
fn ten_million_points_are_subsampled() {
    let n = 10_000_000usize;
    let pts: Vec<[f32; 3]> =
        (0..n).map(|i| [(i % 1000) as f32 * 1e-4, (i / 1000 % 1000) as f32 * 1e-4, 0.7]).collect();
    let p = prepare_cloud(&pts, 1).unwrap();
    assert_eq!(p.points.len(), MAX_WORKING_POINTS);
    assert_eq!(p.input_points, n);
    assert!(p.notes.iter().any(|s| s.contains("subsampled")));
    // Millimetres instead of metres are named.
    let mm: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 700.0]).collect();
    assert!(prepare_cloud(&mm, 0).unwrap_err().to_string().contains("metres"));
}

#[test]
fn a_bad_density_or_moment_limit_is_refused_before_the_cloud_is_read() {
    for (flag, value, fix) in [
        ("--density", "0", "water 1000"),
        ("--density", "nan", "kg/m^3"),
        ("--max-moment", "-1", "inf"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_transgrasp"))
            .args(["estimate", "--category", "mug", "--cloud", "/nonexistent/cloud.ply"])
            .args(["--out", "/nonexistent/grasps.json"])
            .arg(format!("{flag}={value}"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flag} {value}: {err}");
        assert!(err.contains(flag) && err.contains(fix), "{flag} {value}: {err}");
    }
}
