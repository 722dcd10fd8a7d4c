"""Snapshot cost per device: the whole state with its landmark history in one file (the
format before history chunks) against the chunked write of ``StateStore.write_snapshot``.

    .venv/bin/python bench/bench_snapshot.py --devices 100 --steps 600 --more 300

N bench devices (bench_service's corridor fleet, 30 detections per batch, paper preset) are
stepped ``--steps`` times through ``MappingCore._apply``; then per device: the time to encode
the snapshot with the history embedded, the first ``write_snapshot`` (its history as one
chunk), and, after ``--more`` further steps, the next ``write_snapshot`` (only the new rows).
``--fsync`` picks the store's policy (``never``: no disk flushes in the timing). Prints ms per
device.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from benchlib import use_source_tree

use_source_tree()
from bench_step_worker import BenchFleet  # noqa: E402

from radarmap.service.durability import StateStore, capture_device, encode_snapshot  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, default=100)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--more", type=int, default=300)
    p.add_argument("--fsync", choices=["always", "interval", "never"], default="never")
    args = p.parse_args()
    bench = BenchFleet(args.devices, "vectorized", "paper")
    devices = bench.devices

    def run_steps(first: int, count: int) -> None:
        for k in range(first, first + count):
            bench.core._apply(bench.batches(k))

    def per_device_ms(fn) -> float:
        t0 = time.perf_counter()
        for device in devices:
            fn(device)
        return round((time.perf_counter() - t0) / len(devices) * 1e3, 3)

    try:
        run_steps(0, args.steps)
        with tempfile.TemporaryDirectory() as tmp:
            store = StateStore(tmp, fsync=args.fsync)
            store.recover()
            for d in devices:
                store.log_create(d.device_id, bench.config, auto=False, created_ns=d.created_ns)
            embedded = per_device_ms(lambda d: encode_snapshot(capture_device(d)))
            first = per_device_ms(lambda d: store.write_snapshot(capture_device(d)))
            run_steps(args.steps, args.more)
            after = per_device_ms(lambda d: store.write_snapshot(capture_device(d)))
            store.close()
    finally:
        bench.close()
    out = {
        "devices": args.devices,
        "steps": args.steps,
        "more": args.more,
        "fsync": args.fsync,
        "history_rows": len(devices[0].history),
        "embedded_encode_ms": embedded,
        "first_chunked_write_ms": first,
        "write_after_more_steps_ms": after,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
