"""Building DetectionBatch messages and the Zenoh key expressions of radarmap.v1."""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence

from radarmap_client.v1 import types_pb2

DETECTIONS_KEY_PATTERN = "radarmap/v1/ue/*/detections"
"""The key expression the service subscribes to; ``*`` is the device id."""


def detections_key(device_id: str) -> str:
    """The Zenoh key a UE publishes its serialized DetectionBatch messages on."""
    return f"radarmap/v1/ue/{device_id}/detections"


def map_key(device_id: str) -> str:
    """The Zenoh key of a device's map: updates are published there, queries answered."""
    return f"radarmap/v1/ue/{device_id}/map"


def make_batch(
    device_id: str,
    seq: int,
    ue_xy: Sequence[float],
    detections: Iterable[Sequence[float]],
    timestamp_ns: int | None = None,
    covariances: Iterable[Sequence[float] | None] | None = None,
) -> types_pb2.DetectionBatch:
    """A DetectionBatch from plain numbers.

    ``detections``: rows ``(range_m, azimuth_rad)``; ``covariances``: optional, one row-major
    2x2 covariance ``(m00, m01, m10, m11)`` or None per detection; ``timestamp_ns`` defaults to
    now (``time.time_ns()``).
    """
    batch = types_pb2.DetectionBatch(device_id=device_id, seq=int(seq))
    batch.timestamp.FromNanoseconds(time.time_ns() if timestamp_ns is None else int(timestamp_ns))
    batch.ue_pose.position.x_m = float(ue_xy[0])
    batch.ue_pose.position.y_m = float(ue_xy[1])
    rows = [(float(d[0]), float(d[1])) for d in detections]
    covs = list(covariances) if covariances is not None else [None] * len(rows)
    if len(covs) != len(rows):
        raise ValueError("covariances: expected one entry per detection")
    for (r, az), cov in zip(rows, covs, strict=True):
        det = batch.detections.add(range_m=r, azimuth_rad=az)
        if cov is not None:
            c = [float(v) for v in cov]
            det.covariance.m00, det.covariance.m01, det.covariance.m10, det.covariance.m11 = c
    return batch
