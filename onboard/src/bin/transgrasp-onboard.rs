//! `transgrasp-onboard`: the std runner of the no_std onboard core
//! ([`transgrasp_onboard::runner`]). See `onboard/README.md`, "Runner", for the flags.

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    transgrasp_onboard::runner::main("transgrasp-onboard", &args)
}
