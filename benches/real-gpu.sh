#!/usr/bin/env bash
# The benchmark on a machine with a real GPU, as one script: the
# Gram build and the filter bank from 1e5 to 1e8 samples, banks of 1 and 21
# models, CPU (rayon, all cores) against the GPU in the same run, with the
# adapter and the copy-kernel bandwidth; then the criterion backends bench.
# Run it from the repository root; results go to $OUT (default bench-out).
# It uses target/release/fleetgeom when present (built elsewhere and carried
# over), and builds it otherwise.
set -euo pipefail
out=${OUT:-bench-out}
mkdir -p "$out"
bin=target/release/fleetgeom
[ -x "$bin" ] || cargo build --release
nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || true
"$bin" bench --device both --max-samples 100000000 --reps 3 --json "$out/bench.json" 2>&1 | tee "$out/bench.txt"
if command -v cargo > /dev/null; then
    FLEETGEOM_BENCH_MAX_SAMPLES=1e8 cargo bench --bench backends 2>&1 | tee "$out/criterion.txt"
fi
