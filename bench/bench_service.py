"""Benchmarks of the mapping service on this machine.

    python bench/bench_service.py zenoh --devices 1000 --rate 10 --detections 30 --duration 20
    python bench/bench_service.py grpc-unary --concurrency 64 --duration 10
    python bench/bench_service.py grpc-stream --per-message 64 --duration 10

The service runs in this process (gRPC + embedded Zenoh peer on loopback, random ports); the
load generator runs in a separate process (``multiprocessing``, spawn), so both share the
machine's cores. ``--backend null`` replaces the EK-PHD step by a no-op (empty posterior) to
measure the service's own ingestion/batching/publication cost; numpy is the real filter.

zenoh: every UE publishes one batch per 1/rate s (reliable, CongestionControl.BLOCK); latency is
UE publish time (batch timestamp) -> the device's map snapshot updated (both on this host's
clock). Reports batches published/accepted/applied (lost = published - applied), p50/p99/max
latency, and stepper calls. grpc-*: batches/s accepted over gRPC.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import socket
import sys
import time
from pathlib import Path

import numpy as np

from radarmap.filter import GaussianMixture, StepResult
from radarmap.service.config import ServiceConfig
from radarmap.service.server import ServiceThread

ROOT = Path(__file__).resolve().parent.parent


class NullStepper:
    """A stepper that does no filtering (measures everything around the filter)."""

    def __init__(self, config) -> None:
        self.config = config

    def step(self, states, ue_xy, detections):
        out = []
        for s, u, d in zip(states, np.asarray(ue_xy).reshape(-1, 2), detections, strict=True):
            out.append(
                StepResult(
                    s.steps,
                    u,
                    GaussianMixture.empty(),
                    GaussianMixture.empty(),
                    np.zeros(len(d), dtype=bool),
                )
            )
            s.ue_xy = u
            s.steps += 1
        return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _factory(backend: str):
    return NullStepper if backend == "null" else None


def _zenoh_load(endpoint, devices, rate, detections, duration, queue) -> None:
    from radarmap.scenario import load_scenario
    from radarmap.service.uesim import make_fleet, publish_fleet

    fleet = make_fleet(load_scenario("corridor"), devices, detections=detections)
    t0 = time.perf_counter()
    sent = publish_fleet(fleet, [endpoint], rate, duration_s=duration)
    queue.put({"published": sent, "publish_wall_s": time.perf_counter() - t0})


def bench_zenoh(args) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_listen=[endpoint],
        backend="numpy" if args.backend == "null" else args.backend,
        log_level="WARNING",
        zenoh_publish_maps=not args.no_maps,
    )
    latencies: list[int] = []
    with ServiceThread(cfg, _factory(args.backend)) as svc:
        core = svc.core
        publish = core.on_maps

        def on_maps(updated):
            latencies.extend(snap.updated_ns - snap.last_batch_ns for _, snap in updated)
            return publish(updated) if publish is not None else 0

        core.on_maps = on_maps
        queue = mp.get_context("spawn").Queue()
        proc = mp.get_context("spawn").Process(
            target=_zenoh_load,
            args=(endpoint, args.devices, args.rate, args.detections, args.duration, queue),
        )
        proc.start()
        load = queue.get(timeout=args.duration + 300)
        proc.join(30)
        deadline = time.monotonic() + args.drain_timeout
        while time.monotonic() < deadline and core.stats.applied < load["published"]:
            time.sleep(0.05)
        s = core.stats
        lat = np.array(latencies) / 1e6
        return {
            "mode": "zenoh",
            "backend": args.backend,
            "devices": args.devices,
            "rate_hz": args.rate,
            "detections": args.detections,
            "duration_s": args.duration,
            **load,
            "received": s.zenoh_received,
            "accepted": s.accepted,
            "applied": s.applied,
            "lost": load["published"] - s.applied,
            "dropped": dict(s.zenoh_dropped),
            "stepper_calls": s.stepper_calls,
            "mean_devices_per_step": s.applied / max(s.stepper_calls, 1),
            "maps_published": s.maps_published,
            "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else None,
            "latency_ms_max": float(lat.max()) if len(lat) else None,
        }


def _grpc_load(target, mode, concurrency, per_message, duration, devices, queue) -> None:
    import grpc

    from radarmap_client import make_batch
    from radarmap_client.v1 import mapping_service_pb2 as pb
    from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc

    rng = np.random.default_rng(0)
    dets = np.column_stack([rng.uniform(1, 8, 30), rng.uniform(-3, 3, 30)])
    template = make_batch("x", 0, (60.0, 36.0), dets)

    async def main() -> int:
        channels = [grpc.aio.insecure_channel(target) for _ in range(4)]
        stubs = [pb_grpc.MappingServiceStub(ch) for ch in channels]
        end = time.perf_counter() + duration
        count = 0

        async def unary_worker(w: int) -> None:
            nonlocal count
            stub = stubs[w % len(stubs)]
            seq = 0
            b = pb.PushBatchRequest()
            b.batch.CopyFrom(template)
            b.batch.device_id = f"u-{w % devices:04d}-{w}"
            while time.perf_counter() < end:
                seq += 1
                b.batch.seq = seq
                await stub.PushBatch(b)
                count += 1

        async def stream_worker(w: int) -> None:
            nonlocal count
            stub = stubs[w % len(stubs)]

            async def gen():
                nonlocal count
                seq = 0
                while time.perf_counter() < end:
                    msg = pb.StreamBatchesRequest()
                    for _ in range(per_message):
                        seq += 1
                        b = msg.batches.add()
                        b.CopyFrom(template)
                        b.device_id = f"s-{w}"
                        b.seq = seq
                    count += per_message
                    yield msg

            await stub.StreamBatches(gen())

        worker = unary_worker if mode == "grpc-unary" else stream_worker
        t0 = time.perf_counter()
        await asyncio.gather(*(worker(w) for w in range(concurrency)))
        wall = time.perf_counter() - t0
        for ch in channels:
            await ch.close()
        queue.put({"sent": count, "wall_s": wall})
        return count

    asyncio.run(main())


def bench_grpc(args) -> dict:
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_mode="off",
        log_level="WARNING",
        backend="numpy" if args.backend == "null" else args.backend,
        max_pending_per_device=10**9,
    )
    with ServiceThread(cfg, _factory(args.backend)) as svc:
        queue = mp.get_context("spawn").Queue()
        proc = mp.get_context("spawn").Process(
            target=_grpc_load,
            args=(
                svc.target,
                args.mode,
                args.concurrency,
                args.per_message,
                args.duration,
                args.devices,
                queue,
            ),
        )
        proc.start()
        load = queue.get(timeout=args.duration + 120)
        proc.join(30)
        s = svc.core.stats
        return {
            "mode": args.mode,
            "backend": args.backend,
            "concurrency": args.concurrency,
            "per_message": args.per_message if args.mode == "grpc-stream" else 1,
            **load,
            "accepted": s.accepted,
            "batches_per_s": s.accepted / load["wall_s"],
            "applied_at_end": s.applied,
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=["zenoh", "grpc-unary", "grpc-stream"])
    p.add_argument("--backend", choices=["numpy", "warp", "null"], default="numpy")
    p.add_argument("--devices", type=int, default=1000)
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--detections", type=int, default=30)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--drain-timeout", type=float, default=120.0)
    p.add_argument("--no-maps", action="store_true", help="do not publish map updates")
    p.add_argument("--concurrency", type=int, default=64)
    p.add_argument("--per-message", type=int, default=64)
    args = p.parse_args()
    result = bench_zenoh(args) if args.mode == "zenoh" else bench_grpc(args)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
