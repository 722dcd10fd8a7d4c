"""The batched EK-PHD step on Warp: a device-resident ragged batch and the list API.

:class:`DeviceMixtureBatch` keeps every UE's mixture in flat device arrays with offsets and
advances all UEs by one step with the kernels of :mod:`radarmap.kernels.phd_kernels`;
:class:`WarpBatchStepper` wraps it in the contract of
:class:`radarmap.filter.phd.NumpyBatchStepper`. Results equal the numpy stepper's component
for component, in the same order (missed copies, then gated pairs row-major; clusters by head
weight descending; the cap keeps the heaviest in cluster order; births last).

Per step the host launches kernels and 3 prefix sums and reads back one status at the end:
buffers are sized from known bounds (new components <= J_max + 2 M_b per UE) and from the
numbers of pairs and candidates learnt from earlier steps (:class:`StepCapacity`); a step that
ran out of capacity writes nothing and is redone (see :meth:`DeviceMixtureBatch.step`).
"""

import contextlib
import functools
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.phd import (
    BatchStepResult,
    FilterState,
    FlatBatchStepper,
    batch_inputs,
    segment_offsets,
)
from radarmap.kernels import fused_step as F  # noqa: N812
from radarmap.kernels import phd_kernels as K  # noqa: N812
from radarmap.kernels.runtime import default_device, init_warp


def _up(x: np.ndarray, dtype: type, device: str) -> wp.array:
    """A host array on the device: a copy on CUDA; on the CPU device an alias of ``x`` when it
    is contiguous (a Warp copy costs ~3x an alias there). Safe because the kernels never
    write an array that the host passed in: inputs are read, and the per-UE state a kernel
    updates (UE position, birth ids, steps) is uploaded from arrays made for the upload."""
    return wp.array(np.ascontiguousarray(x), dtype=dtype, device=device, copy=False)


def _empty(n: int, dtype: type, device: str) -> wp.array:
    return wp.empty(n, dtype=dtype, device=device)


def _offsets(counts: wp.array) -> wp.array:
    """[0, cumsum(counts)] on the device (length B + 1)."""
    out = wp.zeros(counts.shape[0] + 1, dtype=wp.int32, device=counts.device)
    if counts.shape[0] > 0:
        wp.utils.array_scan(counts, out[1:], inclusive=True)
    return out


def _host_rows(a: wp.array, n: int) -> np.ndarray:
    """The first n rows of a device array on the host. On the CPU device ``numpy()`` is a
    view, and slicing it is ~4x cheaper than slicing the Warp array (a new Warp array, ~16
    us); on CUDA only the n rows are copied."""
    return a.numpy()[:n] if a.device.is_cpu else a[:n].numpy()


def _last(offsets: wp.array) -> int:
    """The last entry of an offsets array (a device-to-host read: synchronises)."""
    if offsets.device.is_cpu:
        return int(offsets.numpy()[-1])  # a view: no copy, no Warp slice
    return int(offsets[offsets.shape[0] - 1 :].numpy()[0])


def _status(status: wp.array | None, device: str) -> wp.array:
    """The step's status ([overflow, pairs, candidates]; see capacity_kernel), new if None."""
    return status if status is not None else wp.zeros(3, dtype=wp.int32, device=device)


def _launch(kernel: wp.Kernel, dim: int | tuple[int, ...], inputs: list, device: str) -> None:
    """wp.launch, skipped when there are no threads."""
    if math.prod(dim if isinstance(dim, tuple) else (dim,)) > 0:
        wp.launch(kernel, dim=dim, inputs=inputs, device=device)


def _mixture_arrays(m: "Mixtures") -> tuple[wp.array, ...]:
    """A mixture's arrays in the order of its fields."""
    return m.weights, m.means, m.covs, m.types, m.birth_ids, m.offsets


@dataclass
class Mixtures:
    """Ragged Gaussian mixtures on a device: UE b owns rows offsets[b]:offsets[b+1]; the
    arrays may be longer than offsets[-1] (a capacity, so that no step reads counts back)."""

    weights: wp.array  # (N,) float64
    means: wp.array  # (N,) vec2d
    covs: wp.array  # (N,) mat22d
    types: wp.array  # (N,) int32
    birth_ids: wp.array  # (N,) int64
    offsets: wp.array  # (B + 1,) int32

    @classmethod
    def allocate(cls, n: int, offsets: wp.array) -> "Mixtures":
        """Uninitialised rows."""
        d = offsets.device
        return cls(
            _empty(n, wp.float64, d),
            _empty(n, wp.vec2d, d),
            _empty(n, wp.mat22d, d),
            _empty(n, wp.int32, d),
            _empty(n, wp.int64, d),
            offsets,
        )

    @classmethod
    def from_host(cls, parts: Sequence[GaussianMixture], device: str) -> "Mixtures":
        """Upload host mixtures, one per UE."""
        counts = np.array([len(p) for p in parts], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        flat = GaussianMixture.concatenate(list(parts))  # new arrays: the states stay apart
        return cls(
            _up(flat.weights.astype(np.float64, copy=False), wp.float64, device),
            _up(flat.means.reshape(-1, 2).astype(np.float64, copy=False), wp.vec2d, device),
            _up(flat.covs.reshape(-1, 2, 2).astype(np.float64, copy=False), wp.mat22d, device),
            _up(flat.types.astype(np.int32), wp.int32, device),
            _up(flat.birth_ids.astype(np.int64, copy=False), wp.int64, device),
            _up(offsets, wp.int32, device),
        )

    def to_host(self) -> tuple[GaussianMixture, np.ndarray]:
        """The flat host mixture (the used rows) and the host offsets."""
        offsets = self.offsets.numpy().astype(np.int64)
        n = int(offsets[-1])
        flat = GaussianMixture(
            weights=_host_rows(self.weights, n),
            means=_host_rows(self.means, n).reshape(-1, 2),
            covs=_host_rows(self.covs, n).reshape(-1, 2, 2),
            types=_host_rows(self.types, n).astype(np.int8),
            birth_ids=_host_rows(self.birth_ids, n),
        )
        return flat, offsets

    def split(self) -> list[GaussianMixture]:
        """One host mixture per UE."""
        flat, off = self.to_host()
        return [flat.select(slice(off[b], off[b + 1])) for b in range(len(off) - 1)]


@dataclass
class ComponentTermsDevice:
    """Predicted components and their update terms (predict_terms_kernel outputs)."""

    weights: wp.array
    means: wp.array
    covs: wp.array
    h: wp.array
    S: wp.array
    S_inv: wp.array
    gain: wp.array
    posterior_cov: wp.array
    log_norm: wp.array


@dataclass
class PairsDevice:
    """The all-pairs matrix in ragged row-major layout."""

    offsets: wp.array  # (B + 1,) int32: prefix sum of J_b M_b
    innovation: wp.array
    mahalanobis2: wp.array
    gate: wp.array  # int32
    likelihood: wp.array
    numerator: wp.array


def predict_terms(
    mix: Mixtures,
    ue_prev: wp.array,
    has_prev: wp.array,
    ue: wp.array,
    config: PhdConfig,
) -> ComponentTermsDevice:
    """Predict every component to its UE's new position and compute its update terms."""
    n = mix.weights.shape[0]
    d = mix.weights.device
    out = ComponentTermsDevice(
        _empty(n, wp.float64, d),
        _empty(n, wp.vec2d, d),
        _empty(n, wp.mat22d, d),
        _empty(n, wp.vec2d, d),
        _empty(n, wp.mat22d, d),
        _empty(n, wp.mat22d, d),
        _empty(n, wp.mat22d, d),
        _empty(n, wp.mat22d, d),
        _empty(n, wp.float64, d),
    )
    noise = wp.mat22d(*config.measurement_cov.ravel().tolist())
    _launch(
        K.predict_terms_kernel,
        n,
        [
            mix.offsets,
            mix.weights,
            mix.means,
            mix.covs,
            mix.types,
            ue_prev,
            has_prev,
            ue,
            noise,
            config.survival_probability,
            int(config.reflector_jacobian == "exact"),
            out.weights,
            out.means,
            out.covs,
            out.h,
            out.S,
            out.S_inv,
            out.gain,
            out.posterior_cov,
            out.log_norm,
        ],
        d,
    )
    return out


def pair_likelihoods(
    comp_off: wp.array,
    terms: ComponentTermsDevice,
    det_off: wp.array,
    detections: wp.array,
    config: PhdConfig,
    capacity: int | None = None,
    status: wp.array | None = None,
    per_component: bool | None = None,
) -> PairsDevice:
    """Innovation, Mahalanobis distance, gate, likelihood and eq.-(8) numerator of all pairs.

    ``capacity``: pair rows to allocate (None: read the number back); more pairs than that set
    the overflow flag of ``status``. ``per_component``: ``pair_kernel`` with one thread per
    component looping over its detections (faster on Warp's CPU backend) instead of one per
    pair; None: per component on the CPU, per pair on CUDA.
    """
    d = comp_off.device
    B = comp_off.shape[0] - 1
    counts = _empty(B, wp.int32, d)
    _launch(K.pair_counts_kernel, B, [comp_off, det_off, counts], d)
    offsets = _offsets(counts)
    n = _last(offsets) if capacity is None else capacity
    _launch(K.capacity_kernel, 1, [offsets, n, 1, _status(status, d)], d)
    out = PairsDevice(
        offsets,
        _empty(n, wp.vec2d, d),
        _empty(n, wp.float64, d),
        _empty(n, wp.int32, d),
        _empty(n, wp.float64, d),
        _empty(n, wp.float64, d),
    )
    if per_component is None:
        per_component = wp.get_device(d).is_cpu
    if per_component:
        out.gate.zero_()
    _launch(
        K.pair_kernel,
        terms.weights.shape[0] if per_component else n,
        [
            offsets,
            comp_off,
            det_off,
            terms.weights,
            terms.h,
            terms.S_inv,
            terms.log_norm,
            detections,
            config.gate_threshold,
            config.detection_probability,
            int(per_component),
            out.innovation,
            out.mahalanobis2,
            out.gate,
            out.likelihood,
            out.numerator,
        ],
        d,
    )
    return out


def update(
    mix: Mixtures,
    terms: ComponentTermsDevice,
    pairs: PairsDevice,
    det_off: wp.array,
    n_det: int,
    config: PhdConfig,
    capacity: int | None = None,
    status: wp.array | None = None,
) -> tuple[Mixtures, wp.array]:
    """The unreduced posterior (missed copies, then gated pairs) and per-detection gated flags.

    ``capacity``: candidate rows to allocate (None: read the number back); more candidates set
    the overflow flag of ``status``, and nothing is written once it is set.
    """
    d = mix.weights.device
    status = _status(status, d)
    n_pairs = pairs.gate.shape[0]
    denom = _empty(n_det, wp.float64, d)
    gated = _empty(n_det, wp.int32, d)
    _launch(
        K.detection_norm_kernel,
        n_det,
        [
            det_off,
            mix.offsets,
            pairs.offsets,
            pairs.numerator,
            pairs.gate,
            config.clutter_intensity,
            status,
            denom,
            gated,
        ],
        d,
    )
    gate_scan = _empty(n_pairs + 1, wp.int32, d)
    gate_scan[:1].zero_()
    if n_pairs > 0:
        wp.utils.array_scan(pairs.gate, gate_scan[1:], inclusive=True)
    B = mix.offsets.shape[0] - 1
    cand_off = _empty(B + 1, wp.int32, d)
    _launch(
        K.candidate_offsets_kernel,
        B + 1,
        [mix.offsets, pairs.offsets, gate_scan, status, cand_off],
        d,
    )
    n_cand = _last(cand_off) if capacity is None else capacity
    _launch(K.capacity_kernel, 1, [cand_off, n_cand, 2, status], d)
    cand = Mixtures.allocate(n_cand, cand_off)
    outs = [cand.weights, cand.means, cand.covs, cand.types, cand.birth_ids]
    _launch(
        K.missed_kernel,
        mix.weights.shape[0],
        [
            mix.offsets,
            cand_off,
            terms.weights,
            terms.means,
            terms.covs,
            mix.types,
            mix.birth_ids,
            1.0 - config.detection_probability,
            status,
            *outs,
        ],
        d,
    )
    _launch(
        K.detected_kernel,
        n_pairs,
        [
            pairs.offsets,
            mix.offsets,
            det_off,
            cand_off,
            pairs.gate,
            gate_scan,
            pairs.numerator,
            denom,
            pairs.innovation,
            terms.means,
            terms.gain,
            terms.posterior_cov,
            mix.types,
            mix.birth_ids,
            status,
            *outs,
        ],
        d,
    )
    return cand, gated


def reduce(
    cand: Mixtures,
    out: Mixtures,
    out_slot: wp.array,
    config: PhdConfig,
    parallel: bool | None = None,
    status: wp.array | None = None,
) -> wp.array:
    """Prune, merge and cap every UE's mixture into ``out`` at ``out_slot[b]``; the counts.

    ``parallel``: the parallel kernels (threads per candidate, bit-set merge rows; UEs of more
    than MERGE_LIMIT kept candidates fall back to reduce_kernel) or reduce_kernel alone (one
    thread per UE). The default is parallel on CUDA, one thread per UE on the CPU (faster there).
    """
    d = cand.weights.device
    n = cand.weights.shape[0]
    B = cand.offsets.shape[0] - 1
    if parallel is None:
        parallel = wp.get_device(d).is_cuda
    off, st = cand.offsets, _status(status, d)
    inv = _empty(n, wp.mat22d, d)
    _launch(K.inverse_kernel, n, [cand.covs, inv], d)
    counts = _empty(B, wp.int32, d)
    order, heads, keep = (_empty(n, wp.int32, d) for _ in range(3))
    sw, sm, sP = _empty(n, wp.float64, d), _empty(n, wp.vec2d, d), _empty(n, wp.mat22d, d)
    outs = [out.weights, out.means, out.covs, out.types, out.birth_ids]
    if parallel:
        kept, n_heads = _empty(B, wp.int32, d), _empty(B, wp.int32, d)
        rows = wp.empty((n, K.MERGE_WORDS), dtype=wp.uint64, device=d)
        _launch(
            K.prune_rank_kernel, n, [off, st, cand.weights, config.prune_threshold, order, kept], d
        )
        _launch(
            K.merge_rows_kernel,
            (n, K.MERGE_WORDS),
            [off, st, kept, order, cand.means, inv, cand.types, config.merge_threshold, rows],
            d,
        )
        J_max = int(config.max_components)
        _launch(
            K.merge_heads_kernel,
            B,
            [off, st, kept, J_max, rows, heads, n_heads, counts],
            d,
        )
        _launch(
            K.merge_clusters_kernel,
            n,
            [
                off,
                st,
                kept,
                n_heads,
                order,
                heads,
                rows,
                cand.weights,
                cand.means,
                cand.covs,
                sw,
                sm,
                sP,
            ],
            d,
        )
        _launch(K.cap_keep_kernel, n, [off, st, n_heads, sw, J_max, keep], d)
        _launch(
            K.cap_write_kernel,
            n,
            [
                off,
                st,
                n_heads,
                keep,
                order,
                heads,
                sw,
                sm,
                sP,
                cand.types,
                cand.birth_ids,
                out_slot,
                *outs,
            ],
            d,
        )
    # last: reduce_kernel's first loop rewrites every UE's ``order`` before it returns
    _launch(
        K.reduce_kernel,
        B,
        [
            off,
            st,
            cand.weights,
            cand.means,
            cand.covs,
            inv,
            cand.types,
            cand.birth_ids,
            config.prune_threshold,
            config.merge_threshold,
            int(config.max_components),
            K.MERGE_LIMIT if parallel else -1,
            order,
            keep,
            heads,
            sw,
            sm,
            sP,
            out_slot,
            *outs,
            counts,
        ],
        d,
    )
    return counts


def births(
    det_off: wp.array,
    detections: wp.array,
    gated: wp.array,
    ue: wp.array,
    next_birth_id: wp.array,
    out: Mixtures,
    out_slot: wp.array,
    post_count: wp.array,
    config: PhdConfig,
    status: wp.array | None = None,
) -> tuple[wp.array, wp.array]:
    """Births of the ungated detections after each UE's posterior; (total, birth) counts."""
    d = det_off.device
    B = det_off.shape[0] - 1
    total = _empty(B, wp.int32, d)
    n_birth = _empty(B, wp.int32, d)
    noise = wp.mat22d(*config.measurement_cov.ravel().tolist())
    _launch(
        K.births_kernel,
        B,
        [
            det_off,
            _status(status, d),
            detections,
            gated,
            ue,
            noise,
            config.birth_weight,
            out_slot,
            post_count,
            next_birth_id,
            out.weights,
            out.means,
            out.covs,
            out.types,
            out.birth_ids,
            total,
            n_birth,
        ],
        d,
    )
    return total, n_birth


@dataclass
class DeviceStepOutput:
    """What a device step produced besides the new state (all on the device).

    UE b's posterior is the first ``posterior_count[b]`` components of its new state, its
    births the ``2 * birth_count[b]`` after them; ``gated`` is per detection (int32 0/1).
    A fused step's arrays, like its new mixtures, are rewritten by the step after next
    (:class:`FusedStepBuffers`): copy what must outlive that.
    """

    posterior_count: wp.array
    birth_count: wp.array
    gated: wp.array


@dataclass
class StepCapacity:
    """Pair and candidate rows a step allocates: learnt from earlier steps (the largest seen
    plus a quarter), shared by copies of a batch; 0 until a step has run."""

    pairs: int = 0
    candidates: int = 0
    fused_slot: int = 0  # candidate rows per UE of the fused step (<= fused_step.CAND_SLOT)

    def learn(self, status: np.ndarray) -> None:
        """Grow to the numbers of pairs and candidates a step needed (status[1], status[2])."""
        self.pairs = max(self.pairs, _headroom(int(status[1])))
        self.candidates = max(self.candidates, _headroom(int(status[2])))

    def learn_fused(self, largest: int) -> None:
        """Grow the fused step's slot to the most candidates a UE needed (plus a quarter)."""
        self.fused_slot = max(self.fused_slot, min(F.CAND_SLOT, largest + largest // 4 + 8))

    def fit_fused(self, attempt: Callable[[int], tuple[int, int]]) -> bool:
        """Run ``attempt(cand_slot)``, one try of the fused step that returns its status
        (overflow, most candidates of a UE), with the learnt slot, and redo it with the slot
        grown to what a UE needed while one needed more than its slot held. False when a UE
        is beyond the fused limits (the multi-launch step must take the batch)."""
        cand_slot = self.fused_slot or 128
        while True:
            overflow, largest = attempt(cand_slot)
            if overflow == 0:
                self.learn_fused(largest)
                return True
            if largest <= cand_slot or largest > F.CAND_SLOT:
                return False
            self.learn_fused(largest)
            cand_slot = self.fused_slot


def _headroom(n: int) -> int:
    return n + n // 4 + 64


PADDED_OUTPUT = (("ow", wp.float64), ("om", wp.vec2d), ("oP", wp.mat22d), ("otype", wp.int32),
                 ("obid", wp.int64))  # fmt: skip


class RecordedLaunches:
    """Kernel launches recorded once (``record_cmd``) and replayed, their parameters re-packed
    only where an input is not the one of the previous launch of that kernel: most of the
    fused step's ~75 inputs are scratch buffers and settings that stay the same objects from
    step to step, and packing them all cost ~0.3 ms per launch on the CPU machine and ~0.2
    ms of host time on an H100 (bench/RESULTS.md)."""

    def __init__(self, device: str) -> None:
        self.device = device
        self._launches: dict[wp.Kernel, tuple[wp.Launch, list]] = {}

    def launch(self, kernel: wp.Kernel, dim: int, inputs: list, block_dim: int = 0) -> None:
        """``wp.launch(kernel, dim, inputs)``, or with ``block_dim`` > 0
        ``wp.launch_tiled(kernel, [dim], inputs, block_dim)``; nothing when dim is 0."""
        if dim == 0:
            return
        launch_dim = [dim, block_dim] if block_dim else [dim]
        cached = self._launches.get(kernel)
        if cached is None or (block_dim and cached[0].block_dim != block_dim):
            common = {"inputs": inputs, "device": self.device, "record_cmd": True}
            if block_dim:
                cmd = wp.launch_tiled(kernel, dim=[dim], block_dim=block_dim, **common)
            else:
                cmd = wp.launch(kernel, dim=dim, **common)
            self._launches[kernel] = (cmd, list(inputs))  # references: ids stay unique
        else:
            cmd, last = cached
            for i, value in enumerate(inputs):
                if not _same_input(value, last[i]):
                    cmd.set_param_at_index(i, value)
                    last[i] = value
            cmd.set_dim(launch_dim)
        cmd.launch()


class FusedScratch:
    """The fused step's scratch buffers by name, grown (plus a quarter) to the largest step
    seen and reused, so that a step allocates only what it returns. One per thread and
    device (:func:`fused_scratch`): Warp's CPU launches run on the calling thread, so two
    threads stepping at once must not share buffers."""

    def __init__(self, device: str) -> None:
        self.device = device
        self._arrays: dict[str, wp.array] = {}
        self._views: dict[str, tuple[wp.array, np.ndarray]] = {}
        # the list API's launches on the CPU device, and those of a batch's two output sets
        # (kept here, not per set, so that a batch made per call replays them too)
        self.launches = RecordedLaunches(device)
        self.set_launches = (RecordedLaunches(device), RecordedLaunches(device))

    def get(self, name: str, n: int, dtype: type, width: int = 0) -> wp.array:
        """At least n rows (of ``width`` columns when width > 0), contents undefined."""
        a = self._arrays.get(name)
        if a is None or a.shape[0] < n:
            rows = _headroom(n)
            a = wp.empty((rows, width) if width else rows, dtype=dtype, device=self.device)
            self._arrays[name] = a
        return a

    def host(self, name: str, n: int, dtype: type) -> tuple[wp.array, np.ndarray]:
        """:meth:`get` and a numpy view of all its rows (the CPU device only: its arrays are
        host memory), the view made once per array (``numpy()`` costs ~4 us)."""
        a = self.get(name, n, dtype)
        view = self._views.get(name)
        if view is None or view[0] is not a:
            view = self._views[name] = (a, a.numpy())
        return view

    def status_view(self, status: wp.array) -> np.ndarray:
        """A step's status on the host, once its kernels are done: on CUDA copied into one
        pinned array kept for the purpose (pinned memory is slow to allocate, and a copy into
        it is ~20 us faster than ``numpy()``), on the CPU device a view."""
        if wp.get_device(self.device).is_cpu:
            return status.numpy()
        pinned = self._arrays.get("status_pinned")
        if pinned is None:
            pinned = self._arrays["status_pinned"] = wp.empty(
                2, dtype=wp.int32, device="cpu", pinned=True
            )
            self._views["status_pinned"] = (pinned, pinned.numpy())
        wp.copy(pinned, status)
        wp.synchronize_stream(wp.get_stream(self.device))
        return self._views["status_pinned"][1]

    def padded_output(self, n: int) -> list[wp.array]:
        """The fused step's padded output rows (weights, means, covs, types, birth ids)."""
        return [self.get(name, n, dtype) for name, dtype in PADDED_OUTPUT]


def _same_input(value: object, last: object) -> bool:
    """Whether a kernel input needs no re-packing: the same object, or an equal Python
    scalar of the same type."""
    if value is last:
        return True
    return type(value) is type(last) and type(value) in (int, float, bool) and value == last


_scratch = threading.local()

# Warp 1.19's CPU tiled launches bind each block's shared-memory storage through one
# process-wide pointer ("ideally this would be thread_local", native/tile.h), so two threads
# must not run a tiled CPU launch at once: they would share (and crash on) one block's
# storage. The generated code binds it even for a kernel that allocates no tiles.
_cpu_tile_launch = threading.Lock()


def fused_scratch(device: "str | wp.Device") -> FusedScratch:
    """This thread's scratch for ``device``."""
    by_device = getattr(_scratch, "by_device", None)
    if by_device is None:
        by_device = _scratch.by_device = {}
    alias = wp.get_device(device).alias
    if alias not in by_device:
        by_device[alias] = FusedScratch(alias)
    return by_device[alias]


@functools.cache
def _noise(cov: tuple[float, ...]) -> wp.mat22d:
    """The measurement noise as a kernel input: one object per value, so that a recorded
    launch finds it unchanged from step to step."""
    return wp.mat22d(*cov)


def launch_fused_step(
    scratch: FusedScratch,
    c: PhdConfig,
    block_dim: int,
    B: int,
    n_comp: int,
    n_det: int,
    cand_slot: int,
    reads: list[wp.array],
    writes: list[wp.array],
    launches: RecordedLaunches,
) -> None:
    """One launch of the fused step kernel over B UEs (``n_comp`` components, ``n_det``
    detections in all) through ``launches``: ``reads`` are its inputs from ``comp_off`` to
    ``next_birth_id`` and ``writes`` its outputs from ``status`` to ``next_birth_out``, in its
    signature's order; the settings come from ``c`` and the rest from ``scratch``."""
    n_cand = B * cand_slot

    def per(n: int, *named: tuple[str, type]) -> list[wp.array]:
        return [scratch.get(name, n, dtype) for name, dtype in named]

    inputs = [
        *reads,
        _noise(tuple(c.measurement_cov.ravel().tolist())), c.survival_probability,
        int(c.reflector_jacobian == "exact"), c.gate_threshold, c.detection_probability,
        c.clutter_intensity, c.prune_threshold, c.merge_threshold, int(c.max_components),
        c.birth_weight, cand_slot,
        *per(n_comp, ("w_pred", wp.float64), ("h_pred", wp.vec2d), ("S_inv", wp.mat22d),
             ("log_norm", wp.float64)),
        *per(n_comp if block_dim == 1 else 1, ("pred_mean", wp.vec2d), ("pred_cov", wp.mat22d),
             ("gain", wp.mat22d), ("post_cov", wp.mat22d)),
        *per(n_det, ("range_sorted", wp.float64), ("range_order", wp.int32)),
        scratch.get("gate_bits", n_comp, wp.uint64, F.GATE_WORDS),
        scratch.get("gate_count", n_comp, wp.int32),
        scratch.get("pair_row", n_comp, wp.int32),
        scratch.get("denom", n_det, wp.float64),
        *per(n_cand, ("cw", wp.float64), ("cm", wp.vec2d), ("cP", wp.mat22d),
             ("cP_inv", wp.mat22d), ("ctype", wp.int32), ("cbid", wp.int64)),
        *per(n_cand, ("sw", wp.float64), ("sm", wp.vec2d), ("sP", wp.mat22d), ("keep", wp.int32)),
        scratch.get("sorted", n_cand, wp.int32),
        scratch.get("members", n_cand, wp.uint64, K.MERGE_WORDS),
        scratch.get("heads", n_cand, wp.int32),
        scratch.get("n_heads", B, wp.int32),
        scratch.get("type_words", B, wp.uint64, K.MERGE_WORDS),
        *writes,
    ]  # fmt: skip
    kernel = F.fused_step_kernel_one_lane if block_dim == 1 else F.fused_step_kernel
    is_cpu = wp.get_device(scratch.device).is_cpu
    with _cpu_tile_launch if is_cpu else contextlib.nullcontext():
        launches.launch(kernel, B, inputs, block_dim)


class FusedStepBuffers:
    """What a fused step of a :class:`DeviceMixtureBatch` writes: the new mixtures (rows for
    ``rows`` components, offsets for ``num_ues``), the step's outputs and its status. A batch
    keeps two (``parity`` 0 and 1) and alternates, the set a step writes holding the state of
    the step before last, and each parity has its recorded launches in the thread's scratch
    (``FusedScratch.set_launches``). So a step in the steady state allocates nothing and
    re-packs only the kernel inputs that are new arrays (the caller's UE positions and
    detections, when they are). On an H100 this cut the host's share of a step from ~0.45
    ms to ~0.14 ms (bench/RESULTS.md, session 24)."""

    def __init__(self, num_ues: int, rows: int, detections: int, device: str, parity: int) -> None:
        self.parity = parity
        offsets = wp.zeros(num_ues + 1, dtype=wp.int32, device=device)
        self.mixtures = Mixtures.allocate(rows, offsets)
        # the inclusive scan's destination (a batch of no UEs has none)
        self.offsets_tail = offsets[1:] if num_ues > 0 else None
        self.posterior_count, self.birth_count, self.total = (
            _empty(num_ues, wp.int32, device) for _ in range(3)
        )
        self.gated = _empty(detections, wp.int32, device)
        self._gated_view = self.gated
        self.status = wp.zeros(2, dtype=wp.int32, device=device)

    def fits(self, rows: int, detections: int) -> bool:
        """Whether a step of ``rows`` output rows and ``detections`` detections fits."""
        return rows <= self.mixtures.weights.shape[0] and detections <= self.gated.shape[0]

    def output(self, detections: int) -> DeviceStepOutput:
        """The step's outputs, ``gated`` cut to this step's detections."""
        if self._gated_view.shape[0] != detections:
            self._gated_view = self.gated[:detections]
        return DeviceStepOutput(self.posterior_count, self.birth_count, self._gated_view)

    def read_status(self, scratch: FusedScratch) -> tuple[int, int]:
        """(overflow, most candidates of a UE): waits for the step's kernels."""
        view = scratch.status_view(self.status)
        return int(view[0]), int(view[1])


class DeviceMixtureBatch:
    """Every UE's filter state on one device: ragged mixtures plus per-UE ue_prev, birth ids
    and step counters. :meth:`step` advances all UEs in place without per-UE Python work.

    ``parallel_reduce``: which reduction :func:`reduce` runs (None: per device).
    ``fused``: run a step as :mod:`radarmap.kernels.fused_step`'s one block per UE, falling
    back to the multi-launch step for a batch where a UE does not fit its limits (the default
    on every device; on an H100 it is equal to numpy and 2.5x faster, ``bash bench/gpu.sh``
    checks and times both paths on a card); ``block_dim``: the fused kernel's lanes per UE (None:
    ``fused_step.BLOCK_DIM_CUDA`` on CUDA, 1 on the CPU; more than 1 on the CPU needs
    ``warp.config.enable_cpu_blocks``).

    A fused step writes into the batch's spare :class:`FusedStepBuffers` and keeps the set it
    read from as the next spare, so ``mixtures`` and a step's outputs stay valid until the
    step after next rewrites them (:meth:`copy` and :meth:`to_states` keep a state).
    """

    def __init__(
        self,
        mixtures: Mixtures,
        ue_prev: wp.array,
        has_prev: wp.array,
        next_birth_id: wp.array,
        steps: wp.array,
        config: PhdConfig | None = None,
        capacity: StepCapacity | None = None,
        parallel_reduce: bool | None = None,
        host_counts: np.ndarray | None = None,
        fused: bool = True,
        block_dim: int | None = None,
    ) -> None:
        self.mixtures = mixtures
        self.ue_prev = ue_prev
        self.has_prev = has_prev
        self.next_birth_id = next_birth_id
        self.steps = steps
        self.config = config or PhdConfig()
        self.device = mixtures.weights.device
        self.capacity = capacity or StepCapacity()
        self.parallel_reduce = parallel_reduce
        self._host_counts = host_counts  # components per UE while known on the host
        # the fused step's two output sets: the one holding ``mixtures`` (None when they
        # came from elsewhere) and the one the next step writes (see FusedStepBuffers)
        self._written: FusedStepBuffers | None = None
        self._spare: FusedStepBuffers | None = None
        is_cuda = wp.get_device(self.device).is_cuda
        self.fused = fused
        self.block_dim = block_dim or (F.BLOCK_DIM_CUDA if is_cuda else 1)
        F.check_block_dim(self.block_dim)

    @property
    def num_ues(self) -> int:
        return self.ue_prev.shape[0]

    @classmethod
    def from_states(
        cls,
        states: Sequence[FilterState],
        config: PhdConfig | None = None,
        device: str | None = None,
        capacity: StepCapacity | None = None,
        parallel_reduce: bool | None = None,
        fused: bool = True,
        block_dim: int | None = None,
    ) -> "DeviceMixtureBatch":
        """Upload host filter states (the states are not modified)."""
        device = device or default_device()
        init_warp()
        prev = np.array(
            [s.ue_xy if s.ue_xy is not None else (0.0, 0.0) for s in states], dtype=np.float64
        ).reshape(-1, 2)
        return cls(
            Mixtures.from_host([s.mixture for s in states], device),
            _up(prev, wp.vec2d, device),
            _up(np.array([s.ue_xy is not None for s in states], dtype=np.int32), wp.int32, device),
            _up(np.array([s.next_birth_id for s in states], dtype=np.int64), wp.int64, device),
            _up(np.array([s.steps for s in states], dtype=np.int64), wp.int64, device),
            config,
            capacity,
            parallel_reduce,
            np.array([len(s.mixture) for s in states], dtype=np.int64),
            fused,
            block_dim,
        )

    def to_states(self) -> list[FilterState]:
        """Host copies of the states."""
        prev = self.ue_prev.numpy().reshape(-1, 2)
        has = self.has_prev.numpy()
        ids = self.next_birth_id.numpy()
        steps = self.steps.numpy()
        return [
            FilterState(m, prev[b].copy() if has[b] else None, int(ids[b]), int(steps[b]))
            for b, m in enumerate(self.mixtures.split())
        ]

    def copy(self) -> "DeviceMixtureBatch":
        """A deep copy on the same device (sharing the learnt step capacity)."""
        return DeviceMixtureBatch(
            Mixtures(*(wp.clone(a) for a in _mixture_arrays(self.mixtures))),
            wp.clone(self.ue_prev),
            wp.clone(self.has_prev),
            wp.clone(self.next_birth_id),
            wp.clone(self.steps),
            self.config,
            self.capacity,
            self.parallel_reduce,
            self._host_counts,
            self.fused,
            self.block_dim,
        )

    def assign(self, other: "DeviceMixtureBatch") -> None:
        """Set this batch's state to a copy of ``other``'s (same device and UEs), written into
        the output set that holds this batch's state where it has the rows, so that the next
        step still finds its spare set (a benchmark's or a replay's reset between steps)."""
        if other.num_ues != self.num_ues or other.device != self.device:
            raise ValueError("other: must have as many UEs, on the same device")
        src = other.mixtures
        n = src.weights.shape[0]
        held = self._written
        if held is None or not held.fits(n, 0):
            self.mixtures = Mixtures(*(wp.empty_like(a) for a in _mixture_arrays(src)))
            self._written = None
        else:
            self.mixtures = held.mixtures
        for dst, a in zip(_mixture_arrays(self.mixtures), _mixture_arrays(src), strict=True):
            wp.copy(dst, a, count=a.shape[0])
        for dst, a in (
            (self.ue_prev, other.ue_prev),
            (self.has_prev, other.has_prev),
            (self.next_birth_id, other.next_birth_id),
            (self.steps, other.steps),
        ):
            wp.copy(dst, a)
        self._host_counts = other._host_counts

    def _capacities(self, det_off: np.ndarray | None, n_det: int) -> tuple[int, int]:
        """Pair and candidate rows for this step: exact pairs while the host knows every UE's
        numbers of components and detections, else the learnt capacity (a guess at first)."""
        n_comp = self.mixtures.weights.shape[0]
        if self._host_counts is not None and det_off is not None:
            pairs = int(np.dot(self._host_counts, np.diff(det_off)))
        else:
            pairs = self.capacity.pairs or n_comp * -(-n_det // max(self.num_ues, 1))
        candidates = self.capacity.candidates or n_comp + pairs // 8 + 64
        return pairs, min(candidates, n_comp + pairs)

    def step(
        self,
        ue_xy: np.ndarray | wp.array,
        detection_offsets: np.ndarray | wp.array,
        detections: np.ndarray | wp.array,
        stage_times: dict[str, float] | None = None,
    ) -> DeviceStepOutput:
        """Advance every UE by one step: UE b at ue_xy[b] with detections
        ``detections[detection_offsets[b]:detection_offsets[b+1]]`` ([range_m, azimuth_rad]).
        Host arrays are uploaded; device arrays (vec2d, int32) are used as they are.

        Buffers are sized by :class:`StepCapacity`, so the step only launches kernels and
        reads back one status (3 integers) at its end; when a stage ran out of capacity, no
        kernel after it wrote anything, and the step is redone with the capacity it needed.

        With ``stage_times``, the device is synchronised after each stage and the stage's wall
        time is added under its name (for profiling; it serialises the launches).
        """
        d = self.device
        clock = [time.perf_counter()]

        def stage(name: str) -> None:
            if stage_times is not None:
                wp.synchronize_device(d)
                now = time.perf_counter()
                stage_times[name] = stage_times.get(name, 0.0) + now - clock[0]
                clock[0] = now

        host_off = None if isinstance(detection_offsets, wp.array) else detection_offsets
        ue = ue_xy if isinstance(ue_xy, wp.array) else _up(ue_xy, wp.vec2d, d)
        det_off = (
            detection_offsets
            if host_off is None
            else _up(np.asarray(host_off, dtype=np.int32), wp.int32, d)
        )
        z = detections if isinstance(detections, wp.array) else _up(detections, wp.vec2d, d)
        # the kernels read their arrays unchecked (phd_kernels.load): a strided view is copied
        ue, det_off, z = ue.contiguous(), det_off.contiguous(), z.contiguous()
        if ue.shape[0] != self.num_ues or det_off.shape[0] != self.num_ues + 1:
            raise ValueError("ue_xy and detection_offsets must have one entry per UE")
        stage("upload")
        if self.fused:
            out = self._fused_step(ue, det_off, z, stage)
            if out is not None:
                return out
        pairs_cap, cand_cap = self._capacities(host_off, z.shape[0])
        while True:
            status = wp.zeros(3, dtype=wp.int32, device=d)
            new, out = self._attempt(ue, det_off, z, pairs_cap, cand_cap, status, stage)
            totals = status.numpy()
            stage("status")
            if totals[0] == 0:
                break
            pairs_cap = max(pairs_cap, int(totals[1]))
            cand_cap = max(cand_cap, int(totals[2]), self.mixtures.weights.shape[0] + pairs_cap)
        self.capacity.learn(totals)
        self.mixtures = new
        self._written = None
        self._host_counts = None
        return out

    def _fused_step(
        self, ue: wp.array, det_off: wp.array, z: wp.array, stage: Callable[[str], None]
    ) -> DeviceStepOutput | None:
        """The step as one fused launch (plus compaction) into the spare
        :class:`FusedStepBuffers`; None when a UE does not fit the fused limits (the state is
        then unchanged). A slot too small for a UE's candidates is grown to what it needed
        and the step redone."""
        n_det = z.shape[0]
        n_out = self.num_ues * int(self.config.max_components) + 2 * n_det
        buffers = self._spare
        if buffers is None or not buffers.fits(n_out, n_det):
            parity = 0 if self._written is None else 1 - self._written.parity
            buffers = FusedStepBuffers(self.num_ues, _headroom(n_out), n_det + n_det // 4,
                                       self.device, parity)  # fmt: skip

        def attempt(cand_slot: int) -> tuple[int, int]:
            self._fused_attempt(ue, det_off, z, cand_slot, n_out, buffers)
            result = buffers.read_status(fused_scratch(self.device))
            stage("fused")
            return result

        if not self.capacity.fit_fused(attempt):
            self._spare = buffers
            return None
        self._spare, self._written = self._written, buffers
        self.mixtures = buffers.mixtures
        self._host_counts = None
        return buffers.output(n_det)

    def _fused_attempt(
        self, ue: wp.array, det_off: wp.array, z: wp.array, cand_slot: int, n_out: int,
        out: FusedStepBuffers,
    ) -> None:  # fmt: skip
        """One try of :meth:`_fused_step` into ``out`` (``n_out`` padded output rows); the
        state is only changed when ``out.status[0]`` stays 0."""
        d, c, B, mix = self.device, self.config, self.num_ues, self.mixtures
        n_comp, n_det = mix.weights.shape[0], z.shape[0]
        J_max = int(c.max_components)
        scratch = fused_scratch(d)
        launches = scratch.set_launches[out.parity]
        run = launches.launch
        out.status.zero_()
        slot = scratch.get("slot", B + 1, wp.int32)
        run(K.slot_kernel, B + 1, [det_off, J_max, slot])
        padded = scratch.padded_output(n_out)
        next_ids = scratch.get("next_ids", B, wp.int64)
        reads = [mix.offsets, mix.weights, mix.means, mix.covs, mix.types, mix.birth_ids,
                 self.ue_prev, self.has_prev, ue, det_off, z, self.next_birth_id]  # fmt: skip
        writes = [out.status, out.gated, *padded, out.posterior_count, out.birth_count,
                  out.total, next_ids]  # fmt: skip
        launch_fused_step(
            scratch, c, self.block_dim, B, n_comp, n_det, cand_slot, reads, writes, launches
        )
        new = out.mixtures
        if out.offsets_tail is not None:
            wp.utils.array_scan(out.total, out.offsets_tail, inclusive=True)
        run(K.compact_kernel, n_out, [new.offsets, slot, out.status, *padded, new.weights,
                                      new.means, new.covs, new.types, new.birth_ids])  # fmt: skip
        run(F.commit_kernel, B, [ue, next_ids, out.status, self.ue_prev, self.has_prev,
                                 self.next_birth_id, self.steps])  # fmt: skip

    def _attempt(
        self,
        ue: wp.array,
        det_off: wp.array,
        z: wp.array,
        pairs_cap: int,
        cand_cap: int,
        status: wp.array,
        stage: Callable[[str], None],
    ) -> tuple[Mixtures, DeviceStepOutput]:
        """One try of :meth:`step` with the given capacities; the state is only changed when
        status[0] stays 0."""
        d, c, B = self.device, self.config, self.num_ues
        mix = self.mixtures
        terms = predict_terms(mix, self.ue_prev, self.has_prev, ue, c)
        stage("predict_terms")
        pairs = pair_likelihoods(mix.offsets, terms, det_off, z, c, pairs_cap, status)
        stage("pairs")
        cand, gated = update(mix, terms, pairs, det_off, z.shape[0], c, cand_cap, status)
        stage("update")
        slot = _empty(B + 1, wp.int32, d)
        _launch(K.slot_kernel, B + 1, [det_off, int(c.max_components), slot], d)
        n_out = B * int(c.max_components) + 2 * z.shape[0]  # slot[B]
        padded = Mixtures.allocate(n_out, slot)
        stage("allocate")
        post_count = reduce(cand, padded, slot, c, self.parallel_reduce, status)
        stage("reduce")
        total, n_birth = births(
            det_off, z, gated, ue, self.next_birth_id, padded, slot, post_count, c, status
        )
        _launch(K.advance_ue_kernel, B, [ue, self.ue_prev, self.has_prev, self.steps, status], d)
        stage("births")
        new = Mixtures.allocate(n_out, _offsets(total))
        _launch(
            K.compact_kernel,
            n_out,
            [
                new.offsets,
                slot,
                status,
                padded.weights,
                padded.means,
                padded.covs,
                padded.types,
                padded.birth_ids,
                new.weights,
                new.means,
                new.covs,
                new.types,
                new.birth_ids,
            ],
            d,
        )
        stage("compact")
        return new, DeviceStepOutput(post_count, n_birth, gated)


class WarpBatchStepper(FlatBatchStepper):
    """One EK-PHD step for any number of UEs on a Warp device, with the contract of
    :meth:`radarmap.filter.phd.NumpyBatchStepper.step` (states advanced in place).

    On the CPU device the fused step reads and writes this thread's scratch arrays in place
    (:meth:`_host_fused_step`): host memory is the device's, so the states are copied into
    the same input arrays every step and the outputs gathered out of them with numpy, and
    the recorded launch replays with nothing to re-pack. Elsewhere (and for a batch beyond
    the fused limits) the states go through a :class:`DeviceMixtureBatch`.
    """

    def __init__(
        self,
        config: PhdConfig | None = None,
        device: str | None = None,
        parallel_reduce: bool | None = None,
        fused: bool = True,
        block_dim: int | None = None,
    ) -> None:
        self.config = config or PhdConfig()
        self.device = device or default_device()
        self.parallel_reduce = parallel_reduce
        self.fused = fused
        self.block_dim = block_dim
        if block_dim is not None:
            F.check_block_dim(block_dim)
        self.capacity = StepCapacity()  # learnt over calls
        self._on_host = fused and wp.get_device(self.device).is_cpu
        init_warp()

    def step_batch(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        detections: Sequence[np.ndarray],
    ) -> BatchStepResult:
        """Advance every state by one step (UE b at ``ue_xy[b]`` with ``detections[b]``);
        the results in flat form."""
        ue_xy, dets = batch_inputs(states, ue_xy, detections)
        n_det = np.fromiter((len(z) for z in dets), np.int64, len(dets))
        det_off = segment_offsets(n_det)
        stepped = self._host_fused_step(states, ue_xy, dets, det_off) if self._on_host else None
        if stepped is None:
            stepped = self._device_step(states, ue_xy, dets, det_off)
        flat, off, n_post, gated = stepped
        # UE b's rows off[b]:off[b + 1] of the new state: its posterior, then its births
        n_rows = np.diff(off)
        n_birth_rows = n_rows - n_post  # two per birth: a reflector and a scatterer
        owner = np.repeat(np.arange(len(states)), n_rows)
        is_posterior = np.arange(len(flat)) - off[owner] < n_post[owner]
        result = BatchStepResult(
            np.fromiter((s.steps for s in states), np.int64, len(states)),
            ue_xy,
            flat.select(is_posterior),
            segment_offsets(n_post),
            flat.select(~is_posterior),
            segment_offsets(n_birth_rows),
            gated,
            det_off,
        )
        # Python ints for the per-UE slicing (cheaper than numpy scalars)
        bounds, born = off.tolist(), (n_birth_rows // 2).tolist()
        xy = list(ue_xy)  # rows of batch_inputs' own copy, shared by the states and the result
        for b, state in enumerate(states):
            state.mixture = flat.select(slice(bounds[b], bounds[b + 1]))
            state.ue_xy = xy[b]
            state.next_birth_id += born[b]
            state.steps += 1
        return result

    def _device_step(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        dets: list[np.ndarray],
        det_off: np.ndarray,
    ) -> tuple[GaussianMixture, np.ndarray, np.ndarray, np.ndarray]:
        """The step through a :class:`DeviceMixtureBatch`: the new flat mixture, its offsets,
        the posterior components per UE and the gated flag per detection (host arrays)."""
        flat_dets = np.concatenate(dets) if dets else np.zeros((0, 2))
        batch = DeviceMixtureBatch.from_states(
            states,
            self.config,
            self.device,
            self.capacity,
            self.parallel_reduce,
            self.fused,
            self.block_dim,
        )
        out = batch.step(ue_xy, det_off.astype(np.int32), flat_dets)
        flat, off = batch.mixtures.to_host()
        n_post = out.posterior_count.numpy().astype(np.int64)
        return flat, off, n_post, out.gated.numpy().astype(bool)

    def _host_fused_step(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        dets: list[np.ndarray],
        det_off: np.ndarray,
    ) -> tuple[GaussianMixture, np.ndarray, np.ndarray, np.ndarray] | None:
        """:meth:`_device_step` by the fused kernel on the CPU device, its inputs copied into
        and its outputs gathered out of this thread's scratch (the padded output compacted by
        numpy: UE b's rows start at b J_max + 2 det_off[b], as ``phd_kernels.compact_kernel``
        reads them); None, with the states untouched, when a UE is beyond the fused limits."""
        B, c = len(states), self.config
        if B == 0:
            return None
        scratch = fused_scratch(self.device)
        mixtures = [s.mixture for s in states]
        counts = np.fromiter((len(m) for m in mixtures), np.int64, B)
        n_comp, n_det = int(counts.sum()), int(det_off[-1])

        def filled(name: str, n: int, dtype: type, parts: list[np.ndarray]) -> wp.array:
            a, view = scratch.host(name, n, dtype)
            if n:
                np.concatenate(parts, out=view[:n])
            return a

        comp_off, off_view = scratch.host("in_comp_off", B + 1, wp.int32)
        off_view[0] = 0
        np.cumsum(counts, out=off_view[1 : B + 1])
        ue_prev, prev_view = scratch.host("in_ue_prev", B, wp.vec2d)
        has_prev, has_view = scratch.host("in_has_prev", B, wp.int32)
        next_birth, next_view = scratch.host("in_next_birth_id", B, wp.int64)
        ue, ue_view = scratch.host("in_ue", B, wp.vec2d)
        det_in, det_view = scratch.host("in_det_off", B + 1, wp.int32)
        for b, state in enumerate(states):
            if state.ue_xy is None:
                has_view[b] = 0
            else:
                has_view[b] = 1
                prev_view[b] = state.ue_xy
        next_view[:B] = [s.next_birth_id for s in states]
        ue_view[:B] = ue_xy
        det_view[: B + 1] = det_off
        reads = [
            comp_off,
            filled("in_w", n_comp, wp.float64, [m.weights for m in mixtures]),
            filled("in_m", n_comp, wp.vec2d, [m.means for m in mixtures]),
            filled("in_P", n_comp, wp.mat22d, [m.covs for m in mixtures]),
            filled("in_type", n_comp, wp.int32, [m.types for m in mixtures]),
            filled("in_bid", n_comp, wp.int64, [m.birth_ids for m in mixtures]),
            ue_prev, has_prev, ue, det_in,
            filled("in_z", n_det, wp.vec2d, dets),
            next_birth,
        ]  # fmt: skip
        J_max = int(c.max_components)
        n_out = B * J_max + 2 * n_det
        padded = [scratch.host(name, n_out, dtype) for name, dtype in PADDED_OUTPUT]
        status, status_view = scratch.host("status", 2, wp.int32)
        counts_out = [scratch.host(name, B, wp.int32) for name in ("post", "born", "total")]
        gated, gated_view = scratch.host("gated", n_det, wp.int32)
        writes = [status, gated, *(a for a, _ in padded), *(a for a, _ in counts_out),
                  scratch.get("next_ids", B, wp.int64)]  # fmt: skip
        block_dim = self.block_dim or 1

        def attempt(cand_slot: int) -> tuple[int, int]:
            status_view[:2] = 0
            launch_fused_step(
                scratch, c, block_dim, B, n_comp, n_det, cand_slot, reads, writes, scratch.launches
            )
            return int(status_view[0]), int(status_view[1])

        if not self.capacity.fit_fused(attempt):
            return None
        n_post, total = (view[:B].astype(np.int64) for _, view in (counts_out[0], counts_out[2]))
        off = segment_offsets(total)
        first = np.arange(B, dtype=np.int64) * J_max + 2 * det_off[:B]
        rows = np.repeat(first - off[:-1], total) + np.arange(off[-1])
        w, m, P, types, bids = (view.take(rows, axis=0) for _, view in padded)
        flat = GaussianMixture(w, m, P, types.astype(np.int8), bids)
        return flat, off, n_post, gated_view[:n_det].astype(bool)
