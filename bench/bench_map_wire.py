"""The Zenoh map publisher's encoding of one online map, per map.

    .venv/bin/python bench/bench_map_wire.py --devices 200 --steps 40

N bench devices (bench_service's corridor fleet, 30 detections per batch, paper preset) are
stepped ``--steps`` times through ``MappingCore._apply``; then each device's current snapshot is
encoded by protobuf (``snapshot_proto(...).SerializeToString()``, what the publisher did
before) and by ``map_wire.snapshot_bytes`` (what it does), the two checked equal. Prints the
median over repeats of microseconds per map, over all devices' maps in turn.
"""

from __future__ import annotations

import argparse
import json
import statistics
import timeit

from benchlib import use_source_tree

use_source_tree()
from bench_step_worker import BenchFleet  # noqa: E402

from radarmap.service.core import snapshot_proto  # noqa: E402
from radarmap.service.map_wire import snapshot_bytes  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, default=200)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--backend", choices=["numpy", "vectorized", "warp"], default="warp")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    bench = BenchFleet(args.devices, args.backend, "paper")
    try:
        for k in range(args.steps):
            bench.core._apply(bench.batches(k))
        maps = [(d.device_id, d.snapshot) for d in bench.devices]
    finally:
        bench.close()
    if any(snapshot_bytes(i, s) != snapshot_proto(i, s).SerializeToString() for i, s in maps):
        raise SystemExit("snapshot_bytes differs from protobuf's serialization")

    def per_map_us(encode) -> float:
        times = timeit.repeat(
            lambda: [encode(i, s) for i, s in maps], number=1, repeat=args.repeats
        )
        return round(statistics.median(times) / len(maps) * 1e6, 2)

    out = {
        "devices": args.devices,
        "steps": args.steps,
        "landmarks_per_map": round(sum(len(s.types) for _, s in maps) / len(maps), 2),
        "protobuf_us_per_map": per_map_us(lambda i, s: snapshot_proto(i, s).SerializeToString()),
        "map_wire_us_per_map": per_map_us(snapshot_bytes),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
