//! The simulated JACO arm for the hardware-in-the-loop tests: `jaco-sim`'s command line
//! (`transgrasp_sim::bus::cli`), built as a binary of this package.

fn main() {
    std::process::exit(transgrasp_sim::bus::cli::main());
}
