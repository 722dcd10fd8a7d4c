"""Publishing a UE's detection batches over Zenoh (extra: ``radarmap-client[zenoh]``)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from typing import Any

from radarmap_client.batches import detections_key, make_batch, map_key
from radarmap_client.v1 import types_pb2

__all__ = ["UePublisher", "zenoh_config"]


def zenoh_config(
    mode: str = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
) -> Any:
    """A zenoh.Config: ``mode`` peer or client, explicit endpoints, multicast scouting off."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return config


def declare_detections_publisher(session: Any, device_id: str) -> Any:
    """A reliable publisher on the device's detections key, with CongestionControl.BLOCK:
    under congestion ``put`` waits instead of dropping (Zenoh's default DROP loses samples in
    bursts)."""
    import zenoh

    return session.declare_publisher(
        detections_key(device_id),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


class UePublisher:
    """Publishes one device's DetectionBatch messages on ``radarmap/v1/ue/{id}/detections``.

    Reliable delivery with CongestionControl.BLOCK: when the link is congested ``publish``
    blocks instead of dropping (Zenoh's default DROP loses samples under bursts). ``seq`` is
    numbered from ``first_seq`` automatically by :meth:`publish_scan`.

    ``connect``: endpoints of the service (e.g. ``tcp/127.0.0.1:7447``); ``session``: share an
    already open zenoh.Session instead (it is not closed by :meth:`close`).
    """

    def __init__(
        self,
        device_id: str,
        connect: Sequence[str] | str = ("tcp/127.0.0.1:7447",),
        *,
        mode: str = "peer",
        session: Any = None,
        first_seq: int = 1,
    ) -> None:
        import zenoh

        self.device_id = device_id
        self.key = detections_key(device_id)
        self.map_key = map_key(device_id)
        self.next_seq = int(first_seq)
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        self._own_session = session is None
        self.session = (
            session if session is not None else zenoh.open(zenoh_config(mode, connect=endpoints))
        )
        self._publisher = declare_detections_publisher(self.session, device_id)

    def __enter__(self) -> UePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publish(self, batch: types_pb2.DetectionBatch) -> None:
        """Publish a prepared batch (its device_id must be this publisher's)."""
        if batch.device_id != self.device_id:
            raise ValueError(f"batch.device_id {batch.device_id!r} != {self.device_id!r}")
        self._publisher.put(batch.SerializeToString())

    def publish_scan(
        self,
        ue_xy: Sequence[float],
        detections: Iterable[Sequence[float]],
        timestamp_ns: int | None = None,
    ) -> int:
        """Publish one scan with the next seq; returns that seq."""
        seq = self.next_seq
        self.publish(make_batch(self.device_id, seq, ue_xy, detections, timestamp_ns))
        self.next_seq += 1
        return seq

    def query_map(self, timeout_s: float = 5.0) -> types_pb2.DeviceMap | None:
        """Ask the service for this device's current map over Zenoh (None if no answer)."""
        for reply in self.session.get(self.map_key, timeout=timeout_s):
            if reply.ok is not None:
                out = types_pb2.DeviceMap()
                out.ParseFromString(reply.ok.payload.to_bytes())
                return out
        return None

    def close(self) -> None:
        """Undeclare the publisher (and close the session if this object opened it)."""
        self._publisher.undeclare()
        if self._own_session:
            self.session.close()
