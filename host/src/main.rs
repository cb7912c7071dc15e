//! `transgrasp`: category-level grasping from one partial view. See `transgrasp --help`.

use clap::{Parser, Subcommand};
use transgrasp::cli;

/// Category-level grasp transfer and refinement from a single partial point cloud.
#[derive(Debug, Parser)]
#[command(name = "transgrasp", version, about, long_about = None)]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Quantize a category's DIF-Decoder for the onboard core (.tgq).
    ExportOnboard(cli::export_onboard::Args),
    /// Generate, check (and later import) category shapes.
    Shapes(cli::shapes::Args),
    /// Render partial views (segmented depth clouds + ground-truth pose) of a mesh.
    Render(cli::render::Args),
    /// Train a category's DIF-Decoder and Shape Encoder.
    Train(cli::train::Args),
    /// Reconstruct a complete shape from a partial cloud.
    Reconstruct(cli::reconstruct::Args),
    /// Grasps (camera frame) for one segmented partial cloud: pose, transfer, refinement.
    Estimate(cli::estimate::Args),
    /// The paper's Table 1 and Table 2, pose metrics and timings, with physics trials.
    Eval(cli::eval::Args),
    /// The whole system on an unseen object: view, pose, transfer, refinement, execution, verdict.
    Demo(cli::demo::Args),
    /// Label grasps on one source instance of a category (antipodal sampling + physics).
    Label(cli::label::Args),
    /// Run physics grasp trials of a grasps file on a mesh.
    Trial(cli::trial::Args),
    /// The onboard runner (what the `transgrasp-onboard` binary runs, with the same flags; the
    /// demo starts it as its child): `transgrasp onboard --help`.
    #[command(disable_help_flag = true)]
    Onboard(OnboardArgs),
}

/// The runner's own command line, passed through.
#[derive(Debug, clap::Args)]
struct OnboardArgs {
    /// The runner's flags (`--link`, `--bus-serial`, `--model`, ...; see `--help`).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, num_args = 0..)]
    args: Vec<String>,
}

fn init_tracing(verbose: u8) {
    let level = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
}

fn main() -> std::process::ExitCode {
    let args = Cli::parse();
    init_tracing(args.verbose);
    let result: anyhow::Result<()> = match args.command {
        Command::ExportOnboard(a) => cli::export_onboard::run(a),
        Command::Shapes(a) => cli::shapes::run(a),
        Command::Render(a) => cli::render::run(a),
        Command::Train(a) => cli::train::run(a),
        Command::Reconstruct(a) => cli::reconstruct::run(a),
        Command::Estimate(a) => cli::estimate::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::Label(a) => cli::label::run(a),
        Command::Trial(a) => cli::trial::run(a),
        // The runner reports and sets its exit status itself.
        Command::Onboard(a) => {
            return transgrasp_onboard::runner::main("transgrasp onboard", &a.args);
        }
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {}", cli::error_report(&err));
            std::process::ExitCode::from(cli::exit_code_for(&err) as u8)
        }
    }
}
