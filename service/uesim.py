"""Simulated UEs: each walks its own variant of a scenario's track and publishes its scans.

UE ``i`` walks the track offset sideways by ``offset(i)`` (within +-0.3 m), reversed when ``i``
is odd, starting ``37 i`` samples in, and ping-pongs along it. Its scans come from the
single-bounce model with seed ``seed + i`` (for fleets larger than ``PER_UE_NOISE_MAX``, UEs of
the same track variant share one pre-generated noisy pass, which keeps start-up fast).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from radarmap.measurement import Scan, SingleBounceModel
from radarmap.scenario import Scenario
from radarmap_client.v1 import types_pb2

PER_UE_NOISE_MAX = 64
_VARIANTS = 7


def lateral_offset(i: int) -> float:
    return 0.3 * ((i % _VARIANTS) - 3) / 3.0


def ue_track(scenario: Scenario, i: int, step_m: float | None = None) -> np.ndarray:
    """UE i's positions for one pass: the offset (and for odd i reversed) track."""
    base = scenario.ue_positions(step_m)
    d = np.gradient(base, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    track = base + lateral_offset(i) * normal
    return track[::-1].copy() if i % 2 else track


def pingpong_index(k: int, n: int, start: int) -> int:
    """The k-th index of a ping-pong walk over 0..n-1 starting at ``start``."""
    if n == 1:
        return 0
    period = 2 * (n - 1)
    j = (start + k) % period
    return j if j < n else period - j


def pad_with_clutter(scan: Scan, total: int, max_range: float, rng: np.random.Generator):
    """The scan's detections padded with uniform clutter to ``total`` rows (or cut)."""
    z = scan.detections
    extra = total - len(z)
    if extra > 0:
        clutter = np.column_stack(
            (max_range * (1.0 - rng.random(extra)), np.pi - 2.0 * np.pi * rng.random(extra))
        )
        z = np.concatenate([z, clutter])
    return z[:total] if total > 0 else z


def batch_body(ue_xy: np.ndarray, detections: np.ndarray) -> bytes:
    """The serialized ue_pose + detections part of a DetectionBatch.

    A protobuf message's encoding is the concatenation of its fields' encodings, so
    ``header.SerializeToString() + body`` is the whole batch: the per-publish cost is the small
    header only.
    """
    msg = types_pb2.DetectionBatch()
    msg.ue_pose.position.x_m, msg.ue_pose.position.y_m = float(ue_xy[0]), float(ue_xy[1])
    for r, az in detections.tolist():
        msg.detections.add(range_m=r, azimuth_rad=az)
    return msg.SerializeToString()


def batch_header(device_id: str, seq: int, timestamp_ns: int) -> bytes:
    msg = types_pb2.DetectionBatch(device_id=device_id, seq=seq)
    msg.timestamp.FromNanoseconds(timestamp_ns)
    return msg.SerializeToString()


@dataclass
class SimUe:
    """One simulated UE: its id, its scans (one pass), and where it starts."""

    device_id: str
    scans: list[Scan]
    bodies: list[bytes]
    start: int

    def body(self, k: int) -> tuple[int, bytes]:
        j = pingpong_index(k, len(self.bodies), self.start)
        return j, self.bodies[j]


def make_fleet(
    scenario: Scenario,
    devices: int,
    seed: int = 0,
    step_m: float | None = None,
    detections: int = 0,
    model: SingleBounceModel | None = None,
    prefix: str = "ue",
    shift: bool = True,
) -> list[SimUe]:
    """``devices`` simulated UEs; ``detections > 0`` pads/cuts every scan to that many."""
    model = model or SingleBounceModel()
    shared: dict[int, tuple[list[Scan], list[bytes]]] = {}
    fleet = []
    for i in range(devices):
        variant = i % (2 * _VARIANTS)
        if devices > PER_UE_NOISE_MAX and variant in shared:
            scans, bodies = shared[variant]
        else:
            rng = np.random.default_rng(seed + i)
            track = ue_track(scenario, i, step_m)
            scans = [model.scan(scenario, ue, k, rng) for k, ue in enumerate(track)]
            bodies = []
            for scan in scans:
                z = scan.detections
                if detections > 0:
                    z = pad_with_clutter(scan, detections, scenario.max_range_m, rng)
                bodies.append(batch_body(scan.ue_xy, z))
            shared[variant] = (scans, bodies)
        start = (37 * i) % len(scans) if shift else 0
        fleet.append(SimUe(f"{prefix}-{i:04d}", scans, bodies, start))
    return fleet


def publish_fleet(
    fleet: list[SimUe],
    connect: list[str],
    rate_hz: float,
    steps: int | None = None,
    duration_s: float | None = None,
    mode: str = "peer",
    on_tick=None,
) -> int:
    """Publish every UE's next scan ``rate_hz`` times a second over one Zenoh session.

    Stops after ``steps`` scans per UE or ``duration_s`` seconds; returns batches published.
    Publishers are reliable with CongestionControl.BLOCK (no sample is dropped by Zenoh).
    """
    import zenoh

    from radarmap_client.publisher import declare_detections_publisher, zenoh_config

    session = zenoh.open(zenoh_config(mode, connect=connect))
    try:
        pubs = [declare_detections_publisher(session, ue.device_id) for ue in fleet]
        time.sleep(0.5)  # let the session's routes to the service settle
        period = 1.0 / rate_hz
        t0 = time.perf_counter()
        end = t0 + duration_s if duration_s is not None else None
        sent = 0
        k = 0
        while (steps is None or k < steps) and (end is None or time.perf_counter() < end):
            for ue, pub in zip(fleet, pubs, strict=True):
                _, body = ue.body(k)
                pub.put(batch_header(ue.device_id, k + 1, time.time_ns()) + body)
                sent += 1
            k += 1
            if on_tick is not None:
                on_tick(k, sent)
            delay = t0 + k * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.2)
        for pub in pubs:
            pub.undeclare()
        return sent
    finally:
        session.close()
