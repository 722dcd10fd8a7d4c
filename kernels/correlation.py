"""Warp kernels of the per-beam OFDM correlation (the design card's first kernel).

Two launches per sweep, float32 (``wp.vec2f`` complex) or float64 (``wp.vec2d``):

1. ``channel_estimate`` over ``(B, N)`` threads:
   ``Hhat[b, n] = (1/M) sum_m y[b, m, n] conj(x[b, m, n]) / |x[b, m, n]|^2``
   (thread ``(b, n)`` reads ``y[b, :, n]``: consecutive threads read consecutive samples).
2. ``range_profile`` over ``(B, K / PROFILE_BINS)`` blocks of ``PROFILE_BLOCK`` threads
   (``wp.launch_tiled``), a direct DFT restricted to the ``K`` bins in range:
   ``r[b, k] = sum_n w_n Hhat[b, n] T[(n k) mod P N] / sum_n w_n`` with the twiddle table
   ``T[j] = e^{+j 2 pi j / (P N)}``; each lane sums a strided slice of the subcarriers for the
   block's ``PROFILE_BINS`` bins (exact table twiddle at the first bin, rotation by ``T[n]``
   to the next ones), the block adds the lanes with ``wp.tile_sum``.

Cost of a full sweep (B = 180, M = 14, N = 3168, K = 107): launch 1 reads ``y`` and ``x``
(2 x 63.9 MB complex64) and writes 4.6 MB; launch 2 does ``B K N`` = 61 M complex MACs on
``Hhat`` (cache resident). The numpy twin is :func:`radarmap.radar.correlation.correlate_numpy`.
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp

from radarmap.kernels.runtime import init_warp

__all__ = [
    "PROFILE_BINS",
    "PROFILE_BLOCK",
    "correlate_on_device",
    "correlate_warp",
    "correlation_kernels",
    "correlation_tables",
    "launch_correlation",
    "launch_range_profile",
]

PROFILE_BLOCK = 128
"""Threads per ``range_profile`` block."""
PROFILE_BINS = 16
"""Range bins per ``range_profile`` block (one block per beam and ``PROFILE_BINS`` bins)."""


@functools.cache
def correlation_kernels(double: bool, bins: int = PROFILE_BINS) -> tuple[wp.Kernel, wp.Kernel]:
    """The two kernels for float64 (``double``) or float32 complex ``vec2`` data, the range
    profile with ``bins`` bins per block."""
    vec = wp.vec2d if double else wp.vec2f
    real = wp.float64 if double else wp.float32

    @wp.kernel(enable_backward=False, module="unique")
    def channel_estimate(
        y: wp.array3d(dtype=vec), x: wp.array3d(dtype=vec), h: wp.array2d(dtype=vec)
    ):
        b, n = wp.tid()
        m_count = y.shape[1]
        acc_re = real(0.0)
        acc_im = real(0.0)
        for m in range(m_count):
            yv = y[b, m, n]
            xv = x[b, m, n]
            inv = real(1.0) / (xv[0] * xv[0] + xv[1] * xv[1])
            acc_re += (yv[0] * xv[0] + yv[1] * xv[1]) * inv
            acc_im += (yv[1] * xv[0] - yv[0] * xv[1]) * inv
        scale = real(1.0) / real(m_count)
        h[b, n] = vec(acc_re * scale, acc_im * scale)

    accv = wp.types.vector(length=bins, dtype=real)

    @wp.kernel(enable_backward=False, module="unique")
    def range_profile(
        h: wp.array2d(dtype=vec),
        w: wp.array1d(dtype=real),
        twiddle: wp.array1d(dtype=vec),
        inv_wsum: real,
        r: wp.array2d(dtype=vec),
    ):
        """Launch 2, one block per ``(b, bins k0 .. k0 + bins - 1)``: lane ``l`` sums the
        subcarriers ``l, l + block_dim, ...``, each loaded once for all the block's bins, with
        the twiddles ``T[n k0 mod P N] T[n]^i`` (rotation recurrence, error ``~bins * eps``);
        then one tile sum of the bin vectors per block."""
        b, g, lane = wp.tid()
        n_fft = twiddle.shape[0]
        k0 = g * bins
        acc_re = accv(real(0.0))
        acc_im = accv(real(0.0))
        for n in range(lane, h.shape[1], wp.block_dim()):
            hv = h[b, n] * w[n]
            t = twiddle[(n * k0) % n_fft]
            step = twiddle[n]
            for i in range(bins):
                acc_re[i] += hv[0] * t[0] - hv[1] * t[1]
                acc_im[i] += hv[0] * t[1] + hv[1] * t[0]
                t = vec(t[0] * step[0] - t[1] * step[1], t[0] * step[1] + t[1] * step[0])
        sum_re = wp.tile_sum(wp.tile(acc_re, preserve_type=True))[0]
        sum_im = wp.tile_sum(wp.tile(acc_im, preserve_type=True))[0]
        for i in range(lane, wp.min(bins, r.shape[1] - k0), wp.block_dim()):
            r[b, k0 + i] = vec(sum_re[i] * inv_wsum, sum_im[i] * inv_wsum)

    return channel_estimate, range_profile


def _as_vec2(a: np.ndarray, real: type, device: str) -> wp.array:
    a = np.ascontiguousarray(a)
    view = a.view(real).reshape(*a.shape, 2)
    vec = wp.vec2d if real == np.float64 else wp.vec2f
    return wp.array(view, dtype=vec, device=device, copy=device != "cpu")


def launch_range_profile(
    h: wp.array,
    r: wp.array,
    tables: tuple,
    device: str,
    bins: int = PROFILE_BINS,
    block_dim: int = PROFILE_BLOCK,
) -> None:
    """Enqueue launch 2: ``h`` ``(B, N)`` into ``r`` ``(B, K)`` with ``bins`` bins and
    ``block_dim`` threads per block."""
    _, prof_k = correlation_kernels(h.dtype == wp.vec2d, bins)
    wp.launch_tiled(
        prof_k,
        dim=(r.shape[0], -(-r.shape[1] // bins)),
        inputs=[h, *tables, r],
        block_dim=block_dim,
        device=device,
    )


def launch_correlation(
    y: wp.array, x: wp.array, h: wp.array, r: wp.array, tables: tuple, device: str
) -> None:
    """Enqueue the two launches of a sweep: ``y``, ``x`` ``(B, M, N)`` into ``h`` ``(B, N)`` and
    ``r`` ``(B, K)`` (all ``vec2`` arrays of one precision on ``device``); ``tables`` from
    :func:`correlation_tables`."""
    est_k, _ = correlation_kernels(y.dtype == wp.vec2d)
    wp.launch(est_k, dim=h.shape, inputs=[y, x, h], device=device)
    launch_range_profile(h, r, tables, device)


def correlate_on_device(
    y: np.ndarray | wp.array,
    x: np.ndarray | wp.array,
    weights: np.ndarray,
    n_fft: int,
    n_bins: int,
    device: str = "cpu",
    out: tuple[wp.array, wp.array] | None = None,
) -> tuple[wp.array, wp.array]:
    """``(Hhat (B, N), r (B, K))`` of a sweep as ``vec2`` Warp arrays left on ``device``;
    ``y``, ``x`` ``(B, M, N)`` complex64/complex128 (numpy inputs are copied to ``device``; on
    the CPU device contiguous arrays are wrapped, not copied). ``out``: preallocated
    ``(Hhat, r)`` to write into (e.g. :attr:`radarmap.kernels.detection.DeviceDetector.inputs`)."""
    init_warp()
    double = (
        np.asarray(y[:1, :1, :1]).dtype == np.complex128
        if isinstance(y, np.ndarray)
        else (y.dtype == wp.vec2d)
    )
    real = np.float64 if double else np.float32
    y_wp = y if isinstance(y, wp.array) else _as_vec2(y, real, device)
    x_wp = x if isinstance(x, wp.array) else _as_vec2(x, real, device)
    n_beams, _, n_sub = y_wp.shape
    vec = wp.vec2d if double else wp.vec2f
    if out is None:
        out = (
            wp.empty((n_beams, n_sub), dtype=vec, device=device),
            wp.empty((n_beams, n_bins), dtype=vec, device=device),
        )
    h, r = out
    tables = correlation_tables(tuple(np.asarray(weights, dtype=np.float64)), n_fft, device, double)
    launch_correlation(y_wp, x_wp, h, r, tables, device)
    return h, r


@functools.cache
def correlation_tables(weights: tuple, n_fft: int, device: str, double: bool) -> tuple:
    """The window, the twiddles ``exp(j 2 pi k / n_fft)`` and ``1 / sum w`` on ``device`` (made
    once)."""
    real = np.float64 if double else np.float32
    w = np.asarray(weights, dtype=real)
    tw = np.exp(2j * np.pi * np.arange(n_fft) / n_fft).astype(
        np.complex128 if double else np.complex64
    )
    w_wp = wp.array(w, dtype=wp.float64 if double else wp.float32, device=device)
    return w_wp, _as_vec2(tw, real, device), real(1.0 / np.sum(w))


def correlate_warp(
    y: np.ndarray | wp.array,
    x: np.ndarray | wp.array,
    weights: np.ndarray,
    n_fft: int,
    n_bins: int,
    device: str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`correlate_on_device` with the results back as numpy complex arrays."""
    h, r = correlate_on_device(y, x, weights, n_fft, n_bins, device)
    cplx = np.complex128 if h.dtype == wp.vec2d else np.complex64
    return h.numpy().view(cplx)[..., 0], r.numpy().view(cplx)[..., 0]
