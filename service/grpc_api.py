# ruff: noqa: N802  (gRPC method names are fixed by the proto)
"""The gRPC servicer of radarmap.v1.MappingService (grpc.aio)."""

from __future__ import annotations

import asyncio
import logging

import grpc

from radarmap.service.core import (
    DeviceExists,
    DeviceNotFound,
    Draining,
    MappingCore,
    NotServed,
    Overloaded,
    ServiceError,
    StaleSeq,
    StorageUnavailable,
)
from radarmap.service.durability import DurabilityError
from radarmap.service.validation import (
    ValidationError,
    check_device_id,
    phd_config_from_proto,
    validate_batch,
)
from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc
from radarmap_client.v1 import types_pb2

log = logging.getLogger("radarmap.service.grpc")

_CODES: dict[type, grpc.StatusCode] = {
    ValidationError: grpc.StatusCode.INVALID_ARGUMENT,
    DeviceNotFound: grpc.StatusCode.NOT_FOUND,
    DeviceExists: grpc.StatusCode.ALREADY_EXISTS,
    StaleSeq: grpc.StatusCode.FAILED_PRECONDITION,
    NotServed: grpc.StatusCode.FAILED_PRECONDITION,
    Overloaded: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Draining: grpc.StatusCode.UNAVAILABLE,
    StorageUnavailable: grpc.StatusCode.UNAVAILABLE,
    DurabilityError: grpc.StatusCode.UNAVAILABLE,
}


def _code(exc: Exception) -> grpc.StatusCode:
    for cls, code in _CODES.items():
        if isinstance(exc, cls):
            return code
    return grpc.StatusCode.INTERNAL


class MappingServicer(pb_grpc.MappingServiceServicer):
    """Thin RPC layer: validate, call the core, map errors to status codes."""

    def __init__(self, core: MappingCore) -> None:
        self.core = core

    async def _fail(self, context: grpc.aio.ServicerContext, exc: Exception) -> None:
        if isinstance(exc, (ValidationError, StaleSeq, Overloaded)):
            self.core.stats.grpc_rejected += 1
        await context.abort(_code(exc), str(exc))

    async def CreateDevice(self, request, context):
        try:
            check_device_id(request.device_id)
            config = phd_config_from_proto(request.config if request.HasField("config") else None)
            device, created = self.core.create_device(request.device_id, config, request.replace)
            await self.core.wait_durable(device.last_ticket)
        except (ValidationError, ServiceError) as exc:
            await self._fail(context, exc)
        return pb.CreateDeviceResponse(device=device.info_proto(), created=created)

    async def PushBatch(self, request, context):
        try:
            batch = validate_batch(request.batch, "batch", self.core.config.max_detections)
            result = self.core.accept(
                batch, want_future=request.wait_for_step, raw=request.batch.SerializeToString
            )
            await self.core.wait_durable(result.ticket)  # acknowledge only what is kept
            applied = False
            if result.future is not None:
                applied = bool(await result.future)
        except (ValidationError, ServiceError) as exc:
            await self._fail(context, exc)
        return pb.PushBatchResponse(
            device_id=batch.device_id,
            seq=batch.seq,
            duplicate=result.duplicate,
            applied=applied,
            device_created=result.created,
        )

    async def StreamBatches(self, request_iterator, context):
        accepted = duplicates = created = 0
        index = 0
        tickets: dict[int, tuple[int, int]] = {}  # shard -> highest ticket
        max_det = self.core.config.max_detections
        accept = self.core.accept
        try:
            async for message in request_iterator:
                for raw in message.batches:
                    result = accept(
                        validate_batch(raw, f"batches[{index}]", max_det),
                        raw=raw.SerializeToString,
                    )
                    index += 1
                    if result.duplicate:
                        duplicates += 1
                    else:
                        accepted += 1
                    created += result.created
                    t = result.ticket
                    if t is not None and t > tickets.get(t[0], (t[0], 0)):
                        tickets[t[0]] = t
            await self._wait_all(tickets)
        except (ValidationError, ServiceError) as exc:
            if isinstance(exc, (ValidationError, StaleSeq, Overloaded)):
                self.core.stats.grpc_rejected += 1
            if not isinstance(exc, StorageUnavailable):
                try:  # the abort acknowledges the batches before the bad one: keep them first
                    await self._wait_all(tickets)
                except StorageUnavailable as failed:
                    exc = failed
            if isinstance(exc, StorageUnavailable):
                await context.abort(
                    _code(exc), f"{exc} (none of this stream's batches is acknowledged)"
                )
            await context.abort(
                _code(exc), f"{exc} (the {accepted + duplicates} batches before it were accepted)"
            )
        return pb.StreamBatchesResponse(
            accepted=accepted, duplicates=duplicates, devices_created=created
        )

    async def _wait_all(self, tickets: dict[int, tuple[int, int]]) -> None:
        """Wait for the highest record of each WAL shard a stream wrote to."""
        for ticket in tickets.values():
            await self.core.wait_durable(ticket)

    async def GetMap(self, request, context):
        try:
            device = self.core.get(request.device_id)
        except ServiceError as exc:
            await self._fail(context, exc)
        view = request.view or types_pb2.MAP_VIEW_FULL
        if view == types_pb2.MAP_VIEW_ONLINE:
            return pb.GetMapResponse(map=device.map_proto(view))
        loop = asyncio.get_running_loop()
        return pb.GetMapResponse(map=await loop.run_in_executor(None, device.map_proto, view))

    async def WatchMap(self, request, context):
        try:
            device = self.core.get(request.device_id)
        except ServiceError as exc:
            await self._fail(context, exc)
        view = request.view or types_pb2.MAP_VIEW_FULL
        loop = asyncio.get_running_loop()
        event = asyncio.Event()
        device.watchers.add(event)
        try:
            last_steps = -1
            while not device.deleted:
                event.clear()
                if device.snapshot.steps != last_steps:
                    if view == types_pb2.MAP_VIEW_ONLINE:
                        current = device.map_proto(view)
                    else:
                        current = await loop.run_in_executor(None, device.map_proto, view)
                    last_steps = current.steps
                    yield pb.WatchMapResponse(map=current)
                    continue
                await event.wait()
        finally:
            device.watchers.discard(event)

    async def ListDevices(self, request, context):
        devices = [self.core.devices[k].info_proto() for k in sorted(self.core.devices)]
        return pb.ListDevicesResponse(devices=devices, stats=self.core.stats_proto())

    async def DeleteDevice(self, request, context):
        try:
            discarded = self.core.delete_device(request.device_id)
            await self.core.wait_durable(self.core.last_delete_ticket)
        except ServiceError as exc:
            await self._fail(context, exc)
        return pb.DeleteDeviceResponse(discarded_batches=discarded)

    async def GetServiceStats(self, request, context):
        return pb.GetServiceStatsResponse(stats=self.core.stats_proto())
