"""Per-beam OFDM correlation: channel estimate and range profile (numpy twin of the kernel).

For every beam ``b``::

    Hhat[b, n] = (1 / M) sum_m y[b, m, n] conj(x[b, m, n]) / |x[b, m, n]|^2
    r[b, k]    = sum_n w_n Hhat[b, n] e^{+j 2 pi n k / (P N)} / sum_n w_n,   k = 0..K-1

``r`` is the IDFT of the windowed estimate zero-padded ``P`` times, kept over the first ``K``
bins (range ``k c / (2 P N df)``); its phase refers to the lowest subcarrier. A point target of
amplitude ``A`` on beam boresight peaks at ``|r| = A``. :func:`correlate` runs the Warp kernel
(:mod:`radarmap.kernels.correlation`) or this numpy twin (:func:`correlate_numpy`).
"""

from __future__ import annotations

import numpy as np

from radarmap.radar.config import RadarConfig

__all__ = ["correlate", "correlate_numpy", "range_profile_numpy"]


def range_profile_numpy(h: np.ndarray, weights: np.ndarray, n_fft: int, n_bins: int) -> np.ndarray:
    """``r`` ``(B, K)`` from ``Hhat`` ``(B, N)`` by a zero-padded inverse FFT."""
    w = np.asarray(weights, dtype=h.real.dtype)
    spec = np.fft.ifft(h * w, n=n_fft, axis=-1)[:, :n_bins]
    return (spec * (n_fft / np.sum(w))).astype(h.dtype)


def correlate_numpy(
    y: np.ndarray, x: np.ndarray, weights: np.ndarray, n_fft: int, n_bins: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(Hhat (B, N), r (B, K))`` from ``y`` and ``x`` ``(B, M, N)`` (module docstring)."""
    h = np.mean(y * np.conj(x) / (x.real**2 + x.imag**2), axis=1)
    return h, range_profile_numpy(h, weights, n_fft, n_bins)


def correlate(
    y: np.ndarray, x: np.ndarray, cfg: RadarConfig, backend: str = "warp", device: str = "cpu"
) -> tuple[np.ndarray, np.ndarray]:
    """Channel estimate and range profile of a sweep with ``cfg``'s window and bins."""
    if backend == "numpy":
        return correlate_numpy(y, x, cfg.window_weights, cfg.n_fft, cfg.n_bins)
    if backend == "warp":
        from radarmap.kernels.correlation import correlate_warp

        return correlate_warp(y, x, cfg.window_weights, cfg.n_fft, cfg.n_bins, device)
    raise ValueError(f"backend: must be 'warp' or 'numpy', got {backend!r}")
