"""Synthetic multi-UE inputs for the kernel tests and benchmarks (simple single-bounce geometry).

A UE walks along a corridor with two long walls and a few point scatterers; it detects each
wall at the foot of the perpendicular from itself (the specular incidence point) and each
scatterer within range, with probability P_D and Gaussian noise, plus uniform clutter.
"""

import numpy as np

from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.phd import FilterState


def _measure(points: np.ndarray, ue: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    d = points - ue
    z = np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0])], axis=1)
    return z + rng.normal(0.0, [0.1, 0.03], size=z.shape)


def corridor_walk(
    n_ues: int,
    n_steps: int,
    seed: int = 0,
    step_m: float = 0.5,
    n_scatterers: int = 4,
    clutter: int = 2,
    detection_probability: float = 0.9,
) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """Per step: (ue_xy (B, 2), detections per UE (M_b, 2)); UE b's corridor is 100 b m away."""
    rng = np.random.default_rng(seed)
    origin = np.stack([100.0 * np.arange(n_ues), np.zeros(n_ues)], axis=1)
    half_width = rng.uniform(0.8, 1.5, n_ues)
    heading = rng.uniform(-0.3, 0.3, n_ues)
    scat = origin[:, None, :] + np.stack(
        [rng.uniform(0, n_steps * step_m, (n_ues, n_scatterers)),
         rng.uniform(-1, 1, (n_ues, n_scatterers)) * half_width[:, None]], axis=2,
    )  # fmt: skip
    out = []
    for k in range(n_steps):
        ue = origin + k * step_m * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        ue = ue + np.stack([np.zeros(n_ues), 0.1 * np.sin(0.7 * k + np.arange(n_ues))], axis=1)
        dets = []
        for b in range(n_ues):
            x, y0 = ue[b, 0], origin[b, 1]
            walls = np.array([[x, y0 + half_width[b]], [x, y0 - half_width[b]]])
            points = np.concatenate([walls, scat[b]])
            keep = rng.random(len(points)) < detection_probability
            z = _measure(points[keep], ue[b], rng)
            noise = np.stack(
                [rng.uniform(0.5, 10.0, clutter), rng.uniform(-np.pi, np.pi, clutter)], axis=1
            )
            dets.append(rng.permutation(np.concatenate([z, noise])))
        out.append((ue, dets))
    return out


def with_empty_ues(
    steps: list[tuple[np.ndarray, list[np.ndarray]]],
) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """``steps`` (from :func:`corridor_walk`, >= 3 UEs) edited in place so that UE 1 never
    detects anything (so never has components) and UE 2 detects nothing at odd steps."""
    for k, (_, dets) in enumerate(steps):
        dets[1] = np.zeros((0, 2))
        if k % 2:
            dets[2] = np.zeros((0, 2))
    return steps


def dense_batch(
    n_ues: int, n_components: int, n_detections: int, seed: int = 0
) -> tuple[list[FilterState], np.ndarray, list[np.ndarray]]:
    """Filter states of n_components each near landmarks, and n_detections per UE of which
    ~80 % come from those landmarks (so a realistic fraction of pairs gates) and the rest are
    clutter. UEs are spread over a 1 km square and moved by ~0.5 m since their last step.
    """
    rng = np.random.default_rng(seed)
    ue = rng.uniform(0.0, 1000.0, (n_ues, 2))
    states, dets = [], []
    for b in range(n_ues):
        rr = rng.uniform(1.0, 15.0, n_components)
        az = rng.uniform(-np.pi, np.pi, n_components)
        land = ue[b] + np.stack([rr * np.cos(az), rr * np.sin(az)], axis=1)
        var = rng.uniform(0.02, 0.1, (n_components, 2))
        covs = np.zeros((n_components, 2, 2))
        covs[:, 0, 0], covs[:, 1, 1] = var[:, 0], var[:, 1]
        mixture = GaussianMixture(
            weights=rng.uniform(0.05, 1.0, n_components),
            means=land + rng.normal(0.0, 0.1, land.shape),
            covs=covs,
            types=(np.arange(n_components) % 2).astype(np.int8),
            birth_ids=np.arange(n_components, dtype=np.int64),
        )
        prev = ue[b] - rng.normal(0.0, 0.35, 2)
        states.append(FilterState(mixture, prev, n_components, 1))
        n_true = min(round(0.8 * n_detections), n_components)
        seen = land[rng.choice(n_components, n_true, replace=False)]
        z = _measure(seen, ue[b], rng)
        noise = np.stack(
            [rng.uniform(1.0, 15.0, n_detections - n_true),
             rng.uniform(-np.pi, np.pi, n_detections - n_true)], axis=1,
        )  # fmt: skip
        dets.append(rng.permutation(np.concatenate([z, noise])))
    return states, ue, dets
