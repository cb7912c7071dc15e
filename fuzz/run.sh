#!/usr/bin/env bash
# Fuzzes one target until it has run `runs` inputs or for `seconds`, whichever comes first, at a
# low CPU priority (nice 10, one job), and prints libFuzzer's final statistics (executions;
# crashes go to fuzz/artifacts/<target>/). No sanitizer (`-s none`): the crates fuzzed here deny
# `unsafe_code` but for calls of the decoder's `#[target_feature]` kernels after the CPU check
# (no raw pointers) and two one-instruction `asm!` blocks in them (one loads a u32 through a
# reference; a sanitizer does not see into asm), so a sanitizer adds little over the panic
# check and costs executions.
#
#   fuzz/run.sh <target> [seconds] [runs]
#   targets: link_frame actuator_parse can_reassembly service_loop
#
# New inputs go to fuzz/corpus-work/<target>/ (not committed); the committed corpus in
# fuzz/corpus/<target>/ is read, never written (minimize into it with `cargo fuzz cmin`).
set -euo pipefail
cd "$(dirname "$0")"
target="$1"
seconds="${2:-300}"
runs="${3:-10000000}"
case "$target" in
    link_frame) max_len=4096 ;;
    actuator_parse) max_len=256 ;;
    can_reassembly) max_len=1024 ;;
    service_loop) max_len=4096 ;;
    *) echo "unknown target $target (link_frame actuator_parse can_reassembly service_loop)" >&2; exit 2 ;;
esac
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
mkdir -p "corpus-work/$target"
exec nice -n 10 cargo +nightly fuzz run -s none "$target" "corpus-work/$target" "corpus/$target" -- \
    -max_total_time="$seconds" -runs="$runs" -max_len="$max_len" -print_final_stats=1
