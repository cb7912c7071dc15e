#!/usr/bin/env bash
# Interleaved A/B timing of two or more builds of the `refine_profile` example on one fixture:
# each round runs every binary once (`TGQ_REPEAT` timed refinements each, their minimum kept),
# so that a noisy machine's slow spells fall on all of them alike; prints each binary's best
# minimum and every round's. Compare the best minima, over six rounds or more; for code outside
# the decoder kernels, confirm with callgrind's instruction count (timings of a few percent on a
# shared VM have fooled us: MEASUREMENTS issue 5, twenty-first session, step 5).
#
#   onboard/scripts/ab_refine.sh FIXTURE ROUNDS BINARY...
#   FIXTURE: mug, bottle or bowl (the transferred workloads of onboard/benches/data)
#
# Make the binaries by copying target/release/examples/refine_profile after each build, e.g.
#   cargo build --release -p transgrasp-onboard --example refine_profile
#   cp target/release/examples/refine_profile /tmp/rp_before   # then change, rebuild, copy
#   onboard/scripts/ab_refine.sh bowl 6 /tmp/rp_before /tmp/rp_after
# The refine digest each binary prints (`TGQ_REPEAT=3 BINARY hessian | grep digest`) tells
# whether a change kept the results.
set -euo pipefail
if [ "$#" -lt 3 ]; then
    echo "usage: $0 FIXTURE ROUNDS BINARY..." >&2
    exit 2
fi
fixture="$1"
rounds="$2"
shift 2
for bin in "$@"; do
    if [ ! -x "$bin" ]; then
        echo "$0: $bin is not an executable (a copy of target/release/examples/refine_profile)" >&2
        exit 2
    fi
done
repeat="${TGQ_REPEAT:-80}"
for round in $(seq "$rounds"); do
    for bin in "$@"; do
        line=$(TGQ_FIXTURE="$fixture" TGQ_REPEAT="$repeat" "$bin" hessian | grep -oE 'min [0-9.]+')
        echo "$bin ${line#min }"
    done
done | awk '{ if (!($1 in best) || $2 < best[$1]) best[$1] = $2; all[$1] = all[$1] " " $2 }
    END { for (b in best) printf "%s best %s ms, rounds:%s\n", b, best[b], all[b] }'
