"""The EK-PHD filter: predictor, updater, reducer and birth composed into one step."""

from dataclasses import dataclass

import numpy as np

from radarmap.filter.birth import MeasurementDrivenBirth
from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.predictor import PhdPredictor
from radarmap.filter.reducer import MixtureReducer
from radarmap.filter.updater import PhdUpdater


@dataclass(frozen=True)
class StepResult:
    """What one filter step produced.

    ``posterior`` is the reduced posterior PHD at this step (the map estimate); ``births`` are
    the components born from this step's ungated detections, which join the state after it.
    """

    step: int
    ue_xy: np.ndarray
    posterior: GaussianMixture
    births: GaussianMixture
    gated: np.ndarray  # (M,) bool: detection j fell in some component's gate


class EKPHDFilter:
    """The paper's EK-PHD filter for one UE (Sec. III).

    One :meth:`step` per UE position, in order:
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
        self.state = GaussianMixture.empty()
        self.ue_xy: np.ndarray | None = None
        self.steps = 0
        self.next_birth_id = 0

    def step(self, ue_xy: np.ndarray, detections: np.ndarray) -> StepResult:
        """Process the detections (M, 2) [range_m, azimuth_rad] made at ``ue_xy``."""
        ue_xy = np.asarray(ue_xy, dtype=np.float64).reshape(2)
        detections = np.asarray(detections, dtype=np.float64).reshape(-1, 2)
        previous = self.ue_xy if self.ue_xy is not None else ue_xy
        predicted = self.predictor.predict(self.state, previous, ue_xy)
        update = self.updater.update(predicted, ue_xy, detections)
        posterior = self.reducer.reduce(update.posterior)
        births = self.birth.births(ue_xy, detections[~update.gated], self.next_birth_id)
        self.next_birth_id += int(np.count_nonzero(~update.gated))
        self.state = GaussianMixture.concatenate([posterior, births])
        self.ue_xy = ue_xy
        result = StepResult(self.steps, ue_xy, posterior, births, update.gated)
        self.steps += 1
        return result
