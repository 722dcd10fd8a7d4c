"""A fleet split over two real service processes' worth of state (two ServiceThreads, each
with its own gRPC server and Zenoh peer on loopback) by ``device_patterns``."""

from __future__ import annotations

import argparse
import contextlib
import time

import grpc
import numpy as np
import pytest
from loopback import free_port, wait_for

from radarmap.service.config import ServiceConfig, add_arguments, from_args
from radarmap.service.core import LatencyHistogram
from radarmap.service.partition import DevicePartition
from radarmap.service.server import ServiceThread
from radarmap_client import RadarmapClient, UePublisher, make_batch
from radarmap_client.publisher import zenoh_config
from radarmap_client.v1 import types_pb2

pytestmark = pytest.mark.timeout(60)


def test_patterns_select_device_ids():
    odd = DevicePartition(["$*1", "$*3", "north-$*"])
    assert odd.serves("ue-0001") and odd.serves("ue-13") and odd.serves("north-x")
    assert not odd.serves("ue-0002") and not odd.serves("south-1x")
    assert odd.detections_keys[0] == "radarmap/v1/ue/$*1/detections"
    assert odd.map_keys[-1] == "radarmap/v1/ue/north-$*/map"
    assert DevicePartition().serves("anything-at-all")


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("", "device_patterns: give at least one pattern"),
        ("a/b", "device_patterns: 'a/b' must be one key-expression chunk"),
        ("**", "device_patterns: '**' must be one key-expression chunk"),
        ("ue*", "device_patterns: 'ue*' is not a key-expression chunk"),
    ],
)
def test_bad_patterns_name_the_setting(value, message):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(ValueError, match=message.replace("*", r"\*")):
        from_args(parser.parse_args(["--device-patterns", value]), environ={})
    with pytest.raises(ValueError, match="device_patterns"):
        from_args(parser.parse_args([]), environ={"RADARMAP_DEVICE_PATTERNS": value})


def test_patterns_from_flag_and_environment():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = from_args(parser.parse_args(["--device-patterns", "$*0, $*5"]), environ={})
    assert cfg.device_patterns == ["$*0", "$*5"]
    env = {"RADARMAP_DEVICE_PATTERNS": "north-$*"}
    assert from_args(parser.parse_args([]), environ=env).device_patterns == ["north-$*"]


@pytest.fixture(scope="module")
def halves():
    """Two services: ids ending in an odd digit, ids ending in an even one."""
    with contextlib.ExitStack() as stack:
        services = []
        for digits in ("13579", "02468"):
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            cfg = ServiceConfig(
                grpc_address="127.0.0.1:0",
                zenoh_listen=[endpoint],
                device_patterns=[f"$*{d}" for d in digits],
                zenoh_map_congestion="block",
            )
            svc = stack.enter_context(ServiceThread(cfg))
            svc.endpoint = endpoint
            services.append(svc)
        yield services


def test_grpc_refuses_devices_of_another_partition(halves):
    odd, even = halves
    with RadarmapClient(odd.target, timeout_s=10) as client:
        assert client.push(make_batch("grpc-1", 1, (60.0, 36.0), [(2.0, 1.5)])).device_created
        for call in (
            lambda: client.push(make_batch("grpc-2", 1, (60.0, 36.0), [(2.0, 1.5)])),
            lambda: client.create_device("grpc-4"),
        ):
            with pytest.raises(grpc.RpcError) as info:
                call()
            assert info.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            assert "is not served by this process" in info.value.details()
            assert "device_id" in info.value.details()
    assert "grpc-1" in odd.core.devices
    assert "grpc-2" not in odd.core.devices and "grpc-4" not in odd.core.devices
    assert "grpc-2" not in even.core.devices


def test_zenoh_samples_reach_only_the_partition_that_serves_them(halves):
    import zenoh

    endpoints = [svc.endpoint for svc in halves]
    session = zenoh.open(zenoh_config("peer", connect=endpoints))
    try:
        pubs = [UePublisher(f"zp-{i}", session=session) for i in range(6)]
        time.sleep(0.5)  # let the routes to both services settle
        rng = np.random.default_rng(3)
        for _ in range(5):
            for pub in pubs:
                pub.publish_scan((60.0, 36.0), rng.uniform([1.0, -3.0], [8.0, 3.0], (4, 2)))
        wait_for(
            lambda: sum(svc.core.stats.applied for svc in halves) >= 30, what="30 batches applied"
        )
        mine = [sorted(d for d in svc.core.devices if d.startswith("zp-")) for svc in halves]
        assert mine == [["zp-1", "zp-3", "zp-5"], ["zp-0", "zp-2", "zp-4"]]
        for svc in halves:
            assert sum(svc.core.stats.zenoh_dropped.values()) == 0
            for device_id, device in svc.core.devices.items():
                if device_id.startswith("zp-"):
                    assert device.last_accepted == 5
        # one device's map: only its partition answers; every map: both answer, each its own
        assert pubs[2].query_map().device_id == "zp-2"
        replies = [
            types_pb2.DeviceMap.FromString(r.ok.payload.to_bytes()).device_id
            for r in session.get("radarmap/v1/ue/*/map", timeout=5.0)
            if r.ok is not None
        ]
        assert sorted(r for r in replies if r.startswith("zp-")) == [f"zp-{i}" for i in range(6)]
        for pub in pubs:
            pub.close()
    finally:
        session.close()


def test_latency_histograms_of_partitions_merge():
    rng = np.random.default_rng(1)
    values = rng.lognormal(np.log(5e6), 1.0, 4_000).astype(np.int64)
    parts = [LatencyHistogram(), LatencyHistogram()]
    parts[0].add(values[:1_000])
    parts[1].add(values[1_000:])
    whole = LatencyHistogram()
    whole.add(values)
    merged = LatencyHistogram.merged([p.state() for p in parts])
    assert merged.summary() == whole.summary()
    other = LatencyHistogram(per_decade=10)
    with pytest.raises(ValueError, match="states"):
        LatencyHistogram.merged([other.state()])


def test_restart_with_narrower_patterns_keeps_and_reports_devices_outside(tmp_path, caplog):
    """Devices in the state dir that the new patterns exclude are restored (their state is
    there) and counted in ``recovered["outside_patterns"]`` with a warning."""
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0", zenoh_mode="off", state_dir=str(tmp_path), log_json=False
    )
    with ServiceThread(cfg) as svc, RadarmapClient(svc.target, timeout_s=10) as client:
        for device_id in ("keep-1", "left-2", "left-4"):
            client.push(make_batch(device_id, 1, (60.0, 36.0), [(2.0, 1.5)]), wait_for_step=True)
    cfg.device_patterns = ["$*1"]
    with caplog.at_level("WARNING"), ServiceThread(cfg) as svc:
        assert svc.service.recovered["outside_patterns"] == 2
        assert set(svc.core.devices) == {"keep-1", "left-2", "left-4"}
        assert svc.core.devices["left-2"].filter.steps == 1
    assert any("outside device_patterns" in r.getMessage() for r in caplog.records)
