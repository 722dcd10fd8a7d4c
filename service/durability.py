"""Durable state: a write-ahead log of accepted input and atomic per-device snapshots.

Layout of a state directory::

    state_dir/
      wal/meta.json               {"format": 1, "shards": N} (fixed when the dir is created)
      wal/SS-NNNNNNNN.log          segment NNNNNNNN of shard SS
      snapshots/<device_id>.snap   the latest snapshot of one device
      snapshots/<device_id>.<incarnation>.<first>-<last>.hist
                                   a chunk of its landmark history (steps first..last)

**Write-ahead log, per shard.** A device's records all go to shard ``crc32(device_id) % N``,
so its records are totally ordered in that shard's segments; one fsync covers every device of
the shard (per-device files would need one fsync per device per group commit). A segment
starts with the 8-byte magic ``RMWAL1\\n\\0``, then records, each framed as::

    u32 length | u32 crc32(length bytes + payload) | payload
    payload = u8 kind | u64 incarnation | u64 seq | u8 len(device_id) | device_id | body

``kind`` is BATCH (body: the serialized DetectionBatch), CREATE (body: JSON with the PhdConfig,
auto-creation flag) or DELETE (no body). ``incarnation`` is the device's ``created_ns``: a
device deleted and created again is a new incarnation, and recovery keeps only the last one.
New segments are started at open and whenever the active one passes ``segment_bytes``;
records are never appended to a segment written by an earlier process.

**fsync policy** (``fsync=``):

* ``always``: a flusher thread writes and fsyncs as soon as a record is appended; records
  appended while an fsync runs share the next write and fsync. An acknowledgement must wait
  for :meth:`StateStore.wait` / :meth:`StateStore.wait_async` of the record's ticket, so
  nothing acknowledged is lost on a power failure.
* ``interval``: group commit: at most one write and fsync per shard every ``interval_ms``; the
  acknowledgement also waits for the fsync that covers its record (adds up to ``interval_ms``
  of latency, amortises fsync over every record of the interval).
* ``never``: records go to the OS page cache only (one ``write`` each, so they survive a crash
  of the process but not of the machine); tickets are durable at once. For tests and benches.

**Snapshots.** :func:`capture_device` copies a device's whole state (filter mixture, UE
position, birth counter, steps, last applied seq, config, landmark history, OnlineMap counters
and the published map); :meth:`StateStore.write_snapshot` writes its arrays (no pickle; see
:func:`_pack_arrays`, ``.npz`` files of earlier versions are still read) behind an 8-byte
magic and a CRC32, atomically: temp file, fsync, rename, fsync of the
directory. Leftover ``*.tmp`` files (a crash mid-snapshot) are removed at recovery.

**History chunks.** The landmark history (up to ``history_steps`` rows per device, the bulk of
a snapshot: ~2 MB at 2 000 steps) is not rewritten by every snapshot. Each snapshot writes only
the history rows recorded since the device's previous one, as a chunk file (same framing, magic
``RMHIST1``), and lists the chunks it needs with the step range of each; chunks wholly older
than the bounded history are deleted after the snapshot's rename, and when a device would need
more than ``MAX_HISTORY_CHUNKS`` chunks its whole history is written as one. A chunk is
written (and fsynced) before the snapshot that names it, so a crash leaves at worst an
unreferenced chunk, removed at recovery. A chunk that cannot be read is reported in
``Recovery.problems``; the device is restored without those history rows (its filter state
and published map are in the snapshot itself).

**Compaction.** :meth:`StateStore.compact` starts a new segment and deletes the oldest segments
whose every record is covered: a batch of the device's current incarnation with seq <= its
snapshot's last applied seq, a CREATE of an incarnation that has a snapshot, or any record of a
deleted (or replaced) incarnation. Only a prefix of a shard's segments is deleted, so a DELETE
record outlives every older record of its device.

**Recovery.** :func:`recover` (or :meth:`StateStore.recover`) reads every segment in order,
checks each frame, cuts a segment at its first bad frame (a short header, a length over
``MAX_RECORD``, a short payload or a CRC mismatch: a crash mid-write) by truncating the file at
the last good record, reports each cut in ``Recovery.problems`` (and logs it), and never applies
a bad record. It returns, per live device, its snapshot (or None) and the batches after it in
seq order; the caller replays them through its normal ingestion path *without* logging them
again.

**Errors.** Any failure to create, write or fsync (an unwritable directory, ENOSPC, EIO) raises
:class:`DurabilityError` naming the path; after a write or fsync failure the store refuses every
later append (an fsync error cannot be retried safely), so the caller answers UNAVAILABLE
instead of acknowledging what it cannot keep. With ``always`` and ``interval`` a record is
written by the flusher, so a write failure reaches the waiters of its ticket (and every later
append), not the append itself: the service may have applied that batch in memory, but it never
acknowledges it, and after a restart it is not there. Restart after fixing the disk; recovery
cuts any torn tail.
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import logging
import math
import os
import re
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from google.protobuf.message import DecodeError

from radarmap.filter import FilterState, GaussianMixture, PhdConfig
from radarmap.mapping import HistoryRef, LandmarkTable, OnlineMap
from radarmap.service.core import MapSnapshot
from radarmap_client.v1 import types_pb2

log = logging.getLogger("radarmap.service.durability")

FsyncPolicy = Literal["always", "interval", "never"]
FSYNC_POLICIES = ("always", "interval", "never")

SEGMENT_MAGIC = b"RMWAL1\n\x00"
SNAPSHOT_MAGIC = b"RMSNAP1\x00"
HISTORY_MAGIC = b"RMHIST1\x00"
ARRAYS_MAGIC = b"RMARR1\x00\x00"
MAX_HISTORY_CHUNKS = 8
"""A device needing more history chunks than this gets its whole history as one chunk."""
MAX_RECORD = 64 * 1024 * 1024
"""Largest payload accepted when reading; a longer length field is a corrupt frame."""

KIND_BATCH, KIND_CREATE, KIND_DELETE = 1, 2, 3
_FRAME = struct.Struct("<II")
_LENGTH = struct.Struct("<I")
_RECORD = struct.Struct("<BQQB")
_SNAP_HEAD = struct.Struct("<8sI")
_SEGMENT_RE = re.compile(r"^(\d{2})-(\d{8})\.log$")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_NO_SEQ = -1
"""``last_seq`` of a snapshot taken before the device's first applied batch."""

Ticket = tuple[int, int]
"""(shard, record number): what :meth:`StateStore.wait` waits for."""


class DurabilityError(Exception):
    """The state directory cannot keep what it is given (unwritable, ENOSPC, EIO, ...)."""

    def __init__(self, path: str | os.PathLike, message: str, errno: int | None = None) -> None:
        super().__init__(f"{os.fspath(path)}: {message}")
        self.path = os.fspath(path)
        self.errno = errno


# -- config and snapshot codecs ------------------------------------------------------------------


def config_to_json(config: PhdConfig) -> dict[str, Any]:
    """A PhdConfig as a JSON-ready dict (arrays as nested lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        out[f.name] = value.tolist() if isinstance(value, np.ndarray) else value
    return out


def config_from_json(data: dict[str, Any]) -> PhdConfig:
    """The PhdConfig of :func:`config_to_json`; fields this version lacks are ignored."""
    names = {f.name for f in dataclasses.fields(PhdConfig)}
    kwargs = {k: v for k, v in data.items() if k in names}
    if "measurement_cov" in kwargs:
        kwargs["measurement_cov"] = np.asarray(kwargs["measurement_cov"], dtype=np.float64)
    return PhdConfig(**kwargs)


@dataclass
class DeviceSnapshot:
    """Everything needed to rebuild one device as it was after ``filter.steps`` steps.

    ``last_seq`` is the seq of the last applied batch (-1 before the first); ``recent_seqs``
    the applied seqs the device remembers to acknowledge duplicates (<= ``last_seq``).
    """

    device_id: str
    created_ns: int
    auto_created: bool
    config: PhdConfig
    last_seq: int
    filter: FilterState
    history: list[HistoryRef]  # ref[0]: the step
    online: OnlineMap
    map: MapSnapshot
    recent_seqs: list[int] = field(default_factory=list)
    duplicates: int = 0
    rejected: int = 0
    history_chunks: list[tuple[str, int, int]] = field(default_factory=list)
    """(file name, first step, last step) of the chunks holding ``history`` on disk; empty: the
    history is in the snapshot file itself."""
    history_span: tuple[int, int] | None = None
    """(first, last) step of ``history`` as captured (None: empty), read back with the chunks."""


def capture_device(device: Any) -> DeviceSnapshot:
    """A consistent copy of a ``radarmap.service.core.Device``.

    Call it where no filter step of the device runs (on the step worker thread, between steps):
    the filter state, history and OnlineMap are written there. Only arrays that later steps
    mutate are copied; the history rows and the published map are immutable once recorded.
    """
    state: FilterState = device.filter
    last_seq = int(device.snapshot.last_seq) if state.steps > 0 else _NO_SEQ
    online = OnlineMap.from_arrays(device.online.config, device.online.to_arrays())
    recent = device.recent.copy()  # deque.copy is one C call: atomic w.r.t. the loop thread
    return DeviceSnapshot(
        device_id=device.device_id,
        created_ns=int(device.created_ns),
        auto_created=bool(device.auto_created),
        config=device.config,
        last_seq=last_seq,
        filter=FilterState(
            mixture=state.mixture.copy(),
            ue_xy=None if state.ue_xy is None else np.array(state.ue_xy, dtype=np.float64),
            next_birth_id=int(state.next_birth_id),
            steps=int(state.steps),
        ),
        history=list(device.history),
        online=online,
        map=device.snapshot,
        recent_seqs=[int(s) for s in recent if int(s) <= last_seq],
        duplicates=int(device.duplicates),
        rejected=int(device.rejected),
    )


def restore_device(device: Any, snap: DeviceSnapshot) -> None:
    """Put a snapshot's state into a freshly constructed ``Device`` of the same id and config.

    Batches logged after the snapshot are then replayed through the normal ingestion path.
    """
    if device.device_id != snap.device_id:
        raise ValueError(f"device_id: snapshot of {snap.device_id!r} for {device.device_id!r}")
    device.created_ns = snap.created_ns
    device.auto_created = snap.auto_created
    device.filter = snap.filter
    device.history.clear()
    device.history.extend(snap.history)
    device.online = snap.online
    device.snapshot = snap.map
    device.last_accepted = snap.last_seq if snap.last_seq != _NO_SEQ else None
    device.recent.clear()
    device.recent.extend(snap.recent_seqs)
    device.recent_set = set(snap.recent_seqs)
    device.duplicates = snap.duplicates
    device.rejected = snap.rejected


def _history_arrays(h: list[HistoryRef]) -> dict[str, np.ndarray]:
    table = LandmarkTable.from_refs(h)
    return {
        "h_step": table.steps,
        "h_ue": table.ue_xy,
        "h_count": np.bincount(table.owner, minlength=len(h)).astype(np.int64),
        "h_birth": table.birth_ids,
        "h_types": table.types,
        "h_xy": table.xy,
        "h_covs": table.covs,
        "h_weights": table.weights,
    }


def _history_from_arrays(a: dict[str, np.ndarray]) -> list[HistoryRef]:
    """References to the read arrays themselves (no copy, no array per row)."""
    steps = a["h_step"]
    table = LandmarkTable(
        steps=steps,
        ue_xy=a["h_ue"].reshape(-1, 2),
        owner=np.repeat(np.arange(len(steps)), a["h_count"]),
        birth_ids=a["h_birth"],
        types=a["h_types"],
        xy=a["h_xy"].reshape(-1, 2),
        covs=a["h_covs"].reshape(-1, 2, 2),
        weights=a["h_weights"],
    )
    return table.history_refs()


def _pack_arrays(arrays: dict[str, np.ndarray]) -> bytes:
    """Named arrays as ``ARRAYS_MAGIC``, the length of a JSON header, the header (name, dtype,
    shape per array) and the arrays' bytes back to back: what ``np.savez`` kept, at ~1/5 of its
    cost (its zip archive took ~1.5 ms per file here, half of a snapshot; bench/RESULTS.md)."""
    header, data = [], []
    for name, value in arrays.items():
        a = np.ascontiguousarray(value)
        if a.dtype.hasobject:
            raise ValueError(f"{name}: object arrays are not stored")
        header.append([name, a.dtype.str, list(a.shape)])
        data.append(a.reshape(-1).view(np.uint8))
    head = json.dumps(header).encode()
    return b"".join([ARRAYS_MAGIC, _LENGTH.pack(len(head)), head, *data])


def _unpack_arrays(body: bytes, what: str) -> dict[str, np.ndarray]:
    """The arrays of :func:`_pack_arrays` (writable copies), or of an ``.npz`` archive (the
    format before it, still read); ValueError when the body is neither."""
    if body.startswith(b"PK"):
        with np.load(io.BytesIO(body), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    start = len(ARRAYS_MAGIC) + _LENGTH.size
    if not body.startswith(ARRAYS_MAGIC) or len(body) < start:
        raise ValueError(f"{what}: not an array container")
    (n,) = _LENGTH.unpack_from(body, len(ARRAYS_MAGIC))
    try:
        header = json.loads(body[start : start + n])
        buf, offset, out = bytearray(body), start + n, {}
        for name, dtype_str, shape in header:
            dtype = np.dtype(dtype_str)
            count = math.prod(shape)
            if dtype.hasobject or count < 0 or offset + count * dtype.itemsize > len(buf):
                raise ValueError(f"array {name!r} does not fit")
            out[name] = np.frombuffer(buf, dtype, count, offset).reshape(shape)
            offset += count * dtype.itemsize
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: bad array container ({exc})") from None
    if offset != len(buf):
        raise ValueError(f"{what}: {len(buf) - offset} bytes after the last array")
    return out


def _framed(magic: bytes, arrays: dict[str, np.ndarray]) -> bytes:
    body = _pack_arrays(arrays)
    return _SNAP_HEAD.pack(magic, zlib.crc32(body)) + body


def _unframed(magic: bytes, data: bytes, what: str) -> dict[str, np.ndarray]:
    if len(data) < _SNAP_HEAD.size:
        raise ValueError(f"{what}: truncated header")
    found, crc = _SNAP_HEAD.unpack_from(data)
    body = data[_SNAP_HEAD.size :]
    if found != magic:
        raise ValueError(f"{what}: bad magic")
    if zlib.crc32(body) != crc:
        raise ValueError(f"{what}: CRC mismatch")
    return _unpack_arrays(body, what)


def encode_history(history: list[HistoryRef]) -> bytes:
    """A history chunk file's bytes: magic, CRC32, the rows' arrays (:func:`_pack_arrays`)."""
    return _framed(HISTORY_MAGIC, _history_arrays(history))


def decode_history(data: bytes) -> list[HistoryRef]:
    """The rows of :func:`encode_history`; ValueError when the bytes are not a chunk."""
    return _history_from_arrays(_unframed(HISTORY_MAGIC, data, "history chunk"))


def history_chunk_name(device_id: str, incarnation: int, first_step: int, last_step: int) -> str:
    """File name of a chunk of ``device_id``'s history holding steps first..last."""
    return f"{device_id}.{incarnation}.{first_step:012d}-{last_step:012d}.hist"


def _is_history_chunk(name: str) -> bool:
    """Whether a file name is one of :func:`history_chunk_name`."""
    parts = name.rsplit(".", 3)
    return len(parts) == 4 and parts[3] == "hist" and parts[1].isdigit()


def encode_snapshot(snap: DeviceSnapshot) -> bytes:
    """The snapshot file's bytes: magic, CRC32 of the rest, the arrays (:func:`_pack_arrays`).

    With ``snap.history_chunks`` the history is named by its chunk files (module docstring,
    *History chunks*) instead of being stored in the archive."""
    arrays: dict[str, np.ndarray] = {}
    mix = snap.filter.mixture
    arrays.update(
        f_weights=mix.weights,
        f_means=mix.means,
        f_covs=mix.covs,
        f_types=mix.types,
        f_birth_ids=mix.birth_ids,
    )
    if snap.filter.ue_xy is not None:
        arrays["f_ue"] = np.asarray(snap.filter.ue_xy, dtype=np.float64)
    if not snap.history_chunks:
        arrays.update(_history_arrays(snap.history))
    arrays.update({f"o_{k}": v for k, v in snap.online.to_arrays().items()})
    map_meta: dict[str, Any] = {}
    for f in dataclasses.fields(snap.map):
        value = getattr(snap.map, f.name)
        if isinstance(value, np.ndarray):
            arrays[f"m_{f.name}"] = value
        else:
            map_meta[f.name] = value
    meta = {
        "format": 1,
        "device_id": snap.device_id,
        "created_ns": snap.created_ns,
        "auto_created": snap.auto_created,
        "config": config_to_json(snap.config),
        "last_seq": snap.last_seq,
        "next_birth_id": int(snap.filter.next_birth_id),
        "steps": int(snap.filter.steps),
        "recent_seqs": snap.recent_seqs,
        "duplicates": snap.duplicates,
        "rejected": snap.rejected,
        "map": map_meta,
        "history_chunks": [list(c) for c in snap.history_chunks],
        "history_span": [row[0] for row in snap.history[:1] + snap.history[-1:]],
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    return _framed(SNAPSHOT_MAGIC, arrays)


def decode_snapshot(data: bytes) -> DeviceSnapshot:
    """The snapshot of :func:`encode_snapshot`; ValueError when the bytes are not one. A
    snapshot with history chunks comes back with an empty ``history`` (``history_chunks`` and
    ``history_span`` say what to read: :func:`_attach_history`)."""
    a = _unframed(SNAPSHOT_MAGIC, data, "snapshot")
    meta = json.loads(a.pop("meta").tobytes())
    config = config_from_json(meta["config"])
    mixture = GaussianMixture(
        a["f_weights"], a["f_means"], a["f_covs"], a["f_types"], a["f_birth_ids"]
    )
    state = FilterState(mixture, a.get("f_ue"), int(meta["next_birth_id"]), int(meta["steps"]))
    chunks = [(str(n), int(lo), int(hi)) for n, lo, hi in meta.get("history_chunks", [])]
    history = [] if chunks else _history_from_arrays(a)
    span = meta.get("history_span", [])
    online = OnlineMap.from_arrays(config, {k[2:]: v for k, v in a.items() if k[:2] == "o_"})
    names = {f.name for f in dataclasses.fields(MapSnapshot)}
    map_kwargs = {k: v for k, v in meta["map"].items() if k in names}
    map_kwargs.update({k[2:]: v for k, v in a.items() if k.startswith("m_") and k[2:] in names})
    return DeviceSnapshot(
        device_id=meta["device_id"],
        created_ns=int(meta["created_ns"]),
        auto_created=bool(meta["auto_created"]),
        config=config,
        last_seq=int(meta["last_seq"]),
        filter=state,
        history=history,
        online=online,
        map=MapSnapshot(**map_kwargs),
        recent_seqs=[int(s) for s in meta["recent_seqs"]],
        duplicates=int(meta["duplicates"]),
        rejected=int(meta["rejected"]),
        history_chunks=chunks,
        history_span=(int(span[0]), int(span[-1])) if span else None,
    )


# -- recovery ------------------------------------------------------------------------------------


@dataclass
class Record:
    """One decoded log record."""

    kind: int
    incarnation: int
    seq: int
    device_id: str
    body: bytes


@dataclass
class RecoveredDevice:
    """A live device found in the state directory.

    ``snapshot`` is its latest snapshot (None when it has none); ``batches`` the logged
    batches after the snapshot, in seq order; ``config``, ``auto_created`` and ``created_ns``
    describe the incarnation (from its CREATE record, else from the snapshot).
    """

    device_id: str
    snapshot: DeviceSnapshot | None
    batches: list[types_pb2.DetectionBatch]
    config: PhdConfig
    auto_created: bool
    created_ns: int


@dataclass
class Recovery:
    """What :func:`recover` found: the live devices (iterate it) and the problems it fixed."""

    devices: list[RecoveredDevice] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def __iter__(self) -> Iterator[RecoveredDevice]:
        return iter(self.devices)


@dataclass
class _Segment:
    path: str
    number: int
    entries: dict[str, tuple[int, int]] = field(default_factory=dict)
    """device id -> (incarnation, highest seq) of its records here (-1: CREATE, -2: DELETE)."""


_DELETE_SEQ = -2


def _note(entries: dict[str, tuple[int, int]], rec: Record) -> None:
    """Fold one record into a segment's coverage entries."""
    seq = {KIND_BATCH: rec.seq, KIND_CREATE: _NO_SEQ, KIND_DELETE: _DELETE_SEQ}[rec.kind]
    old = entries.get(rec.device_id)
    if old is not None and old[0] == rec.incarnation and rec.kind == KIND_BATCH:
        seq = max(seq, old[1])
    entries[rec.device_id] = (rec.incarnation, seq)


def _decode_payload(payload: bytes) -> Record:
    kind, incarnation, seq, n = _RECORD.unpack_from(payload)
    start = _RECORD.size
    device_id = payload[start : start + n].decode()
    return Record(kind, incarnation, seq, device_id, payload[start + n :])


def _read_segment(path: str, problems: list[str]) -> list[Record]:
    """Every good record of one segment; a bad tail is reported and truncated away."""
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) < len(SEGMENT_MAGIC) or data[: len(SEGMENT_MAGIC)] != SEGMENT_MAGIC:
        if SEGMENT_MAGIC.startswith(data):  # torn while being created: holds nothing
            problems.append(f"{path}: torn segment header ({len(data)} bytes), removed")
            os.remove(path)
            return []
        problems.append(f"{path}: not a segment (bad magic), renamed to .corrupt")
        os.replace(path, path + ".corrupt")
        return []
    records = []
    pos = len(SEGMENT_MAGIC)
    reason = None
    while pos < len(data):
        if len(data) - pos < _FRAME.size:
            reason = "truncated frame header"
            break
        length, crc = _FRAME.unpack_from(data, pos)
        end = pos + _FRAME.size + length
        if length < _RECORD.size or length > MAX_RECORD:
            reason = f"bad record length {length}"
            break
        if end > len(data):
            reason = "truncated record"
            break
        payload = data[pos + _FRAME.size : end]
        if zlib.crc32(payload, zlib.crc32(_LENGTH.pack(length))) != crc:
            reason = "CRC mismatch"
            break
        try:
            rec = _decode_payload(payload)
        except (struct.error, UnicodeDecodeError):
            reason = "undecodable record"
            break
        if rec.kind not in (KIND_BATCH, KIND_CREATE, KIND_DELETE):
            reason = f"unknown record kind {rec.kind}"
            break
        records.append(rec)
        pos = end
    if reason is not None:
        problems.append(
            f"{path}: {reason} at offset {pos}; cut {len(data) - pos} bytes "
            f"after {len(records)} good records"
        )
        with open(path, "r+b") as fh:
            fh.truncate(pos)
            fh.flush()
            os.fsync(fh.fileno())
    return records


def _snapshot_path(state_dir: str, device_id: str) -> str:
    if not _SAFE_ID.fullmatch(device_id):
        raise ValueError(f"device_id: {device_id!r} is not a safe file name")
    return os.path.join(state_dir, "snapshots", device_id + ".snap")


def _attach_history(folder: str, snap: DeviceSnapshot, problems: list[str]) -> None:
    """Read the history chunks a snapshot names into ``snap.history`` (the rows of its span);
    an unreadable chunk is reported and its rows are left out."""
    if snap.history_span is None:
        return
    first, last = snap.history_span
    rows: list[HistoryRef] = []
    readable = []
    for name, lo, hi in snap.history_chunks:
        path = os.path.join(folder, name)
        try:
            with open(path, "rb") as fh:
                rows.extend(r for r in decode_history(fh.read()) if first <= r[0] <= last)
            readable.append((name, lo, hi))
        except (ValueError, KeyError, OSError) as exc:
            problems.append(
                f"{path}: unreadable history chunk ({exc}), renamed to .corrupt; device "
                f"{snap.device_id!r} is restored without its history rows of steps {lo}..{hi}"
            )
            if os.path.exists(path):
                os.replace(path, path + ".corrupt")
    snap.history, snap.history_chunks = rows, readable


def _remove_unreferenced_chunks(state_dir: str, live: dict[str, DeviceSnapshot]) -> None:
    """Delete the history chunks no surviving snapshot names (a crash between a chunk's write
    and its snapshot's rename, or before old chunks were deleted; deleted devices)."""
    folder = os.path.join(state_dir, "snapshots")
    named = {c[0] for snap in live.values() for c in snap.history_chunks}
    for name in os.listdir(folder):
        if _is_history_chunk(name) and name not in named:
            log.info("removing an unreferenced history chunk", extra={"file": name})
            os.remove(os.path.join(folder, name))


def _load_snapshots(state_dir: str, problems: list[str]) -> dict[str, DeviceSnapshot]:
    out: dict[str, DeviceSnapshot] = {}
    folder = os.path.join(state_dir, "snapshots")
    if not os.path.isdir(folder):
        return out
    for name in sorted(os.listdir(folder)):
        path = os.path.join(folder, name)
        if name.endswith(".tmp"):  # a snapshot interrupted before its rename: never complete
            log.info("removing an unfinished snapshot", extra={"path": path})
            os.remove(path)
            continue
        if not name.endswith(".snap"):
            continue
        try:
            with open(path, "rb") as fh:
                snap = decode_snapshot(fh.read())
        except (ValueError, KeyError, OSError) as exc:
            problems.append(f"{path}: unreadable snapshot ({exc}), renamed to .corrupt")
            os.replace(path, path + ".corrupt")
            continue
        if snap.device_id + ".snap" != name:
            problems.append(f"{path}: holds device {snap.device_id!r}, ignored")
            continue
        _attach_history(folder, snap, problems)
        out[snap.device_id] = snap
    return out


def _segments(state_dir: str) -> dict[int, list[_Segment]]:
    folder = os.path.join(state_dir, "wal")
    out: dict[int, list[_Segment]] = {}
    if not os.path.isdir(folder):
        return out
    for name in os.listdir(folder):
        m = _SEGMENT_RE.match(name)
        if m:
            seg = _Segment(os.path.join(folder, name), int(m.group(2)))
            out.setdefault(int(m.group(1)), []).append(seg)
    for segs in out.values():
        segs.sort(key=lambda s: s.number)
    return out


def _scan(state_dir: str) -> tuple[Recovery, dict[int, list[_Segment]], dict[str, int]]:
    """Recovery, the surviving segments with their coverage entries, and the incarnations."""
    result = Recovery()
    problems = result.problems
    snapshots = _load_snapshots(state_dir, problems)
    segments = _segments(state_dir)
    events: dict[str, list[Record]] = {}
    for shard in sorted(segments):
        kept = []
        for seg in segments[shard]:
            for rec in _read_segment(seg.path, problems):
                _note(seg.entries, rec)
                events.setdefault(rec.device_id, []).append(rec)
            if os.path.exists(seg.path):
                kept.append(seg)
        segments[shard] = kept
    incarnations: dict[str, int] = {}
    for device_id in sorted(set(events) | set(snapshots)):
        evs = events.get(device_id, [])
        snap = snapshots.get(device_id)
        creates = [e for e in evs if e.kind == KIND_CREATE]
        create = creates[-1] if creates else None
        if create is not None:
            incarnation = create.incarnation
        elif snap is not None:
            incarnation = snap.created_ns
        else:
            problems.append(f"device {device_id!r}: records without a CREATE or a snapshot")
            continue
        if snap is not None and snap.created_ns != incarnation:
            os.remove(_snapshot_path(state_dir, device_id))  # of an earlier incarnation
            del snapshots[device_id]
            snap = None
        if any(e.kind == KIND_DELETE and e.incarnation == incarnation for e in evs):
            if snap is not None:
                os.remove(_snapshot_path(state_dir, device_id))
                del snapshots[device_id]
            continue
        after = snap.last_seq if snap is not None else _NO_SEQ
        by_seq: dict[int, Record] = {}
        for e in evs:
            if e.kind == KIND_BATCH and e.incarnation == incarnation and e.seq > after:
                by_seq.setdefault(e.seq, e)
        batches = []
        for seq in sorted(by_seq):
            try:
                batches.append(types_pb2.DetectionBatch.FromString(by_seq[seq].body))
            except DecodeError as exc:  # CRC-valid but not a batch: a writer bug, never applied
                problems.append(f"device {device_id!r}: seq {seq} is not a DetectionBatch ({exc})")
        if create is not None:
            meta = json.loads(create.body)
            config, auto = config_from_json(meta["config"]), bool(meta["auto"])
        else:
            assert snap is not None
            config, auto = snap.config, snap.auto_created
        result.devices.append(RecoveredDevice(device_id, snap, batches, config, auto, incarnation))
        incarnations[device_id] = incarnation
    if os.path.isdir(os.path.join(state_dir, "snapshots")):
        _remove_unreferenced_chunks(state_dir, snapshots)
    for problem in problems:
        log.warning("recovery problem", extra={"problem": problem})
    return result, segments, incarnations


def recover(state_dir: str | os.PathLike) -> Recovery:
    """Read a state directory: live devices, their snapshots and the batches after them.

    Bad log tails are truncated, leftover snapshot temp files removed, and each problem
    reported in ``Recovery.problems`` (and logged). Raises DurabilityError when the directory
    cannot be read or repaired.
    """
    try:
        return _scan(os.fspath(state_dir))[0]
    except OSError as exc:
        raise DurabilityError(
            exc.filename or state_dir, exc.strerror or str(exc), exc.errno
        ) from exc


# -- the store -----------------------------------------------------------------------------------


def _atomic_write(path: str, data: bytes, sync: bool, what: str) -> None:
    """``data`` into ``path`` by a temp file and a rename (``sync``: fsync of the file before
    the rename and of the directory after it); DurabilityError naming the path on failure."""
    tmp = path + ".tmp"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            if sync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
        if sync:
            _fsync_dir(os.path.dirname(path))
    except OSError as exc:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise DurabilityError(path, f"{what} write failed: {exc}", exc.errno) from exc


def _fsync_dir(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Shard:
    """One WAL shard. ``lock`` guards the appended records not yet written (``queued``) and
    the ticket counter; ``io_lock`` (taken before ``lock`` where both are) guards the file:
    the segments, the active one's descriptor and offset, and ``flushed``."""

    def __init__(self, index: int, segments: list[_Segment]) -> None:
        self.index = index
        self.lock = threading.Lock()
        self.io_lock = threading.Lock()
        self.segments = segments  # oldest first; the last is the active one once opened
        self.fd = -1
        self.offset = 0
        self.queued: list[bytes] = []  # frames appended, not yet written to the segment
        self.queued_records: list[Record] = []  # their coverage entries (bodies left out)
        self.written = 0  # records appended (the last ticket's number)
        self.flushed = 0  # records written to the segment file
        self.synced = 0  # records known to be on stable storage


@dataclass
class _Live:
    incarnation: int
    snapshot_seq: int | None = None  # last_seq of the written snapshot of this incarnation


class StateStore:
    """The write-ahead log and the snapshots of one state directory.

    Use: ``store = StateStore(dir, fsync="interval")``, ``recovery = store.recover()`` (replay
    it), then per accepted input ``ticket = store.log_batch(...)`` and acknowledge after
    ``await store.wait_async(ticket)``. Thread-safe.
    """

    def __init__(
        self,
        state_dir: str | os.PathLike,
        fsync: FsyncPolicy = "interval",
        interval_ms: float = 5.0,
        shards: int = 4,
        segment_bytes: int = 64 * 1024 * 1024,
    ) -> None:
        if fsync not in FSYNC_POLICIES:
            raise ValueError(f"fsync: must be one of {FSYNC_POLICIES}, got {fsync!r}")
        if not interval_ms >= 0:
            raise ValueError("interval_ms: must be >= 0")
        if shards < 1 or shards > 99:
            raise ValueError("shards: must be in 1..99")
        self.state_dir = os.fspath(state_dir)
        self.policy = fsync
        self.interval_s = interval_ms / 1000.0 if fsync == "interval" else 0.0
        self.segment_bytes = segment_bytes
        self._requested_shards = shards
        self._shards: list[_Shard] = []
        self._live: dict[str, _Live] = {}
        self._doomed: dict[str, Ticket] = {}  # deleted: snapshot file to remove
        self._history: dict[str, tuple[int, list[tuple[str, int, int]]]] = {}
        """Per device: (incarnation, history chunks named by its latest written snapshot)."""
        self._history_lock = threading.Lock()
        self._cond = threading.Condition()
        self._waiters: list[tuple[Ticket, asyncio.AbstractEventLoop, asyncio.Future]] = []
        self._failed: DurabilityError | None = None
        self._closing = False
        self._flusher: threading.Thread | None = None

    # -- setup ---------------------------------------------------------------------------------
    def _wal_dir(self) -> str:
        return os.path.join(self.state_dir, "wal")

    def _shard_count(self) -> int:
        """The shard count fixed in wal/meta.json (written now for a new directory)."""
        meta_path = os.path.join(self._wal_dir(), "meta.json")
        if os.path.exists(meta_path):
            with open(meta_path) as fh:
                count = int(json.load(fh)["shards"])
            if count != self._requested_shards:
                log.warning(
                    "keeping the state directory's shard count",
                    extra={"shards": count, "requested": self._requested_shards},
                )
            return count
        meta = json.dumps({"format": 1, "shards": self._requested_shards}).encode()
        _atomic_write(meta_path, meta, True, "shard count")
        return self._requested_shards

    def recover(self) -> Recovery:
        """Create or read the state directory, repair it, and open new segments for writing.

        Raises DurabilityError (with the path) when the directory is unusable.
        """
        path = self.state_dir
        try:
            for sub in ("", "wal", "snapshots"):
                path = os.path.join(self.state_dir, sub)
                os.makedirs(path, exist_ok=True)
            path = self._wal_dir()
            count = self._shard_count()
            result, segments, incarnations = _scan(self.state_dir)
            self._live = {d: _Live(inc) for d, inc in incarnations.items()}
            for dev in result.devices:
                if dev.snapshot is not None:
                    self._live[dev.device_id].snapshot_seq = dev.snapshot.last_seq
                    self._history[dev.device_id] = (
                        dev.snapshot.created_ns,
                        list(dev.snapshot.history_chunks),
                    )
            self._shards = [_Shard(i, segments.get(i, [])) for i in range(count)]
            for shard in self._shards:
                self._open_segment(shard)
        except OSError as exc:
            raise DurabilityError(
                exc.filename or path, exc.strerror or str(exc), exc.errno
            ) from exc
        if self.policy != "never":
            self._flusher = threading.Thread(
                target=self._flush_main, name="radarmap-wal-fsync", daemon=True
            )
            self._flusher.start()
        return result

    def _open_segment(self, shard: _Shard) -> None:
        """Start a new segment (``io_lock`` held, or before any append)."""
        number = shard.segments[-1].number + 1 if shard.segments else 1
        path = os.path.join(self._wal_dir(), f"{shard.index:02d}-{number:08d}.log")
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        try:
            os.write(fd, SEGMENT_MAGIC)
            if self.policy != "never":
                os.fsync(fd)
                _fsync_dir(self._wal_dir())
        except OSError:
            os.close(fd)
            raise
        shard.segments.append(_Segment(path, number))
        shard.fd, shard.offset = fd, len(SEGMENT_MAGIC)

    # -- appends -------------------------------------------------------------------------------
    def _append(self, kind: int, incarnation: int, seq: int, device_id: str, body: bytes) -> Ticket:
        """Queue one record; its ticket. With ``always`` and ``interval`` the flusher thread
        writes the queued records (one ``write`` for all of them) before it fsyncs: the
        appending thread, the service's event loop, makes no system call, and so does not
        give up the GIL and wait to get it back once per record. With ``never`` the record is
        written at once (its ticket is durable as soon as it is in the page cache)."""
        if self._failed is not None:
            raise self._failed
        if not self._shards:
            raise RuntimeError("StateStore: call recover() before logging")
        ident = device_id.encode()
        payload = _RECORD.pack(kind, incarnation, seq, len(ident)) + ident + body
        length = _LENGTH.pack(len(payload))
        frame = _FRAME.pack(len(payload), zlib.crc32(payload, zlib.crc32(length))) + payload
        shard = self._shards[zlib.crc32(ident) % len(self._shards)]
        record = Record(kind, incarnation, seq, device_id, b"")
        if self.policy == "never":
            with shard.io_lock:
                ticket = self._queue(shard, frame, record)
                self._write_queued(shard)
                shard.synced = shard.flushed
            return ticket
        ticket = self._queue(shard, frame, record)
        with self._cond:
            self._cond.notify_all()
        return ticket

    def _queue(self, shard: _Shard, frame: bytes, record: Record) -> Ticket:
        with shard.lock:
            if self._failed is not None:
                raise self._failed
            shard.queued.append(frame)
            shard.queued_records.append(record)
            shard.written += 1
            return (shard.index, shard.written)

    def _write_queued(self, shard: _Shard) -> None:
        """Write the shard's queued records to its active segment, in order (``io_lock``
        held); roll the segment once it passes ``segment_bytes``. A failed write fails the
        store (DurabilityError) and leaves no torn record behind."""
        with shard.lock:
            frames, records, upto = shard.queued, shard.queued_records, shard.written
            shard.queued, shard.queued_records = [], []
        if not frames:
            return
        data = b"".join(frames)  # one frame: joined is the frame itself, no copy
        segment = shard.segments[-1]
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(shard.fd, view) :]
        except OSError as exc:
            self._fail(DurabilityError(segment.path, f"write failed: {exc}", exc.errno))
            try:  # recovery would cut a torn record anyway
                os.ftruncate(shard.fd, shard.offset)
            except OSError:
                pass
            raise self._failed from exc
        shard.offset += len(data)
        shard.flushed = upto
        for record in records:
            _note(segment.entries, record)
        if shard.offset >= self.segment_bytes:
            self._roll(shard)

    def _roll(self, shard: _Shard) -> None:
        """Seal the active segment (fsynced first) and start the next (``io_lock`` held)."""
        old = shard.segments[-1]
        try:
            if self.policy != "never":
                os.fsync(shard.fd)
            os.close(shard.fd)
            self._open_segment(shard)
        except OSError as exc:
            self._fail(DurabilityError(old.path, f"segment roll failed: {exc}", exc.errno))
            raise self._failed from exc
        self._mark_synced(shard, shard.flushed)

    def log_create(self, device_id: str, config: PhdConfig, auto: bool, created_ns: int) -> Ticket:
        """Log a device's creation (explicit or automatic); ``created_ns`` is its incarnation."""
        live = self._live.get(device_id)
        if live is not None and live.incarnation == created_ns:
            raise ValueError(f"created_ns: {created_ns} is the current incarnation already")
        body = json.dumps({"config": config_to_json(config), "auto": bool(auto)}).encode()
        ticket = self._append(KIND_CREATE, created_ns, 0, device_id, body)
        self._live[device_id] = _Live(created_ns)
        self._doomed.pop(device_id, None)
        return ticket

    def log_batch(self, device_id: str, seq: int, batch: bytes) -> Ticket:
        """Log an accepted batch (its serialized DetectionBatch) of a created device."""
        live = self._live.get(device_id)
        if live is None:
            raise KeyError(f"device_id: {device_id!r} has no logged CREATE")
        return self._append(KIND_BATCH, live.incarnation, int(seq), device_id, batch)

    def log_delete(self, device_id: str) -> Ticket:
        """Log a device's deletion; its snapshot file goes at the next compaction after the
        record is durable."""
        live = self._live.pop(device_id, None)
        if live is None:
            raise KeyError(f"device_id: {device_id!r} has no logged CREATE")
        ticket = self._append(KIND_DELETE, live.incarnation, 0, device_id, b"")
        self._doomed[device_id] = ticket
        return ticket

    # -- durability ----------------------------------------------------------------------------
    def _durable(self, ticket: Ticket) -> bool:
        return self._shards[ticket[0]].synced >= ticket[1]

    def wait(self, ticket: Ticket, timeout_s: float | None = None) -> None:
        """Block until the ticket's record is on stable storage (per the policy).

        Raises DurabilityError when the log failed, TimeoutError after ``timeout_s``.
        """
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._failed is not None or self._durable(ticket), timeout_s
            )
        if self._failed is not None and not self._durable(ticket):
            raise self._failed
        if not ok:
            raise TimeoutError(f"record {ticket} not durable after {timeout_s} s")

    async def wait_async(self, ticket: Ticket) -> None:
        """:meth:`wait` for the asyncio loop (the flusher thread resolves the future)."""
        with self._cond:
            if self._durable(ticket):
                return
            if self._failed is not None:
                raise self._failed
            loop = asyncio.get_running_loop()
            fut = loop.create_future()
            self._waiters.append((ticket, loop, fut))
        await fut

    def _mark_synced(self, shard: _Shard, upto: int) -> None:
        with self._cond:
            shard.synced = max(shard.synced, upto)
            self._cond.notify_all()
            self._resolve_waiters()

    def _fail(self, error: DurabilityError) -> None:
        log.error("durable state failed: refusing new work", extra={"error": str(error)})
        with self._cond:
            if self._failed is None:
                self._failed = error
            self._cond.notify_all()
            self._resolve_waiters()

    def _resolve_waiters(self) -> None:
        """Under the condition: complete the async waiters that are durable (or failed)."""
        keep = []
        for ticket, loop, fut in self._waiters:
            if self._durable(ticket):
                outcome: BaseException | None = None
            elif self._failed is not None:
                outcome = self._failed
            else:
                keep.append((ticket, loop, fut))
                continue
            try:
                loop.call_soon_threadsafe(_settle, fut, outcome)
            except RuntimeError:  # the loop is closed: nobody waits any more
                pass
        self._waiters = keep

    def _dirty(self) -> bool:
        return any(s.written > s.synced for s in self._shards)

    def _flush_main(self) -> None:
        """The flusher: fsync every shard with unsynced records, at most every interval."""
        last = 0.0
        while True:
            with self._cond:
                self._cond.wait_for(
                    lambda: self._closing or self._failed is not None or self._dirty()
                )
                if self._failed is not None or (self._closing and not self._dirty()):
                    return
            delay = last + self.interval_s - time.monotonic()
            if delay > 0 and not self._closing:
                time.sleep(delay)
            last = time.monotonic()
            for shard in self._shards:
                with shard.io_lock:
                    try:
                        self._write_queued(shard)
                    except DurabilityError:
                        return
                    target = shard.flushed
                    if target == shard.synced or self._failed is not None:
                        continue
                    fd, path = os.dup(shard.fd), shard.segments[-1].path
                try:  # outside the lock: writes go on while the disk syncs
                    os.fsync(fd)
                except OSError as exc:
                    self._fail(DurabilityError(path, f"fsync failed: {exc}", exc.errno))
                    return
                finally:
                    os.close(fd)
                self._mark_synced(shard, target)

    # -- snapshots and compaction --------------------------------------------------------------
    def write_snapshot(self, snap: DeviceSnapshot) -> bool:
        """Write a device's snapshot atomically, its history as chunks (module docstring);
        False (nothing written) when the snapshot is of an incarnation that is no longer the
        device's current one."""
        live = self._live.get(snap.device_id)
        if live is None or live.incarnation != snap.created_ns:
            return False
        path = _snapshot_path(self.state_dir, snap.device_id)
        with self._history_lock:
            incarnation, on_disk = self._history.get(snap.device_id, (snap.created_ns, []))
            # chunks of an earlier incarnation are all removed after the rename
            chunks = self._history_chunks(snap, on_disk if incarnation == snap.created_ns else [])
            _atomic_write(
                path,
                encode_snapshot(dataclasses.replace(snap, history_chunks=chunks)),
                self.policy != "never",
                "snapshot",
            )
            self._history[snap.device_id] = (snap.created_ns, chunks)
            self._remove_chunks([c for c in on_disk if c not in chunks])
        live = self._live.get(snap.device_id)
        if live is not None and live.incarnation == snap.created_ns:
            live.snapshot_seq = snap.last_seq
        return True

    def _history_chunks(
        self, snap: DeviceSnapshot, on_disk: list[tuple[str, int, int]]
    ) -> list[tuple[str, int, int]]:
        """Write the chunk of the history rows newer than ``on_disk`` (or, past
        ``MAX_HISTORY_CHUNKS``, of the whole history); the chunks the snapshot names."""
        if not snap.history:
            return []
        first = snap.history[0][0]  # HistoryRef: ref[0] is the step
        kept = [c for c in on_disk if c[2] >= first]
        newest = on_disk[-1][2] if on_disk else None
        rows = [r for r in snap.history if newest is None or r[0] > newest]
        if not rows:
            return kept
        if len(kept) >= MAX_HISTORY_CHUNKS:
            rows, kept = snap.history, []
        lo, hi = rows[0][0], rows[-1][0]
        name = history_chunk_name(snap.device_id, snap.created_ns, lo, hi)
        folder = os.path.join(self.state_dir, "snapshots")
        _atomic_write(
            os.path.join(folder, name),
            encode_history(rows),
            self.policy != "never",
            "history chunk",
        )
        return [*kept, (name, lo, hi)]

    def _remove_chunks(self, chunks: list[tuple[str, int, int]]) -> None:
        folder = os.path.join(self.state_dir, "snapshots")
        for name, _, _ in chunks:
            try:
                os.remove(os.path.join(folder, name))
            except FileNotFoundError:
                pass

    def _covered(self, device_id: str, incarnation: int, seq: int) -> bool:
        if seq == _DELETE_SEQ:
            return device_id not in self._doomed
        live = self._live.get(device_id)
        if live is None or live.incarnation != incarnation:
            return True
        return live.snapshot_seq is not None and live.snapshot_seq >= seq

    def compact(self) -> int:
        """Remove snapshots of durably deleted devices, start new segments and delete the
        oldest fully covered ones; the number of segments deleted."""
        for device_id, ticket in list(self._doomed.items()):
            if not self._durable(ticket):
                continue
            if device_id not in self._live:
                try:
                    os.remove(_snapshot_path(self.state_dir, device_id))
                except FileNotFoundError:
                    pass
                with self._history_lock:
                    self._remove_chunks(self._history.pop(device_id, (0, []))[1])
            del self._doomed[device_id]
        removed = 0
        for shard in self._shards:
            with shard.io_lock:
                if self._failed is not None:
                    raise self._failed
                if shard.offset > len(SEGMENT_MAGIC):
                    self._roll(shard)  # queued records go to the new segment
                sealed = shard.segments[:-1]
            for seg in sealed:
                if not all(self._covered(d, inc, s) for d, (inc, s) in seg.entries.items()):
                    break
                os.remove(seg.path)
                with shard.io_lock:
                    shard.segments.remove(seg)
                removed += 1
        if removed:
            _fsync_dir(self._wal_dir())
        return removed

    def close(self) -> None:
        """Flush (per the policy), stop the flusher and close the segments."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._flusher is not None:
            self._flusher.join()
        for shard in self._shards:
            with shard.io_lock:
                if shard.fd >= 0:
                    os.close(shard.fd)
                    shard.fd = -1


def _settle(fut: asyncio.Future, error: BaseException | None) -> None:
    if fut.done():
        return
    if error is None:
        fut.set_result(None)
    else:
        fut.set_exception(error)
