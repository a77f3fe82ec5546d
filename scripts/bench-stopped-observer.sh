#!/bin/sh
# The estimator's latency with an attached logger stopped (SIGSTOP) for 60 s, against a
# clean run of the same sweep, in one invocation (BENCHMARKS.md, "An observer stopped").
# Usage: scripts/bench-stopped-observer.sh OUT_DIR   (OUT_DIR must not exist)
set -eu
out=$1
bin=./target/release/testbed
mkdir "$out"
# The shipped sweep, 120 frames per station: about 70 s of frames at 0.1 s.
sed 's/frames_per_station: 20/frames_per_station: 120/' config.yaml > "$out/config.yaml"
"$bin" --config "$out/config.yaml" run --simulate --time-scale 0.05 --domain bso-clean-$$ \
    --out "$out/clean" > "$out/clean.txt"
"$bin" --config "$out/config.yaml" run --simulate --time-scale 0.05 --domain bso-$$ \
    --out "$out/stopped" > "$out/stopped.txt" &
run=$!
until [ -f "$out/stopped/run.csv" ] && [ "$(wc -l < "$out/stopped/run.csv")" -ge 5 ]; do sleep 0.1; done
"$bin" --config "$out/config.yaml" log --domain bso-$$ --out "$out/attached.csv" 2> "$out/attached.log" &
logger=$!
until [ -f "$out/attached.csv" ] && [ "$(wc -l < "$out/attached.csv")" -ge 2 ]; do sleep 0.1; done
kill -STOP $logger
echo "attached logger stopped at $(date -u +%T)"
sleep 60
kill -CONT $logger
echo "attached logger continued at $(date -u +%T)"
wait $run
kill -TERM $logger; wait $logger || true
for r in clean stopped; do
    echo "== $r"; grep -E '^\| (latency|capture to estimate|detect|estimate|everything else)' "$out/$r/summary.md"
done
echo "== the attached logger's gaps (before_index, missing)"; cat "$out/attached.csv.gaps.csv"
