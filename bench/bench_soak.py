"""Soak and overload benchmark of the mapping service (issue 6, item 3).

    python bench/bench_soak.py --devices 100 --rate 10 --detections 30 --duration 600
    python bench/bench_soak.py --devices 1000 --duration 60 --max-pending 20   # overload

N simulated UEs, a share of them (``--grpc-share``, default half) over gRPC and the rest over
Zenoh, stream for a bounded time against a service with durable state (``--state-dir``, default
a fresh temporary directory; fsync ``interval``) and the vectorized backend (``--backend``).
The service runs in this process (as in bench_service.py), or with ``--partitions K`` as K
processes, each serving the ids prefixed ``p{k}-`` with its state in ``STATE_DIR/p{k}``; each
load generator runs in its own process (spawn): the Zenoh one is bench_service's
``_zenoh_load`` (one reliable BLOCK publisher per UE), the gRPC one sends one unary PushBatch
per batch on the same schedule (``--grpc-mode stream``: one StreamBatches call per
``--stream-window`` batches) and retries a refused batch or window (RESOURCE_EXHAUSTED /
UNAVAILABLE / DEADLINE_EXCEEDED) with the same seqs after a back-off, so a refused batch is
either acknowledged later or counted as not sent. Everything targets 127.0.0.1 and stops after
``duration * rate`` batches per UE (gRPC UEs also at a deadline).

Every ``--sample-s`` seconds the service processes' RSS (/proc/self/status VmRSS, summed),
counters, its queue length, the state directory's size, the latency histogram, the host's steal
and idle shares since the previous sample (``benchlib.HostCpuMeter``) and the services' CPU per
batch applied since the previous sample, by thread name (``cpu_us_per_batch_by_thread``), are
sampled. Reported, with the host's shares over the whole run: ingestion rate, the service's CPU
per applied batch by thread name (``service_cpu_us_per_batch_by_thread``: each thread's CPU
since its process started, start-up included), publish-to-map latency p50/p90/p99/max (the
service's histogram: UE batch timestamp -> device map updated), batches lost (Zenoh: published -
applied - refused-and-counted; gRPC: acknowledged - applied, per device), RSS first/last/max and
its slope over the second half of the load ("flat": the fitted growth over that half is within
max(3 residual std, 2 MiB)), and, after the run, a restart on the same state directory that must
restore every device's applied step count.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_service as bs  # the generator and helpers of bench_service.py
from benchlib import HostCpuMeter

from radarmap.service.config import ServiceConfig
from radarmap.service.core import LatencyHistogram
from radarmap.service.grpc_api import SERVICE_NAME
from radarmap.service.map_wire import varint
from radarmap.service.server import ServiceThread

GRPC_PREFIX = "grpc"  # gRPC UEs' device ids: grpc-0000 ... (Zenoh UEs: ue-0000 ...)
RETRY_CODES = ("RESOURCE_EXHAUSTED", "UNAVAILABLE", "DEADLINE_EXCEEDED")
MAX_CATCHUP_BATCHES = 100  # most batches of one StreamBatches call of a UE behind schedule


def _grpc_soak_load(
    targets, devices, rate, detections, duration, deadline_s, go, queue, mode, window
) -> None:
    """gRPC load generator (a separate process): ``devices`` UEs, UE i served by partition
    i % len(targets) (its id prefixed as bench_service.partitioned_id does).

    UE i's k-th batch (seq k + 1) is due at t0 + (k + i/N)/rate and sent then, or at once when
    the UE is behind (no batch is skipped: a slow service slows the UE down). ``mode`` "unary":
    one PushBatch per batch, acknowledged by its reply; "stream": one StreamBatches call per
    ``window`` consecutive batches, each written when due, all acknowledged by the call's
    reply. A UE behind schedule catches up as a real one would: its call covers every batch
    already due (up to MAX_CATCHUP_BATCHES), and the batches due at once go in one message
    (StreamBatchesRequest's repeated field), since a call or a message per batch costs the
    service's loop far more than the batch. A refused batch (unary) or window (stream) is
    sent again with the same seqs (and
    their original timestamps) after an exponential back-off (50 ms .. 1 s; the service
    acknowledges what it already accepted as duplicates); at the deadline (t0 + deadline_s) a
    UE stops and its unacknowledged batches count as not sent. Requests are pre-serialized
    bytes: field 1 is the batch in both PushBatchRequest and StreamBatchesRequest.
    """
    import grpc

    from radarmap.scenario import load_scenario
    from radarmap.service.uesim import make_fleet, pingpong_index
    from radarmap_client.v1 import mapping_service_pb2 as pb

    parts = len(targets)
    fleet = make_fleet(load_scenario("corridor"), devices, detections=detections, prefix="grpc")
    ids = [bs.partitioned_id(ue.device_id, i, parts) for i, ue in enumerate(fleet)]
    prefixes = [bs._header_prefix(device_id) for device_id in ids]
    per_ue = round(duration * rate)
    period = 1.0 / rate
    queue.put({"ready": True})
    go.wait()

    async def main() -> dict:
        channels = [[grpc.aio.insecure_channel(t) for _ in range(4)] for t in targets]
        method = f"/{SERVICE_NAME}/" + ("PushBatch" if mode == "unary" else "StreamBatches")
        make = "unary_unary" if mode == "unary" else "stream_unary"
        reply_type = pb.PushBatchResponse if mode == "unary" else pb.StreamBatchesResponse
        calls = [
            [
                getattr(ch, make)(
                    method, request_serializer=None, response_deserializer=reply_type.FromString
                )
                for ch in per_target
            ]
            for per_target in channels
        ]
        acked = [0] * devices
        refused: dict[str, int] = {}
        rtts: list[float] = []
        t0 = time.monotonic()
        end = t0 + deadline_s
        max_lag = 0.0
        duplicates = 0

        def request(i: int, k: int, stamp_ns: int) -> bytes:
            ue = fleet[i]
            batch = bs._timestamped(prefixes[i], k + 1, stamp_ns)
            batch += ue.bodies[pingpong_index(k, len(ue.bodies), ue.start)]
            return b"\x0a" + varint(len(batch)) + batch

        def due_at(i: int, k: int) -> float:
            """When UE i's batch k is due (monotonic clock)."""
            return t0 + (k + i / devices) * period

        def due_count(i: int) -> int:
            """How many of UE i's batches are due by now (the k with due_at(i, k) <= now)."""
            return max(0, math.floor((time.monotonic() - t0) * rate - i / devices) + 1)

        async def when_due(i: int, k: int, stamps: list, j: int) -> None:
            """Wait until UE i's batch k is due; stamp it (stamps[j]) when first sent."""
            nonlocal max_lag
            if stamps[j] is not None:  # a retry: at once, with its first timestamp
                return
            due = due_at(i, k)
            now = time.monotonic()
            if due > now:
                await asyncio.sleep(due - now)
            else:
                max_lag = max(max_lag, now - due)
            stamps[j] = time.time_ns()

        async def send(i: int, first: int, stamps: list) -> bool:
            """UE i's batches first .. first + len(stamps) - 1 until acknowledged (True) or
            the deadline / a code that is not retried (False); stamps[j] is the timestamp of
            batch first + j once first sent (None before)."""
            nonlocal duplicates
            call = calls[i % parts][(i // parts) % 4]
            backoff = 0.05
            sent_at = [0.0]  # when the last batch of the request was handed to grpc

            async def requests():
                j = 0
                while j < len(stamps):
                    await when_due(i, first + j, stamps, j)
                    message = [request(i, first + j, stamps[j])]
                    j += 1
                    while j < len(stamps) and due_at(i, first + j) <= time.monotonic():
                        await when_due(i, first + j, stamps, j)
                        message.append(request(i, first + j, stamps[j]))
                        j += 1
                    sent_at[0] = time.monotonic()
                    yield b"".join(message)

            while time.monotonic() < end:
                try:
                    if mode == "unary":
                        await when_due(i, first, stamps, 0)
                        sent_at[0] = time.monotonic()
                        reply = await call(request(i, first, stamps[0]), timeout=30.0)
                        duplicates += reply.duplicate
                    else:
                        reply = await call(requests(), timeout=30.0 + len(stamps) * period)
                        duplicates += reply.duplicates
                    rtts.append(time.monotonic() - sent_at[0])
                    acked[i] += len(stamps)
                    return True
                except grpc.aio.AioRpcError as exc:
                    code = exc.code().name
                    refused[code] = refused.get(code, 0) + 1
                    if code not in RETRY_CODES:
                        return False
                    await asyncio.sleep(backoff)
                    backoff = min(2 * backoff, 1.0)
            return False

        async def ue_main(i: int) -> None:
            first = 0
            while first < per_ue:
                n = 1
                if mode == "stream":
                    n = min(max(window, due_count(i) - first), MAX_CATCHUP_BATCHES)
                n = min(n, per_ue - first)
                if not await send(i, first, [None] * n):
                    return
                first += n

        await asyncio.gather(*(ue_main(i) for i in range(devices)))
        wall = time.monotonic() - t0
        for per_target in channels:
            for ch in per_target:
                await ch.close()
        rt = np.asarray(rtts) * 1000.0 if rtts else np.zeros(1)
        total = sum(acked)
        return {
            "mode": mode,
            "stream_window": window if mode == "stream" else None,
            "scheduled": per_ue * devices,
            "acknowledged": total,
            "not_sent": per_ue * devices - total,
            "refused_attempts": refused,
            "acknowledged_duplicates": duplicates,
            "acked_per_device": dict(zip(ids, acked, strict=True)),
            "send_wall_s": round(wall, 2),
            "ack_rate": round(total / wall, 1),
            "max_lag_behind_schedule_ms": round(1000 * max_lag, 1),
            "ack_rtt_ms_p50": round(float(np.percentile(rt, 50)), 2),
            "ack_rtt_ms_p99": round(float(np.percentile(rt, 99)), 2),
            "ack_rtt_ms_max": round(float(rt.max()), 2),
        }

    queue.put(asyncio.run(main()))


def rss_mib() -> float:
    """VmRSS of this (the service's) process, MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def dir_mib(path: str) -> float:
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.stat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total / 2**20


def _quantile_ms(edges: np.ndarray, counts: np.ndarray, q: float) -> float:
    """The q-quantile of a histogram window (upper bin edge, as LatencyHistogram does)."""
    total = int(counts.sum())
    if total == 0:
        return 0.0
    i = int(np.searchsorted(np.cumsum(counts), q * total, side="left"))
    return float(edges[min(i, len(edges) - 1)]) / 1e6


def rss_trend(samples: list[dict], t_load_end: float) -> dict:
    """RSS first/last/max and the least-squares slope over the second half of the load."""
    load = [s for s in samples if s["t_s"] <= t_load_end] or samples
    rss = [s["rss_mib"] for s in samples]
    out = {
        "rss_mib_first": round(rss[0], 1),
        "rss_mib_last": round(rss[-1], 1),
        "rss_mib_max": round(max(rss), 1),
    }
    half = [s for s in load if s["t_s"] >= load[-1]["t_s"] / 2]
    if len(half) >= 3:
        t = np.array([s["t_s"] for s in half])
        r = np.array([s["rss_mib"] for s in half])
        slope, icpt = np.polyfit(t, r, 1)
        resid = float(np.std(r - (slope * t + icpt)))
        growth = float(slope * (t[-1] - t[0]))
        out.update(
            {
                "rss_second_half_samples": len(half),
                "rss_slope_mib_per_min": round(60 * float(slope), 3),
                "rss_growth_second_half_mib": round(growth, 2),
                "rss_residual_std_mib": round(resid, 2),
                "rss_flat": abs(growth) <= max(3 * resid, 2.0),
            }
        )
    return out


class SoakProbe:
    """What the soak reads of one service (in this process, or in a partition's own process
    through bench_service._PartitionProcess, which calls these methods by name)."""

    def __init__(self, core, target: str) -> None:
        self.core = core
        self.target = target

    def call(self, name: str):
        return getattr(self, name)()

    def sample(self) -> dict:
        """The counters of a 5-s sample: RSS of this process, queue, latency bin counts."""
        core, s = self.core, self.core.stats
        with s.latency._lock:
            counts = s.latency.counts.copy()
        return {
            "rss_mib": rss_mib(),
            "accepted": s.accepted,
            "applied": s.applied,
            "pending": core.pending_total,
            "zenoh_received": s.zenoh_received,
            "backpressure_s": core.backpressure_seconds,
            "zenoh_dropped": sum(s.zenoh_dropped.values()),
            "grpc_rejected": s.grpc_rejected,
            "counts": counts,
            "threads_cpu_s": bs.thread_cpu(),
        }

    def final(self) -> dict:
        """After the load: every device's applied steps, counters, latency, process CPU."""
        s = self.core.stats
        return {
            "steps": {d: dev.filter.steps for d, dev in list(self.core.devices.items())},
            "accepted": s.accepted,
            "applied": s.applied,
            "dropped": dict(s.zenoh_dropped),
            "zenoh_received": s.zenoh_received,
            "grpc_rejected": s.grpc_rejected,
            "backpressure_s": self.core.backpressure_seconds,
            "latency": s.latency.state(),
            "cpu_s": time.process_time(),
            "threads_cpu_s": bs.thread_cpu(),
        }


def cpu_per_batch_by_thread(finals: list[dict], applied: int) -> dict[str, float]:
    """Each thread name's CPU (summed over the service processes, since their start) per
    applied batch, in microseconds, largest first; names under 1 us left out."""
    total: dict[str, float] = {}
    for f in finals:
        for name, cpu_s in f["threads_cpu_s"].items():
            total[name] = total.get(name, 0.0) + cpu_s
    per = {k: round(1e6 * v / max(applied, 1), 1) for k, v in total.items()}
    return {k: v for k, v in sorted(per.items(), key=lambda kv: -kv[1]) if v >= 1.0}


def _transport_of(device_id: str) -> str:
    """The transport of a soak id ("ue": Zenoh, or GRPC_PREFIX), with or without ``p{k}-``."""
    return GRPC_PREFIX if f"{GRPC_PREFIX}-" in device_id else "ue"


def _service_configs(args, state_dir: str) -> list[ServiceConfig]:
    """One durable service per partition: its own Zenoh endpoint and state directory
    (``state_dir`` itself for one, ``state_dir/p{k}`` for several)."""
    parts = args.partitions
    return [
        ServiceConfig(
            grpc_address="127.0.0.1:0",
            zenoh_listen=[f"tcp/127.0.0.1:{bs.free_port()}"],
            device_patterns=bs.partition_patterns(k, parts),
            backend=args.backend,
            log_level="WARNING",
            state_dir=state_dir if parts == 1 else os.path.join(state_dir, f"p{k}"),
            fsync=args.fsync,
            fsync_interval_ms=args.fsync_interval_ms,
            snapshot_interval_s=args.snapshot_interval_s,
            max_pending_per_device=args.max_pending,
            max_pending_total=args.max_pending_total,
        )
        for k in range(parts)
    ]


def run_soak(args) -> dict:
    n_grpc = round(args.devices * args.grpc_share)
    n_zenoh = args.devices - n_grpc
    state_dir = args.state_dir or tempfile.mkdtemp(prefix="radarmap-soak-")
    os.makedirs(state_dir, exist_ok=True)
    cfgs = _service_configs(args, state_dir)
    endpoints = [c.zenoh_listen[0] for c in cfgs]
    ctx = mp.get_context("spawn")
    samples: list[dict] = []
    with contextlib.ExitStack() as stack:
        probes = bs._start_services(stack, ctx, cfgs, args.backend, SoakProbe)
        zq, gq, go = ctx.Queue(), ctx.Queue(), ctx.Event()
        procs = []
        if n_zenoh:
            zp = ctx.Process(
                target=bs._zenoh_load,
                args=(endpoints, n_zenoh, args.rate, args.detections, args.duration, False, zq,
                      (0, 1), args.partitions),
            )  # fmt: skip
            procs.append(zp)
        if n_grpc:
            deadline = args.duration * 1.5 + 5.0
            gp = ctx.Process(
                target=_grpc_soak_load,
                args=([p.target for p in probes], n_grpc, args.rate, args.detections,
                      args.duration, deadline, go, gq, args.grpc_mode, args.stream_window),
            )  # fmt: skip
            procs.append(gp)
        for p in procs:
            p.start()
        if n_zenoh:
            assert zq.get(timeout=300)["ready"]
        if n_grpc:
            assert gq.get(timeout=300)["ready"]
        edges = LatencyHistogram().edges
        go.set()
        t0 = time.monotonic()
        run_host = HostCpuMeter()
        window_host: HostCpuMeter | None = None  # since the previous sample
        prev_counts = sum(p.call("sample")["counts"] for p in probes)
        prev_applied, prev_t = 0, 0.0
        prev_threads: dict[str, float] = {}
        zres = gres = None
        t_load_end = None
        drain_deadline = None

        def read() -> tuple[dict, list[dict]]:
            """Every service's sample, and their sums (per-thread CPU summed by name)."""
            parts = [p.call("sample") for p in probes]
            threads: dict[str, float] = {}
            for x in parts:
                for name, cpu_s in x.pop("threads_cpu_s").items():
                    threads[name] = threads.get(name, 0.0) + cpu_s
            return {**{k: sum(x[k] for x in parts) for k in parts[0]}, "threads": threads}, parts

        def sample() -> None:
            nonlocal prev_counts, prev_applied, prev_t, window_host, prev_threads
            t = time.monotonic() - t0
            state, parts = read()
            win = state["counts"] - prev_counts
            dt = max(t - prev_t, 1e-9)
            applied = state["applied"] - prev_applied
            threads = state["threads"]
            window_cpu = {k: v - prev_threads.get(k, 0.0) for k, v in threads.items()}
            samples.append(
                {
                    "t_s": round(t, 1),
                    "rss_mib": round(state["rss_mib"], 1),
                    "rss_mib_partitions": [round(x["rss_mib"], 1) for x in parts],
                    "accepted": state["accepted"],
                    "applied": state["applied"],
                    "applied_per_s": round((state["applied"] - prev_applied) / dt, 1),
                    "pending": state["pending"],
                    "backpressure_s": round(state["backpressure_s"], 1),
                    "zenoh_dropped": state["zenoh_dropped"],
                    "grpc_rejected": state["grpc_rejected"],
                    "p50_ms": round(_quantile_ms(edges, win, 0.5), 1),
                    "p99_ms": round(_quantile_ms(edges, win, 0.99), 1),
                    "state_dir_mib": round(dir_mib(state_dir), 1),
                    # the services' CPU in this window per batch applied in it, by thread
                    "cpu_us_per_batch_by_thread": {
                        k: round(1e6 * v / applied, 1)
                        for k, v in sorted(window_cpu.items(), key=lambda kv: -kv[1])
                        if applied and v > 0.0
                    },
                    **(window_host.percentages() if window_host else {}),
                }
            )
            prev_counts, prev_applied, prev_t = state["counts"], state["applied"], t
            prev_threads = threads
            window_host = HostCpuMeter()

        sample()  # t = 0: before the first batch is applied
        next_sample = args.sample_s
        while True:
            time.sleep(max(0.0, min(0.2, t0 + next_sample - time.monotonic())))
            if n_zenoh and zres is None and not zq.empty():
                zres = zq.get()
            if n_grpc and gres is None and not gq.empty():
                gres = gq.get()
            loaded = (zres is not None or not n_zenoh) and (gres is not None or not n_grpc)
            if loaded and t_load_end is None:
                t_load_end = time.monotonic() - t0
                drain_deadline = time.monotonic() + args.drain_timeout
            if time.monotonic() - t0 >= next_sample:
                sample()
                next_sample += args.sample_s
            if t_load_end is not None:
                state, _ = read()
                done = state["pending"] == 0 and state["applied"] >= state["accepted"]
                # every published sample taken (not in Zenoh's channel or links any more)
                done &= not n_zenoh or state["zenoh_received"] >= zres["published"]
                if done or time.monotonic() > drain_deadline:
                    break
        drained_at = time.monotonic() - t0
        sample()
        host_cpu = run_host.percentages()
        for p in procs:
            p.join(30)
        finals = [p.call("final") for p in probes]
        t_stop = time.monotonic()
    shutdown_s = round(time.monotonic() - t_stop, 2)  # drain, final snapshot, compaction

    steps = {d: n for f in finals for d, n in f["steps"].items()}
    applied = {"ue": {}, GRPC_PREFIX: {}}
    for device_id, n in steps.items():
        applied[_transport_of(device_id)][device_id] = n
    dropped: dict[str, int] = {}
    for f in finals:
        for reason, n in f["dropped"].items():
            dropped[reason] = dropped.get(reason, 0) + n
    summary = LatencyHistogram.merged([f["latency"] for f in finals]).summary()
    applied_total = sum(f["applied"] for f in finals)
    out: dict = {
        "mode": "soak",
        "backend": args.backend,
        "partitions": args.partitions,
        "devices": args.devices,
        "zenoh_devices": n_zenoh,
        "grpc_devices": n_grpc,
        "grpc_mode": args.grpc_mode,
        "rate_hz": args.rate,
        "detections": args.detections,
        "duration_s": args.duration,
        "state_dir": state_dir,
        "fsync": f"{args.fsync} {args.fsync_interval_ms} ms",
        "max_pending_per_device": args.max_pending,
        "max_pending_total": args.max_pending_total,
        "backpressure_s_partitions": [round(f["backpressure_s"], 1) for f in finals],
        "load_s": round(t_load_end or 0.0, 1),
        "drained_s": round(drained_at, 1),
        "accepted": sum(f["accepted"] for f in finals),
        "applied": applied_total,
        "offered_rate_per_s": round(args.devices * args.rate, 1),
        "ingestion_rate_per_s": round(applied_total / max(drained_at, 1e-9), 1),  # load+drain
        **bs.latency_fields(summary),
        "service_cpu_s": round(sum(f["cpu_s"] for f in finals), 1),
        "service_cpu_us_per_batch_by_thread": cpu_per_batch_by_thread(finals, applied_total),
        **host_cpu,
    }
    ok = True
    if n_zenoh:
        z_applied = sum(applied["ue"].values())
        z_dropped = sum(dropped.values())
        z_lost = zres["published"] - z_applied - z_dropped
        ok &= z_lost == 0
        out["zenoh"] = {
            **zres,
            "received": sum(f["zenoh_received"] for f in finals),
            "applied": z_applied,
            "refused_counted": dropped,
            "lost": z_lost,
        }
    if n_grpc:
        acked = gres.pop("acked_per_device")
        g_applied = applied[GRPC_PREFIX]
        lost = sum(max(0, a - g_applied.get(d, 0)) for d, a in acked.items())
        extra = sum(max(0, g_applied.get(d, 0) - a) for d, a in acked.items())
        ok &= lost == 0
        out["grpc"] = {
            **gres,
            "applied": sum(g_applied.values()),
            "service_rejected": sum(f["grpc_rejected"] for f in finals),
            "lost_acknowledged": lost,
            "applied_not_acknowledged": extra,
        }
    out["lost_total"] = (out.get("zenoh", {}).get("lost", 0)) + (
        out.get("grpc", {}).get("lost_acknowledged", 0)
    )
    out["shutdown_s"] = shutdown_s
    out.update(rss_trend(samples, t_load_end or samples[-1]["t_s"]))
    out["state_dir_mib_max"] = max(x["state_dir_mib"] for x in samples)
    if args.restart_check:
        out["restart"] = restart_check(cfgs, steps)
        ok &= out["restart"]["mismatched_devices"] == 0
    out["ok"] = bool(ok)
    out["samples"] = samples
    if not args.state_dir and not args.keep_state:
        shutil.rmtree(state_dir, ignore_errors=True)
    return out


def restart_check(cfgs: list[ServiceConfig], expected: dict[str, int]) -> dict:
    """Start each partition's service again on its state dir (Zenoh off), one at a time in
    this process; compare every device's steps with ``expected``."""
    got: dict[str, int] = {}
    recovered = []
    t = time.monotonic()
    for cfg in cfgs:
        cfg2 = ServiceConfig(**{**cfg.__dict__, "zenoh_mode": "off", "zenoh_listen": []})
        with ServiceThread(cfg2, None) as svc:
            got.update({d: dev.filter.steps for d, dev in svc.core.devices.items()})
            recovered.append(svc.service.recovered)
    bad = [d for d in expected if got.get(d) != expected[d]]
    return {
        "start_s": round(time.monotonic() - t, 2),
        "recovered": recovered[0] if len(recovered) == 1 else recovered,
        "devices": len(got),
        "mismatched_devices": len(bad) + len(set(got) - set(expected)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", choices=["numpy", "vectorized", "warp"], default="vectorized")
    p.add_argument(
        "--partitions",
        type=int,
        default=1,
        help="service processes, each serving the device ids with its prefix p{k}- and "
        "keeping its state in STATE_DIR/p{k} (1: the service in this process)",
    )
    p.add_argument(
        "--grpc-mode",
        choices=["unary", "stream"],
        default="unary",
        help="gRPC UEs: one PushBatch per batch, or one StreamBatches call per window",
    )
    p.add_argument("--stream-window", type=int, default=10, help="batches per StreamBatches call")
    p.add_argument("--devices", type=int, default=100)
    p.add_argument("--grpc-share", type=float, default=0.5, help="share of UEs over gRPC")
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--detections", type=int, default=30)
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--state-dir", default=None, help="default: a temporary directory, removed")
    p.add_argument("--keep-state", action="store_true")
    p.add_argument("--fsync", choices=["always", "interval", "never"], default="interval")
    p.add_argument("--fsync-interval-ms", type=float, default=5.0)
    p.add_argument("--snapshot-interval-s", type=float, default=30.0)
    p.add_argument(
        "--max-pending", type=int, default=4096, help="max_pending_per_device (overload runs)"
    )
    p.add_argument(
        "--max-pending-total",
        type=int,
        default=ServiceConfig.max_pending_total,
        help="max_pending_total of each partition (back-pressure bound)",
    )
    p.add_argument("--sample-s", type=float, default=5.0)
    p.add_argument("--drain-timeout", type=float, default=300.0)
    p.add_argument("--no-restart-check", dest="restart_check", action="store_false")
    p.add_argument("--out", default=None, help="also write the JSON (with samples) here")
    p.add_argument("--samples", action="store_true", help="print the samples too")
    args = p.parse_args()
    result = run_soak(args)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    if not args.samples:
        samples = result.pop("samples")
        step = max(1, len(samples) // 12)
        result["samples_every_nth"] = samples[::step] + samples[-1:][: len(samples) % step != 1]
    print(json.dumps(result, indent=2))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
