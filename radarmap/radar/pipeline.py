"""The radar front end for one UE position: paths -> IQ sweep -> correlation -> detections,
and the single-path accuracy evaluation of the detector."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from radarmap.geometry import wrap_angle
from radarmap.propagation.materials import C0, reflection_coefficient
from radarmap.propagation.tracer import PathSet
from radarmap.radar.config import RadarConfig
from radarmap.radar.correlation import correlate
from radarmap.radar.detection import Detections, Detector
from radarmap.radar.synthesis import synthesize_sweep

__all__ = ["AccuracyReport", "Frontend", "single_path_accuracy", "wall_echo"]


class Frontend:
    """IQ synthesis, correlation (Warp or numpy) and detection with fixed configurations.

    ``detect_on_device``: correlate and detect with the Warp kernels on ``device``
    (:class:`radarmap.kernels.detection.DeviceDetector`, same detections as ``detector``), with
    only the detections coming back (float32 sweeps are correlated into the detector's
    preallocated :attr:`~radarmap.kernels.detection.DeviceDetector.inputs`, so every sweep
    replays one captured CUDA graph); the default detects in numpy on the host, which is faster
    on Warp's single-threaded CPU device.
    """

    def __init__(
        self,
        radar: RadarConfig | None = None,
        detector: Detector | None = None,
        backend: str = "warp",
        device: str = "cpu",
        detect_on_device: bool = False,
    ) -> None:
        self.radar = radar or RadarConfig()
        self.detector = detector or Detector(self.radar)
        self.backend = backend
        self.device = device
        self.detect_on_device = detect_on_device
        self._device_detector = None

    def sense(self, paths: PathSet, rng: np.random.Generator) -> Detections:
        """Detections of one beam sweep over ``paths``."""
        sweep = synthesize_sweep(paths, self.radar, rng)
        if self.detect_on_device:
            from radarmap.kernels.correlation import correlate_on_device
            from radarmap.kernels.detection import DeviceDetector

            if self._device_detector is None:
                self._device_detector = DeviceDetector(
                    self.radar, self.detector.config, self.device
                )
            h_d, r_d = correlate_on_device(
                sweep.y,
                sweep.x,
                self.radar.window_weights,
                self.radar.n_fft,
                self.radar.n_bins,
                self.device,
                out=self._device_detector.inputs if sweep.y.dtype == np.complex64 else None,
            )
            return self._device_detector.detect(h_d, r_d)
        h, r = correlate(sweep.y, sweep.x, self.radar, self.backend, self.device)
        return self.detector.detect(h, r)


def wall_echo(distance_m: float, azimuth_rad: float, carrier_hz: float = 30e9) -> PathSet:
    """The single-bounce echo of a concrete wall at normal incidence (image-source gain)."""
    tau = 2.0 * distance_m / C0
    gamma = reflection_coefficient("concrete", carrier_hz, 1.0)
    gain = C0 / carrier_hz / (4 * np.pi * 2 * distance_m) * gamma
    gain = gain * np.exp(-2j * np.pi * carrier_hz * tau)
    hit = [distance_m * np.cos(azimuth_rad), distance_m * np.sin(azimuth_rad), 0.0]
    return PathSet(
        delay_s=np.array([tau]),
        gain=np.atleast_1d(gain).astype(np.complex128),
        aod_az=np.array([azimuth_rad]),
        aod_el=np.zeros(1),
        aoa_az=np.array([azimuth_rad]),
        aoa_el=np.zeros(1),
        bounces=np.ones(1, dtype=np.int64),
        first_hit=np.array([hit]),
        kind=np.zeros(1, dtype=np.int64),
    )


def two_way_path(
    distance_m: float, aod_rad: float, aoa_rad: float, gain: complex, carrier_hz: float = 30e9
) -> PathSet:
    """One double-bounce path of round-trip delay ``2 distance_m / c`` that leaves at
    ``aod_rad`` and returns at ``aoa_rad`` (AoD != AoA: the leakage the detector suppresses);
    ``gain`` without the carrier phase, which is applied here."""
    tau = 2.0 * distance_m / C0
    return PathSet(
        delay_s=np.array([tau]),
        gain=np.array([gain * np.exp(-2j * np.pi * carrier_hz * tau)]),
        aod_az=np.array([aod_rad]),
        aod_el=np.zeros(1),
        aoa_az=np.array([aoa_rad]),
        aoa_el=np.zeros(1),
        bounces=np.full(1, 2),
        first_hit=np.zeros((1, 3)),
        kind=np.zeros(1, dtype=np.int64),
    )


@dataclass(frozen=True)
class AccuracyReport:
    """Errors of the strongest detection against single wall echoes."""

    trials: int
    missed: int
    range_rmse_m: float
    azimuth_rmse_rad: float
    range_errors_m: np.ndarray
    azimuth_errors_rad: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "trials": self.trials,
            "missed": self.missed,
            "range_rmse_m": self.range_rmse_m,
            "azimuth_rmse_deg": float(np.rad2deg(self.azimuth_rmse_rad)),
            "range_max_abs_m": float(np.max(np.abs(self.range_errors_m), initial=0.0)),
            "azimuth_max_abs_deg": float(
                np.rad2deg(np.max(np.abs(self.azimuth_errors_rad), initial=0.0))
            ),
        }


def single_path_accuracy(
    frontend: Frontend, trials: int, seed: int, min_m: float = 1.0, max_m: float = 10.0
) -> AccuracyReport:
    """Range and azimuth RMSE over random concrete wall echoes at ``U(min_m, max_m)`` and
    ``U(-pi, pi)`` through the full chain (IQ synthesis with noise, correlation, detection)."""
    rng = np.random.default_rng(seed)
    de, ae = [], []
    missed = 0
    for _ in range(trials):
        d = rng.uniform(min_m, max_m)
        az = rng.uniform(-np.pi, np.pi)
        dets = frontend.sense(wall_echo(d, az, frontend.radar.carrier_hz), rng)
        if len(dets) == 0:
            missed += 1
            continue
        de.append(dets.z[0, 0] - d)
        ae.append(float(wrap_angle(dets.z[0, 1] - az)))
    de_a, ae_a = np.asarray(de), np.asarray(ae)
    return AccuracyReport(
        trials=trials,
        missed=missed,
        range_rmse_m=float(np.sqrt(np.mean(de_a**2))) if len(de_a) else float("nan"),
        azimuth_rmse_rad=float(np.sqrt(np.mean(ae_a**2))) if len(ae_a) else float("nan"),
        range_errors_m=de_a,
        azimuth_errors_rad=ae_a,
    )
