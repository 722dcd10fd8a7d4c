"""The UCA, its element pattern and the analog beamformers.

Element ``k`` of the ``K``-element UCA of radius ``r`` sits at azimuth ``phi_k = 2 pi k / K``.
For a plane wave from azimuth ``phi`` and elevation ``psi`` the narrowband steering vector is::

    a_k(phi, psi) = g(psi) exp(j (2 pi r / lambda) cos(psi) cos(phi - phi_k))

with the element field pattern ``g = sqrt(G_E 10^{A_V / 10})``: omnidirectional in azimuth,
the 3GPP TR 38.901 vertical pattern ``A_V(theta) = -min(12 ((theta - 90) / 16)^2, 30) dB`` at
zenith angle ``theta = 90 - psi`` degrees, and ``G_E`` the directivity of that pattern
(``2 / int_0^pi 10^{A_V/10} sin(theta) d theta`` = 8.3 dBi for 16 degrees). The beamformer of
beam ``b`` is the normalised conjugate steering ``f_b = a(phi_b, 0) / ||a(phi_b, 0)||``; the
RX gain toward a path is ``f_b^H a(phi_R)`` and the TX gain ``a(phi_T)^H f_b`` (eq. (1)).
Beam squint is left out: the steering vectors are those of the carrier on every subcarrier.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from radarmap.radar.config import RadarConfig

__all__ = ["beam_gains", "beamformers", "element_directivity", "steering"]


def _vertical_db(cfg: RadarConfig, zenith_deg: np.ndarray) -> np.ndarray:
    x = 12.0 * ((zenith_deg - 90.0) / cfg.vertical_beamwidth_deg) ** 2
    return -np.minimum(x, cfg.vertical_sidelobe_db)


def element_directivity(cfg: RadarConfig) -> float:
    """Directivity ``G_E`` (linear) of the omni-azimuth element with the vertical pattern."""
    theta = np.linspace(0.0, np.pi, 20001)
    p = 10.0 ** (_vertical_db(cfg, np.rad2deg(theta)) / 10.0) * np.sin(theta)
    integral = np.sum((p[1:] + p[:-1]) * 0.5 * np.diff(theta))
    return float(2.0 / integral)


def steering(cfg: RadarConfig, azimuth: ArrayLike, elevation: ArrayLike = 0.0) -> np.ndarray:
    """Steering vectors ``(..., K)`` for azimuths/elevations (radians) broadcast together."""
    az = np.asarray(azimuth, dtype=np.float64)[..., None]
    el = np.asarray(elevation, dtype=np.float64)[..., None]
    phi_k = 2.0 * np.pi * np.arange(cfg.n_elements) / cfg.n_elements
    k0r = 2.0 * np.pi * cfg.array_radius_m / cfg.wavelength_m
    amp = np.sqrt(
        element_directivity(cfg) * 10.0 ** (_vertical_db(cfg, 90.0 - np.rad2deg(el)) / 10)
    )
    return amp * np.exp(1j * k0r * np.cos(el) * np.cos(az - phi_k))


def beamformers(cfg: RadarConfig, azimuth: ArrayLike | None = None) -> np.ndarray:
    """Unit-norm conjugate beamformers ``(B, K)`` (default: the sweep's beams)."""
    az = cfg.beams_rad if azimuth is None else np.asarray(azimuth, dtype=np.float64)
    a = steering(cfg, az)
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def beam_gains(cfg: RadarConfig, f: np.ndarray, azimuth: ArrayLike, elevation: ArrayLike = 0.0):
    """``f_b^H a(phi_l, psi_l)``: ``(B, L)`` gains of beams ``f`` ``(B, K)`` toward paths."""
    return np.conj(f) @ steering(cfg, azimuth, elevation).T
