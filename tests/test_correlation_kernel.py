"""The Warp correlation kernel against its numpy twin on the CPU device."""

import numpy as np
import pytest
import warp as wp

from radarmap.kernels.correlation import (
    PROFILE_BINS,
    PROFILE_BLOCK,
    correlate_warp,
    correlation_tables,
    launch_range_profile,
)
from radarmap.radar.correlation import correlate_numpy

wp.config.quiet = True


@pytest.mark.parametrize(
    ("dtype", "tol"), [(np.complex64, 1e-4), (np.complex128, 1e-9)], ids=["f32", "f64"]
)
@pytest.mark.parametrize(
    ("beams", "symbols", "subcarriers", "pad", "bins"),
    [(5, 3, 64, 4, 40), (3, 14, 37, 2, 74), (2, 1, 100, 1, 100)],
)
def test_kernel_matches_numpy(dtype, tol, beams, symbols, subcarriers, pad, bins):
    rng = np.random.default_rng(beams * 1000 + subcarriers)
    shape = (beams, symbols, subcarriers)
    y = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)
    x = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)
    w = rng.uniform(0.1, 1.0, subcarriers)
    h_wp, r_wp = correlate_warp(y, x, w, pad * subcarriers, bins, "cpu")
    h_np, r_np = correlate_numpy(
        y.astype(np.complex128), x.astype(np.complex128), w, pad * subcarriers, bins
    )
    assert h_wp.dtype == dtype and r_wp.shape == (beams, bins)
    assert np.isfinite(h_wp).all() and np.isfinite(r_wp).all()
    assert np.max(np.abs(h_wp - h_np)) / np.max(np.abs(h_np)) < tol
    assert np.max(np.abs(r_wp - r_np)) / np.max(np.abs(r_np)) < tol


def test_tone_peaks_at_its_bin():
    n, pad = 128, 4
    k0 = 37
    x = np.ones((1, 2, n), dtype=np.complex64)
    y = (np.exp(-2j * np.pi * np.arange(n) * k0 / (pad * n)) * x).astype(np.complex64)
    # A delay e^{-j 2 pi n k0 / (P N)} lands at bin k0 of the +j IDFT, with unit amplitude.
    _, r = correlate_warp(y, x, np.ones(n), pad * n, 60, "cpu")
    assert np.argmax(np.abs(r[0])) == k0
    assert abs(r[0, k0]) == pytest.approx(1.0, rel=1e-5)


@pytest.mark.parametrize(("dtype", "tol"), [(np.float32, 1e-5), (np.float64, 1e-12)])
@pytest.mark.parametrize("lanes", [False, True], ids=["block1", "cpu-blocks"])
@pytest.mark.parametrize(("bins", "block_dim"), [(PROFILE_BINS, PROFILE_BLOCK), (1, 64), (16, 32)])
def test_tiled_range_profile_matches_numpy(monkeypatch, dtype, tol, lanes, bins, block_dim):
    """``range_profile`` alone (one block per beam and ``bins`` bins, lanes summing strided
    subcarriers with rotated twiddles, then a tile sum) against the direct numpy DFT on random
    ``Hhat``; ``cpu-blocks`` runs the CPU device with ``block_dim`` cooperative lanes, as on
    CUDA. ``n_sub`` is not a multiple of the block, ``n_k`` not one of ``bins``."""
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", lanes)
    rng = np.random.default_rng(11)
    n_b, n_sub, pad, n_k = 3, 301, 4, 57
    cplx = np.complex128 if dtype == np.float64 else np.complex64
    h = (rng.standard_normal((n_b, n_sub)) + 1j * rng.standard_normal((n_b, n_sub))).astype(cplx)
    w = rng.uniform(0.1, 1.0, n_sub)
    tables = correlation_tables(tuple(w), pad * n_sub, "cpu", dtype == np.float64)
    vec = wp.vec2d if dtype == np.float64 else wp.vec2f
    h_wp = wp.array(h.view(dtype).reshape(n_b, n_sub, 2), dtype=vec, device="cpu")
    r_wp = wp.full((n_b, n_k + 1), vec(7.0, 7.0), dtype=vec, device="cpu")
    launch_range_profile(h_wp, r_wp[:, :n_k], tables, "cpu", bins, block_dim)
    n, k = np.arange(n_sub), np.arange(n_k)
    twiddle = np.exp(2j * np.pi * np.outer(n, k) / (pad * n_sub))
    r_np = (h.astype(np.complex128) * w) @ twiddle / w.sum()
    r = r_wp.numpy().view(cplx)[..., 0]
    assert np.max(np.abs(r[:, :n_k] - r_np)) / np.max(np.abs(r_np)) < tol
    np.testing.assert_array_equal(r[:, n_k], 7.0 + 7.0j)  # nothing written past the bins
