"""The PHD prediction step (eq. 7) for both landmark types."""

import numpy as np

from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import ReflectorTransition, ScattererTransition
from radarmap.landmark import LandmarkType


class PhdPredictor:
    """v_k|k-1 = P_S sum_i w_i N(x; f(m_i), F P_i F^T): each type through its own model.

    Births are not added here: radarmap's births are measurement-driven (see
    :class:`~radarmap.filter.birth.MeasurementDrivenBirth`) and enter the mixture after the
    update of the step that made them, so that they are predicted like any other component.
    """

    def __init__(self, survival_probability: float, reflector_jacobian: str = "exact") -> None:
        self.survival_probability = survival_probability
        self.scatterer = ScattererTransition()
        self.reflector = ReflectorTransition(reflector_jacobian)

    def predict(
        self, mixture: GaussianMixture, ue_prev_xy: np.ndarray, ue_xy: np.ndarray
    ) -> GaussianMixture:
        """The predicted mixture at the new UE position."""
        means = mixture.means.copy()
        covs = mixture.covs.copy()
        is_reflector = mixture.types == LandmarkType.REFLECTOR
        if np.any(is_reflector):
            means[is_reflector], covs[is_reflector] = self.reflector.predict(
                mixture.means[is_reflector], mixture.covs[is_reflector], ue_prev_xy, ue_xy
            )
        return GaussianMixture(
            weights=self.survival_probability * mixture.weights,
            means=means,
            covs=covs,
            types=mixture.types.copy(),
            birth_ids=mixture.birth_ids.copy(),
        )
