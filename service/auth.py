"""Transport security and authorisation of the gRPC API.

* TLS: :func:`server_credentials` builds ``grpc.ssl_server_credentials`` from PEM files; with a
  client CA it is mutual TLS (clients must present a certificate signed by that CA).
  :func:`channel_credentials` is the client side.
* Tokens: metadata ``authorization: Bearer <token>``. A tokens file (JSON)::

      {"operator_tokens": ["...", "sha256:<hex>"],
       "device_tokens": {"ue-1": "...", "ue-2": "sha256:<hex>"}}

  holds each token in clear or as ``sha256:`` + the hex SHA-256 of the token (preferred: the
  file then holds no secret). Presented tokens are hashed and compared with
  ``hmac.compare_digest``.
* Rules (:class:`Authorizer`): an operator token may call every method on every device; a
  device token may push and stream batches of, and read (GetMap, WatchMap) the map of, only its
  own device, and nothing else (no CreateDevice, DeleteDevice, ListDevices, GetServiceStats).
  The gRPC health service needs no token (load balancers probe it). Refusals:
  UNAUTHENTICATED without a token or with an unknown one, PERMISSION_DENIED otherwise.
* :class:`AuthInterceptor` rejects calls without a known token, and device tokens on methods
  that are not theirs, before the servicer runs. The device id is inside the request (in every
  batch of a stream), so the servicer calls :meth:`Authorizer.check` per request and per batch
  (see ``radarmap.service.secure``).
* Defaults: no TLS and no tokens, on loopback. :func:`warn_if_exposed` logs a loud warning when
  the service listens beyond loopback without TLS (or without tokens).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import os
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

import grpc

from radarmap.service.grpc_api import SERVICE_NAME

log = logging.getLogger("radarmap.service.auth")

SERVICE = f"/{SERVICE_NAME}/"
"""The MappingService's method path prefix (its name from the proto's descriptor)."""
DEVICE_METHODS = frozenset(
    SERVICE + m for m in ("PushBatch", "StreamBatches", "GetMap", "WatchMap")
)
"""Methods a device token may call (on its own device only)."""
PUBLIC_PREFIXES = ("/grpc.health.v1.Health/",)
"""Methods that need no token."""
_HASH_PREFIX = "sha256:"


class AuthError(Exception):
    """A refused call: ``code`` is UNAUTHENTICATED or PERMISSION_DENIED."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Principal:
    """Who a token belongs to: an operator (``device_id`` None) or one device."""

    device_id: str | None

    @property
    def is_operator(self) -> bool:
        return self.device_id is None


def hash_token(token: str) -> str:
    """The ``sha256:<hex>`` form of a token, to store in a tokens file instead of the token."""
    return _HASH_PREFIX + hashlib.sha256(token.encode()).hexdigest()


def _digest(entry: str) -> bytes:
    """The SHA-256 digest of a tokens-file entry (clear or ``sha256:<hex>``)."""
    if entry.startswith(_HASH_PREFIX):
        digest = bytes.fromhex(entry[len(_HASH_PREFIX) :])
        if len(digest) != 32:
            raise ValueError("tokens: a sha256: entry must hold 64 hex digits")
        return digest
    if not entry:
        raise ValueError("tokens: empty token")
    return hashlib.sha256(entry.encode()).digest()


def token_from_metadata(metadata: Sequence[tuple[str, Any]] | None) -> str | None:
    """The bearer token of ``authorization: Bearer <token>`` metadata, or None."""
    for key, value in metadata or ():
        if key.lower() == "authorization":
            text = value.decode() if isinstance(value, bytes) else str(value)
            scheme, _, token = text.partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
    return None


class Authorizer:
    """Token lookup and the per-method, per-device rules."""

    def __init__(
        self, operator_tokens: Sequence[str] = (), device_tokens: dict[str, str] | None = None
    ) -> None:
        # buckets by the digest's first 8 bytes, then hmac.compare_digest on the whole digest:
        # a lookup's timing depends only on the presented token's own digest, never on a
        # stored token
        self._buckets: dict[bytes, list[tuple[bytes, Principal]]] = {}
        for entry in operator_tokens:
            self._add(_digest(entry), Principal(None))
        for device_id, entry in (device_tokens or {}).items():
            self._add(_digest(entry), Principal(device_id))

    def _add(self, digest: bytes, principal: Principal) -> None:
        bucket = self._buckets.setdefault(digest[:8], [])
        if any(d == digest and p != principal for d, p in bucket):
            raise ValueError("tokens: one token is given to two principals")
        bucket.append((digest, principal))

    @property
    def enabled(self) -> bool:
        """Whether any token is configured."""
        return bool(self._buckets)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Authorizer:
        """An Authorizer from a tokens file (see the module docstring); ValueError if bad."""
        with open(path) as fh:
            data = json.load(fh)
        if not isinstance(data, dict):
            raise ValueError(f"{os.fspath(path)}: expected a JSON object")
        operators = data.get("operator_tokens", [])
        devices = data.get("device_tokens", {})
        if not isinstance(operators, list) or not all(isinstance(t, str) for t in operators):
            raise ValueError(f"{os.fspath(path)}: operator_tokens must be a list of strings")
        if not isinstance(devices, dict) or not all(isinstance(t, str) for t in devices.values()):
            raise ValueError(f"{os.fspath(path)}: device_tokens must map ids to strings")
        return cls(operators, devices)

    def authenticate(self, token: str | None) -> Principal:
        """The token's principal; AuthError(UNAUTHENTICATED) for no token or an unknown one."""
        if not token:
            raise AuthError(grpc.StatusCode.UNAUTHENTICATED, "missing bearer token")
        digest = hashlib.sha256(token.encode()).digest()
        for known, principal in self._buckets.get(digest[:8], ()):
            if hmac.compare_digest(known, digest):
                return principal
        raise AuthError(grpc.StatusCode.UNAUTHENTICATED, "unknown bearer token")

    def check(self, method: str, token: str | None, device_id: str | None = None) -> Principal:
        """Allow ``method`` (full name, e.g. ``/radarmap.v1.MappingService/PushBatch``) on
        ``device_id`` (None: the method names no device) for ``token``; AuthError if not."""
        principal = self.authenticate(token)
        if principal.is_operator:
            return principal
        if method not in DEVICE_METHODS:
            raise AuthError(
                grpc.StatusCode.PERMISSION_DENIED,
                f"a device token may not call {method.rsplit('/', 1)[-1]}",
            )
        if device_id is not None and device_id != principal.device_id:
            raise AuthError(
                grpc.StatusCode.PERMISSION_DENIED,
                f"the token of device {principal.device_id!r} may not act on {device_id[:80]!r}",
            )
        return principal


def _deny(handler: grpc.RpcMethodHandler, code: grpc.StatusCode, message: str) -> Any:
    """A handler of the same shape as ``handler`` that aborts every call with ``code``."""

    async def abort_unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(code, message)

    async def abort_stream(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(code, message)
        yield  # pragma: no cover (never reached: makes this an async generator)

    kwargs = {
        "request_deserializer": handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort_stream, **kwargs)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort_unary, **kwargs)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort_stream, **kwargs)
    return grpc.unary_unary_rpc_method_handler(abort_unary, **kwargs)


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """Refuse calls without a known token (UNAUTHENTICATED) and device tokens on methods they
    may not call (PERMISSION_DENIED) before the servicer runs; health checks pass."""

    def __init__(self, authorizer: Authorizer) -> None:
        self.authorizer = authorizer

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        method = handler_call_details.method
        handler = await continuation(handler_call_details)
        if handler is None or method.startswith(PUBLIC_PREFIXES):
            return handler
        token = token_from_metadata(handler_call_details.invocation_metadata)
        try:
            self.authorizer.check(method, token)
        except AuthError as exc:
            return _deny(handler, exc.code, str(exc))
        return handler


def _read(path: str | os.PathLike) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()


def server_credentials(
    cert_file: str | os.PathLike,
    key_file: str | os.PathLike,
    client_ca_file: str | os.PathLike | None = None,
) -> grpc.ServerCredentials:
    """TLS credentials from PEM files; with ``client_ca_file``, mutual TLS (a client without a
    certificate signed by that CA fails the handshake)."""
    return grpc.ssl_server_credentials(
        [(_read(key_file), _read(cert_file))],
        root_certificates=_read(client_ca_file) if client_ca_file else None,
        require_client_auth=client_ca_file is not None,
    )


def channel_credentials(
    ca_file: str | os.PathLike,
    cert_file: str | os.PathLike | None = None,
    key_file: str | os.PathLike | None = None,
) -> grpc.ChannelCredentials:
    """Client TLS credentials trusting ``ca_file``; with a cert and key, for mutual TLS."""
    return grpc.ssl_channel_credentials(
        root_certificates=_read(ca_file),
        private_key=_read(key_file) if key_file else None,
        certificate_chain=_read(cert_file) if cert_file else None,
    )


def is_loopback(address: str) -> bool:
    """Whether a ``host:port`` listen address only accepts loopback connections."""
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost: may resolve to anything
        return False


def warn_if_exposed(address: str, tls_enabled: bool, auth_enabled: bool) -> bool:
    """Log a loud warning when ``address`` is beyond loopback without TLS or without tokens;
    whether it warned."""
    if is_loopback(address) or (tls_enabled and auth_enabled):
        return False
    missing = [name for name, on in (("TLS", tls_enabled), ("token auth", auth_enabled)) if not on]
    log.warning(
        "!!! the gRPC API listens beyond loopback WITHOUT %s: anyone who can reach %s can "
        "read and change every map. Set the TLS and tokens options (docs/operations.md). !!!",
        " and ".join(missing),
        address,
        extra={"address": address, "tls": tls_enabled, "auth": auth_enabled},
    )
    return True
