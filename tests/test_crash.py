"""Durable state of the real service process: SIGKILL at random points and restarts on the same
state directory lose no acknowledged batch and apply none twice; SIGTERM leaves a final
snapshot; an unusable or failing state directory is refused and nothing is acknowledged that is
not durable.

``RADARMAP_CRASH_RESTARTS`` (default 5) sets the number of SIGKILL restarts of the crash test;
``RADARMAP_CRASH_SEED`` its random seed (default: random, printed).
"""

from __future__ import annotations

import os
import random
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
from loopback import free_port, wait_for

from radarmap.filter import FilterState, NumpyBatchStepper
from radarmap.filter.config import preset_config
from radarmap.mapping import OnlineMap, extract_landmarks
from radarmap.measurement import SingleBounceModel, simulate_scans
from radarmap.scenario import load_scenario
from radarmap.service.config import ServiceConfig
from radarmap.service.durability import recover
from radarmap.service.server import ServiceThread
from radarmap_client import RadarmapClient, RetryPolicy, make_batch
from radarmap_client.publisher import zenoh_config
from radarmap_client.v1 import types_pb2

RESTARTS = int(os.environ.get("RADARMAP_CRASH_RESTARTS", "5"))
pytestmark = pytest.mark.timeout(120 + 10 * RESTARTS)
Code = grpc.StatusCode
ONLINE = types_pb2.MAP_VIEW_ONLINE
# fast reconnects after a restart (gRPC's default reconnect backoff grows to minutes)
FAST_RECONNECT = [
    ("grpc.initial_reconnect_backoff_ms", 50),
    ("grpc.min_reconnect_backoff_ms", 50),
    ("grpc.max_reconnect_backoff_ms", 250),
]


@pytest.fixture(scope="module")
def scans():
    return simulate_scans(
        load_scenario("corridor"), SingleBounceModel(), np.random.default_rng(7), 0.25
    )


def batch_of(scans, device_id: str, seq: int) -> types_pb2.DetectionBatch:
    """The deterministic batch ``seq`` (1-based) of a device: the corridor scans, cycled."""
    s = scans[(seq - 1) % len(scans)]
    return make_batch(device_id, seq, s.ue_xy, s.detections, timestamp_ns=1_000_000 + seq)


class Proc:
    """``python -m radarmap.cli serve`` as a subprocess (stderr to a file)."""

    def __init__(self, tmp: Path, state_dir: Path, grpc_port: int, zenoh_port: int | None):
        self.tmp, self.state_dir = tmp, state_dir
        self.grpc_port, self.zenoh_port = grpc_port, zenoh_port
        self.target = f"127.0.0.1:{grpc_port}"
        self.endpoint = f"tcp/127.0.0.1:{zenoh_port}" if zenoh_port else None
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def args(self) -> list[str]:
        zenoh = (
            ["--zenoh-mode", "peer", "--zenoh-listen", self.endpoint]
            if self.endpoint
            else ["--zenoh-mode", "off"]
        )
        return [
            sys.executable, "-m", "radarmap.cli", "serve",
            "--state-dir", str(self.state_dir), "--fsync", "always",
            *zenoh,
            "--grpc-address", self.target, "--backend", "numpy",
            "--snapshot-interval-s", "0.7", "--batch-linger-ms", "0",
        ]  # fmt: skip

    def start(self) -> None:
        self.starts += 1
        self.log = open(self.tmp / f"serve-{self.starts}.log", "w")
        self.proc = subprocess.Popen(self.args(), stderr=self.log, stdout=self.log)
        self.wait_serving()

    def wait_serving(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        with grpc.insecure_channel(self.target, options=FAST_RECONNECT) as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            while time.monotonic() < deadline:
                assert self.proc is not None
                if self.proc.poll() is not None:
                    raise AssertionError(f"the service exited: {self.read_log()}")
                try:
                    r = stub.Check(health_pb2.HealthCheckRequest(), timeout=1)
                    if r.status == health_pb2.HealthCheckResponse.SERVING:
                        return
                except grpc.RpcError:
                    pass
                time.sleep(0.02)
        raise AssertionError(f"the service did not turn SERVING: {self.read_log()}")

    def read_log(self) -> str:
        self.log.flush()
        return (self.tmp / f"serve-{self.starts}.log").read_text()[-4000:]

    def kill(self, sig: int = signal.SIGKILL, timeout_s: float = 60) -> int:
        assert self.proc is not None
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout_s)
        self.log.close()
        self.proc = None
        return rc


def retry_rpc(call, deadline: float):
    """``call()`` until it succeeds: the service may be dead or restarting meanwhile."""
    while True:
        try:
            return call()
        except grpc.RpcError as exc:
            if exc.code() not in (Code.UNAVAILABLE, Code.DEADLINE_EXCEEDED, Code.CANCELLED):
                raise
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


class GrpcUe(threading.Thread):
    """Pushes a device's batches in seq order (one by one, or in streamed chunks), each
    retried until acknowledged; stops after its current batch once ``finish`` is set."""

    def __init__(self, device_id, target, scans, finish, chunk: int = 0, pause_s: float = 0.004):
        super().__init__(daemon=True)
        self.device_id, self.target, self.scans = device_id, target, scans
        self.finish, self.chunk, self.pause_s = finish, chunk, pause_s
        self.acked: list[int] = []
        self.duplicates = 0  # acknowledged as duplicates: retries of batches logged before a crash
        self.error: BaseException | None = None

    def run(self) -> None:
        deadline = time.monotonic() + 600
        client = RadarmapClient(
            self.target, timeout_s=5, retry=RetryPolicy(attempts=1), options=FAST_RECONNECT
        )
        seq = 1
        try:
            while not self.finish.is_set():
                if self.chunk:
                    items = [batch_of(self.scans, self.device_id, s) for s in range(seq, seq + 8)]
                    r = retry_rpc(lambda: client.stream(items, per_message=3), deadline)  # noqa: B023
                    assert r.accepted + r.duplicates == len(items), r
                    self.acked.extend(range(seq, seq + len(items)))
                    self.duplicates += r.duplicates
                    seq += len(items)
                else:
                    b = batch_of(self.scans, self.device_id, seq)
                    r = retry_rpc(lambda: client.push(b), deadline)  # noqa: B023
                    assert r.seq == seq, r
                    self.acked.append(seq)
                    self.duplicates += r.duplicate
                    seq += 1
                time.sleep(self.pause_s)
        except BaseException as exc:  # reported by the test
            self.error = exc
        finally:
            client.close()


class ZenohUe(threading.Thread):
    """One service lifetime of a Zenoh UE: a real peer session toward the service's endpoint
    (multicast scouting off), a reliable CongestionControl.BLOCK publisher, seqs from
    ``first_seq``, until ``stop``. Publishing starts once the service's subscriber matches, so
    the service logs a contiguous run of seqs (checked at the end: steps == last_seq)."""

    def __init__(self, device_id, endpoint, scans, first_seq, stop):
        super().__init__(daemon=True)
        self.device_id, self.endpoint, self.scans = device_id, endpoint, scans
        self.seq, self.stop = first_seq, stop
        self.published = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        import zenoh

        try:
            session = zenoh.open(zenoh_config("peer", connect=[self.endpoint]))
        except BaseException as exc:
            self.error = exc
            return
        try:
            pub = session.declare_publisher(
                f"radarmap/v1/ue/{self.device_id}/detections",
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            while not self.stop.is_set() and not pub.matching_status.matching:
                time.sleep(0.01)
            while not self.stop.is_set():
                pub.put(batch_of(self.scans, self.device_id, self.seq).SerializeToString())
                self.seq += 1
                self.published += 1
                time.sleep(0.004)
        except BaseException as exc:
            self.error = exc
        finally:
            session.close()


def offline_online_map(scans, device_id: str, seqs: list[int]):
    """The online map of an offline run (NumpyBatchStepper + radarmap.mapping) over exactly
    these batches in seq order: (steps, ue_xy, types, xy, weights, birth_ids)."""
    config = preset_config("paper")
    stepper = NumpyBatchStepper(config)
    state = FilterState()
    online = OnlineMap(config)
    est = idx = result = None
    for seq in seqs:
        b = batch_of(scans, device_id, seq)
        ue = np.array([b.ue_pose.position.x_m, b.ue_pose.position.y_m])
        dets = np.array([[d.range_m, d.azimuth_rad] for d in b.detections]).reshape(-1, 2)
        (result,) = stepper.step([state], ue[None], [dets])
        est = extract_landmarks(result.step, result.ue_xy, result.posterior)
        idx = online.update_rows(est)
    assert est is not None and idx is not None and result is not None
    return (
        state.steps,
        np.asarray(result.ue_xy, dtype=np.float64),
        est.types[idx].astype(np.int8),
        est.xy[idx].reshape(-1, 2),
        est.weights[idx],
        est.birth_ids[idx],
    )


def assert_same_map(m: types_pb2.DeviceMap, want) -> None:
    steps, ue, types, xy, weights, births = want
    assert m.steps == steps
    np.testing.assert_allclose([m.ue_pose.position.x_m, m.ue_pose.position.y_m], ue, rtol=0)
    assert [lm.type - 1 for lm in m.landmarks] == types.tolist()
    assert [lm.birth_id for lm in m.landmarks] == births.tolist()
    got_xy = np.array([[lm.position.x_m, lm.position.y_m] for lm in m.landmarks]).reshape(-1, 2)
    np.testing.assert_allclose(got_xy, xy, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose([lm.weight for lm in m.landmarks], weights, rtol=1e-12, atol=0)


# -- SIGKILL at random points --------------------------------------------------------------------


@pytest.fixture
def serve():
    """``serve(...)``: a :class:`Proc`; whatever a test leaves running is killed afterwards
    (a failed assertion must not leave a service behind)."""
    made: list[Proc] = []

    def make(*args) -> Proc:
        made.append(Proc(*args))
        return made[-1]

    yield make
    for p in made:
        if p.proc is not None and p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait(30)


def test_sigkill_restarts_lose_no_acknowledged_batch(tmp_path, scans, serve):
    seed = int(os.environ.get("RADARMAP_CRASH_SEED", random.randrange(1 << 30)))
    print(f"crash test: {RESTARTS} restarts, RADARMAP_CRASH_SEED={seed}")
    rng = random.Random(seed)
    t0 = time.monotonic()
    svc = serve(tmp_path, tmp_path / "state", free_port(), free_port())
    svc.start()
    finish = threading.Event()
    grpc_ues = [
        GrpcUe("push-a", svc.target, scans, finish),
        GrpcUe("push-b", svc.target, scans, finish),
        GrpcUe("stream-c", svc.target, scans, finish, chunk=8),
    ]
    zenoh_ids = ["zen-d", "zen-e"]
    for ue in grpc_ues:
        ue.start()

    def zenoh_round() -> tuple[threading.Event, list[ZenohUe]]:
        stop = threading.Event()
        with RadarmapClient(svc.target, timeout_s=10) as c:
            last = {d.device_id: d.last_accepted_seq for d in c.list_devices().devices}
        ues = [ZenohUe(z, svc.endpoint, scans, last.get(z, 0) + 1, stop) for z in zenoh_ids]
        for ue in ues:
            ue.start()
        return stop, ues

    def end_round(stop, ues) -> None:
        stop.set()
        for ue in ues:
            ue.join(30)
            assert ue.error is None, ue.error

    zenoh_published = 0
    for _ in range(RESTARTS):
        stop, ues = zenoh_round()
        time.sleep(rng.uniform(0.05, 1.2))  # a random point of the ingestion
        assert svc.kill() == -signal.SIGKILL
        end_round(stop, ues)
        zenoh_published += sum(ue.published for ue in ues)
        svc.start()
        for ue in grpc_ues:
            assert ue.is_alive() or ue.error is None, ue.error
    stop, ues = zenoh_round()
    time.sleep(0.5)
    finish.set()  # gRPC UEs: stop after the current batch is acknowledged
    for ue in grpc_ues:
        ue.join(60)
        assert ue.error is None, ue.error
    end_round(stop, ues)
    # a last crash after everything was acknowledged: the check runs on the recovered state
    svc.kill()
    svc.start()
    with RadarmapClient(svc.target, timeout_s=30) as c:
        infos = {d.device_id: d for d in c.list_devices().devices}
        for ue in grpc_ues:
            acked = sorted(set(ue.acked))
            assert acked == list(range(1, len(acked) + 1)) and len(acked) == len(ue.acked)
            m = c.get_map(ue.device_id, view=ONLINE)
            info = infos[ue.device_id]
            # every acknowledged batch applied exactly once, and nothing else
            assert (m.steps, m.last_seq, info.last_accepted_seq) == (len(acked),) * 3, ue.device_id
            assert_same_map(m, offline_online_map(scans, ue.device_id, acked))
        zenoh_applied = 0
        for z in zenoh_ids:
            m = c.get_map(z, view=ONLINE)
            # "acknowledged" = logged by the service: a contiguous run 1..last_seq, each once
            assert m.steps == m.last_seq == infos[z].last_accepted_seq > 0, z
            assert_same_map(m, offline_online_map(scans, z, list(range(1, m.last_seq + 1))))
            zenoh_applied += m.steps
    rc = svc.kill(signal.SIGTERM)
    assert rc == 0, svc.read_log()
    grpc_acked = sum(len(ue.acked) for ue in grpc_ues)
    print(
        f"crash test: {RESTARTS} SIGKILL restarts in {time.monotonic() - t0:.1f} s; "
        f"gRPC acknowledged {grpc_acked} batches, 0 lost, 0 applied twice; Zenoh published "
        f"{zenoh_published} (+ last round), logged and applied {zenoh_applied}; "
        f"retries acknowledged as duplicates: {sum(ue.duplicates for ue in grpc_ues)}"
    )
    assert grpc_acked > 0 and zenoh_applied > 0


# -- SIGTERM: final snapshot, restart without replay ---------------------------------------------


def test_sigterm_writes_a_final_snapshot_and_restart_restores_it(tmp_path, scans, serve):
    state = tmp_path / "state"
    svc = serve(tmp_path, state, free_port(), None)
    svc.start()
    with RadarmapClient(svc.target, timeout_s=20) as c:
        for dev in ("term-a", "term-b"):
            items = [batch_of(scans, dev, s) for s in range(1, 101)]
            assert c.stream(items).accepted == 100
        c.push(batch_of(scans, "term-a", 101), wait_for_step=True)
        deadline = time.monotonic() + 20
        while c.get_map("term-b", view=ONLINE).steps < 100 and time.monotonic() < deadline:
            time.sleep(0.02)
        before = {d: c.get_map(d) for d in ("term-a", "term-b")}
    assert svc.kill(signal.SIGTERM) == 0, svc.read_log()
    assert '"final snapshot written"' in (tmp_path / "serve-1.log").read_text()
    rec = recover(state)  # offline: every device has a snapshot and nothing left to replay
    assert rec.problems == []
    assert {d.device_id: (d.snapshot.last_seq, len(d.batches)) for d in rec} == {
        "term-a": (101, 0),
        "term-b": (100, 0),
    }
    svc.start()
    log = svc.read_log()
    assert '"replayed": 0' in log and '"snapshots": 2' in log, log
    with RadarmapClient(svc.target, timeout_s=20) as c:
        for dev, m in before.items():
            assert c.get_map(dev) == m  # the full view too: history and post-processing
        r = c.push(batch_of(scans, "term-a", 101))  # the seqs are remembered: a duplicate
        assert r.duplicate
        assert c.push(batch_of(scans, "term-a", 102)).duplicate is False
    assert svc.kill(signal.SIGTERM) == 0


# -- unusable and failing state directories ------------------------------------------------------


def test_state_dir_under_a_regular_file_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    out = subprocess.run(
        [sys.executable, "-m", "radarmap.cli", "serve", "--state-dir", str(blocker / "state"),
         "--zenoh-mode", "off", "--grpc-address", f"127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode != 0
    assert "--state-dir is unusable" in out.stderr and str(blocker) in out.stderr, out.stderr


def test_bad_durability_settings_are_refused():
    with pytest.raises(ValueError, match="fsync"):
        ServiceConfig(fsync="sometimes").validate()
    with pytest.raises(ValueError, match="snapshot_interval_s"):
        ServiceConfig(snapshot_interval_s=0).validate()
    with pytest.raises(ValueError, match="tls_cert, tls_key"):
        ServiceConfig(tls_cert="a.pem").validate()


def test_failing_store_refuses_work_and_acknowledges_nothing_undurable(tmp_path, scans):
    state = tmp_path / "state"
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0", zenoh_mode="off", state_dir=str(state), fsync="always"
    )
    svc = ServiceThread(cfg).start()
    acked = []
    try:
        with RadarmapClient(svc.target, timeout_s=10, retry=RetryPolicy(attempts=1)) as c:
            for seq in (1, 2, 3):
                c.push(batch_of(scans, "full-dev", seq))
                acked.append(seq)
            store = svc.service.store
            full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC, from the kernel
            for shard in store._shards:  # the disk is full now
                os.dup2(full, shard.fd)
            os.close(full)
            with pytest.raises(grpc.RpcError) as info:
                c.push(batch_of(scans, "full-dev", 4))
            assert info.value.code() == Code.UNAVAILABLE
            assert str(state) in info.value.details() and "refusing" in info.value.details()
            # once failed, every new work is refused (other shards, other devices, streams)
            for call in (
                lambda: c.push(batch_of(scans, "full-dev", 5)),
                lambda: c.push(batch_of(scans, "other-dev", 1)),
                lambda: c.stream([batch_of(scans, "third-dev", 1)]),
                lambda: c.create_device("new-dev"),
            ):
                with pytest.raises(grpc.RpcError) as info:
                    call()
                assert info.value.code() == Code.UNAVAILABLE, info.value
            # reads still work, and what was accepted before the failure is applied (a push
            # is acknowledged once durable, before its step: wait for that). Seq 4 was queued
            # for the WAL before the flusher's write failed: it may be applied in memory, but
            # it was not acknowledged, and it is not kept (below)
            wait_for(
                lambda: c.get_map("full-dev", view=ONLINE).last_seq >= 3,
                what="the batches accepted before the failure applied",
            )
            assert c.get_map("full-dev", view=ONLINE).last_seq in (3, 4)
    finally:
        svc.stop()
    rec = recover(state)
    devices = {d.device_id: d for d in rec}
    assert set(devices) == {"full-dev"}
    kept = [b.seq for b in devices["full-dev"].batches]
    if devices["full-dev"].snapshot is not None:
        kept = list(range(1, devices["full-dev"].snapshot.last_seq + 1)) + kept
    assert kept == acked  # everything acknowledged is kept; nothing else was acknowledged
