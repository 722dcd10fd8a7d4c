"""Soak and overload benchmark of the mapping service (issue 6, item 3).

    python bench/bench_soak.py --devices 100 --rate 10 --detections 30 --duration 600
    python bench/bench_soak.py --devices 1000 --duration 60 --max-pending 20   # overload

N simulated UEs, a share of them (``--grpc-share``, default half) over gRPC and the rest over
Zenoh, stream for a bounded time against a service with durable state (``--state-dir``, default
a fresh temporary directory; fsync ``interval``) and the vectorized backend. The service runs
in this process (as in bench_service.py); each load generator runs in its own process (spawn):
the Zenoh one is bench_service's ``_zenoh_load`` (one reliable BLOCK publisher per UE), the
gRPC one sends one unary PushBatch per batch on the same schedule and retries a refused batch
(RESOURCE_EXHAUSTED / UNAVAILABLE / DEADLINE_EXCEEDED) with the same seq after a back-off, so a
refused batch is either acknowledged later or counted as not sent. Everything targets
127.0.0.1 and stops after ``duration * rate`` batches per UE (gRPC UEs also at a deadline).

Every ``--sample-s`` seconds the service process's RSS (/proc/self/status VmRSS), its counters,
its queue length, the state directory's size and the latency histogram are sampled. Reported:
ingestion rate, publish-to-map latency p50/p90/p99/max (the service's histogram: UE batch
timestamp -> device map updated), batches lost (Zenoh: published - applied - refused-and-counted;
gRPC: acknowledged - applied, per device), RSS first/last/max and its slope over the second
half of the load ("flat": the fitted growth over that half is within max(3 residual std, 2 MiB)),
and, after the run, a restart on the same state directory that must restore every device's
applied step count.
"""

from __future__ import annotations

import argparse
import asyncio
import json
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

from radarmap.service.config import ServiceConfig
from radarmap.service.server import ServiceThread

GRPC_PREFIX = "grpc"  # gRPC UEs' device ids: grpc-0000 ... (Zenoh UEs: ue-0000 ...)
RETRY_CODES = ("RESOURCE_EXHAUSTED", "UNAVAILABLE", "DEADLINE_EXCEEDED")


def _grpc_soak_load(target, devices, rate, detections, duration, deadline_s, go, queue) -> None:
    """gRPC load generator (a separate process): ``devices`` UEs, one PushBatch per batch.

    UE i sends its k-th batch (seq k + 1) at t0 + (k + i/N)/rate, or at once when it is behind
    (no batch is skipped: a slow service slows the UE down). A refused batch is retried with the
    same seq (and its original timestamp) after an exponential back-off (50 ms .. 1 s); at the
    deadline (t0 + deadline_s) a UE stops and its unsent batches are counted as not sent.
    Requests are pre-serialized PushBatchRequest bytes (field 1 = the batch).
    """
    import grpc

    from radarmap.scenario import load_scenario
    from radarmap.service.uesim import make_fleet, pingpong_index
    from radarmap_client.v1 import mapping_service_pb2 as pb

    fleet = make_fleet(load_scenario("corridor"), devices, detections=detections, prefix="grpc")
    prefixes = [bs._header_prefix(ue.device_id) for ue in fleet]
    per_ue = round(duration * rate)
    period = 1.0 / rate
    queue.put({"ready": True})
    go.wait()

    async def main() -> dict:
        channels = [grpc.aio.insecure_channel(target) for _ in range(4)]
        calls = [
            ch.unary_unary(
                "/radarmap.v1.MappingService/PushBatch",
                request_serializer=None,
                response_deserializer=pb.PushBatchResponse.FromString,
            )
            for ch in channels
        ]
        acked = [0] * devices
        refused: dict[str, int] = {}
        rtts: list[float] = []
        t0 = time.monotonic()
        end = t0 + deadline_s
        max_lag = 0.0
        duplicates = 0

        async def ue_main(i: int) -> None:
            nonlocal max_lag, duplicates
            ue, call = fleet[i], calls[i % len(calls)]
            n = len(ue.bodies)
            for k in range(per_ue):
                due = t0 + (k + i / devices) * period
                now = time.monotonic()
                if due > now:
                    await asyncio.sleep(due - now)
                else:
                    max_lag = max(max_lag, now - due)
                batch = bs._timestamped(prefixes[i], k + 1, time.time_ns())
                batch += ue.bodies[pingpong_index(k, n, ue.start)]
                request = b"\x0a" + bs._varint(len(batch)) + batch
                backoff = 0.05
                while True:
                    if time.monotonic() >= end:
                        return
                    sent = time.monotonic()
                    try:
                        reply = await call(request, timeout=30.0)
                    except grpc.aio.AioRpcError as exc:
                        code = exc.code().name
                        refused[code] = refused.get(code, 0) + 1
                        if code not in RETRY_CODES:
                            return
                        await asyncio.sleep(backoff)
                        backoff = min(2 * backoff, 1.0)
                        continue
                    rtts.append(time.monotonic() - sent)
                    duplicates += reply.duplicate
                    acked[i] += 1
                    break

        await asyncio.gather(*(ue_main(i) for i in range(devices)))
        wall = time.monotonic() - t0
        for ch in channels:
            await ch.close()
        rt = np.asarray(rtts) * 1000.0 if rtts else np.zeros(1)
        total = sum(acked)
        return {
            "scheduled": per_ue * devices,
            "acknowledged": total,
            "not_sent": per_ue * devices - total,
            "refused_attempts": refused,
            "acknowledged_duplicates": duplicates,
            "acked_per_device": {ue.device_id: a for ue, a in zip(fleet, acked, strict=True)},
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


def _applied_by_prefix(core) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {"ue": {}, GRPC_PREFIX: {}}
    for device_id, device in list(core.devices.items()):
        out.setdefault(device_id.split("-", 1)[0], {})[device_id] = device.filter.steps
    return out


def run_soak(args) -> dict:
    n_grpc = round(args.devices * args.grpc_share)
    n_zenoh = args.devices - n_grpc
    state_dir = args.state_dir or tempfile.mkdtemp(prefix="radarmap-soak-")
    os.makedirs(state_dir, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{bs.free_port()}"
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_listen=[endpoint],
        backend=args.backend,
        log_level="WARNING",
        state_dir=state_dir,
        fsync=args.fsync,
        fsync_interval_ms=args.fsync_interval_ms,
        snapshot_interval_s=args.snapshot_interval_s,
        max_pending_per_device=args.max_pending,
    )
    ctx = mp.get_context("spawn")
    samples: list[dict] = []
    with ServiceThread(cfg) as svc:
        core = svc.core
        lat = core.stats.latency
        zq, gq, go = ctx.Queue(), ctx.Queue(), ctx.Event()
        procs = []
        if n_zenoh:
            zp = ctx.Process(
                target=bs._zenoh_load,
                args=([endpoint], n_zenoh, args.rate, args.detections, args.duration, False, zq),
            )
            procs.append(zp)
        if n_grpc:
            deadline = args.duration * 1.5 + 5.0
            gp = ctx.Process(
                target=_grpc_soak_load,
                args=(
                    svc.target,
                    n_grpc,
                    args.rate,
                    args.detections,
                    args.duration,
                    deadline,
                    go,
                    gq,
                ),
            )
            procs.append(gp)
        for p in procs:
            p.start()
        if n_zenoh:
            assert zq.get(timeout=300)["ready"]
        if n_grpc:
            assert gq.get(timeout=300)["ready"]
        go.set()
        t0 = time.monotonic()
        prev_counts = lat.counts.copy()
        prev_applied, prev_t = core.stats.applied, 0.0
        zres = gres = None
        t_load_end = None
        drain_deadline = None

        def sample() -> None:
            nonlocal prev_counts, prev_applied, prev_t
            t = time.monotonic() - t0
            with lat._lock:
                counts = lat.counts.copy()
            win = counts - prev_counts
            s = core.stats
            dt = max(t - prev_t, 1e-9)
            samples.append(
                {
                    "t_s": round(t, 1),
                    "rss_mib": round(rss_mib(), 1),
                    "accepted": s.accepted,
                    "applied": s.applied,
                    "applied_per_s": round((s.applied - prev_applied) / dt, 1),
                    "pending": core.pending_total,
                    "zenoh_dropped": sum(s.zenoh_dropped.values()),
                    "grpc_rejected": s.grpc_rejected,
                    "p50_ms": round(_quantile_ms(lat.edges, win, 0.5), 1),
                    "p99_ms": round(_quantile_ms(lat.edges, win, 0.99), 1),
                    "state_dir_mib": round(dir_mib(state_dir), 1),
                }
            )
            prev_counts, prev_applied, prev_t = counts, s.applied, t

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
                done = core.pending_total == 0 and core.stats.applied >= core.stats.accepted
                if done or time.monotonic() > drain_deadline:
                    break
        drained_at = time.monotonic() - t0
        sample()
        for p in procs:
            p.join(30)
        s = core.stats
        summary = s.latency.summary()
        applied = _applied_by_prefix(core)
        accepted, applied_total = s.accepted, s.applied
        dropped = dict(s.zenoh_dropped)
        zenoh_received, grpc_rejected = s.zenoh_received, s.grpc_rejected
        cpu_s = time.process_time()
        t_stop = time.monotonic()
    shutdown_s = round(time.monotonic() - t_stop, 2)  # drain, final snapshot, compaction

    out: dict = {
        "mode": "soak",
        "backend": args.backend,
        "devices": args.devices,
        "zenoh_devices": n_zenoh,
        "grpc_devices": n_grpc,
        "rate_hz": args.rate,
        "detections": args.detections,
        "duration_s": args.duration,
        "state_dir": state_dir,
        "fsync": f"{args.fsync} {args.fsync_interval_ms} ms",
        "max_pending_per_device": args.max_pending,
        "load_s": round(t_load_end or 0.0, 1),
        "drained_s": round(drained_at, 1),
        "accepted": accepted,
        "applied": applied_total,
        "offered_rate_per_s": round(args.devices * args.rate, 1),
        "ingestion_rate_per_s": round(applied_total / max(drained_at, 1e-9), 1),  # load+drain
        **bs.latency_fields(summary),
        "service_cpu_s": round(cpu_s, 1),
    }
    ok = True
    if n_zenoh:
        z_applied = sum(applied["ue"].values())
        z_dropped = sum(dropped.values())
        z_lost = zres["published"] - z_applied - z_dropped
        ok &= z_lost == 0
        out["zenoh"] = {
            **zres,
            "received": zenoh_received,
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
            "service_rejected": grpc_rejected,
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
        out["restart"] = restart_check(cfg, applied)
        ok &= out["restart"]["mismatched_devices"] == 0
    out["ok"] = bool(ok)
    out["samples"] = samples
    if not args.state_dir and not args.keep_state:
        shutil.rmtree(state_dir, ignore_errors=True)
    return out


def restart_check(cfg: ServiceConfig, applied: dict[str, dict[str, int]]) -> dict:
    """Start the service again on the same state dir (Zenoh off); compare device steps."""
    expected = {d: n for group in applied.values() for d, n in group.items()}
    cfg2 = ServiceConfig(**{**cfg.__dict__, "zenoh_mode": "off", "zenoh_listen": []})
    t = time.monotonic()
    with ServiceThread(cfg2, None) as svc:
        start_s = time.monotonic() - t
        got = {d: dev.filter.steps for d, dev in svc.core.devices.items()}
        recovered = svc.service.recovered
    bad = [d for d in expected if got.get(d) != expected[d]]
    return {
        "start_s": round(start_s, 2),
        "recovered": recovered,
        "devices": len(got),
        "mismatched_devices": len(bad) + len(set(got) - set(expected)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", choices=["numpy", "vectorized", "warp"], default="vectorized")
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
