"""l1-regularised least-squares range-angle estimation (after Baquero Barneto et al., arXiv
2102.11593), as an alternative to the detector's parabolic + zoom-DFT range and ML beam-pattern
angle refinement (:mod:`radarmap.radar.detection`), and the comparison of the two.

Around every detected peak (grid beam ``b_0``, refined range bin ``kappa_0``) the local patch of
the correlation output is sampled with the zoom DFT of ``Hhat``: ``2 J + 1`` beams times ``M``
fractional range bins ``kappa_0 + m dk``. With the separable model of the detector's module
docstring, a target at ``(kappa, phi)`` contributes the atom::

    d_{b,m}(kappa, phi) = A_b(phi) W(kappa_0 + m dk - kappa),   A_b(phi) = |f_b^H a(phi)|^2

with ``W(delta) = sum_n w_n e^{j 2 pi n delta / (P N)} / sum_n w_n`` the window's complex
response. Over a local grid of ``(kappa, phi)`` (default 0.1 bin ~ 1 cm by 0.25 degrees) the
patch ``y`` is decomposed by FISTA on::

    min_x  1/2 ||y - D x||^2 + lambda ||x||_1,     lambda = lam_rel * max |D^H y|

(complex soft thresholding, step ``1 / ||D||_2^2``). The support splits into clusters (8-connected
grid cells with ``|x| >= support_rel * max |x|``); each cluster carrying at least
``min_cluster_rel`` of the strongest cluster's mass gives an estimate, the ``|x|``-weighted mean
of its grid points. Estimates from neighbouring peaks that coincide are merged.

:func:`compare_estimators` runs both estimators on the same sweeps (single concrete wall echoes
at 1-10 m, and pairs of close echoes) and tabulates their errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from radarmap.geometry import wrap_angle
from radarmap.propagation.tracer import PathSet
from radarmap.radar.array import beam_gains
from radarmap.radar.correlation import correlate
from radarmap.radar.detection import Detections, Detector
from radarmap.radar.synthesis import synthesize_sweep

__all__ = ["L1Config", "compare_estimators", "l1_estimates"]


@dataclass(frozen=True)
class L1Config:
    """Grid, regularisation and clustering of :func:`l1_estimates`."""

    half_beams: int = 3
    patch_bins: float = 2.0
    patch_step_bins: float = 0.5
    grid_half_bins: float = 1.5
    grid_step_bins: float = 0.1
    grid_half_deg: float = 3.0
    grid_step_deg: float = 0.25
    lam_rel: float = 0.05
    iterations: int = 300
    support_rel: float = 0.1
    min_cluster_rel: float = 0.2


def _window_response(det: Detector, delta: np.ndarray) -> np.ndarray:
    n = np.arange(det.radar.n_subcarriers)
    e = np.exp(2j * np.pi * delta.reshape(-1)[:, None] * n / det.radar.n_fft)
    return (e @ det._w / det._wsum).reshape(delta.shape)


def _fista(d: np.ndarray, y: np.ndarray, lam_rel: float, iterations: int) -> np.ndarray:
    lip = np.linalg.norm(d, 2) ** 2
    dh = d.conj().T
    lam = lam_rel * np.max(np.abs(dh @ y))
    x = np.zeros(d.shape[1], dtype=np.complex128)
    z, t = x.copy(), 1.0
    for _ in range(iterations):
        u = z - dh @ (d @ z - y) / lip
        mag = np.abs(u)
        x_new = u * np.maximum(0.0, 1.0 - (lam / lip) / np.maximum(mag, 1e-300))
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        z = x_new + ((t - 1.0) / t_new) * (x_new - x)
        x, t = x_new, t_new
    return x


def _clusters(mag: np.ndarray, rel: float) -> list[np.ndarray]:
    """8-connected components of ``mag >= rel * max`` on a 2-D grid: lists of flat indices."""
    mask = mag >= rel * mag.max()
    label = np.full(mag.shape, -1)
    out = []
    for start in zip(*np.nonzero(mask), strict=True):
        if label[start] >= 0:
            continue
        stack, members = [start], []
        label[start] = len(out)
        while stack:
            i, j = stack.pop()
            members.append(i * mag.shape[1] + j)
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    inside = 0 <= a < mag.shape[0] and 0 <= b < mag.shape[1]
                    if inside and mask[a, b] and label[a, b] < 0:
                        label[a, b] = len(out)
                        stack.append((a, b))
        out.append(np.asarray(members))
    return out


def l1_estimates(
    det: Detector, h: np.ndarray, dets: Detections, config: L1Config | None = None
) -> np.ndarray:
    """``(E, 2)`` ``[range_m, azimuth_rad]`` l1 estimates around every detection (module doc)."""
    cfg = config or L1Config()
    radar, n_b = det.radar, len(det.beams)
    jb = np.arange(-cfg.half_beams, cfg.half_beams + 1)
    m_off = np.arange(-cfg.patch_bins, cfg.patch_bins + 1e-9, cfg.patch_step_bins)
    k_off = np.arange(-cfg.grid_half_bins, cfg.grid_half_bins + 1e-9, cfg.grid_step_bins)
    p_off = np.deg2rad(np.arange(-cfg.grid_half_deg, cfg.grid_half_deg + 1e-9, cfg.grid_step_deg))
    w = _window_response(det, m_off[:, None] - k_off[None, :])  # (M, Gk)
    out: list[np.ndarray] = []
    for (rng_m, phi0), b0 in zip(dets.z, dets.beam, strict=True):
        k0 = rng_m / radar.bin_m
        rows = (b0 + jb) % n_b
        kappa = np.broadcast_to(k0 + m_off, (len(rows), len(m_off)))
        y = det._zoom(h[rows].astype(np.complex128), kappa)
        phis = phi0 + p_off
        a = np.abs(beam_gains(radar, det.f[rows], phis)) ** 2  # (2J+1, Gp)
        d = np.einsum("bp,mk->bmpk", a, w).reshape(len(rows) * len(m_off), -1)
        x = _fista(d, y.reshape(-1), cfg.lam_rel, cfg.iterations).reshape(len(p_off), len(k_off))
        mag = np.abs(x)
        if not mag.any():
            continue
        parts = _clusters(mag, cfg.support_rel)
        mass = np.array([mag.reshape(-1)[c].sum() for c in parts])
        for c, mc in zip(parts, mass, strict=True):
            if mc < cfg.min_cluster_rel * mass.max():
                continue
            wts = mag.reshape(-1)[c]
            pi, ki = np.divmod(c, len(k_off))
            kk = k0 + np.sum(wts * k_off[ki]) / wts.sum()
            pp = phi0 + np.sum(wts * p_off[pi]) / wts.sum()
            out.append(np.array([kk * radar.bin_m, wrap_angle(pp)]))
    return _merge(np.asarray(out).reshape(-1, 2))


def _merge(z: np.ndarray, tol_m: float = 0.05, tol_rad: float = np.deg2rad(0.5)) -> np.ndarray:
    kept: list[np.ndarray] = []
    for p in z:
        if not any(
            abs(p[0] - q[0]) < tol_m and abs(wrap_angle(p[1] - q[1])) < tol_rad for q in kept
        ):
            kept.append(p)
    return np.asarray(kept).reshape(-1, 2)


def _errors(truth: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per truth path, the range and azimuth error of the nearest estimate (NaN if none)."""
    de = np.full(len(truth), np.nan)
    ae = np.full(len(truth), np.nan)
    if len(est):
        for i, (r, a) in enumerate(truth):
            cost = np.abs(est[:, 0] - r) / 0.1 + np.abs(wrap_angle(est[:, 1] - a)) / np.deg2rad(2)
            j = int(np.argmin(cost))
            de[i], ae[i] = est[j, 0] - r, wrap_angle(est[j, 1] - a)
    return de, ae


def _pathset(echoes: list[PathSet]) -> PathSet:
    return PathSet.concat(echoes)


def compare_estimators(
    detector: Detector,
    cases: dict[str, list[list[tuple[float, float]]]],
    seed: int = 0,
    backend: str = "numpy",
    l1: L1Config | None = None,
) -> list[dict]:
    """Range/azimuth RMSE of the detector's estimator and of :func:`l1_estimates` on the same
    sweeps. ``cases`` maps a name to trials, each a list of ``(range_m, azimuth_rad)`` concrete
    wall echoes. A truth path counts as resolved when an estimate lies within 0.1 m and 1 deg;
    the RMSE is over resolved paths."""
    from radarmap.radar.pipeline import wall_echo

    radar = detector.radar
    rng = np.random.default_rng(seed)
    rows = []
    for name, trials in cases.items():
        errs: dict[str, list] = {"grid+ML": [], "l1-LS": []}
        for trial in trials:
            paths = _pathset([wall_echo(r, a, radar.carrier_hz) for r, a in trial])
            sweep = synthesize_sweep(paths, radar, rng)
            h, r = correlate(sweep.y, sweep.x, radar, backend)
            dets = detector.detect(h, r)
            truth = np.asarray(trial, dtype=np.float64)
            errs["grid+ML"].append(np.column_stack(_errors(truth, dets.z)))
            z_l1 = l1_estimates(detector, h, dets, l1)
            errs["l1-LS"].append(np.column_stack(_errors(truth, z_l1)))
        for est, e in errs.items():
            e = np.vstack(e)
            ok = (np.abs(e[:, 0]) < 0.1) & (np.abs(e[:, 1]) < np.deg2rad(1.0))
            rows.append(
                {
                    "case": name,
                    "estimator": est,
                    "paths": len(e),
                    "resolved": int(ok.sum()),
                    "range_rmse_m": float(np.sqrt(np.mean(e[ok, 0] ** 2))) if ok.any() else None,
                    "azimuth_rmse_deg": float(np.rad2deg(np.sqrt(np.mean(e[ok, 1] ** 2))))
                    if ok.any()
                    else None,
                }
            )
    return rows
