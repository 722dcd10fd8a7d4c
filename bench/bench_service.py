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

Soak and overload runs (Zenoh and gRPC UEs together, durable state, RSS over time):
bench/bench_soak.py, which reuses this file's Zenoh generator.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import multiprocessing as mp
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
from benchlib import HostCpuMeter, use_source_tree

use_source_tree()
from radarmap.filter import GaussianMixture, StepResult  # noqa: E402
from radarmap.service.config import ServiceConfig  # noqa: E402
from radarmap.service.core import LatencyHistogram  # noqa: E402
from radarmap.service.map_wire import len_field, timestamp, varint  # noqa: E402
from radarmap.service.server import ServiceThread  # noqa: E402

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


def latency_fields(summary: dict[str, float]) -> dict[str, float]:
    """A LatencyHistogram summary as the report's latency_ms_* fields."""
    out = {f"latency_ms_{q}": round(summary[f"{q}_ms"], 2) for q in ("p50", "p90", "p99", "max")}
    return {**out, "latency_batches": summary["count"]}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _factory(backend: str):
    return NullStepper if backend == "null" else None


def _service_backend(backend: str) -> str:
    return "numpy" if backend == "null" else backend


def thread_cpu() -> dict[str, float]:
    """CPU seconds (user + system) of each thread of this process, summed by thread name."""
    tick = os.sysconf("SC_CLK_TCK")
    py_names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, float] = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        name = py_names.get(int(task.name)) or stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        name = name.rstrip("0123456789").rstrip("-_") or name  # zenoh pools: rx-0, rx-1 ...
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def cpu_delta(before: dict[str, float], after: dict[str, float], wall: float) -> dict:
    """Per-thread-name CPU use between two thread_cpu() readings, in % of one core."""
    per = {k: after[k] - before.get(k, 0.0) for k in after}
    per = {k: round(100 * v / wall, 1) for k, v in sorted(per.items(), key=lambda kv: -kv[1])}
    return {k: v for k, v in per.items() if v >= 0.5}


def _header_prefix(device_id: str) -> bytes:
    from radarmap_client.v1 import types_pb2

    return types_pb2.DetectionBatch(device_id=device_id).SerializeToString()


def _timestamped(prefix: bytes, seq: int, now_ns: int) -> bytes:
    """``prefix`` (field 1) + seq (field 2) + timestamp (field 3), hand-encoded (protobuf's
    encoding; equal to batch_header(), ~3x cheaper)."""
    return prefix + b"\x10" + varint(seq) + len_field(0x1A, timestamp(now_ns))


def _wait_applied(session, device_ids: list[str], last_seq: int, timeout_s: float) -> None:
    """Before a generator closes its Zenoh session: wait until the services' online maps show
    every one of its UEs' last batch applied (or ``timeout_s``). ``put`` returns once a sample
    is queued, and closing the session drops what is still queued, which the services'
    back-pressure can keep there for seconds (a fixed 1-s wait lost the last 720 samples of a
    back-pressured soak)."""
    from radarmap_client.v1 import types_pb2

    waiting = set(device_ids)
    deadline = time.monotonic() + timeout_s
    while waiting and time.monotonic() < deadline:
        for reply in session.get("radarmap/v1/ue/*/map?view=online", timeout=10.0):
            if reply.ok is not None:
                done = types_pb2.DeviceMap.FromString(reply.ok.payload.to_bytes())
                if done.last_seq >= last_seq:
                    waiting.discard(done.device_id)
        if waiting:
            time.sleep(0.5)


def _zenoh_load(
    endpoints, devices, rate, detections, duration, burst, queue, part=(0, 1), partitions=1
) -> None:
    """The load generator (a separate process): N simulated UEs over one Zenoh session,
    connected to every service endpoint (one per partition; Zenoh routes each UE's samples to
    the service that subscribes to its key).

    One publisher per UE (its own key), reliable, CongestionControl.BLOCK; payloads
    pre-serialized (per publish only the seq/timestamp header is encoded). Pacing on the
    monotonic clock: UE i publishes its k-th batch at t0 + (k + i/N)/rate (spread over the
    period, as independent UEs do) or, with ``burst``, all N at t0 + k/rate. The batch
    timestamp is the wall clock (time.time_ns) just before the put.
    """
    import zenoh

    from radarmap.scenario import load_scenario
    from radarmap.service.uesim import make_fleet, pingpong_index
    from radarmap_client.publisher import declare_detections_publisher, zenoh_config

    index, parts = part  # this generator publishes for UEs index, index + parts, ...
    everyone = make_fleet(load_scenario("corridor"), devices, detections=detections)
    fleet = [
        dataclasses.replace(ue, device_id=partitioned_id(ue.device_id, i, partitions))
        for i, ue in enumerate(everyone)
    ][index::parts]
    session = zenoh.open(zenoh_config("peer", connect=list(endpoints)))
    pubs = [declare_detections_publisher(session, ue.device_id) for ue in fleet]
    prefixes = [_header_prefix(ue.device_id) for ue in fleet]
    n_scans = [len(ue.bodies) for ue in fleet]
    time.sleep(1.0)  # let the routes to the service settle
    queue.put({"ready": True})
    period = 1.0 / rate
    n = len(fleet)
    slot = 0.0 if burst else period / n
    shift = 0.0 if burst else period * index / devices
    total = round(duration * rate) * n

    cpu0, t0 = time.process_time(), time.monotonic()
    max_lag = 0.0
    c = 0
    time_ns, monotonic, sleep = time.time_ns, time.monotonic, time.sleep
    while c < total:
        k, i = divmod(c, n)
        due = t0 + shift + k * period + i * slot
        now = monotonic()
        if due > now:
            sleep(max(due - now, 0.0005))
            continue
        max_lag = max(max_lag, now - due)
        ue = fleet[i]
        body = ue.bodies[pingpong_index(k, n_scans[i], ue.start)]
        pubs[i].put(_timestamped(prefixes[i], k + 1, time_ns()) + body)
        c += 1
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    _wait_applied(session, [ue.device_id for ue in fleet], round(duration * rate), 300.0)
    for pub in pubs:
        pub.undeclare()
    session.close()
    queue.put(
        {
            "published": c,
            "publish_wall_s": round(wall, 3),
            "publish_rate": round(c / wall, 1),
            "max_lag_behind_schedule_ms": round(1000 * max_lag, 1),
            "generator_cpu_percent": round(100 * cpu / wall, 1),
        }
    )


class _CoreProbe:
    """What a run reports of one service's core, measured between start() and report()."""

    def __init__(self, core, target: str) -> None:
        self.core = core
        self.target = target  # the service's gRPC address

    def start(self) -> None:
        self.cpu0, self.threads0, self.wall0 = time.process_time(), thread_cpu(), time.monotonic()
        self.step0, self.record0 = self.core.stats.step_seconds, self.core.stats.record_seconds

    def applied(self) -> int:
        return self.core.stats.applied

    def report(self) -> dict:
        s = self.core.stats
        wall = time.monotonic() - self.wall0
        return {
            "received": s.zenoh_received,
            "accepted": s.accepted,
            "applied": s.applied,
            "dropped": dict(s.zenoh_dropped),
            "stepper_calls": s.stepper_calls,
            "maps_published": s.maps_published,
            "latency": s.latency.state(),
            "wall_s": wall,
            "cpu_s": time.process_time() - self.cpu0,
            "threads_cpu_percent": cpu_delta(self.threads0, thread_cpu(), wall),
            "step_busy_s": s.step_seconds - self.step0,
            "record_busy_s": s.record_seconds - self.record0,
        }


def _partition_main(cfg: ServiceConfig, backend: str, conn, probe_class: type) -> None:
    """A service process of a partitioned run: one ServiceThread and its probe (a class
    taking ``(core, target)``), whose methods are called by name over ``conn``."""
    with ServiceThread(cfg, _factory(backend)) as svc:
        probe = probe_class(svc.core, svc.target)
        conn.send(("ready", svc.target))
        while (msg := conn.recv()) != "stop":
            conn.send(getattr(probe, msg)())


class _PartitionProcess:
    """A probe (default _CoreProbe) of a service in its own process (``--partitions`` > 1);
    ``call(name)`` runs the probe's method ``name`` there."""

    def __init__(
        self, ctx, cfg: ServiceConfig, backend: str, probe_class: type = _CoreProbe
    ) -> None:
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_partition_main, args=(cfg, backend, child, probe_class))

    def __enter__(self) -> _PartitionProcess:
        self._proc.start()
        if not self._conn.poll(300):
            raise RuntimeError("a service process did not start")
        _, self.target = self._conn.recv()
        return self

    def __exit__(self, *exc) -> None:
        self._conn.send("stop")
        self._proc.join(60)

    def call(self, name: str):
        self._conn.send(name)
        return self._conn.recv()

    def start(self) -> None:
        self.call("start")

    def applied(self) -> int:
        return self.call("applied")

    def report(self) -> dict:
        return self.call("report")


ECHO_SYNC_THREADS = 4
"""Handler threads of ``--backend echo-sync`` (2-8 gave the same cost per call here)."""


def _echo_main(conn, sync: bool) -> None:
    """A plain gRPC server whose PushBatch answers at once: grpc.aio (``--backend echo``,
    the reference: what grpc.aio itself costs per call on this host) or, with ``sync``,
    grpc's thread-pool server (``--backend echo-sync``), which the issue's grpc.aio service
    may not use but which shows what the asyncio layer costs."""
    import grpc

    from radarmap_client.v1 import mapping_service_pb2 as pb
    from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc

    calls = 0
    counting = threading.Lock()  # the sync server answers on several threads

    def answer(request):
        nonlocal calls
        with counting:
            calls += 1
        return pb.PushBatchResponse(device_id=request.batch.device_id, seq=request.batch.seq)

    class Echo(pb_grpc.MappingServiceServicer):
        async def PushBatch(self, request, context):  # noqa: N802
            return answer(request)

    class SyncEcho(pb_grpc.MappingServiceServicer):
        def PushBatch(self, request, context):  # noqa: N802
            return answer(request)

    def serve(msg: str) -> bool:
        """Answer one message of the bench's pipe; False on "stop"."""
        nonlocal cpu0, wall0, calls0
        if msg == "stop":
            return False
        if msg == "start":
            cpu0, wall0, calls0 = time.process_time(), time.monotonic(), calls
            conn.send(None)
        else:
            n = calls - calls0
            conn.send(
                {"accepted": n, "applied": n, "stepper_calls": 0,
                 "cpu_s": time.process_time() - cpu0, "wall_s": time.monotonic() - wall0,
                 "threads_cpu_percent": {}}
            )  # fmt: skip
        return True

    cpu0 = wall0 = 0.0
    calls0 = 0
    if sync:
        from concurrent.futures import ThreadPoolExecutor

        server = grpc.server(ThreadPoolExecutor(ECHO_SYNC_THREADS))
        pb_grpc.add_MappingServiceServicer_to_server(SyncEcho(), server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        conn.send(("ready", f"127.0.0.1:{port}"))
        while serve(conn.recv()):
            pass
        server.stop(0)
        return

    async def main() -> None:
        server = grpc.aio.server()
        pb_grpc.add_MappingServiceServicer_to_server(Echo(), server)
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        conn.send(("ready", f"127.0.0.1:{port}"))
        loop = asyncio.get_running_loop()
        while serve(await loop.run_in_executor(None, conn.recv)):
            pass
        await server.stop(0)

    asyncio.run(main())


class _EchoProcess(_PartitionProcess):
    """The echo server of ``--backend echo`` (``echo-sync``: ``sync``) in its own process,
    reporting like a service."""

    def __init__(self, ctx, sync: bool = False) -> None:
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_echo_main, args=(child, sync))


def partition_patterns(k: int, partitions: int) -> list[str]:
    """Partition k of ``partitions``: one pattern (each pattern is a subscription with its own
    rx thread in the service), the ids of ``partitioned_id``; every id when there is one."""
    return ["*"] if partitions == 1 else [f"p{k}-$*"]


def partitioned_id(device_id: str, i: int, partitions: int) -> str:
    """The id of the bench's i-th device: prefixed by its partition ``p{i % partitions}-``."""
    return device_id if partitions == 1 else f"p{i % partitions}-{device_id}"


def _start_services(
    stack: contextlib.ExitStack, ctx, cfgs: list, backend: str, probe_class: type = _CoreProbe
) -> list:
    """One probe per service: in this process for one (its threads' CPU reported by name),
    else one process each."""
    if len(cfgs) == 1:
        svc = stack.enter_context(ServiceThread(cfgs[0], _factory(backend)))
        return [probe_class(svc.core, svc.target)]
    return [stack.enter_context(_PartitionProcess(ctx, c, backend, probe_class)) for c in cfgs]


def _service_config(args, k: int, **transport) -> ServiceConfig:
    """Partition k's service: the bench's backend and step-loop flags, plus the transport's
    own settings (``transport``)."""
    return ServiceConfig(
        grpc_address="127.0.0.1:0",
        device_patterns=partition_patterns(k, args.partitions),
        backend=_service_backend(args.backend),
        log_level="WARNING",
        batch_linger_ms=args.linger_ms,
        batch_min_devices=args.min_devices,
        step_threads=args.step_threads,
        pipeline_steps=args.pipeline,
        gc_young_threshold=args.gc_young_threshold,
        **transport,
    )


def _partition_cpu_percent(reports: list[dict]) -> list[float]:
    """Each service process's CPU over its wall time, in %."""
    return [round(100 * r["cpu_s"] / r["wall_s"], 1) for r in reports]


def bench_zenoh(args) -> dict:
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(args.partitions)]
    cfgs = [
        _service_config(
            args,
            k,
            zenoh_listen=[endpoint],
            zenoh_publish_maps=not args.no_maps,
            zenoh_map_interval_ms=args.map_interval_ms,
        )
        for k, endpoint in enumerate(endpoints)
    ]
    ctx = mp.get_context("spawn")
    with contextlib.ExitStack() as stack:
        probes = _start_services(stack, ctx, cfgs, args.backend)
        queue = ctx.Queue()
        procs = [
            ctx.Process(
                target=_zenoh_load,
                args=(
                    endpoints,
                    args.devices,
                    args.rate,
                    args.detections,
                    args.duration,
                    args.burst,
                    queue,
                    (g, args.generators),
                    args.partitions,
                ),
            )
            for g in range(args.generators)
        ]
        for proc in procs:
            proc.start()
        for _ in procs:
            assert queue.get(timeout=300)["ready"]
        for probe in probes:
            probe.start()
        host = HostCpuMeter()
        parts = [queue.get(timeout=args.duration + 300) for _ in procs]
        load = {
            "published": sum(p["published"] for p in parts),
            "publish_wall_s": max(p["publish_wall_s"] for p in parts),
            "max_lag_behind_schedule_ms": max(p["max_lag_behind_schedule_ms"] for p in parts),
            "generator_cpu_percent": round(sum(p["generator_cpu_percent"] for p in parts), 1),
            "generators": len(parts),
        }
        load["publish_rate"] = round(load["published"] / load["publish_wall_s"], 1)
        deadline = time.monotonic() + args.drain_timeout
        while time.monotonic() < deadline and sum(p.applied() for p in probes) < load["published"]:
            time.sleep(0.02)
        host_cpu = host.percentages()
        reports = [probe.report() for probe in probes]
        for proc in procs:
            proc.join(30)
    applied = sum(r["applied"] for r in reports)
    dropped: dict[str, int] = {}
    for r in reports:
        for reason, n in r["dropped"].items():
            dropped[reason] = dropped.get(reason, 0) + n
    threads: dict[str, float] = {}
    for r in reports:
        for name, pct in r["threads_cpu_percent"].items():
            threads[name] = round(threads.get(name, 0.0) + pct, 1)
    wall = max(r["wall_s"] for r in reports)
    calls = sum(r["stepper_calls"] for r in reports)
    lat = LatencyHistogram.merged([r["latency"] for r in reports]).summary()
    return {
        "mode": "zenoh",
        "backend": args.backend,
        "devices": args.devices,
        "partitions": args.partitions,
        "rate_hz": args.rate,
        "detections": args.detections,
        "duration_s": args.duration,
        "pacing": "burst" if args.burst else "spread",
        **load,
        "received": sum(r["received"] for r in reports),
        "accepted": sum(r["accepted"] for r in reports),
        "applied": applied,
        "lost": load["published"] - applied,
        "dropped": dropped,
        "stepper_calls": calls,
        "mean_devices_per_step": round(applied / max(calls, 1), 1),
        "maps_published": sum(r["maps_published"] for r in reports),
        **latency_fields(lat),
        "service_wall_s": round(wall, 2),
        "service_cpu_percent": round(100 * sum(r["cpu_s"] for r in reports) / wall, 1),
        "partition_cpu_percent": _partition_cpu_percent(reports),
        "service_threads_cpu_percent": dict(sorted(threads.items(), key=lambda kv: -kv[1])),
        # the busiest partition's workers
        "step_worker_busy_percent": round(
            100 * max(r["step_busy_s"] / r["wall_s"] for r in reports), 1
        ),
        "record_worker_busy_percent": round(
            100 * max(r["record_busy_s"] / r["wall_s"] for r in reports), 1
        ),
        **host_cpu,
    }


def _grpc_load(targets, mode, concurrency, per_message, duration, devices, queue) -> None:
    """The gRPC load (a separate process): ``concurrency`` workers, worker w pushing for
    devices of partition w % len(targets) (``partitioned_id``) to that partition's target."""
    import grpc

    from radarmap_client import make_batch
    from radarmap_client.v1 import mapping_service_pb2 as pb
    from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc

    rng = np.random.default_rng(0)
    dets = np.column_stack([rng.uniform(1, 8, 30), rng.uniform(-3, 3, 30)])
    template = make_batch("x", 0, (60.0, 36.0), dets)

    async def main() -> int:
        channels = [[grpc.aio.insecure_channel(t) for _ in range(4)] for t in targets]
        stubs = [[pb_grpc.MappingServiceStub(ch) for ch in chs] for chs in channels]

        def stub_of(w: int):
            mine = stubs[w % len(targets)]  # partitioned_id(..., w, len(targets))
            return mine[(w // len(targets)) % len(mine)]

        end = time.perf_counter() + duration
        count = 0

        async def unary_worker(w: int) -> None:
            nonlocal count
            stub = stub_of(w)
            seq = 0
            b = pb.PushBatchRequest()
            b.batch.CopyFrom(template)
            b.batch.device_id = partitioned_id(f"u-{w % devices:04d}-{w}", w, len(targets))
            while time.perf_counter() < end:
                seq += 1
                b.batch.seq = seq
                await stub.PushBatch(b)
                count += 1

        async def stream_worker(w: int) -> None:
            nonlocal count
            stub = stub_of(w)

            async def gen():
                nonlocal count
                seq = 0
                while time.perf_counter() < end:
                    msg = pb.StreamBatchesRequest()
                    for _ in range(per_message):
                        seq += 1
                        b = msg.batches.add()
                        b.CopyFrom(template)
                        b.device_id = partitioned_id(f"s-{w}", w, len(targets))
                        b.seq = seq
                    count += per_message
                    yield msg

            await stub.StreamBatches(gen())

        worker = unary_worker if mode == "grpc-unary" else stream_worker
        t0, cpu0 = time.perf_counter(), time.process_time()
        await asyncio.gather(*(worker(w) for w in range(concurrency)))
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        for ch in (ch for chs in channels for ch in chs):
            await ch.close()
        queue.put(
            {
                "sent": count,
                "wall_s": wall,
                "generator_cpu_s": cpu,
                "generator_cpu_percent": round(100 * cpu / wall, 1),
            }
        )
        return count

    asyncio.run(main())


def bench_grpc(args) -> dict:
    cfgs = [
        _service_config(
            args, k, zenoh_mode="off", max_pending_per_device=10**9, max_pending_total=10**9
        )
        for k in range(args.partitions)
    ]
    ctx = mp.get_context("spawn")
    with contextlib.ExitStack() as stack:
        if args.backend in ("echo", "echo-sync"):
            sync = args.backend == "echo-sync"
            probes = [stack.enter_context(_EchoProcess(ctx, sync)) for _ in cfgs]
        else:
            probes = _start_services(stack, ctx, cfgs, args.backend)
        for probe in probes:
            probe.start()
        queue = ctx.Queue()
        proc = ctx.Process(
            target=_grpc_load,
            args=(
                [p.target for p in probes],
                args.mode,
                args.concurrency,
                args.per_message,
                args.duration,
                args.devices,
                queue,
            ),
        )
        proc.start()
        host = HostCpuMeter()
        load = queue.get(timeout=args.duration + 120)
        host_cpu = host.percentages()
        proc.join(30)
        reports = [probe.report() for probe in probes]
    accepted = sum(r["accepted"] for r in reports)
    return {
        "mode": args.mode,
        "backend": args.backend,
        "partitions": args.partitions,
        "concurrency": args.concurrency,
        "per_message": args.per_message if args.mode == "grpc-stream" else 1,
        **load,
        "accepted": accepted,
        "batches_per_s": accepted / load["wall_s"],
        # CPU per accepted batch: all service processes, and the load generator's
        "service_cpu_us_per_batch": round(1e6 * sum(r["cpu_s"] for r in reports) / accepted, 1),
        "generator_cpu_us_per_batch": round(1e6 * load["generator_cpu_s"] / accepted, 1),
        "applied_at_end": sum(r["applied"] for r in reports),
        "stepper_calls": sum(r["stepper_calls"] for r in reports),
        "partition_cpu_percent": _partition_cpu_percent(reports),
        "service_threads_cpu_percent": reports[0]["threads_cpu_percent"],
        **host_cpu,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=["zenoh", "grpc-unary", "grpc-stream"])
    p.add_argument(
        "--backend",
        choices=["numpy", "vectorized", "warp", "null", "echo", "echo-sync"],
        default="numpy",
        help="null: the service without the filter; echo (grpc modes): a plain grpc.aio server "
        "answering PushBatch at once instead of the service, the host's reference; echo-sync: "
        "the same on grpc's thread-pool server",
    )
    p.add_argument("--devices", type=int, default=1000)
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--detections", type=int, default=30)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--drain-timeout", type=float, default=120.0)
    p.add_argument("--no-maps", action="store_true", help="do not publish map updates")
    p.add_argument(
        "--map-interval-ms", type=float, default=500.0, help="zenoh_map_interval_ms (drop mode)"
    )
    p.add_argument(
        "--burst", action="store_true", help="all UEs publish at once each period (not spread)"
    )
    p.add_argument(
        "--linger-ms",
        type=float,
        default=ServiceConfig.batch_linger_ms,
        help="the service's batch_linger_ms",
    )
    p.add_argument(
        "--min-devices",
        type=int,
        default=ServiceConfig.batch_min_devices,
        help="the service's batch_min_devices",
    )
    p.add_argument(
        "--pipeline",
        action=argparse.BooleanOptionalAction,
        default=ServiceConfig.pipeline_steps,
        help="the service's pipeline_steps",
    )
    p.add_argument(
        "--step-threads",
        type=int,
        default=ServiceConfig.step_threads,
        help="the service's step_threads",
    )
    p.add_argument(
        "--gc-young-threshold",
        type=int,
        default=ServiceConfig.gc_young_threshold,
        help="the service's gc_young_threshold (0: Python's own)",
    )
    p.add_argument(
        "--generators", type=int, default=1, help="load generator processes (zenoh mode)"
    )
    p.add_argument(
        "--partitions",
        type=int,
        default=1,
        help="service processes, each serving the device ids with its prefix p{k}- "
        "(service.partition); 1: the service in this process, every device",
    )
    p.add_argument("--concurrency", type=int, default=64)
    p.add_argument("--per-message", type=int, default=64)
    args = p.parse_args()
    if args.partitions < 1:
        p.error("--partitions: at least 1")
    result = bench_zenoh(args) if args.mode == "zenoh" else bench_grpc(args)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
