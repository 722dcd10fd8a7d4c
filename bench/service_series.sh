#!/usr/bin/env bash
# The issue-5 targets on this machine as an interleaved series, because the shared host's
# speed drifts from minute to minute: RUNS times (default 5) the echo gauge (a plain grpc.aio
# server, the host's reference), N Zenoh UEs at 10 Hz into two partitions, and unary gRPC
# into two partitions. One line per benchmark, with the host's steal share of that run.
#   bash bench/service_series.sh                 (RUNS=5 DEVICES=1000 PARTITIONS=2)
#   RUNS=3 DEVICES=1100 bash bench/service_series.sh
# Raw JSON per run goes to $OUT (default out/series).
set -uo pipefail
PY=${PYTHON:-.venv/bin/python}
OUT=${OUT:-out/series}
RUNS=${RUNS:-5}
DEVICES=${DEVICES:-1000}
PARTITIONS=${PARTITIONS:-2}
mkdir -p "$OUT"
summary() {  # summary FILE FIELD...: the run's fields as one line
  "$PY" - "$@" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
print(" ".join(f"{k}={round(d[k], 1) if isinstance(d[k], float) else d[k]}"
               for k in sys.argv[2:] if k in d))
PY
}
for i in $(seq 1 "$RUNS"); do
  stamp=$(date -u +%H:%M:%S)
  "$PY" bench/bench_service.py grpc-unary --backend echo --duration 8 \
    > "$OUT/echo_$i.json" 2>/dev/null || exit 1
  echo "$stamp echo   $(summary "$OUT/echo_$i.json" batches_per_s service_cpu_us_per_batch \
    generator_cpu_us_per_batch host_steal_percent)"
  "$PY" bench/bench_service.py zenoh --backend warp --partitions "$PARTITIONS" \
    --devices "$DEVICES" --duration 20 > "$OUT/zenoh_$i.json" 2>/dev/null || exit 1
  echo "$stamp zenoh  $(summary "$OUT/zenoh_$i.json" devices lost latency_ms_p50 \
    latency_ms_p99 latency_ms_max service_cpu_percent generator_cpu_percent host_steal_percent)"
  "$PY" bench/bench_service.py grpc-unary --backend warp --partitions "$PARTITIONS" \
    --duration 10 > "$OUT/unary_$i.json" 2>/dev/null || exit 1
  echo "$stamp unary  $(summary "$OUT/unary_$i.json" batches_per_s service_cpu_us_per_batch \
    generator_cpu_us_per_batch partition_cpu_percent host_steal_percent)"
done
