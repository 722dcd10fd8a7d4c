"""The Zenoh rx thread's decode and validation of detection samples, per sample.

    .venv/bin/python bench/bench_decode.py --bulk 1 5 10 20 50

Payloads are bench_service's (the corridor fleet, 30 detections per batch, each with its
seq/timestamp header). For each bulk size, the median over repeats of
``parse_and_validate`` called once per payload against ``parse_and_validate_many`` over the
bulk (what the rx thread calls for the samples it takes at once), in microseconds per sample.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import timeit

from bench_service import _header_prefix, _timestamped
from benchlib import use_source_tree

use_source_tree()
from radarmap.scenario import load_scenario  # noqa: E402
from radarmap.service.uesim import make_fleet  # noqa: E402
from radarmap.service.validation import parse_and_validate, parse_and_validate_many  # noqa: E402


def per_sample_us(fn, n_samples: int, repeats: int, seconds: float = 0.2) -> float:
    """Median microseconds per sample of ``fn()`` (which handles ``n_samples``)."""
    number = max(1, round(seconds / max(timeit.timeit(fn, number=1), 1e-6)))
    times = timeit.repeat(fn, number=number, repeat=repeats)
    return round(statistics.median(times) / number / n_samples * 1e6, 2)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bulk", type=int, nargs="+", default=[1, 5, 10, 20, 50])
    p.add_argument("--detections", type=int, default=30)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    fleet = make_fleet(load_scenario("corridor"), max(args.bulk), detections=args.detections)
    now = time.time_ns()
    payloads = [_timestamped(_header_prefix(ue.device_id), 5, now) + ue.bodies[3] for ue in fleet]
    print("| samples per bulk | one by one, us/sample | bulk, us/sample |")
    print("|---:|---:|---:|")
    for size in args.bulk:
        bulk = payloads[:size]
        one = per_sample_us(
            lambda b=bulk: [parse_and_validate(x, "batch", 1024) for x in b], size, args.repeats
        )
        many = per_sample_us(
            lambda b=bulk: parse_and_validate_many(b, "batch", 1024), size, args.repeats
        )
        print(f"| {size} | {one} | {many} |", flush=True)
        print(json.dumps({"bulk": size, "one_by_one_us": one, "bulk_us": many}), flush=True)


if __name__ == "__main__":
    main()
