#!/usr/bin/env bash
# Every GPU measurement in one call on the lent machine (see ../shared/device/README.md for
# bringing Warp: the two .warpwheel parts arrive in two calls, the second sources install.sh).
# Usage there:  source .warpwheel/install.sh && bash bench/gpu.sh
set -uo pipefail
export PYTHONPATH=/tmp/site:.${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
OUT=${OUT:-out/gpu}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv | tee "$OUT/card.txt"
python3 bench/bench_filter_step.py --device cuda:0 --skip-cpu --out "$OUT" 2>&1 | tee "$OUT/filter_step.log"
python3 bench/bench_frontend.py --device cuda:0 --profile --out "$OUT" 2>&1 | tee "$OUT/frontend.log"
