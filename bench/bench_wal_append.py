"""The WAL's cost to the thread that logs accepted batches (the service's event loop), while
other Python threads keep the GIL busy as the step and record threads do.

    .venv/bin/python bench/bench_wal_append.py --records 20000 --busy-threads 1

Each of ``--records`` appends is a 1 KB DetectionBatch record (30 detections) logged with
``StateStore.log_batch`` across 100 devices, with the service's defaults (4 shards, fsync
``interval`` every 5 ms). Reports, per append, the logging thread's wall time and CPU time,
and the time until every record is durable. With a system call per append (``os.write``),
each append gives up the GIL and must win it back from the busy threads; when the flusher
writes the queued records, the appending thread makes no system call.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time

from benchlib import use_source_tree

use_source_tree()
from radarmap.filter.config import preset_config  # noqa: E402
from radarmap.service.durability import StateStore  # noqa: E402
from radarmap_client import make_batch  # noqa: E402


def busy(stop: threading.Event) -> None:
    """Pure-Python work that holds the GIL between the interpreter's switch intervals."""
    while not stop.is_set():
        sum(i * i for i in range(2000))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", type=int, default=20000)
    p.add_argument("--busy-threads", type=int, default=1)
    p.add_argument("--fsync", choices=["always", "interval", "never"], default="interval")
    args = p.parse_args()
    payloads = [
        make_batch(
            f"dev-{d}", 1, (1.0, 2.0), [(2.0 + 0.01 * k, 0.1) for k in range(30)]
        ).SerializeToString()
        for d in range(100)
    ]
    with tempfile.TemporaryDirectory(prefix="radarmap-wal-") as state_dir:
        store = StateStore(state_dir, fsync=args.fsync)
        store.recover()
        config = preset_config("paper")
        for d in range(100):
            store.log_create(f"dev-{d}", config, auto=True, created_ns=1)
        stop = threading.Event()
        threads = [threading.Thread(target=busy, args=(stop,)) for _ in range(args.busy_threads)]
        for t in threads:
            t.start()
        time.sleep(0.2)
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        ticket = None
        for i in range(args.records):
            d = i % 100
            ticket = store.log_batch(f"dev-{d}", 2 + i // 100, payloads[d])
        wall, cpu = time.perf_counter() - wall0, time.thread_time() - cpu0
        store.wait(ticket, timeout_s=60)
        durable = time.perf_counter() - wall0
        stop.set()
        for t in threads:
            t.join()
        store.close()
    n = args.records
    print(
        json.dumps(
            {
                "records": n,
                "busy_threads": args.busy_threads,
                "fsync": args.fsync,
                "append_wall_us": round(1e6 * wall / n, 2),
                "append_cpu_us": round(1e6 * cpu / n, 2),
                "all_durable_s": round(durable, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
