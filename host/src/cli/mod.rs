//! The `transgrasp` command line: one module per subcommand, each with an `Args` (clap) and a
//! `run(args) -> anyhow::Result<()>`. Errors reach the user as one line naming the problem and
//! the fix; [`ExitCode`]s tell bad input from failure.

pub mod demo;
pub mod estimate;
pub mod eval;
pub mod export_onboard;
pub mod import;
pub mod label;
pub mod reconstruct;
pub mod render;
pub mod shapes;
pub mod train;
pub mod trial;

/// The frame a mesh file is taken in (`eval --meshes`, `train --meshes`, `label --source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MeshFrame {
    /// The category's canonical frame, fitted to the whole mesh (`pose::canonical_mesh`): a
    /// mug's body axis at the origin and its handle along +x, where the model's shapes are.
    Fit,
    /// The file's own frame.
    File,
}

impl MeshFrame {
    /// The flag's value.
    pub fn name(self) -> &'static str {
        match self {
            MeshFrame::Fit => "fit",
            MeshFrame::File => "file",
        }
    }
}

/// Exit codes shared by every subcommand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitCode {
    /// Success.
    Ok = 0,
    /// The command ran and failed (a trial did not hold, training diverged, ...).
    Failure = 1,
    /// The input was unusable: a missing or malformed file, a bad flag value.
    BadInput = 2,
}

/// An error caused by the user's input (not by a failure of the system): the CLI exits with
/// [`ExitCode::BadInput`] when the error chain contains one.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

/// Checks `--density` and `--max-moment` (the selection's gravity-moment preference, shared by
/// `estimate` and `eval`).
pub fn check_moment_flags(density: f32, max_moment: f32) -> Result<(), BadInput> {
    if !(density.is_finite() && density > 0.0) {
        return Err(BadInput(format!(
            "--density {density}: expected the object's density in kg/m^3 (ceramic 2400, water \
             1000)"
        )));
    }
    if max_moment.is_nan() || max_moment < 0.0 {
        return Err(BadInput(format!(
            "--max-moment {max_moment}: expected a moment in N m, at least 0 (inf turns it off)"
        )));
    }
    Ok(())
}

/// Exit code for an error returned by a subcommand.
pub fn exit_code_for(err: &anyhow::Error) -> ExitCode {
    if err.chain().any(|e| {
        e.downcast_ref::<BadInput>().is_some() || e.downcast_ref::<std::io::Error>().is_some()
    }) {
        ExitCode::BadInput
    } else {
        ExitCode::Failure
    }
}

/// The message of an error and its causes, outermost first, joined by ": " (as anyhow's
/// `{:#}`), leaving out a cause whose text the message already holds: an error whose own
/// text names its source (`"model file {path}: {source}"`) is not followed by it again.
pub fn error_report(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// The shipped assets a pipeline command reads (`estimate`, `eval`).
#[derive(Debug, Clone, clap::Args)]
pub struct AssetArgs {
    /// Folder of the model files (`<category>.safetensors` + `.json`).
    #[arg(long, default_value = "assets/models")]
    pub models: std::path::PathBuf,
    /// Folder of the source labels (`<gripper>/<category>.json` where it exists, else
    /// `<category>.json`).
    #[arg(long, default_value = "assets/labels")]
    pub labels: std::path::PathBuf,
    /// Folder of the quantized decoders (`<category>.tgq`); without one the float decoder refines.
    #[arg(long, default_value = "assets/onboard")]
    pub onboard: std::path::PathBuf,
    /// Gripper preset (jaco2-2f, the Kinova KG-2 the system executes on; franka, the paper's
    /// hand) or TOML file.
    #[arg(long, default_value = "jaco2-2f")]
    pub gripper: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_report_names_each_cause_once() {
        // An error whose text holds its source, under a context: the source once, not twice.
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let nn = crate::nn::NnError::Io { path: "m.json".into(), source: io };
        let err = anyhow::Error::new(nn).context("loading the mug model");
        assert_eq!(error_report(&err), "loading the mug model: model file m.json: no such file");
        // Causes that do not repeat are all kept, outermost first.
        let err = anyhow::anyhow!("inner").context("middle").context("outer");
        assert_eq!(error_report(&err), "outer: middle: inner");
        assert_eq!(exit_code_for(&err), ExitCode::Failure);
    }
}
