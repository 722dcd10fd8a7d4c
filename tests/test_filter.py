"""The EK-PHD filter's parts: Jacobians, update, births, reduction, and whole-filter behaviour."""

import threading

import numpy as np
import pytest

from radarmap.filter import (
    EKPHDFilter,
    FilterState,
    GatedStepper,
    GaussianMixture,
    MeasurementDrivenBirth,
    MixtureReducer,
    NumpyBatchStepper,
    PhdConfig,
    PhdUpdater,
    RangeBearingModel,
    ReflectorTransition,
    wrap_angle,
)
from radarmap.filter.updater import component_terms, pair_likelihoods
from radarmap.landmark import LandmarkType
from radarmap.mapping import extract_landmarks, postprocess

QUADRANT_ANGLES = np.deg2rad(
    [10.0, 80.0, 100.0, 170.0, -170.0, -100.0, -80.0, -10.0, 180.0, 0.0, 90.0, -90.0]
)


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for a in range(2):
        dx = np.zeros(2)
        dx[a] = eps
        cols.append((f(x + dx) - f(x - dx)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("angle", QUADRANT_ANGLES)
@pytest.mark.parametrize("distance", [0.3, 2.0, 9.0])
def test_measurement_jacobian_matches_finite_differences(angle: float, distance: float) -> None:
    ue = np.array([3.0, -1.0])
    m = ue + distance * np.array([np.cos(angle), np.sin(angle)])

    def h(x: np.ndarray) -> np.ndarray:
        z, _ = RangeBearingModel.predict(x[None], ue)
        return z[0]

    z, H = RangeBearingModel.predict(m[None], ue)
    assert z[0, 0] == pytest.approx(distance)
    assert wrap_angle(np.array(z[0, 1] - angle)) == pytest.approx(0.0, abs=1e-12)
    # finite differences of atan2 across the +-pi cut need the wrapped difference
    num = numeric_jacobian(lambda x: np.array([h(x)[0], h(x)[1] - z[0, 1]]), m)
    num[1] = wrap_angle(num[1] * 2e-6) / 2e-6
    np.testing.assert_allclose(H[0], num, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("angle", QUADRANT_ANGLES)
@pytest.mark.parametrize(
    "motion",
    [[0.1, 0.0], [0.0, 0.1], [-0.7, 0.4], [1.0, -1.0], [3.0, 0.2]],
    ids=["along-x", "along-y", "oblique", "diagonal", "passing"],
)
def test_reflector_jacobian_matches_finite_differences(angle: float, motion: list) -> None:
    """The exact Jacobian of f(m) = m + (v^T u(m)) u(m), in every quadrant; "passing" moves
    the UE past the incidence point."""
    ue_prev = np.array([-2.0, 5.0])
    ue = ue_prev + np.asarray(motion)
    m = ue_prev + 1.7 * np.array([np.cos(angle), np.sin(angle)])
    model = ReflectorTransition("exact")

    def f(x: np.ndarray) -> np.ndarray:
        return model.function_and_jacobian(x[None], ue_prev, ue)[0][0]

    _, F = model.function_and_jacobian(m[None], ue_prev, ue)
    np.testing.assert_allclose(F[0], numeric_jacobian(f, m), rtol=1e-6, atol=1e-8)


def test_paper_jacobian_differs_from_exact_by_the_t_derivative_term() -> None:
    ue_prev, ue = np.array([0.0, 0.0]), np.array([0.4, 0.3])
    m = np.array([[1.0, 2.0]])
    _, exact = ReflectorTransition("exact").function_and_jacobian(m, ue_prev, ue)
    _, paper = ReflectorTransition("paper").function_and_jacobian(m, ue_prev, ue)
    d = m[0] - ue_prev
    r = np.linalg.norm(d)
    u_check = d / r
    u = np.array([-u_check[1], u_check[0]])
    expected = -(u_check @ (ue - ue_prev)) / r * np.outer(u, u)
    np.testing.assert_allclose(exact[0] - paper[0], expected, atol=1e-12)


def test_reflector_prediction_moves_incidence_point_along_the_wall() -> None:
    """For a wall y = 0 and a UE at height 2 moving by v, the foot of the perpendicular moves
    by v's x component exactly."""
    ue_prev, ue = np.array([1.0, 2.0]), np.array([1.6, 2.3])
    foot = np.array([[1.0, 0.0]])
    predicted, _ = ReflectorTransition().function_and_jacobian(foot, ue_prev, ue)
    np.testing.assert_allclose(predicted[0], [1.6, 0.0], atol=1e-12)


def test_birth_covariance_is_inverse_fisher_information() -> None:
    rng = np.random.default_rng(1)
    noise = np.diag([0.1, 0.01])
    ue = np.array([0.5, -0.5])
    detections = np.stack([rng.uniform(0.5, 10, 20), rng.uniform(-np.pi, np.pi, 20)], axis=1)
    births = MeasurementDrivenBirth(noise, 1e-3).births(ue, detections, first_birth_id=7)
    assert len(births) == 40
    np.testing.assert_array_equal(births.birth_ids, np.r_[7:27, 7:27])
    np.testing.assert_array_equal(
        births.types, [LandmarkType.SCATTERER] * 20 + [LandmarkType.REFLECTOR] * 20
    )
    _, H = RangeBearingModel.predict(births.means[:20], ue)
    info = np.swapaxes(H, 1, 2) @ np.linalg.inv(noise) @ H
    np.testing.assert_allclose(births.covs[:20], np.linalg.inv(info), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(RangeBearingModel.predict(births.means[:20], ue)[0], detections)


def _random_mixture(rng: np.random.Generator, n: int) -> GaussianMixture:
    A = rng.normal(size=(n, 2, 2)) * 0.3
    return GaussianMixture(
        weights=rng.uniform(0.01, 1.0, n),
        means=rng.uniform(-6, 6, (n, 2)),
        covs=A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(2),
        types=rng.integers(0, 2, n).astype(np.int8),
        birth_ids=rng.integers(0, 100, n),
    )


def test_update_matches_a_loop_over_pairs() -> None:
    """The vectorised update against the textbook formulas, one pair at a time."""
    rng = np.random.default_rng(2)
    pred = _random_mixture(rng, 12)
    ue = np.array([0.2, 0.1])
    noise = np.diag([0.1, 0.01])
    z_true, _ = RangeBearingModel.predict(pred.means[:8], ue)
    detections = z_true + rng.normal(size=z_true.shape) * [0.2, 0.05]
    detections[:, 1] = wrap_angle(detections[:, 1])
    p_d, lam, gate = 0.9, 1e-3, 4.6052
    result = PhdUpdater(noise, p_d, lam, gate).update(pred, ue, detections)

    expected_w, expected_m, gated = [], [], np.zeros(len(detections), bool)
    num = np.zeros((len(pred), len(detections)))
    posts = {}
    for i in range(len(pred)):
        (h,), (H,) = RangeBearingModel.predict(pred.means[i][None], ue)
        S = H @ pred.covs[i] @ H.T + noise
        K = pred.covs[i] @ H.T @ np.linalg.inv(S)
        for j, z in enumerate(detections):
            nu = z - h
            nu[1] = (nu[1] + np.pi) % (2 * np.pi) - np.pi
            d2 = nu @ np.linalg.solve(S, nu)
            if d2 <= gate:
                q = np.exp(-0.5 * d2) / (2 * np.pi * np.sqrt(np.linalg.det(S)))
                num[i, j] = p_d * pred.weights[i] * q
                posts[i, j] = pred.means[i] + K @ nu
                gated[j] = True
    for i, j in sorted(posts, key=lambda ij: (ij[0], ij[1])):
        expected_w.append(num[i, j] / (lam + num[:, j].sum()))
        expected_m.append(posts[i, j])
    n = len(pred)
    np.testing.assert_allclose(result.posterior.weights[:n], (1 - p_d) * pred.weights)
    np.testing.assert_allclose(result.posterior.weights[n:], expected_w, rtol=1e-12)
    np.testing.assert_allclose(result.posterior.means[n:], expected_m, rtol=1e-12)
    np.testing.assert_array_equal(result.gated, gated)
    assert gated.sum() >= 4, "the test data should gate most detections"


def test_gating_uses_the_inverse_innovation_covariance() -> None:
    """A detection 1.9 sigma away in range is inside the 90 % gate, one 2.5 sigma away is not
    (it would be the other way round with S in place of S^-1 for small S)."""
    noise = np.diag([0.01, 0.0001])
    means, covs = np.array([[3.0, 0.0]]), np.eye(2)[None] * 1e-8
    terms = component_terms(means, covs, np.zeros(2), noise)
    pairs = pair_likelihoods(terms, np.array([[3.19, 0.0], [3.25, 0.0]]), 4.6052)
    np.testing.assert_allclose(pairs.mahalanobis2[0], [1.9**2, 2.5**2], rtol=1e-5)
    np.testing.assert_array_equal(pairs.in_gate[0], [True, False])


def test_angle_innovation_is_wrapped_across_the_cut() -> None:
    noise = np.diag([0.1, 0.01])
    means, covs = np.array([[-3.0, 0.001]]), np.eye(2)[None] * 1e-4  # azimuth just below pi
    terms = component_terms(means, covs, np.zeros(2), noise)
    pairs = pair_likelihoods(terms, np.array([[3.0, -np.pi + 0.01]]), 4.6052)
    assert abs(pairs.innovation[0, 0, 1]) < 0.02
    assert pairs.in_gate[0, 0]


def test_merge_combines_same_type_only_and_keeps_heaviest_lineage() -> None:
    cov = np.eye(2) * 0.01
    mixture = GaussianMixture(
        weights=np.array([0.2, 0.7, 0.5, 0.3]),
        means=np.array([[0.0, 0.0], [0.05, 0.0], [0.02, 0.0], [5.0, 5.0]]),
        covs=np.stack([cov] * 4),
        types=np.array([1, 1, 0, 1], dtype=np.int8),
        birth_ids=np.array([3, 9, 4, 5]),
    )
    merged = MixtureReducer(1e-3, 4.0, 50).merge(mixture)
    assert len(merged) == 3
    head = np.flatnonzero(merged.birth_ids == 9)[0]
    assert merged.weights[head] == pytest.approx(0.9)
    np.testing.assert_allclose(merged.means[head], [(0.2 * 0 + 0.7 * 0.05) / 0.9, 0.0])
    spread = np.array([0.0, 0.05]) - merged.means[head][0]
    expected_var = 0.01 + (0.2 * spread[0] ** 2 + 0.7 * spread[1] ** 2) / 0.9
    assert merged.covs[head][0, 0] == pytest.approx(expected_var)
    assert set(merged.types.tolist()) == {0, 1}
    assert np.isclose(merged.weights.sum(), mixture.weights.sum())


def test_prune_and_cap() -> None:
    rng = np.random.default_rng(3)
    mixture = _random_mixture(rng, 80)
    mixture.weights[:10] = 1e-4
    reducer = MixtureReducer(1e-3, 1e-9, 50)
    pruned = reducer.prune(mixture)
    assert len(pruned) == 70
    capped = reducer.cap(pruned)
    assert len(capped) == 50
    assert capped.weights.min() >= np.sort(pruned.weights)[-50]


def _walk(filter_: EKPHDFilter, track: np.ndarray, truth_fn, rng, noise=(0.01, 0.001)):
    history = []
    for k, ue in enumerate(track):
        z = truth_fn(ue)
        z = z + rng.normal(size=z.shape) * np.sqrt(noise)
        result = filter_.step(ue, z)
        history.append(extract_landmarks(k, ue, result.posterior))
    return history


def _range_bearing(points: np.ndarray, ue: np.ndarray) -> np.ndarray:
    d = points - ue
    return np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0])], axis=1)


def test_single_static_scatterer_converges() -> None:
    rng = np.random.default_rng(4)
    scatterer = np.array([[4.0, 3.0]])
    track = np.stack([np.linspace(0, 8, 81), np.zeros(81)], axis=1)
    history = _walk(EKPHDFilter(), track, lambda ue: _range_bearing(scatterer, ue), rng)
    last = history[-1]
    best = int(np.argmax(last.weights))
    assert last.types[best] == LandmarkType.SCATTERER
    assert np.linalg.norm(last.xy[best] - scatterer[0]) < 0.05
    estimate = postprocess(history)
    assert len(estimate.landmarks) == 1
    assert estimate.landmarks[0].type == LandmarkType.SCATTERER


def test_wall_tracked_and_classified_as_reflector_while_walking_along_it() -> None:
    rng = np.random.default_rng(5)
    track = np.stack([np.linspace(0, 10, 101), np.full(101, 1.5)], axis=1)

    def wall_detection(ue: np.ndarray) -> np.ndarray:  # the wall is y = 0
        return _range_bearing(np.array([[ue[0], 0.0]]), ue)

    history = _walk(EKPHDFilter(), track, wall_detection, rng)
    estimate = postprocess(history)
    assert [lm.type for lm in estimate.landmarks] == [LandmarkType.REFLECTOR]
    wall = estimate.walls[0]
    assert abs(wall[1]) < 0.05 and abs(wall[3]) < 0.05
    assert min(wall[0], wall[2]) < 0.6 and max(wall[0], wall[2]) > 9.5
    lm = estimate.landmarks[0]
    errors = np.linalg.norm(lm.xy - np.stack([lm.ue_xy[:, 0], np.zeros(len(lm.xy))], 1), axis=1)
    assert np.sqrt(np.mean(errors[10:] ** 2)) < 0.05


def test_perpendicular_approach_tracks_the_wall_point() -> None:
    """Walking straight at a wall: the incidence point does not move, both hypotheses fit; the
    filter must still localise it."""
    rng = np.random.default_rng(6)
    track = np.stack([np.zeros(40), np.linspace(0, 3.9, 40)], axis=1)
    point = np.array([[0.0, 6.0]])
    history = _walk(EKPHDFilter(), track, lambda ue: _range_bearing(point, ue), rng)
    estimate = postprocess(history)
    assert len(estimate.landmarks) == 1
    assert np.linalg.norm(estimate.landmarks[0].xy[-1] - point[0]) < 0.05
    # the data cannot tell a head-on wall from a point; the tuned rules call it a wall
    tuned = postprocess(history, PhdConfig.tuned())
    assert tuned.landmarks[0].type == LandmarkType.REFLECTOR
    np.testing.assert_allclose(tuned.walls[0][[1, 3]], [6.0, 6.0], atol=0.05)


def test_step_accepts_empty_detections_and_decays_weights() -> None:
    f = EKPHDFilter(PhdConfig(prune_threshold=1e-6))
    f.step(np.zeros(2), np.array([[2.0, 0.5]]))
    assert len(f.state.mixture) == 2
    result = f.step(np.array([0.1, 0.0]), np.zeros((0, 2)))
    np.testing.assert_allclose(result.posterior.weights, [1e-3 * 0.9 * 0.1] * 2)
    assert len(result.births) == 0
    pruned = EKPHDFilter()  # the paper's pruning threshold drops both after one miss
    pruned.step(np.zeros(2), np.array([[2.0, 0.5]]))
    assert len(pruned.step(np.array([0.1, 0.0]), np.zeros((0, 2))).posterior) == 0


def test_gated_stepper_waits_for_its_gate_then_steps_like_numpy() -> None:
    gate = threading.Event()
    held = GatedStepper(PhdConfig(), gate=gate, timeout_s=0.05)
    ue_xy, detections = np.array([[1.0, 2.0]]), [np.array([[2.0, 0.5], [3.0, -1.0]])]
    with pytest.raises(TimeoutError, match="gate"):
        held.step([FilterState()], ue_xy, detections)
    gate.set()
    got = held.step([FilterState()], ue_xy, detections)[0]
    want = NumpyBatchStepper(PhdConfig()).step([FilterState()], ue_xy, detections)[0]
    np.testing.assert_array_equal(got.births.means, want.births.means)
    np.testing.assert_array_equal(got.gated, want.gated)


def test_config_rejects_bad_values_naming_the_field() -> None:
    with pytest.raises(ValueError, match="detection_probability"):
        PhdConfig(detection_probability=1.5)
    with pytest.raises(ValueError, match="measurement_cov"):
        PhdConfig(measurement_cov=np.diag([0.1, -1.0]))
    with pytest.raises(ValueError, match="max_components"):
        PhdConfig(max_components=0)
    with pytest.raises(ValueError, match="reflector_jacobian"):
        PhdConfig(reflector_jacobian="approx")
