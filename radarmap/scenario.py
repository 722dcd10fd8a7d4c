"""Indoor scenarios: walls, point scatterers and the UE track, loaded from JSON.

A scenario file looks like::

    {"name": "corridor",
     "walls": [[x1, y1, x2, y2], {"xy": [x1, y1, x2, y2], "material": "glass"}, ...],
     "scatterers": [[x, y], ...],
     "trajectory": {"waypoints": [[x, y], ...], "step_m": 0.1},
     "max_range_m": 10.0}

``scatterers`` (default: none), ``max_range_m`` (default 10 m) and a wall's ``material``
(default ``"concrete"``) are optional; unknown keys (``"description"``, ...) are ignored.
Coordinates are in metres. Every validation error is a :class:`ScenarioError` whose message
starts with the path of the offending field, for example ``walls[3]: zero-length wall``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from radarmap.geometry import point_on_segment, segment_lengths, segments_cross, segments_intersect

__all__ = [
    "DEFAULT_MATERIAL",
    "DEFAULT_MAX_RANGE_M",
    "MIN_WALL_LENGTH_M",
    "Scenario",
    "ScenarioError",
    "builtin_scenarios",
    "load_scenario",
    "scenario_from_dict",
]

DEFAULT_MATERIAL = "concrete"
DEFAULT_MAX_RANGE_M = 10.0
MIN_WALL_LENGTH_M = 1e-6
"""Walls shorter than this are degenerate; so are consecutive waypoints closer than this."""

_ON_TRACK_TOL_M = 1e-9
_BUILTIN_PACKAGE = "radarmap.scenarios"


class ScenarioError(ValueError):
    """An invalid scenario; the message starts with the offending field's path."""


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _finite_number(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{path}: expected a number, got {_type_name(value)} {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ScenarioError(f"{path}: expected a finite number, got {value!r}")
    return out


def _number_list(value: Any, path: str, length: int, what: str) -> list[float]:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"{path}: expected a list {what}, got {_type_name(value)}")
    if len(value) != length:
        raise ScenarioError(f"{path}: expected {length} numbers {what}, got {len(value)}")
    return [_finite_number(v, f"{path}[{i}]") for i, v in enumerate(value)]


def _list(value: Any, path: str) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(f"{path}: expected a list, got {_type_name(value)}")
    return list(value)


def _require(data: dict[str, Any], key: str, path: str) -> Any:
    if key not in data:
        raise ScenarioError(f"{path}: missing required key")
    return data[key]


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Scenario:
    """A 2-D indoor layout and UE track. Construction validates it (raises ScenarioError).

    ``walls`` ``(W, 4)`` rows ``x1, y1, x2, y2``; ``materials`` one string per wall;
    ``scatterers`` ``(S, 2)``; ``waypoints`` ``(P, 2)`` with ``P >= 2``, the UE track polyline;
    ``step_m`` the default sampling interval along the track; ``max_range_m`` the radar range.
    Arrays are stored as read-only float64 copies. Equality compares all fields by value.
    """

    name: str
    walls: np.ndarray
    materials: tuple[str, ...]
    scatterers: np.ndarray
    waypoints: np.ndarray
    step_m: float
    max_range_m: float = DEFAULT_MAX_RANGE_M

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ScenarioError(f"name: expected a non-empty string, got {self.name!r}")
        walls = _checked_array(self.walls, "walls", 4, "[x1, y1, x2, y2]")
        scatterers = _checked_array(self.scatterers, "scatterers", 2, "[x, y]")
        waypoints = _checked_array(self.waypoints, "trajectory.waypoints", 2, "[x, y]")
        materials = tuple(self.materials)
        if len(materials) != len(walls):
            raise ScenarioError(
                f"materials: expected one per wall ({len(walls)}), got {len(materials)}"
            )
        for i, m in enumerate(materials):
            if not isinstance(m, str) or not m:
                raise ScenarioError(f"walls[{i}].material: expected a non-empty string, got {m!r}")
        step_m = _positive(self.step_m, "trajectory.step_m")
        max_range_m = _positive(self.max_range_m, "max_range_m")
        _check_geometry(walls, scatterers, waypoints)
        object.__setattr__(self, "walls", _readonly(walls))
        object.__setattr__(self, "materials", materials)
        object.__setattr__(self, "scatterers", _readonly(scatterers))
        object.__setattr__(self, "waypoints", _readonly(waypoints))
        object.__setattr__(self, "step_m", step_m)
        object.__setattr__(self, "max_range_m", max_range_m)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scenario):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    @property
    def segment_lengths(self) -> np.ndarray:
        """Lengths ``(P - 1,)`` of the track segments in metres."""
        return np.hypot(*np.diff(self.waypoints, axis=0).T)

    @property
    def track_length_m(self) -> float:
        """Total length of the track polyline in metres."""
        return float(self.segment_lengths.sum())

    def ue_positions(self, step_m: float | None = None) -> np.ndarray:
        """UE positions ``(K, 2)`` at arc lengths ``0, step, 2 step, ...`` along the track.

        The end of the track is included only when it falls on that grid (within 1e-9 m).
        ``step_m`` defaults to ``self.step_m`` and must be a finite number > 0.
        """
        step = self.step_m if step_m is None else step_m
        if isinstance(step, bool) or not isinstance(step, (int, float, np.floating, np.integer)):
            raise ScenarioError(f"step_m: expected a number, got {_type_name(step)}")
        step = float(step)
        if not math.isfinite(step) or step <= 0.0:
            raise ScenarioError(f"step_m: must be > 0, got {step!r}")
        seg_len = self.segment_lengths
        cum = np.concatenate(([0.0], np.cumsum(seg_len)))
        total = cum[-1]
        count = math.floor((total + 1e-9) / step) + 1
        s = np.minimum(np.arange(count, dtype=np.float64) * step, total)
        idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg_len) - 1)
        frac = np.clip((s - cum[idx]) / seg_len[idx], 0.0, 1.0)
        wp = self.waypoints
        return wp[idx] + frac[:, None] * (wp[idx + 1] - wp[idx])

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict that :func:`scenario_from_dict` turns back into an equal Scenario."""
        return {
            "name": self.name,
            "walls": [
                {"xy": [float(v) for v in w], "material": m}
                for w, m in zip(self.walls, self.materials, strict=True)
            ],
            "scatterers": [[float(v) for v in p] for p in self.scatterers],
            "trajectory": {
                "waypoints": [[float(v) for v in p] for p in self.waypoints],
                "step_m": self.step_m,
            },
            "max_range_m": self.max_range_m,
        }


def _checked_array(value: Any, path: str, width: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{path}: expected rows of {width} numbers {what}: {exc}") from None
    if a.size == 0:
        a = a.reshape(0, width)
    if a.ndim != 2 or a.shape[1] != width:
        raise ScenarioError(f"{path}: expected shape (N, {width}) {what}, got {a.shape}")
    bad = np.nonzero(~np.isfinite(a).all(axis=1))[0]
    if bad.size:
        raise ScenarioError(f"{path}[{bad[0]}]: non-finite coordinate")
    return a


def _positive(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ScenarioError(f"{path}: expected a number, got {_type_name(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise ScenarioError(f"{path}: expected a finite number, got {value!r}")
    if out <= 0.0:
        raise ScenarioError(f"{path}: must be > 0, got {out!r}")
    return out


def _check_geometry(walls: np.ndarray, scatterers: np.ndarray, waypoints: np.ndarray) -> None:
    if len(waypoints) < 2:
        raise ScenarioError(
            f"trajectory.waypoints: need at least 2 waypoints, got {len(waypoints)}"
        )
    if len(walls):
        short = np.nonzero(segment_lengths(walls) < MIN_WALL_LENGTH_M)[0]
        if short.size:
            raise ScenarioError(f"walls[{short[0]}]: zero-length wall (shorter than 1e-6 m)")
    step_len = np.hypot(*np.diff(waypoints, axis=0).T)
    rep = np.nonzero(step_len < MIN_WALL_LENGTH_M)[0]
    if rep.size:
        i = int(rep[0]) + 1
        raise ScenarioError(f"trajectory.waypoints[{i}]: repeats waypoints[{i - 1}]")
    track = np.hstack([waypoints[:-1], waypoints[1:]])
    if len(walls):
        hits = segments_intersect(track, walls)
        if hits.any():
            seg, wall = (int(v) for v in np.argwhere(hits)[0])
            how = "crosses" if segments_cross(track[seg], walls[wall])[0, 0] else "touches"
            raise ScenarioError(f"trajectory: segment {seg} {how} walls[{wall}]")
    if len(scatterers):
        on = point_on_segment(scatterers, track, tol=_ON_TRACK_TOL_M)
        if on.any():
            sc, seg = (int(v) for v in np.argwhere(on)[0])
            raise ScenarioError(f"scatterers[{sc}]: lies on the trajectory (segment {seg})")


def _parse_wall(item: Any, path: str) -> tuple[list[float], str]:
    what = "[x1, y1, x2, y2]"
    if isinstance(item, dict):
        xy = _number_list(_require(item, "xy", f"{path}.xy"), f"{path}.xy", 4, what)
        material = item.get("material", DEFAULT_MATERIAL)
        if not isinstance(material, str) or not material:
            raise ScenarioError(
                f"{path}.material: expected a non-empty string, got {_type_name(material)}"
            )
        return xy, material
    if isinstance(item, (list, tuple)):
        return _number_list(item, path, 4, what), DEFAULT_MATERIAL
    raise ScenarioError(
        f'{path}: expected [x1, y1, x2, y2] or {{"xy": ..., "material": ...}}, '
        f"got {_type_name(item)}"
    )


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """Build and validate a Scenario from its JSON form (see the module docstring)."""
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario: expected a JSON object, got {_type_name(data)}")

    name = _require(data, "name", "name")
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"name: expected a non-empty string, got {_type_name(name)}")

    walls: list[list[float]] = []
    materials: list[str] = []
    for i, item in enumerate(_list(_require(data, "walls", "walls"), "walls")):
        xy, material = _parse_wall(item, f"walls[{i}]")
        walls.append(xy)
        materials.append(material)

    scatterers = [
        _number_list(p, f"scatterers[{i}]", 2, "[x, y]")
        for i, p in enumerate(_list(data.get("scatterers", []), "scatterers"))
    ]

    trajectory = _require(data, "trajectory", "trajectory")
    if not isinstance(trajectory, dict):
        raise ScenarioError(f"trajectory: expected an object, got {_type_name(trajectory)}")
    raw_wp = _list(
        _require(trajectory, "waypoints", "trajectory.waypoints"), "trajectory.waypoints"
    )
    waypoints = [
        _number_list(p, f"trajectory.waypoints[{i}]", 2, "[x, y]") for i, p in enumerate(raw_wp)
    ]
    step_m = _finite_number(
        _require(trajectory, "step_m", "trajectory.step_m"), "trajectory.step_m"
    )
    max_range_m = _finite_number(data.get("max_range_m", DEFAULT_MAX_RANGE_M), "max_range_m")

    return Scenario(
        name=name,
        walls=np.asarray(walls, dtype=np.float64).reshape(-1, 4),
        materials=tuple(materials),
        scatterers=np.asarray(scatterers, dtype=np.float64).reshape(-1, 2),
        waypoints=np.asarray(waypoints, dtype=np.float64).reshape(-1, 2),
        step_m=step_m,
        max_range_m=max_range_m,
    )


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``radarmap/scenarios/*.json``, sorted."""
    root = resources.files(_BUILTIN_PACKAGE)
    return sorted(
        entry.name[: -len(".json")]
        for entry in root.iterdir()
        if entry.name.endswith(".json") and entry.is_file()
    )


def _load_json_text(text: str, origin: str) -> Scenario:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{origin}: invalid JSON: {exc}") from None
    try:
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise ScenarioError(f"{exc} (in {origin})") from None


def load_scenario(source: str | os.PathLike[str]) -> Scenario:
    """Load a scenario from a JSON file path or by built-in name (see :func:`builtin_scenarios`).

    An existing file wins over a built-in of the same name. Anything else raises ScenarioError.
    """
    path = Path(source)
    if path.is_file():
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"{path}: cannot read scenario file: {exc}") from None
        return _load_json_text(text, str(path))
    names = builtin_scenarios()
    if isinstance(source, str) and source in names:
        text = resources.files(_BUILTIN_PACKAGE).joinpath(f"{source}.json").read_text("utf-8")
        return _load_json_text(text, f"built-in scenario {source!r}")
    raise ScenarioError(
        f"{os.fspath(source)}: not a scenario file nor a built-in scenario "
        f"(built-in: {', '.join(names) or 'none'})"
    )
