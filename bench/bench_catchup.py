"""How fast the service works off a backlog held by a few devices: UEs back from an outage
that upload their buffered batches at once.

    .venv/bin/python bench/bench_catchup.py

For each case (devices x batches per device), a MappingCore with the service's defaults
(``--backend``, linger 10 ms below 64 ready devices) accepts every batch (30 detections)
at once and reports the time until the last one is applied. A step takes one batch per
device, so a device's backlog of N batches takes N steps whatever else happens.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time

import numpy as np
from benchlib import use_source_tree

use_source_tree()
from radarmap.service.config import ServiceConfig  # noqa: E402
from radarmap.service.core import MappingCore  # noqa: E402
from radarmap.service.validation import parse_and_validate  # noqa: E402
from radarmap_client import make_batch  # noqa: E402

CASES = ((1, 300), (10, 100), (50, 40))


def catch_up(backend: str, devices: int, per_device: int) -> dict:
    rng = np.random.default_rng(0)
    core = MappingCore(ServiceConfig(backend=backend), None)
    core.warm_up()
    batches = [
        parse_and_validate(
            make_batch(
                f"ue-{d}",
                seq,
                (1.0, 2.0),
                list(zip(rng.uniform(1, 10, 30), rng.uniform(-3, 3, 30), strict=True)),
            ).SerializeToString()
        )
        for seq in range(1, per_device + 1)
        for d in range(devices)
    ]

    async def run() -> float:
        core.start()
        t0 = time.perf_counter()
        await asyncio.gather(*(core.accept(b, want_future=True).future for b in batches))
        wall = time.perf_counter() - t0
        await core.drain_and_stop()
        return wall

    wall = asyncio.run(run())
    return {
        "devices": devices,
        "batches_per_device": per_device,
        "wall_s": round(wall, 3),
        "batches_per_s": round(len(batches) / wall),
        "ms_per_step": round(1e3 * wall / per_device, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", choices=["numpy", "vectorized", "warp"], default="warp")
    args = p.parse_args()
    rows = [catch_up(args.backend, d, n) for d, n in CASES]
    print(json.dumps({"backend": args.backend, "cases": rows}, indent=2))


if __name__ == "__main__":
    main()
