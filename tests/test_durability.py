"""The write-ahead log and snapshots of radarmap.service.durability: framing, recovery from torn
and corrupt logs, snapshot + replay against an uninterrupted run, errors and fsync policies."""

from __future__ import annotations

import asyncio
import io
import os
import shutil
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from radarmap.filter import NumpyBatchStepper, PhdConfig, step_batch
from radarmap.mapping import refs_to_rows
from radarmap.measurement import SingleBounceModel, simulate_scans
from radarmap.scenario import load_scenario
from radarmap.service import durability
from radarmap.service.core import Device, record_steps
from radarmap.service.durability import (
    SEGMENT_MAGIC,
    DurabilityError,
    StateStore,
    capture_device,
    decode_snapshot,
    encode_snapshot,
    recover,
    restore_device,
)
from radarmap.service.validation import validate_batch
from radarmap_client import make_batch

pytestmark = pytest.mark.timeout(120)

CONFIG = PhdConfig()


@pytest.fixture(scope="module")
def scans():
    return simulate_scans(
        load_scenario("corridor"), SingleBounceModel(), np.random.default_rng(7), 0.25
    )


def batch(device_id: str, seq: int, ue=(1.0, 2.0), dets=((2.0, 0.5),)):
    return make_batch(device_id, seq, ue, dets, timestamp_ns=1_000 + seq)


def open_store(path, **kw) -> tuple[StateStore, durability.Recovery]:
    store = StateStore(path, **{"fsync": "never", **kw})
    return store, store.recover()


def seqs(dev: durability.RecoveredDevice) -> list[int]:
    return [b.seq for b in dev.batches]


def segment_files(path) -> list[Path]:
    return sorted(Path(path, "wal").glob("*.log"))


# -- the log -------------------------------------------------------------------------------------


def test_round_trip(tmp_path):
    store, rec = open_store(tmp_path, shards=2)
    assert rec.devices == [] and rec.problems == []
    tuned = PhdConfig.tuned()
    store.log_create("a", CONFIG, auto=True, created_ns=1)
    store.log_create("b", tuned, auto=False, created_ns=2)
    store.log_create("gone", CONFIG, auto=False, created_ns=3)
    for seq in (1, 2, 5):
        store.log_batch("a", seq, batch("a", seq).SerializeToString())
    store.log_batch("b", 0, batch("b", 0).SerializeToString())
    store.log_batch("gone", 1, batch("gone", 1).SerializeToString())
    store.log_delete("gone")
    store.close()
    rec = recover(tmp_path)
    assert rec.problems == []
    devices = {d.device_id: d for d in rec}
    assert sorted(devices) == ["a", "b"]
    assert seqs(devices["a"]) == [1, 2, 5] and seqs(devices["b"]) == [0]
    assert devices["a"].batches[2] == batch("a", 5)
    assert devices["a"].auto_created and not devices["b"].auto_created
    assert devices["b"].created_ns == 2 and devices["b"].snapshot is None
    np.testing.assert_array_equal(devices["b"].config.measurement_cov, tuned.measurement_cov)
    assert devices["b"].config.gate_threshold == tuned.gate_threshold


def test_log_batch_needs_a_create_and_recover_first(tmp_path):
    store = StateStore(tmp_path, fsync="never")
    with pytest.raises(RuntimeError, match="recover"):
        store._append(durability.KIND_BATCH, 1, 1, "a", b"")
    store.recover()
    with pytest.raises(KeyError):
        store.log_batch("a", 1, b"")
    store.close()


def _log_three(path) -> tuple[Path, int]:
    """A log with batches 1..3 of device d; the segment and the offset of the last record."""
    store, _ = open_store(path, shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=7)
    store.log_batch("d", 1, batch("d", 1).SerializeToString())
    store.log_batch("d", 2, batch("d", 2).SerializeToString())
    (segment,) = segment_files(path)
    start = segment.stat().st_size
    store.log_batch("d", 3, batch("d", 3).SerializeToString())
    store.close()
    return segment, start


def test_truncation_at_every_offset_of_the_last_record(tmp_path):
    template = tmp_path / "template"
    segment, start = _log_three(template)
    end = segment.stat().st_size
    assert [d.batches[-1].seq for d in recover(template)] == [3]
    for cut in range(start, end):
        work = tmp_path / f"cut{cut}"
        shutil.copytree(template, work)
        seg = work / "wal" / segment.name
        os.truncate(seg, cut)
        rec = recover(work)
        (dev,) = rec.devices
        assert seqs(dev) == [1, 2], cut
        if cut > start:
            assert len(rec.problems) == 1 and "truncated" in rec.problems[0], cut
        assert seg.stat().st_size == start  # cut at the last good record
        store, rec2 = open_store(work)  # and the log goes on from there
        assert rec2.problems == []
        store.log_batch("d", 3, batch("d", 3).SerializeToString())
        store.close()
        assert seqs(recover(work).devices[0]) == [1, 2, 3]
        shutil.rmtree(work)


@pytest.mark.parametrize("where", ["length", "crc", "payload", "last byte"])
def test_corrupt_record_is_cut_and_never_applied(tmp_path, where):
    segment, start = _log_three(tmp_path)
    data = bytearray(segment.read_bytes())
    offset = {"length": start, "crc": start + 5, "payload": start + 20, "last byte": -1}[where]
    data[offset] ^= 0x40
    segment.write_bytes(bytes(data))
    rec = recover(tmp_path)
    assert seqs(rec.devices[0]) == [1, 2]
    (problem,) = rec.problems
    assert str(segment) in problem and f"offset {start}" in problem
    assert segment.stat().st_size == start


def test_corrupt_middle_record_drops_the_rest_of_its_segment(tmp_path):
    store, _ = open_store(tmp_path, shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=7)
    offsets = []
    for seq in range(1, 6):
        offsets.append(segment_files(tmp_path)[0].stat().st_size)
        store.log_batch("d", seq, batch("d", seq).SerializeToString())
    store.close()
    (segment,) = segment_files(tmp_path)
    data = bytearray(segment.read_bytes())
    data[offsets[2] + 30] ^= 1
    segment.write_bytes(bytes(data))
    rec = recover(tmp_path)
    assert seqs(rec.devices[0]) == [1, 2] and "CRC mismatch" in rec.problems[0]


def test_torn_and_foreign_segment_files(tmp_path):
    store, _ = open_store(tmp_path, shards=1)
    store.close()
    wal = tmp_path / "wal"
    (wal / "00-00000005.log").write_bytes(SEGMENT_MAGIC[:3])
    (wal / "00-00000006.log").write_bytes(b"garbage!" * 4)
    rec = recover(tmp_path)
    assert len(rec.problems) == 2
    assert not (wal / "00-00000005.log").exists()
    assert (wal / "00-00000006.log.corrupt").exists()


def test_delete_and_recreate_keeps_only_the_new_incarnation(tmp_path):
    store, _ = open_store(tmp_path)
    store.log_create("d", CONFIG, auto=False, created_ns=10)
    store.log_batch("d", 5, batch("d", 5).SerializeToString())
    store.log_delete("d")
    store.log_create("d", PhdConfig.tuned(), auto=True, created_ns=20)
    store.log_batch("d", 1, batch("d", 1).SerializeToString())
    store.close()
    (dev,) = recover(tmp_path).devices
    assert dev.created_ns == 20 and dev.auto_created and seqs(dev) == [1]


# -- snapshots -----------------------------------------------------------------------------------


def step(device: Device, stepper: NumpyBatchStepper, raw) -> None:
    """What the service does with one accepted batch: seq bookkeeping, one step, record."""
    vb = validate_batch(raw)
    device.last_accepted = vb.seq
    device.recent.append(vb.seq)
    device.recent_set.add(vb.seq)
    result = step_batch(stepper, [device.filter], vb.ue_xy[None], [vb.detections])
    record_steps([(device, vb)], result, now_ns=vb.timestamp_ns + 5)


def assert_same_device(a: Device, b: Device) -> None:
    fa, fb = a.filter, b.filter
    assert (fa.steps, fa.next_birth_id) == (fb.steps, fb.next_birth_id)
    np.testing.assert_array_equal(fa.ue_xy, fb.ue_xy)
    for name in ("weights", "means", "covs", "types", "birth_ids"):
        x, y = getattr(fa.mixture, name), getattr(fb.mixture, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert len(a.history) == len(b.history)
    assert all(type(r) is tuple for r in (*a.history, *b.history))  # HistoryRef tuples
    for ra, rb in zip(refs_to_rows(a.history), refs_to_rows(b.history), strict=True):
        assert ra[0] == rb[0]
        for name, x, y in zip(("ue_xy", "birth_ids", "types", "xy", "covs", "weights"), ra[1:],
                              rb[1:], strict=True):  # fmt: skip
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y, err_msg=name)
    oa, ob = a.online.to_arrays(), b.online.to_arrays()
    assert oa.keys() == ob.keys()
    for name, value in oa.items():
        np.testing.assert_array_equal(value, ob[name], err_msg=name)
    sa, sb = a.snapshot, b.snapshot
    assert (sa.steps, sa.last_seq, sa.last_batch_ns) == (sb.steps, sb.last_seq, sb.last_batch_ns)
    for name in ("ue_xy", "types", "xy", "covs", "weights", "birth_ids"):
        np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name), err_msg=name)
    assert a.last_accepted == b.last_accepted and a.recent_set == b.recent_set
    assert a.map_proto(2) == b.map_proto(2)  # the full map (post-processed history) too


@pytest.mark.parametrize("at", [0, 1, 37, 90])
def test_snapshot_plus_replay_equals_an_uninterrupted_run(tmp_path, scans, at):
    history = 50  # shorter than the run: the bounded history must survive the round trip
    raws = [make_batch("dev", k + 1, s.ue_xy, s.detections, 10 + k) for k, s in enumerate(scans)]
    reference = Device("dev", CONFIG, history, auto=False)
    stepper = NumpyBatchStepper(CONFIG)
    for raw in raws:
        step(reference, stepper, raw)

    store, _ = open_store(tmp_path, shards=3, segment_bytes=2048)
    live = Device("dev", CONFIG, history, auto=False)
    store.log_create("dev", CONFIG, auto=False, created_ns=live.created_ns)
    for raw in raws[:at]:
        store.log_batch("dev", raw.seq, raw.SerializeToString())
        step(live, stepper, raw)
    assert store.write_snapshot(capture_device(live))
    removed = store.compact()
    assert removed >= (1 if at > 10 else 0)
    for raw in raws[at:]:  # logged, then the process dies before (some of) them are applied
        store.log_batch("dev", raw.seq, raw.SerializeToString())
    store.close()

    store2, rec = open_store(tmp_path, shards=3)
    (dev,) = rec.devices
    assert rec.problems == [] and dev.snapshot is not None
    assert dev.snapshot.last_seq == (at if at else -1)
    assert seqs(dev) == [r.seq for r in raws[at:]]
    restored = Device("dev", dev.config, history, auto=dev.auto_created)
    restore_device(restored, dev.snapshot)
    for raw in dev.batches:
        step(restored, NumpyBatchStepper(dev.config), raw)
    assert_same_device(reference, restored)
    store2.close()


def test_snapshot_codec_round_trip_and_checks(scans):
    device = Device("x", PhdConfig.tuned(), 10, auto=True)
    stepper = NumpyBatchStepper(device.config)
    for k, s in enumerate(scans[:15]):
        step(device, stepper, make_batch("x", k + 1, s.ue_xy, s.detections, 1))
    data = encode_snapshot(capture_device(device))
    snap = decode_snapshot(data)
    assert snap.last_seq == 15 and snap.recent_seqs == list(range(1, 16)) and snap.auto_created
    assert snap.config.gate_threshold == PhdConfig.tuned().gate_threshold
    other = Device("x", snap.config, 10, auto=True)
    restore_device(other, snap)
    assert_same_device(device, other)
    for bad in (data[:5], b"X" + data[1:], data[:-1] + bytes([data[-1] ^ 1])):
        with pytest.raises(ValueError):
            decode_snapshot(bad)
    with pytest.raises(ValueError, match="device_id"):
        restore_device(Device("y", snap.config, 10, auto=True), snap)


def framed_body(body: bytes, magic: bytes = durability.SNAPSHOT_MAGIC) -> bytes:
    """A snapshot file's bytes around ``body``, its CRC right (so only the body is at fault)."""
    return durability._SNAP_HEAD.pack(magic, zlib.crc32(body)) + body


def test_snapshots_of_the_npz_format_still_restore(scans):
    """A snapshot written as an .npz archive (before the array container) decodes to the
    same device as the container's."""
    device = Device("x", CONFIG, 10, auto=False)
    stepper = NumpyBatchStepper(CONFIG)
    for k, s in enumerate(scans[:8]):
        step(device, stepper, make_batch("x", k + 1, s.ue_xy, s.detections, 1))
    data = encode_snapshot(capture_device(device))
    arrays = durability._unpack_arrays(data[durability._SNAP_HEAD.size :], "snapshot")
    npz = io.BytesIO()
    np.savez(npz, allow_pickle=False, **arrays)
    old, new = Device("x", CONFIG, 10, auto=False), Device("x", CONFIG, 10, auto=False)
    restore_device(old, decode_snapshot(framed_body(npz.getvalue())))
    restore_device(new, decode_snapshot(data))
    assert_same_device(old, new)
    assert_same_device(device, new)


def test_array_container_refuses_what_it_cannot_hold():
    arrays = {"a": np.arange(6.0).reshape(2, 3), "b": np.array([1, -2], dtype=np.int64)}
    body = durability._pack_arrays(arrays)
    got = durability._unpack_arrays(body, "t")
    assert got["a"].tolist() == arrays["a"].tolist() and got["b"].dtype == np.int64
    got["a"][0, 0] = 7.0  # writable, as np.load's arrays
    head_at = len(durability.ARRAYS_MAGIC) + durability._LENGTH.size
    for bad in (
        body[:-1],  # the last array cut short
        body + b"\x00",  # bytes after the last array
        body[:head_at] + b"{" + body[head_at + 1 :],  # a header that is not JSON
        b"RMXXX" + body[5:],  # not a container at all
    ):
        with pytest.raises(ValueError, match="t: "):
            durability._unpack_arrays(bad, "t")
    with pytest.raises(ValueError, match="object"):
        durability._pack_arrays({"o": np.array([None])})


def chunk_files(path) -> list[str]:
    return sorted(p.name for p in Path(path, "snapshots").glob("*.hist"))


def stepped_device(store, scans, n_steps, history, snapshot_at=()):
    """A logged device stepped ``n_steps`` times, snapshotted after each step in
    ``snapshot_at``; the live device."""
    device = Device("d", CONFIG, history, auto=False)
    store.log_create("d", CONFIG, auto=False, created_ns=device.created_ns)
    stepper = NumpyBatchStepper(CONFIG)
    for k in range(n_steps):
        s = scans[k % len(scans)]
        raw = make_batch("d", k + 1, s.ue_xy, s.detections, 1 + k)
        store.log_batch("d", raw.seq, raw.SerializeToString())
        step(device, stepper, raw)
        if k + 1 in snapshot_at:
            assert store.write_snapshot(capture_device(device))
    return device


def restored(path, history) -> tuple[Device, durability.Recovery]:
    rec = recover(path)
    (dev,) = rec.devices
    device = Device("d", dev.config, history, auto=dev.auto_created)
    restore_device(device, dev.snapshot)
    stepper = NumpyBatchStepper(dev.config)
    for raw in dev.batches:
        step(device, stepper, raw)
    return device, rec


def test_snapshots_write_only_new_history_rows_as_chunks(tmp_path, scans):
    store, _ = open_store(tmp_path)
    live = stepped_device(store, scans, 40, history=25, snapshot_at=(5, 12, 30))
    names = chunk_files(tmp_path)
    # steps 0-4, 5-11, 12-29: the first is wholly older than the 25-step history at step 30
    ranges = sorted(tuple(int(x) for x in n.rsplit(".", 2)[1].split("-")) for n in names)
    assert ranges == [(5, 11), (12, 29)]
    for name, (lo, hi) in zip(names, ranges, strict=True):  # zero-padded: sorted by step
        rows = durability.decode_history((tmp_path / "snapshots" / name).read_bytes())
        assert [r[0] for r in rows] == list(range(lo, hi + 1))  # each row written once
    store.close()
    device, rec = restored(tmp_path, 25)
    assert rec.problems == [] and rec.devices[0].snapshot.last_seq == 30
    assert_same_device(live, device)


def test_many_small_snapshots_merge_their_chunks(tmp_path, scans):
    store, _ = open_store(tmp_path)
    every = tuple(range(1, 31))
    live = stepped_device(store, scans, 30, history=100, snapshot_at=every)
    assert 1 <= len(chunk_files(tmp_path)) <= durability.MAX_HISTORY_CHUNKS
    store.close()
    device, rec = restored(tmp_path, 100)
    assert rec.problems == [] and rec.devices[0].batches == []
    assert_same_device(live, device)


def test_a_chunk_without_its_snapshot_is_removed_at_recovery(tmp_path, scans):
    store, _ = open_store(tmp_path)
    live = stepped_device(store, scans, 12, history=50, snapshot_at=(8,))
    before = chunk_files(tmp_path)
    # a crash after writing the next chunk, before the snapshot naming it was renamed
    store._history_chunks(capture_device(live), store._history["d"][1])
    assert len(chunk_files(tmp_path)) == len(before) + 1
    store.close()
    device, rec = restored(tmp_path, 50)
    assert rec.problems == [] and chunk_files(tmp_path) == before
    assert [b.seq for b in rec.devices[0].batches] == [9, 10, 11, 12]
    assert_same_device(live, device)


def test_a_corrupt_chunk_is_reported_and_its_rows_left_out(tmp_path, scans):
    store, _ = open_store(tmp_path)
    live = stepped_device(store, scans, 20, history=50, snapshot_at=(6, 20))
    store.close()
    first = min(chunk_files(tmp_path))  # steps 0-5
    path = tmp_path / "snapshots" / first
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    device, rec = restored(tmp_path, 50)
    (problem,) = rec.problems
    assert first in problem and "unreadable history chunk" in problem and "0..5" in problem
    assert (tmp_path / "snapshots" / (first + ".corrupt")).exists()
    assert [r[0] for r in device.history] == list(range(6, 20))  # steps
    np.testing.assert_array_equal(device.filter.mixture.means, live.filter.mixture.means)
    assert device.snapshot.steps == live.snapshot.steps


def test_a_deleted_device_loses_its_chunks(tmp_path, scans):
    store, _ = open_store(tmp_path)
    stepped_device(store, scans, 6, history=50, snapshot_at=(3, 6))
    assert chunk_files(tmp_path)
    store.log_delete("d")
    assert store.compact() >= 1
    assert chunk_files(tmp_path) == [] and not (tmp_path / "snapshots" / "d.snap").exists()
    store.close()
    assert recover(tmp_path).devices == []


def test_leftover_temp_snapshot_is_ignored(tmp_path, scans):
    store, _ = open_store(tmp_path)
    device = Device("d", CONFIG, 100, auto=False)
    store.log_create("d", CONFIG, auto=False, created_ns=device.created_ns)
    stepper = NumpyBatchStepper(CONFIG)
    for k, s in enumerate(scans[:5]):
        raw = make_batch("d", k + 1, s.ue_xy, s.detections, 1)
        store.log_batch("d", raw.seq, raw.SerializeToString())
        step(device, stepper, raw)
    assert store.write_snapshot(capture_device(device))
    store.close()
    tmp = tmp_path / "snapshots" / "d.snap.tmp"  # a crash after the temp write, before rename
    tmp.write_bytes(b"half a snapshot")
    rec = recover(tmp_path)
    assert rec.problems == [] and not tmp.exists()
    assert rec.devices[0].snapshot.last_seq == 5 and rec.devices[0].batches == []


def test_corrupt_snapshot_is_reported_and_the_log_replayed(tmp_path):
    store, _ = open_store(tmp_path)
    store.log_create("d", CONFIG, auto=False, created_ns=1)
    store.log_batch("d", 1, batch("d", 1).SerializeToString())
    store.close()
    snap = tmp_path / "snapshots" / "d.snap"
    snap.write_bytes(b"RMSNAP1\x00" + b"\x00" * 40)
    rec = recover(tmp_path)
    assert "unreadable snapshot" in rec.problems[0] and seqs(rec.devices[0]) == [1]
    assert (tmp_path / "snapshots" / "d.snap.corrupt").exists()


def test_stale_snapshots_are_not_written_and_deleted_devices_lose_theirs(tmp_path):
    store, _ = open_store(tmp_path)
    old = Device("d", CONFIG, 10, auto=False)
    store.log_create("d", CONFIG, auto=False, created_ns=old.created_ns)
    assert store.write_snapshot(capture_device(old))
    store.log_delete("d")
    assert not store.write_snapshot(capture_device(old))  # deleted meanwhile: not written
    assert store.compact() >= 1
    assert not (tmp_path / "snapshots" / "d.snap").exists()
    store.close()
    assert recover(tmp_path).devices == []


def test_compaction_keeps_what_a_snapshot_does_not_cover(tmp_path):
    store, _ = open_store(tmp_path, shards=1, segment_bytes=1)  # one record per segment
    for name in ("a", "b"):
        store.log_create(name, CONFIG, auto=False, created_ns=1)
    for seq in range(1, 4):
        for name in ("a", "b"):
            store.log_batch(name, seq, batch(name, seq).SerializeToString())
    snap = capture_device(Device("a", CONFIG, 10, auto=False))
    snap.created_ns, snap.last_seq = 1, 3
    assert store.write_snapshot(snap)
    # segments: a's CREATE (covered by a's snapshot: it goes), b's CREATE (not covered: it
    # and every later segment stay, a's covered batches too)
    assert store.compact() == 1
    store.close()
    rec = recover(tmp_path)
    devices = {d.device_id: d for d in rec}
    assert seqs(devices["a"]) == [] and seqs(devices["b"]) == [1, 2, 3]


# -- errors --------------------------------------------------------------------------------------


def test_unwritable_state_dir_raises_with_the_path(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    state = blocker / "sub"
    with pytest.raises(DurabilityError) as info:
        StateStore(state).recover()
    assert str(blocker) in info.value.path and info.value.errno is not None
    with pytest.raises(DurabilityError):
        StateStore("/proc/radarmap-state").recover()


def test_disk_full_refuses_every_later_append(tmp_path):
    store, _ = open_store(tmp_path, shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=1)
    store.log_batch("d", 1, batch("d", 1).SerializeToString())
    shard = store._shards[0]
    full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC, from the kernel
    saved = os.dup(shard.fd)
    os.dup2(full, shard.fd)
    with pytest.raises(DurabilityError) as info:
        store.log_batch("d", 2, batch("d", 2).SerializeToString())
    assert info.value.errno == 28 and info.value.path.endswith(".log")
    os.dup2(saved, shard.fd)
    for fd in (full, saved):
        os.close(fd)
    with pytest.raises(DurabilityError):  # the store stays failed
        store.log_batch("d", 3, batch("d", 3).SerializeToString())
    store.close()
    assert seqs(recover(tmp_path).devices[0]) == [1]


def test_disk_full_fails_the_waiters_of_queued_records(tmp_path):
    """With a flusher (interval, always) the write happens there: the append queues, and the
    failure reaches the waiter of the ticket and every later append."""
    store, _ = open_store(tmp_path, fsync="interval", interval_ms=1, shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=1)
    store.wait(store.log_batch("d", 1, batch("d", 1).SerializeToString()), timeout_s=10)
    shard = store._shards[0]
    full = os.open("/dev/full", os.O_WRONLY)
    saved = os.dup(shard.fd)
    os.dup2(full, shard.fd)
    ticket = store.log_batch("d", 2, batch("d", 2).SerializeToString())
    with pytest.raises(DurabilityError) as info:
        store.wait(ticket, timeout_s=10)
    assert info.value.errno == 28 and info.value.path.endswith(".log")
    os.dup2(saved, shard.fd)
    for fd in (full, saved):
        os.close(fd)
    with pytest.raises(DurabilityError):
        store.log_batch("d", 3, batch("d", 3).SerializeToString())
    store.close()
    assert seqs(recover(tmp_path).devices[0]) == [1]


@pytest.mark.parametrize("fsync", ["always", "interval"])
def test_flushed_records_keep_their_order_across_segment_rolls(tmp_path, fsync):
    store, _ = open_store(tmp_path, fsync=fsync, interval_ms=2, shards=2, segment_bytes=600)
    names = [f"dev-{k}" for k in range(5)]
    for name in names:
        store.log_create(name, CONFIG, auto=False, created_ns=1)
    tickets = []
    for seq in range(1, 41):
        for name in names:
            tickets.append(store.log_batch(name, seq, batch(name, seq).SerializeToString()))
        if seq % 10 == 0:
            store.wait(tickets[-1], timeout_s=10)
    store.close()
    assert all(store._durable(t) for t in tickets)
    assert len(os.listdir(tmp_path / "wal")) > 10  # rolled many times
    devices = {d.device_id: seqs(d) for d in recover(tmp_path).devices}
    assert devices == {name: list(range(1, 41)) for name in names}


# -- fsync policies ------------------------------------------------------------------------------


@pytest.fixture
def count_fsyncs(monkeypatch):
    calls = []
    real = os.fsync

    def fsync(fd):
        calls.append(fd)
        real(fd)

    monkeypatch.setattr(durability.os, "fsync", fsync)
    return calls


def test_policy_never_does_not_fsync(tmp_path, count_fsyncs):
    store, _ = open_store(tmp_path, fsync="never")
    before = len(count_fsyncs)  # creating wal/meta.json is always synced
    store.log_create("d", CONFIG, auto=False, created_ns=1)
    for seq in range(50):
        store.wait(store.log_batch("d", seq, b"x"), timeout_s=0)
    store.close()
    assert len(count_fsyncs) == before


def test_policy_always_fsyncs_before_a_wait_returns(tmp_path, count_fsyncs):
    store, _ = open_store(tmp_path, fsync="always", shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=1)
    before = len(count_fsyncs)
    for seq in range(20):
        ticket = store.log_batch("d", seq, b"x")
        store.wait(ticket, timeout_s=10)
        assert store._durable(ticket)
    assert len(count_fsyncs) - before >= 20  # nothing was acknowledged without its own fsync
    store.close()


def test_policy_interval_groups_commits(tmp_path, count_fsyncs):
    store, _ = open_store(tmp_path, fsync="interval", interval_ms=200, shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=1)
    t0 = time.monotonic()
    tickets = [store.log_batch("d", seq, b"x") for seq in range(200)]
    before = len(count_fsyncs)
    store.wait(tickets[-1], timeout_s=10)
    assert all(store._durable(t) for t in tickets)
    assert len(count_fsyncs) - before <= 3  # one group commit (or two) for 200 records
    assert time.monotonic() - t0 < 5
    store.close()


def test_wait_async_and_fsync_failure(tmp_path, monkeypatch):
    store, _ = open_store(tmp_path, fsync="always", shards=1)
    store.log_create("d", CONFIG, auto=False, created_ns=1)

    async def ack(seq):
        await store.wait_async(store.log_batch("d", seq, b"x"))

    async def many():
        await asyncio.wait_for(asyncio.gather(*(ack(s) for s in range(30))), 10)

    asyncio.run(many())

    def broken(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(durability.os, "fsync", broken)
    with pytest.raises(DurabilityError, match="fsync failed"):
        asyncio.run(asyncio.wait_for(ack(99), 10))
    with pytest.raises(DurabilityError):
        store.log_batch("d", 100, b"x")
    monkeypatch.undo()
    store.close()


def test_bad_arguments():
    with pytest.raises(ValueError, match="fsync"):
        StateStore("/tmp/x", fsync="sometimes")
    with pytest.raises(ValueError, match="shards"):
        StateStore("/tmp/x", shards=0)


def test_snapshots_of_many_devices_are_captured_in_slices_and_restore_every_device(tmp_path, scans):
    """More devices than one capture slice (SNAPSHOT_SLICE_DEVICES): every changed device is
    snapshotted once, the log is compacted, and a restart restores every map as it was."""
    from radarmap.service.config import ServiceConfig
    from radarmap.service.server import SNAPSHOT_SLICE_DEVICES, ServiceThread
    from radarmap_client import RadarmapClient

    n_devices = 2 * SNAPSHOT_SLICE_DEVICES + 5
    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0", zenoh_mode="off", state_dir=str(tmp_path), log_level="ERROR"
    )
    batches = [
        make_batch(f"snap-{i:03d}", k + 1, s.ue_xy, s.detections)
        for i in range(n_devices)
        for k, s in enumerate(scans[i % 7 : i % 7 + 3])
    ]
    svc = ServiceThread(cfg).start()
    try:
        with RadarmapClient(svc.target, timeout_s=30) as c:
            c.stream(batches)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # accepted is not applied: wait for the steps
                before = {d.device_id: d.steps for d in c.list_devices().devices}
                if sum(before.values()) == len(batches):
                    break
                time.sleep(0.05)
        loop = svc.service.loop
        written = asyncio.run_coroutine_threadsafe(svc.service.snapshot_now(), loop).result(60)
        again = asyncio.run_coroutine_threadsafe(svc.service.snapshot_now(), loop).result(60)
    finally:
        svc.stop()
    assert written == n_devices and again == 0  # nothing changed since
    assert before == {f"snap-{i:03d}": 3 for i in range(n_devices)}
    recovery = recover(tmp_path)
    assert all(d.snapshot is not None and not d.batches for d in recovery.devices)
    svc = ServiceThread(cfg).start()
    try:
        with RadarmapClient(svc.target, timeout_s=30) as c:
            after = {d.device_id: d.steps for d in c.list_devices().devices}
    finally:
        svc.stop()
    assert after == before


def test_rolling_snapshots_take_the_devices_snapshotted_longest_ago_first(tmp_path, scans):
    """The snapshot loop's rounds (``snapshot_now(limit=...)``): each takes the changed devices
    whose snapshot is oldest, so successive rounds cover every device once before any twice."""
    from radarmap.service.config import ServiceConfig
    from radarmap.service.server import ServiceThread
    from radarmap_client import RadarmapClient

    cfg = ServiceConfig(
        grpc_address="127.0.0.1:0",
        zenoh_mode="off",
        state_dir=str(tmp_path),
        log_level="ERROR",
        snapshot_interval_s=3600.0,  # no round of its own during the test
    )
    ids = [f"roll-{i}" for i in range(10)]
    svc = ServiceThread(cfg).start()
    try:
        with RadarmapClient(svc.target, timeout_s=30) as c:

            def push_and_wait(device_ids: list[str], seq: int) -> None:
                for i, d in enumerate(device_ids):
                    s = scans[i]
                    c.push(make_batch(d, seq, s.ue_xy, s.detections))
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    steps = {d.device_id: d.steps for d in c.list_devices().devices}
                    if all(steps[d] == seq for d in device_ids):
                        return
                    time.sleep(0.02)

            push_and_wait(ids, 1)
            loop = svc.service.loop

            def round_(limit: int) -> set[str]:
                before = {d: svc.core.devices[d].snapshot_time for d in ids}
                n = asyncio.run_coroutine_threadsafe(
                    svc.service.snapshot_now(limit=limit, compact=False), loop
                ).result(60)
                taken = {d for d in ids if svc.core.devices[d].snapshot_time != before[d]}
                assert len(taken) == n
                return taken

            rounds = [round_(4), round_(4), round_(4), round_(4)]
            assert [len(r) for r in rounds] == [4, 4, 2, 0]
            assert set().union(*rounds) == set(ids)
            push_and_wait([ids[0], ids[9]], 2)  # changed again: the only candidates
            assert round_(1) | round_(1) == {ids[0], ids[9]}
    finally:
        svc.stop()
