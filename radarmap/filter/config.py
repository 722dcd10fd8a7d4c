"""Parameters of the EK-PHD filter, with the paper's values as defaults (Sec. IV-A.2)."""

from dataclasses import dataclass, field
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class PhdConfig:
    """Every parameter of the paper's EK-PHD filter.

    Defaults are the paper's ray-tracing parameterisation, which the paper also uses on the
    single-bounce data: Sigma = diag(0.1 m^2, 0.01 rad^2), lambda_c = 1e-3, P_D = P_S = 0.9,
    P_B = 1e-3, pruning 1e-3, merging 50, capping 50, gating 4.6052 (chi-square, 2 dof, 90 %).

    ``merge_threshold`` is not defined by the paper. radarmap reads it as Vo and Ma's (2006)
    threshold U on the squared Mahalanobis distance (m_i - m_j)^T P_i^-1 (m_i - m_j) from the
    heaviest remaining component j; only components of the same landmark type are merged.

    ``reflector_jacobian`` selects the prediction Jacobian of reflector incidence points:
    ``"exact"`` is the derivative of f(m) = m + (v^T u(m)) u(m); ``"paper"`` is the paper's
    F = I + t du, which treats t = v^T u as a constant.

    ``extraction_threshold`` (not in the paper) is the PHD mass a birth's components must carry
    at a step to count as a landmark estimate there (Vo and Ma's 0.5).
    ``min_track_samples``: the paper removes trajectories of three samples or fewer, so 4.
    ``scatterer_weight_ratio`` and ``scatterer_min_aspect_deg`` (not in the paper): a birth is
    kept as a scatterer only when the scatterer hypothesis's average weight is this many times
    the reflector's, and when the UE saw it over at least this spread of bearings. The paper's
    rule is the plain maximum (1.0, 0 deg). A wall approached head-on has a fixed incidence
    point and fits both models equally well; these settle such ties on the wall (the paper's
    misclassification failure mode).

    :meth:`paper` returns these defaults; :meth:`matched` the same with Sigma set to the
    single-bounce data's noise; :meth:`tuned` radarmap's recommended settings for that data.
    """

    measurement_cov: np.ndarray = field(default_factory=lambda: np.diag([0.1, 0.01]))
    clutter_intensity: float = 1e-3
    detection_probability: float = 0.9
    survival_probability: float = 0.9
    birth_weight: float = 1e-3
    prune_threshold: float = 1e-3
    merge_threshold: float = 50.0
    max_components: int = 50
    gate_threshold: float = 4.6052
    extraction_threshold: float = 0.5
    min_track_samples: int = 4
    scatterer_weight_ratio: float = 1.0
    scatterer_min_aspect_deg: float = 0.0
    reflector_jacobian: Literal["exact", "paper"] = "exact"

    @classmethod
    def paper(cls, **overrides: object) -> "PhdConfig":
        """Every value as the paper gives it (Sec. IV-A.2)."""
        return cls(**overrides)

    @classmethod
    def matched(cls, **overrides: object) -> "PhdConfig":
        """The paper's values with Sigma = diag(0.01 m^2, 0.001 rad^2), the noise of the
        single-bounce data (Sec. IV-B)."""
        return cls(**{"measurement_cov": np.diag([0.01, 0.001]), **overrides})

    @classmethod
    def tuned(cls, **overrides: object) -> "PhdConfig":
        """radarmap's settings for the single-bounce data: matched Sigma; a 99.9 % gate
        (T_G = 13.82), since with a matched Sigma the paper's 90 % gate rejects one true
        detection in ten, and each rejection spawns a birth and breaks a track; Vo and Ma's
        merging threshold U = 4; and a landmark seen from a single direction (bearing spread
        under 10 degrees) taken for a wall, since a head-on wall and a point fit alike."""
        settings = {
            "measurement_cov": np.diag([0.01, 0.001]),
            "gate_threshold": 13.8155,
            "merge_threshold": 4.0,
            "scatterer_weight_ratio": 1.0,
            "scatterer_min_aspect_deg": 10.0,
        }
        return cls(**{**settings, **overrides})

    def __post_init__(self) -> None:
        cov = np.asarray(self.measurement_cov, dtype=np.float64)
        if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
            raise ValueError("measurement_cov: must be a finite 2x2 matrix")
        if not np.allclose(cov, cov.T) or np.any(np.linalg.eigvalsh(cov) <= 0):
            raise ValueError("measurement_cov: must be symmetric positive definite")
        object.__setattr__(self, "measurement_cov", cov)
        probabilities = {
            "detection_probability": self.detection_probability,
            "survival_probability": self.survival_probability,
        }
        for name, value in probabilities.items():
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name}: must be in (0, 1], got {value}")
        positive = {
            "clutter_intensity": self.clutter_intensity,
            "birth_weight": self.birth_weight,
            "merge_threshold": self.merge_threshold,
            "gate_threshold": self.gate_threshold,
            "extraction_threshold": self.extraction_threshold,
            "scatterer_weight_ratio": self.scatterer_weight_ratio,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: must be a finite number > 0, got {value}")
        if not (np.isfinite(self.prune_threshold) and self.prune_threshold >= 0.0):
            raise ValueError(f"prune_threshold: must be >= 0, got {self.prune_threshold}")
        if not (np.isfinite(self.scatterer_min_aspect_deg) and self.scatterer_min_aspect_deg >= 0):
            raise ValueError(
                f"scatterer_min_aspect_deg: must be >= 0, got {self.scatterer_min_aspect_deg}"
            )
        if int(self.max_components) < 1:
            raise ValueError(f"max_components: must be >= 1, got {self.max_components}")
        if int(self.min_track_samples) < 1:
            raise ValueError(f"min_track_samples: must be >= 1, got {self.min_track_samples}")
        if self.reflector_jacobian not in ("exact", "paper"):
            raise ValueError(
                f"reflector_jacobian: must be 'exact' or 'paper', got {self.reflector_jacobian!r}"
            )


def _raytrace(**overrides: object) -> PhdConfig:
    """``tuned`` with Sigma matched to the radar front end on ray-traced data: diag((5 cm)^2,
    (1 deg)^2). The detector measures single paths to ~1 cm / 0.2 deg and ray-traced echoes
    (multipath interference, corner and wall-end scattering) to 1.8 cm / 0.38 deg RMS; the
    Sigma is about 2.5 times those, so the gate absorbs the detector's bias on scatterers and
    edges (up to ~5 cm / 1.5 deg) while a neighbouring wall (10-40 cm offsets in the corridor)
    still starts its own track. Measured on the built-in corridor (docs/results/raytrace)."""
    settings = {"measurement_cov": np.diag([0.05**2, np.deg2rad(1.0) ** 2])}
    return PhdConfig.tuned(**{**settings, **overrides})


PRESETS = {
    "paper": PhdConfig.paper,
    "matched": PhdConfig.matched,
    "tuned": PhdConfig.tuned,
    "raytrace": _raytrace,
}


def preset_config(preset: str, **overrides: object) -> PhdConfig:
    """The parameters of a named preset (``paper``, ``matched``, ``tuned``, ``raytrace``), with
    overrides."""
    if preset not in PRESETS:
        raise ValueError(f"preset: must be one of {sorted(PRESETS)}, got {preset!r}")
    return PRESETS[preset](**overrides)
