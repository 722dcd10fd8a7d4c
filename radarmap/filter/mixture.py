"""The Gaussian mixture that represents the PHD (eq. 6), as plain numpy arrays."""

from dataclasses import dataclass

import numpy as np

from radarmap.rows import row_index, take_rows


@dataclass(slots=True)
class GaussianMixture:
    """v(x) = sum_i w_i N(x; m_i, P_i), one row per component, with lineage.

    ``types`` holds the :class:`~radarmap.landmark.LandmarkType` of each component;
    ``birth_ids`` the id of the birth the component descends from (both types born from one
    measurement share one id), which the paper's post-processing needs.
    """

    weights: np.ndarray  # (J,) float64
    means: np.ndarray  # (J, 2) float64, metres
    covs: np.ndarray  # (J, 2, 2) float64, m^2
    types: np.ndarray  # (J,) int8
    birth_ids: np.ndarray  # (J,) int64

    @classmethod
    def empty(cls) -> "GaussianMixture":
        """A mixture with no components."""
        return cls(
            weights=np.zeros(0),
            means=np.zeros((0, 2)),
            covs=np.zeros((0, 2, 2)),
            types=np.zeros(0, dtype=np.int8),
            birth_ids=np.zeros(0, dtype=np.int64),
        )

    def __len__(self) -> int:
        return int(self.weights.shape[0])

    def select(self, index: slice | np.ndarray) -> "GaussianMixture":
        """The components picked by a slice (views), a boolean mask or an index array."""
        if isinstance(index, slice):  # the per-UE split of a batch: keep it lean
            return GaussianMixture(
                self.weights[index],
                self.means[index],
                self.covs[index],
                self.types[index],
                self.birth_ids[index],
            )
        rows = row_index(index, len(self))
        return GaussianMixture(
            take_rows(self.weights, rows),
            take_rows(self.means, rows),
            take_rows(self.covs, rows),
            take_rows(self.types, rows),
            take_rows(self.birth_ids, rows),
        )

    @staticmethod
    def concatenate(parts: "list[GaussianMixture]") -> "GaussianMixture":
        """All components of ``parts``, in order."""
        if not parts:
            return GaussianMixture.empty()
        return GaussianMixture(
            weights=np.concatenate([p.weights for p in parts]),
            means=np.concatenate([p.means for p in parts]),
            covs=np.concatenate([p.covs for p in parts]),
            types=np.concatenate([p.types for p in parts]),
            birth_ids=np.concatenate([p.birth_ids for p in parts]),
        )

    def copy(self) -> "GaussianMixture":
        """A deep copy."""
        return GaussianMixture(
            self.weights.copy(),
            self.means.copy(),
            self.covs.copy(),
            self.types.copy(),
            self.birth_ids.copy(),
        )
