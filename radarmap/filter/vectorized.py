"""The EK-PHD step for many UEs at once, in numpy over flat ragged arrays.

Every per-UE quantity lives in one flat array for the whole batch with a UE index per row
(components, detections, (component, detection) pairs, births); segment offsets
o_b = sum_{c<b} n_c recover each UE's rows. No Python loop runs over UEs or components
except to read the states and to build the result objects; merging loops over dependency
rounds of the greedy (a few per step).

Two exact pre-filters keep the pair counts linear in the output instead of quadratic in the
input. Both rest on one bound: for a symmetric positive definite A and nu = [a, b],

    min_b nu^T A^-1 nu = a^2 / A_00,   so   nu^T A^-1 nu <= T  implies  a^2 <= T A_00

(the Schur complement of A^-1 is 1 / A_00). Gating (A = S_i, T = T_G) thus only needs the
detections within sqrt(T_G S_i,00) in range of h(m_i); merging (A = P_i, T = U) only the
components within sqrt(U P_i,00) in x of m_i. Those windows come from one sort and
``searchsorted``, the exact test then runs on the candidates with the reference's formulas,
so the decisions are the reference's.
"""

from collections.abc import Sequence

import numpy as np

from radarmap.filter.birth import MeasurementDrivenBirth
from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import RangeBearingModel, ReflectorTransition, wrap_angle
from radarmap.filter.phd import (
    BatchStepResult,
    FilterState,
    FlatBatchStepper,
    batch_inputs,
    segment_offsets,
)
from radarmap.filter.reducer import MixtureReducer
from radarmap.landmark import LandmarkType
from radarmap.rows import take_rows

_WINDOW_SLACK = 1e-9  # relative widening of the pre-filter windows, far above rounding
_ENTRIES = ((0, 0), (0, 1), (1, 0), (1, 1))


def _stable_order(group: np.ndarray, value: np.ndarray) -> np.ndarray:
    """The stable sort order by (group, value), ties kept in index order (as np.lexsort).

    Values become dense ranks (equal values, equal rank) and the triple (group, rank, index)
    one unique int64 key, so that the fast unstable argsort gives the stable order.
    """
    n = len(value)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    by_value = np.argsort(value)
    sorted_value = value[by_value]
    rank = np.empty(n, dtype=np.int64)
    rank[by_value] = np.cumsum(np.concatenate([[0], sorted_value[1:] != sorted_value[:-1]]))
    n_ranks = int(rank.max()) + 1
    n_groups = int(group.max()) + 1
    if n_groups * n_ranks * n >= 2**62:
        return np.lexsort((value, group))
    return np.argsort((group * n_ranks + rank) * n + np.arange(n))


def _window_pairs(
    q_group: np.ndarray,
    q_key: np.ndarray,
    q_half: np.ndarray,
    s_group: np.ndarray,
    s_key: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Every (q, s) with s_group == q_group and |s_key - q_key| <= q_half, and possibly more.

    Each group g maps to its own interval of one real axis, g * span + key, so that one sort
    and one ``searchsorted`` find every window; windows are clipped to their group. An
    infinite half-width stands for the whole group. Returns (q index, s index) pairs, grouped
    by q (in no particular order of q).
    """
    if len(q_key) == 0 or len(s_key) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    finite = np.isfinite(s_key)
    known = np.concatenate([s_key[finite], q_key[np.isfinite(q_key)], [0.0]])
    lo_key = known.min()
    span = known.max() - lo_key + 2.0
    # offsets in [1, span - 1]; non-finite keys sit at their group's ends, out of every window
    s_off = np.where(finite, s_key - lo_key + 1.0, np.where(s_key < 0, 0.5, span - 0.5))
    s_axis = s_group * span + s_off
    order = np.argsort(s_axis)
    s_axis = s_axis[order]
    q_start = q_group * span
    q_axis = q_start + (q_key - lo_key + 1.0)
    margin = 4.0 * np.spacing((max(s_group.max(), q_group.max()) + 1.0) * span)
    bounds = np.searchsorted(s_axis, np.arange(max(s_group.max(), q_group.max()) + 2) * span)
    seg_lo, seg_hi = np.take(bounds, q_group), np.take(bounds, q_group + 1)
    whole = ~np.isfinite(q_half)
    half = np.where(whole, 0.0, q_half) * (1.0 + _WINDOW_SLACK) + margin
    # queries in axis order, so that searchsorted walks the sorted axis once
    by_q = np.argsort(q_axis)
    q_axis, half, whole = q_axis[by_q], half[by_q], whole[by_q]
    seg_lo, seg_hi = seg_lo[by_q], seg_hi[by_q]
    lo = np.where(whole, seg_lo, np.maximum(np.searchsorted(s_axis, q_axis - half), seg_lo))
    hi = np.where(
        whole, seg_hi, np.minimum(np.searchsorted(s_axis, q_axis + half, side="right"), seg_hi)
    )
    counts = np.maximum(hi - lo, 0)
    q = np.repeat(by_q, counts)
    s = np.arange(len(q)) + np.repeat(lo - segment_offsets(counts)[:-1], counts)
    return q, order[s]


def _greedy_heads(src: np.ndarray, dst: np.ndarray, n: int) -> np.ndarray:
    """For each of n weight-sorted components, the head of its cluster in the greedy merge.

    An edge (j, i), j < i, says that j reaches i. Vo and Ma's greedy takes the heaviest
    remaining component as a head and removes all remaining ones it reaches, so

        i is a head  <=>  no head j < i reaches i,   head(i) = min {j head : j reaches i},

    which is defined by induction on i. The loop evaluates it in rounds: a component becomes
    a non-head once a head reaches it, and a head once every component reaching it is a
    non-head. Each round settles at least the first unsettled component (everything before it
    is settled), so the rounds end; there are as many as the longest chain of dependencies.
    """
    status = np.where(np.bincount(dst, minlength=n) == 0, 1, -1).astype(np.int8)
    e_src, e_dst = src, dst
    while len(e_dst):
        s_status = status[e_src]
        reached = np.bincount(e_dst[s_status == 1], minlength=n) > 0
        cleared = np.bincount(e_dst[s_status != 0], minlength=n) == 0  # all non-heads
        open_ = status == -1
        status[open_ & reached] = 0
        status[open_ & ~reached & cleared] = 1
        keep = status[e_dst] == -1
        e_src, e_dst = e_src[keep], e_dst[keep]
    head = np.arange(n)
    by_head = status[src] == 1
    first = np.full(n, n)
    np.minimum.at(first, dst[by_head], src[by_head])
    return np.where(status == 1, head, first)


class VectorizedBatchStepper(FlatBatchStepper):
    """One EK-PHD step (Sec. III) for any number of UEs at once; equal to NumpyBatchStepper.

    Over flat arrays of all UEs (component rows i with UE b(i), detection rows j with UE b(j)):
    1. predict: w <- P_S w; reflectors m <- f(m), P <- F P F^T with each row's UE motion;
    2. update: S_i, K_i, P_i|k per component at its UE; for every pair of the same UE inside
       the gate d_ij = nu_ij^T S_i^-1 nu_ij <= T_G (pre-filtered by range, see the module),
       w_ij = P_D w_i q_ij / (lambda_c + sum_{l gated with j} P_D w_l q_lj) (one bincount over
       j), m_ij = m_i + K_i nu_ij; missed copies (1 - P_D) w_i; per UE the rows are the missed
       copies, then the gated pairs in (i, j) order, as in the reference;
    3. reduce per UE: prune w < T; sort by (UE, -w), stable; merge with the greedy of
       :func:`_greedy_heads` on the same-type pairs (m_i - m_j)^T P_i^-1 (m_i - m_j) <= U
       (pre-filtered by x) and the moment match of :class:`MixtureReducer`; a UE with nothing
       to merge keeps its components as they are (as the reference does); keep per UE the
       J_max heaviest (stable rank within the UE), in cluster order;
    4. births for each UE's ungated detections, ids next_birth_id + 0, 1, ... in detection
       order, scatterers then reflectors.

    The 2x2 algebra runs on the matrix entries rather than through ``matmul``, so values agree
    with the reference to rounding (~1e-16 relative), not bit for bit; decisions (gate, prune,
    merge, order) agree except where a value sits within rounding of a threshold or of
    another weight. Weights that tie exactly (equal inputs) are ordered as in the reference.
    """

    def __init__(self, config: PhdConfig | None = None) -> None:
        self.config = config or PhdConfig()
        c = self.config
        self.reflector = ReflectorTransition(c.reflector_jacobian)
        self.birth = MeasurementDrivenBirth(c.measurement_cov, c.birth_weight)

    def step_batch(
        self,
        states: Sequence[FilterState],
        ue_xy: np.ndarray,
        detections: Sequence[np.ndarray],
    ) -> BatchStepResult:
        """Advance every state by one step (UE b at ``ue_xy[b]`` with ``detections[b]``);
        the results in flat form."""
        ue, z_list = batch_inputs(states, ue_xy, detections)
        n_ues = len(ue)
        if n_ues == 0:
            return BatchStepResult.concatenate([])
        mixtures = [s.mixture for s in states]
        prior = GaussianMixture(
            weights=np.concatenate([m.weights for m in mixtures], dtype=np.float64),
            means=np.concatenate([m.means for m in mixtures], dtype=np.float64),
            covs=np.concatenate([m.covs for m in mixtures], dtype=np.float64),
            types=np.concatenate([m.types for m in mixtures]),
            birth_ids=np.concatenate([m.birth_ids for m in mixtures]),
        )
        comp_ue = np.repeat(np.arange(n_ues), [len(m) for m in mixtures])
        z = np.concatenate(z_list)
        det_ue = np.repeat(np.arange(n_ues), [len(d) for d in z_list])
        prev = ue.copy()
        seen = [b for b, s in enumerate(states) if s.ue_xy is not None]
        if seen:
            prev[seen] = np.array([states[b].ue_xy for b in seen], dtype=np.float64).reshape(-1, 2)

        predicted = self._predict(prior, comp_ue, prev, ue)
        detected, det_comp, gated = self._update(predicted, comp_ue, ue, z, det_ue)
        posterior, post_ue = self._reduce(predicted, comp_ue, detected, comp_ue[det_comp], n_ues)
        ungated = np.flatnonzero(~gated)
        births, birth_ue, n_born = self._births(states, ue, take_rows(z, ungated), det_ue[ungated])
        return self._emit(states, ue, posterior, post_ue, births, birth_ue, n_born, gated, det_ue)

    def _predict(
        self, prior: GaussianMixture, comp_ue: np.ndarray, prev: np.ndarray, ue: np.ndarray
    ) -> GaussianMixture:
        """v_k|k-1: w <- P_S w; reflectors through f and F with their own UE's motion."""
        means, covs = prior.means.copy(), prior.covs.copy()
        refl = np.flatnonzero(prior.types == LandmarkType.REFLECTOR)
        if len(refl):
            b = comp_ue[refl]
            means[refl], covs[refl] = self.reflector.predict(
                take_rows(prior.means, refl), take_rows(prior.covs, refl),
                take_rows(prev, b), take_rows(ue, b),
            )  # fmt: skip
        return GaussianMixture(
            self.config.survival_probability * prior.weights,
            means,
            covs,
            prior.types,
            prior.birth_ids,
        )

    def _update(
        self,
        predicted: GaussianMixture,
        comp_ue: np.ndarray,
        ue: np.ndarray,
        z: np.ndarray,
        det_ue: np.ndarray,
    ) -> tuple[GaussianMixture, np.ndarray, np.ndarray]:
        """The detected components of every gated pair (sorted by (i, j)), their component
        index i, and the gated flag of every detection.

        Per component, on the entries of the 2x2 matrices (as :func:`component_terms`):
        S = H P H^T + Sigma, S^-1 = adj(S) / det S, K = P H^T S^-1, P+ = P - K S K^T
        (symmetrised); per gated pair m_ij = m_i + K_i nu_ij.
        """
        c = self.config
        R = c.measurement_cov
        h, H = RangeBearingModel.predict(predicted.means, np.take(ue, comp_ue, axis=0))
        h00, h01, h10, h11 = (H[:, a, b] for a, b in _ENTRIES)
        p00, p01, p10, p11 = (predicted.covs[:, a, b] for a, b in _ENTRIES)
        # P H^T
        g00, g01 = p00 * h00 + p01 * h01, p00 * h10 + p01 * h11
        g10, g11 = p10 * h00 + p11 * h01, p10 * h10 + p11 * h11
        s00, s01 = h00 * g00 + h01 * g10 + R[0, 0], h00 * g01 + h01 * g11 + R[0, 1]
        s10, s11 = h10 * g00 + h11 * g10 + R[1, 0], h10 * g01 + h11 * g11 + R[1, 1]
        det = s00 * s11 - s01 * s10
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        # exact pre-gate: only detections within sqrt(T_G S_00) in range can gate
        spd = (s00 > 0) & (det > 0)
        half = np.where(spd, np.sqrt(np.where(spd, c.gate_threshold * s00, 0.0)), np.inf)
        i, j = _window_pairs(comp_ue, h[:, 0], half, det_ue, z[:, 0])
        nu0 = np.take(z[:, 0], j) - np.take(h[:, 0], i)
        nu1 = wrap_angle(np.take(z[:, 1], j) - np.take(h[:, 1], i))
        d2 = (
            np.take(i00, i) * nu0**2
            + (np.take(i01, i) + np.take(i10, i)) * nu0 * nu1
            + np.take(i11, i) * nu1**2
        )
        inside = np.flatnonzero(d2 <= c.gate_threshold)
        # the reference's row-major (i, j) order
        inside = inside[np.argsort(i[inside] * len(z) + j[inside])]
        i, j = i[inside], j[inside]
        nu0, nu1, d2 = nu0[inside], nu1[inside], d2[inside]
        log_normaliser = -np.log(2.0 * np.pi * np.sqrt(np.take(det, i)))
        numerator = (
            c.detection_probability
            * np.take(predicted.weights, i)
            * np.exp(log_normaliser - 0.5 * d2)
        )
        total = np.bincount(j, weights=numerator, minlength=len(z))
        # K = P H^T S^-1 and K S K^T, for the gated pairs' components only
        g00, g01, g10, g11 = (np.take(g, i) for g in (g00, g01, g10, g11))
        s00, s01, s10, s11 = (np.take(x, i) for x in (s00, s01, s10, s11))
        i00, i01, i10, i11 = (np.take(x, i) for x in (i00, i01, i10, i11))
        k00, k01 = g00 * i00 + g01 * i10, g00 * i01 + g01 * i11
        k10, k11 = g10 * i00 + g11 * i10, g10 * i01 + g11 * i11
        ks00, ks01 = k00 * s00 + k01 * s10, k00 * s01 + k01 * s11
        ks10, ks11 = k10 * s00 + k11 * s10, k10 * s01 + k11 * s11
        q00, q01 = ks00 * k00 + ks01 * k01, ks00 * k10 + ks01 * k11
        q10, q11 = ks10 * k00 + ks11 * k01, ks10 * k10 + ks11 * k11
        p00, p01, p10, p11 = (np.take(x, i) for x in (p00, p01, p10, p11))
        off = 0.5 * ((p01 - q01) + (p10 - q10))
        covs = np.stack([p00 - q00, off, off, p11 - q11], axis=1).reshape(-1, 2, 2)
        m = np.take(predicted.means, i, axis=0)
        means = np.stack([m[:, 0] + (k00 * nu0 + k01 * nu1), m[:, 1] + (k10 * nu0 + k11 * nu1)], 1)
        detected = GaussianMixture(
            weights=numerator / (c.clutter_intensity + np.take(total, j)),
            means=means,
            covs=covs,
            types=np.take(predicted.types, i),
            birth_ids=np.take(predicted.birth_ids, i),
        )
        gated = np.zeros(len(z), dtype=bool)
        gated[j] = True
        return detected, i, gated

    def _reduce(
        self,
        predicted: GaussianMixture,
        comp_ue: np.ndarray,
        detected: GaussianMixture,
        pair_ue: np.ndarray,
        n_ues: int,
    ) -> tuple[GaussianMixture, np.ndarray]:
        """Prune, merge and cap the posterior of every UE; the reduced components and UEs."""
        c = self.config
        missed_w = (1.0 - c.detection_probability) * predicted.weights
        keep_m = np.flatnonzero(missed_w >= c.prune_threshold)
        keep_d = np.flatnonzero(detected.weights >= c.prune_threshold)
        missed = GaussianMixture(
            missed_w, predicted.means, predicted.covs, predicted.types, predicted.birth_ids
        )
        pruned = GaussianMixture.concatenate([missed.select(keep_m), detected.select(keep_d)])
        ue_all = np.concatenate([np.take(comp_ue, keep_m), np.take(pair_ue, keep_d)])
        # within a UE the rows are its missed copies, then its pairs, as in the reference; the
        # stable sort by (UE, -w) breaks weight ties in that order
        order = _stable_order(ue_all, -pruned.weights)
        s, s_ue = pruned.select(order), ue_all[order]
        n = len(s)
        head_of = _greedy_heads(*self._merge_pairs(s, s_ue), n)
        is_head = head_of == np.arange(n)
        heads = np.flatnonzero(is_head)
        merged = MixtureReducer._combine(s, (np.cumsum(is_head) - 1)[head_of], heads)
        head_ue = s_ue[heads]
        per_ue = np.bincount(head_ue, minlength=n_ues)
        # the reference returns a UE's sorted components unchanged when none merge
        same = np.flatnonzero((per_ue == np.bincount(s_ue, minlength=n_ues))[head_ue])
        raw = heads[same]
        merged.weights[same] = s.weights[raw]
        merged.means[same] = np.take(s.means, raw, axis=0)
        merged.covs[same] = np.take(s.covs, raw, axis=0)
        by_weight = _stable_order(head_ue, -merged.weights)
        rank = np.empty(len(heads), dtype=np.int64)
        rank[by_weight] = np.arange(len(heads)) - segment_offsets(per_ue)[head_ue[by_weight]]
        kept = np.flatnonzero(rank < c.max_components)
        return merged.select(kept), head_ue[kept]

    def _merge_pairs(self, s: GaussianMixture, s_ue: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every (j, i), j < i in the weight-sorted rows, of one UE and one type, with
        (m_i - m_j)^T P_i^-1 (m_i - m_j) <= U (the reference's formula and rounding)."""
        U = self.config.merge_threshold
        t = s.types.astype(np.int64)
        t_lo = int(t.min(initial=0))
        group = s_ue * (int(t.max(initial=0)) - t_lo + 1) + (t - t_lo)
        p00, p01, p10, p11 = (s.covs[:, a, b] for a, b in _ENTRIES)
        det = p00 * p11 - p01 * p10
        pd = (p00 > 0) & (det > 0)
        x, y = s.means[:, 0], s.means[:, 1]
        half = np.where(pd, np.sqrt(np.where(pd, U * p00, 0.0)), np.inf)
        i, j = _window_pairs(group, x, half, group, x)
        earlier = np.flatnonzero(j < i)
        i, j = i[earlier], j[earlier]
        dx = np.take(x, i) - np.take(x, j)
        dy = np.take(y, i) - np.take(y, j)
        dist2 = (
            np.take(p11, i) * dx * dx
            - (np.take(p01, i) + np.take(p10, i)) * dx * dy
            + np.take(p00, i) * dy * dy
        ) / np.take(det, i)
        close = dist2 <= U
        return j[close], i[close]

    def _births(
        self, states: Sequence[FilterState], ue: np.ndarray, z: np.ndarray, z_ue: np.ndarray
    ) -> tuple[GaussianMixture, np.ndarray, np.ndarray]:
        """The births of the ungated detections z (rows of UE z_ue): per UE, a scatterer
        block then a reflector block, ids next_birth_id + k for the UE's k-th detection; the
        births, their UEs, and the number of detections born per UE."""
        n_ues, n = len(ue), len(z)
        n_born = np.bincount(z_ue, minlength=n_ues)
        next_id = np.fromiter((s.next_birth_id for s in states), dtype=np.int64, count=n_ues)
        k = np.arange(n) - segment_offsets(n_born)[z_ue]
        scatterer_row = 2 * segment_offsets(n_born)[z_ue] + k
        rows = np.concatenate([scatterer_row, scatterer_row + np.take(n_born, z_ue)])
        order = np.empty(2 * n, dtype=np.int64)
        order[rows] = np.arange(2 * n)
        means = self.birth.model.to_position(z, np.take(ue, z_ue, axis=0))
        covs = self.birth.model.birth_covariance(z)
        ids = np.take(next_id, z_ue) + k
        births = GaussianMixture(
            weights=np.full(2 * n, self.birth.birth_weight),
            means=take_rows(np.concatenate([means, means]), order),
            covs=take_rows(np.concatenate([covs, covs]), order),
            types=np.concatenate(
                [
                    np.full(n, LandmarkType.SCATTERER, dtype=np.int8),
                    np.full(n, LandmarkType.REFLECTOR, dtype=np.int8),
                ]
            )[order],
            birth_ids=np.concatenate([ids, ids])[order],
        )
        return births, np.repeat(np.arange(n_ues), 2 * n_born), n_born

    @staticmethod
    def _emit(
        states: Sequence[FilterState],
        ue: np.ndarray,
        posterior: GaussianMixture,
        post_ue: np.ndarray,
        births: GaussianMixture,
        birth_ue: np.ndarray,
        n_born: np.ndarray,
        gated: np.ndarray,
        det_ue: np.ndarray,
    ) -> BatchStepResult:
        """The flat results, and the states advanced: mixture = posterior + births (its own
        copy), ue_xy, next_birth_id += births, steps += 1."""
        n_ues = len(ue)
        n_post = np.bincount(post_ue, minlength=n_ues)
        po, bo = segment_offsets(n_post), segment_offsets(2 * n_born)
        result = BatchStepResult(
            np.fromiter((s.steps for s in states), np.int64, n_ues),
            ue,
            posterior,
            po,
            births,
            bo,
            gated,
            segment_offsets(np.bincount(det_ue, minlength=n_ues)),
        )
        # UE b's state rows: its posterior rows, then its birth rows
        rows = np.concatenate(
            [
                np.arange(len(post_ue)) + np.take(bo, post_ue),
                np.arange(len(birth_ue)) + np.take(po, birth_ue + 1),
            ]
        )
        order = np.empty(len(rows), dtype=np.int64)
        order[rows] = np.arange(len(rows))
        nxt = GaussianMixture.concatenate([posterior, births]).select(order)
        so = (po + bo).tolist()
        born = n_born.tolist()
        xy = list(ue)
        for b, state in enumerate(states):
            state.mixture = _part(nxt, so[b], so[b + 1])
            state.ue_xy = xy[b]
            state.next_birth_id += born[b]
            state.steps += 1
        return result


def _part(m: GaussianMixture, lo: int, hi: int) -> GaussianMixture:
    """Rows lo:hi of a flat mixture (views)."""
    return GaussianMixture(
        m.weights[lo:hi], m.means[lo:hi], m.covs[lo:hi], m.types[lo:hi], m.birth_ids[lo:hi]
    )
