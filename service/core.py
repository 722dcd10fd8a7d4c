"""The mapping core: per-device filter state, seq rules, and the micro-batching step loop.

Threading model. Everything that decides (seq checks, queues, device table, counters) runs on
the asyncio loop thread. Filter steps run on one dedicated worker thread: the loop collects one
pending batch from every device that has one (up to ``max_batch_devices``), groups them by
filter config (one stepper per distinct config; with the default config that is ONE
``stepper.step`` call for all devices), and hands them to the worker. While a step runs, new
batches keep arriving and form the next step. While fewer than ``batch_min_devices`` devices
are ready, the loop lingers up to ``batch_linger_ms`` before a step so that more of them share
it: a step has a fixed cost (~1-2 ms on the CPU machine) that only large steps amortise, so a
loop that stepped every device as soon as it arrived would spend its time on that cost under
load.

The worker's part is two stages on two threads: the *step* thread runs the filter (the Warp
kernels release the GIL while they run), the *record* thread folds a stepped batch into the
devices' maps (landmark extraction, online maps, snapshots, map publication). With
``pipeline_steps`` (the default) a step of at least ``batch_min_devices`` devices overlaps
one step deep: while step k is recorded, step k + 1 is filtered (smaller steps, and every
step without it, take turns); a device stepped in both keeps its order, since the record
thread takes the steps one at a time, in order. A batch's future resolves once it is
recorded.
:meth:`MappingCore.quiesced` runs a function when neither stage has work in flight (the
durable snapshots need filter state and history of the same step).

Map state written by the record thread (history, online landmarks, snapshot) is guarded by a
per-device lock that readers (GetMap, Zenoh queries) take briefly.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import importlib
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from radarmap.filter import (
    BatchStepResult,
    FilterState,
    NumpyBatchStepper,
    PhdConfig,
    step_batch,
)
from radarmap.filter.config import preset_config
from radarmap.landmark import LandmarkType
from radarmap.mapping import (
    HistoryRef,
    LandmarkEstimates,
    LandmarkRow,
    LandmarkTable,
    OnlineMap,
    extract_landmark_table_flat,
    postprocess,
    refs_to_rows,
)
from radarmap.service.config import ServiceConfig
from radarmap.service.partition import DevicePartition
from radarmap.service.validation import ValidBatch, config_key, phd_config_to_proto
from radarmap_client.v1 import types_pb2

log = logging.getLogger("radarmap.service.core")

RECENT_SEQS = 1024
"""How many recently accepted seqs per device are remembered to acknowledge duplicates."""


MIN_CHUNK_DEVICES = 32  # smaller groups step in one call: splitting costs more than it saves
LINGER_SLICE_S = 0.001  # how often a lingering step loop looks at the ready devices
IDLE_COMPACT_S = 10.0
"""A device not stepped for this long gets a filter state of its own arrays (see
:meth:`MappingCore._compact_idle`); the step loop looks for such devices this often."""
COMPACT_SLICE_DEVICES = 4
"""Idle devices compacted per quiesced job: a device's history copy takes ~20 ms, so 900 UEs
going idle at once held the filter for ~40 s in one job (session 18's soak)."""
COMPACT_SLICE_GAP_S = 0.25
"""Between two slices of idle compaction: the filter keeps at least ~75 % of the record
thread while a fleet's worth of idle devices is compacted."""


class ServiceError(Exception):
    """Base of the errors the RPC layer maps to status codes."""


class DeviceNotFound(ServiceError):  # noqa: N818
    pass


class DeviceExists(ServiceError):  # noqa: N818
    pass


class StaleSeq(ServiceError):  # noqa: N818
    pass


class Overloaded(ServiceError):  # noqa: N818
    pass


class Draining(ServiceError):  # noqa: N818
    pass


class NotServed(ServiceError):  # noqa: N818
    """The device id is outside this process's ``device_patterns`` (service.partition)."""


class StorageUnavailable(ServiceError):  # noqa: N818
    """The durable state failed (or is being recovered): nothing new can be acknowledged."""


def make_stepper_factory(backend: str) -> Callable[[PhdConfig], object]:
    """A constructor ``config -> stepper`` for the backend; radarmap.kernels only for warp."""
    if backend == "numpy":
        return NumpyBatchStepper
    if backend == "vectorized":
        vectorized = importlib.import_module("radarmap.filter.vectorized")
        return vectorized.VectorizedBatchStepper
    if backend == "warp":
        kernels = importlib.import_module("radarmap.kernels.batch")
        return kernels.WarpBatchStepper
    raise ValueError(f"backend: unknown {backend!r}")


@dataclass(slots=True)
class MapSnapshot:
    """The online map of a device after its latest step (immutable once published)."""

    steps: int = 0
    last_seq: int = 0
    last_batch_ns: int = 0
    updated_ns: int = 0
    ue_xy: np.ndarray | None = None
    types: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    covs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    birth_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def landmark_rows(self) -> Iterator[tuple[int, list, list, float, int]]:
        """Per shown landmark, as Python values: its LandmarkType value, [x, y], the 2x2
        covariance as nested lists, its weight and its birth id."""
        return zip(
            self.types.tolist(),
            self.xy.tolist(),
            self.covs.tolist(),
            self.weights.tolist(),
            self.birth_ids.tolist(),
            strict=True,
        )

    def compacted(self) -> MapSnapshot | None:
        """This snapshot with arrays of its own, or None when they are already (a recorded
        snapshot holds views of its step's table of shown landmarks of every device)."""
        if self.xy.base is None:
            return None
        return dataclasses.replace(
            self,
            ue_xy=None if self.ue_xy is None else self.ue_xy.copy(),
            types=self.types.copy(),
            xy=self.xy.copy(),
            covs=self.covs.copy(),
            weights=self.weights.copy(),
            birth_ids=self.birth_ids.copy(),
        )


def _table_in_use(ref: HistoryRef) -> bool:
    """Whether half or more of the devices of the step table ``ref`` refers to still keep a
    history row of it. Every such row is a HistoryRef holding the table's ``xy`` column, so
    CPython's reference count of that column counts them; its ``ue_xy`` has one row per
    device of the step."""
    column = ref[7]
    rows_kept = sys.getrefcount(column) - 2  # less this name and getrefcount's argument
    return 2 * rows_kept >= len(ref[4])


class Device:
    """One device: its filter, its bounded history, its queue and seq bookkeeping."""

    def __init__(self, device_id: str, config: PhdConfig, history_steps: int, auto: bool):
        self.device_id = device_id
        self.config = config
        self.key = config_key(config)
        self.auto_created = auto
        self.created_ns = time.time_ns()
        self.filter = FilterState()
        # HistoryRef tuples, not LandmarkEstimates: the garbage collector skips them
        self.history: deque[HistoryRef] = deque(maxlen=history_steps)
        self.view_rows = 0  # the history's newest rows, which refer to a step's table
        self.online = OnlineMap(config)
        self.lock = threading.Lock()
        self.snapshot = MapSnapshot()
        self.pending: deque[tuple[ValidBatch, asyncio.Future | None]] = deque()
        self.last_accepted: int | None = None
        self.recent: deque[int] = deque()
        self.recent_set: set[int] = set()
        self.duplicates = 0
        self.rejected = 0
        self.deleted = False
        self.watchers: set[asyncio.Event] = set()
        self.last_ticket: tuple[int, int] | None = None  # its latest WAL record (durable state)
        self.snapshot_steps = -1  # filter steps of its latest written snapshot
        self.snapshot_time = 0.0  # time.monotonic() when it was written
        self.stepped_at = 0.0  # time.monotonic() when a step last took one of its batches
        self._full_cache: tuple[int, types_pb2.DeviceMap] | None = None

    # -- worker thread -------------------------------------------------------------------
    def record(self, kept: HistoryRef, shown: LandmarkRow, batch: ValidBatch, now_ns: int) -> None:
        """Fold one step's landmarks into the history (``kept``: the rows of births present at
        this step, the only ones the post-processing reads; about half of all rows under
        clutter) and the snapshot (``shown``: the rows the online map shows)."""
        _, ue_xy, birth_ids, types, xy, covs, weights = shown
        snap = MapSnapshot(
            steps=self.filter.steps,
            last_seq=batch.seq,
            last_batch_ns=batch.timestamp_ns,
            updated_ns=now_ns,
            ue_xy=ue_xy,
            types=types,
            xy=xy,
            covs=covs,
            weights=weights,
            birth_ids=birth_ids,
        )
        with self.lock:
            self.history.append(kept)
            self.view_rows += 1
            self.snapshot = snap

    def compact_history(self) -> bool:
        """Copy the history rows recorded since the last compaction into one table of the
        device's own, oldest first, as far as their step tables are mostly garbage; whether
        any were copied. A step records each device's rows as a reference to its table of
        every device stepped with it (:data:`HistoryRef`), which an idle device's history
        keeps alive once the others have let their rows of it go. While most devices of a
        table still hold theirs (e.g. many UEs that stopped at once), a copy frees nothing
        and would only double the memory (bench/RESULTS.md, session 19). The rows copied
        before are in tables of their own: a device that steps again costs the next
        compaction only its new rows."""
        n = min(self.view_rows, len(self.history))
        if n == 0 or _table_in_use(self.history[len(self.history) - n]):
            return False
        refs = list(self.history)[len(self.history) - n :]
        k = 1
        while k < n and not _table_in_use(refs[k]):
            k += 1
        own = LandmarkTable.from_refs(refs[:k]).history_refs()
        with self.lock:
            for _ in range(n):
                self.history.pop()
            self.history.extend(own)
            self.history.extend(refs[k:])
            self.view_rows = n - k
        return True

    # -- any thread ----------------------------------------------------------------------
    def map_proto(self, view: int) -> types_pb2.DeviceMap:
        """The device's map; MAP_VIEW_FULL runs the post-processing over the history."""
        full = view != types_pb2.MAP_VIEW_ONLINE
        with self.lock:
            snap = self.snapshot
            cached = self._full_cache if full else None
            if cached is not None and cached[0] == snap.steps:
                return cached[1]
            refs = list(self.history) if full else []  # a cache miss only: the copy costs
        out = snapshot_proto(self.device_id, snap)
        if full:
            history = [LandmarkEstimates(*row) for row in refs_to_rows(refs)]
            out.view = types_pb2.MAP_VIEW_FULL
            out.history_steps = len(history)
            offset = snap.steps - len(history)
            estimate = postprocess(history, self.config)
            for lm in estimate.landmarks:
                first, last = int(lm.steps[0]) + offset, int(lm.steps[-1]) + offset
                if lm.type == LandmarkType.REFLECTOR:
                    seg = lm.wall_segment()
                    w = out.walls.add(
                        birth_id=lm.birth_id,
                        mean_weight=lm.mean_weight,
                        first_step=first,
                        last_step=last,
                        samples=len(lm.steps),
                    )
                    w.start.x_m, w.start.y_m, w.end.x_m, w.end.y_m = (float(v) for v in seg)
                else:
                    p = lm.position()
                    s = out.scatterers.add(
                        birth_id=lm.birth_id,
                        mean_weight=lm.mean_weight,
                        first_step=first,
                        last_step=last,
                        samples=len(lm.steps),
                    )
                    s.position.x_m, s.position.y_m = float(p[0]), float(p[1])
            self._full_cache = (snap.steps, out)
        return out

    def info_proto(self) -> types_pb2.DeviceInfo:
        out = types_pb2.DeviceInfo(
            device_id=self.device_id,
            config=phd_config_to_proto(self.config),
            steps=self.snapshot.steps,
            last_accepted_seq=self.last_accepted or 0,
            pending_batches=len(self.pending),
            duplicate_batches=self.duplicates,
            rejected_batches=self.rejected,
            auto_created=self.auto_created,
        )
        out.create_time.FromNanoseconds(self.created_ns)
        return out


def record_steps(
    items: list[tuple[Device, ValidBatch]], result: BatchStepResult, now_ns: int
) -> list[tuple[Device, MapSnapshot]]:
    """Fold one stepper call's result (device b is UE b of it; one config) into the devices'
    histories, online maps and snapshots: the landmarks of all devices are extracted from the
    flat posterior, their online maps updated and the rows to keep and to show selected as
    one table, which is split per device once (the history: a reference per device)."""
    table = extract_landmark_table_flat(
        result.steps, result.ue_xy, result.posterior, np.diff(result.posterior_bounds)
    )
    present, shown = OnlineMap.update_table([d.online for d, _ in items], table)
    # references and views: copying each device's rows cost more than the rest of the
    # record stage's per-device work; an idle device gets copies (MappingCore._compact_idle)
    kept = table.select(present).history_refs()
    views = table.select(shown).split_rows(copy=False)  # replaced at the device's next step
    updated = []
    for (device, batch), k, v in zip(items, kept, views, strict=True):
        device.record(k, v, batch, now_ns)
        updated.append((device, device.snapshot))
    return updated


class LatencyHistogram:
    """Batch latency (map updated - batch timestamp), log-spaced bins of ~2 % width.

    Bins span 10 us .. 1000 s; values below (including negative ones: a device clock ahead
    of the service's) fall in the first bin, above in the last. Quantiles are the upper edge
    of the bin that holds them (an overestimate by at most one bin width, ~2 %). Written by
    the step worker, read from any thread (a lock guards both).
    """

    def __init__(self, lo_ns: float = 1e4, hi_ns: float = 1e12, per_decade: int = 116) -> None:
        decades = np.log10(hi_ns / lo_ns)
        self.edges = np.geomspace(lo_ns, hi_ns, round(float(decades) * per_decade) + 1)
        self.counts = np.zeros(len(self.edges) + 1, dtype=np.int64)
        self.count = 0
        self.sum_ns = 0
        self.max_ns = 0
        self.negative = 0
        self._lock = threading.Lock()

    def add(self, latencies_ns: np.ndarray) -> None:
        lat = np.asarray(latencies_ns, dtype=np.int64)
        if lat.size == 0:
            return
        bins = np.bincount(np.searchsorted(self.edges, lat), minlength=len(self.counts))
        with self._lock:
            self.counts += bins
            self.count += int(lat.size)
            self.sum_ns += int(lat.sum())
            self.max_ns = max(self.max_ns, int(lat.max()))
            self.negative += int((lat < 0).sum())

    def state(self) -> dict:
        """The histogram as plain data (picklable, for :meth:`merged`)."""
        with self._lock:
            return {
                "edges": self.edges,
                "counts": self.counts.copy(),
                "count": self.count,
                "sum_ns": self.sum_ns,
                "max_ns": self.max_ns,
                "negative": self.negative,
            }

    @classmethod
    def merged(cls, states: list[dict]) -> LatencyHistogram:
        """One histogram of the batches of several (e.g. one per service process)."""
        out = cls()
        for st in states:
            if not np.array_equal(st["edges"], out.edges):
                raise ValueError("states: histograms with other bins cannot be merged")
            out.counts += st["counts"]
            out.count += st["count"]
            out.sum_ns += st["sum_ns"]
            out.max_ns = max(out.max_ns, st["max_ns"])
            out.negative += st["negative"]
        return out

    def reset(self) -> None:
        with self._lock:
            self.counts[:] = 0
            self.count = self.sum_ns = self.max_ns = self.negative = 0

    def quantile_ns(self, q: float) -> float:
        """The q-quantile (0..1), as the upper edge of its bin; 0 when empty."""
        with self._lock:
            counts = self.counts.copy()
            total, top = self.count, self.max_ns
        if total == 0:
            return 0.0
        i = int(np.searchsorted(np.cumsum(counts), q * total, side="left"))
        upper = self.edges[i] if i < len(self.edges) else float(top)
        return float(min(upper, top))

    def summary(self) -> dict[str, float]:
        """count, mean/p50/p90/p99/p999/max in ms, negative (clock-skewed) count."""
        with self._lock:
            count, total, top, neg = self.count, self.sum_ns, self.max_ns, self.negative
        return {
            "count": count,
            "mean_ms": total / count / 1e6 if count else 0.0,
            "p50_ms": self.quantile_ns(0.50) / 1e6,
            "p90_ms": self.quantile_ns(0.90) / 1e6,
            "p99_ms": self.quantile_ns(0.99) / 1e6,
            "p999_ms": self.quantile_ns(0.999) / 1e6,
            "max_ms": top / 1e6,
            "negative": neg,
        }


def snapshot_proto(device_id: str, snap: MapSnapshot) -> types_pb2.DeviceMap:
    """The online view of a snapshot as a DeviceMap."""
    out = types_pb2.DeviceMap(
        device_id=device_id,
        steps=snap.steps,
        last_seq=snap.last_seq,
        view=types_pb2.MAP_VIEW_ONLINE,
    )
    if snap.last_batch_ns:
        out.last_batch_time.FromNanoseconds(snap.last_batch_ns)
    if snap.updated_ns:
        out.updated_time.FromNanoseconds(snap.updated_ns)
    if snap.ue_xy is not None:
        out.ue_pose.position.x_m, out.ue_pose.position.y_m = (float(v) for v in snap.ue_xy)
    for t, p, c, w, b in snap.landmark_rows():
        lm = out.landmarks.add(type=t + 1, weight=w, birth_id=b)  # LandmarkType + 1 = proto
        lm.position.x_m, lm.position.y_m = p
        (lm.covariance.m00, lm.covariance.m01), (lm.covariance.m10, lm.covariance.m11) = c
    return out


@dataclass
class AcceptResult:
    duplicate: bool
    created: bool
    future: asyncio.Future | None
    ticket: tuple[int, int] | None = None  # WAL record to wait for before acknowledging


class Stats:
    """Service counters (loop thread, except the worker's ``applied``/``stepper_calls``)."""

    def __init__(self) -> None:
        self.accepted = 0
        self.applied = 0
        self.duplicates = 0
        self.grpc_rejected = 0
        self.zenoh_received = 0
        self.zenoh_dropped: dict[str, int] = {}
        self.stepper_calls = 0
        self.maps_published = 0
        self.backpressure_seconds = 0.0  # time with max_pending_total batches waiting
        self.step_seconds = 0.0  # step thread time in filter steps
        self.record_seconds = 0.0  # record thread time (landmarks, maps, hand-off of maps)
        # map updated - batch timestamp, per applied batch that has a timestamp
        self.latency = LatencyHistogram()


class MappingCore:
    """Devices, ingestion (one path for gRPC and Zenoh) and the step loop."""

    def __init__(
        self,
        config: ServiceConfig,
        stepper_factory: Callable[[PhdConfig], object] | None = None,
        default_config: PhdConfig | None = None,
    ) -> None:
        self.config = config
        self.stepper_factory = stepper_factory or make_stepper_factory(config.backend)
        self.default_config = default_config or preset_config(config.filter_preset)
        self.partition = DevicePartition(config.device_patterns)
        self.devices: dict[str, Device] = {}
        self.stats = Stats()
        self.accepting = True
        self.on_maps: Callable[[list[tuple[Device, MapSnapshot]]], None] | None = None
        self._steppers: dict[tuple, object] = {}
        self._ready: dict[str, None] = {}  # devices with pending batches, in arrival order
        self._pending_total = 0
        self._full_since: float | None = None  # when pending_total reached max_pending_total
        self._room: asyncio.Event | None = None  # set while not backlogged (loop thread)
        self.room_open = threading.Event()  # the same, for the Zenoh rx threads
        self.room_open.set()
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="radarmap-step")
        self._record_executor = ThreadPoolExecutor(1, thread_name_prefix="radarmap-record")
        self._gate: asyncio.Lock | None = None  # held while the step loop dispatches a step
        self._next_compact = time.monotonic() + IDLE_COMPACT_S
        self._recording: asyncio.Task | None = None  # the step being recorded, if any
        # chunks 1.. of a step; chunk 0 runs on the step worker itself
        self._chunk_pool = ThreadPoolExecutor(
            max(1, config.step_threads - 1), thread_name_prefix="radarmap-chunk"
        )
        # durable state (radarmap.service.durability.StateStore), None: in-memory only
        self.store = None
        self.storage_error: str | None = None  # set once the store failed: refuse new work
        self.recovering = False  # replaying the log: only replayed batches are accepted
        self.on_storage_failure: Callable[[], None] | None = None
        self.last_delete_ticket: tuple[int, int] | None = None

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        self._wake = asyncio.Event()
        self._room = asyncio.Event()
        self._room.set()
        self._gate = asyncio.Lock()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="step-loop")

    async def drain_and_stop(self) -> None:
        """Apply every accepted batch, then stop the loop and the worker."""
        self.accepting = False
        self._closing = True
        if self._wake is not None:
            self._wake.set()
        if self._task is not None:
            await self._task
        self._executor.shutdown(wait=True)
        self._record_executor.shutdown(wait=True)
        self._chunk_pool.shutdown(wait=True)

    @property
    def pending_total(self) -> int:
        return self._pending_total

    # -- back-pressure -------------------------------------------------------------------
    @property
    def backlogged(self) -> bool:
        """Ingestion is paused: ``max_pending_total`` accepted batches waited for a step, and
        fewer than ``max_pending_total - max_pending_total // 8`` do not yet (the margin makes
        the pauses few and long rather than one per step). gRPC pushes wait in
        :meth:`wait_for_room`; the Zenoh rx threads wait on :attr:`room_open`."""
        return self._full_since is not None

    @property
    def backpressure_seconds(self) -> float:
        """Seconds ingestion has been paused so far, the current pause included."""
        ongoing = 0.0 if self._full_since is None else time.monotonic() - self._full_since
        return self.stats.backpressure_seconds + ongoing

    async def wait_for_room(self) -> None:
        """Loop thread: return once ingestion is not paused (at once when it is not). gRPC
        pushes and streams wait here before :meth:`accept`, so an overloaded service slows its
        clients down (a stream is then not read, and HTTP/2 flow control holds its sender)
        instead of queueing without bound."""
        while self._full_since is not None and self._room is not None:
            await self._room.wait()

    def _pending_changed(self, delta: int) -> None:
        """Count ``delta`` more (or fewer) waiting batches; pause or resume ingestion."""
        self._pending_total += delta
        limit = self.config.max_pending_total
        if self._full_since is None:
            if self._pending_total >= limit:
                self._full_since = time.monotonic()
                self.room_open.clear()
                if self._room is not None:
                    self._room.clear()
        elif self._pending_total <= limit - max(1, limit // 8):
            self.stats.backpressure_seconds += time.monotonic() - self._full_since
            self._full_since = None
            self.room_open.set()
            if self._room is not None:
                self._room.set()

    # -- devices -------------------------------------------------------------------------
    def create_device(
        self, device_id: str, config: PhdConfig, replace: bool = False
    ) -> tuple[Device, bool]:
        existing = self.devices.get(device_id)
        if existing is not None and not replace:
            if existing.key == config_key(config):
                return existing, False
            raise DeviceExists(
                f"device_id: {device_id!r} exists with a different config (use replace)"
            )
        self._check_served(device_id, "device_id")
        self._check_storage()
        if existing is not None:
            self.delete_device(device_id)
        device = Device(device_id, config, self.config.history_steps, auto=False)
        self._log_create(device)
        self.devices[device_id] = device
        log.info("device created", extra={"device_id": device_id, "replace": replace})
        return device, True

    def _check_served(self, device_id: str, path: str) -> None:
        if not self.partition.serves(device_id):
            raise NotServed(
                f"{path}: {device_id!r} is not served by this process"
                f" (device_patterns {self.partition.patterns})"
            )

    def get(self, device_id: str) -> Device:
        device = self.devices.get(device_id)
        if device is None:
            raise DeviceNotFound(f"device_id: no device {device_id!r}")
        return device

    def delete_device(self, device_id: str) -> int:
        """Delete a device; with a store, ``last_delete_ticket`` is its DELETE record."""
        device = self.devices.get(device_id)
        if device is None:
            raise DeviceNotFound(f"device_id: no device {device_id!r}")
        self.last_delete_ticket = None
        if self.store is not None:
            self._check_storage()
            self.last_delete_ticket = self._logged(lambda: self.store.log_delete(device_id))
        del self.devices[device_id]
        device.deleted = True
        discarded = len(device.pending)
        for _, fut in device.pending:
            if fut is not None and not fut.done():
                fut.set_exception(DeviceNotFound(f"device_id: {device_id!r} was deleted"))
        self._pending_changed(-discarded)
        device.pending.clear()
        self._ready.pop(device_id, None)
        for event in device.watchers:
            event.set()
        log.info("device deleted", extra={"device_id": device_id, "discarded": discarded})
        return discarded

    # -- durable state (loop thread) -----------------------------------------------------
    def _check_storage(self) -> None:
        """Refuse new work once the store failed, and while the log is being replayed."""
        if self.storage_error is not None:
            raise StorageUnavailable(self.storage_error)
        if self.recovering:
            raise StorageUnavailable("the service is recovering its durable state; retry")

    def storage_failed(self, exc: Exception) -> StorageUnavailable:
        """Record a failure of the durable state (the service then refuses new work)."""
        if self.storage_error is None:
            state_dir = getattr(self.store, "state_dir", "?")
            self.storage_error = (
                f"durable state in {state_dir!r} failed ({exc}); refusing new work: "
                "fix the disk and restart the service"
            )
            log.error("durable state failed", extra={"state_dir": state_dir, "error": str(exc)})
            if self.on_storage_failure is not None:
                try:
                    self.on_storage_failure()
                except Exception:
                    log.exception("on_storage_failure failed")
        return StorageUnavailable(self.storage_error)

    def _logged(self, append: Callable[[], tuple[int, int]]) -> tuple[int, int]:
        """Run one store append; a DurabilityError becomes StorageUnavailable."""
        from radarmap.service.durability import DurabilityError

        try:
            return append()
        except DurabilityError as exc:
            raise self.storage_failed(exc) from exc

    def _log_create(self, device: Device) -> None:
        if self.store is not None:
            store = self.store
            device.last_ticket = self._logged(
                lambda: store.log_create(
                    device.device_id, device.config, device.auto_created, device.created_ns
                )
            )

    async def wait_durable(self, ticket: tuple[int, int] | None) -> None:
        """Return once the WAL record ``ticket`` is durable (per the fsync policy); raise
        StorageUnavailable when the store failed before it was."""
        if ticket is None or self.store is None:
            return
        from radarmap.service.durability import DurabilityError

        try:
            await self.store.wait_async(ticket)
        except DurabilityError as exc:
            raise self.storage_failed(exc) from exc

    # -- ingestion (loop thread) ---------------------------------------------------------
    def accept(
        self,
        batch: ValidBatch,
        want_future: bool = False,
        raw: bytes | Callable[[], bytes] | None = None,
        replay: bool = False,
    ) -> AcceptResult:
        """The one ingestion path: seq rules, auto-create, log, enqueue. Raises ServiceError.

        With a store, an accepted (not duplicate) batch is logged before it is enqueued:
        ``raw`` is its serialized DetectionBatch (or a callable returning it) and the result's
        ``ticket`` is what to wait for (:meth:`wait_durable`) before acknowledging it; a
        duplicate's ticket is the device's latest record. ``replay``: a batch recovered from
        the log (not logged again, no pending limit).
        """
        if not self.accepting:
            raise Draining("the service is shutting down")
        if not replay:
            self._check_storage()
        device = self.devices.get(batch.device_id)
        created = False
        if device is None:
            self._check_served(batch.device_id, "batch.device_id")
            if not self.config.auto_create:
                raise DeviceNotFound(
                    f"batch.device_id: no device {batch.device_id!r} (auto-create is off)"
                )
            device = Device(
                batch.device_id, self.default_config, self.config.history_steps, auto=True
            )
            self._log_create(device)
            self.devices[batch.device_id] = device
            created = True
            log.info("device auto-created", extra={"device_id": batch.device_id})
        seq = batch.seq
        last = device.last_accepted
        if last is not None and seq <= last:
            if seq in device.recent_set:
                device.duplicates += 1
                self.stats.duplicates += 1
                return AcceptResult(True, created, None, device.last_ticket)
            device.rejected += 1
            raise StaleSeq(f"batch.seq: {seq} is older than the device's last accepted seq {last}")
        if not replay and len(device.pending) >= self.config.max_pending_per_device:
            device.rejected += 1
            raise Overloaded(f"device {batch.device_id!r} has too many pending batches")
        if self.store is not None and not replay:
            store = self.store
            data = raw() if callable(raw) else raw
            if data is None:
                raise ValueError("accept: raw bytes are needed to log a batch")
            device.last_ticket = self._logged(lambda: store.log_batch(device.device_id, seq, data))
        device.last_accepted = seq
        device.recent.append(seq)
        device.recent_set.add(seq)
        if len(device.recent) > RECENT_SEQS:
            device.recent_set.discard(device.recent.popleft())
        batch.received_ns = time.time_ns()
        fut = asyncio.get_running_loop().create_future() if want_future else None
        device.pending.append((batch, fut))
        self._pending_changed(1)
        self._ready[batch.device_id] = None
        self.stats.accepted += 1
        if self._wake is not None:
            self._wake.set()
        return AcceptResult(False, created, fut, device.last_ticket)

    # -- the step loop -------------------------------------------------------------------
    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        assert self._wake is not None and self._gate is not None
        while True:
            if not self._ready:
                if self._closing:
                    await self._finish_recording()
                    return
                self._wake.clear()
                await self._wake.wait()
                continue
            await self._linger()
            async with self._gate:
                work = self._take()
                if not work:
                    continue
                try:
                    stepped, errors = await loop.run_in_executor(self._executor, self._step, work)
                except Exception as exc:  # outside any stepper call: fail the whole step
                    stepped, errors = [], [([(d, b) for d, b, _ in work], exc)]
                for items, exc in errors:  # a stepper bug must not kill the service
                    log.error("filter step failed", exc_info=exc, extra={"devices": len(items)})
                failed = {id(device) for items, _ in errors for device, _ in items}
                _fail([w for w in work if id(w[0]) in failed], RuntimeError("filter step failed"))
                work = [w for w in work if id(w[0]) not in failed]
                await self._finish_recording()  # one step in the record stage at a time
                record = loop.run_in_executor(self._record_executor, self._record, stepped)
                self._recording = loop.create_task(self._resolve(work, record))
                # overlap only large steps with their record stage: small ones come from light
                # or RPC-bound load, where the overlap buys no latency and its GIL contention
                # slows the loop serving the RPCs (bench/RESULTS.md)
                if not self.config.pipeline_steps or len(work) < self.config.batch_min_devices:
                    await self._finish_recording()
            if time.monotonic() >= self._next_compact:
                await self.quiesced(self._compact_idle)

    async def _linger(self) -> None:
        """Before a step: wait up to ``batch_linger_ms`` (in slices of LINGER_SLICE_S) while
        fewer than ``batch_min_devices`` devices are ready. A step has a fixed cost (~1-2 ms of
        launches and bookkeeping), so a step of a few devices costs several times more per
        device than one of 64; starting at the threshold keeps a loaded service from waiting.

        No linger while ``batch_min_devices`` batches or more wait: then the ready devices
        have a backlog, which a step can only work off one batch per device at a time, and
        waiting for more devices would only slow that (100 backlogged gRPC UEs: bench/RESULTS.md,
        session 19)."""
        deadline = time.monotonic() + self.config.batch_linger_ms / 1000.0
        minimum = self.config.batch_min_devices
        while not self._closing and len(self._ready) < minimum and self._pending_total < minimum:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            await asyncio.sleep(min(left, LINGER_SLICE_S))

    async def _finish_recording(self) -> None:
        if self._recording is not None:
            await self._recording
            self._recording = None

    async def _resolve(self, work: list, record: asyncio.Future) -> None:
        """Loop thread: once a step is recorded, resolve its batches' futures and wake the
        watchers of its devices."""
        try:
            published = await record
        except Exception:
            log.exception("recording a filter step failed", extra={"devices": len(work)})
            _fail(work, RuntimeError("recording a filter step failed"))
            return
        for device, _, fut in work:
            if fut is not None and not fut.done():
                fut.set_result(True)
            for event in device.watchers:
                event.set()
        if published:
            self.stats.maps_published += published

    async def quiesced(self, fn: Callable[[], object]) -> object:
        """Loop thread: run ``fn`` on the record thread while no step is filtered or recorded
        (so every device's filter state and history are of the same step)."""
        async with self._gate or contextlib.nullcontext():  # no gate: the loop has not started
            await self._finish_recording()
            return await asyncio.get_running_loop().run_in_executor(self._record_executor, fn)

    def _take(self) -> list[tuple[Device, ValidBatch, asyncio.Future | None]]:
        """One batch (the oldest, i.e. lowest seq) from each ready device."""
        work = []
        for device_id in list(self._ready)[: self.config.max_batch_devices]:
            device = self.devices.get(device_id)
            if device is None or not device.pending:
                self._ready.pop(device_id, None)
                continue
            batch, fut = device.pending.popleft()
            device.stepped_at = time.monotonic()
            if not device.pending:
                self._ready.pop(device_id, None)
            else:  # move to the back: round-robin fairness across steps
                self._ready.pop(device_id)
                self._ready[device_id] = None
            work.append((device, batch, fut))
        if work:
            self._pending_changed(-len(work))
        return work

    def warm_up(self) -> None:
        """Step worker: two steps of a throwaway state with the default config's stepper, so
        that the first batches do not pay for loading the backend (Warp: CUDA context and
        kernel modules, ~0.3 s on the GPU machine; numpy: first-call costs)."""
        config = self.default_config
        stepper = self._stepper(config_key(config), 0, config)
        state = FilterState()
        for _ in range(2):
            stepper.step([state], np.array([[0.5, 0.5]]), [np.array([[2.0, 0.3], [3.0, -1.0]])])

    def _stepper(self, key: tuple, chunk: int, config: PhdConfig) -> object:
        """The stepper of config ``key`` for parallel chunk ``chunk`` (one user at a time)."""
        stepper = self._steppers.get((key, chunk))
        if stepper is None:
            stepper = self._steppers[(key, chunk)] = self.stepper_factory(config)
        return stepper

    def _apply(self, work: list[tuple[Device, ValidBatch, asyncio.Future | None]]) -> int:
        """Both worker stages of one step on the calling thread (benchmarks, tests): the
        number of maps published."""
        stepped, errors = self._step(work)
        published = self._record(stepped)
        if errors:
            raise errors[0][1]
        return published

    def _compact_idle(self) -> int:
        """While no step is filtered or recorded (:meth:`quiesced`): give every device idle
        for IDLE_COMPACT_S a filter state, online map, snapshot and history of its own arrays;
        the number of devices compacted. A step leaves them as views of its arrays of every
        device stepped in it (copying them per device would cost each step ~17 copies per
        device). An active device's next step replaces the first three, and its history rows
        age out with those of the devices stepped with it; an idle device would keep its last
        step's arrays, and its history's, of every device alive.

        At most COMPACT_SLICE_DEVICES devices per call; when more wait, the step loop calls
        again COMPACT_SLICE_GAP_S later, so steps go on between the slices."""
        now = time.monotonic()
        self._next_compact = now + IDLE_COMPACT_S
        compacted = 0
        for device in list(self.devices.values()):
            if now - device.stepped_at < IDLE_COMPACT_S:
                continue
            if compacted == COMPACT_SLICE_DEVICES:
                self._next_compact = now + COMPACT_SLICE_GAP_S  # more to do: the next slice
                break
            mixture, snapshot = device.filter.mixture, device.snapshot.compacted()
            views = mixture.weights.base is not None
            if views:
                device.filter.mixture = mixture.copy()
            views |= device.online.compact()
            views |= device.compact_history()
            if snapshot is not None:
                with device.lock:
                    device.snapshot = snapshot
            compacted += views or snapshot is not None
        return compacted

    def _step(self, work: list[tuple[Device, ValidBatch, asyncio.Future | None]]) -> tuple:
        """Step thread: step each config group (in parallel chunks); the (items, result) of
        every stepper call that succeeded and the (items, exception) of every one that failed.

        A group of at least ``2 * MIN_CHUNK_DEVICES`` devices is split into up to
        ``step_threads`` chunks stepped concurrently (numpy releases the GIL inside its array
        operations); the chunks are independent, since each device is in exactly one.
        """
        groups: dict[tuple, list[tuple[Device, ValidBatch]]] = {}
        for device, batch, _ in work:
            groups.setdefault(device.key, []).append((device, batch))
        t0 = time.perf_counter()
        chunks: list[tuple[list[tuple[Device, ValidBatch]], int]] = []
        for items in groups.values():
            n = max(1, min(self.config.step_threads, len(items) // MIN_CHUNK_DEVICES))
            size = -(-len(items) // n)
            chunks += [(items[i * size : (i + 1) * size], i) for i in range(n)]
        futures = [self._chunk_pool.submit(self._step_chunk, *c) for c in chunks[1:]]
        stepped, errors = [], []
        for (items, chunk), fut in zip(chunks, [None, *futures], strict=True):
            # every chunk is waited for, even after a failure: a stepped one is recorded
            try:
                result = self._step_chunk(items, chunk) if fut is None else fut.result()
                stepped.append((items, result))
            except Exception as exc:
                errors.append((items, exc))
        self.stats.stepper_calls += len(stepped)
        self.stats.step_seconds += time.perf_counter() - t0
        return stepped, errors

    def _step_chunk(self, items: list[tuple[Device, ValidBatch]], chunk: int) -> BatchStepResult:
        """One stepper call for ``items`` (one config): its result, device b as UE b."""
        config = items[0][0].config
        stepper = self._stepper(items[0][0].key, chunk, config)
        states = [d.filter for d, _ in items]
        ue = np.stack([b.ue_xy for _, b in items])
        return step_batch(stepper, states, ue, [b.detections for _, b in items])

    def _record(
        self, stepped: list[tuple[list[tuple[Device, ValidBatch]], BatchStepResult]]
    ) -> int:
        """Record thread: fold every device's step into its maps; publish them. The number of
        maps published."""
        t0 = time.perf_counter()
        updated: list[tuple[Device, MapSnapshot]] = []
        for items, result in stepped:
            chunk_updated = record_steps(items, result, time.time_ns())
            # "map updated": every device's snapshot (GetMap, WatchMap, queries) reflects its
            # batch; one clock reading per stepper call
            stamps = np.fromiter((b.timestamp_ns for _, b in items), np.int64, len(items))
            self.stats.latency.add(time.time_ns() - stamps[stamps > 0])
            updated += chunk_updated
        self.stats.applied += len(updated)
        published = 0
        if self.on_maps is not None:
            try:
                published = int(self.on_maps(updated) or 0)
            except Exception:
                log.exception("map publication failed")
        self.stats.record_seconds += time.perf_counter() - t0
        return published

    # -- stats ---------------------------------------------------------------------------
    def stats_proto(self) -> types_pb2.ServiceStats:
        s = self.stats
        out = types_pb2.ServiceStats(
            devices=len(self.devices),
            batches_accepted=s.accepted,
            batches_applied=s.applied,
            batches_duplicate=s.duplicates,
            grpc_rejected=s.grpc_rejected,
            zenoh_samples_received=s.zenoh_received,
            zenoh_samples_dropped=sum(s.zenoh_dropped.values()),
            stepper_calls=s.stepper_calls,
            pending_batches=self._pending_total,
            backend=self.config.backend,
            zenoh_maps_published=s.maps_published,
            backpressure_seconds=self.backpressure_seconds,
        )
        out.zenoh_dropped_by_reason.update(s.zenoh_dropped)
        return out


def _fail(work: list, exc: Exception) -> None:
    """Fail the futures of a step's batches that are still waiting."""
    for _, _, fut in work:
        if fut is not None and not fut.done():
            fut.set_exception(exc)
