"""map_wire.snapshot_bytes: the online map's wire form without protobuf messages, byte for
byte what protobuf serializes, for any snapshot (zeros, -0.0, NaN, negative ids and times)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from radarmap.service.core import MapSnapshot, snapshot_proto
from radarmap.service.map_wire import snapshot_bytes
from radarmap_client.v1 import types_pb2

# doubles that take every branch of the encoder: +0.0 (omitted), -0.0 and NaN (written), others
DOUBLES = st.one_of(
    st.sampled_from([0.0, -0.0, float("nan"), float("inf"), -float("inf"), 1e-300, 5e-324]),
    st.floats(allow_nan=True, allow_infinity=True),
)
INT64 = st.one_of(
    st.sampled_from([0, 1, 127, 128, 16383, 16384, -1]), st.integers(-(2**63), 2**63 - 1)
)
UINT64 = st.one_of(st.sampled_from([0, 1, 127, 128, 2**63]), st.integers(0, 2**64 - 1))
TIME_NS = st.one_of(st.sampled_from([0, 1, -1, 10**9, -(10**9)]), st.integers(-(2**62), 2**62))


@st.composite
def snapshots(draw) -> MapSnapshot:
    n = draw(st.integers(0, 6))
    values = st.lists(DOUBLES, min_size=n, max_size=n)
    return MapSnapshot(
        steps=draw(UINT64),
        last_seq=draw(UINT64),
        last_batch_ns=draw(TIME_NS),
        updated_ns=draw(TIME_NS),
        ue_xy=draw(st.none() | st.tuples(DOUBLES, DOUBLES).map(np.array)),
        types=np.array(draw(st.lists(st.sampled_from([0, 1]), min_size=n, max_size=n)), np.int8),
        xy=np.array([draw(values), draw(values)]).T.reshape(n, 2),
        covs=np.array([draw(values) for _ in range(4)]).T.reshape(n, 2, 2),
        weights=np.array(draw(values), dtype=np.float64),
        birth_ids=np.array(draw(st.lists(INT64, min_size=n, max_size=n)), dtype=np.int64),
    )


@settings(max_examples=1000, deadline=None)
@given(snap=snapshots(), device_id=st.sampled_from(["", "ue-1", "a" * 64, "dev.ice_7-x"]))
def test_snapshot_bytes_equal_protobufs_serialization(device_id: str, snap: MapSnapshot) -> None:
    want = snapshot_proto(device_id, snap).SerializeToString()
    assert snapshot_bytes(device_id, snap) == want


def test_a_typical_map_round_trips() -> None:
    """Landmarks of both types with non-zero values (the encoder's dense path) parse back."""
    snap = MapSnapshot(
        steps=40,
        last_seq=40,
        last_batch_ns=1_765_000_000_123_456_789,
        updated_ns=1_765_000_000_200_000_000,
        ue_xy=np.array([60.0, 36.0]),
        types=np.array([0, 1], dtype=np.int8),
        xy=np.array([[1.5, -2.5], [3.0, 4.0]]),
        covs=np.array([[[0.2, 0.01], [0.01, 0.3]], [[0.1, -0.02], [-0.02, 0.1]]]),
        weights=np.array([0.9, 0.7]),
        birth_ids=np.array([3, 70_000], dtype=np.int64),
    )
    got = types_pb2.DeviceMap.FromString(snapshot_bytes("ue-1", snap))
    assert got == snapshot_proto("ue-1", snap)
    assert [lm.birth_id for lm in got.landmarks] == [3, 70_000]
    assert got.landmarks[1].type == types_pb2.LANDMARK_TYPE_REFLECTOR
    assert got.landmarks[0].covariance.m01 == 0.01 and got.view == types_pb2.MAP_VIEW_ONLINE
