"""A device's online map straight to its wire form (a serialized ``radarmap.v1.DeviceMap``).

:func:`snapshot_bytes` gives, byte for byte, ``snapshot_proto(device_id, snap)
.SerializeToString()`` (radarmap.service.core) without building a message per landmark: the
Zenoh map publisher encodes ~2 000 maps/s for 1 000 UEs, and protobuf's Python objects cost
~40 us per map of six landmarks there (bench/RESULTS.md). The rules are protobuf's for
proto3 fields without presence, as the upb runtime applies them: fields in number order, a
scalar written only when it is not zero (a double when its bits are not zero, so -0.0 and NaN
are written), a sub-message written (possibly empty) once any of its fields was assigned.
"""

from __future__ import annotations

import struct

from radarmap.service.core import MapSnapshot
from radarmap_client.v1 import types_pb2

_DOUBLE = struct.Struct("<d")
_ZERO_BITS = bytes(8)
# one landmark whose seven doubles are all non-zero: field 7 (LEN) and its length, type (1),
# position (2) {x_m (1), y_m (2)}, covariance (3) {m00 .. m11 (1 .. 4)}, weight (4); the
# birth id (5, a varint) follows. 69 bytes of it before the birth id, counted in the length
_DENSE_LANDMARK = struct.Struct("<7Bd Bd 3Bd Bd Bd Bd Bd")
_DENSE_BODY = 69
_ONE_BYTE = tuple(bytes((i,)) for i in range(0x80))
_VIEW_ONLINE = b"\x50" + bytes((types_pb2.MAP_VIEW_ONLINE,))  # field 10, varint


def varint(v: int) -> bytes:
    """A varint; a negative int64 as its 64-bit two's complement (10 bytes)."""
    if 0 <= v < 0x80:
        return _ONE_BYTE[v]
    if 0 < v < 0x4000:
        return bytes(((v & 0x7F) | 0x80, v >> 7))
    if v < 0:
        v += 1 << 64
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _double(tag: int, v: float) -> bytes:
    """Field ``tag`` (its key byte) holding ``v``, or nothing for +0.0."""
    packed = _DOUBLE.pack(v)
    return b"" if packed == _ZERO_BITS else bytes((tag,)) + packed


def len_field(tag: int, body: bytes) -> bytes:
    """Field ``tag`` (its key byte) of wire type LEN holding ``body``."""
    return bytes((tag,)) + varint(len(body)) + body


def timestamp(ns: int) -> bytes:
    """google.protobuf.Timestamp.FromNanoseconds(ns): seconds floored, nanos in [0, 1e9)."""
    seconds, nanos = divmod(ns, 1_000_000_000)
    return (b"\x08" + varint(seconds) if seconds else b"") + (
        b"\x10" + varint(nanos) if nanos else b""
    )


def _landmark(t: int, x: float, y: float, cov: list, w: float, birth_id: int) -> bytes:
    """One entry of ``landmarks`` (field 7): key, length and the Landmark."""
    (m00, m01), (m10, m11) = cov
    bid = b"\x28" + varint(birth_id) if birth_id else b""
    if 0 < t < 0x80 and 0.0 not in (x, y, m00, m01, m10, m11, w):  # -0.0 == 0.0: general path
        return _DENSE_LANDMARK.pack(
            0x3A, _DENSE_BODY + len(bid), 0x08, t, 0x12, 18, 0x09, x, 0x11, y, 0x1A, 36,
            0x09, m00, 0x11, m01, 0x19, m10, 0x21, m11, 0x21, w,
        ) + bid  # fmt: skip
    pos = _double(0x09, x) + _double(0x11, y)
    cov_body = _double(0x09, m00) + _double(0x11, m01) + _double(0x19, m10) + _double(0x21, m11)
    body = (
        (b"\x08" + varint(t) if t else b"")
        + len_field(0x12, pos)
        + len_field(0x1A, cov_body)
        + _double(0x21, w)
        + bid
    )
    return len_field(0x3A, body)


def snapshot_bytes(device_id: str, snap: MapSnapshot) -> bytes:
    """The online view of ``snap`` serialized as a DeviceMap, equal to
    ``snapshot_proto(device_id, snap).SerializeToString()``."""
    parts = [len_field(0x0A, device_id.encode())] if device_id else []
    if snap.steps:
        parts.append(b"\x10" + varint(snap.steps))
    if snap.last_seq:
        parts.append(b"\x18" + varint(snap.last_seq))
    if snap.last_batch_ns:
        parts.append(len_field(0x22, timestamp(snap.last_batch_ns)))
    if snap.updated_ns:
        parts.append(len_field(0x2A, timestamp(snap.updated_ns)))
    if snap.ue_xy is not None:
        x, y = (float(v) for v in snap.ue_xy)
        parts.append(len_field(0x32, len_field(0x0A, _double(0x09, x) + _double(0x11, y))))
    for t, (x, y), cov, w, b in snap.landmark_rows():
        parts.append(_landmark(t + 1, x, y, cov, w, b))  # LandmarkType + 1 = proto
    parts.append(_VIEW_ONLINE)
    return b"".join(parts)
