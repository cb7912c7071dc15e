#!/usr/bin/env bash
# CI regression check: replays every committed corpus input of every fuzz target once
# (libFuzzer -runs=0 over fuzz/corpus/<target>/, the minimized corpora of the measured runs).
# Exits non-zero if any input crashes. Needs the nightly toolchain and cargo-fuzz (installed
# here from crates.io when missing). No sanitizer, as in run.sh.
set -euo pipefail
cd "$(dirname "$0")"
if ! rustup run nightly rustc --version >/dev/null 2>&1; then
    echo "fuzz/replay.sh: the nightly toolchain is not installed: cannot build the fuzz targets" >&2
    exit 1
fi
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
for target in link_frame actuator_parse can_reassembly service_loop; do
    echo "== fuzz replay: $target ($(find "corpus/$target" -type f | wc -l) inputs)"
    cargo +nightly fuzz run -s none "$target" "corpus/$target" -- -runs=0
done
echo "fuzz replay: all corpora replayed without a crash"
