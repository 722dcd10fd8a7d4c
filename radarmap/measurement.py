"""The paper's simplified single-bounce radar measurement model (Sec. IV-B).

At each UE position the radar sees

* every *visible wall* through its specular single-bounce reflection, whose true incidence
  point is the foot of the perpendicular from the UE onto the wall; the wall is visible when
  that foot lies on the wall segment (endpoints included, within 1e-9 m), its distance is
  ``> 0`` and ``<= max_range_m``, and the open segment UE -> foot crosses no other wall;
* every *visible point scatterer* within ``max_range_m`` whose line of sight crosses no wall
  (walls that end at the scatterer, within 1e-6 m, or pass through it do not hide it).

Each visible landmark is detected with probability ``P_D`` as ``z = [range, azimuth]`` of its
true point plus Gaussian noise ``N(0, Sigma)``; the range is kept positive and the azimuth
(from +x, counter-clockwise) is wrapped into ``(-pi, pi]``. Poisson clutter with mean
``clutter_rate`` per scan is then appended, uniform over range ``(0, max_range_m]`` and azimuth
``(-pi, pi]``.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from radarmap.geometry import TOL, foot_of_perpendicular, occluded, point_on_segment, wrap_angle
from radarmap.landmark import LandmarkType
from radarmap.scenario import Scenario

__all__ = [
    "CLUTTER_SOURCE",
    "Scan",
    "SingleBounceModel",
    "VisibleLandmarks",
    "simulate_scans",
]

CLUTTER_SOURCE = -1
"""``Scan.detection_source`` of a clutter detection."""

MIN_RANGE_M = 1e-6
"""Noisy ranges are clipped to at least this value."""

SCATTERER_ENDPOINT_TOL_M = 1e-6
"""A wall that ends at (or passes through) a scatterer within this distance does not hide it."""


def _frozen(a: ArrayLike, dtype: type | np.dtype) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def _as_ue(ue_xy: ArrayLike) -> np.ndarray:
    ue = np.asarray(ue_xy, dtype=np.float64)
    if ue.shape != (2,) or not np.isfinite(ue).all():
        raise ValueError(f"ue_xy: expected 2 finite numbers [x, y], got {ue_xy!r}")
    return ue


@dataclass(frozen=True, eq=False)
class VisibleLandmarks:
    """The landmarks visible from one UE position: the truth for the metrics.

    ``xy`` ``(T, 2)``: incidence points of the visible walls (in wall order), then the visible
    scatterers (in scatterer order). ``kind`` ``(T,)`` int8 :class:`LandmarkType`. ``source``
    ``(T,)``: the wall index for a reflector, ``W + scatterer index`` for a scatterer.
    """

    xy: np.ndarray
    kind: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


@dataclass(frozen=True, eq=False)
class Scan:
    """One radar scan at one UE position.

    ``detections`` ``(M, 2)``: ``[range_m, azimuth_rad]`` rows, the detected landmarks first (in
    truth order), then the clutter. ``detection_source`` ``(M,)``: the landmark's source index
    (see :class:`VisibleLandmarks`) or ``-1`` for clutter.
    """

    step: int
    ue_xy: np.ndarray
    detections: np.ndarray
    detection_source: np.ndarray
    truth: VisibleLandmarks

    def detections_xy(self) -> np.ndarray:
        """The detections converted to Cartesian points ``(M, 2)`` around the UE."""
        r, az = self.detections[:, 0], self.detections[:, 1]
        return self.ue_xy + np.column_stack((r * np.cos(az), r * np.sin(az)))


def _real(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a real number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name}: expected a finite number, got {out!r}")
    return out


@dataclass(frozen=True, eq=False)
class SingleBounceModel:
    """Single-bounce range-azimuth measurements with Gaussian noise, misses and clutter.

    ``noise_cov`` is Sigma in ``[m^2, rad^2]`` (the paper's data generation uses
    ``diag(0.01, 0.001)``), ``detection_probability`` is ``P_D`` and ``clutter_rate`` the mean
    number of clutter detections per scan. Equality compares the parameters by value.
    """

    noise_cov: np.ndarray = field(default_factory=lambda: np.diag([0.01, 0.001]))
    detection_probability: float = 1.0
    clutter_rate: float = 0.0

    def __post_init__(self) -> None:
        try:
            cov = np.array(self.noise_cov, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"noise_cov: expected a 2x2 matrix: {exc}") from None
        if cov.shape != (2, 2):
            raise ValueError(f"noise_cov: expected shape (2, 2), got {cov.shape}")
        if not np.isfinite(cov).all():
            raise ValueError("noise_cov: entries must be finite")
        if not np.allclose(cov, cov.T, rtol=1e-12, atol=1e-15):
            raise ValueError("noise_cov: must be symmetric")
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ValueError("noise_cov: must be positive definite") from None
        pd = _real(self.detection_probability, "detection_probability")
        if not 0.0 < pd <= 1.0:
            raise ValueError(f"detection_probability: must be in (0, 1], got {pd!r}")
        rate = _real(self.clutter_rate, "clutter_rate")
        if rate < 0.0:
            raise ValueError(f"clutter_rate: must be >= 0, got {rate!r}")
        object.__setattr__(self, "noise_cov", _frozen(cov, np.float64))
        object.__setattr__(self, "detection_probability", pd)
        object.__setattr__(self, "clutter_rate", rate)
        object.__setattr__(self, "_chol", _frozen(chol, np.float64))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SingleBounceModel):
            return NotImplemented
        return (
            np.array_equal(self.noise_cov, other.noise_cov)
            and self.detection_probability == other.detection_probability
            and self.clutter_rate == other.clutter_rate
        )

    def visible_landmarks(self, scenario: Scenario, ue_xy: ArrayLike) -> VisibleLandmarks:
        """The walls (incidence points) and scatterers visible from ``ue_xy``."""
        ue = _as_ue(ue_xy)
        walls = scenario.walls
        n_walls = len(walls)
        max_range = scenario.max_range_m

        # Candidates by range and foot-on-segment, then one occlusion test for all their rays.
        wall_idx = np.zeros(0, dtype=np.intp)
        all_feet = np.zeros((0, 2))
        if n_walls:
            all_feet, along = foot_of_perpendicular(ue, walls)
            length = np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1])
            dist = np.hypot(all_feet[:, 0] - ue[0], all_feet[:, 1] - ue[1])
            cand = (along >= -TOL) & (along <= length + TOL) & (dist > 0.0) & (dist <= max_range)
            wall_idx = np.flatnonzero(cand)

        sc = scenario.scatterers
        sc_idx = np.zeros(0, dtype=np.intp)
        if len(sc):
            dist = np.hypot(sc[:, 0] - ue[0], sc[:, 1] - ue[1])
            sc_idx = np.flatnonzero((dist > 0.0) & (dist <= max_range))

        n_w, n_s = wall_idx.size, sc_idx.size
        if n_walls and n_w + n_s:
            # A reflector's ray ignores its own wall; a scatterer's ray ignores the walls that
            # end at it or pass through it.
            ignore = np.zeros((n_w + n_s, n_walls), dtype=bool)
            ignore[np.arange(n_w), wall_idx] = True
            if n_s:
                ignore[n_w:] = point_on_segment(sc[sc_idx], walls, tol=SCATTERER_ENDPOINT_TOL_M)
            targets = np.concatenate((all_feet[wall_idx], sc[sc_idx]), axis=0)
            blocked = occluded(ue, targets, walls, ignore)
            wall_idx = wall_idx[~blocked[:n_w]]
            sc_idx = sc_idx[~blocked[n_w:]]
        feet = all_feet[wall_idx]

        xy = np.concatenate((feet, sc[sc_idx].reshape(-1, 2)), axis=0)
        kind = np.concatenate(
            (
                np.full(wall_idx.size, LandmarkType.REFLECTOR, dtype=np.int8),
                np.full(sc_idx.size, LandmarkType.SCATTERER, dtype=np.int8),
            )
        )
        source = np.concatenate((wall_idx, n_walls + sc_idx)).astype(np.intp)
        return VisibleLandmarks(
            xy=_frozen(xy, np.float64), kind=_frozen(kind, np.int8), source=_frozen(source, np.intp)
        )

    def scan(
        self, scenario: Scenario, ue_xy: ArrayLike, step: int, rng: np.random.Generator
    ) -> Scan:
        """One noisy scan at ``ue_xy``: detections of the visible landmarks, then clutter."""
        ue = _as_ue(ue_xy)
        truth = self.visible_landmarks(scenario, ue)

        n_true = len(truth.xy)
        if self.detection_probability < 1.0:
            detected = rng.random(n_true) < self.detection_probability
        else:
            detected = np.ones(n_true, dtype=bool)
        pts = truth.xy[detected]
        rel = pts - ue
        z = np.column_stack((np.hypot(rel[:, 0], rel[:, 1]), np.arctan2(rel[:, 1], rel[:, 0])))
        z += rng.standard_normal(z.shape) @ self._chol.T  # type: ignore[attr-defined]
        z[:, 0] = np.maximum(z[:, 0], MIN_RANGE_M)
        z[:, 1] = wrap_angle(z[:, 1])

        n_clutter = int(rng.poisson(self.clutter_rate)) if self.clutter_rate > 0.0 else 0
        if n_clutter:
            max_range = scenario.max_range_m
            # 1 - U[0, 1) lies in (0, 1]: range in (0, max_range], azimuth in (-pi, pi].
            clutter = np.column_stack(
                (
                    max_range * (1.0 - rng.random(n_clutter)),
                    np.pi - 2.0 * np.pi * rng.random(n_clutter),
                )
            )
            z = np.concatenate((z, clutter), axis=0)
        source = np.concatenate(
            (truth.source[detected], np.full(n_clutter, CLUTTER_SOURCE, dtype=np.intp))
        )
        return Scan(
            step=int(step),
            ue_xy=_frozen(ue, np.float64),
            detections=_frozen(z, np.float64),
            detection_source=_frozen(source, np.intp),
            truth=truth,
        )


def simulate_scans(
    scenario: Scenario,
    model: SingleBounceModel,
    rng: np.random.Generator,
    step_m: float | None = None,
) -> list[Scan]:
    """Scan at every UE position of ``scenario.ue_positions(step_m)``, steps numbered from 0."""
    return [model.scan(scenario, ue, k, rng) for k, ue in enumerate(scenario.ue_positions(step_m))]
