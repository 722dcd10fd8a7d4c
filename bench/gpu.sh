#!/usr/bin/env bash
# Every GPU measurement in one call on the lent machine (see ../shared/device/README.md for
# bringing Warp: the two .warpwheel parts arrive in two calls, the second sources install.sh).
# Usage there:  source .warpwheel/install.sh && bash bench/gpu.sh
# SERVICE_DEVICES="250 300 400" also runs bench/gpu_service.sh for those UE counts in the same
# call (the lent machine is given back 30 s after a call, so keep the measurements together).
set -uo pipefail
export PYTHONPATH=/tmp/site:.${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
OUT=${OUT:-out/gpu}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv | tee "$OUT/card.txt"
python3 bench/bench_filter_step.py --device cuda:0 --skip-cpu --out "$OUT" 2>&1 | tee "$OUT/filter_step.log"
python3 bench/bench_frontend.py --device cuda:0 --profile --out "$OUT" 2>&1 | tee "$OUT/frontend.log"
if [ -n "${SERVICE_DEVICES:-}" ]; then
  DEVICES="$SERVICE_DEVICES" OUT="$OUT" bash bench/gpu_service.sh 2>&1 | tee "$OUT/service.log"
fi
