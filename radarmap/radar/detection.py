"""Range-angle detection on the beam x range map, and multi-bounce ghost suppression.

For one target of amplitude ``alpha`` at delay ``tau`` and azimuth ``phi`` (AoD = AoA), the
correlation output (:mod:`radarmap.radar.correlation`) is separable::

    r[b, k] = alpha A_b(phi) W(k - k_0),   A_b(phi) = |f_b^H a(phi)|^2,   k_0 = tau df P N

(``a(phi)^H f_b = conj(f_b^H a(phi))``, so the two-way beam gain is real and positive) with ``W``
the window's normalised DTFT. The detector uses exactly this structure:

1. **Threshold** (noise referenced): ``|r|^2 > 10^{snr_db/10} sigma_r^2`` with the known cell
   noise variance ``sigma_r^2`` (:attr:`RadarConfig.profile_noise_var`); default 20 dB, i.e. a
   false-alarm probability ``e^{-100}`` per cell.
2. **Peaks**: 2-D local maxima over the 8 neighbours (beams wrap around).
3. **Sidelobe masking**: a peak ``j`` is dropped when a stronger peak ``i`` explains it,
   ``|r_j|^2 < 10^{margin/10} |r_i|^2 A_env(phi_j - phi_i) W_env(k_j - k_i)``; ``A_env`` and
   ``W_env`` are the two-way beam pattern (relative to the strongest beam, maximised over the
   target azimuth: the 16-element UCA's pattern changes with it, its two-way sidelobes reach
   -12 dB) and the window response maximised over sub-bin offsets (Hann: -31 dB).
4. **Range refinement**: parabolic interpolation of ``ln |r|^2`` over three bins, then again
   over ``+-0.1`` bin of a zoom DFT ``r(kappa) = sum_n w_n Hhat_n e^{j 2 pi n kappa / (P N)}``.
5. **Angle refinement**: the ML fit of the known beam pattern across ``2 J + 1`` beams at the
   refined range, ``phi = argmax |sum_b A_b(phi) r_b|^2 / sum_b A_b(phi)^2`` (grid of 0.05
   degrees within +-1 beam step, then parabolic).
6. **Covariance**: the CRB of a flat spectrum of bandwidth ``B`` plus model floors::

       sigma_d^2 = (c / 2)^2 3 / (2 pi^2 B^2 SNR) + floor_d^2
       sigma_phi^2 = theta_3dB^2 / (2.56 * 2 SNR) + floor_phi^2

   with ``SNR = |r|^2 / sigma_r^2`` and ``theta_3dB`` the two-way 3 dB beamwidth.

7. **Acceptance**: the beam-pattern fit quality ``rho = max metric / sum_b |r_b|^2`` must be
   at least ``min_fit`` (0.98: a single AoD = AoA target fits at ``rho ~ 1``; the leakage of
   paths with AoD != AoA through the product of two different beam gains fits worse), and the
   peak must lie within ``dynamic_range_db`` (45 dB) of the sweep's strongest peak (the link
   budget gives ~100 dB per cell, far beyond a real front end's spurious-free range; weak
   multi-bounce leakage lives 30-70 dB below the strongest echo).

Multi-bounce ghosts (:func:`suppress_ghosts`): the co-located sweep with the same TX and RX
beam already rejects paths with AoD != AoA (by the product of two beam gains); the remaining
ghosts are palindromic chains such as wall -> opposite wall -> wall, seen *behind* the first
echo in the same direction. A detection is dropped as a ghost when a stronger detection lies
within ``shadow_angle`` of its azimuth at a range shorter by more than ``shadow_gap``: the
nearer surface shadows everything behind it (no transmission is modelled).

**Leakage** (:meth:`Detector.suppress_leakage`, the most frequent artefact on ray-traced
data). Detections attributed to the path dominating their cell
(:func:`radarmap.frontend_cli.attribute_detections`) show that without this step about half
of all detections on the corridor are energy of paths with AoD != AoA seen through the two-way
beam pattern's sidelobes. The strongest is the double bounce wall -> opposite wall (AoD -90,
AoA +90 deg, range = corridor width): the product of two sidelobe gains peaks at fixed beam
offsets (+-14, +-40, +-65 deg from the walls' normals), 30-35 dB below the wall echoes, and
its local shape fits the AoD = AoA pattern to ``rho ~ 0.99``, so ``min_fit`` does not reject
it; the triple bounce wall -> end wall -> opposite wall (AoD = -AoA) is the paper's
triple-reflection ghost. By reciprocity a non-palindromic chain is always seen in both orders
with the same gain, so at its range bin the whole 180-beam profile is ``c * 2 Re(G_b(phi_1)
conj G_b(phi_2))`` with ``G_b = f_b^H a``, where a real target gives ``c |G_b(phi)|^2``. Each
detection, strongest first, is tested on the full profile at its range after projecting out
the symmetric atoms of the detections already accepted within ``leakage_context_bins``: it is
dropped when the best pair atom (1 degree grid, ``phi_1`` and ``phi_2`` at least
``leakage_min_split_deg`` = 20 degrees apart) explains more than ``leakage_margin`` = 2 times
the energy its own symmetric atom explains, and leaves less than ``leakage_peak_fraction`` of
the power at the detection's beam +-1. On the corridor at 1 m this removes ~85 % of the
leakage detections (220 -> 30) and no true wall, scatterer or wall-end detection; the pair
atoms of truly separate leakage score 10-4000 times the symmetric atom, true targets at most
~1 (near-symmetric pairs, excluded by the 20 degree split). Still open: at 0.1 m steps the
two remaining ghosts are the sidelobe (about 25 degrees off) of the palindromic triple bounce
wall -> opposite wall -> wall (AoD = AoA = the wall normal, 3.2-3.4 m), whose main lobe is
shadowed by the near wall; neither the pair test nor sidelobe masking removes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from radarmap.geometry import wrap_angle
from radarmap.propagation.materials import C0
from radarmap.radar.array import beam_gains, beamformers, steering
from radarmap.radar.config import RadarConfig

__all__ = ["Detections", "Detector", "DetectorConfig", "suppress_ghosts"]


@dataclass(frozen=True)
class DetectorConfig:
    """Detection thresholds, refinement and ghost-suppression settings."""

    snr_threshold_db: float = 20.0
    sidelobe_margin_db: float = 6.0
    fit_halfwidth_beams: int = 3
    range_floor_m: float = 0.01
    angle_floor_rad: float = float(np.deg2rad(0.2))
    max_detections: int = 64
    max_candidates: int = 128
    min_fit: float = 0.98
    dynamic_range_db: float = 45.0
    ghost_suppression: bool = True
    shadow_angle_rad: float = float(np.deg2rad(4.0))
    shadow_gap_m: float = 0.3
    leakage_suppression: bool = True
    leakage_grid_deg: float = 1.0
    leakage_min_split_deg: float = 20.0
    leakage_margin: float = 2.0
    leakage_peak_fraction: float = 0.2
    leakage_context_bins: float = 4.0


@dataclass(frozen=True)
class Detections:
    """Detections of one sweep, strongest first.

    ``z`` ``(D, 2)`` ``[range_m, azimuth_rad]``; ``cov`` ``(D, 2, 2)``; ``snr`` ``(D,)`` linear
    peak SNR of the cell; ``beam``/``bin`` ``(D,)`` the grid peak.
    """

    z: np.ndarray
    cov: np.ndarray
    snr: np.ndarray
    beam: np.ndarray
    bin: np.ndarray
    fit: np.ndarray

    def __len__(self) -> int:
        return len(self.z)

    @classmethod
    def empty(cls) -> Detections:
        """No detections."""
        return cls(
            np.zeros((0, 2)),
            np.zeros((0, 2, 2)),
            np.zeros(0),
            np.zeros(0, np.intp),
            np.zeros(0, np.intp),
            np.zeros(0),
        )

    def select(self, keep: np.ndarray) -> Detections:
        """The detections where ``keep`` (bool or indices)."""
        return Detections(
            self.z[keep],
            self.cov[keep],
            self.snr[keep],
            self.beam[keep],
            self.bin[keep],
            self.fit[keep],
        )


def _parabolic(lm: np.ndarray, l0: np.ndarray, lp: np.ndarray) -> np.ndarray:
    """Vertex offset in ``[-1, 1]`` of the parabola through ``(-1, lm), (0, l0), (1, lp)``."""
    den = lm - 2.0 * l0 + lp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (lm - lp) / den, 0.0)
    return np.clip(np.nan_to_num(off), -1.0, 1.0)


class Detector:
    """Detection for one :class:`RadarConfig` (beam patterns and window response precomputed)."""

    def __init__(self, radar: RadarConfig, config: DetectorConfig | None = None) -> None:
        self.radar = radar
        self.config = config or DetectorConfig()
        self.f = beamformers(radar)
        self.beams = radar.beams_rad
        self._w = radar.window_weights
        self._wsum = float(np.sum(self._w))
        # |W(delta)|^2 of the window on a 0.05 bin grid (interpolated by _window_power).
        self._dgrid = np.arange(0.0, radar.n_bins + 1.0, 0.05)
        n = np.arange(radar.n_subcarriers)
        resp = np.empty(len(self._dgrid))
        for lo in range(0, len(self._dgrid), 512):
            e = np.exp(2j * np.pi * np.outer(self._dgrid[lo : lo + 512], n) / radar.n_fft)
            resp[lo : lo + 512] = np.abs(e @ self._w) / self._wsum
        self._wpow = resp**2
        self._range_lobe = float(self._dgrid[np.argmax(np.diff(self._wpow) > 0)])
        # Two-way pattern: 3 dB width and first null (the main lobe's half-width).
        fine = np.deg2rad(np.linspace(0.0, 40.0, 4001))
        mid = len(self.beams) // 2
        p = np.abs(beam_gains(radar, self.f[mid : mid + 1], self.beams[mid] + fine))[0] ** 4
        self._bw3 = float(2 * fine[np.argmax(p < 0.5 * p[0])])
        self._beam_lobe = float(fine[np.argmax(np.diff(p) > 0)])

    def _window_power(self, delta: np.ndarray) -> np.ndarray:
        return np.interp(np.abs(delta), self._dgrid, self._wpow)

    def _zoom(self, h_rows: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """``r(kappa)`` for rows ``(D, N)`` of ``Hhat`` at fractional bins ``(D, J)``."""
        n = np.arange(self.radar.n_subcarriers)
        e = np.exp(2j * np.pi * kappa[..., None] * n / self.radar.n_fft)
        return np.einsum("dn,djn->dj", h_rows * self._w, e) / self._wsum

    def _candidates(self, power: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid peaks above the noise threshold, strongest first: ``(beam, bin)``."""
        n_k = power.shape[1]
        thr = self.radar.profile_noise_var * 10.0 ** (self.config.snr_threshold_db / 10.0)
        peak = power > thr
        padded = np.pad(power, ((0, 0), (1, 1)), constant_values=-np.inf)
        for db in (-1, 0, 1):
            rolled = np.roll(padded, db, axis=0)
            for dk in (-1, 0, 1):
                if db or dk:
                    peak &= power >= rolled[:, 1 + dk : 1 + dk + n_k]
        peak[:, 0] = peak[:, -1] = False
        bi, ki = np.nonzero(peak)
        order = np.argsort(-power[bi, ki], kind="stable")[: self.config.max_candidates]
        return bi[order], ki[order]

    def _refine_range(
        self, h: np.ndarray, power: np.ndarray, bi: np.ndarray, ki: np.ndarray
    ) -> np.ndarray:
        lg = np.log(np.maximum(power, 1e-300))
        k1 = ki + _parabolic(lg[bi, ki - 1], lg[bi, ki], lg[bi, ki + 1])
        zoom = self._zoom(h[bi].astype(np.complex128), k1[:, None] + np.array([-0.1, 0.0, 0.1]))
        lz = np.log(np.abs(zoom) ** 2 + 1e-300)
        return k1 + 0.1 * _parabolic(lz[:, 0], lz[:, 1], lz[:, 2])

    def _refine_angle(
        self, h: np.ndarray, bi: np.ndarray, kappa: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """ML azimuth and the fit quality ``rho = max metric / sum |r_b|^2`` in ``[0, 1]``."""
        radar, n_b = self.radar, len(self.beams)
        j = np.arange(-self.config.fit_halfwidth_beams, self.config.fit_halfwidth_beams + 1)
        rows = (bi[:, None] + j[None, :]) % n_b  # (D, 2J+1)
        n = np.arange(radar.n_subcarriers)
        e = np.exp(2j * np.pi * kappa[:, None] * n / radar.n_fft) * self._w / self._wsum
        r_fit = np.einsum("djn,dn->dj", h[rows].astype(np.complex128), e)
        step = 2 * np.pi / n_b
        grid = np.linspace(-step, step, 2 * round(np.rad2deg(step) / 0.05) + 1)
        phis = self.beams[bi][:, None] + grid[None, :]  # (D, G)
        g = np.abs(np.einsum("djk,dgk->djg", np.conj(self.f[rows]), steering(radar, phis))) ** 2
        metric = np.abs(np.einsum("djg,dj->dg", g, r_fit)) ** 2 / np.sum(g**2, axis=1)
        d = np.arange(len(bi))
        gi = np.clip(np.argmax(metric, axis=1), 1, len(grid) - 2)
        lm, l0, lp = (np.log(metric[d, gi + o] + 1e-300) for o in (-1, 0, 1))
        off = (grid[1] - grid[0]) * _parabolic(lm, l0, lp)
        rho = metric[d, gi] / np.maximum(np.sum(np.abs(r_fit) ** 2, axis=1), 1e-300)
        return wrap_angle(self.beams[bi] + grid[gi] + off), rho

    def _unmasked(
        self, bi: np.ndarray, ki: np.ndarray, pw: np.ndarray, kappa: np.ndarray, phi: np.ndarray
    ) -> np.ndarray:
        """Peaks not explained by the sidelobes of a stronger peak (step 3, module doc)."""
        g = np.abs(np.conj(self.f[bi]) @ steering(self.radar, phi).T) ** 4  # (j, i)
        own = np.diag(g)
        pred = pw[None, :] * g / own[None, :]
        pred *= (
            self._window_power(ki[:, None] - kappa[None, :])
            / self._window_power(ki - kappa)[None, :]
        )
        dphi = np.abs(wrap_angle(self.beams[bi][:, None] - phi[None, :]))
        main = (dphi < self._beam_lobe) & (np.abs(ki[:, None] - kappa[None, :]) < self._range_lobe)
        stronger = np.tril(np.ones((len(bi), len(bi)), dtype=bool), -1)
        margin = 10.0 ** (self.config.sidelobe_margin_db / 10.0)
        return ~((pw[:, None] < margin * pred) & stronger & ~main).any(axis=1)

    def detect(self, h: np.ndarray, r: np.ndarray) -> Detections:
        """Detections from ``Hhat`` ``(B, N)`` and the range profile ``r`` ``(B, K)``."""
        radar, cfg = self.radar, self.config
        power = r.real.astype(np.float64) ** 2 + r.imag.astype(np.float64) ** 2
        bi, ki = self._candidates(power)
        if len(bi) == 0:
            return Detections.empty()
        pw = power[bi, ki]
        kappa = self._refine_range(h, power, bi, ki)
        phi, rho = self._refine_angle(h, bi, kappa)
        keep = self._unmasked(bi, ki, pw, kappa, phi) & (rho >= cfg.min_fit)
        keep &= kappa * radar.bin_m <= radar.max_range_m
        keep &= pw >= pw[0] * 10.0 ** (-cfg.dynamic_range_db / 10.0)
        snr = pw / radar.profile_noise_var
        cov = self.covariance(snr)
        dets = Detections(np.column_stack((kappa * radar.bin_m, phi)), cov, snr, bi, ki, rho)
        dets = dets.select(np.flatnonzero(keep)[: cfg.max_detections])
        if cfg.leakage_suppression:
            dets = self.suppress_leakage(h, dets)
        return suppress_ghosts(dets, cfg) if cfg.ghost_suppression else dets

    def covariance(self, snr: np.ndarray) -> np.ndarray:
        """Step 6: ``(D, 2, 2)`` covariances of detections of linear peak SNR ``snr``."""
        cfg, radar = self.config, self.radar
        var_d = (C0 / 2) ** 2 * 3.0 / (2 * np.pi**2 * radar.bandwidth_hz**2 * snr)
        var_a = self._bw3**2 / (2.56 * 2.0 * snr)
        cov = np.zeros((len(snr), 2, 2))
        cov[:, 0, 0] = var_d + cfg.range_floor_m**2
        cov[:, 1, 1] = var_a + cfg.angle_floor_rad**2
        return cov

    def _pair_atoms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Symmetric atoms ``|G_b(phi)|^2`` ``(B, A)`` on the leakage grid, and the asymmetric
        time-reversed pair atoms ``2 Re(G_b(phi_1) conj G_b(phi_2))`` ``(P, B)`` float32 with
        their grid indices ``(P, 2)`` (built once)."""
        if not hasattr(self, "_pairs"):
            cfg = self.config
            grid = np.deg2rad(np.arange(-180.0, 180.0, cfg.leakage_grid_deg))
            g = beam_gains(self.radar, self.f, grid)  # (B, A)
            n = len(grid)
            i, j = np.triu_indices(n, 1)
            split = np.minimum(j - i, n - (j - i)) * cfg.leakage_grid_deg
            i, j = i[split >= cfg.leakage_min_split_deg], j[split >= cfg.leakage_min_split_deg]
            atoms = np.empty((len(i), g.shape[0]), dtype=np.float32)
            for lo in range(0, len(i), 8192):
                sl = slice(lo, lo + 8192)
                atoms[sl] = (2.0 * np.real(g[:, i[sl]] * np.conj(g[:, j[sl]]))).T
            self._pairs = (np.abs(g) ** 2, atoms, np.column_stack((i, j)))
            self._pair_norms = np.einsum("pb,pb->p", atoms, atoms).astype(np.float64)
        return self._pairs

    def suppress_leakage(self, h: np.ndarray, dets: Detections) -> Detections:
        """Drop detections that a time-reversed pair of paths with AoD != AoA explains (module
        docstring, *Leakage*); strongest first, each tested against the profile left after the
        accepted detections near its range."""
        if len(dets) == 0:
            return dets
        cfg, radar, n_b = self.config, self.radar, len(self.beams)
        sym, atoms, _ = self._pair_atoms()
        norms = self._pair_norms
        kappa = dets.z[:, 0] / radar.bin_m
        n = np.arange(radar.n_subcarriers)
        e = np.exp(2j * np.pi * n[:, None] * kappa[None, :] / radar.n_fft) * self._w[:, None]
        prof = (h.astype(np.complex128) @ e).T / self._wsum  # (D, B): r_b(kappa_d)
        step = np.deg2rad(cfg.leakage_grid_deg)
        accepted: list[int] = []
        keep = np.ones(len(dets), dtype=bool)
        for d in range(len(dets)):
            p = prof[d]
            near = [a for a in accepted if abs(kappa[a] - kappa[d]) <= cfg.leakage_context_bins]
            cols = [sym[:, round((dets.z[a, 1] + np.pi) / step) % sym.shape[1]] for a in near]
            s = np.column_stack(cols) if cols else np.zeros((n_b, 0))
            own = sym[:, round((dets.z[d, 1] + np.pi) / step) % sym.shape[1]]

            def residual(basis: np.ndarray, p: np.ndarray = p) -> np.ndarray:
                if basis.shape[1] == 0:
                    return p
                coef, *_ = np.linalg.lstsq(basis, p, rcond=None)
                return p - basis @ coef

            r0 = residual(s)
            ar = atoms @ np.column_stack((r0.real, r0.imag)).astype(np.float32)
            if s.shape[1]:
                gram = np.linalg.inv(s.T @ s)
                a_s = atoms @ s.astype(np.float32)
                proj = np.einsum("pi,ij,pj->p", a_s, gram, a_s)
            else:
                proj = 0.0
            metric = np.sum(ar.astype(np.float64) ** 2, axis=1) / np.maximum(norms - proj, 1e-30)
            best = int(np.argmax(metric))
            own_r = residual(s, own.astype(np.complex128)).real
            own_metric = np.abs(own_r @ r0) ** 2 / max(float(own_r @ own_r), 1e-30)
            local = (int(dets.beam[d]) + np.arange(-1, 2)) % n_b
            r1 = residual(np.column_stack((s, atoms[best].astype(np.float64))))
            explained = np.sum(np.abs(r1[local]) ** 2) < cfg.leakage_peak_fraction * np.sum(
                np.abs(r0[local]) ** 2
            )
            keep[d] = not (metric[best] > cfg.leakage_margin * own_metric and explained)
            if keep[d]:
                accepted.append(d)
        return dets.select(keep)


def suppress_ghosts(dets: Detections, cfg: DetectorConfig) -> Detections:
    """Drop detections shadowed by a stronger, nearer one in the same direction (module doc)."""
    if len(dets) < 2:
        return dets
    rng_m, az = dets.z[:, 0], dets.z[:, 1]
    close = np.abs(wrap_angle(az[:, None] - az[None, :])) < cfg.shadow_angle_rad
    nearer = rng_m[None, :] < rng_m[:, None] - cfg.shadow_gap_m
    stronger = dets.snr[None, :] > dets.snr[:, None]
    return dets.select(~(close & nearer & stronger).any(axis=1))
