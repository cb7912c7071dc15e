//! The runner's command line: `--help` prints the usage and succeeds; a bad command line
//! names the problem, prints the usage and exits 2; a missing model exits 1 naming the fix.

use std::process::Command;

fn runner(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_transgrasp-onboard"))
        .args(args)
        .output()
        .expect("the runner starts")
}

#[test]
fn help_prints_the_usage_and_succeeds() {
    for flag in ["--help", "-h"] {
        let o = runner(&[flag]);
        assert_eq!(o.status.code(), Some(0), "{flag}");
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.contains("usage: transgrasp-onboard") && out.contains("--bus-can"), "{out}");
    }
}

#[test]
fn a_bad_command_line_exits_2_with_the_usage() {
    let o = runner(&["--link"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--link needs a value") && err.contains("usage:"), "{err}");
}

#[test]
fn a_missing_model_exits_1_naming_the_fix() {
    let o = runner(&[
        "--link",
        "pty",
        "--bus-serial",
        "/nonexistent/bus",
        "--model",
        "/nonexistent/mug.tgq",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("export-onboard"), "{err}");
}
