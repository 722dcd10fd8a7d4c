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
from radarmap.service.core import Device, MappingCore, MapSnapshot, ServiceError
from radarmap.service.map_wire import snapshot_bytes
from radarmap.service.validation import ValidationError, parse_and_validate_many
from radarmap_client.batches import map_key
from radarmap_client.v1 import types_pb2

log = logging.getLogger("radarmap.service.zenoh")

RX_CAPACITY = 16384
"""Samples Zenoh may queue for the rx thread before it back-pressures the publishers."""
RX_BULK = 512
"""Most samples the rx thread decodes per hand-off to the loop."""
RX_PAUSE_S = 0.001
"""How long the rx thread sleeps while the loop has yet to accept the samples that filled
the room left under max_pending_total."""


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


class MapPublisher:
    """A thread that publishes map updates off the step worker.

    * ``every_update`` (``--zenoh-map-congestion block``): every submitted map, in order;
    * otherwise latest wins: a device's map is published at most once per ``interval_s``
      (``--zenoh-map-interval-ms``); a newer snapshot submitted meanwhile replaces the waiting
      one, so a subscriber sees the device's latest map at a bounded rate (and a query on the
      key always answers the current map). With ``interval_s == 0`` every step's map is
      published unless the thread falls behind, in which case it skips to the latest.

    The latency metric does not wait for this thread: a batch counts as applied when its
    step finished and the device's snapshot reflects it (see MappingCore._apply).
    """

    def __init__(self, publish_one, stats, every_update: bool, interval_s: float) -> None:
        self._publish_one = publish_one
        self._stats = stats
        self._every = every_update
        self._interval = interval_s
        self._cond = threading.Condition()
        self._fifo: deque[tuple[Device, MapSnapshot]] = deque()
        self._latest: dict[str, tuple[Device, MapSnapshot]] = {}
        self._next_ok: dict[str, float] = {}  # device id -> monotonic time it may publish again
        self._stopping = False
        self._flush = False
        self._thread = threading.Thread(target=self._main, name="radarmap-maps", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, updated: list[tuple[Device, MapSnapshot]]) -> None:
        with self._cond:
            if self._every:
                self._fifo.extend(updated)
            else:
                latest = self._latest
                for device, snap in updated:
                    latest[device.device_id] = (device, snap)
            self._cond.notify()

    def stop(self, flush: bool = True, timeout_s: float = 30.0) -> None:
        with self._cond:
            self._stopping = True
            self._flush = flush
            self._cond.notify()
        self._thread.join(timeout_s)

    def _due(self) -> tuple[list[tuple[Device, MapSnapshot]], float | None]:
        """Under the lock: the maps to publish now, and how long to wait for the next one."""
        if self._every:
            out = list(self._fifo)
            self._fifo.clear()
            return out, None
        if self._flush or self._interval <= 0:
            out = list(self._latest.values())
            self._latest.clear()
            return out, None
        now = time.monotonic()
        out, wait = [], None
        next_ok = self._next_ok
        for device_id in list(self._latest):
            t = next_ok.get(device_id, 0.0)
            if t <= now:
                out.append(self._latest.pop(device_id))
                next_ok[device_id] = now + self._interval
            else:
                wait = t - now if wait is None else min(wait, t - now)
        if len(next_ok) > 4 * len(self._latest) + 4096:  # forget long-idle devices
            for device_id in [d for d, t in next_ok.items() if t <= now]:
                del next_ok[device_id]
        return out, wait

    def _main(self) -> None:
        while True:
            with self._cond:
                while True:
                    work, wait = self._due()
                    if work:
                        break
                    if self._stopping and not self._fifo and not self._latest:
                        return
                    if self._stopping and self._flush:
                        continue
                    self._cond.wait(wait)
            n = 0
            for device, snap in work:
                try:
                    n += self._publish_one(device, snap)
                except Exception:
                    log.exception("map publication failed", extra={"device_id": device.device_id})
            self._stats.maps_published += n


class ZenohBridge:
    """The service's Zenoh session: subscriber, map publishers, queryable."""

    def __init__(self, core: MappingCore, cfg: ServiceConfig, loop: asyncio.AbstractEventLoop):
        self.core = core
        self.cfg = cfg
        self.loop = loop
        self.session: Any = None
        self._subscribers: list[Any] = []
        self._rx_threads: list[threading.Thread] = []
        self._queryables: list[Any] = []
        self._inbox: deque = deque()
        self._scheduled = False
        self._ingest_stopping = False  # stop_ingest: take what is queued, ignoring the bound
        self._last_log: dict[str, float] = {}
        self._map_thread: MapPublisher | None = None

    def open(self) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = zenoh.open(zenoh_session_config(self.cfg))
        partition = self.core.partition
        for key in partition.map_keys:
            self._queryables.append(self.session.declare_queryable(key, self._on_query))
        # per pattern, a FIFO channel drained by our own thread in bulk: one GIL acquisition
        # and one loop wake-up per bulk instead of per sample (full channel: back-pressure)
        for key in partition.detections_keys:
            subscriber = self.session.declare_subscriber(
                key, zenoh.handlers.FifoChannel(RX_CAPACITY)
            )
            thread = threading.Thread(
                target=self._rx_main, args=(subscriber.handler,), name="radarmap-zenoh-rx"
            )
            thread.daemon = True
            thread.start()
            self._subscribers.append(subscriber)
            self._rx_threads.append(thread)
        self._map_congestion = (
            zenoh.CongestionControl.BLOCK
            if self.cfg.zenoh_map_congestion == "block"
            else zenoh.CongestionControl.DROP
        )
        if self.cfg.zenoh_publish_maps:
            block = self.cfg.zenoh_map_congestion == "block"
            self._map_thread = MapPublisher(
                self._publish_one,
                self.core.stats,
                every_update=block,
                interval_s=0.0 if block else self.cfg.zenoh_map_interval_ms / 1000.0,
            )
            self._map_thread.start()
            self.core.on_maps = self.publish_maps
        log.info(
            "zenoh session open",
            extra={
                "mode": self.cfg.zenoh_mode,
                "listen": self.cfg.zenoh_listen,
                "connect": self.cfg.zenoh_connect,
                "device_patterns": partition.patterns,
                "zid": str(self.session.info.zid()),
            },
        )

    def stop_ingest(self) -> None:
        """Stop taking new samples (the session stays open to publish the final maps)."""
        self._ingest_stopping = True
        for subscriber in self._subscribers:
            subscriber.undeclare()  # its rx thread takes what is queued, then ends
        self._subscribers = []
        for thread in self._rx_threads:
            thread.join(10)
        self._rx_threads = []

    def close(self) -> None:
        self.stop_ingest()
        if self._map_thread is not None:  # publish the maps still waiting, then stop
            self._map_thread.stop(flush=True)
            self._map_thread = None
        for queryable in self._queryables:
            queryable.undeclare()
        self._queryables = []
        if self.session is not None:
            self.session.close()
            self.session = None

    # -- ingestion -------------------------------------------------------------------------
    def _rx_main(self, handler: Any) -> None:
        """rx thread: block for a sample (without the GIL), linger ``zenoh_rx_linger_ms`` for
        more, then take every queued one (up to RX_BULK), decode and validate them as one
        bulk, and hand the bulk to the loop. Without the linger, samples spread in time arrive
        one per bulk, and each costs a loop wake-up and a GIL hand-over of its own.

        Back-pressure (:meth:`_hold`): while the service is backlogged the thread takes no
        sample, and a bulk takes no more than ``max_pending_total`` leaves room for."""
        try_recv = handler.try_recv
        inbox = self._inbox
        core = self.core
        limit = self.cfg.max_pending_total
        linger_s = self.cfg.zenoh_rx_linger_ms / 1000.0
        shed = False
        while True:
            shed = not self._hold(wait=not shed)  # shedding: no more waiting until there is room
            try:
                samples = [handler.recv()]
            except Exception:  # ZError: the subscriber was undeclared and the queue is empty
                return
            if shed:  # recv may have waited long: is there room now?
                shed = not self._hold(wait=False)
            if linger_s > 0 and not shed:
                time.sleep(linger_s)
            room = limit - core.pending_total - len(inbox)
            bulk = RX_BULK if self._ingest_stopping or shed else min(RX_BULK, room)
            while len(samples) < bulk:
                sample = try_recv()
                if sample is None:
                    break
                samples.append(sample)
            if shed:
                inbox.extend([("drop", "backlog", f"{len(samples)} samples")] * len(samples))
            else:
                inbox.extend(self._decode_many(samples))
            self._wake_loop()

    def _hold(self, wait: bool) -> bool:
        """rx thread: wait while the service is backlogged (MappingCore.backlogged) or the
        loop has yet to accept the samples that filled the room under max_pending_total; True
        once there is room, False after ``zenoh_max_pause_ms`` without any (at once when not
        ``wait``).

        While the thread waits, samples queue in Zenoh's channel (RX_CAPACITY); once it is
        full, Zenoh stops reading the publishers' links, so a publisher with
        CongestionControl.BLOCK blocks in ``put`` until the filter catches up. Zenoh closes a
        link whose BLOCK ``put`` has waited ``block.wait_before_close`` (5 s by default),
        losing what was queued on it without a trace (measured: a 8-s hold lost 56 % of
        40 000 samples), so the hold is bounded: past ``zenoh_max_pause_ms`` the samples that
        arrive while the service is still backlogged are dropped, counted (reason
        ``backlog``) and logged, and the links keep flowing."""
        room_open, core, inbox = self.core.room_open, self.core, self._inbox
        limit = self.cfg.max_pending_total
        deadline = None
        while not self._ingest_stopping:
            if room_open.is_set() and core.pending_total + len(inbox) < limit:
                return True
            if not wait:
                return False
            now = time.monotonic()
            if deadline is None:
                deadline = now + self.cfg.zenoh_max_pause_ms / 1000.0
            elif now >= deadline:
                return False
            if not room_open.is_set():  # without the GIL; wakes when the filter catches up
                room_open.wait(min(0.05, deadline - now))
            else:
                time.sleep(RX_PAUSE_S)
        return True

    def _wake_loop(self) -> None:
        if not self._scheduled:
            self._scheduled = True
            try:
                self.loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed during shutdown
                pass

    def _decode_many(self, samples: list[Any]) -> list[tuple]:
        """Decode and validate samples (:func:`parse_and_validate_many`): per sample,
        ("ok", ValidBatch, payload bytes) or ("drop", reason, detail)."""
        keys = [str(sample.key_expr) for sample in samples]
        payloads = [sample.payload.to_bytes() for sample in samples]
        results = parse_and_validate_many(payloads, "batch", self.cfg.max_detections)
        items = []
        for key, payload, result in zip(keys, payloads, results, strict=True):
            if isinstance(result, DecodeError):
                items.append(("drop", "decode", f"{key}: {result}"))
            elif isinstance(result, ValidationError):
                items.append(("drop", "invalid", f"{key}: {result}"))
            elif key.count("/") != 4 or key.split("/")[3] != result.device_id:
                detail = f"key {key!r} != batch.device_id {result.device_id!r}"
                items.append(("drop", "key_mismatch", detail))
            else:
                items.append(("ok", result, payload))
        return items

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
                    # with a state dir the payload is logged as it is (no re-serialization);
                    # a sample has no reply to hold back until the record is durable
                    accept(item[1], raw=item[2])
                    continue
                except ServiceError as exc:
                    reason = type(exc).__name__
                    reason = {
                        "StaleSeq": "stale_seq",
                        "Overloaded": "overload",
                        "Draining": "draining",
                        "DeviceNotFound": "unknown_device",
                        "NotServed": "not_served",
                        "StorageUnavailable": "durability",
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
    def publish_maps(self, updated: list[tuple[Device, MapSnapshot]]) -> int:
        """Worker thread: hand the step's updated maps to the map publisher thread.

        Returns 0: the publisher thread counts what it publishes (ServiceStats
        zenoh_maps_published) itself.
        """
        if self.session is not None and self._map_thread is not None:
            self._map_thread.submit(updated)
        return 0

    def _publish_one(self, device: Device, snap: MapSnapshot) -> bool:
        """Map publisher thread: serialize and put one map (False when the device is gone)."""
        if device.deleted or self.session is None:
            return False
        # session.put, not one declared Publisher per device: with ~1000 declared publishers
        # zenoh's rx path costs ~10x more per incoming sample (measured: the rx thread went
        # from ~8 % to ~85 % of a core at 10 000 detection samples/s)
        self.session.put(
            map_key(device.device_id),
            snapshot_bytes(device.device_id, snap),
            congestion_control=self._map_congestion,
        )
        return True

    def _on_query(self, query: Any) -> None:
        """Zenoh thread: reply with the current map of each matching device."""
        try:
            key = str(query.key_expr)
            params = str(query.parameters)
            view = types_pb2.MAP_VIEW_ONLINE if "view=online" in params else types_pb2.MAP_VIEW_FULL
            parts = key.split("/")
            wanted = parts[3] if len(parts) == 5 else "*"
            if "*" in wanted:
                asked = query.key_expr
                devices = [
                    d
                    for d in list(self.core.devices.values())
                    if asked.includes(self._zenoh.KeyExpr(map_key(d.device_id)))
                ]
            else:
                device = self.core.devices.get(wanted)
                if device is None:
                    query.reply_err(f"NOT_FOUND: no device {wanted!r}".encode())
                    return
                devices = [device]
            for device in devices:
                if view == types_pb2.MAP_VIEW_ONLINE:
                    payload = snapshot_bytes(device.device_id, device.snapshot)
                else:
                    payload = device.map_proto(view).SerializeToString()
                query.reply(map_key(device.device_id), payload)
        except Exception:
            log.exception("zenoh query failed")
        finally:
            query.drop()
