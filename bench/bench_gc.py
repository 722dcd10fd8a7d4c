"""The garbage collector's full-collection pause with the service's landmark history held.

    .venv/bin/python bench/bench_gc.py --devices 1000 --history 2000

A device keeps its last ``history_steps`` (default 2 000) per-step landmark rows for the full
(post-processed) map. CPython's cyclic collector walks every tracked object in a full
collection, with the GIL held: every thread of the service stops for that long. This builds
N devices x H history rows in both forms the service could keep, a ``collections.deque`` per
device of :data:`radarmap.mapping.HistoryRef` tuples (what ``Device.history`` keeps; the
collector untracks a tuple of ints and arrays) or of ``LandmarkEstimates`` instances (always
tracked), and times ``gc.collect()`` (median of 3) with each alive. The rows are those of one
real extraction (the bench fleet's first step), shared: their arrays are not tracked either
way, so only the containers count.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import time
from collections import deque

from benchlib import use_source_tree

use_source_tree()
from bench_step_worker import BenchFleet  # noqa: E402

from radarmap.mapping import LandmarkEstimates, refs_to_rows  # noqa: E402


def full_collection_ms(repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        gc.collect()
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e3, 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, default=1000)
    p.add_argument("--history", type=int, default=2000)
    args = p.parse_args()
    bench = BenchFleet(4, "numpy", "paper")
    try:
        for k in range(30):  # mixtures of steady size, so the rows are typical
            bench.core._apply(bench.batches(k))
        ref = bench.devices[0].history[-1]
    finally:
        bench.close()
    baseline = full_collection_ms()
    out = {"devices": args.devices, "history_rows": args.history, "baseline_ms": baseline}
    row = refs_to_rows([ref])[0]
    for name, make in (("tuples", lambda: ref), ("dataclasses", lambda: LandmarkEstimates(*row))):
        histories = [
            deque((make() for _ in range(args.history)), maxlen=args.history)
            for _ in range(args.devices)
        ]
        gc.collect()  # the first pass untracks the tuples
        out[f"{name}_tracked_objects"] = len(gc.get_objects())
        out[f"{name}_full_collection_ms"] = full_collection_ms()
        del histories
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
