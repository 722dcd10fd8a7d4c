"""What a held filter does to Zenoh publishers with CongestionControl.BLOCK: are samples lost?

    .venv/bin/python bench/bench_zenoh_hold.py --hold-s 8 --samples 40000
    .venv/bin/python bench/bench_zenoh_hold.py --hold-s 8 --samples 40000 --max-pause-ms 60000

A service on loopback (numpy backend, ``--max-pending-total`` 1 000) whose filter steps are
held for ``--hold-s`` seconds, and ten UePublishers on one Zenoh session publishing
``--samples`` batches of 30 detections as fast as ``put`` returns. The service back-pressures
the publishers once 1 000 batches wait; Zenoh closes a link whose BLOCK ``put`` waited
``block.wait_before_close`` (5 s by default; ``--wait-before-close-us`` sets the publishers'),
and what was queued on it is gone. ``--max-pause-ms`` is the service's
``zenoh_max_pause_ms`` (its hold of the publishers before it drops and counts, reason
``backlog``). Prints published, received (applied + counted drops) and lost (never received).
"""

from __future__ import annotations

import argparse
import functools
import json
import threading
import time

from benchlib import use_source_tree

use_source_tree()
import zenoh  # noqa: E402
from bench_service import free_port  # noqa: E402

from radarmap.filter import GatedStepper  # noqa: E402
from radarmap.filter.config import preset_config  # noqa: E402
from radarmap.service.config import ServiceConfig  # noqa: E402
from radarmap.service.server import ServiceThread  # noqa: E402
from radarmap_client import UePublisher  # noqa: E402
from radarmap_client.publisher import zenoh_config  # noqa: E402

GATE = threading.Event()  # the service's filter steps wait for it


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hold-s", type=float, default=8.0)
    p.add_argument("--samples", type=int, default=40000)
    p.add_argument("--max-pause-ms", type=float, default=ServiceConfig.zenoh_max_pause_ms)
    p.add_argument("--wait-before-close-us", type=int, default=None)
    args = p.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_listen=[endpoint],
        backend="numpy",
        max_pending_total=1000,
        zenoh_max_pause_ms=args.max_pause_ms,
        batch_linger_ms=0,
        batch_min_devices=1,
        log_level="ERROR",
    )
    GATE.set()  # the start-up's warm-up steps pass
    stepper = functools.partial(GatedStepper, gate=GATE)
    svc = ServiceThread(cfg, stepper, preset_config("paper")).start()
    GATE.clear()
    conf = zenoh_config("peer", connect=[endpoint])
    if args.wait_before_close_us is not None:
        key = "transport/link/tx/queue/congestion_control/block/wait_before_close"
        conf.insert_json5(key, json.dumps(args.wait_before_close_us))
    session = zenoh.open(conf)
    try:
        publishers = [UePublisher(f"hold-{k}", session=session) for k in range(10)]
        time.sleep(0.5)
        threading.Timer(args.hold_s, GATE.set).start()
        t0, longest = time.monotonic(), 0.0
        for i in range(args.samples):
            t = time.monotonic()
            publishers[i % 10].publish_scan((60.0, 36.0), [(2.0 + 0.001 * i, 1.5)] * 30)
            longest = max(longest, time.monotonic() - t)
        publish_s = time.monotonic() - t0
        core = svc.core
        deadline, last, since = time.monotonic() + 120, -1, time.monotonic()
        while time.monotonic() < deadline:  # until everything received is settled, 3 s still
            stats = core.stats
            settled = stats.applied + sum(stats.zenoh_dropped.values()) == stats.zenoh_received
            if stats.zenoh_received != last:
                last, since = stats.zenoh_received, time.monotonic()
            elif settled and (last == args.samples or time.monotonic() - since > 3):
                break
            time.sleep(0.2)
        dropped = dict(core.stats.zenoh_dropped)
        received = core.stats.zenoh_received
        print(
            json.dumps(
                {
                    "hold_s": args.hold_s,
                    "max_pause_ms": args.max_pause_ms,
                    "wait_before_close_us": args.wait_before_close_us,
                    "published": args.samples,
                    "publish_s": round(publish_s, 2),
                    "longest_put_s": round(longest, 2),
                    "received": received,
                    "applied": core.stats.applied,
                    "dropped_counted": dropped,
                    "lost": args.samples - received,
                }
            )
        )
    finally:
        session.close()
        svc.stop()


if __name__ == "__main__":
    main()
