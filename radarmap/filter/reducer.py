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
        order = np.argsort(-mixture.weights, kind="stable")
        m = mixture.select(order)
        P_inv = np.linalg.inv(m.covs)
        diff = m.means[None, :, :] - m.means[:, None, :]  # [j, i] = m_i - m_j
        dist2 = np.einsum("jia,iab,jib->ji", diff, P_inv, diff)
        close = (dist2 <= self.merge_threshold) & (m.types[None, :] == m.types[:, None])
        remaining = np.ones(n, dtype=bool)
        clusters: list[np.ndarray] = []
        for j in range(n):
            if not remaining[j]:
                continue
            members = np.flatnonzero(close[j] & remaining)
            remaining[members] = False
            clusters.append(members)
        if len(clusters) == n:
            return m
        return self._combine(m, clusters)

    @staticmethod
    def _combine(m: GaussianMixture, clusters: list[np.ndarray]) -> GaussianMixture:
        """Moment-matched merge of each cluster (its first member is the heaviest)."""
        k = len(clusters)
        label = np.empty(len(m), dtype=np.int64)
        for c, members in enumerate(clusters):
            label[members] = c
        heads = np.array([members[0] for members in clusters])
        w = np.bincount(label, weights=m.weights, minlength=k)
        wm = np.zeros((k, 2))
        np.add.at(wm, label, m.weights[:, None] * m.means)
        mean = wm / w[:, None]
        spread = m.means - mean[label]
        outer = m.covs + spread[:, :, None] * spread[:, None, :]
        cov = np.zeros((k, 2, 2))
        np.add.at(cov, label, m.weights[:, None, None] * outer)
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
