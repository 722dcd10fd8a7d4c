"""Tests of radarmap.metrics: GOSPA (hand cases, metric properties, brute force), RMSE, CIs."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from radarmap.metrics import GospaResult, MeanCI, gospa, mean_ci, mean_ci_per_step, rmse_m

# --------------------------------------------------------------------------------------------
# helpers


def _check_decomposition(r: GospaResult, p: float) -> None:
    assert r.distance >= 0.0
    assert r.localisation >= 0.0 and r.missed >= 0.0 and r.false >= 0.0
    assert math.isclose(
        r.distance**p, r.localisation + r.missed + r.false, rel_tol=1e-9, abs_tol=1e-12
    )


def _brute_alpha2(X: np.ndarray, Y: np.ndarray, c: float, p: float) -> float:
    """Assignment form: min over all partial assignments, plain distances, c^p/2 per miss."""
    m, n = len(X), len(Y)
    best = math.inf
    for k in range(min(m, n) + 1):
        for rows in itertools.combinations(range(m), k):
            for cols in itertools.permutations(range(n), k):
                loc = sum(
                    float(np.linalg.norm(X[i] - Y[j])) ** p for i, j in zip(rows, cols, strict=True)
                )
                best = min(best, loc + c**p / 2.0 * (m + n - 2 * k))
    return best ** (1.0 / p)


def _brute_general(X: np.ndarray, Y: np.ndarray, c: float, p: float, alpha: float) -> float:
    """General form: min over injections of the smaller set, cut-off distances."""
    if len(X) > len(Y):
        X, Y = Y, X
    m, n = len(X), len(Y)
    best = math.inf
    for perm in itertools.permutations(range(n), m):
        loc = sum(min(float(np.linalg.norm(X[i] - Y[j])), c) ** p for i, j in enumerate(perm))
        best = min(best, loc)
    return (best + c**p / alpha * (n - m)) ** (1.0 / p)


def _greedy_alpha2(X: np.ndarray, Y: np.ndarray, c: float, p: float) -> float:
    """Global nearest-pair-first greedy matching (not optimal in general)."""
    d = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=-1)
    used_r: set[int] = set()
    used_c: set[int] = set()
    loc = 0.0
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(flat, d.shape)
        if i in used_r or j in used_c or d[i, j] >= c:
            continue
        used_r.add(int(i))
        used_c.add(int(j))
        loc += d[i, j] ** p
    k = len(used_r)
    return (loc + c**p / 2 * (len(X) + len(Y) - 2 * k)) ** (1 / p)


coord = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False, allow_infinity=False)


def point_sets(max_size: int = 6) -> st.SearchStrategy[np.ndarray]:
    return st.lists(st.tuples(coord, coord), min_size=0, max_size=max_size).map(
        lambda pts: np.array(pts, dtype=float).reshape(-1, 2)
    )


cs = st.sampled_from([0.5, 1.0, 2.0])
ps = st.sampled_from([1.0, 2.0, 3.0])
alphas = st.sampled_from([1.0, 2.0])

# --------------------------------------------------------------------------------------------
# hand-made cases


@pytest.mark.parametrize("empty", [[], np.zeros((0,)), np.zeros((0, 2))])
def test_both_empty_is_zero(empty):
    r = gospa(empty, empty)
    assert r.distance == 0.0
    assert r.localisation == r.missed == r.false == 0.0
    assert r.assignments.shape == (0, 2)
    assert r.errors_m.shape == (0,)
    assert math.isnan(rmse_m(r))


@pytest.mark.parametrize("c,p", [(1.0, 2.0), (2.0, 2.0), (1.5, 1.0), (0.5, 3.0)])
def test_all_missed(c, p):
    truth = [[0.0, 0.0], [3.0, 1.0], [-2.0, 5.0]]
    r = gospa(truth, [], c=c, p=p)
    assert math.isclose(r.distance, (3 * c**p / 2) ** (1 / p))
    assert math.isclose(r.missed, 3 * c**p / 2)
    assert r.false == 0.0 and r.localisation == 0.0
    assert r.assignments.shape == (0, 2)


def test_all_false():
    est = [[0.0, 0.0], [1.0, 1.0]]
    r = gospa(np.zeros((0, 2)), est, c=2.0)
    assert math.isclose(r.distance, math.sqrt(2 * 4.0 / 2))
    assert math.isclose(r.false, 4.0)
    assert r.missed == 0.0
    # alpha = 1: c^p / alpha per false estimate
    r1 = gospa([], est, c=2.0, alpha=1.0)
    assert math.isclose(r1.false, 8.0)
    assert math.isclose(r1.distance, math.sqrt(8.0))


def test_single_pair_at_0_3():
    r = gospa([[1.0, 2.0]], [[1.0, 2.3]])
    assert math.isclose(r.distance, 0.3)
    assert math.isclose(r.localisation, 0.09)
    assert r.missed == 0.0 and r.false == 0.0
    np.testing.assert_array_equal(r.assignments, [[0, 0]])
    assert r.assignments.dtype.kind == "i"
    np.testing.assert_allclose(r.errors_m, [0.3])
    assert math.isclose(rmse_m(r), 0.3)


def test_pair_farther_than_c_is_missed_plus_false():
    r = gospa([[0.0, 0.0]], [[1.5, 0.0]], c=1.0)
    assert r.assignments.shape == (0, 2)
    assert r.errors_m.size == 0
    assert r.localisation == 0.0
    assert math.isclose(r.missed, 0.5) and math.isclose(r.false, 0.5)
    assert math.isclose(r.distance, 1.0)
    assert math.isnan(rmse_m(r))


def test_cut_off_c():
    truth, est = [[0.0, 0.0]], [[1.5, 0.0]]
    # with c = 2 the same pair is assigned and the distance is the Euclidean one
    r2 = gospa(truth, est, c=2.0)
    assert math.isclose(r2.distance, 1.5)
    np.testing.assert_array_equal(r2.assignments, [[0, 0]])
    # distance exactly c: not an assignment, same cost
    r_eq = gospa([[0.0, 0.0]], [[1.0, 0.0]], c=1.0)
    assert r_eq.assignments.shape == (0, 2)
    assert math.isclose(r_eq.distance, 1.0)
    # far points never cost more than c each
    r_far = gospa([[0.0, 0.0]], [[1e6, 0.0]], c=1.0)
    assert math.isclose(r_far.distance, 1.0)
    # alpha = 1: the cut pair costs c^p, still split half to missed and half to false
    r_a1 = gospa(truth, est, c=1.0, alpha=1.0)
    assert math.isclose(r_a1.distance, 1.0)
    assert math.isclose(r_a1.missed, 0.5) and math.isclose(r_a1.false, 0.5)


def test_three_truths_two_estimates_by_hand():
    truth = [[0.0, 0.0], [0.5, 0.0], [3.0, 3.0]]
    est = [[0.6, 0.1], [0.2, 0.0]]
    # optimal: truth 0 <-> est 1 (0.2), truth 1 <-> est 0 (sqrt(0.02)); truth 2 missed
    # d^2 = 0.04 + 0.02 + 1/2 = 0.56
    r = gospa(truth, est)
    assert math.isclose(r.distance, math.sqrt(0.56))
    assert math.isclose(r.localisation, 0.06)
    assert math.isclose(r.missed, 0.5)
    assert r.false == 0.0
    np.testing.assert_array_equal(r.assignments, [[0, 1], [1, 0]])
    np.testing.assert_allclose(r.errors_m, [0.2, math.sqrt(0.02)])
    assert math.isclose(rmse_m(r), math.sqrt(0.03))
    # swapped arguments: same distance, missed <-> false
    rs = gospa(est, truth)
    assert math.isclose(rs.distance, r.distance)
    assert math.isclose(rs.false, 0.5) and rs.missed == 0.0
    np.testing.assert_array_equal(rs.assignments, [[0, 1], [1, 0]])
    # alpha = 1: the unmatched truth costs c^p / 1
    r1 = gospa(truth, est, alpha=1.0)
    assert math.isclose(r1.distance, math.sqrt(1.06))
    assert math.isclose(r1.missed, 1.0)


def test_greedy_is_not_optimal():
    X = np.array([[0.0, 0.0], [1.0, 0.0]])
    Y = np.array([[0.55, 0.0], [1.9, 0.0]])
    # greedy pairs x1-y0 (0.45) first, then x0-y1 is 1.9 > c: 0.2025 + 1 = 1.2025
    # optimal pairs x0-y0 (0.55) and x1-y1 (0.9): 0.3025 + 0.81 = 1.1125
    greedy = _greedy_alpha2(X, Y, 1.0, 2.0)
    assert math.isclose(greedy, math.sqrt(1.2025))
    r = gospa(X, Y)
    assert math.isclose(r.distance, math.sqrt(1.1125))
    assert r.distance < greedy - 1e-3
    np.testing.assert_array_equal(r.assignments, [[0, 0], [1, 1]])
    np.testing.assert_allclose(r.errors_m, [0.55, 0.9])


def test_one_truth_two_estimates_alpha1():
    r = gospa([[0.0, 0.0]], [[0.3, 0.0], [5.0, 5.0]], alpha=1.0)
    assert math.isclose(r.distance, math.sqrt(0.09 + 1.0))
    assert math.isclose(r.localisation, 0.09)
    assert math.isclose(r.false, 1.0)


def test_default_parameters_match_paper():
    # c = 1 m, p = 2, alpha = 2
    r = gospa([[0.0, 0.0], [5.0, 0.0]], [[0.0, 0.4]])
    assert math.isclose(r.distance, math.sqrt(0.16 + 0.5))


# --------------------------------------------------------------------------------------------
# metric properties


@settings(max_examples=200, deadline=None)
@given(X=point_sets(), c=cs, p=ps, alpha=alphas)
def test_identity(X, c, p, alpha):
    r = gospa(X, X, c=c, p=p, alpha=alpha)
    assert r.distance == pytest.approx(0.0, abs=1e-12)
    assert len(r.assignments) == len(X)


@settings(max_examples=200, deadline=None)
@given(X=point_sets(), Y=point_sets(), c=cs, p=ps, alpha=alphas)
def test_symmetry_and_decomposition(X, Y, c, p, alpha):
    a = gospa(X, Y, c=c, p=p, alpha=alpha)
    b = gospa(Y, X, c=c, p=p, alpha=alpha)
    assert math.isclose(a.distance, b.distance, rel_tol=1e-9, abs_tol=1e-12)
    assert math.isclose(a.missed, b.false, rel_tol=1e-9, abs_tol=1e-12)
    _check_decomposition(a, p)
    _check_decomposition(b, p)
    # assignments are valid, disjoint, strictly closer than c, with matching errors
    A = a.assignments
    assert A.shape == (len(a.errors_m), 2)
    assert len(set(A[:, 0].tolist())) == len(A) and len(set(A[:, 1].tolist())) == len(A)
    if len(A):
        np.testing.assert_allclose(a.errors_m, np.linalg.norm(X[A[:, 0]] - Y[A[:, 1]], axis=1))
        assert np.all(a.errors_m < c)
        assert math.isclose(a.localisation, float(np.sum(a.errors_m**p)), rel_tol=1e-9)
    if alpha == 2.0:
        assert math.isclose(a.missed, c**p / 2 * (len(X) - len(A)), rel_tol=1e-9, abs_tol=1e-12)
        assert math.isclose(a.false, c**p / 2 * (len(Y) - len(A)), rel_tol=1e-9, abs_tol=1e-12)
    # bounded by every pair cut off at c plus the cardinality mismatch
    worst = c**p * min(len(X), len(Y)) + c**p / alpha * abs(len(X) - len(Y))
    assert a.distance <= worst ** (1 / p) + 1e-9


@settings(max_examples=200, deadline=None)
@given(X=point_sets(), Y=point_sets(), Z=point_sets(), c=cs, p=ps, alpha=alphas)
def test_triangle_inequality(X, Y, Z, c, p, alpha):
    dxz = gospa(X, Z, c=c, p=p, alpha=alpha).distance
    dxy = gospa(X, Y, c=c, p=p, alpha=alpha).distance
    dyz = gospa(Y, Z, c=c, p=p, alpha=alpha).distance
    assert dxz <= dxy + dyz + 1e-9


@settings(max_examples=200, deadline=None)
@given(X=point_sets(4), Y=point_sets(4), c=cs, p=ps)
def test_brute_force_alpha2(X, Y, c, p):
    r = gospa(X, Y, c=c, p=p, alpha=2.0)
    expected = _brute_alpha2(X, Y, c, p)
    assert math.isclose(r.distance, expected, rel_tol=1e-9, abs_tol=1e-12)
    # the general (injection, cut-off) form agrees with the assignment form at alpha = 2
    assert math.isclose(_brute_general(X, Y, c, p, 2.0), expected, rel_tol=1e-9, abs_tol=1e-12)
    # and the optimum is never worse than the greedy matching
    if len(X) and len(Y):
        assert r.distance <= _greedy_alpha2(X, Y, c, p) + 1e-9


@settings(max_examples=200, deadline=None)
@given(X=point_sets(4), Y=point_sets(4), c=cs, p=ps)
def test_brute_force_alpha1(X, Y, c, p):
    r = gospa(X, Y, c=c, p=p, alpha=1.0)
    expected = _brute_general(X, Y, c, p, 1.0)
    assert math.isclose(r.distance, expected, rel_tol=1e-9, abs_tol=1e-12)
    _check_decomposition(r, p)


def test_translation_invariance():
    rng = np.random.default_rng(3)
    X, Y = rng.uniform(-2, 2, (5, 2)), rng.uniform(-2, 2, (4, 2))
    shift = np.array([100.0, -37.0])
    assert math.isclose(gospa(X, Y).distance, gospa(X + shift, Y + shift).distance, rel_tol=1e-9)


# --------------------------------------------------------------------------------------------
# rmse and confidence intervals


def test_rmse_over_assigned_pairs_only():
    truth = [[0.0, 0.0], [2.0, 0.0], [10.0, 0.0]]
    est = [[0.3, 0.0], [2.0, 0.4], [20.0, 0.0]]  # last pair is beyond c: not in the RMSE
    r = gospa(truth, est)
    assert len(r.assignments) == 2
    assert math.isclose(rmse_m(r), math.sqrt((0.09 + 0.16) / 2))


def test_mean_ci_matches_scipy():
    x = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    ci = mean_ci(x)
    assert isinstance(ci, MeanCI)
    lo, hi = stats.t.interval(0.95, df=4, loc=x.mean(), scale=stats.sem(x))
    assert ci.n == 5
    assert math.isclose(ci.mean, 4.0)
    assert math.isclose(ci.low, lo, rel_tol=1e-12)
    assert math.isclose(ci.high, hi, rel_tol=1e-12)
    ci90 = mean_ci(x, level=0.9)
    lo90, hi90 = stats.t.interval(0.9, df=4, loc=x.mean(), scale=stats.sem(x))
    assert math.isclose(ci90.low, lo90) and math.isclose(ci90.high, hi90)
    assert ci.low < ci90.low < ci90.high < ci.high


def test_mean_ci_ignores_nan():
    x = np.array([1.0, np.nan, 2.0, 3.0, np.nan, 4.0, 10.0])
    ci = mean_ci(x)
    ref = mean_ci([1.0, 2.0, 3.0, 4.0, 10.0])
    assert ci.n == 5
    assert math.isclose(ci.mean, ref.mean) and math.isclose(ci.low, ref.low)
    assert math.isclose(ci.high, ref.high)


def test_mean_ci_small_samples():
    one = mean_ci([np.nan, 2.5])
    assert one == MeanCI(mean=2.5, low=2.5, high=2.5, n=1)
    none = mean_ci([np.nan, np.nan])
    assert none.n == 0
    assert math.isnan(none.mean) and math.isnan(none.low) and math.isnan(none.high)
    empty = mean_ci([])
    assert empty.n == 0 and math.isnan(empty.mean)


def test_mean_ci_per_step():
    rng = np.random.default_rng(0)
    values = rng.normal(1.0, 0.2, size=(8, 5))
    values[2, 0] = np.nan
    values[:, 3] = np.nan  # step with no data
    values[1:, 4] = np.nan  # step with a single run
    mean, low, high = mean_ci_per_step(values)
    assert mean.shape == low.shape == high.shape == (5,)
    for j in (0, 1, 2):
        ci = mean_ci(values[:, j])
        assert math.isclose(mean[j], ci.mean) and math.isclose(low[j], ci.low)
        assert math.isclose(high[j], ci.high)
        assert low[j] < mean[j] < high[j]
    assert np.isnan(mean[3]) and np.isnan(low[3]) and np.isnan(high[3])
    assert mean[4] == low[4] == high[4] == values[0, 4]
    # a different level changes the interval width
    _, low80, high80 = mean_ci_per_step(values, level=0.8)
    assert np.all((high80 - low80)[:3] < (high - low)[:3])


def test_mean_ci_per_step_requires_2d():
    with pytest.raises(ValueError, match="values must have shape"):
        mean_ci_per_step([1.0, 2.0, 3.0])


@pytest.mark.parametrize("level", [0.0, 1.0, -0.5, 1.5])
def test_mean_ci_bad_level(level):
    with pytest.raises(ValueError, match="level must be in"):
        mean_ci([1.0, 2.0], level=level)
    with pytest.raises(ValueError, match="level must be in"):
        mean_ci_per_step([[1.0], [2.0]], level=level)


# --------------------------------------------------------------------------------------------
# input validation


@pytest.mark.parametrize(
    "bad", [[1.0, 2.0], np.zeros((3, 3)), np.zeros((2, 2, 2)), [[1.0, 2.0, 3.0]], [[]]]
)
def test_bad_shape(bad):
    with pytest.raises(ValueError, match=r"truth must have shape \(k, 2\)"):
        gospa(bad, [[0.0, 0.0]])
    with pytest.raises(ValueError, match=r"estimates must have shape \(k, 2\)"):
        gospa([[0.0, 0.0]], bad)


def test_non_numeric():
    with pytest.raises(ValueError, match="truth"):
        gospa([["a", "b"]], [])


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates(value):
    with pytest.raises(ValueError, match="truth must contain only finite"):
        gospa([[0.0, value]], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="estimates must contain only finite"):
        gospa([[0.0, 0.0]], [[value, 1.0]])


@pytest.mark.parametrize("c", [0.0, -1.0, np.inf, np.nan])
def test_bad_c(c):
    with pytest.raises(ValueError, match="c must be > 0"):
        gospa([[0.0, 0.0]], [[0.0, 0.0]], c=c)


@pytest.mark.parametrize("p", [0.5, 0.0, -2.0, np.inf, np.nan])
def test_bad_p(p):
    with pytest.raises(ValueError, match="p must be >= 1"):
        gospa([[0.0, 0.0]], [[0.0, 0.0]], p=p)


@pytest.mark.parametrize("alpha", [0.0, -1.0, 2.5, np.nan])
def test_bad_alpha(alpha):
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 2\]"):
        gospa([[0.0, 0.0]], [[0.0, 0.0]], alpha=alpha)


def test_result_is_frozen():
    r = gospa([[0.0, 0.0]], [[0.1, 0.0]])
    with pytest.raises(AttributeError):
        r.distance = 5.0  # type: ignore[misc]
