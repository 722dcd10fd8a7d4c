"""The paths JSON format: how radarmap stores traced paths and imports other ray tracers.

::

    {"carrier_hz": 30e9,
     "scene": {"walls": [[x1, y1, x2, y2], ...], "scatterers": [[x, y], ...]},
     "positions": [{"ue": [x, y, z],
                    "paths": [{"delay_s", "gain_re", "gain_im", "aod_az", "aod_el",
                               "aoa_az", "aoa_el", "bounces", "first_hit": [x, y, z]}, ...]},
                   ...]}

Angles are radians in the scene frame (azimuth from +x, elevation from the horizontal plane),
``delay_s`` is the round-trip delay, and ``gain_re + j gain_im`` is the complex baseband path
coefficient ``b_l`` *including* the carrier phase ``exp(-j 2 pi f_c tau)``. A tracer that
writes the passband coefficient (Sionna's raw ``Paths.a``) is read with
``carrier_phase_included=False``, which multiplies by ``exp(-j 2 pi f_c tau)``. The Sionna RT
2.2 fixture ``room_20cm.json.xz`` already includes it (its ``config.gain`` says so and its
single-bounce echoes satisfy ``arg(b e^{+j 2 pi f_c tau}) = arg Gamma``).

Unknown keys are ignored (Sionna's ``types``, ``hits``, ``objects``, ``config``, ...). A missing
required key raises :class:`PathsFormatError` naming it, e.g.
``positions[3].paths[0].delay_s: missing``. ``scene`` is optional for reading; its ``walls``
and ``scatterers`` default to empty. Files ending in ``.xz`` or ``.gz`` are decompressed.
"""

from __future__ import annotations

import gzip
import json
import lzma
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from radarmap.propagation.tracer import PathSet

__all__ = [
    "PATH_KEYS",
    "PathsDocument",
    "PathsFormatError",
    "load_paths",
    "paths_from_dict",
    "paths_to_dict",
    "save_paths",
]

PATH_KEYS = (
    "delay_s",
    "gain_re",
    "gain_im",
    "aod_az",
    "aod_el",
    "aoa_az",
    "aoa_el",
    "bounces",
    "first_hit",
)
"""The required keys of one path."""


class PathsFormatError(ValueError):
    """An invalid paths document; the message starts with the offending field's path."""


@dataclass(frozen=True)
class PathsDocument:
    """A paths file in memory: carrier, the scene's walls ``(W, 4)`` and scatterers ``(S, 2)``,
    the UE positions ``(K, 3)`` and one :class:`PathSet` per position."""

    carrier_hz: float
    walls: np.ndarray
    scatterers: np.ndarray
    ue: np.ndarray
    paths: list[PathSet]


def _get(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict):
        raise PathsFormatError(f"{where}: expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise PathsFormatError(f"{where + '.' if where else ''}{key}: missing")
    return obj[key]


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PathsFormatError(f"{where}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise PathsFormatError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _numbers(value: Any, length: int, where: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise PathsFormatError(f"{where}: expected a list of {length} numbers")
    return [_number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _rows(value: Any, width: int, where: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        raise PathsFormatError(f"{where}: expected a list")
    rows = [_numbers(v, width, f"{where}[{i}]") for i, v in enumerate(value)]
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def _pathset(items: Any, where: str, carrier_hz: float, phase_included: bool) -> PathSet:
    if not isinstance(items, (list, tuple)):
        raise PathsFormatError(f"{where}: expected a list")
    cols: dict[str, list] = {k: [] for k in PATH_KEYS}
    for j, item in enumerate(items):
        at = f"{where}[{j}]"
        for key in PATH_KEYS:
            value = _get(item, key, at)
            if key == "first_hit":
                cols[key].append(_numbers(value, 3, f"{at}.{key}"))
            else:
                cols[key].append(_number(value, f"{at}.{key}"))
    delay = np.asarray(cols["delay_s"], dtype=np.float64)
    gain = np.asarray(cols["gain_re"]) + 1j * np.asarray(cols["gain_im"], dtype=np.float64)
    if not phase_included:
        gain = gain * np.exp(-2j * np.pi * carrier_hz * delay)
    return PathSet(
        delay_s=delay,
        gain=gain.astype(np.complex128),
        aod_az=np.asarray(cols["aod_az"], dtype=np.float64),
        aod_el=np.asarray(cols["aod_el"], dtype=np.float64),
        aoa_az=np.asarray(cols["aoa_az"], dtype=np.float64),
        aoa_el=np.asarray(cols["aoa_el"], dtype=np.float64),
        bounces=np.asarray(cols["bounces"], dtype=np.int64),
        first_hit=np.asarray(cols["first_hit"], dtype=np.float64).reshape(-1, 3),
        kind=np.full(len(delay), -1, dtype=np.int64),
    )


def paths_from_dict(data: Any, carrier_phase_included: bool = True) -> PathsDocument:
    """Validate and read a paths document (see the module docstring)."""
    carrier = _number(_get(data, "carrier_hz", ""), "carrier_hz")
    if carrier <= 0:
        raise PathsFormatError(f"carrier_hz: must be > 0, got {carrier!r}")
    scene = data.get("scene", {})
    if not isinstance(scene, dict):
        raise PathsFormatError("scene: expected an object")
    walls = _rows(scene.get("walls", []), 4, "scene.walls")
    scatterers = _rows(scene.get("scatterers", []), 2, "scene.scatterers")
    positions = _get(data, "positions", "")
    if not isinstance(positions, (list, tuple)):
        raise PathsFormatError("positions: expected a list")
    ue, sets = [], []
    for k, pos in enumerate(positions):
        where = f"positions[{k}]"
        ue.append(_numbers(_get(pos, "ue", where), 3, f"{where}.ue"))
        items = _get(pos, "paths", where)
        sets.append(_pathset(items, f"{where}.paths", carrier, carrier_phase_included))
    return PathsDocument(
        carrier_hz=carrier,
        walls=walls,
        scatterers=scatterers,
        ue=np.asarray(ue, dtype=np.float64).reshape(-1, 3),
        paths=sets,
    )


def paths_to_dict(doc: PathsDocument) -> dict[str, Any]:
    """The JSON form of ``doc`` (the carrier phase is included in the gains)."""
    positions = []
    for ue, ps in zip(doc.ue, doc.paths, strict=True):
        paths = [
            {
                "delay_s": float(ps.delay_s[i]),
                "gain_re": float(ps.gain[i].real),
                "gain_im": float(ps.gain[i].imag),
                "aod_az": float(ps.aod_az[i]),
                "aod_el": float(ps.aod_el[i]),
                "aoa_az": float(ps.aoa_az[i]),
                "aoa_el": float(ps.aoa_el[i]),
                "bounces": int(ps.bounces[i]),
                "first_hit": [float(v) for v in ps.first_hit[i]],
            }
            for i in range(len(ps))
        ]
        positions.append({"ue": [float(v) for v in ue], "paths": paths})
    return {
        "carrier_hz": doc.carrier_hz,
        "scene": {"walls": doc.walls.tolist(), "scatterers": doc.scatterers.tolist()},
        "positions": positions,
    }


def _open_text(path: Path, mode: str):
    if path.suffix == ".xz":
        return lzma.open(path, mode + "t", encoding="utf-8")
    if path.suffix == ".gz":
        return gzip.open(path, mode + "t", encoding="utf-8")
    return path.open(mode, encoding="utf-8")


def load_paths(path: str | os.PathLike[str], carrier_phase_included: bool = True) -> PathsDocument:
    """Read a paths file (``.json``, ``.json.xz`` or ``.json.gz``)."""
    p = Path(path)
    try:
        with _open_text(p, "r") as f:
            data = json.load(f)
    except (OSError, lzma.LZMAError, json.JSONDecodeError) as exc:
        raise PathsFormatError(f"{p}: cannot read paths file: {exc}") from None
    return paths_from_dict(data, carrier_phase_included)


def save_paths(path: str | os.PathLike[str], doc: PathsDocument) -> None:
    """Write ``doc`` as JSON (compressed when the name ends in ``.xz`` or ``.gz``)."""
    with _open_text(Path(path), "w") as f:
        json.dump(paths_to_dict(doc), f)
