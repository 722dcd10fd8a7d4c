"""A small typed gRPC client of radarmap.v1.MappingService."""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

import grpc

from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc
from radarmap_client.v1 import types_pb2

T = TypeVar("T")

__all__ = ["RadarmapClient", "RetryPolicy"]


@dataclass(frozen=True)
class RetryPolicy:
    """Retries on UNAVAILABLE: ``attempts`` tries in all, exponential backoff with jitter."""

    attempts: int = 5
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 2.0
    multiplier: float = 2.0

    def delays(self) -> Iterator[float]:
        """The sleeps between attempts (attempts - 1 of them)."""
        delay = self.initial_backoff_s
        for _ in range(self.attempts - 1):
            yield random.uniform(0.5, 1.0) * delay
            delay = min(delay * self.multiplier, self.max_backoff_s)


PemSource = bytes | str | os.PathLike
"""PEM data (bytes) or the path of a PEM file."""


def _pem(source: PemSource | None) -> bytes | None:
    if source is None or isinstance(source, bytes):
        return source
    with open(source, "rb") as fh:
        return fh.read()


class RadarmapClient:
    """Blocking client of the mapping service.

    Every call has a deadline (``timeout_s``, overridable per call) and is retried on
    UNAVAILABLE per ``retry``. Pushing is safe to retry: the service acknowledges a repeated
    seq as a duplicate and does not apply it twice. Use as a context manager, or call close().

    Security (all optional; the default is an insecure channel, as the service's default):

    * ``token``: sent as ``authorization: Bearer <token>`` metadata on every call (an
      operator token, or a device token for that device's pushes and maps);
    * ``tls=True`` or ``root_certificates``: a TLS channel trusting ``root_certificates``
      (PEM bytes or a file path; default: the system roots); ``private_key`` and
      ``certificate_chain`` (PEM bytes or paths) add a client certificate for mutual TLS;
      ``tls_server_name`` overrides the name checked against the server certificate;
    * ``channel``: a channel built by the caller (``token`` still applies).
    """

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        timeout_s: float = 10.0,
        retry: RetryPolicy | None = None,
        channel: grpc.Channel | None = None,
        options: list[tuple[str, object]] | None = None,
        token: str | None = None,
        tls: bool = False,
        root_certificates: PemSource | None = None,
        private_key: PemSource | None = None,
        certificate_chain: PemSource | None = None,
        tls_server_name: str | None = None,
    ) -> None:
        self.target = target
        self.timeout_s = timeout_s
        self.retry = retry or RetryPolicy()
        if (private_key is None) != (certificate_chain is None):
            raise ValueError("private_key, certificate_chain: give both (mutual TLS) or neither")
        secure = tls or root_certificates is not None or private_key is not None
        if channel is not None and (secure or tls_server_name is not None):
            raise ValueError("channel: pass either a channel or TLS options, not both")
        opts = list(options or [])
        if tls_server_name is not None:
            opts.append(("grpc.ssl_target_name_override", tls_server_name))
        if channel is None and secure:
            creds = grpc.ssl_channel_credentials(
                root_certificates=_pem(root_certificates),
                private_key=_pem(private_key),
                certificate_chain=_pem(certificate_chain),
            )
            channel = grpc.secure_channel(target, creds, options=opts)
        self._channel = channel or grpc.insecure_channel(target, options=opts)
        self._metadata: tuple[tuple[str, str], ...] | None = (
            (("authorization", f"Bearer {token}"),) if token else None
        )
        self.stub = pb_grpc.MappingServiceStub(self._channel)

    def __enter__(self) -> RadarmapClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the channel."""
        self._channel.close()

    def _call(self, fn: Callable[..., T], request: object, timeout_s: float | None) -> T:
        timeout = self.timeout_s if timeout_s is None else timeout_s
        delays = self.retry.delays()
        while True:
            try:
                return fn(request, timeout=timeout, metadata=self._metadata)
            except grpc.RpcError as exc:
                if exc.code() != grpc.StatusCode.UNAVAILABLE:
                    raise
                delay = next(delays, None)
                if delay is None:
                    raise
                time.sleep(delay)

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Block until the channel is connected (raises grpc.FutureTimeoutError)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout_s)

    def create_device(
        self,
        device_id: str,
        config: types_pb2.FilterConfig | None = None,
        *,
        replace: bool = False,
        timeout_s: float | None = None,
    ) -> pb.CreateDeviceResponse:
        """Create a device (``replace`` discards an existing one's state)."""
        request = pb.CreateDeviceRequest(device_id=device_id, config=config, replace=replace)
        return self._call(self.stub.CreateDevice, request, timeout_s)

    def push(
        self,
        batch: types_pb2.DetectionBatch,
        *,
        wait_for_step: bool = False,
        timeout_s: float | None = None,
    ) -> pb.PushBatchResponse:
        """Push one batch; answers on acceptance (or after its step with ``wait_for_step``)."""
        request = pb.PushBatchRequest(batch=batch, wait_for_step=wait_for_step)
        return self._call(self.stub.PushBatch, request, timeout_s)

    def stream(
        self,
        batches: Iterable[types_pb2.DetectionBatch],
        *,
        per_message: int = 64,
        timeout_s: float | None = None,
    ) -> pb.StreamBatchesResponse:
        """Send batches over one client stream, ``per_message`` batches per stream message.

        A message is sent once ``per_message`` batches are collected: for a live UE whose
        batches come from a generator as they are measured, pass ``per_message=1`` (each is
        sent when produced) and end the stream every few batches, since the reply that
        acknowledges them (after they are durable) comes when the stream ends. A UE that fell
        behind sends its backlog as one list with the default ``per_message``: a call or a
        message per batch costs the service more than the batch.
        Retried on UNAVAILABLE only when ``batches`` is a list or tuple (re-sent whole: the
        service skips the seqs it already has as duplicates).
        """
        if per_message < 1:
            raise ValueError("per_message: must be >= 1")

        def messages(items: Iterable[types_pb2.DetectionBatch]) -> Iterator[object]:
            chunk: list[types_pb2.DetectionBatch] = []
            for b in items:
                chunk.append(b)
                if len(chunk) >= per_message:
                    yield pb.StreamBatchesRequest(batches=chunk)
                    chunk = []
            if chunk:
                yield pb.StreamBatchesRequest(batches=chunk)

        timeout = self.timeout_s if timeout_s is None else timeout_s
        if not isinstance(batches, (list, tuple)):
            return self.stub.StreamBatches(
                messages(batches), timeout=timeout, metadata=self._metadata
            )
        return self._call(
            lambda items, timeout, metadata: self.stub.StreamBatches(
                messages(items), timeout=timeout, metadata=metadata
            ),
            batches,
            timeout_s,
        )

    def get_map(
        self,
        device_id: str,
        *,
        view: int = types_pb2.MAP_VIEW_FULL,
        timeout_s: float | None = None,
    ) -> types_pb2.DeviceMap:
        """The device's current map (NOT_FOUND for an unknown device)."""
        request = pb.GetMapRequest(device_id=device_id, view=view)
        return self._call(self.stub.GetMap, request, timeout_s).map

    def watch_map(
        self,
        device_id: str,
        *,
        view: int = types_pb2.MAP_VIEW_ONLINE,
        timeout_s: float | None = None,
    ) -> Iterator[types_pb2.DeviceMap]:
        """The current map, then every (coalesced) update; cancel by closing the iterator.

        ``timeout_s`` is the deadline of the whole watch (default: none).
        """
        call = self.stub.WatchMap(
            pb.WatchMapRequest(device_id=device_id, view=view),
            timeout=timeout_s,
            metadata=self._metadata,
        )
        try:
            for response in call:
                yield response.map
        finally:
            call.cancel()

    def list_devices(self, *, timeout_s: float | None = None) -> pb.ListDevicesResponse:
        """Every device with its counters, and the service counters."""
        return self._call(self.stub.ListDevices, pb.ListDevicesRequest(), timeout_s)

    def delete_device(
        self, device_id: str, *, timeout_s: float | None = None
    ) -> pb.DeleteDeviceResponse:
        """Delete a device (NOT_FOUND for an unknown device)."""
        request = pb.DeleteDeviceRequest(device_id=device_id)
        return self._call(self.stub.DeleteDevice, request, timeout_s)

    def stats(self, *, timeout_s: float | None = None) -> types_pb2.ServiceStats:
        """The service counters."""
        return self._call(self.stub.GetServiceStats, pb.GetServiceStatsRequest(), timeout_s).stats
