"""Beam-sweep IQ synthesis, eq. (1)-(3) of the paper.

For beam ``b`` (the same analog beam ``f_b`` at TX and RX), symbol ``m`` and subcarrier ``n``::

    y[b, m, n] = H[b, n] x[b, m, n] + noise[b, m, n],      noise ~ CN(0, 1)
    H[b, n] = sqrt(SNR_tx) sum_l (f_b^H a(phi_R,l)) (a(phi_T,l)^H f_b) b_l e^{-j 2 pi f_n tau_l}

with ``f_n = (n - N/2) df`` the subcarrier offset from the carrier (``b_l`` already carries the
carrier phase), ``x`` unit-magnitude QPSK ``(+-1 +- j) / sqrt 2`` and ``SNR_tx`` the link budget
of :mod:`radarmap.radar.config` (noise units). ``H`` is built as a ``(B, L) @ (L, N)`` product, so
a full sweep (180 x 14 x 3168 samples) takes well under a second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from radarmap.propagation.tracer import PathSet
from radarmap.radar.array import beam_gains, beamformers
from radarmap.radar.config import RadarConfig

__all__ = ["Sweep", "channel_response", "synthesize_sweep"]

_QPSK = (np.array([1 + 1j, -1 + 1j, -1 - 1j, 1 - 1j]) / np.sqrt(2.0)).astype(np.complex64)


@dataclass(frozen=True)
class Sweep:
    """One beam sweep: received ``y`` and transmitted ``x`` symbols, ``(B, M, N)`` each."""

    y: np.ndarray
    x: np.ndarray


def channel_response(paths: PathSet, cfg: RadarConfig) -> np.ndarray:
    """The beamformed channel ``H`` ``(B, N)`` complex128 in noise units (module docstring)."""
    f = beamformers(cfg)
    g_rx = beam_gains(cfg, f, paths.aoa_az, paths.aoa_el)  # f_b^H a(phi_R)
    g_tx = np.conj(beam_gains(cfg, f, paths.aod_az, paths.aod_el))  # a(phi_T)^H f_b
    coef = g_rx * g_tx * paths.gain[None, :] * np.sqrt(10.0 ** (cfg.snr_tx_db / 10.0))
    phase = np.exp(-2j * np.pi * np.outer(paths.delay_s, cfg.subcarrier_offsets_hz))
    return coef @ phase


def synthesize_sweep(
    paths: PathSet, cfg: RadarConfig, rng: np.random.Generator, dtype: type = np.complex64
) -> Sweep:
    """Random QPSK symbols through ``H`` plus unit-variance complex Gaussian noise."""
    h = channel_response(paths, cfg).astype(dtype)
    shape = (len(h), cfg.n_symbols, cfg.n_subcarriers)
    x = _QPSK.astype(dtype)[rng.integers(0, 4, size=shape, dtype=np.uint8)]
    real = np.float32 if dtype == np.complex64 else np.float64
    noise = rng.standard_normal((*shape, 2), dtype=real).view(dtype)[..., 0]
    noise *= np.sqrt(0.5)
    y = h[:, None, :] * x
    y += noise
    return Sweep(y=y, x=x)
