"""Property-based fuzzing (hypothesis) of input validation, the Zenoh decode path and a live
in-process service.

``RADARMAP_FUZZ_EXAMPLES`` sets the examples per entry point (default 300, which keeps this
file well under a minute); the number of cases each entry point tried is printed at the end
(``pytest -s``).
"""

from __future__ import annotations

import math
import os
import re
from collections import Counter
from dataclasses import dataclass

import grpc
import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from radarmap.service.config import ServiceConfig
from radarmap.service.server import ServiceThread
from radarmap.service.validation import (
    BULK_MIN,
    ValidationError,
    parse_and_validate,
    parse_and_validate_many,
    phd_config_from_proto,
    validate_batch,
)
from radarmap.service.zenoh_bridge import ZenohBridge
from radarmap_client import make_batch
from radarmap_client.v1 import mapping_service_pb2 as pb
from radarmap_client.v1 import mapping_service_pb2_grpc as pb_grpc
from radarmap_client.v1 import types_pb2

pytestmark = pytest.mark.timeout(1800)

EXAMPLES = int(os.environ.get("RADARMAP_FUZZ_EXAMPLES", "300"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    # CI explores a fixed sequence of cases (a pass there is reproducible); elsewhere each
    # run draws new ones, so local runs keep searching
    derandomize=os.environ.get("CI") == "true",
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
# equivalence checks of internal fast paths (not entry points): a tenth of the examples
FUZZ_EQUIVALENCE = settings(FUZZ, max_examples=max(EXAMPLES // 10, 100))
MAX_DETECTIONS = 8
ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
CASES: Counter[str] = Counter()


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    for name, n in sorted(CASES.items()):
        print(f"\nfuzz cases tried: {name}: {n}")


# -- strategies ----------------------------------------------------------------------------------

any_float = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [0.0, -0.0, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf]
)
good_ids = st.from_regex(ID_RE, fullmatch=True)
any_ids = good_ids | st.text(max_size=80) | st.sampled_from(["", "-x", "a/b", "é", "a" * 65])
u64 = st.integers(0, 2**64 - 1)


@st.composite
def chaos_batches(draw) -> types_pb2.DetectionBatch:
    """A DetectionBatch with every field drawn from anything its type can hold."""
    b = types_pb2.DetectionBatch(device_id=draw(any_ids), seq=draw(u64))
    if draw(st.booleans()):
        b.timestamp.seconds = draw(st.integers(-(2**63), 2**63 - 1))
        b.timestamp.nanos = draw(st.integers(-(2**31), 2**31 - 1))
    if draw(st.booleans()):
        b.ue_pose.SetInParent()
        if draw(st.booleans()):
            b.ue_pose.position.x_m = draw(any_float)
            b.ue_pose.position.y_m = draw(any_float)
    for _ in range(draw(st.integers(0, MAX_DETECTIONS + 3))):
        d = b.detections.add(range_m=draw(any_float), azimuth_rad=draw(any_float))
        if draw(st.booleans()):
            c = d.covariance
            c.m00, c.m01, c.m10, c.m11 = (draw(any_float) for _ in range(4))
    return b


finite = st.floats(-1e6, 1e6, allow_nan=False)
positive = st.floats(1e-6, 1e6, allow_nan=False)


@st.composite
def labelled_batches(draw, device_id=None) -> tuple[types_pb2.DetectionBatch, str | None]:
    """A batch and the field path of its one defect (None: valid)."""
    defect = draw(
        st.sampled_from(
            [None] * 6
            + ["device_id", "ue_pose.position", "x_m", "range_m", "azimuth_rad", "nanos"]
            + ["covariance", "detections"]
        )
    )
    n = draw(st.integers(1 if defect in ("range_m", "azimuth_rad", "covariance") else 0, 6))
    dets = [(draw(positive), draw(finite)) for _ in range(n)]
    ident = device_id if device_id is not None else draw(good_ids)
    if defect == "device_id":
        ident = draw(st.sampled_from(["", "-lead", "has space", "x" * 65, "slash/id"]))
    b = make_batch(
        ident, draw(u64), (draw(finite), draw(finite)), dets, draw(st.integers(0, 2**62))
    )
    for d in b.detections:
        if draw(st.booleans()):
            a, c = draw(st.floats(1e-3, 1e3)), draw(st.floats(1e-3, 1e3))
            off = draw(st.floats(-0.5, 0.5)) * math.sqrt(a * c)
            d.covariance.m00, d.covariance.m01, d.covariance.m10, d.covariance.m11 = a, off, off, c
    k = draw(st.integers(0, max(n - 1, 0)))
    bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    if defect == "ue_pose.position":
        b.ClearField("ue_pose")
    elif defect == "x_m":
        b.ue_pose.position.x_m = bad
    elif defect == "range_m":
        b.detections[k].range_m = draw(st.sampled_from([0.0, -1.0, -1e300, bad]))
    elif defect == "azimuth_rad":
        b.detections[k].azimuth_rad = bad
    elif defect == "nanos":
        b.timestamp.nanos = draw(st.sampled_from([-1, 1_000_000_000, 2**31 - 1]))
    elif defect == "covariance":
        cov = b.detections[k].covariance
        kind = draw(st.sampled_from(["asym", "neg", "nan"]))
        cov.m00, cov.m11 = (-1.0, 1.0) if kind == "neg" else (1.0, 1.0)
        cov.m01, cov.m10 = (0.1, 0.7) if kind == "asym" else (0.0, 0.0)
        if kind == "nan":
            cov.m11 = math.nan
    elif defect == "detections":
        for _ in range(MAX_DETECTIONS + 1 - n):
            b.detections.add(range_m=1.0, azimuth_rad=0.0)
    return b, defect


def check_outcome(batch: types_pb2.DetectionBatch, valid) -> None:
    """What a passing batch must satisfy."""
    assert ID_RE.fullmatch(valid.device_id)
    assert valid.device_id == batch.device_id and valid.seq == batch.seq
    assert valid.ue_xy.shape == (2,) and np.isfinite(valid.ue_xy).all()
    assert valid.detections.shape == (len(batch.detections), 2) <= (MAX_DETECTIONS, 2)
    assert np.isfinite(valid.detections).all() and (valid.detections[:, 0] > 0).all()


def outcome(fn, *args):
    """("ok", value) or ("invalid", path): any other exception fails the test."""
    try:
        return "ok", fn(*args)
    except ValidationError as exc:
        assert str(exc).startswith(exc.path + ": ")
        return "invalid", exc.path


# -- validation ----------------------------------------------------------------------------------


@FUZZ
@given(chaos_batches())
def test_validate_batch_never_raises_anything_else(batch):
    CASES["validate_batch (chaos)"] += 1
    kind, value = outcome(validate_batch, batch, "batch", MAX_DETECTIONS)
    if kind == "ok":
        check_outcome(batch, value)
    # the Zenoh fast path decides exactly as the general one
    kind2, value2 = outcome(parse_and_validate, batch.SerializeToString(), "batch", MAX_DETECTIONS)
    assert kind2 == kind
    if kind == "ok":
        np.testing.assert_array_equal(value2.detections, value.detections)
        np.testing.assert_array_equal(value2.ue_xy, value.ue_xy)
        assert (value2.timestamp_ns, value2.seq) == (value.timestamp_ns, value.seq)


@FUZZ
@given(labelled_batches())
def test_validate_batch_accepts_valid_and_names_the_defect(case):
    CASES["validate_batch (labelled)"] += 1
    batch, defect = case
    for result in (
        outcome(validate_batch, batch, "batch", MAX_DETECTIONS),
        outcome(parse_and_validate, batch.SerializeToString(), "batch", MAX_DETECTIONS),
    ):
        if defect is None:
            assert result[0] == "ok", result
            check_outcome(batch, result[1])
        else:
            assert result[0] == "invalid" and defect in result[1], (defect, result)


@dataclass
class FakeSample:
    """The two attributes of a zenoh.Sample that the bridge reads."""

    key_expr: str
    payload: FakePayload


@dataclass
class FakePayload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@st.composite
def payloads(draw) -> bytes:
    """Random bytes, or a serialized batch truncated, extended or with bytes flipped."""
    if draw(st.booleans()):
        return draw(st.binary(max_size=400))
    data = bytearray(draw(labelled_batches())[0].SerializeToString())
    for _ in range(draw(st.integers(0, 4))):
        if data:
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
    cut = draw(st.integers(0, len(data)))
    return bytes(data[:cut]) + draw(st.binary(max_size=20))


@pytest.fixture(scope="module")
def bridge():
    return ZenohBridge(None, ServiceConfig(max_detections=MAX_DETECTIONS), None)


def same_outcome(a, b) -> None:
    """Two results of parsing one payload: equal batches, or errors of one type and text."""
    assert type(a) is type(b), (a, b)
    if isinstance(a, Exception):
        assert str(a) == str(b)
        return
    assert (a.device_id, a.seq, a.timestamp_ns) == (b.device_id, b.seq, b.timestamp_ns)
    np.testing.assert_array_equal(a.ue_xy, b.ue_xy)
    np.testing.assert_array_equal(a.detections, b.detections)
    assert a.detections.dtype == b.detections.dtype == np.float64


def one_by_one(payload: bytes):
    try:
        return parse_and_validate(payload, "batch", MAX_DETECTIONS)
    except (DecodeError, ValidationError) as exc:
        return exc


@FUZZ_EQUIVALENCE
@given(st.lists(st.one_of(payloads(), labelled_batches().map(lambda c: c[0].SerializeToString()))))
def test_bulk_decode_equals_one_by_one(bulk):
    """parse_and_validate_many (the Zenoh rx thread's bulk decode) decides every payload of
    a bulk of malformed, invalid and valid ones exactly as parse_and_validate alone."""
    CASES["parse_and_validate_many (bulks)"] += 1
    got = parse_and_validate_many(bulk, "batch", MAX_DETECTIONS)
    assert len(got) == len(bulk)
    for payload, result in zip(bulk, got, strict=True):
        same_outcome(one_by_one(payload), result)


nonzero_finite = st.floats(-1e6, 1e6, allow_nan=False).filter(lambda v: v != 0.0)
bad_nonzero = st.sampled_from([math.nan, math.inf, -math.inf, -1.0, -1e300, -0.0, 1e308])


@st.composite
def canonical_payloads(draw) -> bytes:
    """A serialized batch of 1.. detections without covariances (the canonical records of
    the bulk fast path), mostly valid, with any value at times: a bad range or azimuth, a bad
    header field (0.0 values leave the canonical form, so some take the general path)."""
    n = draw(st.integers(1, MAX_DETECTIONS + 1))

    def value(good: st.SearchStrategy) -> float:  # 0.0 is left off the wire: not canonical
        return draw(good if draw(st.integers(0, 19)) else bad_nonzero)

    dets = [(value(positive), value(nonzero_finite)) for _ in range(n)]
    ident = draw(st.one_of(good_ids, good_ids, good_ids, any_ids))
    pose = (value(nonzero_finite), draw(finite))
    b = make_batch(ident, draw(u64), pose, dets, draw(st.integers(0, 2**62)))
    if draw(st.integers(0, 9)) == 0:
        b.timestamp.nanos = draw(st.sampled_from([-1, 1_000_000_000]))
    return b.SerializeToString()


@FUZZ_EQUIVALENCE
@given(st.lists(canonical_payloads(), min_size=BULK_MIN, max_size=3 * BULK_MIN))
def test_bulk_fast_path_equals_one_by_one(bulk):
    """Bulks of canonical payloads (the bulk fast path) with bad values and headers among
    them: every payload decided as by parse_and_validate alone."""
    CASES["parse_and_validate_many (canonical bulks)"] += 1
    got = parse_and_validate_many(bulk, "batch", MAX_DETECTIONS)
    for payload, result in zip(bulk, got, strict=True):
        same_outcome(one_by_one(payload), result)


def test_bulk_fast_path_is_taken():
    """A bulk of valid canonical payloads is read in one pass: the batches' detections are
    rows of one array (one copy for the bulk)."""
    bulk = [
        make_batch(f"ue{i}", i + 1, (1.0, 2.0), [(2.0 + i, 0.5), (3.0, -0.5)]).SerializeToString()
        for i in range(BULK_MIN)
    ]
    got = parse_and_validate_many(bulk, "batch", MAX_DETECTIONS)
    assert len({id(r.detections.base) for r in got}) == 1 and got[0].detections.base is not None
    for payload, result in zip(bulk, got, strict=True):
        same_outcome(one_by_one(payload), result)
    assert parse_and_validate_many(bulk[:-1], "batch", MAX_DETECTIONS)[0].detections.base is None


@FUZZ
@given(st.lists(st.tuples(payloads(), any_ids), min_size=1, max_size=3))
def test_zenoh_decode_drops_malformed_samples(bridge, samples):
    CASES["zenoh _decode_many (samples)"] += len(samples)
    items = bridge._decode_many(
        [FakeSample(f"radarmap/v1/ue/{key_id}/detections", FakePayload(p)) for p, key_id in samples]
    )
    assert len(items) == len(samples)
    for item, (_, key_id) in zip(items, samples, strict=True):
        assert item[0] in ("ok", "drop")
        if item[0] == "ok":
            assert item[1].device_id == key_id
            assert np.isfinite(item[1].detections).all()
        else:
            assert item[1] in ("decode", "invalid", "key_mismatch")


config_fields = st.fixed_dictionaries(
    {},
    optional={
        "clutter_intensity": any_float,
        "detection_probability": any_float,
        "survival_probability": any_float,
        "birth_weight": any_float,
        "prune_threshold": any_float,
        "merge_threshold": any_float,
        "max_components": st.integers(0, 2**32 - 1),
        "gate_threshold": any_float,
        "extraction_threshold": any_float,
        "min_track_samples": st.integers(0, 2**32 - 1),
        "scatterer_weight_ratio": any_float,
        "reflector_jacobian": st.integers(0, 5),
    },
)


@FUZZ
@given(config_fields, st.none() | st.tuples(any_float, any_float, any_float, any_float))
def test_filter_config_validation(fields, cov):
    CASES["phd_config_from_proto"] += 1
    config = types_pb2.FilterConfig(**fields)
    if cov is not None:
        m = config.measurement_cov
        m.m00, m.m01, m.m10, m.m11 = cov
    kind, value = outcome(phd_config_from_proto, config)
    if kind == "ok":
        assert 0 < value.detection_probability <= 1 and value.max_components >= 1
        assert np.isfinite(value.measurement_cov).all()


# -- a live service ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live():
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_mode="off",
        max_detections=MAX_DETECTIONS,
        batch_linger_ms=0,
        log_level="ERROR",
        log_json=False,
    )
    with ServiceThread(cfg) as svc, grpc.insecure_channel(svc.target) as channel:
        stub = pb_grpc.MappingServiceStub(channel)
        for seq in range(1, 6):  # a bystander whose map no fuzzed request may change
            request = pb.PushBatchRequest(
                batch=make_batch("bystander", seq, (1.0, seq), [(2.0, 0.3), (3.0, -1.0)]),
                wait_for_step=True,
            )
            stub.PushBatch(request, timeout=10)
        yield svc, stub, bystander_map(stub)


def bystander_map(stub) -> bytes:
    reply = stub.GetMap(pb.GetMapRequest(device_id="bystander"), timeout=10)
    return reply.map.SerializeToString(deterministic=True)


TUNED = types_pb2.FilterConfig(gate_threshold=13.8155)
BAD_CONFIG = types_pb2.FilterConfig(detection_probability=2.0)

ops = st.one_of(
    st.tuples(
        st.just("create"),
        st.integers(0, 2),
        st.sampled_from(["default", "tuned", "bad"]),
        st.booleans(),
    ),
    st.tuples(
        st.just("push"),
        st.integers(0, 2),
        st.integers(0, 6),
        st.booleans(),
        labelled_batches(device_id=""),
    ),
    st.tuples(
        st.just("stream"),
        st.integers(0, 2),
        st.lists(st.tuples(st.integers(0, 6), labelled_batches(device_id="")), max_size=4),
    ),
    st.tuples(st.just("get"), st.integers(0, 3), st.sampled_from([0, 1, 2])),
    st.tuples(st.just("delete"), st.integers(0, 3)),
    st.tuples(st.just("list")),
    st.tuples(st.just("bad_id"), any_ids),
)


class Model:
    """What the service should hold for the devices of one example."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.devices: dict[str, tuple[str, int | None, set[int]]] = {}  # config, last, seqs

    def name(self, i: int) -> str:
        return f"{self.prefix}-{i}"

    def batch_code(self, name: str, seq: int, defect: str | None) -> tuple[grpc.StatusCode, bool]:
        """The expected code of one batch, and whether it is accepted (the model updated)."""
        if defect is not None:
            return grpc.StatusCode.INVALID_ARGUMENT, False
        config, last, seen = self.devices.get(name, ("default", None, set()))
        if last is not None and seq <= last:
            ok = seq in seen
            return (grpc.StatusCode.OK if ok else grpc.StatusCode.FAILED_PRECONDITION), False
        self.devices[name] = (config, seq, seen | {seq})
        return grpc.StatusCode.OK, True


def code_of(fn) -> grpc.StatusCode:
    try:
        fn()
    except grpc.RpcError as exc:
        return exc.code()
    return grpc.StatusCode.OK


EXAMPLE = Counter()


@FUZZ
@given(st.lists(ops, min_size=1, max_size=8))
def test_random_api_sequences(live, sequence):
    CASES["live API sequences"] += 1
    _, stub, before = live
    EXAMPLE["n"] += 1
    model = Model(f"fz{EXAMPLE['n']}")
    for op in sequence:
        CASES["live API calls"] += 1
        kind = op[0]
        if kind == "create":
            _, i, which, replace = op
            name = model.name(i)
            config = {"default": None, "tuned": TUNED, "bad": BAD_CONFIG}[which]
            request = pb.CreateDeviceRequest(device_id=name, replace=replace, config=config)
            code = code_of(lambda r=request: stub.CreateDevice(r, timeout=10))
            old = model.devices.get(name)
            if which == "bad":
                want = grpc.StatusCode.INVALID_ARGUMENT
            elif old is not None and old[0] != which and not replace:
                want = grpc.StatusCode.ALREADY_EXISTS
            else:
                want = grpc.StatusCode.OK
                if old is None or replace:
                    model.devices[name] = (which, None, set())
            assert code == want, (op, code)
        elif kind == "push":
            _, i, seq, wait, (batch, defect) = op
            name = model.name(i)
            if defect != "device_id":
                batch.device_id = name
            batch.seq = seq
            want, _ = model.batch_code(name, seq, defect)
            request = pb.PushBatchRequest(batch=batch, wait_for_step=wait)
            assert code_of(lambda r=request: stub.PushBatch(r, timeout=10)) == want, op
        elif kind == "stream":
            _, i, items = op
            name, batches, want = model.name(i), [], grpc.StatusCode.OK
            for seq, (batch, defect) in items:
                if defect != "device_id":
                    batch.device_id = name
                batch.seq = seq
                batches.append(batch)
                want, _ = model.batch_code(name, seq, defect)
                if want != grpc.StatusCode.OK:
                    break
            request = pb.StreamBatchesRequest(batches=batches)
            code = code_of(lambda r=request: stub.StreamBatches(iter([r]), timeout=10))
            assert code == want, op
        elif kind == "get":
            _, i, view = op
            name = model.name(i)
            want = grpc.StatusCode.OK if name in model.devices else grpc.StatusCode.NOT_FOUND
            request = pb.GetMapRequest(device_id=name, view=view)
            assert code_of(lambda r=request: stub.GetMap(r, timeout=10)) == want, op
        elif kind == "delete":
            name = model.name(op[1])
            want = grpc.StatusCode.OK if name in model.devices else grpc.StatusCode.NOT_FOUND
            request = pb.DeleteDeviceRequest(device_id=name)
            assert code_of(lambda r=request: stub.DeleteDevice(r, timeout=10)) == want, op
            model.devices.pop(name, None)
        elif kind == "list":
            names = {d.device_id for d in stub.ListDevices(pb.ListDevicesRequest()).devices}
            assert "bystander" in names
            assert {n for n in names if n.startswith(model.prefix + "-")} == set(model.devices)
        else:  # an id that is no device here (or not even valid): nothing may change
            ident = op[1]
            if ident == "bystander" or ident.startswith("fz"):
                continue
            get = pb.GetMapRequest(device_id=ident)
            delete = pb.DeleteDeviceRequest(device_id=ident)
            for method, request in ((stub.GetMap, get), (stub.DeleteDevice, delete)):
                code = code_of(lambda m=method, r=request: m(r, timeout=10))
                assert code == grpc.StatusCode.NOT_FOUND, op
            create = pb.CreateDeviceRequest(device_id=ident)
            code = code_of(lambda r=create: stub.CreateDevice(r, timeout=10))
            valid = bool(ID_RE.fullmatch(ident))
            assert code in ((grpc.StatusCode.OK,) if valid else (grpc.StatusCode.INVALID_ARGUMENT,))
            if valid:
                stub.DeleteDevice(pb.DeleteDeviceRequest(device_id=ident), timeout=10)
    assert bystander_map(stub) == before
    stats = stub.GetServiceStats(pb.GetServiceStatsRequest(), timeout=10).stats
    assert stats.backend and stats.devices >= 1  # still up and answering
    for name in model.devices:  # keep the device table small between examples
        stub.DeleteDevice(pb.DeleteDeviceRequest(device_id=name), timeout=10)


def test_huge_finite_detections_whose_sum_overflows_are_valid():
    """Found by the fuzzer: finite values whose sum overflows to inf took the slow path and
    crashed instead of passing."""
    batch = make_batch("d0", 1, (0.0, 0.0), [(7.976931348623158e307, 0.0), (1.0, 1e308)])
    valid = validate_batch(batch, "batch", 1024)
    assert valid.detections.shape == (2, 2)
