"""Mixture reduction: pruning, merging within a landmark type, and capping (Vo and Ma 2006,
Table II)."""

import numpy as np

from radarmap.filter.mixture import GaussianMixture


class MixtureReducer:
    """Prune components lighter than T, merge same-type components within U, keep the J_max
    heaviest.

    Merging (Vo and Ma, Table II): take the heaviest remaining component j; the cluster L is
    every remaining component i of the same type with (m_i - m_j)^T P_i^-1 (m_i - m_j) <= U;
    it becomes w = sum w_i, m = sum w_i m_i / w, P = sum w_i (P_i + (m - m_i)(m - m_i)^T) / w,
    and keeps j's birth id (its lineage).
    """

    def __init__(self, prune_threshold: float, merge_threshold: float, max_components: int):
        self.prune_threshold = prune_threshold
        self.merge_threshold = merge_threshold
        self.max_components = int(max_components)

    def prune(self, mixture: GaussianMixture) -> GaussianMixture:
        """Drop components with weight < T."""
        return mixture.select(mixture.weights >= self.prune_threshold)

    def merge(self, mixture: GaussianMixture) -> GaussianMixture:
        """Greedy merging of same-type components, heaviest first."""
        n = len(mixture)
        if n <= 1:
            return mixture
        m = mixture.select(np.argsort(-mixture.weights, kind="stable"))
        close = self._close(m)
        heads = self._heads(close)
        if len(heads) == n:
            return m
        # every component joins the first head (in weight order) that reaches it
        label = np.argmax(close[heads], axis=0)
        return self._combine(m, label, np.array(heads))

    def _close(self, m: GaussianMixture) -> np.ndarray:
        """close[j, i]: i is of j's type and (m_i - m_j)^T P_i^-1 (m_i - m_j) <= U."""
        P = m.covs
        det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] * P[:, 1, 0]
        dx = m.means[None, :, 0] - m.means[:, None, 0]
        dy = m.means[None, :, 1] - m.means[:, None, 1]
        dist2 = (
            P[:, 1, 1] * dx * dx - (P[:, 0, 1] + P[:, 1, 0]) * dx * dy + P[:, 0, 0] * dy * dy
        ) / det
        return (dist2 <= self.merge_threshold) & (m.types[None, :] == m.types[:, None])

    @staticmethod
    def _heads(close: np.ndarray) -> list[int]:
        """The cluster heads: each component not reached by an earlier head, in order.

        The sequential part of the greedy merge, on Python-int bit sets (one per row).
        """
        rows = np.packbits(close, axis=1, bitorder="little")
        reach = [int.from_bytes(row.tobytes(), "little") for row in rows]
        remaining = (1 << len(reach)) - 1
        heads = []
        for j, covered in enumerate(reach):
            if remaining >> j & 1:
                heads.append(j)
                remaining &= ~covered
        return heads

    @staticmethod
    def _combine(m: GaussianMixture, label: np.ndarray, heads: np.ndarray) -> GaussianMixture:
        """Moment-matched merge of each cluster, in head order."""
        k = len(heads)
        w = np.bincount(label, weights=m.weights, minlength=k)
        mean = (
            np.stack(
                [
                    np.bincount(label, weights=m.weights * m.means[:, a], minlength=k)
                    for a in (0, 1)
                ],
                axis=1,
            )
            / w[:, None]
        )
        spread = m.means - mean[label]
        outer = m.covs + spread[:, :, None] * spread[:, None, :]
        weighted = (m.weights[:, None, None] * outer).reshape(-1, 4)
        cov = np.stack(
            [np.bincount(label, weights=weighted[:, e], minlength=k) for e in range(4)], axis=1
        ).reshape(k, 2, 2)
        return GaussianMixture(
            weights=w,
            means=mean,
            covs=cov / w[:, None, None],
            types=m.types[heads],
            birth_ids=m.birth_ids[heads],
        )

    def cap(self, mixture: GaussianMixture) -> GaussianMixture:
        """Keep the J_max heaviest components."""
        if len(mixture) <= self.max_components:
            return mixture
        keep = np.argsort(-mixture.weights, kind="stable")[: self.max_components]
        return mixture.select(np.sort(keep))

    def reduce(self, mixture: GaussianMixture) -> GaussianMixture:
        """Prune, then merge, then cap."""
        return self.cap(self.merge(self.prune(mixture)))
