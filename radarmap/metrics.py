"""Map accuracy metrics: GOSPA, RMSE over assigned pairs, and Monte Carlo confidence intervals.

GOSPA is the generalised optimal sub-pattern assignment metric of

    A. S. Rahmathullah, A. F. Garcia-Fernandez, L. Svensson, "Generalized optimal sub-pattern
    assignment metric", 20th International Conference on Information Fusion (FUSION), 2017.

For a truth set X = {x_1, ..., x_m} and an estimate set Y = {y_1, ..., y_n} of points in the
plane, a cut-off c > 0, an order 1 <= p < inf and 0 < alpha <= 2, write
d^(c)(x, y) = min(||x - y||, c). If m <= n,

    d_p^(c,alpha)(X, Y)^p = min_pi sum_{i=1}^{m} d^(c)(x_i, y_pi(i))^p + c^p / alpha * (n - m)

where pi ranges over the injections of {1..m} into {1..n}; if m > n, swap the roles of X and
Y. For alpha = 2 (the paper's choice, and the default here) this equals the assignment form

    d_p^(c,2)(X, Y) = ( min_gamma [ sum_{(i,j) in gamma} d(x_i, y_j)^p
                                    + c^p / 2 * (|X| - |gamma| + |Y| - |gamma|) ] )^(1/p)

where gamma ranges over the partial assignments (sets of disjoint (truth, estimate) pairs)
and d is the plain Euclidean distance: each missed truth and each false estimate costs
c^p / 2, and a pair is worth assigning only if d(x, y) < c.

The decomposition reported in :class:`GospaResult` is made of **p-th power contributions**:
``distance ** p == localisation + missed + false``. The metric is computed with the Hungarian
algorithm (``scipy.optimize.linear_sum_assignment``) on the cost matrix min(d, c)^p, which
solves both forms above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import linear_sum_assignment
from scipy.stats import t as student_t

__all__ = [
    "GospaResult",
    "MeanCI",
    "gospa",
    "mean_ci",
    "mean_ci_per_step",
    "rmse_m",
]


@dataclass(frozen=True)
class GospaResult:
    """GOSPA distance and its decomposition into p-th power contributions.

    Attributes:
        distance: d_p^(c,alpha)(X, Y).
        localisation: sum over the assigned pairs of d(x, y)^p (pairs with d(x, y) < c).
        missed: cost of the truths left unassigned: c^p / alpha per truth left over by the
            cardinality mismatch (m > n), plus c^p / 2 per truth of a pair cut off at c.
            For alpha = 2 this is c^p / 2 * (number of missed truths).
        false: the same for estimates: c^p / alpha per estimate left over (n > m), plus
            c^p / 2 per estimate of a pair cut off at c. For alpha = 2 this is
            c^p / 2 * (number of false estimates).
        assignments: (k, 2) int array of (truth index, estimate index) pairs with distance
            < c, sorted by truth index.
        errors_m: (k,) Euclidean distance of each assigned pair, in metres.

    ``distance ** p == localisation + missed + false`` (up to rounding) always holds.
    """

    distance: float
    localisation: float
    missed: float
    false: float
    assignments: np.ndarray
    errors_m: np.ndarray


@dataclass(frozen=True)
class MeanCI:
    """Sample mean with a two-sided Student-t confidence interval [low, high] over n values."""

    mean: float
    low: float
    high: float
    n: int


def _as_points(points: ArrayLike, name: str) -> np.ndarray:
    """Convert ``points`` to a float (k, 2) array; empty inputs give shape (0, 2)."""
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must have shape (k, 2) and numeric coordinates") from exc
    if (arr.ndim == 1 and arr.size == 0) or (arr.ndim == 2 and arr.shape in ((0, 0), (0, 2))):
        return np.zeros((0, 2), dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (k, 2), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must contain only finite coordinates (found NaN or inf)")
    return arr


def _check_scalar(value: float, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    return out


def gospa(
    truth: ArrayLike,
    estimates: ArrayLike,
    c: float = 1.0,
    p: float = 2.0,
    alpha: float = 2.0,
) -> GospaResult:
    """GOSPA distance d_p^(c,alpha) between a truth set and an estimate set of 2-D points.

    With m = |truth|, n = |estimates| and d^(c)(x, y) = min(||x - y||, c), for m <= n

        d^p = min_pi sum_{i<=m} d^(c)(x_i, y_pi(i))^p + c^p / alpha * (n - m)

    (symmetric for m > n). For alpha = 2 this equals
    min_gamma [ sum_{(i,j) in gamma} ||x_i - y_j||^p + c^p / 2 * (#missed + #false) ]
    over partial assignments gamma. Both are solved exactly by the Hungarian algorithm on the
    (m, n) cost matrix min(||x_i - y_j||, c)^p. Optimal pairs with ||x - y|| >= c are not
    reported as assignments: such a pair counts as one missed truth plus one false estimate,
    which costs c^p = c^p / 2 + c^p / 2 in either form.

    Args:
        truth: (m, 2) true points; an empty list, shape (0,) or (0, 2) is the empty set.
        estimates: (n, 2) estimated points; same conventions.
        c: cut-off distance (metres), > 0 and finite. The paper's "one meter penalty" is c = 1.
        p: order, 1 <= p < inf.
        alpha: cardinality-mismatch weight, 0 < alpha <= 2; alpha = 2 is the paper's choice.

    Returns:
        The distance and its p-th power contributions; see :class:`GospaResult`.

    Raises:
        ValueError: on a malformed point set or parameter.
    """
    X = _as_points(truth, "truth")
    Y = _as_points(estimates, "estimates")
    c = _check_scalar(c, "c")
    p = _check_scalar(p, "p")
    alpha = _check_scalar(alpha, "alpha")
    if not (np.isfinite(c) and c > 0.0):
        raise ValueError(f"c must be > 0 and finite, got {c}")
    if not (np.isfinite(p) and p >= 1.0):
        raise ValueError(f"p must be >= 1 and finite, got {p}")
    if not (0.0 < alpha <= 2.0):
        raise ValueError(f"alpha must be in (0, 2], got {alpha}")

    m, n = len(X), len(Y)
    cp = c**p
    # Cardinality mismatch: points of the larger set that no injection can cover.
    missed = cp / alpha * max(m - n, 0)
    false = cp / alpha * max(n - m, 0)
    localisation = 0.0
    assignments = np.zeros((0, 2), dtype=np.intp)
    errors = np.zeros(0, dtype=float)

    if m > 0 and n > 0:
        dist = np.sqrt(((X[:, None, :] - Y[None, :, :]) ** 2).sum(axis=-1))
        cost = np.minimum(dist, c) ** p
        rows, cols = linear_sum_assignment(cost)
        pair_dist = dist[rows, cols]
        keep = pair_dist < c
        n_cut = int(np.count_nonzero(~keep))
        assignments = np.column_stack([rows[keep], cols[keep]]).astype(np.intp)
        errors = pair_dist[keep]
        localisation = float(np.sum(errors**p))
        # A pair cut off at c costs c^p: one missed truth and one false estimate at c^p/2 each.
        missed += 0.5 * cp * n_cut
        false += 0.5 * cp * n_cut

    total = localisation + missed + false
    return GospaResult(
        distance=float(total ** (1.0 / p)),
        localisation=float(localisation),
        missed=float(missed),
        false=float(false),
        assignments=assignments,
        errors_m=errors,
    )


def rmse_m(result: GospaResult) -> float:
    """Root mean square error of the assigned pairs: sqrt(mean(errors_m^2)); NaN if none."""
    errors = np.asarray(result.errors_m, dtype=float)
    if errors.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(errors**2)))


def _check_level(level: float) -> float:
    level = _check_scalar(level, "level")
    if not (0.0 < level < 1.0):
        raise ValueError(f"level must be in (0, 1), got {level}")
    return level


def mean_ci(values: ArrayLike, level: float = 0.95) -> MeanCI:
    """Mean of ``values`` (NaN ignored) with a two-sided Student-t confidence interval.

    With the n non-NaN values, mean x_bar and sample standard deviation s (ddof = 1):
    [low, high] = x_bar -/+ t_{(1 + level)/2, n - 1} * s / sqrt(n).
    For n = 1, low = high = mean; for n = 0, mean, low and high are NaN.

    Args:
        values: any array of numbers; it is flattened.
        level: confidence level in (0, 1).
    """
    level = _check_level(level)
    arr = np.asarray(values, dtype=float).ravel()
    arr = arr[~np.isnan(arr)]
    n = int(arr.size)
    if n == 0:
        nan = float("nan")
        return MeanCI(mean=nan, low=nan, high=nan, n=0)
    mean = float(np.mean(arr))
    if n == 1:
        return MeanCI(mean=mean, low=mean, high=mean, n=1)
    half = float(student_t.ppf(0.5 * (1.0 + level), n - 1) * np.std(arr, ddof=1) / np.sqrt(n))
    return MeanCI(mean=mean, low=mean - half, high=mean + half, n=n)


def mean_ci_per_step(
    values: ArrayLike, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column :func:`mean_ci` of a (runs, steps) array that may contain NaN.

    Column j gives mean_j and mean_j -/+ t_{(1 + level)/2, n_j - 1} * s_j / sqrt(n_j) over its
    n_j non-NaN entries; n_j = 1 gives low = high = mean, n_j = 0 gives NaN.

    Returns:
        (mean, low, high), each of shape (steps,).
    """
    level = _check_level(level)
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 2:
        raise ValueError(f"values must have shape (runs, steps), got shape {arr.shape}")
    valid = ~np.isnan(arr)
    n = valid.sum(axis=0)
    filled = np.where(valid, arr, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, filled.sum(axis=0) / n, np.nan)
        dev = np.where(valid, arr - mean, 0.0)
        var = np.where(n > 1, (dev**2).sum(axis=0) / (n - 1), 0.0)
        tq = np.where(n > 1, student_t.ppf(0.5 * (1.0 + level), np.maximum(n - 1, 1)), 0.0)
        half = np.where(n > 0, tq * np.sqrt(var / np.maximum(n, 1)), np.nan)
    return mean, mean - half, mean + half
