#!/usr/bin/env bash
# Fuzzes one target for a fixed time, at the lowest CPU priority, and prints libFuzzer's final
# statistics (executions, crashes go to fuzz/artifacts/<target>/).
#
#   fuzz/run.sh <target> [seconds]      targets: link_frame actuator_parse can_reassembly
#
# New inputs go to fuzz/corpus-work/<target>/ (not committed); the committed seeds in
# fuzz/corpus/<target>/ are read, never written.
set -euo pipefail
cd "$(dirname "$0")"
target="$1"
seconds="${2:-300}"
case "$target" in
    link_frame) max_len=4096 ;;
    actuator_parse) max_len=256 ;;
    can_reassembly) max_len=1024 ;;
    *) echo "unknown target $target" >&2; exit 2 ;;
esac
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
mkdir -p "corpus-work/$target"
exec nice -n 19 cargo +nightly fuzz run "$target" "corpus-work/$target" "corpus/$target" -- \
    -max_total_time="$seconds" -max_len="$max_len" -print_final_stats=1
