"""The service's step worker alone: ``MappingCore._apply`` (filter step, landmark extraction,
online maps, snapshots) for N devices with one pending batch each, no transport.

    .venv/bin/python bench/bench_step_worker.py --devices 1 4 16 64 256 1000

Batches are bench_service's load (the corridor fleet of radarmap.service.uesim, 30 detections
per batch padded with clutter), validated as the service does; the first half of the steps
warms the filters up (their mixtures grow to steady size), the second half is timed. Prints
wall and CPU time per UE-step (and the wall time of its two stages, the filter step and the
record) and UE-steps/s per N.
"""

from __future__ import annotations

import argparse
import json
import time

from benchlib import use_source_tree

use_source_tree()
from radarmap.filter.config import preset_config  # noqa: E402
from radarmap.scenario import load_scenario  # noqa: E402
from radarmap.service.config import ServiceConfig  # noqa: E402
from radarmap.service.core import Device, MappingCore  # noqa: E402
from radarmap.service.uesim import batch_header, make_fleet  # noqa: E402
from radarmap.service.validation import validate_batch  # noqa: E402
from radarmap_client.v1 import types_pb2  # noqa: E402


class BenchFleet:
    """N bench devices (bench_service's corridor fleet, 30 detections per batch) and a
    ``MappingCore`` to step them without transport; ``close()`` stops its threads."""

    def __init__(self, n_devices: int, backend: str, preset: str, step_threads: int = 1):
        self.config = preset_config(preset)
        self.fleet = make_fleet(load_scenario("corridor"), n_devices, detections=30)
        self.core = MappingCore(
            ServiceConfig(backend=backend, step_threads=step_threads), None, self.config
        )
        self.devices = [Device(ue.device_id, self.config, 2000, False) for ue in self.fleet]

    def batches(self, k: int) -> list:
        """Step k's validated batch of every device, as ``MappingCore._apply`` takes them."""
        work = []
        for device, ue in zip(self.devices, self.fleet, strict=True):
            raw = batch_header(ue.device_id, k + 1, 0) + ue.body(k)[1]
            work.append((device, validate_batch(types_pb2.DetectionBatch.FromString(raw)), None))
        return work

    def close(self) -> None:
        self.core._executor.shutdown()
        self.core._chunk_pool.shutdown()


def run(n_devices: int, steps: int, backend: str, preset: str, step_threads: int) -> dict:
    bench = BenchFleet(n_devices, backend, preset, step_threads)
    core, devices = bench.core, bench.devices
    work = [bench.batches(k) for k in range(steps)]
    try:
        for batches in work[: steps // 2]:
            core._apply(batches)
        wall, cpu = time.perf_counter(), time.process_time()
        step_s = 0.0
        for batches in work[steps // 2 :]:
            t0 = time.perf_counter()
            stepped, errors = core._step(batches)  # the two worker stages of _apply, timed
            step_s += time.perf_counter() - t0
            core._record(stepped)
            assert not errors, errors
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        bench.close()
    n = (steps - steps // 2) * n_devices
    components = sum(len(d.filter.mixture) for d in devices) / n_devices
    return {
        "devices": n_devices,
        "backend": backend,
        "preset": preset,
        "step_threads": step_threads,
        "wall_us_per_ue_step": round(wall / n * 1e6, 1),
        "cpu_us_per_ue_step": round(cpu / n * 1e6, 1),
        "step_us_per_ue_step": round(step_s / n * 1e6, 1),  # the filter stage (wall)
        "record_us_per_ue_step": round((wall - step_s) / n * 1e6, 1),  # the record stage
        "ue_steps_per_s": round(n / wall),
        "mean_components": round(components, 1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1000])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--backend", choices=["numpy", "vectorized", "warp"], default="vectorized")
    p.add_argument("--preset", default="paper")
    p.add_argument("--step-threads", type=int, default=1)
    args = p.parse_args()
    print("| devices | us per UE-step (wall) | of which step | record | CPU us | UE-steps/s |"
          " components per UE |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.devices:
        r = run(n, args.steps, args.backend, args.preset, args.step_threads)
        print(f"| {n} | {r['wall_us_per_ue_step']} | {r['step_us_per_ue_step']} |"
              f" {r['record_us_per_ue_step']} | {r['cpu_us_per_ue_step']} |"
              f" {r['ue_steps_per_s']} | {r['mean_components']} |", flush=True)  # fmt: skip
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
