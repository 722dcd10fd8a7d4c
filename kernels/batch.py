"""The batched EK-PHD step on Warp: a device-resident ragged batch and the list API.

:class:`DeviceMixtureBatch` keeps every UE's mixture in flat device arrays with offsets and
advances all UEs by one step with the kernels of :mod:`radarmap.kernels.phd_kernels`;
:class:`WarpBatchStepper` wraps it in the contract of
:class:`radarmap.filter.phd.NumpyBatchStepper`. Results equal the numpy stepper's component
for component, in the same order (missed copies, then gated pairs row-major; clusters by head
weight descending; the cap keeps the heaviest in cluster order; births last).

Per step the host launches 13 kernels and 3 prefix sums and reads back 3 integers (the numbers
of pairs, of update candidates and of new components), which size the next allocations.
"""

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.phd import FilterState, StepResult, batch_inputs
from radarmap.kernels import phd_kernels as K  # noqa: N812
from radarmap.kernels.runtime import default_device, init_warp


def _up(x: np.ndarray, dtype: type, device: str) -> wp.array:
    """A device copy of a host array."""
    return wp.array(np.ascontiguousarray(x), dtype=dtype, device=device)


def _empty(n: int, dtype: type, device: str) -> wp.array:
    return wp.empty(n, dtype=dtype, device=device)


def _offsets(counts: wp.array) -> wp.array:
    """[0, cumsum(counts)] on the device (length B + 1)."""
    out = _empty(counts.shape[0] + 1, wp.int32, counts.device)
    out[:1].zero_()
    if counts.shape[0] > 0:
        wp.utils.array_scan(counts, out[1:], inclusive=True)
    return out


def _last(offsets: wp.array) -> int:
    """The last entry of an offsets array (a device-to-host read: synchronises)."""
    return int(offsets[offsets.shape[0] - 1 :].numpy()[0])


def _launch(kernel: wp.Kernel, dim: int, inputs: list, device: str) -> None:
    if dim > 0:
        wp.launch(kernel, dim=dim, inputs=inputs, device=device)


@dataclass
class Mixtures:
    """Ragged Gaussian mixtures on a device: UE b owns rows offsets[b]:offsets[b+1]."""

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
        flat = GaussianMixture.concatenate(list(parts))
        return cls(
            _up(flat.weights.astype(np.float64), wp.float64, device),
            _up(flat.means.reshape(-1, 2).astype(np.float64), wp.vec2d, device),
            _up(flat.covs.reshape(-1, 2, 2).astype(np.float64), wp.mat22d, device),
            _up(flat.types.astype(np.int32), wp.int32, device),
            _up(flat.birth_ids.astype(np.int64), wp.int64, device),
            _up(offsets, wp.int32, device),
        )

    def to_host(self) -> tuple[GaussianMixture, np.ndarray]:
        """The flat host mixture and the host offsets."""
        flat = GaussianMixture(
            weights=self.weights.numpy(),
            means=self.means.numpy().reshape(-1, 2),
            covs=self.covs.numpy().reshape(-1, 2, 2),
            types=self.types.numpy().astype(np.int8),
            birth_ids=self.birth_ids.numpy(),
        )
        return flat, self.offsets.numpy().astype(np.int64)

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
) -> PairsDevice:
    """Innovation, Mahalanobis distance, gate, likelihood and eq.-(8) numerator of all pairs."""
    d = comp_off.device
    B = comp_off.shape[0] - 1
    counts = _empty(B, wp.int32, d)
    _launch(K.pair_counts_kernel, B, [comp_off, det_off, counts], d)
    offsets = _offsets(counts)
    n = _last(offsets)
    out = PairsDevice(
        offsets,
        _empty(n, wp.vec2d, d),
        _empty(n, wp.float64, d),
        _empty(n, wp.int32, d),
        _empty(n, wp.float64, d),
        _empty(n, wp.float64, d),
    )
    _launch(
        K.pair_kernel,
        n,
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
) -> tuple[Mixtures, wp.array]:
    """The unreduced posterior (missed copies, then gated pairs) and per-detection gated flags."""
    d = mix.weights.device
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
    _launch(K.candidate_offsets_kernel, B + 1, [mix.offsets, pairs.offsets, gate_scan, cand_off], d)
    cand = Mixtures.allocate(_last(cand_off), cand_off)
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
) -> wp.array:
    """Prune, merge and cap every UE's mixture into ``out`` at ``out_slot[b]``; the counts."""
    d = cand.weights.device
    n = cand.weights.shape[0]
    B = cand.offsets.shape[0] - 1
    inv = _empty(n, wp.mat22d, d)
    _launch(K.inverse_kernel, n, [cand.covs, inv], d)
    counts = _empty(B, wp.int32, d)
    _launch(
        K.reduce_kernel,
        B,
        [
            cand.offsets,
            cand.weights,
            cand.means,
            cand.covs,
            inv,
            cand.types,
            cand.birth_ids,
            config.prune_threshold,
            config.merge_threshold,
            int(config.max_components),
            _empty(n, wp.int32, d),
            _empty(n, wp.int32, d),
            _empty(n, wp.int32, d),
            _empty(n, wp.float64, d),
            _empty(n, wp.vec2d, d),
            _empty(n, wp.mat22d, d),
            out_slot,
            out.weights,
            out.means,
            out.covs,
            out.types,
            out.birth_ids,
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
    """

    posterior_count: wp.array
    birth_count: wp.array
    gated: wp.array


class DeviceMixtureBatch:
    """Every UE's filter state on one device: ragged mixtures plus per-UE ue_prev, birth ids
    and step counters. :meth:`step` advances all UEs in place without per-UE Python work.
    """

    def __init__(
        self,
        mixtures: Mixtures,
        ue_prev: wp.array,
        has_prev: wp.array,
        next_birth_id: wp.array,
        steps: wp.array,
        config: PhdConfig | None = None,
    ) -> None:
        self.mixtures = mixtures
        self.ue_prev = ue_prev
        self.has_prev = has_prev
        self.next_birth_id = next_birth_id
        self.steps = steps
        self.config = config or PhdConfig()
        self.device = mixtures.weights.device

    @property
    def num_ues(self) -> int:
        return self.ue_prev.shape[0]

    @classmethod
    def from_states(
        cls,
        states: Sequence[FilterState],
        config: PhdConfig | None = None,
        device: str | None = None,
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
        """A deep copy on the same device."""
        m = self.mixtures
        mixtures = Mixtures(*(wp.clone(a) for a in (m.weights, m.means, m.covs, m.types)),
                            wp.clone(m.birth_ids), wp.clone(m.offsets))  # fmt: skip
        return DeviceMixtureBatch(
            mixtures,
            wp.clone(self.ue_prev),
            wp.clone(self.has_prev),
            wp.clone(self.next_birth_id),
            wp.clone(self.steps),
            self.config,
        )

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

        With ``stage_times``, the device is synchronised after each stage and the stage's wall
        time is added under its name (for profiling; it serialises the launches).
        """
        d, c = self.device, self.config
        clock = [time.perf_counter()]

        def stage(name: str) -> None:
            if stage_times is not None:
                wp.synchronize_device(d)
                now = time.perf_counter()
                stage_times[name] = stage_times.get(name, 0.0) + now - clock[0]
                clock[0] = now

        ue = ue_xy if isinstance(ue_xy, wp.array) else _up(ue_xy, wp.vec2d, d)
        det_off = (
            detection_offsets
            if isinstance(detection_offsets, wp.array)
            else _up(np.asarray(detection_offsets, dtype=np.int32), wp.int32, d)
        )
        z = detections if isinstance(detections, wp.array) else _up(detections, wp.vec2d, d)
        if ue.shape[0] != self.num_ues or det_off.shape[0] != self.num_ues + 1:
            raise ValueError("ue_xy and detection_offsets must have one entry per UE")
        stage("upload")
        mix = self.mixtures
        terms = predict_terms(mix, self.ue_prev, self.has_prev, ue, c)
        stage("predict_terms")
        pairs = pair_likelihoods(mix.offsets, terms, det_off, z, c)
        stage("pairs")
        cand, gated = update(mix, terms, pairs, det_off, z.shape[0], c)
        stage("update")
        B = self.num_ues
        slot = _empty(B + 1, wp.int32, d)
        _launch(K.slot_kernel, B + 1, [det_off, int(c.max_components), slot], d)
        padded = Mixtures.allocate(_last(slot), slot)
        stage("allocate")
        post_count = reduce(cand, padded, slot, c)
        stage("reduce")
        total, n_birth = births(
            det_off, z, gated, ue, self.next_birth_id, padded, slot, post_count, c
        )
        _launch(K.advance_ue_kernel, B, [ue, self.ue_prev, self.has_prev, self.steps], d)
        stage("births")
        new_off = _offsets(total)
        new = Mixtures.allocate(_last(new_off), new_off)
        _launch(
            K.compact_kernel,
            new.weights.shape[0],
            [
                new_off,
                slot,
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
        self.mixtures = new
        stage("compact")
        return DeviceStepOutput(post_count, n_birth, gated)


class WarpBatchStepper:
    """One EK-PHD step for any number of UEs on a Warp device, with the contract of
    :meth:`radarmap.filter.phd.NumpyBatchStepper.step` (states advanced in place).
    """

    def __init__(self, config: PhdConfig | None = None, device: str | None = None) -> None:
        self.config = config or PhdConfig()
        self.device = device or default_device()
        init_warp()

    def step(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        detections: Sequence[np.ndarray],
    ) -> list[StepResult]:
        """Advance every state by one step: UE b is at ``ue_xy[b]`` with ``detections[b]``."""
        ue_xy, dets = batch_inputs(states, ue_xy, detections)
        det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
        flat_dets = np.concatenate(dets) if dets else np.zeros((0, 2))
        batch = DeviceMixtureBatch.from_states(states, self.config, self.device)
        out = batch.step(ue_xy, det_off, flat_dets)
        flat, off = batch.mixtures.to_host()
        n_post = out.posterior_count.numpy()
        gated = out.gated.numpy().astype(bool)
        results = []
        for b, state in enumerate(states):
            mixture = flat.select(slice(off[b], off[b + 1]))
            n_births = len(mixture) - int(n_post[b])
            results.append(
                StepResult(
                    state.steps,
                    ue_xy[b].copy(),
                    mixture.select(slice(0, int(n_post[b]))),
                    mixture.select(slice(int(n_post[b]), None)),
                    gated[det_off[b] : det_off[b + 1]],
                )
            )
            state.mixture = mixture
            state.ue_xy = ue_xy[b].copy()
            state.next_birth_id += n_births // 2
            state.steps += 1
        return results
