"""Warp kernels of the range-angle detector (the device twin of :mod:`radarmap.radar.detection`).

:class:`DeviceDetector` runs every step of :meth:`radarmap.radar.detection.Detector.detect` on
the correlation output already on the device. Every launch is sized by the known bounds
(``max_candidates``, ``max_detections``; threads past the device-side counts return at once), so
the whole sequence up to the first leakage round and the packed rows is enqueued without a host
synchronisation (replayed as one captured CUDA graph on CUDA, plain launches on the CPU); one
read-back brings the packed rows and a status row (detection count, changed flag), and only a
round that changed a decision triggers another round and read-back. Steps (numbers of the
module docstring of :mod:`radarmap.radar.detection`):

* ``peaks`` (steps 1-2): one thread per cell ``(b, k)``; threshold and 8-neighbour maximum
  (beams wrap), candidates appended through an atomic counter.
* ``rank_candidates``: the ``max_candidates`` strongest, ordered as the stable numpy sort
  (rank = number of stronger candidates, ties by row-major index).
* ``zoom_dft``: every zoom DFT ``r_b(kappa) = sum_n w_n Hhat[b, n] e^{j 2 pi n kappa / (P N)}
  / sum_n w_n`` (range refinement, angle fit, leakage profiles), one block per request, lanes
  over the subcarriers (coalesced): exact phase at each lane's first subcarrier, rotation
  recurrence after it (``N / ZOOM_BLOCK`` steps, error ``~13 eps``), a tile sum of the lanes.
* ``range_requests`` / ``range_finish`` (step 4) per candidate and ``angle_finish`` (step 5,
  with the two-way patterns ``|f_{b+j}^H a(phi_b + g)|^2`` tabulated once) one block per
  candidate, lanes over the angle grid.
* ``mask_accept`` (steps 3 and 7) one block per candidate, lanes over the stronger candidates;
  ``compact`` the first ``max_detections`` kept.
* Leakage (*Leakage*): the greedy test of detection ``d`` needs, for its basis ``S`` of the
  symmetric atoms of accepted stronger detections nearby, ``atoms @ r0`` with
  ``r0 = p_d - S coef``. ``leak_project`` computes ``atoms @ p_d`` and ``atoms @ s_a`` once
  (float32 atoms, float64 sums; ``leak_group`` packs the profiles and own atoms of ``GROUP``
  detections per beam first), so ``atoms @ r0 = Ap_d - As coef`` for any basis. The
  sequential greedy is solved exactly by a Jacobi fixed point: every round decides all
  detections in parallel from the previous round's accept set (``leak_basis``: normal equations
  by Cholesky; ``leak_metric``: per block of ``ATOM_CHUNK`` pair atoms the maximum and its
  first atom by tile reductions, ``leak_argmax``: the same over the blocks; ``leak_decide``);
  after round ``k`` the first ``k`` decisions are final, and the rounds stop when nothing changed.
  ``LEAK_ROUNDS`` rounds are enqueued per read-back, each behind ``leak_gate`` (a round after
  one that changed nothing returns at once), so a sweep needing up to ``LEAK_ROUNDS`` rounds
  costs one read-back. ``leak_q`` (``S^T p``) is one block per detection pair.
* ``ghosts_pack``: ghost suppression per detection and the packed rows read back.

Covariances (step 6) are evaluated on the host from the read-back SNRs, as in numpy.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import warp as wp

from radarmap.kernels.correlation import _as_vec2
from radarmap.kernels.runtime import init_warp
from radarmap.radar.array import element_directivity, steering
from radarmap.radar.config import RadarConfig
from radarmap.radar.detection import Detections, Detector, DetectorConfig

__all__ = ["DeviceDetector"]

F = wp.float64
ZOOM_BLOCK = 256
"""Threads per ``zoom_dft`` block (one block per request)."""
GROUP = 8
"""Detections per ``leak_project`` thread (atoms read once per group)."""
ATOM_CHUNK = 1024
"""Pair atoms per ``leak_metric`` block."""
METRIC_BLOCK = 256
"""Threads per ``leak_metric`` block (``leak_argmax``: ``ARGMAX_BLOCK``)."""
ARGMAX_BLOCK = 64
Q_BLOCK = 64
"""Threads per ``leak_q`` block (one block per detection pair, lanes over the beams)."""
LEAK_ROUNDS = 4
"""Leakage rounds enqueued per read-back (a round after convergence returns at once)."""
CANDIDATE_BLOCK = 64
"""Threads per ``angle_finish`` / ``mask_accept`` block (one block per candidate)."""
N_ELEM = 16
vec8d = wp.types.vector(length=GROUP, dtype=wp.float64)
mat3g = wp.types.matrix(shape=(3, GROUP), dtype=wp.float64)
PACK = 7
"""Packed row: range, azimuth, power, beam, bin, fit, kept."""
PI = wp.constant(wp.float64(math.pi))
TWO_PI = wp.constant(wp.float64(2.0 * math.pi))


@wp.func
def _parabolic(lm: F, l0: F, lp: F) -> F:
    """``radarmap.radar.detection._parabolic``: vertex offset in ``[-1, 1]``."""
    den = lm - F(2.0) * l0 + lp
    off = F(0.0)
    if den < F(0.0):
        off = F(0.5) * (lm - lp) / den
    if wp.isnan(off):
        off = F(0.0)
    return wp.clamp(off, F(-1.0), F(1.0))


@wp.func
def _wrap(a: F) -> F:
    """``radarmap.geometry.wrap_angle``: into ``(-pi, pi]``."""
    m = wp.mod(a + PI, TWO_PI)
    if m < F(0.0):
        m += TWO_PI
    m -= PI
    if m <= -PI:
        m += TWO_PI
    return m


@wp.func
def _interp(x: F, xp: wp.array(dtype=F), fp: wp.array(dtype=F)) -> F:
    """``np.interp(x, xp, fp)`` for ``x >= xp[0]`` on the uniform 0.05 grid (window power)."""
    n = xp.shape[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    j = wp.clamp(wp.int32(x / (xp[1] - xp[0])), 0, n - 2)
    while xp[j] > x:
        j -= 1
    while xp[j + 1] <= x:
        j += 1
    if x == xp[j]:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


@wp.func
def _power(v: Any) -> F:
    """``|v|^2`` in float64 of a ``vec2f``/``vec2d`` complex sample."""
    return F(v[0]) * F(v[0]) + F(v[1]) * F(v[1])


@wp.func
def _abs2(v: wp.vec2d) -> F:
    return v[0] * v[0] + v[1] * v[1]


@wp.func
def _cmul(a: wp.vec2d, b: wp.vec2d) -> wp.vec2d:
    return wp.vec2d(a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0])


@wp.func
def _block_sum(re: F, im: F) -> wp.vec2d:
    """Block-wide sum of the lanes' complex values ``re + j im`` (every lane gets it)."""
    return wp.vec2d(wp.tile_sum(wp.tile(re))[0], wp.tile_sum(wp.tile(im))[0])


@wp.func
def _cholesky(a: wp.array3d(dtype=F), d: int, n: int):
    """In-place lower Cholesky factor of ``a[d, :n, :n]``."""
    for j in range(n):
        s = a[d, j, j]
        for m in range(j):
            s -= a[d, j, m] * a[d, j, m]
        s = wp.sqrt(s)
        a[d, j, j] = s
        for i in range(j + 1, n):
            t = a[d, i, j]
            for m in range(j):
                t -= a[d, i, m] * a[d, j, m]
            a[d, i, j] = t / s


@wp.func
def _solve(lf: wp.array3d(dtype=F), d: int, n: int, x: wp.array2d(dtype=wp.vec2d)):
    """``x[d, :n] <- (L L^T)^{-1} x[d, :n]`` (complex right-hand side)."""
    for i in range(n):
        t = x[d, i]
        for m in range(i):
            t -= lf[d, i, m] * x[d, m]
        x[d, i] = t / lf[d, i, i]
    for ii in range(n):
        i = n - 1 - ii
        t = x[d, i]
        for m in range(i + 1, n):
            t -= lf[d, m, i] * x[d, m]
        x[d, i] = t / lf[d, i, i]


@wp.func
def _inverse(lf: wp.array3d(dtype=F), d: int, n: int, g: wp.array3d(dtype=F)):
    """``g[d, :n, :n] <- (L L^T)^{-1}`` column by column."""
    for c in range(n):
        for i in range(n):
            t = F(0.0)
            if i == c:
                t = F(1.0)
            for m in range(i):
                t -= lf[d, i, m] * g[d, m, c]
            g[d, i, c] = t / lf[d, i, i]
        for ii in range(n):
            i = n - 1 - ii
            t = g[d, i, c]
            for m in range(i + 1, n):
                t -= lf[d, m, i] * g[d, m, c]
            g[d, i, c] = t / lf[d, i, i]


@wp.kernel(enable_backward=False)
def peaks(
    r: wp.array2d(dtype=Any),
    thr: F,
    cand: wp.array2d(dtype=wp.int32),
    cand_p: wp.array(dtype=F),
    count: wp.array(dtype=wp.int32),
):
    """Steps 1-2: ``|r|^2 > thr`` and ``>=`` all 8 neighbours (beams wrap, edge bins out)."""
    b, k = wp.tid()
    n_b = r.shape[0]
    if k == 0 or k == r.shape[1] - 1:
        return
    p = _power(r[b, k])
    if not (p > thr):
        return
    for db in range(-1, 2):
        bb = (b + db + n_b) % n_b
        for dk in range(-1, 2):
            if db != 0 or dk != 0:
                if not (p >= _power(r[bb, k + dk])):
                    return
    slot = wp.atomic_add(count, 0, 1)
    cand[slot, 0] = b
    cand[slot, 1] = k
    cand_p[slot] = p


@wp.kernel(enable_backward=False)
def range_requests(
    r: wp.array2d(dtype=Any),
    sel: wp.array2d(dtype=wp.int32),
    n_sel: wp.array(dtype=wp.int32),
    k1: wp.array(dtype=F),
    req_row: wp.array(dtype=wp.int32),
    req_kappa: wp.array(dtype=F),
):
    """Step 4, first half: parabolic ``ln |r|^2`` over three bins; zoom at ``k1 +- 0.1``."""
    i = wp.tid()
    if i >= n_sel[0]:
        for o in range(3):
            req_row[3 * i + o] = -1
        return
    b = sel[i, 0]
    k = sel[i, 1]
    tiny = F(1e-300)
    lm = wp.log(wp.max(_power(r[b, k - 1]), tiny))
    l0 = wp.log(wp.max(_power(r[b, k]), tiny))
    lp = wp.log(wp.max(_power(r[b, k + 1]), tiny))
    kk = F(k) + _parabolic(lm, l0, lp)
    k1[i] = kk
    for o in range(3):
        req_row[3 * i + o] = b
        req_kappa[3 * i + o] = kk + F(0.1) * F(o - 1)


@wp.kernel(enable_backward=False)
def zoom_dft(
    h: wp.array2d(dtype=Any),
    w: wp.array(dtype=F),
    wsum: F,
    n_fft: F,
    req_row: wp.array(dtype=wp.int32),
    req_kappa: wp.array(dtype=F),
    out: wp.array(dtype=wp.vec2d),
):
    """``out[q] = sum_n w_n Hhat[row_q, n] e^{j 2 pi n kappa_q / (P N)} / sum w``, one block
    per request ``q`` (zero where ``row_q < 0``): lane ``l`` sums ``n = l + k * block_dim``
    (coalesced loads; exact phase at ``n = l``, then rotation by ``theta * block_dim``), a
    tile sum adds the lanes."""
    q, lane = wp.tid()
    row = req_row[q]
    if row < 0:
        if lane == 0:
            out[q] = wp.vec2d(F(0.0), F(0.0))
        return
    theta = TWO_PI * req_kappa[q] / n_fft
    step = theta * F(wp.block_dim())
    cr = wp.cos(theta * F(lane))
    ci = wp.sin(theta * F(lane))
    sr = wp.cos(step)
    si = wp.sin(step)
    acc_re = F(0.0)
    acc_im = F(0.0)
    for n in range(lane, h.shape[1], wp.block_dim()):
        hv = h[row, n]
        a = F(hv[0]) * w[n]
        bi = F(hv[1]) * w[n]
        acc_re += a * cr - bi * ci
        acc_im += a * ci + bi * cr
        t = cr * sr - ci * si
        ci = cr * si + ci * sr
        cr = t
    total = _block_sum(acc_re, acc_im)
    if lane == 0:
        out[q] = total / wsum


@wp.kernel(enable_backward=False)
def rank_candidates(
    cand: wp.array2d(dtype=wp.int32),
    cand_p: wp.array(dtype=F),
    count: wp.array(dtype=wp.int32),
    n_k: int,
    sel: wp.array2d(dtype=wp.int32),
    sel_p: wp.array(dtype=F),
    n_sel: wp.array(dtype=wp.int32),
):
    """Step 2's ``argsort(-power, kind="stable")[:max_candidates]`` by counting stronger ones."""
    i = wp.tid()
    n = count[0]
    cap = sel.shape[0]
    if i == 0:
        n_sel[0] = wp.min(n, cap)
    if i >= n:
        return
    p = cand_p[i]
    lin = cand[i, 0] * n_k + cand[i, 1]
    rank = wp.int32(0)
    for j in range(n):
        q = cand_p[j]
        if q > p or (q == p and cand[j, 0] * n_k + cand[j, 1] < lin):
            rank += 1
    if rank < cap:
        sel[rank, 0] = cand[i, 0]
        sel[rank, 1] = cand[i, 1]
        sel_p[rank] = p


@wp.kernel(enable_backward=False)
def range_finish(
    sel: wp.array2d(dtype=wp.int32),
    n_sel: wp.array(dtype=wp.int32),
    k1: wp.array(dtype=F),
    zoom: wp.array(dtype=wp.vec2d),
    fit_half: int,
    n_b: int,
    kappa: wp.array(dtype=F),
    req_row: wp.array(dtype=wp.int32),
    req_kappa: wp.array(dtype=F),
):
    """Step 4, second half: ``kappa = k1 + 0.1 * parabolic(ln |r(k1 + {-0.1, 0, 0.1})|^2)``; then
    the step-5 zoom requests on beams ``b - J .. b + J`` at ``kappa``."""
    i = wp.tid()
    n_fit = 2 * fit_half + 1
    if i >= n_sel[0]:
        for j in range(n_fit):
            req_row[n_fit * i + j] = -1
        return
    tiny = F(1e-300)
    lm = wp.log(_abs2(zoom[3 * i]) + tiny)
    l0 = wp.log(_abs2(zoom[3 * i + 1]) + tiny)
    lp = wp.log(_abs2(zoom[3 * i + 2]) + tiny)
    kap = k1[i] + F(0.1) * _parabolic(lm, l0, lp)
    kappa[i] = kap
    for j in range(n_fit):
        req_row[n_fit * i + j] = (sel[i, 0] + j - fit_half + n_b) % n_b
        req_kappa[n_fit * i + j] = kap


@wp.func
def _block_argmax(val: F, idx: int, none: int) -> tuple[F, int]:
    """Block-wide ``np.argmax`` of the lanes' ``(val, idx)`` (each lane's first maximum): the
    largest value and the smallest index reaching it (``none`` where no lane has it)."""
    best = wp.tile_max(wp.tile(val))[0]
    first = wp.tile_min(wp.tile(wp.where(val == best, idx, none)))[0]
    return best, first


@wp.func
def _fit_metric(
    gtab: wp.array3d(dtype=F),
    sg2: wp.array2d(dtype=F),
    zoom: wp.array(dtype=wp.vec2d),
    b: int,
    base: int,
    n_fit: int,
    g: int,
) -> F:
    """Step 5: ``|sum_j A_{b+j}(phi_b + grid_g) r_{b+j}|^2 / sum_j A^2``."""
    acc = wp.vec2d(F(0.0), F(0.0))
    for j in range(n_fit):
        acc += gtab[b, j, g] * zoom[base + j]
    return _abs2(acc) / sg2[b, g]


@wp.kernel(enable_backward=False)
def angle_finish(
    sel: wp.array2d(dtype=wp.int32),
    n_sel: wp.array(dtype=wp.int32),
    zoom: wp.array(dtype=wp.vec2d),
    gtab: wp.array3d(dtype=F),
    sg2: wp.array2d(dtype=F),
    grid: wp.array(dtype=F),
    beams: wp.array(dtype=F),
    f: wp.array2d(dtype=wp.vec2d),
    phik: wp.array(dtype=F),
    k0r: F,
    amp: F,
    phi: wp.array(dtype=F),
    rho: wp.array(dtype=F),
    steer: wp.array2d(dtype=wp.vec2d),
    own: wp.array(dtype=F),
):
    """Step 5, one block per candidate: ML azimuth (grid argmax over the lanes'
    ``_fit_metric``, then parabolic), fit ``rho``; the steering vector ``a(phi)`` (one element
    per lane) and ``|f_b^H a(phi)|^4`` for step 3."""
    i, lane = wp.tid()
    if i >= n_sel[0]:
        return
    b = sel[i, 0]
    n_fit = gtab.shape[1]
    n_g = grid.shape[0]
    base = n_fit * i
    best_m = F(-1.0)
    best = n_g
    for g in range(lane, n_g, wp.block_dim()):
        m = _fit_metric(gtab, sg2, zoom, b, base, n_fit, g)
        if m > best_m:
            best_m = m
            best = g
    best_m, best = _block_argmax(best_m, best, n_g)
    gi = wp.clamp(best, 1, n_g - 2)
    tiny = F(1e-300)
    lm = wp.log(_fit_metric(gtab, sg2, zoom, b, base, n_fit, gi - 1) + tiny)
    m0 = _fit_metric(gtab, sg2, zoom, b, base, n_fit, gi)
    lp = wp.log(_fit_metric(gtab, sg2, zoom, b, base, n_fit, gi + 1) + tiny)
    off = (grid[1] - grid[0]) * _parabolic(lm, wp.log(m0 + tiny), lp)
    ph = _wrap(beams[b] + grid[gi] + off)
    acc_re = F(0.0)
    acc_im = F(0.0)
    for e in range(lane, phik.shape[0], wp.block_dim()):
        arg = k0r * wp.cos(ph - phik[e])
        a = wp.vec2d(amp * wp.cos(arg), amp * wp.sin(arg))
        steer[i, e] = a
        fe = f[b, e]
        prod = _cmul(wp.vec2d(fe[0], -fe[1]), a)
        acc_re += prod[0]
        acc_im += prod[1]
    gain = _block_sum(acc_re, acc_im)
    if lane == 0:
        energy = F(0.0)
        for j in range(n_fit):
            energy += _abs2(zoom[base + j])
        rho[i] = m0 / wp.max(energy, tiny)
        phi[i] = ph
        g2 = _abs2(gain)
        own[i] = g2 * g2


@wp.kernel(enable_backward=False)
def mask_accept(
    sel: wp.array2d(dtype=wp.int32),
    sel_p: wp.array(dtype=F),
    n_sel: wp.array(dtype=wp.int32),
    kappa: wp.array(dtype=F),
    phi: wp.array(dtype=F),
    rho: wp.array(dtype=F),
    steer: wp.array2d(dtype=wp.vec2d),
    own: wp.array(dtype=F),
    f: wp.array2d(dtype=wp.vec2d),
    beams: wp.array(dtype=F),
    dgrid: wp.array(dtype=F),
    wpow: wp.array(dtype=F),
    lobes: wp.vec2d,
    limits: wp.vec3d,
    accept: wp.array(dtype=wp.int32),
):
    """Steps 3 and 7, one block per candidate ``j`` (lanes over the stronger candidates ``i``,
    a tile max of their verdicts): not explained by a stronger peak's sidelobes
    (``|r_j|^2 < margin |r_i|^2 A_env W_env``, main lobes excepted), ``rho >= min_fit``, in
    range and within the dynamic range. ``lobes`` = (beam lobe, range lobe), ``limits`` =
    (sidelobe margin, min_fit, dynamic-range factor); the range limit is applied by ``compact``."""
    j, lane = wp.tid()
    if j >= n_sel[0]:
        return
    bj = sel[j, 0]
    kj = F(sel[j, 1])
    pj = sel_p[j]
    masked = wp.int32(0)
    for i in range(lane, j, wp.block_dim()):
        acc = wp.vec2d(F(0.0), F(0.0))
        for e in range(steer.shape[1]):
            fe = f[bj, e]
            acc += _cmul(wp.vec2d(fe[0], -fe[1]), steer[i, e])
        g2 = _abs2(acc)
        pred = sel_p[i] * (g2 * g2) / own[i]
        ki = F(sel[i, 1])
        pred *= _interp(wp.abs(kj - kappa[i]), dgrid, wpow) / _interp(
            wp.abs(ki - kappa[i]), dgrid, wpow
        )
        main = wp.abs(_wrap(beams[bj] - phi[i])) < lobes[0] and wp.abs(kj - kappa[i]) < lobes[1]
        if pj < limits[0] * pred and not main:
            masked = 1
    any_masked = wp.tile_max(wp.tile(masked))[0]
    if lane == 0:
        ok = any_masked == 0 and rho[j] >= limits[1] and pj >= sel_p[0] * limits[2]
        accept[j] = wp.where(ok, 1, 0)


@wp.kernel(enable_backward=False)
def compact(
    sel: wp.array2d(dtype=wp.int32),
    sel_p: wp.array(dtype=F),
    n_sel: wp.array(dtype=wp.int32),
    kappa: wp.array(dtype=F),
    phi: wp.array(dtype=F),
    rho: wp.array(dtype=F),
    accept: wp.array(dtype=wp.int32),
    bin_m: F,
    max_range_m: F,
    det: wp.array2d(dtype=F),
    n_det: wp.array(dtype=wp.int32),
):
    """Step 7's range limit and ``select(flatnonzero(keep)[:max_detections])``: detection rows
    ``(kappa, phi, power, beam, bin, rho)`` in candidate order."""
    j = wp.tid()
    n = n_sel[0]
    cap = det.shape[0]
    ok_j = wp.bool(False)
    slot = wp.int32(0)
    total = wp.int32(0)
    for i in range(n):
        ok = accept[i] != 0 and kappa[i] * bin_m <= max_range_m
        if ok and i < j:
            slot += 1
        if ok:
            total += 1
        if i == j:
            ok_j = ok
    if j == 0:
        n_det[0] = wp.min(total, cap)
    if ok_j and slot < cap:
        det[slot, 0] = kappa[j]
        det[slot, 1] = phi[j]
        det[slot, 2] = sel_p[j]
        det[slot, 3] = F(sel[j, 0])
        det[slot, 4] = F(sel[j, 1])
        det[slot, 5] = rho[j]


@wp.kernel(enable_backward=False)
def leak_requests(
    det: wp.array2d(dtype=F),
    n_det: wp.array(dtype=wp.int32),
    bin_m: F,
    step: F,
    n_cols: int,
    kl: wp.array(dtype=F),
    col: wp.array(dtype=wp.int32),
    req_row: wp.array(dtype=wp.int32),
    req_kappa: wp.array(dtype=F),
):
    """*Leakage*: zoom requests ``r_b(kappa_d)`` for all beams, ``kappa_d = range_d / bin_m``,
    and the symmetric-atom column ``round((phi_d + pi) / step) mod A`` of each detection (rows
    past ``n_det`` request nothing)."""
    d, b = wp.tid()
    n_b = req_row.shape[0] // kl.shape[0]
    if d >= n_det[0]:
        req_row[d * n_b + b] = -1
        return
    k = det[d, 0] * bin_m / bin_m
    req_row[d * n_b + b] = b
    req_kappa[d * n_b + b] = k
    if b == 0:
        kl[d] = k
        c = wp.int32(wp.rint((det[d, 1] + PI) / step))
        col[d] = ((c % n_cols) + n_cols) % n_cols


@wp.kernel(enable_backward=False)
def leak_q(
    prof: wp.array(dtype=wp.vec2d),
    sym: wp.array2d(dtype=F),
    col: wp.array(dtype=wp.int32),
    n_det: wp.array(dtype=wp.int32),
    q: wp.array2d(dtype=wp.vec2d),
):
    """``q[d, a] = s_a^T p_d`` (symmetric atom of detection ``a`` against profile ``d``), one
    block per ``(d, a)``, lanes over the beams and a tile sum."""
    d, a, lane = wp.tid()
    if d >= n_det[0] or a >= n_det[0]:
        return
    n_b = sym.shape[0]
    c = col[a]
    acc_re = F(0.0)
    acc_im = F(0.0)
    for b in range(lane, n_b, wp.block_dim()):
        v = sym[b, c] * prof[d * n_b + b]
        acc_re += v[0]
        acc_im += v[1]
    total = _block_sum(acc_re, acc_im)
    if lane == 0:
        q[d, a] = total


@wp.kernel(enable_backward=False)
def leak_group(
    prof: wp.array(dtype=wp.vec2d),
    sym: wp.array2d(dtype=F),
    col: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    group: wp.array2d(dtype=mat3g),
):
    """``group[g, b]`` = rows ``(Re p_d[b], Im p_d[b], s_d[b])`` of the ``GROUP`` detections
    ``d = g * GROUP + i`` (the last one repeated past ``n_det``), one broadcast load per beam in
    ``leak_project``."""
    g, b = wp.tid()
    n_det = count[0]
    if g * GROUP >= n_det:
        return
    n_b = sym.shape[0]
    m = mat3g()
    for i in range(GROUP):
        d = wp.min(g * GROUP + i, n_det - 1)
        pv = prof[d * n_b + b]
        m[0, i] = pv[0]
        m[1, i] = pv[1]
        m[2, i] = sym[b, col[d]]
    group[g, b] = m


@wp.kernel(enable_backward=False)
def leak_project(
    group: wp.array2d(dtype=mat3g),
    atoms_t: wp.array2d(dtype=wp.float32),
    count: wp.array(dtype=wp.int32),
    ap: wp.array2d(dtype=wp.vec2d),
    asym: wp.array2d(dtype=F),
):
    """``Ap[d, p] = atom_p . p_d`` and ``As[d, p] = atom_p . s_d`` for the ``GROUP`` detections
    of ``leak_group`` row ``g`` per thread (float32 atoms, float64 sums)."""
    g, p = wp.tid()
    n_det = count[0]
    if g * GROUP >= n_det:
        return
    acc_re = vec8d()
    acc_im = vec8d()
    acc_s = vec8d()
    for b in range(atoms_t.shape[0]):
        a = F(atoms_t[b, p])
        m = group[g, b]
        for i in range(GROUP):
            acc_re[i] = acc_re[i] + a * m[0, i]
            acc_im[i] = acc_im[i] + a * m[1, i]
            acc_s[i] = acc_s[i] + a * m[2, i]
    for i in range(GROUP):
        d = g * GROUP + i
        if d < n_det:
            ap[d, p] = wp.vec2d(acc_re[i], acc_im[i])
            asym[d, p] = acc_s[i]


@wp.kernel(enable_backward=False)
def leak_gate(
    n_det: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
    go: wp.array(dtype=wp.int32),
    rounds: wp.array(dtype=wp.int32),
):
    """Before a leakage round (one thread): it runs (``go``) only while the previous round
    changed a decision (the first one: whenever there are detections); counts the rounds run
    and clears ``changed`` for this round's ``leak_decide``."""
    if changed[0] != 0 and n_det[0] > 0:
        go[0] = 1
        rounds[0] += 1
    else:
        go[0] = 0
    changed[0] = 0


@wp.kernel(enable_backward=False)
def leak_basis(
    keep: wp.array(dtype=wp.int32),
    kl: wp.array(dtype=F),
    col: wp.array(dtype=wp.int32),
    gsym: wp.array2d(dtype=F),
    q: wp.array2d(dtype=wp.vec2d),
    context: F,
    nb: wp.array2d(dtype=wp.int32),
    nk: wp.array(dtype=wp.int32),
    chol: wp.array3d(dtype=F),
    coef: wp.array2d(dtype=wp.vec2d),
    ginv: wp.array3d(dtype=F),
    own_metric: wp.array(dtype=F),
    n_det: wp.array(dtype=wp.int32),
    go: wp.array(dtype=wp.int32),
):
    """Leakage round, per detection: the basis ``S`` of accepted stronger detections within
    ``leakage_context_bins``, ``coef = (S^T S)^{-1} S^T p``, ``(S^T S)^{-1}`` and the own
    metric ``|own_r . r0|^2 / own_r . own_r`` (``own_r . r0 = own . p - own^T S coef``)."""
    d = wp.tid()
    if go[0] == 0 or d >= n_det[0]:
        return
    k = wp.int32(0)
    for a in range(d):
        if keep[a] != 0 and wp.abs(kl[a] - kl[d]) <= context:
            nb[d, k] = a
            k += 1
    nk[d] = k
    for i in range(k):
        coef[d, i] = q[d, nb[d, i]]
        for j in range(k):
            chol[d, i, j] = gsym[col[nb[d, i]], col[nb[d, j]]]
    _cholesky(chol, d, k)
    _solve(chol, d, k, coef)
    _inverse(chol, d, k, ginv)
    cd = col[d]
    op = q[d, d]
    oo = gsym[cd, cd]
    for i in range(k):
        gi = gsym[col[nb[d, i]], cd]
        op -= gi * coef[d, i]
        for j in range(k):
            oo -= gi * ginv[d, i, j] * gsym[col[nb[d, j]], cd]
    own_metric[d] = _abs2(op) / wp.max(oo, F(1e-30))


@wp.kernel(enable_backward=False)
def leak_metric(
    nb: wp.array2d(dtype=wp.int32),
    nk: wp.array(dtype=wp.int32),
    coef: wp.array2d(dtype=wp.vec2d),
    ginv: wp.array3d(dtype=F),
    ap: wp.array2d(dtype=wp.vec2d),
    asym: wp.array2d(dtype=F),
    norms: wp.array(dtype=F),
    n_det: wp.array(dtype=wp.int32),
    go: wp.array(dtype=wp.int32),
    part_val: wp.array2d(dtype=F),
    part_idx: wp.array2d(dtype=wp.int32),
):
    """Leakage round, one block per (detection, ``ATOM_CHUNK`` pair atoms): ``|atom . r0|^2 /
    (|atom|^2 - a_S^T (S^T S)^{-1} a_S)`` with ``atom . r0 = Ap - As coef``; the chunk's
    maximum and its first atom (``_block_argmax``)."""
    d, c, lane = wp.tid()
    if go[0] == 0 or d >= n_det[0]:
        return
    k = nk[d]
    n_atoms = norms.shape[0]
    lo = c * ATOM_CHUNK
    best = F(-1.0)
    best_p = n_atoms
    for p in range(lo + lane, wp.min(lo + ATOM_CHUNK, n_atoms), wp.block_dim()):
        ar = ap[d, p]
        proj = F(0.0)
        for i in range(k):
            ai = asym[nb[d, i], p]
            ar -= ai * coef[d, i]
            for j in range(k):
                proj += ai * ginv[d, i, j] * asym[nb[d, j], p]
        m = _abs2(ar) / wp.max(norms[p] - proj, F(1e-30))
        if m > best:
            best = m
            best_p = p
    val, idx = _block_argmax(best, best_p, n_atoms)
    if lane == 0:
        part_val[d, c] = val
        part_idx[d, c] = idx


@wp.kernel(enable_backward=False)
def leak_argmax(
    part_val: wp.array2d(dtype=F),
    part_idx: wp.array2d(dtype=wp.int32),
    n_det: wp.array(dtype=wp.int32),
    go: wp.array(dtype=wp.int32),
    n_atoms: int,
    best_val: wp.array(dtype=F),
    best_idx: wp.array(dtype=wp.int32),
):
    """Leakage round, one block per detection: ``np.argmax`` over the chunk maxima (the first
    atom reaching the maximum)."""
    d, lane = wp.tid()
    if go[0] == 0 or d >= n_det[0]:
        return
    best = F(-1.0)
    best_p = n_atoms
    for c in range(lane, part_val.shape[1], wp.block_dim()):
        v = part_val[d, c]
        if v > best:
            best = v
            best_p = part_idx[d, c]
    val, idx = _block_argmax(best, best_p, n_atoms)
    if lane == 0:
        best_val[d] = val
        best_idx[d] = idx


@wp.kernel(enable_backward=False)
def leak_decide(
    det: wp.array2d(dtype=F),
    keep_old: wp.array(dtype=wp.int32),
    nb: wp.array2d(dtype=wp.int32),
    nk: wp.array(dtype=wp.int32),
    col: wp.array(dtype=wp.int32),
    gsym: wp.array2d(dtype=F),
    q: wp.array2d(dtype=wp.vec2d),
    coef: wp.array2d(dtype=wp.vec2d),
    ap: wp.array2d(dtype=wp.vec2d),
    asym: wp.array2d(dtype=F),
    norms: wp.array(dtype=F),
    atoms_t: wp.array2d(dtype=wp.float32),
    sym: wp.array2d(dtype=F),
    prof: wp.array(dtype=wp.vec2d),
    own_metric: wp.array(dtype=F),
    best_val: wp.array(dtype=F),
    best_idx: wp.array(dtype=wp.int32),
    margins: wp.vec2d,
    chol1: wp.array3d(dtype=F),
    x1: wp.array2d(dtype=wp.vec2d),
    n_det: wp.array(dtype=wp.int32),
    go: wp.array(dtype=wp.int32),
    keep_new: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """Leakage round, per detection: ``r1`` = residual of ``p`` on ``[S, best atom]`` at the
    beam +-1; dropped when ``metric[best] > leakage_margin * own_metric`` and
    ``|r1|^2 < leakage_peak_fraction |r0|^2`` there (``margins`` = (margin, fraction))."""
    d = wp.tid()
    if go[0] == 0 or d >= n_det[0]:
        return
    k = nk[d]
    best = best_idx[d]
    for i in range(k):
        ci = col[nb[d, i]]
        for j in range(k):
            chol1[d, i, j] = gsym[ci, col[nb[d, j]]]
        chol1[d, k, i] = asym[nb[d, i], best]
        chol1[d, i, k] = asym[nb[d, i], best]
        x1[d, i] = q[d, nb[d, i]]
    chol1[d, k, k] = norms[best]
    x1[d, k] = ap[d, best]
    _cholesky(chol1, d, k + 1)
    _solve(chol1, d, k + 1, x1)
    n_b = sym.shape[0]
    beam = int(det[d, 3])
    e0 = F(0.0)
    e1 = F(0.0)
    for o in range(3):
        lb = (beam + o - 1 + n_b) % n_b
        v0 = prof[d * n_b + lb]
        v1 = v0 - x1[d, k] * F(atoms_t[lb, best])
        for i in range(k):
            s = sym[lb, col[nb[d, i]]]
            v0 -= s * coef[d, i]
            v1 -= s * x1[d, i]
        e0 += _abs2(v0)
        e1 += _abs2(v1)
    drop = best_val[d] > margins[0] * own_metric[d] and e1 < margins[1] * e0
    new = wp.where(drop, 0, 1)
    keep_new[d] = new
    if new != keep_old[d]:
        changed[0] = 1


@wp.kernel(enable_backward=False)
def ghosts_pack(
    det: wp.array2d(dtype=F),
    keep: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
    rounds: wp.array(dtype=wp.int32),
    ghosts: int,
    bin_m: F,
    noise_var: F,
    shadow: wp.vec2d,
    out: wp.array2d(dtype=F),
):
    """Ghost suppression (a stronger detection within ``shadow_angle`` nearer by more than
    ``shadow_gap``) among the kept detections, and the packed row read back; the last row of
    ``out`` holds the status ``(n_det, changed, leakage rounds run)`` (the only values the host
    waits for)."""
    d = wp.tid()
    n_det = count[0]
    if d == 0:
        out[out.shape[0] - 1, 0] = F(n_det)
        out[out.shape[0] - 1, 1] = F(changed[0])
        out[out.shape[0] - 1, 2] = F(rounds[0])
    if d >= n_det:
        return
    rng = det[d, 0] * bin_m
    snr = det[d, 2] / noise_var
    kept = keep[d] != 0
    if kept and ghosts != 0:
        for e in range(n_det):
            if keep[e] != 0:
                close = wp.abs(_wrap(det[d, 1] - det[e, 1])) < shadow[0]
                nearer = det[e, 0] * bin_m < rng - shadow[1]
                if close and nearer and det[e, 2] / noise_var > snr:
                    kept = False
    out[d, 0] = rng
    out[d, 1] = det[d, 1]
    out[d, 2] = det[d, 2]
    out[d, 3] = det[d, 3]
    out[d, 4] = det[d, 4]
    out[d, 5] = det[d, 5]
    out[d, 6] = wp.where(kept, F(1.0), F(0.0))


class DeviceDetector:
    """:class:`radarmap.radar.detection.Detector` on a Warp device (module docstring).

    The beamformers, fit patterns, window response and leakage atoms are taken from the numpy
    twin (:attr:`reference`) once and kept on ``device`` with every work buffer.
    """

    def __init__(
        self,
        radar: RadarConfig,
        config: DetectorConfig | None = None,
        device: str = "cpu",
        use_graph: bool = True,
    ) -> None:
        init_warp()
        self.reference = Detector(radar, config)
        self.radar, self.config, self.device = radar, self.reference.config, device
        ref, cfg, dev = self.reference, self.config, device
        n_b, n_k, n_sub = len(ref.beams), radar.n_bins, radar.n_subcarriers
        self._n_fit = 2 * cfg.fit_halfwidth_beams + 1
        j = np.arange(-cfg.fit_halfwidth_beams, cfg.fit_halfwidth_beams + 1)
        step = 2 * np.pi / n_b
        grid = np.linspace(-step, step, 2 * round(np.rad2deg(step) / 0.05) + 1)
        rows = (np.arange(n_b)[:, None] + j[None, :]) % n_b
        phis = ref.beams[:, None] + grid[None, :]
        g = np.abs(np.einsum("djk,dgk->djg", np.conj(ref.f[rows]), steering(radar, phis))) ** 2
        sym, atoms, _ = ref._pair_atoms()
        norms = np.concatenate(
            [
                np.sum(atoms[lo : lo + 8192].astype(np.float64) ** 2, axis=1)
                for lo in range(0, len(atoms), 8192)
            ]
        )
        arr = functools.partial(wp.array, device=dev)
        self._t = {
            "f": _as_vec2(ref.f, np.float64, dev),
            "beams": arr(ref.beams, dtype=F),
            "grid": arr(grid, dtype=F),
            "gtab": arr(g, dtype=F),
            "sg2": arr(np.sum(g**2, axis=1), dtype=F),
            "phik": arr(2.0 * np.pi * np.arange(radar.n_elements) / radar.n_elements, dtype=F),
            "w": arr(ref._w, dtype=F),
            "dgrid": arr(ref._dgrid, dtype=F),
            "wpow": arr(ref._wpow, dtype=F),
            "sym": arr(sym, dtype=F),
            "gsym": arr(sym.T @ sym, dtype=F),
            "atoms_t": arr(np.ascontiguousarray(atoms.T), dtype=wp.float32),
            "norms": arr(norms, dtype=F),
        }

        self._k0r = 2.0 * np.pi * radar.array_radius_m / radar.wavelength_m
        self._amp = float(np.sqrt(element_directivity(radar)))
        self._n_atoms = len(atoms)
        self._n_parts = -(-self._n_atoms // ATOM_CHUNK)
        c_max, d_max = cfg.max_candidates, cfg.max_detections
        z = functools.partial(wp.zeros, device=dev)
        i32 = wp.int32
        self._b = {
            "cand": z((n_b * n_k, 2), dtype=i32),
            "cand_p": z(n_b * n_k, dtype=F),
            "count": z(1, dtype=i32),
            "sel": z((c_max, 2), dtype=i32),
            "sel_p": z(c_max, dtype=F),
            "n_sel": z(1, dtype=i32),
            "k1": z(c_max, dtype=F),
            "kappa": z(c_max, dtype=F),
            "phi": z(c_max, dtype=F),
            "rho": z(c_max, dtype=F),
            "own": z(c_max, dtype=F),
            "steer": z((c_max, radar.n_elements), dtype=wp.vec2d),
            "accept": z(c_max, dtype=i32),
            "det": z((d_max, 6), dtype=F),
            "n_det": z(1, dtype=i32),
            "kl": z(d_max, dtype=F),
            "col": z(d_max, dtype=i32),
            "q": z((d_max, d_max), dtype=wp.vec2d),
            "group": z((-(-d_max // GROUP), n_b), dtype=mat3g),
            "ap": z((d_max, self._n_atoms), dtype=wp.vec2d),
            "asym": z((d_max, self._n_atoms), dtype=F),
            "part_val": z((d_max, self._n_parts), dtype=F),
            "part_idx": z((d_max, self._n_parts), dtype=i32),
            "nb": z((d_max, d_max), dtype=i32),
            "nk": z(d_max, dtype=i32),
            "chol": z((d_max, d_max + 1, d_max + 1), dtype=F),
            "chol1": z((d_max, d_max + 1, d_max + 1), dtype=F),
            "ginv": z((d_max, d_max, d_max), dtype=F),
            "coef": z((d_max, d_max + 1), dtype=wp.vec2d),
            "x1": z((d_max, d_max + 1), dtype=wp.vec2d),
            "own_metric": z(d_max, dtype=F),
            "best_val": z(d_max, dtype=F),
            "best_idx": z(d_max, dtype=i32),
            "keep0": z(d_max, dtype=i32),
            "keep1": z(d_max, dtype=i32),
            "changed": z(1, dtype=i32),
            "go": z(1, dtype=i32),
            "rounds": z(1, dtype=i32),
            "out": z((d_max + 1, PACK), dtype=F),
        }
        for name, size in (("r", 3 * c_max), ("a", self._n_fit * c_max), ("l", d_max * n_b)):
            self._b[f"row_{name}"] = z(size, dtype=i32)
            self._b[f"kap_{name}"] = z(size, dtype=F)
            self._b[f"zoom_{name}"] = z(size, dtype=wp.vec2d)
        self.inputs = (
            wp.empty((n_b, n_sub), dtype=wp.vec2f, device=dev),
            wp.empty((n_b, n_k), dtype=wp.vec2f, device=dev),
        )
        """Preallocated float32 ``(Hhat, r)`` to correlate into (``correlate_on_device(...,
        out=inputs)``): detecting on the same arrays replays one captured CUDA graph."""
        self._cuda = wp.get_device(dev).is_cuda
        self._host_out = wp.empty(self._b["out"].shape, dtype=F, device="cpu", pinned=self._cuda)
        self._graphs: dict[tuple, Any] = {}
        self.use_graph = use_graph
        """On CUDA, replay the sequences as captured graphs (off: plain launches, which a
        profiler itemises per kernel)."""
        self.rounds = 0
        """Jacobi rounds of the last leakage suppression."""

    def _zoom(self, h: wp.array, name: str) -> wp.array:
        """Enqueue the zoom DFTs of the request buffers ``row_<name>`` / ``kap_<name>``."""
        b, ref = self._b, self.reference
        out = b[f"zoom_{name}"]
        wp.launch_tiled(
            zoom_dft,
            dim=out.shape[0],
            inputs=[
                h,
                self._t["w"],
                F(ref._wsum),
                F(self.radar.n_fft),
                b[f"row_{name}"],
                b[f"kap_{name}"],
                out,
            ],
            block_dim=ZOOM_BLOCK,
            device=self.device,
        )
        return out

    def _replay(self, key: tuple, enqueue: Callable[[], None]) -> None:
        """Run ``enqueue``: directly on the CPU or without :attr:`use_graph`; on CUDA as a graph
        captured on first use of ``key`` (after one direct run that loads the modules)."""
        if not (self._cuda and self.use_graph):
            enqueue()
            return
        graph = self._graphs.get(key)
        if graph is None:
            enqueue()
            with wp.ScopedCapture(device=self.device) as capture:
                enqueue()
            graph = self._graphs[key] = capture.graph
        wp.capture_launch(graph)

    def _read_out(self) -> np.ndarray:
        """The packed rows and the status row (``ghosts_pack``) on the host."""
        if not self._cuda:
            return self._b["out"].numpy()
        wp.copy(self._host_out, self._b["out"])
        wp.synchronize_device(self.device)
        return self._host_out.numpy()

    def detect(self, h: wp.array, r: wp.array) -> Detections:
        """Detections from ``Hhat`` ``(B, N)`` and ``r`` ``(B, K)`` (``vec2f``/``vec2d`` device
        arrays, e.g. from :func:`radarmap.kernels.correlation.correlate_on_device`); the same
        as ``reference.detect``. Every step up to the first ``LEAK_ROUNDS`` leakage rounds and
        the packed rows is enqueued at once (a CUDA graph on CUDA); one read-back of the rows
        and the status; ``LEAK_ROUNDS`` more rounds per read-back only while the last round
        changed a decision."""
        radar, cfg = self.radar, self.config
        ref, leakage = self.reference, cfg.leakage_suppression
        key = ("front", h.ptr, r.ptr, h.dtype, r.dtype, h.shape, r.shape)
        self._replay(key, lambda: self._enqueue_front(h, r))
        rows = self._read_out()
        n_det = int(rows[-1, 0])
        self.rounds = int(rows[-1, 2])
        while leakage and rows[-1, 1] != 0 and self.rounds <= n_det:
            parity = self.rounds % 2
            self._replay(("rounds", parity), functools.partial(self._enqueue_rounds, parity))
            rows = self._read_out()
            self.rounds = int(rows[-1, 2])
        if n_det == 0:
            return Detections.empty()
        rows = rows[:n_det].copy()
        snr = rows[:, 2] / radar.profile_noise_var
        cov = ref.covariance(snr)
        dets = Detections(
            rows[:, :2].copy(),
            cov,
            snr,
            rows[:, 3].astype(np.intp),
            rows[:, 4].astype(np.intp),
            rows[:, 5].copy(),
        )
        return dets.select(rows[:, 6] > 0.5)

    def _enqueue_front(self, h: wp.array, r: wp.array) -> None:
        """Steps 1-7, the leakage projections, the first leakage rounds and ``ghosts_pack``
        (sized by ``max_candidates`` / ``max_detections``; no host synchronisation)."""
        radar, cfg, dev, t, b = self.radar, self.config, self.device, self._t, self._b
        ref = self.reference
        n_b, n_k = r.shape
        c_max = cfg.max_candidates
        thr = radar.profile_noise_var * 10.0 ** (cfg.snr_threshold_db / 10.0)
        b["count"].zero_()
        b["rounds"].zero_()
        b["changed"].fill_(int(cfg.leakage_suppression))  # the first round runs (leak_gate)
        b["keep0"].fill_(1)
        wp.launch(
            peaks,
            dim=(n_b, n_k),
            inputs=[r, F(thr), b["cand"], b["cand_p"], b["count"]],
            device=dev,
        )
        wp.launch(
            rank_candidates,
            dim=n_b * n_k,
            inputs=[b["cand"], b["cand_p"], b["count"], n_k, b["sel"], b["sel_p"], b["n_sel"]],
            device=dev,
        )
        wp.launch(
            range_requests,
            dim=c_max,
            inputs=[r, b["sel"], b["n_sel"], b["k1"], b["row_r"], b["kap_r"]],
            device=dev,
        )
        zoom_r = self._zoom(h, "r")
        wp.launch(
            range_finish,
            dim=c_max,
            inputs=[
                b["sel"],
                b["n_sel"],
                b["k1"],
                zoom_r,
                cfg.fit_halfwidth_beams,
                n_b,
                b["kappa"],
                b["row_a"],
                b["kap_a"],
            ],
            device=dev,
        )
        zoom_a = self._zoom(h, "a")
        wp.launch_tiled(
            angle_finish,
            dim=c_max,
            inputs=[
                b["sel"],
                b["n_sel"],
                zoom_a,
                t["gtab"],
                t["sg2"],
                t["grid"],
                t["beams"],
                t["f"],
                t["phik"],
                F(self._k0r),
                F(self._amp),
                b["phi"],
                b["rho"],
                b["steer"],
                b["own"],
            ],
            block_dim=CANDIDATE_BLOCK,
            device=dev,
        )
        limits = wp.vec3d(
            10.0 ** (cfg.sidelobe_margin_db / 10.0),
            cfg.min_fit,
            10.0 ** (-cfg.dynamic_range_db / 10.0),
        )
        wp.launch_tiled(
            mask_accept,
            dim=c_max,
            inputs=[
                b["sel"],
                b["sel_p"],
                b["n_sel"],
                b["kappa"],
                b["phi"],
                b["rho"],
                b["steer"],
                b["own"],
                t["f"],
                t["beams"],
                t["dgrid"],
                t["wpow"],
                wp.vec2d(ref._beam_lobe, ref._range_lobe),
                limits,
                b["accept"],
            ],
            block_dim=CANDIDATE_BLOCK,
            device=dev,
        )
        wp.launch(
            compact,
            dim=c_max,
            inputs=[
                b["sel"],
                b["sel_p"],
                b["n_sel"],
                b["kappa"],
                b["phi"],
                b["rho"],
                b["accept"],
                F(radar.bin_m),
                F(radar.max_range_m),
                b["det"],
                b["n_det"],
            ],
            device=dev,
        )
        if cfg.leakage_suppression:
            self._enqueue_projections(h)
            self._enqueue_rounds(0)
        else:
            self._enqueue_pack(b["keep0"])

    def _enqueue_projections(self, h: wp.array) -> None:
        """*Leakage*, once per sweep: the profiles ``p_d``, ``q = S^T p`` and ``Ap``, ``As``."""
        cfg, dev, t, b = self.config, self.device, self._t, self._b
        d_max = cfg.max_detections
        wp.launch(
            leak_requests,
            dim=(d_max, len(self.reference.beams)),
            inputs=[
                b["det"],
                b["n_det"],
                F(self.radar.bin_m),
                F(np.deg2rad(cfg.leakage_grid_deg)),
                t["sym"].shape[1],
                b["kl"],
                b["col"],
                b["row_l"],
                b["kap_l"],
            ],
            device=dev,
        )
        prof = self._zoom(h, "l")
        wp.launch_tiled(
            leak_q,
            dim=(d_max, d_max),
            inputs=[prof, t["sym"], b["col"], b["n_det"], b["q"]],
            block_dim=Q_BLOCK,
            device=dev,
        )
        n_groups = b["group"].shape[0]
        wp.launch(
            leak_group,
            dim=b["group"].shape,
            inputs=[prof, t["sym"], b["col"], b["n_det"], b["group"]],
            device=dev,
        )
        wp.launch(
            leak_project,
            dim=(n_groups, self._n_atoms),
            inputs=[b["group"], t["atoms_t"], b["n_det"], b["ap"], b["asym"]],
            device=dev,
        )

    def _enqueue_rounds(self, parity: int) -> None:
        """``LEAK_ROUNDS`` Jacobi rounds of *Leakage* from ``keep<parity>`` on, then
        ``ghosts_pack`` of the last flags. A round after one that changed nothing returns at
        once (``leak_gate``); the flags are then equal in both buffers, so the pack reads the
        right ones whichever round changed last."""
        for k in range(LEAK_ROUNDS):
            self._enqueue_round((parity + k) % 2)
        self._enqueue_pack(self._b[f"keep{(parity + LEAK_ROUNDS) % 2}"])

    def _enqueue_round(self, parity: int) -> None:
        """One Jacobi round of *Leakage* from ``keep<parity>`` into ``keep<1 - parity>``, run
        only where ``leak_gate`` lets it."""
        cfg, dev, t, b = self.config, self.device, self._t, self._b
        d_max = cfg.max_detections
        keep_old, keep_new = b[f"keep{parity}"], b[f"keep{1 - parity}"]
        wp.launch(
            leak_gate,
            dim=1,
            inputs=[b["n_det"], b["changed"], b["go"], b["rounds"]],
            device=dev,
        )
        wp.launch(
            leak_basis,
            dim=d_max,
            inputs=[
                keep_old,
                b["kl"],
                b["col"],
                t["gsym"],
                b["q"],
                F(cfg.leakage_context_bins),
                b["nb"],
                b["nk"],
                b["chol"],
                b["coef"],
                b["ginv"],
                b["own_metric"],
                b["n_det"],
                b["go"],
            ],
            device=dev,
        )
        wp.launch_tiled(
            leak_metric,
            dim=(d_max, self._n_parts),
            inputs=[
                b["nb"],
                b["nk"],
                b["coef"],
                b["ginv"],
                b["ap"],
                b["asym"],
                t["norms"],
                b["n_det"],
                b["go"],
                b["part_val"],
                b["part_idx"],
            ],
            block_dim=METRIC_BLOCK,
            device=dev,
        )
        wp.launch_tiled(
            leak_argmax,
            dim=d_max,
            inputs=[
                b["part_val"],
                b["part_idx"],
                b["n_det"],
                b["go"],
                self._n_atoms,
                b["best_val"],
                b["best_idx"],
            ],
            block_dim=ARGMAX_BLOCK,
            device=dev,
        )
        wp.launch(
            leak_decide,
            dim=d_max,
            inputs=[
                b["det"],
                keep_old,
                b["nb"],
                b["nk"],
                b["col"],
                t["gsym"],
                b["q"],
                b["coef"],
                b["ap"],
                b["asym"],
                t["norms"],
                t["atoms_t"],
                t["sym"],
                b["zoom_l"],
                b["own_metric"],
                b["best_val"],
                b["best_idx"],
                wp.vec2d(cfg.leakage_margin, cfg.leakage_peak_fraction),
                b["chol1"],
                b["x1"],
                b["n_det"],
                b["go"],
                keep_new,
                b["changed"],
            ],
            device=dev,
        )

    def _enqueue_pack(self, keep: wp.array) -> None:
        """``ghosts_pack`` of the detections with the flags ``keep`` into ``out``."""
        cfg, radar, b = self.config, self.radar, self._b
        wp.launch(
            ghosts_pack,
            dim=cfg.max_detections,
            inputs=[
                b["det"],
                keep,
                b["n_det"],
                b["changed"],
                b["rounds"],
                int(cfg.ghost_suppression),
                F(radar.bin_m),
                F(radar.profile_noise_var),
                wp.vec2d(cfg.shadow_angle_rad, cfg.shadow_gap_m),
                b["out"],
            ],
            device=self.device,
        )
