"""The EK-PHD filter: predictor, updater, reducer and birth composed into one step.

:class:`FilterState` is the whole state of one UE's filter as plain data, so that a service can
keep many of them and a batched stepper (``radarmap.kernels``) can advance many at once;
:class:`EKPHDFilter` is the single-UE filter, and :class:`NumpyBatchStepper` the reference
batched stepper that the Warp one must match.
"""

import threading
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from radarmap.filter.birth import MeasurementDrivenBirth
from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.predictor import PhdPredictor
from radarmap.filter.reducer import MixtureReducer
from radarmap.filter.updater import PhdUpdater


@dataclass
class FilterState:
    """One UE's filter state between steps.

    ``mixture`` is the last reduced posterior plus the births of the last step; ``ue_xy`` is
    the UE position of the last step (None before the first).
    """

    mixture: GaussianMixture = field(default_factory=GaussianMixture.empty)
    ue_xy: np.ndarray | None = None
    next_birth_id: int = 0
    steps: int = 0


@dataclass(slots=True)
class StepResult:
    """What one filter step produced (not modified once made).

    ``posterior`` is the reduced posterior PHD at this step (the map estimate); ``births`` are
    the components born from this step's ungated detections, which join the state after it.
    """

    step: int
    ue_xy: np.ndarray
    posterior: GaussianMixture
    births: GaussianMixture
    gated: np.ndarray  # (M,) bool: detection j fell in some component's gate


def segment_offsets(counts: np.ndarray) -> np.ndarray:
    """o_0 = 0, o_b+1 = o_b + n_b: the first row of each segment, and the total last."""
    out = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


@dataclass(slots=True)
class BatchStepResult:
    """What one filter step of B UEs produced, in flat form (not modified once made).

    UE b's rows are ``posterior_bounds[b]:posterior_bounds[b + 1]`` of ``posterior``,
    ``birth_bounds[b]:birth_bounds[b + 1]`` of ``births`` and ``detection_bounds[b]:
    detection_bounds[b + 1]`` of ``gated``: one :class:`StepResult` per UE, concatenated, so
    that a service records a step of many UEs with array operations rather than objects per UE.
    """

    steps: np.ndarray  # (B,) int64: each UE's step index (its state's ``steps`` before it)
    ue_xy: np.ndarray  # (B, 2)
    posterior: GaussianMixture
    posterior_bounds: np.ndarray  # (B + 1,) int64
    births: GaussianMixture
    birth_bounds: np.ndarray  # (B + 1,) int64
    gated: np.ndarray  # (sum_b M_b,) bool
    detection_bounds: np.ndarray  # (B + 1,) int64

    def __len__(self) -> int:
        return len(self.steps)

    def split(self) -> list[StepResult]:
        """One StepResult per UE (views of the flat arrays)."""
        steps, xy = self.steps.tolist(), list(self.ue_xy)
        po, bo = self.posterior_bounds.tolist(), self.birth_bounds.tolist()
        do = self.detection_bounds.tolist()
        post, births, gated = self.posterior, self.births, self.gated
        return [
            StepResult(
                steps[b],
                xy[b],
                post.select(slice(po[b], po[b + 1])),
                births.select(slice(bo[b], bo[b + 1])),
                gated[do[b] : do[b + 1]],
            )
            for b in range(len(steps))
        ]

    @classmethod
    def concatenate(cls, results: Sequence[StepResult]) -> "BatchStepResult":
        """The flat form of per-UE results, in order."""
        n = len(results)
        return cls(
            np.fromiter((r.step for r in results), np.int64, n),
            np.array([r.ue_xy for r in results], dtype=np.float64).reshape(n, 2),
            GaussianMixture.concatenate([r.posterior for r in results]),
            segment_offsets(np.fromiter((len(r.posterior) for r in results), np.int64, n)),
            GaussianMixture.concatenate([r.births for r in results]),
            segment_offsets(np.fromiter((len(r.births) for r in results), np.int64, n)),
            np.concatenate([r.gated for r in results] + [np.zeros(0, dtype=bool)]),
            segment_offsets(np.fromiter((len(r.gated) for r in results), np.int64, n)),
        )


class FlatBatchStepper(ABC):
    """A batched stepper whose native result is flat (:class:`BatchStepResult`): subclasses
    implement ``step_batch``; :meth:`step` is its result split per UE."""

    def step(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        detections: Sequence[np.ndarray],
    ) -> list[StepResult]:
        """Advance every state by one step: UE b is at ``ue_xy[b]`` with ``detections[b]``."""
        return self.step_batch(states, ue_xy, detections).split()

    @abstractmethod
    def step_batch(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        detections: Sequence[np.ndarray],
    ) -> BatchStepResult:
        """Advance every state by one step; the results in flat form."""


def step_batch(
    stepper: object,
    states: Sequence[FilterState],
    ue_xy: np.ndarray,
    detections: Sequence[np.ndarray],
) -> BatchStepResult:
    """One step of a batched stepper in flat form: a :class:`FlatBatchStepper`'s own
    ``step_batch`` (the vectorised and Warp steppers produce the flat form natively), else
    its per-UE ``step`` results concatenated (any object with the
    :meth:`NumpyBatchStepper.step` contract is a stepper)."""
    if isinstance(stepper, FlatBatchStepper):
        return stepper.step_batch(states, ue_xy, detections)
    return BatchStepResult.concatenate(stepper.step(states, ue_xy, detections))


def as_inputs(ue_xy: np.ndarray, detections: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A UE position (2,) and detections (M, 2) as float64 arrays of those shapes."""
    ue = np.asarray(ue_xy, dtype=np.float64).reshape(2)
    return ue, np.asarray(detections, dtype=np.float64).reshape(-1, 2)


def batch_inputs(
    states: Sequence[FilterState], ue_xy: np.ndarray, detections: Sequence[np.ndarray]
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The UE positions (B, 2) and each UE's detections (M_b, 2) as float64, checked to hold
    one entry per state (the input contract of every batched stepper)."""
    ue = np.array(ue_xy, dtype=np.float64).reshape(-1, 2)
    if not (len(states) == len(ue) == len(detections)):
        raise ValueError("states, ue_xy and detections must have one entry per UE")
    return ue, [np.asarray(d, dtype=np.float64).reshape(-1, 2) for d in detections]


class NumpyBatchStepper:
    """One EK-PHD step (Sec. III) for any number of UEs, one after another, in numpy.

    Per UE, in order:
    1. predict the state (previous posterior plus previous births) to the new UE position;
    2. update with the detections (gating, clutter, missed detections);
    3. prune, merge within type, cap;
    4. add births for the detections that fell outside every gate.
    """

    def __init__(self, config: PhdConfig | None = None) -> None:
        self.config = config or PhdConfig()
        c = self.config
        self.predictor = PhdPredictor(c.survival_probability, c.reflector_jacobian)
        self.updater = PhdUpdater(
            c.measurement_cov, c.detection_probability, c.clutter_intensity, c.gate_threshold
        )
        self.reducer = MixtureReducer(c.prune_threshold, c.merge_threshold, c.max_components)
        self.birth = MeasurementDrivenBirth(c.measurement_cov, c.birth_weight)

    def step_one(self, state: FilterState, ue_xy: np.ndarray, detections: np.ndarray) -> StepResult:
        """Advance ``state`` in place by one step; the step's result."""
        ue_xy, detections = as_inputs(ue_xy, detections)
        previous = state.ue_xy if state.ue_xy is not None else ue_xy
        predicted = self.predictor.predict(state.mixture, previous, ue_xy)
        update = self.updater.update(predicted, ue_xy, detections)
        posterior = self.reducer.reduce(update.posterior)
        births = self.birth.births(ue_xy, detections[~update.gated], state.next_birth_id)
        result = StepResult(state.steps, ue_xy, posterior, births, update.gated)
        state.mixture = GaussianMixture.concatenate([posterior, births])
        state.ue_xy = ue_xy
        state.next_birth_id += int(np.count_nonzero(~update.gated))
        state.steps += 1
        return result

    def step(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        detections: Sequence[np.ndarray],
    ) -> list[StepResult]:
        """Advance every state by one step: UE b is at ``ue_xy[b]`` with ``detections[b]``."""
        ue, dets = batch_inputs(states, ue_xy, detections)
        return [self.step_one(s, u, d) for s, u, d in zip(states, ue, dets, strict=True)]


class GatedStepper:
    """The numpy batch stepper, holding every step until ``gate`` is set.

    A filter that has fallen behind, made deterministic: the back-pressure tests and
    ``bench/bench_zenoh_hold.py`` keep the gate closed while ingestion fills up. A service
    takes it as its stepper factory, ``functools.partial(GatedStepper, gate=gate)``. A gate
    still closed after ``timeout_s`` fails the step (TimeoutError) rather than hang.
    """

    def __init__(
        self, config: PhdConfig | None, gate: threading.Event, timeout_s: float = 120.0
    ) -> None:
        self.inner = NumpyBatchStepper(config)
        self.gate = gate
        self.timeout_s = timeout_s

    def step(self, *inputs: object) -> list[StepResult]:
        """Once the gate is set: :meth:`NumpyBatchStepper.step` of ``inputs`` (states,
        ue_xy, detections)."""
        if not self.gate.wait(self.timeout_s):
            raise TimeoutError(f"gate: still closed after {self.timeout_s} s")
        return self.inner.step(*inputs)


class EKPHDFilter:
    """The paper's EK-PHD filter for one UE: a batch of one."""

    def __init__(self, config: PhdConfig | None = None) -> None:
        self.stepper = NumpyBatchStepper(config)
        self.config = self.stepper.config
        self.state = FilterState()

    def step(self, ue_xy: np.ndarray, detections: np.ndarray) -> StepResult:
        """Process the detections (M, 2) [range_m, azimuth_rad] made at ``ue_xy``."""
        return self.stepper.step_one(self.state, ue_xy, detections)
