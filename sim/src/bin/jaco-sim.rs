//! `jaco-sim`: the simulated Kinova JACO2 arm served on a pty (printed), a serial device or a
//! SocketCAN interface. See `transgrasp_sim::bus::cli` and `jaco-sim --help`.

fn main() {
    std::process::exit(transgrasp_sim::bus::cli::main());
}
