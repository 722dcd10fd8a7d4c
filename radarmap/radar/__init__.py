"""The radar front end: beam-sweep IQ synthesis (eq. (1)), per-beam OFDM correlation and
range-angle detection with multi-bounce ghost suppression."""

from radarmap.radar.config import RadarConfig
from radarmap.radar.correlation import correlate, correlate_numpy
from radarmap.radar.detection import Detections, Detector, DetectorConfig, suppress_ghosts
from radarmap.radar.pipeline import Frontend, single_path_accuracy, two_way_path, wall_echo
from radarmap.radar.synthesis import Sweep, channel_response, synthesize_sweep

__all__ = [
    "Detections",
    "Detector",
    "DetectorConfig",
    "Frontend",
    "RadarConfig",
    "Sweep",
    "channel_response",
    "correlate",
    "correlate_numpy",
    "single_path_accuracy",
    "suppress_ghosts",
    "synthesize_sweep",
    "two_way_path",
    "wall_echo",
]
