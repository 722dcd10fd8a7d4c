"""Radar parameters (the paper's Sec. IV-A) and the link budget of the IQ synthesis.

Waveform: 5G NR numerology mu = 3 at ``f_c = 30 GHz``: subcarrier spacing ``df = 120 kHz``,
``N = 3168`` active subcarriers (264 resource blocks, ``B = N df = 380.16 MHz``), ``M = 14``
QPSK symbols per beam. Arrays: TX and RX 16-element UCAs of radius 1.27 cm, beams at
``-180:2:178`` degrees.

Link budget (per subcarrier, thermal noise ``k T = -174 dBm/Hz``)::

    P_sc = P_tx - 10 log10(N)               = 23 - 35.0  = -12.0 dBm
    N_0  = -174 + 10 log10(df) + NF          = -174 + 50.8 + 10 = -113.2 dBm
    SNR_tx = P_sc / N_0                      = 101.2 dB

The synthesis works in noise units: ``y = sqrt(SNR_tx) H x + n`` with ``n ~ CN(0, 1)``, so the
per-subcarrier SNR of a path is ``SNR_tx |b|^2 |G_T|^2 |G_R|^2`` with ``G`` the beamformed
array gain including the element gain (:mod:`radarmap.radar.array`). Example: a concrete wall
at 2 m (``|b| = -82.2 dB``) seen on boresight with ``G_T = G_R = 12 dB (array) + 8.3 dB
(element)`` gives 59.6 dB per subcarrier and 106 dB after the coherent integration over
``M N`` samples; a plasterboard wall at 10 m about 30 dB less.

Range profile: IDFT over the subcarriers zero-padded ``P = 4`` times, bin spacing
``c / (2 P N df) = 9.86 cm`` (resolution ``c / (2 B) = 39.4 cm``), evaluated only over the
bins up to ``max_range_m`` plus a guard of ``guard_bins``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from radarmap.propagation.materials import C0

__all__ = ["RadarConfig"]

BOLTZMANN_DBM_HZ = -174.0
"""Thermal noise density in dBm/Hz."""


@dataclass(frozen=True)
class RadarConfig:
    """Every parameter of the beam sweep, the link budget and the range processing."""

    carrier_hz: float = 30e9
    subcarrier_spacing_hz: float = 120e3
    n_subcarriers: int = 3168
    n_symbols: int = 14
    n_elements: int = 16
    array_radius_m: float = 0.0127
    beam_step_deg: float = 2.0
    vertical_beamwidth_deg: float = 16.0
    vertical_sidelobe_db: float = 30.0
    tx_power_dbm: float = 23.0
    noise_figure_db: float = 10.0
    zero_pad: int = 4
    window: str = "hann"
    max_range_m: float = 10.0
    guard_bins: int = 4

    def __post_init__(self) -> None:
        for name in ("carrier_hz", "subcarrier_spacing_hz", "array_radius_m", "max_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        for name in ("n_subcarriers", "n_symbols", "n_elements", "zero_pad"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name}: must be an integer >= 1, got {getattr(self, name)!r}")
        if not 0 < self.beam_step_deg <= 90 or (360.0 / self.beam_step_deg) % 1:
            raise ValueError(f"beam_step_deg: must divide 360, got {self.beam_step_deg!r}")
        if self.window not in ("hann", "rect"):
            raise ValueError(f"window: must be 'hann' or 'rect', got {self.window!r}")

    @property
    def beams_rad(self) -> np.ndarray:
        """Beam azimuths ``-pi, -pi + step, ...`` (180 beams at 2 degrees)."""
        n = round(360.0 / self.beam_step_deg)
        return np.deg2rad(-180.0 + self.beam_step_deg * np.arange(n))

    @property
    def wavelength_m(self) -> float:
        """Carrier wavelength ``c / f_c``."""
        return C0 / self.carrier_hz

    @property
    def bandwidth_hz(self) -> float:
        """Occupied bandwidth ``N df``."""
        return self.n_subcarriers * self.subcarrier_spacing_hz

    @property
    def subcarrier_offsets_hz(self) -> np.ndarray:
        """Subcarrier frequencies relative to the carrier, ``(n - N/2) df``, n = 0..N-1."""
        return (np.arange(self.n_subcarriers) - self.n_subcarriers // 2) * (
            self.subcarrier_spacing_hz
        )

    @property
    def n_fft(self) -> int:
        """Zero-padded IDFT length ``P N``."""
        return self.zero_pad * self.n_subcarriers

    @property
    def bin_m(self) -> float:
        """Range-bin spacing ``c / (2 P N df)``."""
        return C0 / (2.0 * self.n_fft * self.subcarrier_spacing_hz)

    @property
    def n_bins(self) -> int:
        """Range bins evaluated: up to ``max_range_m`` plus the guard (at most ``P N``)."""
        return min(self.n_fft, math.ceil(self.max_range_m / self.bin_m) + 1 + self.guard_bins)

    @property
    def window_weights(self) -> np.ndarray:
        """Subcarrier window: Hann ``sin^2(pi (n + 1/2) / N)`` or rectangular ones."""
        n = np.arange(self.n_subcarriers)
        if self.window == "rect":
            return np.ones(self.n_subcarriers)
        return np.sin(np.pi * (n + 0.5) / self.n_subcarriers) ** 2

    @property
    def snr_tx_db(self) -> float:
        """``P_sc / N_0`` in dB (module docstring)."""
        p_sc = self.tx_power_dbm - 10.0 * math.log10(self.n_subcarriers)
        n0 = BOLTZMANN_DBM_HZ + 10.0 * math.log10(self.subcarrier_spacing_hz) + self.noise_figure_db
        return p_sc - n0

    @property
    def profile_noise_var(self) -> float:
        """Noise variance of one range-profile cell in noise units.

        ``Hhat[n]`` averages ``M`` samples of ``CN(0, 1) / x`` (``|x| = 1``): variance ``1/M``;
        the profile ``sum_n w_n Hhat[n] e^{...} / sum_n w_n`` has ``sum w^2 / (M (sum w)^2)``.
        """
        w = self.window_weights
        return float(np.sum(w**2) / (self.n_symbols * np.sum(w) ** 2))
