//! `transgrasp demo` on bad input: a bad configuration, a missing mesh, an unknown category or
//! an output folder that cannot be made give one clear message and exit code 2 (bad input),
//! before any long stage runs.

use std::path::PathBuf;
use std::process::{Command, Output};

fn demo(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_transgrasp"))
        .arg("demo")
        .args(args)
        .output()
        .expect("the transgrasp binary runs")
}

fn scratch(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("transgrasp-demo-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn a_bad_configuration_names_the_key_and_exits_2() {
    let dir = scratch("config");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[grasps]\ncandidates = 0\n").unwrap();
    let out = dir.join("out");
    let o = demo(&["--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("`grasps.candidates`") && e.contains("1 to 256"), "{e}");
    assert!(!out.exists(), "nothing is written for a bad configuration");

    std::fs::write(&cfg, "[refine]\nstepz = 3\n").unwrap();
    let o = demo(&["--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("unknown field `stepz`"), "{}", stderr(&o));

    let o = demo(&["--config", dir.join("missing.toml").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("missing.toml"), "{}", stderr(&o));
}

#[test]
fn bad_inputs_exit_2_with_a_message() {
    let dir = scratch("inputs");
    let o = demo(&["--mesh", dir.join("nope.obj").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("nope.obj") && stderr(&o).contains("no such file"),
        "{}",
        stderr(&o)
    );

    let garbage = dir.join("garbage.obj");
    std::fs::write(&garbage, "this is not a mesh\n").unwrap();
    let o = demo(&["--mesh", garbage.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("garbage.obj"), "{}", stderr(&o));

    let o = demo(&["--category", "teapot"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("teapot"), "{}", stderr(&o));

    // The output folder's parent is a file.
    let file = dir.join("a-file");
    std::fs::write(&file, "x").unwrap();
    let o = demo(&["--out", file.join("sub").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("cannot create output folder"), "{}", stderr(&o));
}

#[test]
fn help_shows_examples() {
    let o = demo(&["--help"]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("--in-process") && text.contains("Examples:"), "{text}");
}

#[test]
fn the_onboard_runner_subcommand_takes_the_runners_flags() {
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_transgrasp"))
            .arg("onboard")
            .args(args)
            .output()
            .expect("the transgrasp binary runs")
    };
    let o = run(&["--help"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("transgrasp onboard: the onboard runner") && out.contains("--bus-can"));
    // A bad command line: the runner's message and usage, exit 2.
    let o = run(&["--link"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--link needs a value") && stderr(&o).contains("usage:"));
    // A missing model: exit 1 naming the fix.
    let o = run(&["--link", "pty", "--bus-serial", "/nonexistent/bus", "--model", "/no/mug.tgq"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("export-onboard"), "{}", stderr(&o));
}
