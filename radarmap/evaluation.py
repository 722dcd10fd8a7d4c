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
    walls_as_scatterers: int  # scatterer landmarks whose samples lie nearest to a true wall
    scatterers_as_walls: int  # reflector landmarks whose samples lie nearest to a scatterer


def _distance_to_truth(points: np.ndarray, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point (n, 2) to the nearest true wall and to the nearest scatterer."""
    to_wall = np.full(len(points), np.inf)
    for wall in scenario.walls:
        to_wall = np.minimum(to_wall, point_segment_distance(points, wall[:2], wall[2:]))
    to_scatterer = np.full(len(points), np.inf)
    if len(scenario.scatterers):
        diff = points[:, None, :] - scenario.scatterers[None, :, :]
        to_scatterer = np.linalg.norm(diff, axis=2).min(axis=1)
    return to_wall, to_scatterer


def map_quality(estimate: MapEstimate, scenario: Scenario) -> MapQuality:
    """Ghosts and misclassifications of a post-processed map.

    A landmark is classified by where its per-step estimates lie: nearer to a true scatterer
    than to any wall (by more than 5 cm, since corner scatterers sit on wall ends) means a
    scatterer, otherwise a wall.
    """
    ghosts = walls_as_scatterers = scatterers_as_walls = 0
    for lm in estimate.landmarks:
        to_wall, to_scatterer = _distance_to_truth(lm.xy, scenario)
        nearest = np.minimum(to_wall, to_scatterer)
        if np.median(nearest) > GHOST_DISTANCE_M:
            ghosts += 1
            continue
        is_scatterer = np.median(to_scatterer) + 0.05 < np.median(to_wall)
        if lm.type == LandmarkType.SCATTERER and not is_scatterer:
            walls_as_scatterers += 1
        elif lm.type == LandmarkType.REFLECTOR and is_scatterer:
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
