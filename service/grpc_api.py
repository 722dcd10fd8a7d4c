# ruff: noqa: N802  (gRPC method names are fixed by the proto)
"""The gRPC servicer of radarmap.v1.MappingService (grpc.aio)."""

from __future__ import annotations

import asyncio
import logging

import grpc
from google.protobuf.message import DecodeError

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
    parse_and_validate,
    phd_config_from_proto,
)
from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc
from radarmap_client.v1 import types_pb2

log = logging.getLogger("radarmap.service.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["MappingService"].full_name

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

    async def _allow(
        self, context: grpc.aio.ServicerContext, method: str, device_id: str | None
    ) -> None:
        """Per-device authorisation of a request (none here; SecureMappingServicer checks the
        caller's token)."""

    async def PushBatch(self, request: bytes | pb.PushBatchRequest, context):
        """``request`` is the PushBatchRequest's bytes (:func:`add_mapping_service`): the batch
        is validated straight from them as on Zenoh (:func:`parse_and_validate`) and logged as
        it came, which spares a decode into messages and a re-serialisation per call. (A
        message, from the generated ``add_MappingServiceServicer_to_server``, is serialized.)"""
        if not isinstance(request, bytes):
            request = request.SerializeToString()
        try:
            try:
                raw, wait_for_step = split_push_request(request)
                batch = parse_and_validate(raw, "batch", self.core.config.max_detections)
            except DecodeError as exc:
                raise ValidationError(
                    "batch", f"not a PushBatchRequest holding a DetectionBatch ({exc})"
                ) from None
            await self._allow(context, "PushBatch", batch.device_id)
            if self.core.backlogged:  # back-pressure: hold the call until the filter catches up
                await self.core.wait_for_room()
            result = self.core.accept(batch, want_future=wait_for_step, raw=raw)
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
        """Each request is a StreamBatchesRequest's bytes (:func:`add_mapping_service`; a
        message is serialized): its batches are sliced out (:func:`split_stream_request`),
        validated straight from their bytes and logged as they came, as in PushBatch."""
        accepted = duplicates = created = 0
        index = 0
        tickets: dict[int, tuple[int, int]] = {}  # shard -> highest ticket
        max_det = self.core.config.max_detections
        core = self.core
        accept = core.accept
        try:
            async for message in request_iterator:
                if not isinstance(message, bytes):
                    message = message.SerializeToString()
                try:
                    raws = split_stream_request(message)
                except DecodeError as exc:
                    raise ValidationError(
                        f"batches[{index}]", f"not a StreamBatchesRequest ({exc})"
                    ) from None
                for raw in raws:
                    path = f"batches[{index}]"
                    try:
                        batch = parse_and_validate(raw, path, max_det)
                    except DecodeError as exc:
                        raise ValidationError(path, f"not a DetectionBatch ({exc})") from None
                    await self._allow(context, "StreamBatches", batch.device_id)
                    if core.backlogged:  # back-pressure: stop reading the stream for a while
                        await core.wait_for_room()
                    result = accept(batch, raw=raw)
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


def _field1_entry(data: bytes, pos: int) -> tuple[int, int] | None:
    """The bounds (start, end) of the length-delimited field 1 (tag 0x0a) at ``data[pos]``;
    None when another field, or a truncated or over-long length, is there."""
    if data[pos : pos + 1] != b"\x0a":
        return None
    length, pos = 0, pos + 1
    for shift in range(0, 35, 7):  # a length fits a 5-byte varint
        if pos >= len(data):
            return None
        byte = data[pos]
        pos += 1
        length |= (byte & 0x7F) << shift
        if byte < 0x80:
            end = pos + length
            return (pos, end) if end <= len(data) else None
    return None


def split_push_request(data: bytes) -> tuple[bytes, bool]:
    """The serialized DetectionBatch and ``wait_for_step`` of a serialized PushBatchRequest.

    Fast path: serializers write ``batch`` (field 1: tag 0x0a, a varint length, the bytes)
    and then, when set, ``wait_for_step`` (field 2: tag 0x10 and one byte); the batch is then
    a slice of the request. Any other layout (unknown fields, field 1 twice, which protobuf
    merges, a truncated length) is parsed in full. Raises DecodeError.
    """
    bounds = _field1_entry(data, 0)
    if bounds is not None:
        start, end = bounds
        tail = data[end:]
        if tail in (b"", b"\x10\x00", b"\x10\x01"):
            return data[start:end], tail == b"\x10\x01"
    request = pb.PushBatchRequest.FromString(data)
    return request.batch.SerializeToString(), request.wait_for_step


def split_stream_request(data: bytes) -> list[bytes]:
    """The serialized DetectionBatches of a serialized StreamBatchesRequest, in order.

    Fast path: the request is nothing but ``batches`` entries (field 1, repeated), each a
    slice of the request. Any other layout (unknown fields, a truncated length) is parsed in
    full and its batches serialized again. Raises DecodeError.
    """
    out, pos = [], 0
    while pos < len(data):
        bounds = _field1_entry(data, pos)
        if bounds is None:
            request = pb.StreamBatchesRequest.FromString(data)
            return [batch.SerializeToString() for batch in request.batches]
        out.append(data[bounds[0] : bounds[1]])
        pos = bounds[1]
    return out


_RAW_REQUESTS = ("PushBatch", "StreamBatches")  # handlers that take the request's bytes

_HANDLER_KINDS = {  # (client streaming, server streaming) -> grpc's handler constructor
    (False, False): grpc.unary_unary_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}


def method_handlers(servicer: MappingServicer) -> dict[str, grpc.RpcMethodHandler]:
    """The MappingService's method table, from the proto's service descriptor as
    ``mapping_service_pb2_grpc`` builds it, except that PushBatch and StreamBatches have no
    request deserializer (their handlers take the requests' bytes)."""
    table = {}
    for method in pb.DESCRIPTOR.services_by_name["MappingService"].methods:
        request = getattr(pb, method.input_type.name)
        response = getattr(pb, method.output_type.name)
        kind = _HANDLER_KINDS[(method.client_streaming, method.server_streaming)]
        table[method.name] = kind(
            getattr(servicer, method.name),
            None if method.name in _RAW_REQUESTS else request.FromString,
            response.SerializeToString,
        )
    return table


def add_mapping_service(servicer: MappingServicer, server: grpc.aio.Server) -> None:
    """Serve ``servicer`` on ``server`` (:func:`method_handlers`)."""
    handlers = method_handlers(servicer)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)
