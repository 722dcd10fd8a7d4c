"""What an accepted batch waiting for a step costs in memory: the figure to size
``max_pending_total`` by (a full backlog of both partitions of the soak is 2 x 16 384 batches).

    .venv/bin/python bench/bench_pending_memory.py --devices 1000 --per-device 32

Builds ``--devices x --per-device`` DetectionBatch payloads of 30 detections, accepts them
into a MappingCore (no store, no step) through the Zenoh path's bulk decode
(``parse_and_validate_many``, 64 payloads per bulk, as the rx thread hands them over), drops
the payloads, and reports the process's resident memory before and after, per batch.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
from benchlib import use_source_tree

use_source_tree()
from radarmap.service.config import ServiceConfig  # noqa: E402
from radarmap.service.core import MappingCore  # noqa: E402
from radarmap.service.validation import parse_and_validate_many  # noqa: E402
from radarmap_client import make_batch  # noqa: E402

BULK = 64


def rss_mib() -> float:
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def measure(devices: int, per_device: int, detections: int) -> dict:
    rng = np.random.default_rng(0)
    core = MappingCore(ServiceConfig(backend="vectorized", max_pending_total=10**8), None)
    payloads = [
        make_batch(
            f"ue-{d}",
            seq,
            (1.0, 2.0),
            list(zip(rng.uniform(1, 10, detections), rng.uniform(-3, 3, detections), strict=True)),
        ).SerializeToString()
        for seq in range(1, per_device + 1)
        for d in range(devices)
    ]
    before = rss_mib()
    for k in range(0, len(payloads), BULK):
        for batch in parse_and_validate_many(payloads[k : k + BULK]):
            core.accept(batch)
    n = len(payloads)
    del payloads
    after = rss_mib()
    return {
        "devices": devices,
        "pending_batches": core.pending_total,
        "detections_per_batch": detections,
        "rss_mib_before": round(before, 1),
        "rss_mib_after": round(after, 1),
        "bytes_per_pending_batch": round((after - before) * 2**20 / n),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, default=1000)
    p.add_argument("--per-device", type=int, default=32)
    p.add_argument("--detections", type=int, default=30)
    args = p.parse_args()
    print(json.dumps(measure(args.devices, args.per_device, args.detections), indent=2))


if __name__ == "__main__":
    main()
