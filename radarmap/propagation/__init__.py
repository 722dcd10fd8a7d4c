"""Propagation: a 2-D image-method tracer, wall materials and the paths JSON format."""

from radarmap.propagation.materials import MATERIALS, reflection_coefficient
from radarmap.propagation.paths_io import (
    PathsDocument,
    PathsFormatError,
    load_paths,
    paths_from_dict,
    paths_to_dict,
    save_paths,
)
from radarmap.propagation.tracer import PathSet, TracerConfig, trace, trace_track

__all__ = [
    "MATERIALS",
    "PathSet",
    "PathsDocument",
    "PathsFormatError",
    "TracerConfig",
    "load_paths",
    "paths_from_dict",
    "paths_to_dict",
    "reflection_coefficient",
    "save_paths",
    "trace",
    "trace_track",
]
