"""The Warp kernels (CPU device) against their numpy twins in radarmap.filter."""

import copy
import threading

import numpy as np
import pytest
import warp as wp

from radarmap.filter import VectorizedBatchStepper
from radarmap.filter.birth import MeasurementDrivenBirth
from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import wrap_angle
from radarmap.filter.phd import BatchStepResult, FilterState, NumpyBatchStepper, step_batch
from radarmap.filter.predictor import PhdPredictor
from radarmap.filter.reducer import MixtureReducer
from radarmap.filter.updater import PhdUpdater, component_terms, pair_likelihoods
from radarmap.kernels import batch as kb
from radarmap.kernels import fused_step
from radarmap.kernels import phd_kernels as K  # noqa: N812
from radarmap.kernels.synthetic import corridor_walk, dense_batch, with_empty_ues

DEVICE = "cpu"
RTOL = 1e-9
ATOL = 1e-12


def close(a: np.ndarray, b: np.ndarray) -> None:
    assert np.all(np.isfinite(b))
    np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL)


def same_mixture(ref: GaussianMixture, got: GaussianMixture) -> None:
    assert len(ref) == len(got)
    np.testing.assert_array_equal(got.types, ref.types)
    np.testing.assert_array_equal(got.birth_ids, ref.birth_ids)
    close(ref.weights, got.weights)
    close(ref.means, got.means)
    close(ref.covs, got.covs)


def same_multiset(ref: GaussianMixture, got: GaussianMixture) -> None:
    """Equal after sorting both by (birth_id, type, weight rounded to 1e-12 relative)."""

    def key(m: GaussianMixture) -> np.ndarray:
        w = np.round(np.log(np.maximum(m.weights, 1e-300)) * 1e10)
        return np.lexsort((w, m.types, m.birth_ids))

    same_mixture(ref.select(key(ref)), got.select(key(got)))


def random_mixture(rng: np.random.Generator, n: int, centre: np.ndarray) -> GaussianMixture:
    A = rng.normal(0.0, 0.3, (n, 2, 2))
    return GaussianMixture(
        weights=rng.uniform(1e-4, 1.0, n),
        means=centre + rng.uniform(-12.0, 12.0, (n, 2)),
        covs=A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(2),
        types=rng.integers(0, 2, n).astype(np.int8),
        birth_ids=rng.integers(0, 1000, n),
    )


def random_batch(seed: int, sizes: list[tuple[int, int]]):
    """Per UE (J_b, M_b): a random mixture, a UE position, a previous one, and detections."""
    rng = np.random.default_rng(seed)
    ue = rng.uniform(-50.0, 50.0, (len(sizes), 2))
    prev = ue + rng.normal(0.0, 0.7, ue.shape)
    mixtures = [random_mixture(rng, J, ue[b]) for b, (J, _) in enumerate(sizes)]
    dets = [
        np.stack([rng.uniform(0.5, 17.0, M), rng.uniform(-np.pi, np.pi, M)], axis=1)
        for _, M in sizes
    ]
    return mixtures, ue, prev, dets


def upload(mixtures, ue, prev, dets):
    mix = kb.Mixtures.from_host(mixtures, DEVICE)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    return (
        mix,
        wp.array(ue, dtype=wp.vec2d, device=DEVICE),
        wp.array(prev, dtype=wp.vec2d, device=DEVICE),
        wp.array(np.ones(len(ue), dtype=np.int32), dtype=wp.int32, device=DEVICE),
        wp.array(det_off, dtype=wp.int32, device=DEVICE),
        wp.array(np.concatenate(dets).reshape(-1, 2), dtype=wp.vec2d, device=DEVICE),
        det_off,
    )


SIZES = [(7, 5), (0, 4), (12, 0), (1, 1), (30, 9), (0, 0), (3, 20)]


@pytest.mark.parametrize("jacobian", ["exact", "paper"])
def test_predict_and_component_terms(jacobian: str) -> None:
    config = PhdConfig(reflector_jacobian=jacobian)
    mixtures, ue, prev, dets = random_batch(1, SIZES)
    mix, ue_d, prev_d, has, *_ = upload(mixtures, ue, prev, dets)
    terms = kb.predict_terms(mix, prev_d, has, ue_d, config)
    off = mix.offsets.numpy()
    predictor = PhdPredictor(config.survival_probability, jacobian)
    for b, m in enumerate(mixtures):
        s = slice(off[b], off[b + 1])
        pred = predictor.predict(m, prev[b], ue[b])
        close(pred.weights, terms.weights.numpy()[s])
        close(pred.means, terms.means.numpy()[s])
        close(pred.covs, terms.covs.numpy()[s])
        ref = component_terms(pred.means, pred.covs, ue[b], config.measurement_cov)
        close(ref.predicted_z, terms.h.numpy()[s])
        close(ref.innovation_cov, terms.S.numpy()[s])
        close(ref.innovation_cov_inv, terms.S_inv.numpy()[s])
        close(ref.gain, terms.gain.numpy()[s])
        close(ref.posterior_cov, terms.posterior_cov.numpy()[s])
        close(ref.log_normaliser, terms.log_norm.numpy()[s])


@pytest.mark.parametrize("per_component", [True, False], ids=["per-component", "per-pair"])
def test_pair_kernel_matches_numpy(per_component: bool) -> None:
    """Both layouts of the all-pairs kernel (per component: the CPU default; per pair: the
    CUDA default) against updater.pair_likelihoods."""
    config = PhdConfig(gate_threshold=30.0)  # a wide gate, so that many pairs gate
    mixtures, ue, prev, dets = random_batch(2, SIZES)
    mix, ue_d, prev_d, has, det_off_d, z_d, _ = upload(mixtures, ue, prev, dets)
    terms = kb.predict_terms(mix, prev_d, has, ue_d, config)
    pairs = kb.pair_likelihoods(
        mix.offsets, terms, det_off_d, z_d, config, capacity=sum(J * M for J, M in SIZES) + 7,
        per_component=per_component,
    )  # fmt: skip
    assert not pairs.gate.numpy()[-7:].any()  # rows past the last pair: gate 0
    off = mix.offsets.numpy()
    p_off = pairs.offsets.numpy()
    assert p_off[-1] == sum(J * M for J, M in SIZES)
    n_gated = 0
    for b, m in enumerate(mixtures):
        J, M = SIZES[b]
        s = slice(p_off[b], p_off[b + 1])
        pred = PhdPredictor(config.survival_probability).predict(m, prev[b], ue[b])
        ref = pair_likelihoods(
            component_terms(pred.means, pred.covs, ue[b], config.measurement_cov),
            dets[b],
            config.gate_threshold,
        )
        close(ref.innovation, pairs.innovation.numpy()[s].reshape(J, M, 2))
        close(ref.mahalanobis2, pairs.mahalanobis2.numpy()[s].reshape(J, M))
        close(ref.likelihood, pairs.likelihood.numpy()[s].reshape(J, M))
        gate = pairs.gate.numpy()[s].reshape(J, M).astype(bool)
        np.testing.assert_array_equal(gate, ref.in_gate)
        n_gated += int(gate.sum())
        assert off[b + 1] - off[b] == J
    assert n_gated > 10


@wp.kernel
def _wrap_kernel(a: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    k = wp.tid()
    out[k] = K.wrap_angle(a[k])


def test_wrap_angle_equals_numpy_bit_for_bit() -> None:
    """The fast ranges, their edges and fmod's range outside them, against models.wrap_angle."""
    rng = np.random.default_rng(3)
    two_pi = 2.0 * np.pi
    edges = np.array([-3, -2, -1, 0, 1, 2, 3, 5]) * np.pi
    a = np.concatenate(
        [
            rng.uniform(-2 * two_pi, 2 * two_pi, 20000),
            rng.uniform(-1e4, 1e4, 2000),
            edges,
            np.nextafter(edges, np.inf),
            np.nextafter(edges, -np.inf),
            edges - np.pi + two_pi * np.array([-1, 0, 1, 2, 3, 4, 5, 6]),
        ]
    )
    out = wp.empty(len(a), dtype=wp.float64, device=DEVICE)
    wp.launch(_wrap_kernel, dim=len(a), inputs=[wp.array(a, dtype=wp.float64, device=DEVICE), out],
              device=DEVICE)  # fmt: skip
    np.testing.assert_array_equal(out.numpy(), wrap_angle(a))


SORT_SLOT = 300


@wp.kernel
def _sort_kernel(
    cw: wp.array(dtype=wp.float64),
    n_cand: wp.array(dtype=wp.int32),
    threshold: wp.float64,
    order: wp.array(dtype=wp.int32),
    spare: wp.array(dtype=wp.int32),
    kept: wp.array(dtype=wp.int32),
):
    b = wp.tid()
    lo = b * SORT_SLOT
    kept[b] = K.sort_by_weight(cw, lo, lo + n_cand[b], threshold, order, spare)


def test_sort_by_weight_is_numpys_stable_argsort() -> None:
    """The fused step's one-lane merge sort: the kept candidates (weight >= threshold) in
    numpy's stable order by weight descending, for slot fills from 0 to full, with ties."""
    rng = np.random.default_rng(11)
    n_cand = np.r_[0, 1, 2, 3, 7, 64, 65, 128, 255, SORT_SLOT, rng.integers(0, SORT_SLOT, 30)]
    weights = rng.choice([1e-6, 0.01, 0.25, 0.5, 0.9], size=(len(n_cand), SORT_SLOT))
    weights[5:] += rng.choice([0.0, 1e-3], size=(len(n_cand) - 5, SORT_SLOT))  # some distinct
    threshold = 1e-5
    order = wp.zeros(weights.size, dtype=wp.int32, device=DEVICE)
    kept = wp.zeros(len(n_cand), dtype=wp.int32, device=DEVICE)
    wp.launch(
        _sort_kernel,
        dim=len(n_cand),
        inputs=[
            wp.array(weights.ravel(), dtype=wp.float64, device=DEVICE),
            wp.array(n_cand, dtype=wp.int32, device=DEVICE),
            threshold,
            order,
            wp.zeros(weights.size, dtype=wp.int32, device=DEVICE),
            kept,
        ],
        device=DEVICE,
    )
    got = order.numpy().reshape(len(n_cand), SORT_SLOT)
    for b, n in enumerate(n_cand):
        w = weights[b, :n]
        idx = np.flatnonzero(w >= threshold)
        expect = b * SORT_SLOT + idx[np.argsort(-w[idx], kind="stable")]
        assert kept.numpy()[b] == len(expect)
        np.testing.assert_array_equal(got[b, : len(expect)], expect)


@wp.kernel
def _lane_rank_kernel(
    cw: wp.array(dtype=wp.float64),
    n_cand: wp.array(dtype=wp.int32),
    slot: int,
    threshold: wp.float64,
    order: wp.array(dtype=wp.int32),
    kept: wp.array(dtype=wp.int32),
):
    b, lane = wp.tid()
    n = fused_step.lane_weight_ranks(
        cw, b * slot, n_cand[b], threshold, order, lane, wp.block_dim()
    )
    kept[b * wp.block_dim() + lane] = n  # every lane's count


@pytest.mark.parametrize("lanes", [4, 8, 32])
def test_lane_weight_ranks_are_numpys_stable_argsort(lanes: int) -> None:
    """fused_step.lane_weight_ranks (weights in the lanes' registers, shuffled in turn): the
    kept candidates in numpy's stable order by weight descending, for 0 to MERGE_CHUNKS x
    lanes rows, with ties and pruned rows, every lane returning the kept count."""
    rng = np.random.default_rng(lanes)
    slot = int(fused_step.MERGE_CHUNKS) * lanes
    n_cand = np.r_[0, 1, 2, lanes, lanes + 1, slot - 1, slot, rng.integers(0, slot, 20)]
    weights = rng.choice([1e-6, 0.01, 0.25, 0.5, 0.9], size=(len(n_cand), slot))
    weights[5:] += rng.choice([0.0, 1e-3], size=(len(n_cand) - 5, slot))  # some distinct
    threshold = 1e-5
    order = wp.full(weights.size, -1, dtype=wp.int32, device=DEVICE)
    kept = wp.zeros(len(n_cand) * lanes, dtype=wp.int32, device=DEVICE)
    inputs = [
        wp.array(weights.ravel(), dtype=wp.float64, device=DEVICE),
        wp.array(n_cand.astype(np.int32), dtype=wp.int32, device=DEVICE),
        slot,
        threshold,
        order,
        kept,
    ]
    with kb._cpu_tile_launch:
        wp.launch_tiled(
            _lane_rank_kernel, dim=[len(n_cand)], inputs=inputs, block_dim=lanes, device=DEVICE
        )
    got = order.numpy().reshape(len(n_cand), slot)
    got_kept = kept.numpy().reshape(len(n_cand), lanes)
    pruned = 0
    for b, n in enumerate(n_cand):
        w = weights[b, :n]
        idx = np.flatnonzero(w >= threshold)
        expect = b * slot + idx[np.argsort(-w[idx], kind="stable")]
        assert (got_kept[b] == len(expect)).all()
        np.testing.assert_array_equal(got[b, : len(expect)], expect)
        pruned += n - len(expect)
    assert pruned > n_cand.sum() // 20


def test_wrap_angle_at_the_seam() -> None:
    """Detections and components on both sides of azimuth +-pi wrap like numpy's."""
    ue = np.zeros((1, 2))
    mixture = GaussianMixture(
        weights=np.ones(3),
        means=np.array([[-5.0, 1e-9], [-5.0, -1e-9], [-5.0, 0.0]]),
        covs=np.tile(0.05 * np.eye(2), (3, 1, 1)),
        types=np.zeros(3, dtype=np.int8),
        birth_ids=np.arange(3),
    )
    dets = [np.array([[5.0, np.pi], [5.0, -np.pi], [5.0, np.pi - 1e-12], [5.0, 3 * np.pi]])]
    mix, ue_d, prev_d, has, det_off_d, z_d, _ = upload([mixture], ue, ue, dets)
    config = PhdConfig()
    terms = kb.predict_terms(mix, prev_d, has, ue_d, config)
    pairs = kb.pair_likelihoods(mix.offsets, terms, det_off_d, z_d, config)
    ref = pair_likelihoods(
        component_terms(mixture.means, mixture.covs, ue[0], config.measurement_cov),
        dets[0],
        config.gate_threshold,
    )
    close(ref.innovation, pairs.innovation.numpy().reshape(3, 4, 2))


def test_update_matches_numpy() -> None:
    config = PhdConfig(gate_threshold=12.0)
    mixtures, ue, prev, dets = random_batch(3, SIZES)
    mix, ue_d, prev_d, has, det_off_d, z_d, det_off = upload(mixtures, ue, prev, dets)
    terms = kb.predict_terms(mix, prev_d, has, ue_d, config)
    pairs = kb.pair_likelihoods(mix.offsets, terms, det_off_d, z_d, config)
    cand, gated = kb.update(mix, terms, pairs, det_off_d, len(z_d), config)
    got = cand.split()
    gated = gated.numpy().astype(bool)
    updater = PhdUpdater(
        config.measurement_cov,
        config.detection_probability,
        config.clutter_intensity,
        config.gate_threshold,
    )
    for b, m in enumerate(mixtures):
        pred = PhdPredictor(config.survival_probability).predict(m, prev[b], ue[b])
        ref = updater.update(pred, ue[b], dets[b])
        same_mixture(ref.posterior, got[b])
        np.testing.assert_array_equal(gated[det_off[b] : det_off[b + 1]], ref.gated)


def clustered_mixture(rng: np.random.Generator, n: int) -> GaussianMixture:
    """Components in a few tight clumps (so that merging happens), with some light ones."""
    centres = rng.uniform(-5.0, 5.0, (max(1, n // 6), 2))
    m = random_mixture(rng, n, np.zeros(2))
    m.means = centres[rng.integers(0, len(centres), n)] + rng.normal(0.0, 0.2, (n, 2))
    m.covs = m.covs * 0.3
    m.weights = np.where(rng.random(n) < 0.2, 1e-4, m.weights)
    m.weights[: n // 4] = m.weights[:1].sum()  # ties in weight: the stable order matters
    return m


@pytest.mark.parametrize("parallel", [False, True], ids=["per-ue", "parallel"])
@pytest.mark.parametrize("max_components", [50, 4])
def test_reduce_matches_numpy(max_components: int, parallel: bool) -> None:
    """Both reduce paths; the UE of 400 candidates (> MERGE_LIMIT kept) takes the fallback."""
    config = PhdConfig(max_components=max_components, merge_threshold=4.0)
    rng = np.random.default_rng(4)
    sizes = (0, 1, 2, 9, 40, 120, 5, 400, 70)
    mixtures = [clustered_mixture(rng, n) for n in sizes]
    assert len(MixtureReducer(config.prune_threshold, 4.0, 1).prune(mixtures[7])) > 256
    cand = kb.Mixtures.from_host(mixtures, DEVICE)
    B = len(mixtures)
    slot = wp.array(np.arange(B + 1, dtype=np.int32) * 500, dtype=wp.int32, device=DEVICE)
    out = kb.Mixtures.allocate(500 * B, slot)
    counts = kb.reduce(cand, out, slot, config, parallel=parallel).numpy()
    flat, _ = out.to_host()
    reducer = MixtureReducer(config.prune_threshold, config.merge_threshold, max_components)
    merged = 0
    for b, m in enumerate(mixtures):
        ref = reducer.reduce(m)
        same_mixture(ref, flat.select(slice(500 * b, 500 * b + counts[b])))
        merged += len(reducer.prune(m)) - len(reducer.merge(reducer.prune(m)))
    assert merged > 10


def test_merge_rows_equal_the_exact_gate() -> None:
    """merge_rows_kernel's rows (sorted positions a < c of one type) against numpy's exact
    gate (m_c - m_a)^T P_c^-1 (m_c - m_a) <= U, for candidates with elongated, correlated
    covariances (condition numbers up to 1e4): many gated pairs lie outside the circle of
    any covariance's smaller variance."""
    rng = np.random.default_rng(21)
    n, U = 200, 4.0
    angle = rng.uniform(0.0, np.pi, n)
    rot = np.stack([np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle)], 1)
    rot = rot.reshape(n, 2, 2)
    scales = np.stack([rng.uniform(0.05, 1.0, n), rng.uniform(1e-4, 0.05, n)], 1)
    covs = rot @ (scales[:, :, None] * np.eye(2)) @ np.swapaxes(rot, 1, 2)
    means = rng.uniform(-3.0, 3.0, (n, 2))
    types = rng.integers(0, 2, n)
    weights = rng.uniform(0.01, 1.0, n)
    mix = GaussianMixture(weights, means, covs, types.astype(np.int8), np.arange(n))
    cand = kb.Mixtures.from_host([mix], DEVICE)
    status = wp.zeros(3, dtype=wp.int32, device=DEVICE)
    order, kept = (wp.empty(n, dtype=wp.int32, device=DEVICE) for _ in range(2))
    wp.launch(K.prune_rank_kernel, n, [cand.offsets, status, cand.weights, 1e-3, order, kept],
              device=DEVICE)  # fmt: skip
    inv = wp.array(np.linalg.inv(covs), dtype=wp.mat22d, device=DEVICE)
    rows = wp.zeros((n, K.MERGE_WORDS), dtype=wp.uint64, device=DEVICE)
    wp.launch(
        K.merge_rows_kernel,
        (n, K.MERGE_WORDS),
        [cand.offsets, status, kept, order, cand.means, inv, cand.types, U, rows],
        device=DEVICE,
    )
    got = np.unpackbits(rows.numpy().view(np.uint8), axis=1, bitorder="little")[:, :n]
    s = order.numpy()  # candidate at each sorted position
    d = means[s][None, :, :] - means[s][:, None, :]  # [a, c] = m_c - m_a
    d2 = np.einsum("aci,cij,acj->ac", d, np.linalg.inv(covs[s]), d)
    want = (
        (d2 <= U)
        & (types[s][None, :] == types[s][:, None])
        & np.triu(np.ones((n, n), dtype=bool), 1)
    )
    np.testing.assert_array_equal(got, want.astype(np.uint8))
    var = np.einsum("cii->ci", covs[s])
    outside_round = np.abs(d).max(axis=2) ** 2 > U * np.min(var, axis=1)[None, :]
    assert want.sum() > 100 and (want & outside_round).sum() > 20


@wp.kernel
def _greedy_kernel(
    one_lane: int,
    n_cand: wp.array(dtype=wp.int32),
    slot: int,
    sorted_cand: wp.array(dtype=wp.int32),
    cm: wp.array(dtype=wp.vec2d),
    cP_inv: wp.array(dtype=wp.mat22d),
    ctype: wp.array(dtype=wp.int32),
    merge_threshold: wp.float64,
    rows: wp.array2d(dtype=wp.uint64),
    heads: wp.array(dtype=wp.int32),
    n_heads: wp.array(dtype=wp.int32),
):
    """UE b's heads by phd_kernels.greedy_heads (``one_lane``) or by the block's lanes
    (fused_step.lane_greedy_heads, every lane's count written)."""
    b, lane = wp.tid()
    n = n_cand[b]
    lanes = wp.block_dim()
    if one_lane != 0:
        words = (n + 63) // 64
        n_heads[b] = K.greedy_heads(
            sorted_cand, b * slot, n, words, cm, cP_inv, ctype, merge_threshold, rows, heads
        )
    else:
        n_heads[b * lanes + lane] = fused_step.lane_greedy_heads(
            sorted_cand, b * slot, n, cm, cP_inv, ctype, merge_threshold, rows, heads, lane, lanes
        )


@pytest.mark.parametrize("lanes", [4, 8, 32])
def test_lane_greedy_heads_equal_the_one_lane_greedy(lanes: int) -> None:
    """fused_step.lane_greedy_heads (the lanes' registers, shuffles and votes) against
    phd_kernels.greedy_heads (one lane): the same heads in the same order and the same member
    rows, for UEs of 0 to MERGE_CHUNKS x lanes sorted candidates (a shuffled order of their
    rows) with elongated, correlated covariances, every lane returning the head count."""
    rng = np.random.default_rng(lanes)
    limit = int(fused_step.MERGE_CHUNKS) * lanes
    sizes = np.array([0, 1, 2, limit, limit - 1, *rng.integers(3, limit, 20)], dtype=np.int32)
    B, slot, U = len(sizes), limit, 4.0
    angle = rng.uniform(0.0, np.pi, B * slot)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.stack([c, -s, s, c], 1).reshape(-1, 2, 2)
    scales = np.stack([rng.uniform(0.05, 1.0, B * slot), rng.uniform(1e-3, 0.05, B * slot)], 1)
    covs = rot @ (scales[:, :, None] * np.eye(2)) @ np.swapaxes(rot, 1, 2)
    order = np.concatenate([b * slot + rng.permutation(slot) for b in range(B)])
    inputs = [
        wp.array(sizes, dtype=wp.int32, device=DEVICE),
        slot,
        wp.array(order.astype(np.int32), dtype=wp.int32, device=DEVICE),
        wp.array(rng.uniform(-1.5, 1.5, (B * slot, 2)), dtype=wp.vec2d, device=DEVICE),
        wp.array(np.linalg.inv(covs), dtype=wp.mat22d, device=DEVICE),
        wp.array(rng.integers(0, 2, B * slot).astype(np.int32), dtype=wp.int32, device=DEVICE),
        U,
    ]

    def run(block_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = wp.zeros((B * slot, K.MERGE_WORDS), dtype=wp.uint64, device=DEVICE)
        heads = wp.full(B * slot, -1, dtype=wp.int32, device=DEVICE)
        n_heads = wp.zeros(B * block_dim, dtype=wp.int32, device=DEVICE)
        args = [int(block_dim == 1), *inputs, rows, heads, n_heads]
        with kb._cpu_tile_launch:
            wp.launch_tiled(
                _greedy_kernel, dim=[B], inputs=args, block_dim=block_dim, device=DEVICE
            )
        return rows.numpy(), heads.numpy(), n_heads.numpy().reshape(B, block_dim)

    want_rows, want_heads, want_n = run(1)
    got_rows, got_heads, got_n = run(lanes)
    assert (got_n == want_n).all()
    for b in range(B):
        h = want_heads[b * slot : b * slot + want_n[b, 0]]
        np.testing.assert_array_equal(got_heads[b * slot : b * slot + len(h)], h)
        np.testing.assert_array_equal(got_rows[b * slot + h], want_rows[b * slot + h])
    merged = sizes - want_n[:, 0]
    assert merged.sum() > sizes.sum() // 10 and (merged > 0).sum() > B // 2


def test_births_match_numpy() -> None:
    config = PhdConfig()
    rng = np.random.default_rng(5)
    _, ue, _, dets = random_batch(5, [(0, M) for M in (6, 0, 1, 13)])
    gated = [rng.random(len(z)) < 0.4 for z in dets]
    next_ids = np.array([0, 7, 3, 100], dtype=np.int64)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    B = len(dets)
    slot = wp.array(np.arange(B + 1, dtype=np.int32) * 40, dtype=wp.int32, device=DEVICE)
    out = kb.Mixtures.allocate(40 * B, slot)
    post = np.array([0, 2, 5, 1], dtype=np.int32)
    ids_d = wp.array(next_ids, dtype=wp.int64, device=DEVICE)
    total, n_birth = kb.births(
        wp.array(det_off, dtype=wp.int32, device=DEVICE),
        wp.array(np.concatenate(dets), dtype=wp.vec2d, device=DEVICE),
        wp.array(np.concatenate(gated).astype(np.int32), dtype=wp.int32, device=DEVICE),
        wp.array(ue, dtype=wp.vec2d, device=DEVICE),
        ids_d,
        out,
        slot,
        wp.array(post, dtype=wp.int32, device=DEVICE),
        config,
    )
    flat, _ = out.to_host()
    birth = MeasurementDrivenBirth(config.measurement_cov, config.birth_weight)
    for b in range(B):
        ref = birth.births(ue[b], dets[b][~gated[b]], int(next_ids[b]))
        start = 40 * b + post[b]
        same_mixture(ref, flat.select(slice(start, start + len(ref))))
        assert total.numpy()[b] == post[b] + len(ref)
        assert ids_d.numpy()[b] == next_ids[b] + n_birth.numpy()[b]


PATHS = {
    "fused-1-lane": {"fused": True, "block_dim": 1},
    "fused-8-lanes": {"fused": True, "block_dim": 8},
    "multi-launch": {"fused": False},
}


@pytest.fixture(autouse=True, scope="module")
def _cpu_blocks():
    """Lets the fused kernel run blocks of several lanes (fibers) on the CPU device."""
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


def run_both(
    config: PhdConfig,
    steps,
    states=None,
    parallel_reduce: bool | None = None,
    path: str = "fused-1-lane",
):
    """Run numpy and Warp steppers side by side; assert equal results at every step."""
    B = len(steps[0][0])
    ref_states = states or [FilterState() for _ in range(B)]
    got_states = copy.deepcopy(ref_states)
    ref_stepper = NumpyBatchStepper(config)
    got_stepper = kb.WarpBatchStepper(config, DEVICE, parallel_reduce, **PATHS[path])
    for ue, dets in steps:
        ref = ref_stepper.step(ref_states, ue, dets)
        got = got_stepper.step(got_states, ue, dets)
        for r, g in zip(ref, got, strict=True):
            assert r.step == g.step
            np.testing.assert_array_equal(r.ue_xy, g.ue_xy)
            np.testing.assert_array_equal(r.gated, g.gated)
            same_mixture(r.posterior, g.posterior)
            same_mixture(r.births, g.births)
        for r, g in zip(ref_states, got_states, strict=True):
            same_mixture(r.mixture, g.mixture)
            assert (r.next_birth_id, r.steps) == (g.next_birth_id, g.steps)
            np.testing.assert_array_equal(r.ue_xy, g.ue_xy)
    return ref_states


@pytest.mark.parametrize(
    "config",
    [
        PhdConfig(),
        PhdConfig(reflector_jacobian="paper", max_components=6, merge_threshold=4.0),
    ],
    ids=["paper-defaults", "paper-jacobian-cap6"],
)
@pytest.mark.parametrize("path", list(PATHS))
def test_whole_step_corridor(config: PhdConfig, path: str) -> None:
    states = run_both(config, corridor_walk(5, 10, seed=6, clutter=3), path=path)
    assert sum(len(s.mixture) for s in states) > 20


@pytest.mark.parametrize("path", list(PATHS))
def test_whole_step_empty_ues(path: str) -> None:
    """UEs without components, without detections, or without both, beside normal ones."""
    run_both(PhdConfig(), with_empty_ues(corridor_walk(4, 4, seed=7)), path=path)


@pytest.mark.parametrize("path", list(PATHS))
def test_whole_step_single_ue(path: str) -> None:
    run_both(PhdConfig(), corridor_walk(1, 8, seed=8), path=path)


STEPPERS = {
    "warp": lambda c: kb.WarpBatchStepper(c, DEVICE),
    "vectorized": VectorizedBatchStepper,
    "numpy": NumpyBatchStepper,  # no step_batch of its own: step_batch concatenates its results
}


@pytest.mark.parametrize("name", list(STEPPERS))
def test_step_batch_is_the_flat_form_of_the_reference_results(name: str) -> None:
    """step_batch (what the service calls) gives the numpy reference's per-UE results,
    concatenated, with UE b's rows at its bounds; split() gives them back per UE."""
    steps = with_empty_ues(corridor_walk(4, 6, seed=12))
    ref_states = [FilterState() for _ in range(4)]
    got_states = copy.deepcopy(ref_states)
    ref_stepper, got_stepper = NumpyBatchStepper(PhdConfig()), STEPPERS[name](PhdConfig())
    for ue, dets in steps:
        ref = BatchStepResult.concatenate(ref_stepper.step(ref_states, ue, dets))
        got = step_batch(got_stepper, got_states, ue, dets)
        assert len(got) == 4 and got.steps.tolist() == ref.steps.tolist()
        np.testing.assert_array_equal(got.ue_xy, ref.ue_xy)
        for bounds in ("posterior_bounds", "birth_bounds", "detection_bounds"):
            assert getattr(got, bounds).tolist() == getattr(ref, bounds).tolist(), bounds
        np.testing.assert_array_equal(got.gated, ref.gated)
        same_mixture(ref.posterior, got.posterior)
        same_mixture(ref.births, got.births)
        for r, g in zip(ref.split(), got.split(), strict=True):
            assert r.step == g.step
            same_mixture(r.posterior, g.posterior)
            same_mixture(r.births, g.births)
            np.testing.assert_array_equal(g.gated, r.gated)
        for r, g in zip(ref_states, got_states, strict=True):
            same_mixture(r.mixture, g.mixture)
            assert (r.next_birth_id, r.steps) == (g.next_birth_id, g.steps)
    assert len(ref.posterior) > 0 and ref.posterior_bounds[2] == ref.posterior_bounds[1]
    empty = step_batch(got_stepper, [], np.zeros((0, 2)), [])
    assert len(empty) == 0 and empty.posterior_bounds.tolist() == [0]


@pytest.mark.parametrize("block_dim", [1, 8])
def test_fused_step_dense_and_slot_growth(block_dim: int) -> None:
    """Dense UEs (J = 50, M = 30, ~80 candidates each) through a fused slot far too small at
    first: the step is redone with the slot it needed, no multi-launch fallback runs, and
    every step equals numpy's."""
    states, ue, dets = dense_batch(6, 50, 30, seed=13)
    capacity = kb.StepCapacity(fused_slot=8)
    batch = kb.DeviceMixtureBatch.from_states(
        states, device=DEVICE, capacity=capacity, block_dim=block_dim
    )
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])])
    ref = copy.deepcopy(states)
    stepper = NumpyBatchStepper()
    for k in range(3):
        drift = [z + np.array([0.02 * k, 0.0]) for z in dets]
        results = stepper.step(ref, ue + 0.2 * k, drift)
        out = batch.step(ue + 0.2 * k, det_off, np.concatenate(drift))
        same_step_output(out, results)
        same_states(ref, batch)
    assert 60 < capacity.fused_slot <= fused_step.CAND_SLOT
    assert capacity.pairs == 0  # the multi-launch step never ran


def same_step_output(out: kb.DeviceStepOutput, results: list) -> None:
    """A device step's outputs against the numpy stepper's results of the same step."""
    np.testing.assert_array_equal(out.posterior_count.numpy(), [len(r.posterior) for r in results])
    np.testing.assert_array_equal(
        out.gated.numpy().astype(bool), np.concatenate([r.gated for r in results])
    )


def same_states(ref: list[FilterState], batch: kb.DeviceMixtureBatch) -> None:
    for r, t in zip(ref, batch.to_states(), strict=True):
        same_mixture(r.mixture, t.mixture)
        assert (r.next_birth_id, r.steps) == (t.next_birth_id, t.steps)


@pytest.mark.parametrize("block_dim", [1, 8])
def test_fused_steps_alternate_two_output_sets_and_grow_them(block_dim: int) -> None:
    """From the third step on, a fused step writes into the set the step before last wrote
    (the same device rows), and a step's outputs still hold its values after the next step;
    a step with more detections than the spare set holds grows it. Every step equals numpy's."""
    states, ue, dets = dense_batch(5, 20, 12, seed=29)
    batch = kb.DeviceMixtureBatch.from_states(states, device=DEVICE, block_dim=block_dim)
    ref = copy.deepcopy(states)
    stepper = NumpyBatchStepper()
    rows, previous = [], None
    for k in range(6):
        drift = [z + np.array([0.02 * k, 0.0]) for z in dets]
        if k == 4:  # UE 0 sees its detections 4 times over: more than either set holds
            drift[0] = np.concatenate([drift[0] + np.array([2.0 * e, 0.5 * e]) for e in range(4)])
        det_off = np.concatenate([[0], np.cumsum([len(z) for z in drift])])
        results = stepper.step(ref, ue + 0.2 * k, drift)
        out = batch.step(ue + 0.2 * k, det_off, np.concatenate(drift))
        if previous is not None:  # the step before's outputs, intact after this one
            same_step_output(*previous)
        same_step_output(out, results)
        same_states(ref, batch)
        previous = (out, results)
        rows.append(batch.mixtures.weights.ptr)
    assert rows[2] == rows[0] and rows[3] == rows[1] and rows[0] != rows[1]
    assert rows[4] not in rows[:4]  # grown at step 4


@pytest.mark.parametrize("block_dim", [3, 64])
def test_a_lane_count_the_fused_kernel_cannot_run_is_refused(block_dim: int) -> None:
    """The several-lane kernel's votes need one warp's lanes, a divisor of 64: others are
    refused when the batch or the stepper is made, naming ``block_dim``."""
    states, _, _ = dense_batch(2, 3, 2, seed=1)
    with pytest.raises(ValueError, match="block_dim"):
        kb.DeviceMixtureBatch.from_states(states, device=DEVICE, block_dim=block_dim)
    with pytest.raises(ValueError, match="block_dim"):
        kb.WarpBatchStepper(device=DEVICE, block_dim=block_dim)


def test_assign_resets_a_batch_in_its_own_output_sets() -> None:
    """assign() puts another batch's state into the set that holds this one's: the next step
    equals numpy's first step from that state and writes the spare set (no new rows); a batch
    of other UEs is refused, naming ``other``."""
    states, ue, dets = dense_batch(4, 20, 12, seed=31)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])])
    flat = np.concatenate(dets)
    start = kb.DeviceMixtureBatch.from_states(states, device=DEVICE, block_dim=1)
    batch = start.copy()
    for _ in range(2):
        batch.step(ue, det_off, flat)
    sets = {batch.mixtures.weights.ptr, batch._spare.mixtures.weights.ptr}
    for _ in range(2):
        batch.assign(start)
        same_states(states, batch)
        ref = copy.deepcopy(states)
        results = NumpyBatchStepper().step(ref, ue, dets)
        same_step_output(batch.step(ue, det_off, flat), results)
        same_states(ref, batch)
        assert batch.mixtures.weights.ptr in sets
    with pytest.raises(ValueError, match="other"):
        batch.assign(kb.DeviceMixtureBatch.from_states(states[:2], device=DEVICE))


def test_a_fused_kernel_cut_after_a_stage_reports_every_ue_empty(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The probe of ``bench_filter_step.py --stage-cut``: a fused kernel that stops after
    stage 3 leaves no component and no birth in any UE, where the whole kernel (stage 7, the
    default) leaves both; a stage outside 1-7 is refused, naming ``last_stage``."""
    with pytest.raises(ValueError, match="last_stage"):
        fused_step._make_fused_step_kernel(one_lane=True, last_stage=0)
    states, ue, dets = dense_batch(4, 20, 10, seed=5)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])])

    def one_step() -> tuple[list[int], list[int]]:
        """Per UE: the posterior components of one step, and the components after it."""
        batch = kb.DeviceMixtureBatch.from_states(states, device=DEVICE, block_dim=1)
        out = batch.step(ue, det_off, np.concatenate(dets))
        return out.posterior_count.numpy().tolist(), [len(t.mixture) for t in batch.to_states()]

    posterior, after = one_step()
    assert min(posterior) > 0 and min(after) > 0
    cut = fused_step._make_fused_step_kernel(one_lane=True, last_stage=3)
    monkeypatch.setattr(fused_step, "fused_step_kernel_one_lane", cut)
    assert one_step() == ([0] * 4, [0] * 4)


def test_fused_step_falls_back_for_ues_beyond_its_limits() -> None:
    """A UE of more candidates than a slot holds, or of more than 128 detections, sends the
    whole batch through the multi-launch step, which equals numpy's."""
    big, ue_big, dets_big = dense_batch(1, 200, 60, seed=9)
    small, ue_small, dets_small = dense_batch(1, 3, 140, seed=14)
    states = big + small
    ue = np.concatenate([ue_big, ue_small])
    for dets in ([*dets_big, np.zeros((0, 2))], [np.zeros((0, 2)), *dets_small]):
        stepper = kb.WarpBatchStepper(device=DEVICE)
        got, ref = copy.deepcopy(states), copy.deepcopy(states)
        results = NumpyBatchStepper().step(ref, ue, dets)
        outs = stepper.step(got, ue, dets)
        for r, g in zip(results, outs, strict=True):
            same_mixture(r.posterior, g.posterior)
            same_mixture(r.births, g.births)
        assert stepper.capacity.pairs > 0  # the multi-launch step ran


@pytest.mark.parametrize("parallel", [False, True], ids=["per-ue", "parallel"])
def test_whole_step_ues_far_apart_in_size(parallel: bool) -> None:
    big, ue_big, dets_big = dense_batch(1, 200, 60, seed=9)
    small, ue_small, dets_small = dense_batch(2, 1, 1, seed=10)
    states = big + small + [FilterState()]
    ue = np.concatenate([ue_big, ue_small, [[3.0, 4.0]]])
    dets = dets_big + dets_small + [np.array([[2.0, 0.5]])]
    drift = [(ue + 0.3 * k, [z + np.array([0.01 * k, 0.0]) for z in dets]) for k in range(3)]
    run_both(PhdConfig(), drift, states, parallel, path="multi-launch")


@pytest.mark.parametrize(
    "config",
    [PhdConfig(), PhdConfig(reflector_jacobian="paper", max_components=6, merge_threshold=4.0)],
    ids=["paper-defaults", "paper-jacobian-cap6"],
)
def test_whole_step_parallel_reduce(config: PhdConfig) -> None:
    """The parallel reduction (the CUDA default) in whole steps on the CPU device."""
    states = run_both(
        config, corridor_walk(5, 10, seed=6, clutter=3), parallel_reduce=True, path="multi-launch"
    )
    assert sum(len(s.mixture) for s in states) > 20


def test_device_step_redone_when_out_of_capacity() -> None:
    """Device inputs (no host bound on the pairs) and a capacity far too small: every stage
    after the overflow writes nothing, the step is redone, and the capacity is learnt."""
    states, ue, dets = dense_batch(4, 30, 12, seed=12)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    capacity = kb.StepCapacity(pairs=5, candidates=5)
    batch = kb.DeviceMixtureBatch.from_states(states, device=DEVICE, capacity=capacity, fused=False)
    args = (
        wp.array(ue, dtype=wp.vec2d, device=DEVICE),
        wp.array(det_off, dtype=wp.int32, device=DEVICE),
        wp.array(np.concatenate(dets), dtype=wp.vec2d, device=DEVICE),
    )
    ref = copy.deepcopy(states)
    stepper = NumpyBatchStepper()
    for k in range(3):
        results = stepper.step(ref, ue, dets)
        same_step_output(batch.step(*args), results)
        same_states(ref, batch)
        if k == 0:
            assert capacity.pairs >= sum(
                len(s.mixture) * len(z) for s, z in zip(states, dets, strict=True)
            )
    assert batch.copy().capacity is capacity


def test_device_batch_round_trip_and_steps() -> None:
    """from_states/to_states preserve the state; device steps equal numpy's.

    The UE stands still and sees the same detections every step, so births of different
    detections reach weights equal to within rounding; their order in the sort by weight is
    then decided by the last bit, so the mixtures are compared as multisets.
    """
    states, ue, dets = dense_batch(3, 20, 10, seed=11)
    states.append(FilterState())
    ue = np.concatenate([ue, [[0.0, 0.0]]])
    dets.append(np.array([[1.0, 0.0]]))
    batch = kb.DeviceMixtureBatch.from_states(states, device=DEVICE)
    for s, t in zip(states, batch.to_states(), strict=True):
        same_mixture(s.mixture, t.mixture)
        assert (s.next_birth_id, s.steps) == (t.next_birth_id, t.steps)
        assert (s.ue_xy is None) == (t.ue_xy is None)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])])
    ref = copy.deepcopy(states)
    stepper = NumpyBatchStepper()
    for _ in range(3):
        stepper.step(ref, ue, dets)
        out = batch.step(ue, det_off, np.concatenate(dets))
    for r, t in zip(ref, batch.to_states(), strict=True):
        same_multiset(r.mixture, t.mixture)
        assert (r.next_birth_id, r.steps) == (t.next_birth_id, t.steps)
    assert out.posterior_count.numpy().shape == (4,)


def test_fused_steps_from_two_threads_at_once() -> None:
    """Two threads stepping their own batches on the CPU device at the same time (the
    service's --step-threads): equal to numpy, no crash (Warp's CPU tile kernels share one
    process-wide shared-memory pointer, so batch.py serialises their launches)."""
    states, ue, dets = dense_batch(40, 30, 20, seed=16)
    halves = [(states[:20], ue[:20], dets[:20]), (states[20:], ue[20:], dets[20:])]
    got = [copy.deepcopy(h[0]) for h in halves]
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            stepper = kb.WarpBatchStepper(device=DEVICE)
            for _ in range(4):
                stepper.step(got[k], halves[k][1], halves[k][2])
        except BaseException as e:  # reported below, on the test's thread
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for k, (st, u, d) in enumerate(halves):
        ref = copy.deepcopy(st)
        for _ in range(4):
            NumpyBatchStepper().step(ref, u, d)
        for r, g in zip(ref, got[k], strict=True):
            same_mixture(r.mixture, g.mixture)


def test_default_device_and_input_checks() -> None:
    assert kb.WarpBatchStepper().device == ("cuda:0" if wp.get_cuda_device_count() else "cpu")
    states, _, _ = dense_batch(2, 3, 2, seed=15)
    assert kb.DeviceMixtureBatch.from_states(states, device=DEVICE).fused  # fused on the CPU
    assert not kb.DeviceMixtureBatch.from_states(states, device=DEVICE, fused=False).fused
    with pytest.raises(ValueError):
        kb.WarpBatchStepper(device=DEVICE).step([FilterState()], np.zeros((2, 2)), [])


def test_a_step_reads_strided_device_inputs_as_their_values() -> None:
    """The kernels read their arrays unchecked and contiguously: detections and UE positions
    handed over as strided device views (every other row of a larger array, the rows
    between them garbage) step the UEs as the same values packed would."""
    states, ue, dets = dense_batch(3, 12, 6, seed=21)
    det_off = np.concatenate([[0], np.cumsum([len(z) for z in dets])]).astype(np.int32)
    flat = np.concatenate(dets)

    def strided(rows: np.ndarray) -> wp.array:
        wide = np.full((2 * len(rows), 2), 1e9)
        wide[::2] = rows
        return wp.array(wide, dtype=wp.vec2d, device=DEVICE)[::2]

    packed = kb.DeviceMixtureBatch.from_states(states, device=DEVICE)
    packed.step(ue, det_off, flat)
    views = kb.DeviceMixtureBatch.from_states(states, device=DEVICE)
    z_view, ue_view = strided(flat), strided(ue)
    assert not z_view.is_contiguous and not ue_view.is_contiguous
    views.step(ue_view, wp.array(det_off, dtype=wp.int32, device=DEVICE), z_view)
    for a, b in zip(packed.to_states(), views.to_states(), strict=True):
        same_mixture(a.mixture, b.mixture)
        np.testing.assert_array_equal(a.ue_xy, b.ue_xy)


@wp.kernel
def _scaled_tiled_kernel(
    a: wp.array(dtype=wp.float64), scale: wp.float64, out: wp.array(dtype=wp.float64)
):
    i, _lane = wp.tid()
    out[i] = a[i] * scale


@wp.kernel
def _scaled_kernel(
    a: wp.array(dtype=wp.float64), scale: wp.float64, out: wp.array(dtype=wp.float64)
):
    i = wp.tid()
    out[i] = a[i] * scale


@pytest.mark.parametrize("block_dim", [0, 1])
def test_a_recorded_launch_repacks_every_input_that_changed(block_dim: int) -> None:
    """RecordedLaunches replays one recorded launch per kernel, plain (block_dim 0) or tiled:
    a new array, a new scalar, a scalar of another type and a new size each reach the kernel,
    alongside inputs that stay the same objects; a launch of no threads does nothing."""
    launches = kb.RecordedLaunches("cpu")
    kernel = _scaled_tiled_kernel if block_dim else _scaled_kernel
    out = wp.zeros(4, dtype=wp.float64, device="cpu")
    a = wp.array(np.arange(4.0), dtype=wp.float64, device="cpu")
    b = wp.array(np.arange(4.0) + 10.0, dtype=wp.float64, device="cpu")
    steps = [(a, 2.0, 4), (b, 2.0, 4), (b, 3.0, 4), (b, 3, 4), (a, 3.0, 2), (b, 5.0, 0)]
    for array, scale, n in steps:
        out.zero_()
        with kb._cpu_tile_launch:
            launches.launch(kernel, n, [array, scale, out], block_dim)
        want = np.zeros(4)
        want[:n] = array.numpy()[:n] * scale
        np.testing.assert_array_equal(out.numpy(), want)
    assert len(launches._launches) == 1  # one recorded launch, replayed
