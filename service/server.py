"""Assembling and running the service: gRPC (+ health, reflection), Zenoh, the step loop.

Shutdown (SIGTERM or SIGINT, or :meth:`Service.request_stop`):
1. health -> NOT_SERVING, new batches refused (UNAVAILABLE), Zenoh subscriber undeclared;
2. in-flight RPCs get ``shutdown_grace_s`` to finish (the step loop keeps running, so a
   PushBatch with wait_for_step still completes);
3. every accepted batch is applied and its map published; then Zenoh closes and the
   process exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
import threading
from collections.abc import Sequence

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from radarmap.filter import PhdConfig
from radarmap.service import config as service_config
from radarmap.service.config import ServiceConfig
from radarmap.service.core import MappingCore
from radarmap.service.grpc_api import MappingServicer
from radarmap.service.logs import setup_logging
from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc

log = logging.getLogger("radarmap.service")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["MappingService"].full_name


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
        self._stop: asyncio.Event | None = None
        self.loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = grpc.aio.server(
            options=[
                ("grpc.so_reuseport", 0),
                ("grpc.max_receive_message_length", 16 * 1024 * 1024),
            ]
        )
        pb_grpc.add_MappingServiceServicer_to_server(MappingServicer(self.core), server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
        )
        self.grpc_port = server.add_insecure_port(self.cfg.grpc_address)
        if not self.grpc_port:
            raise RuntimeError(f"grpc_address: cannot listen on {self.cfg.grpc_address}")
        self.server = server
        self.core.start()
        if self.cfg.zenoh_mode != "off":
            from radarmap.service.zenoh_bridge import ZenohBridge

            self.bridge = ZenohBridge(self.core, self.cfg, self.loop)
            self.bridge.open()
        await server.start()
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        host = self.cfg.grpc_address.rsplit(":", 1)[0]
        log.info(
            "serving",
            extra={
                "grpc": f"{host}:{self.grpc_port}",
                "backend": self.cfg.backend,
                "zenoh_mode": self.cfg.zenoh_mode,
                "zenoh_listen": self.cfg.zenoh_listen,
            },
        )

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
        await self.core.drain_and_stop()
        if self.bridge is not None:
            self.bridge.close()
        s = self.core.stats
        log.info("stopped", extra={"accepted": s.accepted, "applied": s.applied})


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
    return asyncio.run(run(cfg))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return serve_from_args(args)
    except ValueError as exc:
        print(f"radarmap serve: error: {exc}", file=sys.stderr)
        return 2
