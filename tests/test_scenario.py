"""Tests of radarmap.scenario: the JSON format, validation, the UE track, the built-in corridor."""

from __future__ import annotations

import copy
import itertools
import json
import math
from collections import Counter
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from radarmap.geometry import point_segment_distance, segments_intersect
from radarmap.scenario import (
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    scenario_from_dict,
)


def base_dict() -> dict[str, Any]:
    """A small valid scenario: a 2 m wide corridor closed at x = 10 by a glass wall."""
    return {
        "name": "box",
        "walls": [
            [0.0, -1.0, 10.0, -1.0],
            [0.0, 1.0, 10.0, 1.0],
            {"xy": [10.0, -1.0, 10.0, 1.0], "material": "glass"},
        ],
        "scatterers": [[10.0, 1.0]],
        "trajectory": {"waypoints": [[1.0, 0.0], [5.0, 0.0], [8.0, 0.5]], "step_m": 0.5},
        "max_range_m": 8.0,
    }


@pytest.fixture(scope="module")
def corridor() -> Scenario:
    return load_scenario("corridor")


# ---------------------------------------------------------------------------------------------
# Parsing, round trip, loading


def test_from_dict_fields() -> None:
    s = scenario_from_dict(base_dict())
    assert s.name == "box"
    assert s.walls.shape == (3, 4) and s.walls.dtype == np.float64
    assert s.materials == ("concrete", "concrete", "glass")
    np.testing.assert_array_equal(s.scatterers, [[10.0, 1.0]])
    np.testing.assert_array_equal(s.waypoints, [[1.0, 0.0], [5.0, 0.0], [8.0, 0.5]])
    assert s.step_m == 0.5
    assert s.max_range_m == 8.0
    assert not s.walls.flags.writeable


def test_optional_defaults() -> None:
    d = base_dict()
    del d["scatterers"], d["max_range_m"]
    s = scenario_from_dict(d)
    assert s.scatterers.shape == (0, 2)
    assert s.max_range_m == 10.0


def test_round_trip_small() -> None:
    s = scenario_from_dict(base_dict())
    d = s.to_dict()
    again = scenario_from_dict(json.loads(json.dumps(d)))
    assert again == s
    assert again.to_dict() == d


def test_round_trip_corridor(corridor: Scenario) -> None:
    d = corridor.to_dict()
    text = json.dumps(d)  # JSON-ready: no numpy scalars or arrays left
    again = scenario_from_dict(json.loads(text))
    assert again == corridor
    assert again.materials == corridor.materials


def test_equality_detects_differences() -> None:
    s = scenario_from_dict(base_dict())
    d = base_dict()
    d["walls"][0] = [0.0, -1.0, 10.0, -1.1]
    assert scenario_from_dict(d) != s
    d = base_dict()
    d["walls"][2]["material"] = "concrete"
    assert scenario_from_dict(d) != s


def test_unknown_keys_ignored() -> None:
    d = base_dict()
    d["description"] = "a box"
    d["colour"] = [1, 2, 3]
    d["trajectory"]["speed_mps"] = 1.2
    d["walls"][2]["thickness_m"] = 0.1
    assert scenario_from_dict(d) == scenario_from_dict(base_dict())


def test_load_from_file(tmp_path) -> None:
    path = tmp_path / "box.json"
    path.write_text(json.dumps(base_dict()), encoding="utf-8")
    assert load_scenario(path) == scenario_from_dict(base_dict())
    assert load_scenario(str(path)) == scenario_from_dict(base_dict())


def test_load_bad_json_names_the_file(tmp_path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{"name": "x", "walls": [', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"broken\.json: invalid JSON"):
        load_scenario(path)


def test_load_invalid_content_keeps_field_first(tmp_path) -> None:
    d = base_dict()
    d["walls"][1] = [1.0, 1.0, 1.0, 1.0]
    path = tmp_path / "degenerate.json"
    path.write_text(json.dumps(d), encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"^walls\[1\]: zero-length wall.*degenerate\.json"):
        load_scenario(path)


def test_load_json_nan_literal(tmp_path) -> None:
    path = tmp_path / "nan.json"
    path.write_text(
        json.dumps(base_dict()).replace("10.0, -1.0, 10.0, 1.0", "NaN, -1.0, 10.0, 1.0")
    )
    with pytest.raises(ScenarioError, match=r"^walls\[2\]\.xy\[0\]: expected a finite number"):
        load_scenario(path)


def test_unknown_name_lists_builtins() -> None:
    with pytest.raises(ScenarioError, match=r"no-such-scenario: .*built-in: .*corridor"):
        load_scenario("no-such-scenario")


def test_builtin_scenarios() -> None:
    names = builtin_scenarios()
    assert "corridor" in names
    assert names == sorted(names)
    for name in names:
        assert load_scenario(name).name == name


# ---------------------------------------------------------------------------------------------
# Validation: every error names its field


def _set(path: list[Any], value: Any):
    def mutate(d: dict[str, Any]) -> None:
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return mutate


def _delete(path: list[Any]):
    def mutate(d: dict[str, Any]) -> None:
        target = d
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return mutate


INVALID = [
    (_delete(["name"]), r"^name: missing"),
    (_set(["name"], 3), r"^name: expected a non-empty string"),
    (_set(["name"], ""), r"^name: expected a non-empty string"),
    (_delete(["walls"]), r"^walls: missing"),
    (_set(["walls"], {"a": 1}), r"^walls: expected a list"),
    (_set(["walls", 1], [0.0, 1.0, 10.0]), r"^walls\[1\]: expected 4 numbers"),
    (_set(["walls", 1], "0 1 10 1"), r"^walls\[1\]: expected \[x1, y1, x2, y2\]"),
    (_set(["walls", 0, 2], math.nan), r"^walls\[0\]\[2\]: expected a finite number"),
    (_set(["walls", 0, 3], math.inf), r"^walls\[0\]\[3\]: expected a finite number"),
    (_set(["walls", 0, 1], "-1.0"), r"^walls\[0\]\[1\]: expected a number"),
    (_set(["walls", 0, 1], True), r"^walls\[0\]\[1\]: expected a number"),
    (_set(["walls", 0, 1], None), r"^walls\[0\]\[1\]: expected a number"),
    (_delete(["walls", 2, "xy"]), r"^walls\[2\]\.xy: missing"),
    (_set(["walls", 2, "xy"], [10.0, -1.0, 10.0]), r"^walls\[2\]\.xy: expected 4 numbers"),
    (_set(["walls", 2, "xy", 1], -math.inf), r"^walls\[2\]\.xy\[1\]: expected a finite"),
    (_set(["walls", 2, "material"], 7), r"^walls\[2\]\.material: expected a non-empty string"),
    (_set(["walls", 1], [3.0, 1.0, 3.0, 1.0]), r"^walls\[1\]: zero-length wall"),
    (_set(["walls", 1], [3.0, 1.0, 3.0 + 1e-7, 1.0]), r"^walls\[1\]: zero-length wall"),
    (_set(["scatterers"], [[1.0, 2.0], [1.0]]), r"^scatterers\[1\]: expected 2 numbers"),
    (_set(["scatterers"], 5), r"^scatterers: expected a list"),
    (_set(["scatterers", 0, 1], math.nan), r"^scatterers\[0\]\[1\]: expected a finite"),
    (_set(["scatterers", 0, 0], "x"), r"^scatterers\[0\]\[0\]: expected a number"),
    (_delete(["trajectory"]), r"^trajectory: missing"),
    (_set(["trajectory"], [[1.0, 0.0]]), r"^trajectory: expected an object"),
    (_delete(["trajectory", "waypoints"]), r"^trajectory\.waypoints: missing"),
    (_set(["trajectory", "waypoints"], [[1.0, 0.0]]), r"^trajectory\.waypoints: need at least 2"),
    (_set(["trajectory", "waypoints"], []), r"^trajectory\.waypoints: need at least 2"),
    (
        _set(["trajectory", "waypoints"], [[1.0, 0.0], [2.0, 0.0], [2.0, 0.0]]),
        r"^trajectory\.waypoints\[2\]: repeats waypoints\[1\]",
    ),
    (
        _set(["trajectory", "waypoints", 1], [5.0, 0.0, 1.0]),
        r"^trajectory\.waypoints\[1\]: expected 2 numbers",
    ),
    (
        _set(["trajectory", "waypoints", 1, 0], math.inf),
        r"^trajectory\.waypoints\[1\]\[0\]: expected a finite",
    ),
    (_delete(["trajectory", "step_m"]), r"^trajectory\.step_m: missing"),
    (_set(["trajectory", "step_m"], 0.0), r"^trajectory\.step_m: must be > 0"),
    (_set(["trajectory", "step_m"], -0.1), r"^trajectory\.step_m: must be > 0"),
    (_set(["trajectory", "step_m"], math.nan), r"^trajectory\.step_m: expected a finite"),
    (_set(["trajectory", "step_m"], "0.1"), r"^trajectory\.step_m: expected a number"),
    (_set(["max_range_m"], 0), r"^max_range_m: must be > 0"),
    (_set(["max_range_m"], -5.0), r"^max_range_m: must be > 0"),
    (_set(["max_range_m"], math.inf), r"^max_range_m: expected a finite"),
    (_set(["max_range_m"], False), r"^max_range_m: expected a number"),
    (
        _set(["trajectory", "waypoints"], [[1.0, 0.0], [5.0, 0.0], [12.0, 0.0]]),
        r"^trajectory: segment 1 crosses walls\[2\]",
    ),
    (
        _set(["trajectory", "waypoints"], [[1.0, 0.0], [5.0, 0.0], [10.0, 0.0]]),
        r"^trajectory: segment 1 touches walls\[2\]",
    ),
    (
        _set(["trajectory", "waypoints"], [[1.0, 0.0], [1.0, 1.0], [5.0, 0.0]]),
        r"^trajectory: segment 0 touches walls\[1\]",
    ),
    (
        _set(["trajectory", "waypoints"], [[-2.0, 1.0], [-1.0, 1.0], [1.0, 1.0]]),
        r"^trajectory: segment 1 touches walls\[1\]",  # collinear overlap
    ),
    (_set(["scatterers"], [[3.0, 0.0]]), r"^scatterers\[0\]: lies on the trajectory \(segment 0\)"),
    (_set(["scatterers"], [[5.0, 0.0]]), r"^scatterers\[0\]: lies on the trajectory"),
]


@pytest.mark.parametrize(("mutate", "match"), INVALID)
def test_validation_errors(mutate, match: str) -> None:
    d = copy.deepcopy(base_dict())
    mutate(d)
    with pytest.raises(ScenarioError, match=match):
        scenario_from_dict(d)


def test_top_level_must_be_object() -> None:
    with pytest.raises(ScenarioError, match=r"^scenario: expected a JSON object"):
        scenario_from_dict([1, 2])  # type: ignore[arg-type]


def test_scatterer_near_but_off_track_is_fine() -> None:
    d = base_dict()
    d["scatterers"] = [[3.0, 1e-6]]
    assert scenario_from_dict(d).scatterers.shape == (1, 2)


def test_direct_construction_validates() -> None:
    good = scenario_from_dict(base_dict())
    with pytest.raises(ScenarioError, match=r"^walls\[0\]: zero-length wall"):
        Scenario(
            name="x",
            walls=np.array([[1.0, 1.0, 1.0, 1.0]]),
            materials=("concrete",),
            scatterers=np.zeros((0, 2)),
            waypoints=good.waypoints,
            step_m=0.1,
        )
    with pytest.raises(ScenarioError, match=r"^materials: expected one per wall"):
        Scenario(
            name="x",
            walls=good.walls,
            materials=("concrete",),
            scatterers=good.scatterers,
            waypoints=good.waypoints,
            step_m=0.1,
        )


def test_scenario_error_is_value_error() -> None:
    assert issubclass(ScenarioError, ValueError)


# ---------------------------------------------------------------------------------------------
# UE positions


def test_ue_positions_polyline_corner() -> None:
    s = Scenario(
        name="l",
        walls=np.zeros((0, 4)),
        materials=(),
        scatterers=np.zeros((0, 2)),
        waypoints=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]),
        step_m=0.5,
    )
    np.testing.assert_allclose(
        s.ue_positions(), [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]], atol=1e-12
    )
    # Arc length, not chord: 0.3 steps cross the corner at s = 0.9 -> 1.2.
    p = s.ue_positions(0.3)
    assert len(p) == 7
    np.testing.assert_allclose(p[3], [0.9, 0.0], atol=1e-12)
    np.testing.assert_allclose(p[4], [1.0, 0.2], atol=1e-12)
    np.testing.assert_allclose(p[-1], [1.0, 0.8], atol=1e-12)  # end (s = 2) not on the grid


def test_ue_positions_excludes_end_off_grid() -> None:
    d = base_dict()
    d["trajectory"]["waypoints"] = [[0.5, 0.0], [1.55, 0.0]]  # length 1.05
    s = scenario_from_dict(d)
    p = s.ue_positions(0.1)
    assert len(p) == 11
    np.testing.assert_allclose(p[-1], [1.5, 0.0], atol=1e-12)


def test_ue_positions_bad_step() -> None:
    s = scenario_from_dict(base_dict())
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ScenarioError, match=r"^step_m: must be > 0"):
            s.ue_positions(bad)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=2, max_size=6).filter(
        lambda pts: all(math.dist(a, b) > 1e-3 for a, b in itertools.pairwise(pts))
    ),
    st.floats(0.05, 5.0),
)
def test_ue_positions_properties(pts: list[tuple[float, float]], step: float) -> None:
    s = Scenario(
        name="p",
        walls=np.zeros((0, 4)),
        materials=(),
        scatterers=np.zeros((0, 2)),
        waypoints=np.array(pts),
        step_m=1.0,
    )
    p = s.ue_positions(step)
    length = s.track_length_m
    assert len(p) == math.floor((length + 1e-9) / step) + 1
    np.testing.assert_allclose(p[0], pts[0])
    chords = np.hypot(*np.diff(p, axis=0).T)
    assert np.all(chords <= step + 1e-9)  # a chord is never longer than its arc
    # Every position lies on the polyline.
    track = np.hstack([s.waypoints[:-1], s.waypoints[1:]])
    assert point_segment_distance(p, track).min(axis=1).max() < 1e-9


# ---------------------------------------------------------------------------------------------
# The built-in corridor


def test_corridor_track(corridor: Scenario) -> None:
    assert corridor.name == "corridor"
    assert corridor.track_length_m == pytest.approx(30.0, abs=1e-9)
    assert corridor.step_m == 0.1
    assert corridor.max_range_m == 10.0
    counts = {step: len(corridor.ue_positions(step)) for step in (1.0, 0.5, 0.1)}
    assert counts == {1.0: 31, 0.5: 61, 0.1: 301}
    assert len(corridor.ue_positions()) == 301
    end = corridor.ue_positions(1.0)[-1]
    np.testing.assert_allclose(end, corridor.waypoints[-1], atol=1e-9)


def test_corridor_in_paper_coordinates(corridor: Scenario) -> None:
    xy = corridor.walls.reshape(-1, 2)
    assert 55.0 <= xy[:, 0].min() and xy[:, 0].max() <= 98.0
    assert 32.0 <= xy[:, 1].min() and xy[:, 1].max() <= 40.0


def test_corridor_clearance(corridor: Scenario) -> None:
    p = corridor.ue_positions(0.1)
    dist = point_segment_distance(p, corridor.walls)
    nearest = dist.min(axis=1)
    assert nearest.min() >= 0.8 - 1e-9
    assert nearest.max() <= 1.5
    track = np.hstack([corridor.waypoints[:-1], corridor.waypoints[1:]])
    assert not segments_intersect(track, corridor.walls).any()


def test_corridor_walls_connect(corridor: Scenario) -> None:
    """Corners share exact endpoints: only the two free ends of the side corridor are loose."""
    ends = Counter(tuple(p) for p in corridor.walls.reshape(-1, 2).tolist())
    loose = sorted(p for p, n in ends.items() if n == 1)
    assert len(loose) == 2
    assert all(n <= 2 for n in ends.values())
    # No near-miss corners (two distinct endpoints closer than 1 cm).
    pts = np.array(list(ends))
    d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.01


def test_corridor_features(corridor: Scenario) -> None:
    lengths = np.hypot(
        corridor.walls[:, 2] - corridor.walls[:, 0], corridor.walls[:, 3] - corridor.walls[:, 1]
    )
    assert 20 <= len(corridor.walls) <= 45
    assert np.sum((lengths >= 1.0) & (lengths <= 2.0)) >= 3  # meter-level walls
    assert set(corridor.materials) >= {"concrete", "plasterboard", "glass"}
    assert Counter(corridor.materials).most_common(1)[0][0] == "concrete"
    assert 4 <= len(corridor.scatterers) <= 8
    # Most scatterers sit on wall corners.
    corners = corridor.walls.reshape(-1, 2)
    gap = np.hypot(*(corridor.scatterers[:, None, :] - corners[None, :, :]).transpose(2, 0, 1))
    assert np.sum(gap.min(axis=1) < 1e-9) >= 4


def test_corridor_end_walls_in_range(corridor: Scenario) -> None:
    """Behind the track start and beyond its end, a cross wall blocks the corridor within 10 m."""
    w = corridor.walls
    for point, ahead in ((corridor.waypoints[0], -1.0), (corridor.waypoints[-1], 1.0)):
        cross = (
            (np.abs(w[:, 0] - w[:, 2]) < 1e-9)  # north-south wall
            & (np.minimum(w[:, 1], w[:, 3]) < point[1])
            & (np.maximum(w[:, 1], w[:, 3]) > point[1])
            & (ahead * (w[:, 0] - point[0]) > 0.0)
            & (np.abs(w[:, 0] - point[0]) < 10.0)
        )
        assert cross.any()
