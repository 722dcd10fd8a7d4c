"""Measurement-driven births (Sec. III-B, NOTES 5)."""

import numpy as np

from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import RangeBearingModel
from radarmap.landmark import LandmarkType


class MeasurementDrivenBirth:
    """One birth per landmark type for every detection outside every component's gate.

    m_B = ue + d [cos theta, sin theta], P_B = (H^T Sigma^-1 H)^-1, weight P_B. Both components
    of one detection share one birth id: the post-processing later keeps, per birth, the type
    with the highest average weight.
    """

    def __init__(self, noise_cov: np.ndarray, birth_weight: float) -> None:
        self.model = RangeBearingModel(noise_cov)
        self.birth_weight = birth_weight

    def births(
        self, ue_xy: np.ndarray, detections: np.ndarray, first_birth_id: int
    ) -> GaussianMixture:
        """The birth components of ``detections`` (M, 2), ids first_birth_id.. in order."""
        n = len(detections)
        if n == 0:
            return GaussianMixture.empty()
        means = self.model.to_position(detections, ue_xy)
        covs = self.model.birth_covariance(detections)
        ids = first_birth_id + np.arange(n, dtype=np.int64)
        return GaussianMixture(
            weights=np.full(2 * n, self.birth_weight),
            means=np.concatenate([means, means]),
            covs=np.concatenate([covs, covs]),
            types=np.concatenate(
                [
                    np.full(n, LandmarkType.SCATTERER, dtype=np.int8),
                    np.full(n, LandmarkType.REFLECTOR, dtype=np.int8),
                ]
            ),
            birth_ids=np.concatenate([ids, ids]),
        )
