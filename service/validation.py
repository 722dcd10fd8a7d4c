"""Validation of incoming messages into plain numpy data.

Every error is a :class:`ValidationError` whose message starts with the offending field's
path, e.g. ``batch.detections[3].range_m: must be > 0``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from google.protobuf.message import DecodeError

from radarmap.filter import PhdConfig
from radarmap_client.v1 import types_pb2

DEVICE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_JACOBIAN = {
    types_pb2.REFLECTOR_JACOBIAN_UNSPECIFIED: "exact",
    types_pb2.REFLECTOR_JACOBIAN_EXACT: "exact",
    types_pb2.REFLECTOR_JACOBIAN_PAPER: "paper",
}


class ValidationError(ValueError):
    """An invalid field; ``str()`` is ``"path: reason"``."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


@dataclass(slots=True)
class ValidBatch:
    """A validated DetectionBatch."""

    device_id: str
    seq: int
    ue_xy: np.ndarray  # (2,) float64
    detections: np.ndarray  # (M, 2) float64 [range_m, azimuth_rad]
    timestamp_ns: int  # device clock, 0 when unset
    received_ns: int = 0  # service clock (time.time_ns) at acceptance


def check_device_id(device_id: str, path: str = "device_id") -> str:
    """The id if it matches ``^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$``."""
    if not DEVICE_ID_RE.fullmatch(device_id):
        raise ValidationError(path, f"must match {DEVICE_ID_RE.pattern} (got {device_id[:80]!r})")
    return device_id


def _finite(value: float, path: str) -> float:
    if not math.isfinite(value):
        raise ValidationError(path, f"must be a finite number, got {value!r}")
    return value


def check_spd(m: types_pb2.Matrix2, path: str) -> np.ndarray:
    """A finite, symmetric, positive definite 2x2 matrix as an array."""
    m00, m01, m10, m11 = float(m.m00), float(m.m01), float(m.m10), float(m.m11)
    if not all(math.isfinite(v) for v in (m00, m01, m10, m11)):
        raise ValidationError(path, "entries must be finite")
    # Python floats: overflow of extreme entries gives inf/nan quietly, and fails the tests
    if abs(m01 - m10) > 1e-9 * max(1.0, abs(m01), abs(m10)):
        raise ValidationError(path, "must be symmetric (m01 == m10)")
    if not (m00 > 0.0 and m00 * m11 - m01 * m10 > 0.0):
        raise ValidationError(path, "must be positive definite")
    return np.array([[m00, m01], [m10, m11]], dtype=np.float64)


def _detections_array(dets, path: str) -> np.ndarray:
    """The (M, 2) [range_m, azimuth_rad] array of parsed Detection messages (checked)."""
    n = len(dets)
    if not n:
        return np.zeros((0, 2))
    z = np.fromiter(
        (v for d in dets for v in (d.range_m, d.azimuth_rad)), dtype=np.float64, count=2 * n
    ).reshape(n, 2)
    _check_detections(z, path)
    for i, d in enumerate(dets):
        if d.HasField("covariance"):
            check_spd(d.covariance, f"{path}.detections[{i}].covariance")
    return z


def _check_detections(z: np.ndarray, path: str) -> None:
    """Vectorised checks of (M, 2) detections: finite, range > 0 (the first bad one named)."""
    # fast screen: the largest magnitude is finite only when every entry is (max propagates
    # NaN; abs and max cannot overflow, so no errstate is needed); ufunc.reduce is min()/max()
    # without their Python wrappers
    if math.isfinite(np.maximum.reduce(np.abs(z), axis=None)) and np.minimum.reduce(z[:, 0]) > 0:
        return
    ok = z[:, 0] > 0.0
    finite = np.isfinite(z)
    if not finite.all():
        i, j = np.argwhere(~finite)[0]
        name = "range_m" if j == 0 else "azimuth_rad"
        raise ValidationError(f"{path}.detections[{i}].{name}", "must be a finite number")
    i = int(np.flatnonzero(~ok)[0])
    raise ValidationError(f"{path}.detections[{i}].range_m", "must be > 0")


def _header_checks(batch: types_pb2.DetectionBatch, path: str) -> tuple[str, np.ndarray, int]:
    """The device id, UE position and timestamp (ns, 0 when unset) of a batch, checked. The
    field paths of the errors are only formatted for an error (per batch they cost more than
    the checks)."""
    device_id = batch.device_id
    if not DEVICE_ID_RE.fullmatch(device_id):
        check_device_id(device_id, f"{path}.device_id")
    if not batch.HasField("ue_pose") or not batch.ue_pose.HasField("position"):
        raise ValidationError(f"{path}.ue_pose.position", "required")
    pos = batch.ue_pose.position
    x, y = pos.x_m, pos.y_m
    if not (math.isfinite(x) and math.isfinite(y)):
        _finite(x, f"{path}.ue_pose.position.x_m")
        _finite(y, f"{path}.ue_pose.position.y_m")
    timestamp_ns = 0
    if batch.HasField("timestamp"):
        ts = batch.timestamp
        nanos = ts.nanos
        if not 0 <= nanos < 1_000_000_000:
            raise ValidationError(f"{path}.timestamp.nanos", "must be in [0, 1e9)")
        timestamp_ns = ts.seconds * 1_000_000_000 + nanos
    return device_id, np.array((x, y)), timestamp_ns


def validate_batch(
    batch: types_pb2.DetectionBatch, path: str = "batch", max_detections: int = 1024
) -> ValidBatch:
    """Check every field of a DetectionBatch; the batch as numpy data."""
    device_id, ue_xy, timestamp_ns = _header_checks(batch, path)
    dets = batch.detections
    n = len(dets)
    if n > max_detections:
        raise ValidationError(f"{path}.detections", f"at most {max_detections} detections, got {n}")
    z = _detections_array(dets, path)
    return ValidBatch(device_id, int(batch.seq), ue_xy, z, timestamp_ns)


# The wire form of one Detection{range_m, azimuth_rad} (both set, no covariance) inside a
# DetectionBatch: field 5 (LEN) tag 0x2a, length 18, then tag 0x09 + 8-byte double range_m and
# tag 0x11 + 8-byte double azimuth_rad. Serializers emit fields in number order, so a batch
# from the SDK (or any protobuf library) is "header fields 1..4" followed by M such records.
_RECORD = np.dtype(
    [("tag", "u1"), ("len", "u1"), ("t_r", "u1"), ("r", "<f8"), ("t_az", "u1"), ("az", "<f8")]
)
_RECORD_START = b"\x2a\x12\x09"
_AZIMUTH_TAG_AT = _RECORD.fields["t_az"][1]  # 11; the record starts with _RECORD_START
_RANGE_AT = _RECORD.fields["r"][1]  # byte offsets in a record: 3 and 12
_AZIMUTH_AFTER_RANGE = _RECORD.fields["az"][1] - _RANGE_AT


def parse_and_validate(
    payload: bytes, path: str = "batch", max_detections: int = 1024
) -> ValidBatch:
    """Decode a serialized DetectionBatch and validate it (the Zenoh ingestion path).

    Fast path, exactly equivalent to ``validate_batch(DetectionBatch.FromString(payload))``:
    when the payload is ``head + M canonical detection records`` (see ``_RECORD``), only the
    small head is parsed by protobuf and the detections are read with one ``np.frombuffer``
    and checked vectorised. It is sound because protobuf messages concatenate: if ``head``
    parses as a complete DetectionBatch without detections and the tail is exactly M
    well-formed records of field 5, the whole payload is that head plus those M detections in
    order. Anything else (covariances, a 0.0 value omitted on the wire, unusual field order,
    a record-like byte pattern inside the head) takes the general path. Raises DecodeError or
    ValidationError.
    """
    start = payload.find(_RECORD_START)
    if start >= 0 and (len(payload) - start) % _RECORD.itemsize == 0:
        n = (len(payload) - start) // _RECORD.itemsize
        if _canonical_records(payload, start, n):
            z = _record_values(payload, start, n)
            batch = _batch_from_head(payload, start, z, path, max_detections, checked=False)
            if batch is not None:
                return batch
    raw = types_pb2.DetectionBatch()
    raw.ParseFromString(payload)
    return validate_batch(raw, path, max_detections)


def _canonical_records(buf: bytes, start: int, n: int) -> bool:
    """Whether ``buf`` from ``start`` is exactly n canonical detection records (``_RECORD``:
    their tag and length bytes)."""
    size = _RECORD.itemsize
    return (
        buf[start::size] == b"\x2a" * n
        and buf[start + 1 :: size] == b"\x12" * n
        and buf[start + 2 :: size] == b"\x09" * n
        and buf[start + _AZIMUTH_TAG_AT :: size] == b"\x11" * n
    )


def _record_values(buf: bytes, start: int, n: int) -> np.ndarray:
    """(n, 2) [range, azimuth] of the n records of ``buf`` from ``start``, read straight from
    them (one strided, unaligned view, copied)."""
    strides = (_RECORD.itemsize, _AZIMUTH_AFTER_RANGE)
    return np.ndarray((n, 2), "<f8", buf, start + _RANGE_AT, strides).copy()


def _batch_from_head(
    payload: bytes, start: int, z: np.ndarray, path: str, max_detections: int, checked: bool
) -> ValidBatch | None:
    """The fast path's batch: ``payload[:start]`` parsed as the head, ``z`` its detections
    (the canonical records from ``start``; ``checked``: already known finite with range > 0).
    None when the head is not a whole DetectionBatch without detections (the general path
    decides). Raises ValidationError."""
    head = types_pb2.DetectionBatch()
    try:
        head.ParseFromString(payload[:start])
    except DecodeError:
        return None
    if len(head.detections):
        return None
    device_id, ue_xy, timestamp_ns = _header_checks(head, path)
    if len(z) > max_detections:
        raise ValidationError(
            f"{path}.detections", f"at most {max_detections} detections, got {len(z)}"
        )
    if not checked:
        _check_detections(z, path)  # raises, naming the first bad record
    return ValidBatch(device_id, head.seq, ue_xy, z, timestamp_ns)


BULK_MIN = 8
"""Fewer payloads than this are parsed one by one: the bulk's fixed cost is not repaid."""


def parse_and_validate_many(
    payloads: Sequence[bytes], path: str = "batch", max_detections: int = 1024
) -> list[ValidBatch | DecodeError | ValidationError]:
    """:func:`parse_and_validate` of each payload: its ValidBatch, or the DecodeError or
    ValidationError it raises (the same error), in order.

    When every payload is ``head + canonical records`` (the common case: what the SDK and
    any protobuf library write for detections without covariances), the records of all of
    them are checked in one pass over their concatenated tails (record tags, finite values,
    range > 0), so a bulk costs a few array operations instead of a few per payload; each head
    is still parsed by protobuf. Otherwise, and for fewer than BULK_MIN payloads, each payload
    takes :func:`parse_and_validate` on its own; a payload with a bad value takes its checks
    again for its error.
    """
    if len(payloads) < BULK_MIN:
        return [_outcome(p, path, max_detections) for p in payloads]
    size = _RECORD.itemsize
    starts = [p.find(_RECORD_START) for p in payloads]
    counts = [(len(p) - start) // size for p, start in zip(payloads, starts, strict=True)]
    if not all(
        start >= 0 and start + n * size == len(p)
        for p, start, n in zip(payloads, starts, counts, strict=True)
    ):
        return [_outcome(p, path, max_detections) for p in payloads]
    tails = b"".join([memoryview(p)[start:] for p, start in zip(payloads, starts, strict=True)])
    n_all = len(tails) // size
    if not _canonical_records(tails, 0, n_all):
        return [_outcome(p, path, max_detections) for p in payloads]
    z_all = _record_values(tails, 0, n_all)  # every payload's records
    ends = np.cumsum(counts)
    if math.isfinite(np.maximum.reduce(np.abs(z_all), axis=None)) and (
        np.minimum.reduce(z_all[:, 0]) > 0
    ):
        good = [True] * len(payloads)
    else:  # NaN compares False: a good record has a positive finite range, a finite azimuth
        ok = (z_all[:, 0] > 0.0) & (z_all[:, 0] < math.inf) & (np.abs(z_all[:, 1]) < math.inf)
        good = np.logical_and.reduceat(ok, ends - counts).tolist()
    out: list = []
    for payload, start, n, end, fine in zip(
        payloads, starts, counts, ends.tolist(), good, strict=True
    ):
        try:
            batch = _batch_from_head(
                payload, start, z_all[end - n : end], path, max_detections, checked=fine
            )
        except ValidationError as exc:
            out.append(exc)
            continue
        out.append(batch if batch is not None else _outcome(payload, path, max_detections))
    return out


def _outcome(
    payload: bytes, path: str, max_detections: int
) -> ValidBatch | DecodeError | ValidationError:
    try:
        return parse_and_validate(payload, path, max_detections)
    except (DecodeError, ValidationError) as exc:
        return exc


def phd_config_from_proto(config: types_pb2.FilterConfig | None, path: str = "config") -> PhdConfig:
    """A PhdConfig from a FilterConfig: unset fields take the PhdConfig defaults."""
    kwargs: dict = {}
    if config is not None:
        if config.HasField("measurement_cov"):
            kwargs["measurement_cov"] = check_spd(config.measurement_cov, f"{path}.measurement_cov")
        for name in (
            "clutter_intensity",
            "detection_probability",
            "survival_probability",
            "birth_weight",
            "prune_threshold",
            "merge_threshold",
            "max_components",
            "gate_threshold",
            "extraction_threshold",
            "min_track_samples",
            "scatterer_weight_ratio",
        ):
            if config.HasField(name):
                kwargs[name] = getattr(config, name)
        if config.reflector_jacobian not in _JACOBIAN:
            raise ValidationError(f"{path}.reflector_jacobian", "unknown value")
        kwargs["reflector_jacobian"] = _JACOBIAN[config.reflector_jacobian]
    try:
        return PhdConfig(**kwargs)
    except ValueError as exc:
        field, _, reason = str(exc).partition(": ")
        raise ValidationError(f"{path}.{field}", reason or str(exc)) from None


def phd_config_to_proto(config: PhdConfig) -> types_pb2.FilterConfig:
    """The FilterConfig with every field set."""
    cov = np.asarray(config.measurement_cov)
    out = types_pb2.FilterConfig(
        clutter_intensity=config.clutter_intensity,
        detection_probability=config.detection_probability,
        survival_probability=config.survival_probability,
        birth_weight=config.birth_weight,
        prune_threshold=config.prune_threshold,
        merge_threshold=config.merge_threshold,
        max_components=int(config.max_components),
        gate_threshold=config.gate_threshold,
        extraction_threshold=config.extraction_threshold,
        min_track_samples=int(config.min_track_samples),
        reflector_jacobian=(
            types_pb2.REFLECTOR_JACOBIAN_PAPER
            if config.reflector_jacobian == "paper"
            else types_pb2.REFLECTOR_JACOBIAN_EXACT
        ),
    )
    if hasattr(config, "scatterer_weight_ratio"):
        out.scatterer_weight_ratio = config.scatterer_weight_ratio
    out.measurement_cov.m00, out.measurement_cov.m01 = float(cov[0, 0]), float(cov[0, 1])
    out.measurement_cov.m10, out.measurement_cov.m11 = float(cov[1, 0]), float(cov[1, 1])
    return out


def config_key(config: PhdConfig) -> tuple:
    """A hashable identity of a PhdConfig (devices with equal keys share a stepper)."""
    return tuple(
        tuple(np.asarray(v, dtype=np.float64).ravel().tolist()) if isinstance(v, np.ndarray) else v
        for v in (getattr(config, f.name) for f in dataclasses.fields(config))
    )
