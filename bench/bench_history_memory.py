"""What a device's landmark history costs in memory once full, and what copying an idle
device's history into a table of its own costs in time.

    .venv/bin/python bench/bench_history_memory.py --devices 50 --steps 2000

Steps ``--devices`` bench devices (bench_service's corridor fleet, 30 detections per batch,
the paper preset, ``--backend``) ``--steps`` times through ``MappingCore._apply``, then
reports the memory Python allocated (``tracemalloc``, after a full collection) per device
and per history row, with every device's state alive (filter, online map, snapshot and the
history of up to 2 000 steps). Then, per device, the time to copy its whole history into
one table (``LandmarkTable.from_refs``, what ``Device.compact_history`` does once the step
tables are mostly garbage), and how many devices ``compact_history`` copies when the whole
fleet stops at once (none: every step table still holds every device's rows).
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import time
import tracemalloc

from benchlib import use_source_tree

use_source_tree()
from bench_step_worker import BenchFleet  # noqa: E402

from radarmap.mapping import LandmarkTable  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, default=50)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--backend", choices=["numpy", "vectorized", "warp"], default="warp")
    args = p.parse_args()
    bench = BenchFleet(args.devices, args.backend, "paper")
    try:
        bench.core._apply(bench.batches(0))  # loads the backend before tracing starts
        gc.collect()
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        for k in range(1, args.steps):
            bench.core._apply(bench.batches(k))
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - base
        tracemalloc.stop()
        rows = sum(len(d.history) for d in bench.devices)
        copy_ms = []
        for device in bench.devices:
            t0 = time.perf_counter()
            LandmarkTable.from_refs(list(device.history)).history_refs()
            copy_ms.append((time.perf_counter() - t0) * 1e3)
        copied = sum(device.compact_history() for device in bench.devices)
    finally:
        bench.close()
    print(
        json.dumps(
            {
                "devices": args.devices,
                "steps": args.steps,
                "backend": args.backend,
                "history_rows": rows,
                "traced_mib": round(held / 2**20, 1),
                "traced_kib_per_device": round(held / 1024 / args.devices, 1),
                "traced_bytes_per_history_row": round(held / max(rows, 1)),
                "history_copy_ms_median": round(statistics.median(copy_ms), 2),
                "history_copy_ms_max": round(max(copy_ms), 2),
                "compacted_when_all_stop": copied,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
