"""Assembling and running the service: gRPC (+ health, reflection), Zenoh, the step loop.

Shutdown (SIGTERM or SIGINT, or :meth:`Service.request_stop`):
1. health -> NOT_SERVING, new batches refused (UNAVAILABLE), Zenoh subscriber undeclared;
2. in-flight RPCs get ``shutdown_grace_s`` to finish (the step loop keeps running, so a
   PushBatch with wait_for_step still completes);
3. every accepted batch is applied and its map published; then Zenoh closes;
4. with ``--state-dir``: every device is snapshotted, the log compacted and closed (a restart
   then restores the maps without replaying anything); the process exits 0.

Durable state (``--state-dir``, docs/operations.md): at start the state directory is recovered
(snapshots restored, logged batches replayed through the normal step path without being logged
again, all applied) before health turns SERVING; every accepted batch is logged before it is
enqueued, and PushBatch / StreamBatches / CreateDevice / DeleteDevice reply only once their
records are durable; a periodic task snapshots changed devices and compacts the log. After a
failure of the store, new work is refused with UNAVAILABLE.

Security (docs/operations.md): ``--tokens-file`` turns on token authorisation, ``--tls-cert`` /
``--tls-key`` TLS (mutual with ``--tls-client-ca``); a loud warning is logged when the address
is beyond loopback without both.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from radarmap.filter import PhdConfig
from radarmap.service import config as service_config
from radarmap.service.auth import Authorizer, server_credentials
from radarmap.service.config import ServiceConfig
from radarmap.service.core import Device, MappingCore, ServiceError
from radarmap.service.durability import (
    DurabilityError,
    StateStore,
    capture_device,
    restore_device,
)
from radarmap.service.grpc_api import SERVICE_NAME, add_mapping_service
from radarmap.service.logs import setup_logging
from radarmap.service.secure import add_port, servicer_and_interceptors
from radarmap.service.validation import ValidationError, validate_batch

log = logging.getLogger("radarmap.service")

SNAPSHOT_SLICE_DEVICES = 64  # devices captured per step-worker job (a step waits for one)
SNAPSHOT_TICKS = 30
"""Rounds per snapshot interval: each round snapshots 1/SNAPSHOT_TICKS of the devices (those
snapshotted longest ago), so that snapshot work is spread over the interval instead of
stalling the step worker once per interval (a latency spike that grows with the fleet)."""
SNAPSHOT_MIN_TICK_S = 0.05
"""Shortest round: a short interval gets fewer rounds (tests snapshot every fraction of a s)."""


class Service:
    """One running service inside an asyncio loop."""

    def __init__(
        self,
        cfg: ServiceConfig,
        stepper_factory=None,
        default_config: PhdConfig | None = None,
    ) -> None:
        self.cfg = cfg.validate()
        self.core = MappingCore(cfg, stepper_factory, default_config)
        self.grpc_port: int | None = None
        self.server: grpc.aio.Server | None = None
        self.health = health.aio.HealthServicer()
        self.bridge = None
        self.store: StateStore | None = None
        self.recovered: dict[str, int] | None = None  # what the last start recovered
        self._stop: asyncio.Event | None = None
        self._snapshot_task: asyncio.Task | None = None
        self.loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        cfg = self.cfg
        if cfg.state_dir is not None:  # before anything listens: an unusable dir is fatal
            self.store = StateStore(
                cfg.state_dir, fsync=cfg.fsync, interval_ms=cfg.fsync_interval_ms
            )
            recovery = await self.loop.run_in_executor(None, self._open_store)
            self.core.store = self.store
        authorizer = Authorizer.from_file(cfg.tokens_file) if cfg.tokens_file else None
        servicer, interceptors = servicer_and_interceptors(self.core, authorizer)
        server = grpc.aio.server(
            interceptors=interceptors,
            options=[
                ("grpc.so_reuseport", 0),
                ("grpc.max_receive_message_length", 16 * 1024 * 1024),
            ],
        )
        add_mapping_service(servicer, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
        )
        creds = (
            server_credentials(cfg.tls_cert, cfg.tls_key, cfg.tls_client_ca)
            if cfg.tls_cert
            else None
        )
        auth_on = authorizer is not None and authorizer.enabled
        self.grpc_port = add_port(server, cfg.grpc_address, creds, auth_on)
        if not self.grpc_port:
            raise RuntimeError(f"grpc_address: cannot listen on {cfg.grpc_address}")
        self.server = server
        self.core.start()
        if self.store is not None:
            # health stays NOT_SERVING and pushes get UNAVAILABLE until the replay is applied
            self.core.recovering = True
            await server.start()
            await self._replay(recovery)
            self.core.recovering = False
            self.core.on_storage_failure = self._on_storage_failure
            self._snapshot_task = self.loop.create_task(self._snapshot_loop(), name="snapshots")
        if cfg.zenoh_mode != "off":
            from radarmap.service.zenoh_bridge import ZenohBridge

            self.bridge = ZenohBridge(self.core, cfg, self.loop)
            self.bridge.open()
        if self.store is None:
            await server.start()
        await self.loop.run_in_executor(self.core._executor, self.core.warm_up)
        if cfg.gc_young_threshold:
            tune_gc(cfg.gc_young_threshold)
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        host = cfg.grpc_address.rsplit(":", 1)[0]
        log.info(
            "serving",
            extra={
                "grpc": f"{host}:{self.grpc_port}",
                "backend": cfg.backend,
                "zenoh_mode": cfg.zenoh_mode,
                "zenoh_listen": cfg.zenoh_listen,
                "state_dir": cfg.state_dir,
                "fsync": cfg.fsync if cfg.state_dir else None,
                "tls": creds is not None,
                "mutual_tls": cfg.tls_client_ca is not None,
                "auth": auth_on,
            },
        )

    # -- durable state -----------------------------------------------------------------------
    def _open_store(self):
        """Executor thread: recover the state dir and open the log; the Recovery."""
        assert self.store is not None
        recovery = self.store.recover()
        if self.store.policy != "never":
            # what an earlier process wrote may still be in the page cache only (it died
            # before its fsync): make it durable before acknowledging any of it as a duplicate
            state = self.store.state_dir
            try:
                for sub in ("wal", "snapshots"):
                    folder = os.path.join(state, sub)
                    for name in os.listdir(folder):
                        if name.endswith((".log", ".snap", ".hist")):
                            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
                            try:
                                os.fsync(fd)
                            finally:
                                os.close(fd)
            except OSError as exc:
                self.store.close()
                raise DurabilityError(
                    exc.filename or state, f"fsync failed: {exc}", exc.errno
                ) from exc
        return recovery

    async def _replay(self, recovery) -> None:
        """Restore the recovered devices and apply their logged batches (not logged again)."""
        core = self.core
        waits = []
        replayed = 0
        for dev in recovery:
            device = Device(dev.device_id, dev.config, self.cfg.history_steps, dev.auto_created)
            device.created_ns = dev.created_ns
            if dev.snapshot is not None:
                restore_device(device, dev.snapshot)
                device.snapshot_steps = device.filter.steps
            core.devices[dev.device_id] = device
            last = None
            for raw in dev.batches:
                try:
                    vb = validate_batch(raw, "batch", self.cfg.max_detections)
                    last = core.accept(vb, want_future=True, replay=True).future or last
                    replayed += 1
                except (ValidationError, ServiceError) as exc:  # logged valid: a writer bug
                    log.warning(
                        "recovered batch not replayed",
                        extra={"device_id": dev.device_id, "seq": raw.seq, "error": str(exc)},
                    )
            if last is not None:
                waits.append(last)
        for fut in waits:
            try:
                await fut
            except Exception:  # a step failure is logged by the step loop
                pass
        outside = [d.device_id for d in recovery if not core.partition.serves(d.device_id)]
        self.recovered = {
            "devices": len(recovery.devices),
            "snapshots": sum(d.snapshot is not None for d in recovery),
            "replayed": replayed,
            "problems": len(recovery.problems),
            "outside_patterns": len(outside),
        }
        log.info("state recovered", extra={"state_dir": self.cfg.state_dir, **self.recovered})
        if outside:  # kept (their state is here) but no Zenoh samples reach them
            log.warning(
                "recovered devices outside device_patterns",
                extra={
                    "device_patterns": core.partition.patterns,
                    "count": len(outside),
                    "first": sorted(outside)[:10],
                },
            )

    def _on_storage_failure(self) -> None:
        """Loop thread: the store failed; health NOT_SERVING (new work gets UNAVAILABLE)."""

        async def not_serving() -> None:
            for name in ("", SERVICE_NAME):
                await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)

        assert self.loop is not None
        self.loop.create_task(not_serving())

    async def snapshot_now(
        self, every: bool = False, limit: int | None = None, compact: bool = True
    ) -> int:
        """Snapshot the devices that changed since their last snapshot (``every``: all;
        ``limit``: at most that many, those snapshotted longest ago first), then (``compact``)
        compact the log; the number of snapshots written. Call on the loop while the step
        worker runs: captures run on its record thread, between steps,
        ``SNAPSHOT_SLICE_DEVICES`` devices at a time, so that a step waits for at most one slice
        (each device's capture is consistent; devices need not be captured at the same step,
        their logs are replayed per device)."""
        core, store = self.core, self.store
        if store is None or core.storage_error is not None:
            return 0
        loop = asyncio.get_running_loop()
        changed = [d for d in core.devices.values() if every or d.filter.steps != d.snapshot_steps]
        if limit is not None:
            changed = sorted(changed, key=lambda d: d.snapshot_time)[:limit]
        written = 0
        for lo in range(0, len(changed), SNAPSHOT_SLICE_DEVICES):
            part = changed[lo : lo + SNAPSHOT_SLICE_DEVICES]
            snaps = await core.quiesced(lambda part=part: [(d, capture_device(d)) for d in part])
            written += await loop.run_in_executor(None, self._write_snapshots, snaps, False)
        if compact:
            await loop.run_in_executor(None, self._write_snapshots, [], True)
        return written

    def _write_snapshots(self, snaps, compact: bool = True) -> int:
        """Executor thread: write snapshots, then (``compact``) compact the log."""
        assert self.store is not None
        written = 0
        for device, snap in snaps:
            if self.store.write_snapshot(snap):
                device.snapshot_steps = snap.filter.steps
                device.snapshot_time = time.monotonic()
                written += 1
        if compact:
            self.store.compact()
        return written

    async def _snapshot_loop(self) -> None:
        """Every changed device about once per ``snapshot_interval_s``, spread over the
        interval in ``SNAPSHOT_TICKS`` rounds; the log compacted once per interval."""
        interval = self.cfg.snapshot_interval_s
        ticks = max(1, min(SNAPSHOT_TICKS, int(interval / SNAPSHOT_MIN_TICK_S)))
        k = 0
        while True:
            await asyncio.sleep(interval / ticks)
            k += 1
            try:
                limit = -(-len(self.core.devices) // ticks)
                written = await self.snapshot_now(limit=limit, compact=k % ticks == 0)
                log.debug("snapshots written", extra={"devices": written})
            except DurabilityError as exc:  # the log still holds everything: retry later
                log.error(
                    "snapshot or compaction failed",
                    extra={"state_dir": self.cfg.state_dir, "error": str(exc)},
                )
            except Exception:
                log.exception("snapshot task failed")

    def _final_snapshot(self) -> None:
        """After the step loop stopped: snapshot every device, compact, close the store."""
        store = self.store
        assert store is not None
        try:
            if self.core.storage_error is None:
                snaps = [(d, capture_device(d)) for d in self.core.devices.values()]
                written = self._write_snapshots(snaps)
                log.info("final snapshot written", extra={"devices": written})
            else:
                log.warning("durable state failed: no final snapshot (the log is replayed)")
        except DurabilityError as exc:
            log.error(
                "final snapshot failed (the log is replayed at start)", extra={"error": str(exc)}
            )
        finally:
            store.close()

    def request_stop(self) -> None:
        """Thread-safe and idempotent: begin the graceful shutdown (a no-op once stopped)."""
        if self.loop is None or self._stop is None or self.loop.is_closed():
            return
        try:
            self.loop.call_soon_threadsafe(self._stop.set)
        except RuntimeError:  # the loop closed between the check and the call: already stopped
            return

    async def wait_stopped(self) -> None:
        assert self._stop is not None
        await self._stop.wait()
        await self.shutdown()

    async def shutdown(self) -> None:
        log.info("draining", extra={"pending_batches": self.core.pending_total})
        await self.health.enter_graceful_shutdown()
        self.core.accepting = False
        if self.bridge is not None:
            self.bridge.stop_ingest()
            # samples already handed to the loop are still in the inbox: take them
            await asyncio.sleep(0)
        self.core.accepting = True
        if self.bridge is not None:
            self.bridge._drain()
        self.core.accepting = False
        assert self.server is not None
        await self.server.stop(self.cfg.shutdown_grace_s)
        if self._snapshot_task is not None:
            self._snapshot_task.cancel()
            try:
                await self._snapshot_task
            except asyncio.CancelledError:
                pass
        await self.core.drain_and_stop()
        if self.store is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._final_snapshot)
        if self.bridge is not None:
            self.bridge.close()
        s = self.core.stats
        log.info("stopped", extra={"accepted": s.accepted, "applied": s.applied})


def tune_gc(young_threshold: int) -> None:
    """Set the garbage collector's generation-0 threshold (the older generations keep
    theirs) and freeze every object alive now (modules, the warmed-up backend) out of later
    collections: the service's objects die young or live for long, and a full collection
    would otherwise walk the ~140 000 objects of its imports every time."""
    gc.collect()  # garbage cycles frozen now would never be freed
    gc.freeze()
    gc.set_threshold(young_threshold, *gc.get_threshold()[1:])


async def run(cfg: ServiceConfig, install_signals: bool = True) -> int:
    service = Service(cfg)
    await service.start()
    if install_signals:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, service.request_stop)
    await service.wait_stopped()
    return 0


class ServiceThread:
    """The service on a background thread with its own loop (tests, demos, benchmarks)."""

    def __init__(
        self, cfg: ServiceConfig, stepper_factory=None, default_config: PhdConfig | None = None
    ) -> None:
        self.service = Service(cfg, stepper_factory, default_config)
        self._thread = threading.Thread(target=self._main, name="radarmap-service", daemon=True)
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def _main(self) -> None:
        async def body() -> None:
            try:
                await self.service.start()
            except BaseException as exc:
                self._error = exc
                self._ready.set()
                raise
            self._ready.set()
            await self.service.wait_stopped()

        try:
            asyncio.run(body())
        except BaseException as exc:  # reported by start()
            if self._error is None:
                self._error = exc

    def start(self, timeout_s: float = 30.0) -> ServiceThread:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("the service did not start")
        if self._error is not None:
            raise self._error
        return self

    @property
    def target(self) -> str:
        host = self.service.cfg.grpc_address.rsplit(":", 1)[0]
        return f"{host}:{self.service.grpc_port}"

    @property
    def core(self) -> MappingCore:
        return self.service.core

    def stop(self, timeout_s: float = 30.0) -> None:
        self.service.request_stop()
        self._thread.join(timeout_s)

    def __enter__(self) -> ServiceThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(
        prog="radarmap serve", description="Run the radarmap mapping service."
    )
    service_config.add_arguments(parser)
    return parser


def serve_from_args(args: argparse.Namespace) -> int:
    cfg = service_config.from_args(args)
    setup_logging(cfg.log_level, cfg.log_json)
    try:
        return asyncio.run(run(cfg))
    except DurabilityError as exc:
        print(
            f"radarmap serve: error: --state-dir is unusable: {exc} (errno {exc.errno})",
            file=sys.stderr,
        )
        return 1
    except OSError as exc:  # a tokens or TLS file that cannot be read, an address in use
        print(f"radarmap serve: error: {exc}", file=sys.stderr)
        return 1


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return serve_from_args(args)
    except ValueError as exc:
        print(f"radarmap serve: error: {exc}", file=sys.stderr)
        return 2
