"""TLS, mutual TLS and token authorisation of the real MappingService (grpc.aio on loopback),
with certificates made at run time by the openssl command line."""

from __future__ import annotations

import asyncio
import json
import logging
import shutil
import subprocess
import threading
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from radarmap.service.auth import (
    Authorizer,
    channel_credentials,
    hash_token,
    server_credentials,
    token_from_metadata,
    warn_if_exposed,
)
from radarmap.service.config import ServiceConfig
from radarmap.service.core import MappingCore
from radarmap.service.grpc_api import add_mapping_service
from radarmap.service.secure import add_port, servicer_and_interceptors
from radarmap_client import make_batch
from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command"),
]

OPERATOR = "op-secret-token"
DEV_A = "token-of-device-a"
DEV_B = "token-of-device-b"
Code = grpc.StatusCode


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_cert(d: Path, name: str, ca: str, ext: str) -> None:
    """``name``.key/.pem: an EC key and a certificate signed by ``ca`` with extensions ``ext``."""
    openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", f"{name}.key", cwd=d)
    openssl("req", "-new", "-key", f"{name}.key", "-subj", f"/CN={name}", "-out", f"{name}.csr",
            cwd=d)  # fmt: skip
    (d / f"{name}.ext").write_text(ext)
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
            "-CAcreateserial", "-days", "2", "-extfile", f"{name}.ext", "-out", f"{name}.pem",
            cwd=d)  # fmt: skip


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    for ca in ("ca", "other-ca"):
        openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj",
                f"/CN=radarmap test {ca}", cwd=d)  # fmt: skip
    make_cert(d, "server", "ca", "subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    make_cert(d, "client", "ca", "extendedKeyUsage=clientAuth\n")
    make_cert(d, "rogue", "other-ca", "extendedKeyUsage=clientAuth\n")
    return d


class Server:
    """The real MappingService (core + secure servicer + health) on a loop thread."""

    def __init__(self, authorizer: Authorizer | None, credentials) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.port = self._run(self._start(authorizer, credentials))

    def _run(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(30)

    async def _start(self, authorizer, credentials) -> int:
        cfg = ServiceConfig(grpc_address="127.0.0.1:0", zenoh_mode="off", batch_linger_ms=0)
        self.core = MappingCore(cfg.validate())
        self.core.start()
        servicer, interceptors = servicer_and_interceptors(self.core, authorizer)
        self.server = grpc.aio.server(interceptors=interceptors)
        add_mapping_service(servicer, self.server)
        health_pb2_grpc.add_HealthServicer_to_server(health.aio.HealthServicer(), self.server)
        auth_on = authorizer is not None and authorizer.enabled
        port = add_port(self.server, "127.0.0.1:0", credentials, auth_on)
        await self.server.start()
        return port

    async def _stop(self) -> None:
        await self.server.stop(0)
        await self.core.drain_and_stop()

    def close(self) -> None:
        self._run(self._stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@pytest.fixture(scope="module")
def tokens_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("tokens") / "tokens.json"
    path.write_text(
        json.dumps(
            {
                "operator_tokens": [hash_token(OPERATOR)],
                "device_tokens": {"dev-a": DEV_A, "dev-b": hash_token(DEV_B)},
            }
        )
    )
    return path


@pytest.fixture(scope="module")
def tls_server(certs, tokens_file):
    creds = server_credentials(certs / "server.pem", certs / "server.key")
    server = Server(Authorizer.from_file(tokens_file), creds)
    yield server
    server.close()


@pytest.fixture(scope="module")
def stub(tls_server, certs):
    creds = channel_credentials(certs / "ca.pem")
    with grpc.secure_channel(f"127.0.0.1:{tls_server.port}", creds) as channel:
        grpc.channel_ready_future(channel).result(10)
        yield pb_grpc.MappingServiceStub(channel), channel


def md(token: str | None) -> list[tuple[str, str]]:
    return [] if token is None else [("authorization", f"Bearer {token}")]


def code_of(call) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code()


def push(s, device: str, seq: int, token: str | None):
    request = pb.PushBatchRequest(batch=make_batch(device, seq, (1.0, 2.0), [(2.0, 0.5)]))
    return s.PushBatch(request, metadata=md(token), timeout=10)


# -- tokens --------------------------------------------------------------------------------------


@pytest.mark.parametrize("token", [None, "not-a-token", DEV_A + "x", hash_token(OPERATOR)])
def test_missing_or_unknown_token_is_unauthenticated(stub, token):
    s, _ = stub
    assert code_of(lambda: push(s, "dev-a", 1, token)) == Code.UNAUTHENTICATED
    assert code_of(lambda: s.ListDevices(pb.ListDevicesRequest(), metadata=md(token))) == (
        Code.UNAUTHENTICATED
    )
    get = pb.GetMapRequest(device_id="dev-a")
    assert code_of(lambda: s.GetMap(get, metadata=md(token))) == Code.UNAUTHENTICATED
    stream = pb.StreamBatchesRequest(batches=[make_batch("dev-a", 1, (1.0, 2.0), [(2.0, 0.5)])])
    call = lambda: s.StreamBatches(iter([stream]), metadata=md(token), timeout=10)  # noqa: E731
    assert code_of(call) == Code.UNAUTHENTICATED
    watch = s.WatchMap(pb.WatchMapRequest(device_id="dev-a"), metadata=md(token), timeout=10)
    assert code_of(lambda: next(watch)) == Code.UNAUTHENTICATED


def test_device_token_on_its_own_device(stub):
    s, _ = stub
    assert push(s, "dev-a", 1, DEV_A).seq == 1
    batches = [make_batch("dev-a", k, (1.0, 2.0), [(2.0, 0.5)]) for k in (2, 3)]
    reply = s.StreamBatches(
        iter([pb.StreamBatchesRequest(batches=batches)]), metadata=md(DEV_A), timeout=10
    )
    assert reply.accepted == 2
    got = s.GetMap(pb.GetMapRequest(device_id="dev-a"), metadata=md(DEV_A), timeout=10)
    assert got.map.device_id == "dev-a"
    watch = s.WatchMap(pb.WatchMapRequest(device_id="dev-a"), metadata=md(DEV_A), timeout=10)
    assert next(watch).map.device_id == "dev-a"
    watch.cancel()
    assert push(s, "dev-b", 1, DEV_B).seq == 1  # a hashed device token


def test_device_token_on_another_device_is_denied(stub):
    s, _ = stub
    assert code_of(lambda: push(s, "dev-b", 9, DEV_A)) == Code.PERMISSION_DENIED
    get = pb.GetMapRequest(device_id="dev-b")
    assert code_of(lambda: s.GetMap(get, metadata=md(DEV_A), timeout=10)) == (
        Code.PERMISSION_DENIED
    )
    watch = s.WatchMap(pb.WatchMapRequest(device_id="dev-b"), metadata=md(DEV_A), timeout=10)
    assert code_of(lambda: next(watch)) == Code.PERMISSION_DENIED


def test_a_foreign_batch_inside_a_stream_is_denied(stub):
    s, _ = stub
    own = [make_batch("dev-a", k, (1.0, 2.0), [(2.0, 0.5)]) for k in (10, 11)]
    foreign = make_batch("dev-b", 50, (1.0, 2.0), [(2.0, 0.5)])
    messages = [pb.StreamBatchesRequest(batches=own), pb.StreamBatchesRequest(batches=[foreign])]
    call = lambda: s.StreamBatches(iter(messages), metadata=md(DEV_A), timeout=10)  # noqa: E731
    assert code_of(call) == Code.PERMISSION_DENIED
    listing = s.ListDevices(pb.ListDevicesRequest(), metadata=md(OPERATOR), timeout=10)
    seqs = {d.device_id: d.last_accepted_seq for d in listing.devices}
    assert seqs["dev-a"] == 11 and seqs.get("dev-b", 0) < 50  # dev-b untouched


@pytest.mark.parametrize(
    "method, message",
    [
        ("ListDevices", pb.ListDevicesRequest()),
        ("DeleteDevice", pb.DeleteDeviceRequest(device_id="dev-a")),
        ("CreateDevice", pb.CreateDeviceRequest(device_id="dev-a")),
        ("GetServiceStats", pb.GetServiceStatsRequest()),
    ],
)
def test_device_token_may_not_administer(stub, method, message):
    s, _ = stub
    call = getattr(s, method)
    assert code_of(lambda: call(message, metadata=md(DEV_A), timeout=10)) == (
        Code.PERMISSION_DENIED
    )


def test_operator_may_do_everything(stub):
    s, _ = stub
    op = md(OPERATOR)
    s.CreateDevice(pb.CreateDeviceRequest(device_id="op-dev"), metadata=op, timeout=10)
    push(s, "op-dev", 1, OPERATOR)
    assert s.GetMap(pb.GetMapRequest(device_id="op-dev"), metadata=op, timeout=10).map.device_id
    names = [d.device_id for d in s.ListDevices(pb.ListDevicesRequest(), metadata=op).devices]
    assert "op-dev" in names
    assert s.GetServiceStats(pb.GetServiceStatsRequest(), metadata=op).stats.devices >= 1
    s.DeleteDevice(pb.DeleteDeviceRequest(device_id="op-dev"), metadata=op, timeout=10)


def test_health_needs_no_token(stub):
    _, channel = stub
    reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING


# -- TLS -----------------------------------------------------------------------------------------


def _ping(target: str, creds: grpc.ChannelCredentials | None, token=OPERATOR):
    channel = grpc.secure_channel(target, creds) if creds else grpc.insecure_channel(target)
    with channel:
        s = pb_grpc.MappingServiceStub(channel)
        return s.GetServiceStats(pb.GetServiceStatsRequest(), metadata=md(token), timeout=3)


def test_tls_handshake_needs_the_ca(tls_server, certs):
    port = tls_server.port
    assert _ping(f"localhost:{port}", channel_credentials(certs / "ca.pem"))
    wrong = channel_credentials(certs / "other-ca.pem")
    assert code_of(lambda: _ping(f"127.0.0.1:{port}", wrong)) == Code.UNAVAILABLE
    assert code_of(lambda: _ping(f"127.0.0.1:{port}", None)) == Code.UNAVAILABLE  # plaintext


def test_mutual_tls_rejects_clients_without_a_good_certificate(certs):
    creds = server_credentials(certs / "server.pem", certs / "server.key", certs / "ca.pem")
    server = Server(None, creds)  # TLS only: no tokens
    try:
        target = f"127.0.0.1:{server.port}"
        ok = channel_credentials(certs / "ca.pem", certs / "client.pem", certs / "client.key")
        assert _ping(target, ok, token=None).stats.backend
        no_cert = channel_credentials(certs / "ca.pem")
        assert code_of(lambda: _ping(target, no_cert)) == Code.UNAVAILABLE
        rogue = channel_credentials(certs / "ca.pem", certs / "rogue.pem", certs / "rogue.key")
        assert code_of(lambda: _ping(target, rogue)) == Code.UNAVAILABLE
    finally:
        server.close()


# -- helpers -------------------------------------------------------------------------------------


def test_no_tokens_means_no_auth_on_loopback():
    server = Server(Authorizer(), None)
    try:
        assert _ping(f"127.0.0.1:{server.port}", None, token=None).stats.backend
    finally:
        server.close()


def test_warn_if_exposed(caplog):
    with caplog.at_level(logging.WARNING, "radarmap.service.auth"):
        for address in ("127.0.0.1:50051", "localhost:1", "[::1]:5"):
            assert not warn_if_exposed(address, tls_enabled=False, auth_enabled=False)
        assert not warn_if_exposed("0.0.0.0:50051", tls_enabled=True, auth_enabled=True)
        assert not caplog.records
        assert warn_if_exposed("0.0.0.0:50051", tls_enabled=False, auth_enabled=True)
        assert warn_if_exposed("[::]:50051", tls_enabled=True, auth_enabled=False)
        assert warn_if_exposed("radar.example:1", tls_enabled=False, auth_enabled=False)
    assert "WITHOUT TLS" in caplog.records[0].getMessage()
    assert "WITHOUT token auth" in caplog.records[1].getMessage()


def test_token_parsing_and_tokens_file_errors(tmp_path):
    assert token_from_metadata([("authorization", "Bearer  abc ")]) == "abc"
    assert token_from_metadata([("Authorization", b"bearer xyz")]) == "xyz"
    for bad in ([], [("authorization", "Basic abc")], [("authorization", "Bearer ")], None):
        assert token_from_metadata(bad) is None
    for content in ('["x"]', '{"operator_tokens": "x"}', '{"device_tokens": {"a": 1}}'):
        (tmp_path / "t.json").write_text(content)
        with pytest.raises(ValueError):
            Authorizer.from_file(tmp_path / "t.json")
    with pytest.raises(ValueError, match="two principals"):
        Authorizer(["same"], {"a": "same"})
    with pytest.raises(ValueError, match="64 hex"):
        Authorizer(["sha256:abcd"])


# -- the real server process (python -m radarmap.cli serve) and the SDK's options --------------


def _serve(tmp_path: Path, name: str, *args: str):
    import socket
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = open(tmp_path / f"{name}.log", "w")  # closed by _stop
    cmd = [sys.executable, "-m", "radarmap.cli", "serve", "--zenoh-mode", "off",
           "--grpc-address", f"127.0.0.1:{port}", "--backend", "numpy", *args]  # fmt: skip
    return subprocess.Popen(cmd, stdout=log, stderr=log), f"127.0.0.1:{port}", log


def _stop(proc, log) -> None:
    proc.terminate()
    try:
        assert proc.wait(30) == 0
    finally:
        proc.kill()
        log.close()


def test_real_server_with_tokens_and_tls_through_the_sdk(tmp_path, certs, tokens_file):
    from radarmap_client import RadarmapClient, RetryPolicy

    proc, target, log = _serve(
        tmp_path, "tls", "--tokens-file", str(tokens_file),
        "--tls-cert", str(certs / "server.pem"), "--tls-key", str(certs / "server.key"),
    )  # fmt: skip
    ca = certs / "ca.pem"
    one = RetryPolicy(attempts=1)
    try:
        with RadarmapClient(target, root_certificates=ca, token=DEV_A, retry=one) as a:
            a.wait_ready(30)
            assert a.push(make_batch("dev-a", 1, (1.0, 2.0), [(2.0, 0.5)]), wait_for_step=True)
            assert a.get_map("dev-a").steps == 1
            assert a.stream([make_batch("dev-a", 2, (1.0, 2.0), [(2.0, 0.5)])]).accepted == 1
            other = make_batch("dev-b", 1, (1.0, 2.0), [(2.0, 0.5)])
            assert code_of(lambda: a.push(other)) == Code.PERMISSION_DENIED
            assert code_of(lambda: a.get_map("dev-b")) == Code.PERMISSION_DENIED
            assert code_of(lambda: a.list_devices()) == Code.PERMISSION_DENIED
        with RadarmapClient(target, root_certificates=ca.read_bytes(), retry=one) as anon:
            assert code_of(lambda: anon.get_map("dev-a")) == Code.UNAUTHENTICATED
            batch = make_batch("dev-a", 3, (1.0, 2.0), [(2.0, 0.5)])
            assert code_of(lambda: anon.push(batch)) == Code.UNAUTHENTICATED
        with RadarmapClient(target, root_certificates=ca, token="wrong", retry=one) as bad:
            assert code_of(lambda: bad.stats()) == Code.UNAUTHENTICATED
        with RadarmapClient(target, root_certificates=ca, token=OPERATOR, retry=one) as op:
            assert [d.device_id for d in op.list_devices().devices] == ["dev-a"]
            assert op.get_map("dev-a").last_seq == 2
        with RadarmapClient(target, token=OPERATOR, retry=one) as plaintext:  # TLS is required
            assert code_of(lambda: plaintext.stats(timeout_s=3)) == Code.UNAVAILABLE
    finally:
        _stop(proc, log)


def test_real_server_with_mutual_tls_through_the_sdk(tmp_path, certs):
    from radarmap_client import RadarmapClient, RetryPolicy

    proc, target, log = _serve(
        tmp_path, "mtls", "--tls-cert", str(certs / "server.pem"),
        "--tls-key", str(certs / "server.key"), "--tls-client-ca", str(certs / "ca.pem"),
    )  # fmt: skip
    ca = certs / "ca.pem"
    one = RetryPolicy(attempts=1)
    try:
        mine = {"private_key": certs / "client.key", "certificate_chain": certs / "client.pem"}
        with RadarmapClient(target, root_certificates=ca, retry=one, **mine) as c:
            c.wait_ready(30)
            assert c.stats().backend == "numpy"
        with RadarmapClient(target, root_certificates=ca, retry=one) as no_cert:
            assert code_of(lambda: no_cert.stats(timeout_s=3)) == Code.UNAVAILABLE
        rogue = {"private_key": certs / "rogue.key", "certificate_chain": certs / "rogue.pem"}
        with RadarmapClient(target, root_certificates=ca, retry=one, **rogue) as r:
            assert code_of(lambda: r.stats(timeout_s=3)) == Code.UNAVAILABLE
    finally:
        _stop(proc, log)
    with pytest.raises(ValueError, match="private_key"):
        RadarmapClient(target, private_key=b"x")
