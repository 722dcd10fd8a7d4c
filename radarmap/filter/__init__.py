"""The EK-PHD filter of the paper, as small composable parts over numpy arrays."""

from radarmap.filter.birth import MeasurementDrivenBirth
from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import (
    RangeBearingModel,
    ReflectorTransition,
    ScattererTransition,
    wrap_angle,
)
from radarmap.filter.phd import (
    BatchStepResult,
    EKPHDFilter,
    FilterState,
    GatedStepper,
    NumpyBatchStepper,
    StepResult,
    step_batch,
)
from radarmap.filter.predictor import PhdPredictor
from radarmap.filter.reducer import MixtureReducer
from radarmap.filter.updater import PhdUpdater, UpdateResult
from radarmap.filter.vectorized import VectorizedBatchStepper

__all__ = [
    "BatchStepResult",
    "EKPHDFilter",
    "FilterState",
    "GatedStepper",
    "GaussianMixture",
    "MeasurementDrivenBirth",
    "MixtureReducer",
    "NumpyBatchStepper",
    "PhdConfig",
    "PhdPredictor",
    "PhdUpdater",
    "RangeBearingModel",
    "ReflectorTransition",
    "ScattererTransition",
    "StepResult",
    "UpdateResult",
    "VectorizedBatchStepper",
    "step_batch",
    "wrap_angle",
]
