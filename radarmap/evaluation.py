"""Scoring a run against the truth: per-step GOSPA and RMSE, ghosts, misclassifications.

Per step k the truth is the set of landmarks visible from the UE (true incidence points of the
visible walls and the visible scatterers, NOTES 9), the estimate the landmarks the map shows at
k. GOSPA uses c = 1 m, p = 2, alpha = 2; the RMSE is over GOSPA's assigned pairs.
"""

from dataclasses import dataclass

import numpy as np

from radarmap.geometry import point_segment_distance
from radarmap.landmark import LandmarkType
from radarmap.mapping import MapEstimate
from radarmap.measurement import Scan
from radarmap.metrics import gospa
from radarmap.scenario import Scenario

GHOST_DISTANCE_M = 0.5  # a landmark farther than this from every true wall and scatterer


@dataclass(frozen=True)
class StepScores:
    """Per-step scores of one run; RMSE is NaN at steps with no assigned pair."""

    gospa: np.ndarray  # (K,)
    rmse_m: np.ndarray  # (K,)
    squared_errors_m2: np.ndarray  # (P,) every assigned pair's squared error, all steps

    @property
    def rmse_run_m(self) -> float:
        """RMSE pooled over every assigned pair of the run."""
        if len(self.squared_errors_m2) == 0:
            return float("nan")
        return float(np.sqrt(np.mean(self.squared_errors_m2)))


def score_steps(
    truth_xy: list[np.ndarray], estimate_xy: list[np.ndarray], cutoff_m: float = 1.0
) -> StepScores:
    """GOSPA and RMSE at every step for matching lists of truth and estimate point sets."""
    distances, rmses, errors = [], [], []
    for truth, estimate in zip(truth_xy, estimate_xy, strict=True):
        result = gospa(truth, estimate, c=cutoff_m, p=2.0, alpha=2.0)
        distances.append(result.distance)
        rmses.append(np.sqrt(np.mean(result.errors_m**2)) if len(result.errors_m) else np.nan)
        errors.append(result.errors_m**2)
    return StepScores(np.array(distances), np.array(rmses), np.concatenate([np.zeros(0), *errors]))


@dataclass(frozen=True)
class MapQuality:
    """Counts over the post-processed map's landmarks."""

    landmarks: int
    reflectors: int
    scatterers: int
    ghosts: int  # median distance to every true wall and scatterer > GHOST_DISTANCE_M
    walls_as_scatterers: int  # scatterer landmarks whose samples match true wall points
    scatterers_as_walls: int  # reflector landmarks whose samples match true scatterers


def _distance_to_scene(points: np.ndarray, scenario: Scenario) -> np.ndarray:
    """Distance of each point (n, 2) to the nearest true wall or scatterer."""
    nearest = point_segment_distance(points, scenario.walls).min(axis=1)
    if len(scenario.scatterers):
        diff = points[:, None, :] - scenario.scatterers[None, :, :]
        nearest = np.minimum(nearest, np.linalg.norm(diff, axis=2).min(axis=1))
    return nearest


def _matched_kind(lm_xy: np.ndarray, lm_steps: np.ndarray, scans: list[Scan]) -> int | None:
    """The majority kind of the true landmarks nearest to each sample (None if none)."""
    votes = np.zeros(len(LandmarkType), dtype=np.int64)
    for xy, k in zip(lm_xy, lm_steps, strict=True):
        truth = scans[k].truth
        if len(truth.xy):
            votes[truth.kind[np.argmin(np.linalg.norm(truth.xy - xy, axis=1))]] += 1
    return int(np.argmax(votes)) if votes.any() else None


def map_quality(estimate: MapEstimate, scenario: Scenario, scans: list[Scan]) -> MapQuality:
    """Ghosts and misclassifications of a post-processed map.

    A ghost lies (median over its samples) farther than GHOST_DISTANCE_M from every true wall
    and scatterer. Otherwise its true kind is the majority kind of the visible true landmark
    nearest to each of its samples; a landmark of the other type is misclassified.
    """
    ghosts = walls_as_scatterers = scatterers_as_walls = 0
    for lm in estimate.landmarks:
        if np.median(_distance_to_scene(lm.xy, scenario)) > GHOST_DISTANCE_M:
            ghosts += 1
            continue
        kind = _matched_kind(lm.xy, lm.steps, scans)
        if lm.type == LandmarkType.SCATTERER and kind == LandmarkType.REFLECTOR:
            walls_as_scatterers += 1
        elif lm.type == LandmarkType.REFLECTOR and kind == LandmarkType.SCATTERER:
            scatterers_as_walls += 1
    reflectors = sum(lm.type == LandmarkType.REFLECTOR for lm in estimate.landmarks)
    return MapQuality(
        landmarks=len(estimate.landmarks),
        reflectors=int(reflectors),
        scatterers=len(estimate.landmarks) - int(reflectors),
        ghosts=ghosts,
        walls_as_scatterers=walls_as_scatterers,
        scatterers_as_walls=scatterers_as_walls,
    )
