# ruff: noqa: N802  (gRPC method names are fixed by the proto)
"""The MappingService with authorisation, and a gRPC server with TLS and the auth interceptor.

:class:`SecureMappingServicer` checks every request against an :class:`Authorizer` before the
plain servicer runs it; for StreamBatches it checks each batch as it arrives (a device token
that sends another device's batch ends the stream with PERMISSION_DENIED; the batches before
it were accepted, as with an invalid batch). :func:`add_secure_port` listens with TLS (or
without, on loopback) and warns when the address is exposed.
"""

from __future__ import annotations

import grpc

from radarmap.service.auth import (
    SERVICE,
    AuthError,
    AuthInterceptor,
    Authorizer,
    token_from_metadata,
    warn_if_exposed,
)
from radarmap.service.core import MappingCore
from radarmap.service.grpc_api import MappingServicer


class SecureMappingServicer(MappingServicer):
    """MappingServicer that authorises each request (PushBatch's batch and each streamed batch
    once it is decoded, through the plain servicer's ``_allow`` hook)."""

    def __init__(self, core: MappingCore, authorizer: Authorizer) -> None:
        super().__init__(core)
        self.authorizer = authorizer

    async def _allow(
        self, context: grpc.aio.ServicerContext, method: str, device_id: str | None
    ) -> None:
        token = token_from_metadata(context.invocation_metadata())
        try:
            self.authorizer.check(SERVICE + method, token, device_id)
        except AuthError as exc:
            await context.abort(exc.code, str(exc))

    async def CreateDevice(self, request, context):
        await self._allow(context, "CreateDevice", request.device_id)
        return await super().CreateDevice(request, context)

    async def GetMap(self, request, context):
        await self._allow(context, "GetMap", request.device_id)
        return await super().GetMap(request, context)

    async def WatchMap(self, request, context):
        await self._allow(context, "WatchMap", request.device_id)
        async for response in super().WatchMap(request, context):
            yield response

    async def ListDevices(self, request, context):
        await self._allow(context, "ListDevices", None)
        return await super().ListDevices(request, context)

    async def DeleteDevice(self, request, context):
        await self._allow(context, "DeleteDevice", request.device_id)
        return await super().DeleteDevice(request, context)

    async def GetServiceStats(self, request, context):
        await self._allow(context, "GetServiceStats", None)
        return await super().GetServiceStats(request, context)


def servicer_and_interceptors(
    core: MappingCore, authorizer: Authorizer | None
) -> tuple[MappingServicer, list[grpc.aio.ServerInterceptor]]:
    """The servicer to register and the interceptors to pass to ``grpc.aio.server``: the plain
    servicer and none without an authorizer (or one without tokens)."""
    if authorizer is None or not authorizer.enabled:
        return MappingServicer(core), []
    return SecureMappingServicer(core, authorizer), [AuthInterceptor(authorizer)]


def add_port(
    server: grpc.aio.Server,
    address: str,
    credentials: grpc.ServerCredentials | None,
    auth_enabled: bool,
) -> int:
    """Listen on ``address`` (TLS when ``credentials``); warn when exposed; the port (0 if the
    address could not be bound)."""
    warn_if_exposed(address, credentials is not None, auth_enabled)
    if credentials is None:
        return server.add_insecure_port(address)
    return server.add_secure_port(address, credentials)
