"""The mapping service end to end: a real grpc.aio server on loopback, real gRPC clients and
real Zenoh sessions (peer mode, explicit tcp/127.0.0.1 endpoints, multicast scouting off)."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from loopback import free_port, wait_for

from radarmap.filter import GatedStepper, PhdConfig
from radarmap.mapping import LandmarkEstimates, OnlineMap, postprocess, refs_to_rows
from radarmap.measurement import SingleBounceModel, simulate_scans
from radarmap.scenario import load_scenario
from radarmap.service.config import ServiceConfig
from radarmap.service.server import ServiceThread
from radarmap.simulate import run_filter
from radarmap_client import RadarmapClient, UePublisher, make_batch
from radarmap_client.publisher import zenoh_config
from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import types_pb2

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def service():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_listen=[endpoint],
        log_json=True,
        zenoh_map_congestion="block",
        # the reference backend: test_map_matches_the_offline_filter compares the online view
        # with == against the numpy offline filter (the default, vectorized, agrees to ~1e-14;
        # test_vectorized_backend_gives_the_numpy_map checks it through the service)
        backend="numpy",
    )
    with ServiceThread(cfg) as svc:
        svc.endpoint = endpoint
        yield svc


@pytest.fixture(scope="module")
def client(service):
    with RadarmapClient(service.target, timeout_s=20) as c:
        yield c


@pytest.fixture(scope="module")
def scans():
    return simulate_scans(
        load_scenario("corridor"), SingleBounceModel(), np.random.default_rng(7), 0.25
    )


def batch(device="dev-a", seq=1, ue=(60.0, 36.0), dets=((2.0, 1.5), (3.0, -1.5))):
    return make_batch(device, seq, ue, dets)


def code_of(fn) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        fn()
    return info.value.code(), info.value.details()


# -- generated code, protos ----------------------------------------------------------------


def test_generated_code_is_up_to_date():
    out = subprocess.run(
        [sys.executable, str(ROOT / "clients/python/gen_protos.py"), "--check"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_buf_lint_clean():
    buf = Path(sys.executable).parent / "buf"
    if not buf.exists():
        pytest.skip("buf not installed (pip install buf-bin==1.75.0)")
    out = subprocess.run(
        [str(buf), "lint"], cwd=ROOT / "protos", capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stdout + out.stderr


# -- reflection and health -----------------------------------------------------------------


def test_reflection_lists_the_service(service):
    with grpc.insecure_channel(service.target) as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        responses = stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
        )
        names = {s.name for r in responses for s in r.list_services_response.service}
    assert "radarmap.v1.MappingService" in names
    assert "grpc.health.v1.Health" in names


def test_health_serving_then_not_serving_while_draining():
    cfg = ServiceConfig(grpc_address="127.0.0.1:0", zenoh_mode="off", shutdown_grace_s=2)
    svc = ServiceThread(cfg).start()
    with grpc.insecure_channel(svc.target) as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        for name in ("", "radarmap.v1.MappingService"):
            got = stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert got.status == health_pb2.HealthCheckResponse.SERVING
        watch = stub.Watch(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        svc.service.request_stop()
        assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
    svc.stop()


# -- validation ----------------------------------------------------------------------------


def _mutations():
    def det(i, **kw):
        def f(b):
            for k, v in kw.items():
                setattr(b.detections[i], k, v)

        return f

    def cov(m00, m01, m10, m11):
        def f(b):
            c = b.detections[1].covariance
            c.m00, c.m01, c.m10, c.m11 = m00, m01, m10, m11

        return f

    return [
        (lambda b: setattr(b, "device_id", "bad id!"), "batch.device_id"),
        (lambda b: setattr(b, "device_id", ""), "batch.device_id"),
        (lambda b: setattr(b, "device_id", "x" * 65), "batch.device_id"),
        (lambda b: setattr(b, "device_id", "-lead"), "batch.device_id"),
        (lambda b: b.ClearField("ue_pose"), "batch.ue_pose.position: required"),
        (lambda b: setattr(b.ue_pose.position, "x_m", float("nan")), "ue_pose.position.x_m"),
        (lambda b: setattr(b.ue_pose.position, "y_m", float("inf")), "ue_pose.position.y_m"),
        (det(1, range_m=0.0), "batch.detections[1].range_m: must be > 0"),
        (det(0, range_m=-2.0), "batch.detections[0].range_m: must be > 0"),
        (det(1, range_m=float("nan")), "batch.detections[1].range_m: must be a finite"),
        (det(1, azimuth_rad=float("inf")), "batch.detections[1].azimuth_rad: must be a finite"),
        (cov(1.0, 0.5, 0.4, 1.0), "batch.detections[1].covariance: must be symmetric"),
        (cov(1.0, 2.0, 2.0, 1.0), "batch.detections[1].covariance: must be positive definite"),
        (cov(float("nan"), 0, 0, 1), "batch.detections[1].covariance: entries must be finite"),
        (lambda b: [b.detections.add(range_m=1.0) for _ in range(1025)], "batch.detections: at"),
        (lambda b: setattr(b.timestamp, "nanos", -1), "batch.timestamp.nanos"),
    ]


@pytest.mark.parametrize(("mutate", "message"), _mutations())
def test_invalid_batch_is_rejected_naming_the_field(client, mutate, message):
    client.push(batch("val-dev", seq=1), wait_for_step=True) if not any(
        d.device_id == "val-dev" for d in client.list_devices().devices
    ) else None
    before = client.get_map("val-dev", view=types_pb2.MAP_VIEW_ONLINE).steps
    bad = batch("val-dev", seq=1000)
    mutate(bad)
    code, details = code_of(lambda: client.push(bad))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert message in details
    assert client.get_map("val-dev", view=types_pb2.MAP_VIEW_ONLINE).steps == before
    # the bad seq 1000 was not accepted: seq 2 still is
    assert client.push(batch("val-dev", seq=2 + before), wait_for_step=True).applied


def test_valid_covariance_is_accepted(client):
    b = make_batch("cov-dev", 1, (60, 36), [(2.0, 0.1)], covariances=[(0.1, 0.01, 0.01, 0.02)])
    assert client.push(b, wait_for_step=True).applied


@pytest.mark.parametrize(
    ("config", "field"),
    [
        (types_pb2.FilterConfig(detection_probability=1.5), "config.detection_probability"),
        (types_pb2.FilterConfig(survival_probability=0.0), "config.survival_probability"),
        (types_pb2.FilterConfig(clutter_intensity=-1), "config.clutter_intensity"),
        (types_pb2.FilterConfig(max_components=0), "config.max_components"),
        (types_pb2.FilterConfig(min_track_samples=0), "config.min_track_samples"),
        (types_pb2.FilterConfig(gate_threshold=float("nan")), "config.gate_threshold"),
        (
            types_pb2.FilterConfig(measurement_cov=types_pb2.Matrix2(m00=1, m01=2, m10=2, m11=1)),
            "config.measurement_cov",
        ),
    ],
)
def test_invalid_config_is_rejected(client, config, field):
    code, details = code_of(lambda: client.create_device("cfg-dev", config))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details.startswith(field)


def test_create_device_rules(client):
    created = client.create_device("life-dev", types_pb2.FilterConfig(merge_threshold=20))
    assert created.created and created.device.config.merge_threshold == 20
    assert created.device.config.detection_probability == PhdConfig().detection_probability
    assert not client.create_device("life-dev", types_pb2.FilterConfig(merge_threshold=20)).created
    code, _ = code_of(lambda: client.create_device("life-dev"))
    assert code == grpc.StatusCode.ALREADY_EXISTS
    client.push(batch("life-dev", 1), wait_for_step=True)
    replaced = client.create_device("life-dev", replace=True)
    assert replaced.created and replaced.device.steps == 0
    code, _ = code_of(lambda: client.create_device("bad/id"))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert client.delete_device("life-dev").discarded_batches == 0
    assert code_of(lambda: client.delete_device("life-dev"))[0] == grpc.StatusCode.NOT_FOUND


def test_unknown_device_is_not_found(client):
    assert code_of(lambda: client.get_map("nobody"))[0] == grpc.StatusCode.NOT_FOUND
    assert code_of(lambda: next(client.watch_map("nobody")))[0] == grpc.StatusCode.NOT_FOUND


def test_auto_create_off_answers_not_found():
    cfg = ServiceConfig(grpc_address="127.0.0.1:0", zenoh_mode="off", auto_create=False)
    with ServiceThread(cfg) as svc, RadarmapClient(svc.target) as c:
        code, details = code_of(lambda: c.push(batch("ghost", 1)))
        assert code == grpc.StatusCode.NOT_FOUND and "batch.device_id" in details
        c.create_device("ghost")
        assert c.push(batch("ghost", 1), wait_for_step=True).applied


# -- seq rules -----------------------------------------------------------------------------


def test_seq_duplicates_and_stale(client):
    r = client.push(batch("seq-dev", 5), wait_for_step=True)
    assert r.device_created and r.applied and not r.duplicate
    dup = client.push(batch("seq-dev", 5), wait_for_step=True)
    assert dup.duplicate and not dup.applied
    assert client.push(batch("seq-dev", 9), wait_for_step=True).applied  # gaps are fine
    assert client.push(batch("seq-dev", 5)).duplicate  # an earlier accepted seq: duplicate
    code, details = code_of(lambda: client.push(batch("seq-dev", 7)))  # never seen, older
    assert code == grpc.StatusCode.FAILED_PRECONDITION and details.startswith("batch.seq")
    m = client.get_map("seq-dev")
    assert m.steps == 2 and m.last_seq == 9
    info = {d.device_id: d for d in client.list_devices().devices}["seq-dev"]
    assert info.duplicate_batches == 2 and info.rejected_batches == 1
    assert info.auto_created and info.last_accepted_seq == 9


def test_stream_accepts_many_and_aborts_on_the_first_bad_one(client):
    good = [batch("stream-dev", k) for k in range(1, 101)]
    r = client.stream([*good, batch("stream-dev", 50)], per_message=16)
    assert (r.accepted, r.duplicates, r.devices_created) == (100, 1, 1)
    bad = [batch("stream-dev", k) for k in range(101, 106)]
    bad[3].detections[0].range_m = -1
    code, details = code_of(lambda: client.stream(bad, per_message=2))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details.startswith("batches[3].detections[0].range_m")
    wait_for(lambda: client.get_map("stream-dev", view=types_pb2.MAP_VIEW_ONLINE).steps == 103)
    assert client.get_map("stream-dev").last_seq == 103


# -- maps ----------------------------------------------------------------------------------


def test_map_matches_the_offline_filter(client, scans):
    config = PhdConfig()
    offline = postprocess(run_filter(scans, config), config)
    batches = [make_batch("offline-dev", k + 1, s.ue_xy, s.detections) for k, s in enumerate(scans)]
    assert client.stream(batches).accepted == len(scans)
    wait_for(
        lambda: client.get_map("offline-dev", view=types_pb2.MAP_VIEW_ONLINE).steps == len(scans),
        what="all steps applied",
    )
    m = client.get_map("offline-dev")
    assert m.view == types_pb2.MAP_VIEW_FULL and m.history_steps == len(scans)
    walls = np.array([[w.start.x_m, w.start.y_m, w.end.x_m, w.end.y_m] for w in m.walls])
    sc = np.array([[s.position.x_m, s.position.y_m] for s in m.scatterers])
    assert len(walls) == len(offline.walls) > 0 and len(sc) == len(offline.scatterers)
    np.testing.assert_allclose(walls.reshape(-1, 4), offline.walls, atol=1e-12)
    np.testing.assert_allclose(sc.reshape(-1, 2), offline.scatterers, atol=1e-12)
    births = [lm.birth_id for lm in offline.landmarks]
    assert sorted([w.birth_id for w in m.walls] + [s.birth_id for s in m.scatterers]) == births
    # the online view is OnlineMap's last step
    online = OnlineMap(config)
    shown = [online.update(est) for est in run_filter(scans, config)][-1]
    got = sorted((lm.birth_id, lm.type - 1, lm.position.x_m, lm.position.y_m) for lm in m.landmarks)
    want = sorted(
        (int(b), int(t), float(x), float(y))
        for (x, y), t, b in zip(shown[0], shown[1], shown[2], strict=True)
    )
    assert got == want


def test_watch_map_streams_updates(client):
    client.push(batch("watch-dev", 1), wait_for_step=True)
    seen = []

    def watch():
        for m in client.watch_map("watch-dev", timeout_s=10):
            seen.append(m.steps)
            if m.steps >= 3:
                return

    t = threading.Thread(target=watch)
    t.start()
    wait_for(lambda: seen, what="first watch message")
    client.push(batch("watch-dev", 2), wait_for_step=True)
    client.push(batch("watch-dev", 3), wait_for_step=True)
    t.join(10)
    assert seen[0] == 1 and seen[-1] == 3


# -- Zenoh -----------------------------------------------------------------------------------


def test_zenoh_ingestion_map_updates_and_queries(service, client, scans):
    import zenoh

    updates = []
    session = zenoh.open(zenoh_config("peer", connect=[service.endpoint]))
    sub = session.declare_subscriber(
        "radarmap/v1/ue/zen-dev/map",
        lambda s: updates.append(types_pb2.DeviceMap.FromString(s.payload.to_bytes()).last_seq),
    )
    try:
        with UePublisher("zen-dev", connect=[service.endpoint]) as pub:
            time.sleep(0.5)
            for s in scans[:40]:
                pub.publish_scan(s.ue_xy, s.detections)
            wait_for(lambda: len(updates) == 40, what="40 map updates over Zenoh")
            assert updates == list(range(1, 41))
            m = pub.query_map()
            assert m is not None and m.steps == 40 and m.view == types_pb2.MAP_VIEW_FULL
        assert client.get_map("zen-dev").steps == 40
    finally:
        sub.undeclare()
        session.close()


def test_bad_zenoh_samples_are_dropped_and_counted(service, client):
    import zenoh

    before = dict(client.stats().zenoh_dropped_by_reason)
    session = zenoh.open(zenoh_config("peer", connect=[service.endpoint]))
    try:
        time.sleep(0.5)
        put = session.put
        block = {"congestion_control": zenoh.CongestionControl.BLOCK}
        put("radarmap/v1/ue/zbad/detections", b"\xff\xff\xff not protobuf", **block)
        put("radarmap/v1/ue/zbad/detections", batch("someone-else", 1).SerializeToString(), **block)
        bad = batch("zbad", 1)
        bad.detections[0].range_m = 0.0
        put("radarmap/v1/ue/zbad/detections", bad.SerializeToString(), **block)
        put("radarmap/v1/ue/zbad/detections", batch("zbad", 3).SerializeToString(), **block)
        put("radarmap/v1/ue/zbad/detections", batch("zbad", 2).SerializeToString(), **block)

        def dropped(reason):
            return client.stats().zenoh_dropped_by_reason.get(reason, 0) - before.get(reason, 0)

        wait_for(lambda: dropped("stale_seq") == 1, what="stale seq drop")
        assert dropped("decode") == 1 and dropped("key_mismatch") == 1
        assert dropped("invalid") == 1
        assert code_of(lambda: client.get_map("someone-else"))[0] == grpc.StatusCode.NOT_FOUND
        # seq 3 was accepted before seq 2 was refused; its step is applied asynchronously
        wait_for(lambda: client.get_map("zbad").steps == 1, what="seq 3 applied")
        assert client.get_map("zbad").last_seq == 3
    finally:
        session.close()


# -- graceful shutdown -----------------------------------------------------------------------


def test_sigterm_applies_accepted_batches_before_exit(scans):
    grpc_port = free_port()
    env = dict(
        os.environ,
        RADARMAP_GRPC_ADDRESS=f"127.0.0.1:{grpc_port}",
        RADARMAP_ZENOH_MODE="off",
        RADARMAP_BATCH_LINGER_MS="0",
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "radarmap.cli", "serve"],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with RadarmapClient(f"127.0.0.1:{grpc_port}") as c:
            c.wait_ready(20)
            rng = np.random.default_rng(1)
            batches = []
            for k in range(400):  # 30 detections each: steps take a while
                dets = np.column_stack([rng.uniform(1, 8, 30), rng.uniform(-3, 3, 30)])
                batches.append(make_batch(f"term-{k % 4}", k // 4 + 1, (60 + 0.02 * k, 36), dets))
            assert c.stream(batches).accepted == 400
            pending = c.stats().pending_batches
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    logs = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    stopped = [r for r in logs if r["msg"] == "stopped"]
    assert stopped and stopped[0]["accepted"] == stopped[0]["applied"] == 400, err
    assert any(r["msg"] == "draining" for r in logs)
    assert pending >= 0


# -- ingestion fast path, latency histogram, map publisher, backends -------------------------


def _payload(device="fast-dev", seq=3, dets=((2.0, 1.5), (3.0, -1.5), (4.5, 0.25))):
    return make_batch(device, seq, (60.0, 36.0), dets, timestamp_ns=1_700_000_000_123_456_789)


def _same(a, b):
    assert (a.device_id, a.seq, a.timestamp_ns) == (b.device_id, b.seq, b.timestamp_ns)
    np.testing.assert_array_equal(a.ue_xy, b.ue_xy)
    np.testing.assert_array_equal(a.detections, b.detections)


@pytest.mark.parametrize(
    "build",
    [
        lambda: _payload(),  # canonical: the frombuffer fast path
        lambda: _payload(dets=((2.0, 0.0), (3.0, 1.0))),  # 0.0 omitted on the wire: general path
        lambda: _payload(dets=()),
        lambda: make_batch("c", 1, (1, 2), [(2.0, 0.1)], covariances=[(0.1, 0.0, 0.0, 0.2)]),
    ],
)
def test_zenoh_decode_fast_path_equals_the_general_path(build):
    from radarmap.service.validation import parse_and_validate, validate_batch

    msg = build()
    _same(parse_and_validate(msg.SerializeToString()), validate_batch(msg))
    # fields in another order (legal protobuf): detections first, header after
    head = types_pb2.DetectionBatch()
    head.CopyFrom(msg)
    del head.detections[:]
    dets = types_pb2.DetectionBatch(detections=msg.detections)
    reordered = dets.SerializeToString() + head.SerializeToString()
    _same(parse_and_validate(reordered), validate_batch(msg))


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: setattr(b.detections[1], "range_m", -2.0), "batch.detections[1].range_m: must"),
        (lambda b: setattr(b.detections[2], "azimuth_rad", float("nan")), "[2].azimuth_rad"),
        (lambda b: setattr(b.detections[0], "range_m", float("inf")), "[0].range_m: must be a"),
        (lambda b: setattr(b, "device_id", "bad id"), "batch.device_id"),
        (lambda b: b.ClearField("ue_pose"), "batch.ue_pose.position: required"),
    ],
)
def test_zenoh_decode_fast_path_names_the_bad_field(mutate, message):
    from radarmap.service.validation import ValidationError, parse_and_validate

    msg = _payload()
    mutate(msg)
    with pytest.raises(ValidationError) as info:
        parse_and_validate(msg.SerializeToString())
    assert message in str(info.value)
    with pytest.raises(ValidationError):
        parse_and_validate(msg.SerializeToString(), max_detections=2)


@pytest.mark.parametrize(
    "request_bytes",
    [
        lambda b: pb.PushBatchRequest(batch=b).SerializeToString(),  # fast path
        lambda b: pb.PushBatchRequest(batch=b, wait_for_step=True).SerializeToString(),
        # field order reversed (two messages concatenate into their merge): full parse
        lambda b: (
            pb.PushBatchRequest(wait_for_step=True).SerializeToString()
            + pb.PushBatchRequest(batch=b).SerializeToString()
        ),
        # field 1 twice: protobuf merges the two batches (the second's detections appended)
        lambda b: 2 * pb.PushBatchRequest(batch=b).SerializeToString(),
        lambda b: pb.PushBatchRequest(batch=b).SerializeToString() + b"\x18\x07",  # unknown
    ],
)
def test_push_request_split_equals_the_full_parse(request_bytes):
    from radarmap.service.grpc_api import split_push_request

    data = request_bytes(_payload())
    want = pb.PushBatchRequest.FromString(data)
    raw, wait = split_push_request(data)
    assert wait == want.wait_for_step
    assert types_pb2.DetectionBatch.FromString(raw) == want.batch


def test_push_request_split_refuses_truncated_bytes():
    from google.protobuf.message import DecodeError

    from radarmap.service.grpc_api import split_push_request

    data = pb.PushBatchRequest(batch=_payload()).SerializeToString()
    for cut in (data[:1], data[:2], data[:-1], b"\x0a\xff\xff\xff\xff\xff"):
        with pytest.raises(DecodeError):
            split_push_request(cut)


@pytest.mark.parametrize(
    "request_bytes",
    [
        lambda bs: pb.StreamBatchesRequest(batches=bs).SerializeToString(),  # fast path
        lambda bs: pb.StreamBatchesRequest().SerializeToString(),  # no batches
        lambda bs: pb.StreamBatchesRequest(batches=bs).SerializeToString() + b"\x18\x07",
        lambda bs: b"\x18\x07" + pb.StreamBatchesRequest(batches=bs).SerializeToString(),
    ],
)
def test_stream_request_split_equals_the_full_parse(request_bytes):
    from radarmap.service.grpc_api import split_stream_request

    data = request_bytes([batch("split-dev", k) for k in (3, 4, 5)])
    want = list(pb.StreamBatchesRequest.FromString(data).batches)
    got = [types_pb2.DetectionBatch.FromString(raw) for raw in split_stream_request(data)]
    assert got == want


def test_stream_request_split_refuses_truncated_bytes():
    from google.protobuf.message import DecodeError

    from radarmap.service.grpc_api import split_stream_request

    data = pb.StreamBatchesRequest(batches=[batch("split-dev", 1)] * 2).SerializeToString()
    for cut in (data[:1], data[:-1], data + b"\x0a\xff\xff\xff\xff\xff"):
        with pytest.raises(DecodeError):
            split_stream_request(cut)


def test_method_table_serves_every_rpc_of_the_proto(service):
    from radarmap.service.grpc_api import MappingServicer, method_handlers

    methods = pb.DESCRIPTOR.services_by_name["MappingService"].methods
    table = method_handlers(MappingServicer(service.core))
    assert set(table) == {m.name for m in methods}
    for m in methods:
        handler = table[m.name]
        assert (handler.request_streaming, handler.response_streaming) == (
            m.client_streaming,
            m.server_streaming,
        )
        if m.name not in ("PushBatch", "StreamBatches"):  # these take their requests' bytes
            assert handler.request_deserializer.__self__.DESCRIPTOR is m.input_type


def test_servicer_registered_by_the_generated_helper_takes_messages():
    """MappingServicer.PushBatch also serves a server built with the generated
    ``add_MappingServiceServicer_to_server`` (requests arrive as messages there)."""
    import asyncio

    from radarmap.service.core import MappingCore
    from radarmap.service.grpc_api import MappingServicer
    from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc

    async def main() -> pb.PushBatchResponse:
        core = MappingCore(ServiceConfig(grpc_address="127.0.0.1:0", zenoh_mode="off").validate())
        core.start()
        server = grpc.aio.server()
        pb_grpc.add_MappingServiceServicer_to_server(MappingServicer(core), server)
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as channel:
                request = pb.PushBatchRequest(batch=batch("gen-dev", 4), wait_for_step=True)
                return await pb_grpc.MappingServiceStub(channel).PushBatch(request, timeout=10)
        finally:
            await server.stop(0)
            await core.drain_and_stop()

    response = asyncio.run(main())
    assert (response.device_id, response.seq, response.applied) == ("gen-dev", 4, True)


def test_push_of_malformed_bytes_is_invalid_argument(service, client):
    """PushBatch decodes its request itself: bytes that are no PushBatchRequest get
    INVALID_ARGUMENT naming ``batch``, and the service goes on."""
    with grpc.insecure_channel(service.target) as channel:
        push = channel.unary_unary(
            "/radarmap.v1.MappingService/PushBatch",
            request_serializer=None,
            response_deserializer=pb.PushBatchResponse.FromString,
        )
        good = pb.PushBatchRequest(batch=batch("raw-dev", 1)).SerializeToString()
        for bad in (good[:-3], b"\x0a\x05\xff\xff", b"\xff" * 8):
            with pytest.raises(grpc.RpcError) as info:
                push(bad, timeout=10)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "batch" in info.value.details()
        assert push(good, timeout=10).seq == 1
    assert client.push(batch("raw-dev", 2), wait_for_step=True).applied


def test_stream_of_malformed_bytes_is_invalid_argument(service, client):
    """StreamBatches decodes its requests itself: a message that is no StreamBatchesRequest,
    or holds bytes that are no DetectionBatch, ends the stream with INVALID_ARGUMENT naming the
    batch; the batches before it were accepted, and the device goes on."""
    with grpc.insecure_channel(service.target) as channel:
        stream = channel.stream_unary(
            "/radarmap.v1.MappingService/StreamBatches",
            request_serializer=None,
            response_deserializer=pb.StreamBatchesResponse.FromString,
        )
        good = pb.StreamBatchesRequest(batches=[batch("raw-stream-dev", 1)]).SerializeToString()
        for bad, path in (
            (b"\x0a\x05\xff\xff", "batches[1]"),  # a truncated entry
            (b"\x0a\x03\xff\xff\xff", "batches[1]"),  # an entry that is no DetectionBatch
        ):
            with pytest.raises(grpc.RpcError) as info:
                stream(iter([good, bad]), timeout=10)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert info.value.details().startswith(path)
            assert "the 1 batches before it were accepted" in info.value.details()
    assert client.push(batch("raw-stream-dev", 2), wait_for_step=True).applied
    assert client.get_map("raw-stream-dev").last_seq == 2


def test_latency_histogram_quantiles():
    from radarmap.service.core import LatencyHistogram

    h = LatencyHistogram()
    values = np.random.default_rng(0).lognormal(np.log(5e6), 1.0, 20_000).astype(np.int64)
    h.add(values[:10_000])
    h.add(values[10_000:])
    s = h.summary()
    assert s["count"] == 20_000 and s["max_ms"] == values.max() / 1e6
    for q in (0.5, 0.9, 0.99):
        exact = np.quantile(values, q)
        assert exact <= h.quantile_ns(q) <= exact * 1.03
    h.add(np.array([-5, 0]))  # device clock ahead: counted, in the first bin
    assert h.summary()["negative"] == 1
    h.reset()
    assert h.summary()["count"] == 0 and h.quantile_ns(0.99) == 0.0


def test_applied_batches_feed_the_latency_histogram(service, client):
    hist = service.core.stats.latency
    before = hist.summary()["count"]
    for k in range(1, 6):
        assert client.push(batch("lat-dev", k), wait_for_step=True).applied
    s = hist.summary()
    assert s["count"] == before + 5
    assert 0 < s["p50_ms"] < 10_000 and s["max_ms"] >= s["p99_ms"] > 0


def test_map_publisher_latest_wins_at_a_bounded_rate():
    from radarmap.service.core import Device, MapSnapshot, Stats
    from radarmap.service.zenoh_bridge import MapPublisher

    published = []
    stats = Stats()
    pub = MapPublisher(
        lambda d, s: published.append((d.device_id, s.steps)) or True,
        stats,
        every_update=False,
        interval_s=0.2,
    )
    pub.start()
    devs = [Device(f"mp-{i}", PhdConfig(), 10, auto=True) for i in range(3)]
    t0 = time.monotonic()
    for step in range(1, 101):
        pub.submit([(d, MapSnapshot(steps=step)) for d in devs])
        time.sleep(0.004)
    wall = time.monotonic() - t0
    pub.stop(flush=True)
    for d in devs:
        steps = [s for name, s in published if name == d.device_id]
        assert steps == sorted(steps) and steps[-1] == 100  # the latest one, flushed at stop
        assert 2 <= len(steps) <= wall / 0.2 + 2
    assert stats.maps_published == len(published)


def test_map_publisher_every_update_in_order():
    from radarmap.service.core import Device, MapSnapshot, Stats
    from radarmap.service.zenoh_bridge import MapPublisher

    published = []
    pub = MapPublisher(
        lambda d, s: published.append(s.steps) or True, Stats(), every_update=True, interval_s=0
    )
    pub.start()
    dev = Device("mp-all", PhdConfig(), 10, auto=True)
    for step in range(1, 201):
        pub.submit([(dev, MapSnapshot(steps=step))])
    pub.stop(flush=True)
    assert published == list(range(1, 201))


def test_config_accepts_the_vectorized_backend_and_checks_the_zenoh_intervals():
    assert ServiceConfig(backend="vectorized").validate().backend == "vectorized"
    with pytest.raises(ValueError, match="zenoh_map_interval_ms"):
        ServiceConfig(zenoh_map_interval_ms=-1).validate()
    with pytest.raises(ValueError, match="zenoh_rx_linger_ms"):
        ServiceConfig(zenoh_rx_linger_ms=float("nan")).validate()
    assert ServiceConfig(zenoh_rx_linger_ms=0).validate().zenoh_rx_linger_ms == 0


def test_the_started_service_sets_the_young_gc_threshold():
    """gc_young_threshold is applied once the service is ready (0 leaves the process's
    setting); a negative one is refused, naming the setting."""
    import gc

    with pytest.raises(ValueError, match="gc_young_threshold"):
        ServiceConfig(gc_young_threshold=-1).validate()
    before = gc.get_threshold()
    try:
        gc.set_threshold(700, *before[1:])
        cfg = ServiceConfig(grpc_address="127.0.0.1:0", zenoh_mode="off", gc_young_threshold=0)
        with ServiceThread(cfg):
            assert gc.get_threshold() == (700, *before[1:])
        frozen = gc.get_freeze_count()
        cfg.gc_young_threshold = 12345
        with ServiceThread(cfg):
            assert gc.get_threshold() == (12345, *before[1:])
            assert gc.get_freeze_count() > frozen
    finally:
        gc.set_threshold(*before)


def _online_map_via_service(backend, scans):
    cfg = ServiceConfig(grpc_address="127.0.0.1:0", zenoh_mode="off", backend=backend)
    with ServiceThread(cfg) as svc, RadarmapClient(svc.target, timeout_s=30) as c:
        for dev in ("bk-a", "bk-b"):  # two devices: one stepper call holds both
            batches = [make_batch(dev, k + 1, s.ue_xy, s.detections) for k, s in enumerate(scans)]
            assert c.stream(batches).accepted == len(scans)
        for dev in ("bk-a", "bk-b"):
            wait_for(
                lambda d=dev: c.get_map(d, view=types_pb2.MAP_VIEW_ONLINE).steps == len(scans),
                timeout_s=40,
                what=f"{backend}: all steps applied",
            )
        assert c.stats().backend == backend
        return {dev: c.get_map(dev) for dev in ("bk-a", "bk-b")}


@pytest.mark.timeout(180)
@pytest.mark.parametrize("backend", ["vectorized", "warp"])
def test_batched_backends_give_the_numpy_map(scans, backend):
    scans = scans[:120]
    want = _online_map_via_service("numpy", scans)
    got = _online_map_via_service(backend, scans)
    for dev in want:
        w, g = want[dev], got[dev]
        assert g.steps == w.steps and g.last_seq == w.last_seq

        def rows(m):
            return sorted(
                (lm.birth_id, lm.type, lm.position.x_m, lm.position.y_m, lm.weight)
                for lm in m.landmarks
            )

        assert len(rows(g)) == len(rows(w)) > 0
        np.testing.assert_allclose(np.array(rows(g)), np.array(rows(w)), rtol=1e-9, atol=1e-9)
        walls = [
            [(p.start.x_m, p.start.y_m, p.end.x_m, p.end.y_m) for p in m.walls] for m in (g, w)
        ]
        np.testing.assert_allclose(np.array(walls[0]), np.array(walls[1]), atol=1e-9)


def history_values(devices) -> list:
    """Every history row's values of each device, as plain lists."""
    return [
        [[np.asarray(a).tolist() for a in row] for row in refs_to_rows(d.history)] for d in devices
    ]


def test_an_idle_history_is_copied_once_its_step_tables_are_mostly_garbage(scans):
    """A history row refers to its step's table of every device stepped with it. An idle
    device's rows are copied into a table of its own only once most devices of those tables
    have let their rows of them go (here: two active devices step on past their history
    length); then the step tables die, and a later compaction copies only newer rows."""
    import gc
    import weakref

    from radarmap.filter.config import preset_config
    from radarmap.service.core import Device, MappingCore
    from radarmap.service.validation import validate_batch

    config = preset_config("paper")
    core = MappingCore(ServiceConfig(backend="vectorized"), None, config)
    devices = [Device(f"d{i}", config, 6, False) for i in range(3)]
    core.devices = {d.device_id: d for d in devices}
    idle, active = devices[0], devices[1:]

    def step(group, k):
        work = []
        for d in group:
            s = scans[(5 * int(d.device_id[1:]) + k) % len(scans)]
            work.append(
                (d, validate_batch(make_batch(d.device_id, k + 1, s.ue_xy, s.detections)), None)
            )
        core._apply(work)

    try:
        for k in range(6):
            step(devices, k)
        history = history_values([idle])[0]
        tables = [weakref.ref(ref[7]) for ref in idle.history]  # the xy column of each
        assert idle.history[-1][7] is active[0].history[-1][7]  # shared
        assert idle.compact_history() is False and idle.view_rows == 6  # all three hold rows
        for k in range(6, 10):
            step(active, k)
        # the active devices let go of their rows of the first four tables: those are copied
        assert idle.compact_history() is True and idle.view_rows == 2
        for k in range(10, 12):
            step(active, k)
        assert idle.compact_history() is True and idle.view_rows == 0
        assert len({id(ref[7]) for ref in idle.history}) == 2  # the two copies
        gc.collect()
        assert [t() is None for t in tables] == [True] * 6
        assert history_values([idle])[0] == history
        step(devices, 12)  # it steps again: the next copy takes only its new row
        assert idle.view_rows == 1
        copied = [ref[7] for ref in idle.history][:5]
        new_row = history_values([idle])[0][-1]
        for k in range(13, 19):
            step(active, k)
        assert idle.compact_history() is True and idle.view_rows == 0
        assert [ref[7] is c for ref, c in zip(idle.history, copied, strict=False)] == [True] * 5
        assert history_values([idle])[0] == [*history[1:], new_row]
    finally:
        core._executor.shutdown()
        core._chunk_pool.shutdown()


@pytest.mark.parametrize("backend", ["vectorized", "warp"])
def test_idle_devices_get_filter_states_of_their_own(scans, backend):
    """A step leaves every device's filter state, online map and snapshot as views of the
    step's arrays, and its history row as a reference to the step's table; once a device has
    been idle for IDLE_COMPACT_S, _compact_idle gives it copies (same values), so that an
    idle device does not keep the arrays of the other devices of its steps alive."""
    import gc
    import weakref

    from radarmap.filter.config import preset_config
    from radarmap.service import core as service_core
    from radarmap.service.core import Device, MappingCore
    from radarmap.service.validation import validate_batch

    config = preset_config("paper")
    core = MappingCore(ServiceConfig(backend=backend), None, config)
    devices = [Device(f"d{i}", config, 100, False) for i in range(3)]
    core.devices = {d.device_id: d for d in devices}
    try:
        for k in range(6):
            work = []
            for i, d in enumerate(devices):
                s = scans[(5 * i + k) % len(scans)]
                vb = validate_batch(make_batch(d.device_id, k + 1, s.ue_xy, s.detections))
                work.append((d, vb, None))
            core._apply(work)
        idle, active = devices[:2], devices[2]

        def arrays(d):  # views of the step's arrays
            snap = d.snapshot
            return [d.filter.mixture.weights, d.online._counters, snap.xy, snap.birth_ids]

        def same_values(devices, mixtures, values):  # a function: its loop variables die
            for d, ref, vals in zip(devices, mixtures, values, strict=True):
                for name in ("weights", "means", "covs", "types", "birth_ids"):
                    np.testing.assert_array_equal(
                        getattr(d.filter.mixture, name), getattr(ref, name)
                    )
                for a, v in zip(arrays(d), vals, strict=True):
                    np.testing.assert_array_equal(a, v)

        bases = [[weakref.ref(a.base) for a in arrays(d)] for d in devices]
        # one base per kind of array, the step's (no assert may hold one: they must die)
        shared = [len({id(b[kind]()) for b in bases}) == 1 for kind in range(4)]
        assert shared == [True] * 4 and all(b() is not None for b in bases[0])
        assert len(devices[0].snapshot.xy) > 0
        before = [d.filter.mixture.copy() for d in devices]
        values = [[a.copy() for a in arrays(d)] for d in devices]
        history = history_values(devices)
        now = service_core.time.monotonic()
        for d in idle:
            d.stepped_at = now - service_core.IDLE_COMPACT_S
        active.stepped_at = now
        assert core._compact_idle() == 2
        assert core._compact_idle() == 0  # each is compacted once
        assert core._next_compact > now
        same_values(devices, before, values)
        assert all(a.base is None for d in idle for a in arrays(d))
        assert all(a.base is not None for a in arrays(active))
        active.stepped_at = now - service_core.IDLE_COMPACT_S
        assert core._compact_idle() == 1
        gc.collect()
        assert [b() is None for b in bases[0]] == [True] * 4  # nothing holds the step's arrays
        # every step table holds the rows of all three histories: nothing to gain by copying
        assert [d.view_rows for d in devices] == [6, 6, 6]
        assert history_values(devices) == history
    finally:
        core._executor.shutdown()
        core._chunk_pool.shutdown()


def test_a_backlog_steps_without_lingering(scans):
    """The step loop lingers for more devices only while fewer than batch_min_devices batches
    wait: a lone batch waits out the linger (here a minute, cut short by the drain), while
    one device's backlog of 100 batches (a UE uploading after an outage) is stepped at once,
    one batch per step, down to the last batch below the threshold."""
    import asyncio

    from radarmap.service.core import MappingCore
    from radarmap.service.validation import validate_batch

    core = MappingCore(
        ServiceConfig(backend="vectorized", batch_linger_ms=60_000, batch_min_devices=64), None
    )

    def batch(device_id: str, seq: int):
        s = scans[seq % len(scans)]
        return validate_batch(make_batch(device_id, seq, s.ue_xy, s.detections))

    async def main() -> None:
        core.start()
        lone = core.accept(batch("lone", 1), want_future=True).future
        await asyncio.sleep(0.3)
        assert not lone.done()  # lingering: one batch waits, fewer than 64
        backlog = [core.accept(batch("ue", seq), want_future=True).future for seq in range(1, 101)]
        done, _ = await asyncio.wait(backlog[:37], timeout=30)
        assert len(done) == 37  # stepped while 64 or more waited
        assert core.devices["ue"].filter.steps >= 37
        await core.drain_and_stop()  # the drain ends the linger: everything is applied
        assert lone.result() is True and all(f.result() is True for f in backlog)
        assert core.devices["ue"].filter.steps == 100

    asyncio.run(main())


def test_the_step_loop_compacts_idle_devices(scans, monkeypatch):
    """The running step loop compacts a device that stopped sending (through quiesced, while
    another device keeps stepping) and the device's map is unchanged by it."""
    import asyncio

    from radarmap.service import core as service_core
    from radarmap.service.core import MappingCore
    from radarmap.service.validation import validate_batch

    monkeypatch.setattr(service_core, "IDLE_COMPACT_S", 0.05)
    core = MappingCore(ServiceConfig(backend="vectorized", batch_linger_ms=0), None)

    async def push(device_id: str, seq: int) -> None:
        s = scans[seq % len(scans)]
        vb = validate_batch(make_batch(device_id, seq, s.ue_xy, s.detections))
        assert await core.accept(vb, want_future=True).future is True

    async def main() -> None:
        core.start()
        for seq in range(1, 4):
            await asyncio.gather(push("idle", seq), push("busy", seq))
        idle = core.devices["idle"]
        assert idle.filter.mixture.weights.base is not None
        shown = idle.snapshot.xy.copy()
        for seq in range(4, 40):
            await push("busy", seq)
            await asyncio.sleep(0.01)
            if idle.filter.mixture.weights.base is None:
                break
        assert idle.filter.mixture.weights.base is None and idle.snapshot.xy.base is None
        assert idle.online._counters.base is None
        np.testing.assert_array_equal(idle.snapshot.xy, shown)
        assert core.devices["busy"].filter.steps == seq
        await core.drain_and_stop()

    asyncio.run(main())


def test_idle_compaction_runs_in_slices(scans, monkeypatch):
    """Many devices going idle at once are compacted COMPACT_SLICE_DEVICES per call, the next
    slice COMPACT_SLICE_GAP_S later, so the step loop steps between the slices; every one ends
    with arrays of its own."""
    from radarmap.service import core as service_core
    from radarmap.service.core import MappingCore
    from radarmap.service.validation import validate_batch

    monkeypatch.setattr(service_core, "COMPACT_SLICE_DEVICES", 2)
    core = MappingCore(ServiceConfig(backend="vectorized"), None)
    names = [f"idle-{k}" for k in range(5)]
    for seq in (1, 2):
        for name in names:
            s = scans[seq]
            core.accept(validate_batch(make_batch(name, seq, s.ue_xy, s.detections)))
        core._apply(core._take())
    for name in names:
        core.devices[name].stepped_at -= 2 * service_core.IDLE_COMPACT_S
    counts = [core._compact_idle()]
    assert core._next_compact <= time.monotonic() + service_core.COMPACT_SLICE_GAP_S
    while counts[-1]:
        counts.append(core._compact_idle())
    assert counts == [2, 2, 1, 0]
    assert core._next_compact > time.monotonic() + service_core.COMPACT_SLICE_GAP_S
    assert all(core.devices[n].filter.mixture.weights.base is None for n in names)


def test_parallel_step_chunks_equal_stepping_each_device_alone(scans):
    """A step of 80 devices runs in chunks on two threads (MIN_CHUNK_DEVICES = 32); every
    device's filter, online map and history equal those of the device stepped on its own."""
    from radarmap.filter import NumpyBatchStepper, step_batch
    from radarmap.filter.config import preset_config
    from radarmap.filter.vectorized import VectorizedBatchStepper
    from radarmap.service.core import MIN_CHUNK_DEVICES, Device, MappingCore, record_steps
    from radarmap.service.validation import validate_batch

    config = preset_config("paper")
    n_devices, n_steps = 80, 12
    assert n_devices >= 2 * MIN_CHUNK_DEVICES
    core = MappingCore(
        ServiceConfig(backend="vectorized", step_threads=2),
        lambda c: VectorizedBatchStepper(c),
        config,
    )
    chunked = [Device(f"d{i}", config, 100, False) for i in range(n_devices)]
    alone = [Device(f"d{i}", config, 100, False) for i in range(n_devices)]
    stepper = NumpyBatchStepper(config)
    try:
        for k in range(n_steps):
            work = []
            for i, (dc, da) in enumerate(zip(chunked, alone, strict=True)):
                s = scans[(7 * i + k) % len(scans)]
                vb = validate_batch(make_batch(dc.device_id, k + 1, s.ue_xy, s.detections))
                work.append((dc, vb, None))
                result = step_batch(stepper, [da.filter], vb.ue_xy[None], [vb.detections])
                record_steps([(da, vb)], result, 0)
            calls = core.stats.stepper_calls
            core._apply(work)
            assert core.stats.stepper_calls - calls == 2  # two chunks of 40
    finally:
        core._executor.shutdown()
        core._chunk_pool.shutdown()
    assert core.stats.applied == n_devices * n_steps
    for dc, da in zip(chunked, alone, strict=True):
        assert dc.filter.steps == da.filter.steps == n_steps
        np.testing.assert_allclose(dc.filter.mixture.weights, da.filter.mixture.weights, rtol=1e-9)
        np.testing.assert_allclose(dc.filter.mixture.means, da.filter.mixture.means, rtol=1e-9)
        sc, sa = dc.snapshot, da.snapshot
        assert sc.birth_ids.tolist() == sa.birth_ids.tolist()
        assert sc.types.tolist() == sa.types.tolist()
        np.testing.assert_allclose(sc.xy, sa.xy, rtol=1e-9, atol=1e-12)
        for rc, ra in zip(refs_to_rows(dc.history), refs_to_rows(da.history), strict=True):
            ec, ea = LandmarkEstimates(*rc), LandmarkEstimates(*ra)
            assert ec.birth_ids.tolist() == ea.birth_ids.tolist()
            np.testing.assert_allclose(ec.weights, ea.weights, rtol=1e-9)
        oc, oa = dc.online.to_arrays(), da.online.to_arrays()
        for name in oc:
            np.testing.assert_allclose(oc[name], oa[name], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(("pipeline", "min_devices"), [(True, 1), (False, 1), (True, 64)])
def test_pipelined_step_loop_keeps_order_and_quiesced_sees_whole_steps(
    scans, pipeline, min_devices
):
    """The step thread filters step k + 1 while the record thread records step k (with
    ``pipeline_steps``, for steps of at least ``batch_min_devices`` devices; otherwise one
    step at a time). Every device ends with the map of stepping its batches in seq order, and
    a function run through ``quiesced`` always sees each device's filter and recorded
    snapshot at the same step (a capture on the step thread alone would see the filter one
    step ahead)."""
    import asyncio

    from radarmap.filter import NumpyBatchStepper, step_batch
    from radarmap.filter.config import preset_config
    from radarmap.service.core import Device, MappingCore, record_steps
    from radarmap.service.validation import validate_batch

    config = preset_config("paper")
    n_devices, n_steps = 6, 20
    service_config = ServiceConfig(
        backend="numpy", batch_linger_ms=0, batch_min_devices=min_devices, pipeline_steps=pipeline
    )
    core = MappingCore(service_config, None, config)
    # the record stage is slowed so that it lags the step stage: the pipeline is exercised
    spans: dict[str, list[tuple[float, float]]] = {"step": [], "record": []}

    def timed(name: str, stage):
        def run(arg):
            t0 = time.monotonic()
            try:
                return stage(arg)
            finally:
                spans[name].append((t0, time.monotonic()))

        return run

    record = core._record
    core._record = timed("record", lambda stepped: (time.sleep(0.01), record(stepped))[1])
    core._step = timed("step", core._step)
    ids = [f"p{i}" for i in range(n_devices)]

    def batches(i: int) -> list:
        return [
            validate_batch(make_batch(ids[i], k + 1, s.ue_xy, s.detections))
            for k, s in enumerate(scans[i : i + n_steps])
        ]

    async def main() -> list[tuple[int, int]]:
        core.start()
        seen: list[tuple[int, int]] = []
        futures = []
        for k in range(0, n_steps, 2):  # two batches per device: two steps back to back
            for i in range(n_devices):
                for vb in batches(i)[k : k + 2]:
                    futures.append(core.accept(vb, want_future=True).future)
            await asyncio.sleep(0.003)
            seen += await core.quiesced(
                lambda: [(d.filter.steps, d.snapshot.steps) for d in core.devices.values()]
            )
        await asyncio.gather(*futures)
        await core.drain_and_stop()
        return seen

    seen = asyncio.run(main())
    assert core.stats.applied == n_devices * n_steps
    overlapped = any(r0 < s1 and s0 < r1 for s0, s1 in spans["step"] for r0, r1 in spans["record"])
    assert overlapped == (pipeline and n_devices >= min_devices)
    assert seen and all(f == s for f, s in seen), "a capture saw a step not yet recorded"
    assert any(0 < f < n_steps for f, _ in seen)  # captured mid-run, not only at the ends
    stepper = NumpyBatchStepper(config)
    for i in range(n_devices):
        alone = Device(ids[i], config, 100, False)
        for vb in batches(i):
            result = step_batch(stepper, [alone.filter], vb.ue_xy[None], [vb.detections])
            record_steps([(alone, vb)], result, 0)
        device = core.devices[ids[i]]
        assert device.filter.steps == n_steps
        np.testing.assert_allclose(device.filter.mixture.means, alone.filter.mixture.means)
        assert device.snapshot.birth_ids.tolist() == alone.snapshot.birth_ids.tolist()
        assert [r[0] for r in device.history] == [r[0] for r in alone.history]  # steps


def test_the_step_loop_lingers_only_while_too_few_devices_are_ready(scans):
    """batch_linger_ms bounds the wait for more devices: a step starts as soon as
    batch_min_devices are ready (here long before the 60-s linger ends: the third device
    arrives while the loop lingers), and with fewer it waits for the linger."""
    import asyncio

    from radarmap.filter.config import preset_config
    from radarmap.service.core import MappingCore
    from radarmap.service.validation import validate_batch

    def applied_after(n_early: int, n_late: int, linger_ms: float) -> float:
        cfg = ServiceConfig(backend="numpy", batch_linger_ms=linger_ms, batch_min_devices=3)
        core = MappingCore(cfg, None, preset_config("paper"))
        s = scans[0]
        batches = [validate_batch(make_batch(f"l{i}", 1, s.ue_xy, s.detections))
                   for i in range(n_early + n_late)]  # fmt: skip

        async def main() -> float:
            core.start()
            t0 = time.monotonic()
            futures = [core.accept(b, want_future=True).future for b in batches[:n_early]]
            await asyncio.sleep(0.2)
            futures += [core.accept(b, want_future=True).future for b in batches[n_early:]]
            await asyncio.wait_for(asyncio.gather(*futures), 30)
            waited = time.monotonic() - t0
            await core.drain_and_stop()
            return waited

        waited = asyncio.run(main())
        assert core.stats.applied == n_early + n_late and core.stats.stepper_calls == 1
        return waited

    assert applied_after(2, 1, linger_ms=60_000) < 30  # did not wait out the linger
    assert applied_after(2, 0, linger_ms=600) >= 0.6  # fewer than the minimum: lingered


def test_a_failing_stepper_fails_its_batches_and_the_loop_goes_on(scans):
    """A stepper that raises (a bug) fails the futures of the batches it was given; the step
    loop survives and applies the next ones."""
    import asyncio

    from radarmap.filter import NumpyBatchStepper
    from radarmap.filter.config import preset_config
    from radarmap.service.core import MappingCore
    from radarmap.service.validation import validate_batch

    class FailsOnRange:
        """The numpy stepper, raising when a detection has range 7.77 m."""

        def __init__(self, config):
            self.inner = NumpyBatchStepper(config)

        def step(self, states, ue_xy, detections):
            if any(np.any(d[:, 0] == 7.77) for d in detections):
                raise ValueError("stepper bug")
            return self.inner.step(states, ue_xy, detections)

    config = preset_config("paper")
    core = MappingCore(ServiceConfig(backend="numpy", batch_linger_ms=0), FailsOnRange, config)
    good = scans[0]

    async def main() -> None:
        core.start()
        bad = core.accept(
            validate_batch(make_batch("bad", 1, good.ue_xy, [(7.77, 0.1)])), want_future=True
        )
        with pytest.raises(RuntimeError, match="filter step failed"):
            await bad.future
        ok = core.accept(
            validate_batch(make_batch("good", 1, good.ue_xy, good.detections)), want_future=True
        )
        assert await ok.future is True
        await core.drain_and_stop()

    asyncio.run(main())
    assert core.stats.applied == 1
    assert core.devices["good"].snapshot.steps == 1 and core.devices["bad"].snapshot.steps == 0


# -- back-pressure ---------------------------------------------------------------------------


FILTER_GATE = threading.Event()  # held_filter_service's filter steps wait for it


@contextlib.contextmanager
def held_filter_service(**settings):
    """A service whose filter steps wait for FILTER_GATE, with max_pending_total = 8."""
    from radarmap.filter.config import preset_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_listen=[endpoint],
        backend="numpy",
        max_pending_total=8,
        batch_linger_ms=0,
        batch_min_devices=1,
        **settings,
    )
    stepper = functools.partial(GatedStepper, gate=FILTER_GATE, timeout_s=30.0)
    svc = ServiceThread(cfg, stepper, preset_config("paper"))
    FILTER_GATE.set()  # the start-up's warm-up steps pass
    svc.start()
    FILTER_GATE.clear()
    svc.endpoint = endpoint
    try:
        yield svc
    finally:
        FILTER_GATE.set()
        svc.stop()


@pytest.fixture()
def gated_service():
    with held_filter_service() as svc:
        yield svc


def test_zenoh_reception_pauses_at_max_pending_total_and_loses_nothing(gated_service):
    """While the filter is held, the rx thread takes no more samples than max_pending_total
    leaves room for (the rest wait in Zenoh); once it runs again, every sample is applied."""
    core = gated_service.core
    with UePublisher("bp-zen", connect=[gated_service.endpoint]) as pub:
        time.sleep(0.5)
        for k in range(40):
            pub.publish_scan((60.0, 36.0), [(2.0 + 0.01 * k, 1.5)])
        # one batch is in the held step, max_pending_total = 8 wait: the 31 others stay in Zenoh
        wait_for(lambda: core.stats.zenoh_received == 9, what="9 samples taken")
        time.sleep(0.3)
        assert core.stats.zenoh_received == 9 and core.pending_total == 8
        assert core.stats_proto().backpressure_seconds > 0.2
        FILTER_GATE.set()
        wait_for(lambda: core.stats.applied == 40, what="all 40 samples applied")
    device = core.devices["bp-zen"]
    assert device.snapshot.steps == 40 and device.last_accepted == 40
    assert core.stats.zenoh_dropped == {} and core.pending_total == 0


def test_zenoh_hold_is_bounded_then_samples_are_dropped_and_counted_until_there_is_room():
    """Past zenoh_max_pause_ms without room the rx thread stops holding the publishers (Zenoh
    would close their links): what arrives while the service is still backlogged is dropped
    with the reason "backlog"; once there is room again, samples are taken as before."""
    with held_filter_service(zenoh_max_pause_ms=300) as svc:
        core = svc.core
        with UePublisher("bp-shed", connect=[svc.endpoint]) as pub:
            time.sleep(0.5)
            for k in range(40):
                pub.publish_scan((60.0, 36.0), [(2.0 + 0.01 * k, 1.5)])
            wait_for(lambda: core.stats.zenoh_dropped.get("backlog") == 31, what="31 shed")
            FILTER_GATE.set()
            wait_for(lambda: core.stats.applied == 9, what="the 9 taken applied")
            wait_for(lambda: not core.backlogged, what="room again")
            for k in range(5):
                pub.publish_scan((60.0, 36.0), [(3.0 + 0.01 * k, 1.5)])
            wait_for(lambda: core.stats.applied == 14, what="5 more applied")
        assert core.stats.zenoh_received == 45 and core.stats.zenoh_dropped == {"backlog": 31}
        assert core.devices["bp-shed"].last_accepted == 45


def test_grpc_pushes_wait_at_max_pending_total_and_a_late_one_is_not_accepted(gated_service):
    """Backlogged: a push waits for room and, past its deadline, ends DEADLINE_EXCEEDED having
    changed nothing; a stream is not read further until there is room; nothing is lost."""
    core = gated_service.core
    with RadarmapClient(gated_service.target, timeout_s=20) as client:
        for seq in range(1, 10):  # one in the held step, 8 waiting
            client.push(batch("bp-a", seq))
        assert core.pending_total == 8 and core.backlogged
        code, _ = code_of(lambda: client.push(batch("bp-b", 1), timeout_s=0.5))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "bp-b" not in core.devices and core.stats.accepted == 9
        streamed: list = []
        sender = threading.Thread(
            target=lambda: streamed.append(
                client.stream([batch("bp-c", s) for s in range(1, 6)], per_message=1)
            )
        )
        sender.start()
        time.sleep(0.5)
        assert not streamed and "bp-c" not in core.devices  # waiting for room, not accepted
        FILTER_GATE.set()
        sender.join(20)
        assert streamed and streamed[0].accepted == 5
        again = client.push(batch("bp-b", 1))
        assert not again.duplicate and again.device_created
        wait_for(lambda: core.stats.applied == 15, what="all 15 batches applied")
    steps = {d: core.devices[d].snapshot.steps for d in ("bp-a", "bp-b", "bp-c")}
    assert steps == {"bp-a": 9, "bp-b": 1, "bp-c": 5}
    assert core.stats_proto().backpressure_seconds > 0.5 and not core.backlogged


def test_config_checks_the_back_pressure_settings():
    with pytest.raises(ValueError, match="max_pending_total"):
        ServiceConfig(max_pending_total=0).validate()
    with pytest.raises(ValueError, match="zenoh_max_pause_ms"):
        ServiceConfig(zenoh_max_pause_ms=float("nan")).validate()
