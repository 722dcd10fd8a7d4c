"""Zenoh ingestion and map publication.

* subscribes to ``radarmap/v1/ue/*/detections`` (payload: a serialized DetectionBatch whose
  device_id must equal the key's); samples are decoded and validated on Zenoh's callback
  thread, then handed to the asyncio loop (``loop.call_soon_threadsafe``, coalesced) where they
  take the same ingestion path as gRPC pushes (:meth:`MappingCore.accept`);
* a bad sample is dropped, counted by reason (ServiceStats.zenoh_dropped_by_reason) and logged
  (rate-limited); it changes no device;
* publishes each device's online map (a serialized DeviceMap) on ``radarmap/v1/ue/{id}/map``
  after each of its steps, and answers queries on ``radarmap/v1/ue/*/map`` with the current
  map (``?view=online`` for the cheap view; default: full with post-processed walls).

Delivery: UEs should publish detections reliably with CongestionControl.BLOCK (the SDK's
UePublisher does): Zenoh's default DROP lost ~55 % of a 200 000-sample burst on loopback. Map
updates default to DROP (latest wins; query the key for the current map); set
``--zenoh-map-congestion block`` when no update may be lost.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections import deque
from typing import Any

from google.protobuf.message import DecodeError

from radarmap.service.config import ServiceConfig
from radarmap.service.core import Device, MappingCore, MapSnapshot, ServiceError, snapshot_proto
from radarmap.service.validation import ValidationError, validate_batch
from radarmap_client.v1 import types_pb2

log = logging.getLogger("radarmap.service.zenoh")

DETECTIONS_KEY = "radarmap/v1/ue/*/detections"
MAP_KEY = "radarmap/v1/ue/*/map"


def zenoh_session_config(cfg: ServiceConfig) -> Any:
    """The zenoh.Config of the service's session."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(cfg.zenoh_mode))
    config.insert_json5("connect/endpoints", json.dumps(cfg.zenoh_connect))
    listen = cfg.zenoh_listen if cfg.zenoh_mode == "peer" else []
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", json.dumps(cfg.zenoh_multicast_scouting))
    return config


class ZenohBridge:
    """The service's Zenoh session: subscriber, map publishers, queryable."""

    def __init__(self, core: MappingCore, cfg: ServiceConfig, loop: asyncio.AbstractEventLoop):
        self.core = core
        self.cfg = cfg
        self.loop = loop
        self.session: Any = None
        self._subscriber: Any = None
        self._queryable: Any = None
        self._publishers: dict[str, Any] = {}
        self._inbox: deque = deque()
        self._scheduled = False
        self._received = 0  # Zenoh thread only; copied to stats on the loop
        self._last_log: dict[str, float] = {}
        self._pub_lock = threading.Lock()

    def open(self) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = zenoh.open(zenoh_session_config(self.cfg))
        self._queryable = self.session.declare_queryable(MAP_KEY, self._on_query)
        self._subscriber = self.session.declare_subscriber(DETECTIONS_KEY, self._on_sample)
        if self.cfg.zenoh_publish_maps:
            self.core.on_maps = self.publish_maps
        log.info(
            "zenoh session open",
            extra={
                "mode": self.cfg.zenoh_mode,
                "listen": self.cfg.zenoh_listen,
                "connect": self.cfg.zenoh_connect,
                "zid": str(self.session.info.zid()),
            },
        )

    def stop_ingest(self) -> None:
        """Stop taking new samples (the session stays open to publish the final maps)."""
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    def close(self) -> None:
        self.stop_ingest()
        if self._queryable is not None:
            self._queryable.undeclare()
        with self._pub_lock:
            for p in self._publishers.values():
                p.undeclare()
            self._publishers.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    # -- ingestion -------------------------------------------------------------------------
    def _on_sample(self, sample: Any) -> None:
        """Zenoh thread: decode and validate; hand the result to the loop."""
        key = str(sample.key_expr)
        parts = key.split("/")
        item: tuple
        try:
            raw = types_pb2.DetectionBatch()
            raw.ParseFromString(sample.payload.to_bytes())
            batch = validate_batch(raw, "batch", self.cfg.max_detections)
            if len(parts) != 5 or parts[3] != batch.device_id:
                item = (
                    "drop",
                    "key_mismatch",
                    f"key {key!r} != batch.device_id {batch.device_id!r}",
                )
            else:
                item = ("ok", batch)
        except DecodeError as exc:
            item = ("drop", "decode", f"{key}: {exc}")
        except ValidationError as exc:
            item = ("drop", "invalid", f"{key}: {exc}")
        self._inbox.append(item)
        if not self._scheduled:
            self._scheduled = True
            try:
                self.loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed during shutdown
                pass

    def _drain(self) -> None:
        """Loop thread: the same ingestion path as gRPC pushes."""
        self._scheduled = False
        stats = self.core.stats
        inbox = self._inbox
        accept = self.core.accept
        while inbox:
            item = inbox.popleft()
            stats.zenoh_received += 1
            if item[0] == "ok":
                try:
                    accept(item[1])
                    continue
                except ServiceError as exc:
                    reason = type(exc).__name__
                    reason = {
                        "StaleSeq": "stale_seq",
                        "Overloaded": "overload",
                        "Draining": "draining",
                        "DeviceNotFound": "unknown_device",
                    }.get(reason, reason)
                    item = ("drop", reason, f"{item[1].device_id}: {exc}")
            _, reason, detail = item
            stats.zenoh_dropped[reason] = stats.zenoh_dropped.get(reason, 0) + 1
            now = time.monotonic()
            if now - self._last_log.get(reason, 0.0) >= 1.0:
                self._last_log[reason] = now
                log.warning(
                    "zenoh sample dropped",
                    extra={
                        "reason": reason,
                        "detail": detail,
                        "dropped_total": stats.zenoh_dropped[reason],
                    },
                )

    # -- maps ------------------------------------------------------------------------------
    def _publisher(self, device_id: str) -> Any:
        pub = self._publishers.get(device_id)
        if pub is None:
            z = self._zenoh
            congestion = (
                z.CongestionControl.BLOCK
                if self.cfg.zenoh_map_congestion == "block"
                else z.CongestionControl.DROP
            )
            with self._pub_lock:
                pub = self._publishers[device_id] = self.session.declare_publisher(
                    f"radarmap/v1/ue/{device_id}/map",
                    congestion_control=congestion,
                    reliability=z.Reliability.RELIABLE,
                )
        return pub

    def publish_maps(self, updated: list[tuple[Device, MapSnapshot]]) -> int:
        """Worker thread: publish the online map of every device a step updated."""
        if self.session is None:
            return 0
        n = 0
        for device, snap in updated:
            if device.deleted:
                continue
            self._publisher(device.device_id).put(
                snapshot_proto(device.device_id, snap).SerializeToString()
            )
            n += 1
        return n

    def forget(self, device_id: str) -> None:
        with self._pub_lock:
            pub = self._publishers.pop(device_id, None)
        if pub is not None:
            pub.undeclare()

    def _on_query(self, query: Any) -> None:
        """Zenoh thread: reply with the current map of each matching device."""
        try:
            key = str(query.key_expr)
            params = str(query.parameters)
            view = types_pb2.MAP_VIEW_ONLINE if "view=online" in params else types_pb2.MAP_VIEW_FULL
            parts = key.split("/")
            wanted = parts[3] if len(parts) == 5 else "*"
            if "*" in wanted:
                devices = list(self.core.devices.values())
            else:
                device = self.core.devices.get(wanted)
                if device is None:
                    query.reply_err(f"NOT_FOUND: no device {wanted!r}".encode())
                    return
                devices = [device]
            for device in devices:
                query.reply(
                    f"radarmap/v1/ue/{device.device_id}/map",
                    device.map_proto(view).SerializeToString(),
                )
        except Exception:
            log.exception("zenoh query failed")
        finally:
            query.drop()
