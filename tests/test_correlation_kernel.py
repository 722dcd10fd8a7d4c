"""The Warp correlation kernel against its numpy twin on the CPU device."""

import numpy as np
import pytest
import warp as wp

from radarmap.kernels.correlation import correlate_warp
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
