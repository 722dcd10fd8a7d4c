"""Tests of radarmap.measurement (the single-bounce model) and the geometry it relies on."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from radarmap.geometry import (
    foot_of_perpendicular,
    occluded,
    point_on_segment,
    point_segment_distance,
    segments_cross,
    segments_intersect,
    wrap_angle,
)
from radarmap.landmark import LandmarkType
from radarmap.measurement import Scan, SingleBounceModel, VisibleLandmarks, simulate_scans
from radarmap.scenario import Scenario, load_scenario

EXACT = SingleBounceModel(noise_cov=np.diag([1e-20, 1e-20]))


def make(
    walls: list[list[float]],
    scatterers: list[list[float]] | None = None,
    max_range_m: float = 10.0,
    waypoints: list[list[float]] | None = None,
) -> Scenario:
    return Scenario(
        name="test",
        walls=np.array(walls, dtype=float).reshape(-1, 4),
        materials=("concrete",) * len(walls),
        scatterers=np.array(scatterers or [], dtype=float).reshape(-1, 2),
        waypoints=np.array(waypoints or [[0.5, -3.0], [9.5, -3.0]]),
        step_m=0.5,
        max_range_m=max_range_m,
    )


@pytest.fixture(scope="module")
def corridor() -> Scenario:
    return load_scenario("corridor")


# ---------------------------------------------------------------------------------------------
# Geometry helpers


def test_wrap_angle() -> None:
    a = wrap_angle([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi + 0.1, -np.pi - 0.1])
    np.testing.assert_allclose(a, [0.0, np.pi, np.pi, np.pi, np.pi, 0.1, np.pi - 0.1], atol=1e-12)
    x = np.linspace(-20, 20, 10001)
    w = wrap_angle(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-9)


def test_foot_of_perpendicular() -> None:
    feet, along = foot_of_perpendicular([3.0, 4.0], [[0, 0, 10, 0], [0, 0, 0, 2], [2, 2, 4, 4]])
    np.testing.assert_allclose(feet, [[3, 0], [0, 4], [3.5, 3.5]], atol=1e-12)
    np.testing.assert_allclose(along, [3.0, 4.0, 1.5 * math.sqrt(2)], atol=1e-12)


def test_segments_cross_and_intersect() -> None:
    a = [[0, 0, 2, 2]]
    # proper cross / collinear touch / collinear overlap / apart / T-junction / interior cross
    b = [[0, 2, 2, 0], [2, 2, 3, 3], [1, 1, 3, 3], [3, 0, 4, 0], [0, 1, 1, 1], [0, 1, 2, 1]]
    np.testing.assert_array_equal(segments_cross(a, b)[0], [1, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(segments_intersect(a, b)[0], [1, 1, 1, 0, 1, 1])


def test_occluded_open_segment_semantics() -> None:
    walls = [[1, -1, 1, 1], [3, -1, 3, 1]]
    targets = [[2, 0], [4, 0], [3, 0], [1, 1]]
    # through wall 0 / through both / ends on wall 1 (but crosses wall 0) / ends on wall 0's end
    np.testing.assert_array_equal(occluded([0, 0], targets, walls), [True, True, True, False])
    # A ray through a wall endpoint is blocked, a ray along a wall is blocked.
    np.testing.assert_array_equal(occluded([0, 1], [[2, 1], [0.5, 1]], [[1, 1, 1, 3]]), [1, 0])
    np.testing.assert_array_equal(occluded([0, 0], [[4, 0]], [[1, 0, 2, 0]]), [True])
    ignore = np.array([[True, False], [False, True], [True, True], [False, False]])
    np.testing.assert_array_equal(
        occluded([0, 0], targets, walls, ignore), [False, True, False, False]
    )


def test_point_segment_distance() -> None:
    pts = [[0.0, 1.0], [3.0, 0.0], [-1.0, -1.0]]
    d = point_segment_distance(pts, [[0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 2.0]])
    np.testing.assert_allclose(d, [[1.0, 0.0], [1.0, 3.0], [math.sqrt(2)] * 2])


def test_point_on_segment() -> None:
    on = point_on_segment([[0, 0], [1, 0], [2, 0], [1, 1e-10], [1, 1e-8]], [[0, 0, 2, 0]])
    np.testing.assert_array_equal(on[:, 0], [True, True, True, True, False])


# ---------------------------------------------------------------------------------------------
# Visibility


def test_single_wall_in_front() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]])
    truth = EXACT.visible_landmarks(s, [3.0, 0.0])
    assert isinstance(truth, VisibleLandmarks)
    np.testing.assert_allclose(truth.xy, [[3.0, 2.0]], atol=1e-12)
    np.testing.assert_array_equal(truth.kind, [LandmarkType.REFLECTOR])
    assert truth.kind.dtype == np.int8
    np.testing.assert_array_equal(truth.source, [0])

    scan = EXACT.scan(s, [3.0, 0.0], step=7, rng=np.random.default_rng(0))
    assert isinstance(scan, Scan)
    assert scan.step == 7
    np.testing.assert_array_equal(scan.ue_xy, [3.0, 0.0])
    np.testing.assert_allclose(scan.detections, [[2.0, np.pi / 2]], atol=1e-8)
    np.testing.assert_array_equal(scan.detection_source, [0])
    np.testing.assert_allclose(scan.detections_xy(), [[3.0, 2.0]], atol=1e-8)


def test_oblique_wall_foot() -> None:
    s = make([[0.0, 4.0, 4.0, 0.0]], waypoints=[[-3.0, -3.0], [-2.0, -3.0]])
    truth = EXACT.visible_landmarks(s, [0.0, 0.0])
    np.testing.assert_allclose(truth.xy, [[2.0, 2.0]], atol=1e-12)
    scan = EXACT.scan(s, [0.0, 0.0], 0, np.random.default_rng(0))
    np.testing.assert_allclose(scan.detections, [[math.sqrt(8), np.pi / 4]], atol=1e-8)


def test_ue_beyond_wall_end_sees_nothing() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]])
    for ue in ([10.5, 0.0], [-0.01, 0.0], [12.0, 1.0]):
        truth = EXACT.visible_landmarks(s, ue)
        assert len(truth) == 0 and truth.xy.shape == (0, 2)
        scan = EXACT.scan(s, ue, 0, np.random.default_rng(1))
        assert scan.detections.shape == (0, 2) and scan.detection_source.shape == (0,)
    # Endpoints are included.
    assert len(EXACT.visible_landmarks(s, [10.0, 0.0])) == 1
    assert len(EXACT.visible_landmarks(s, [0.0, 0.0])) == 1


def test_wall_behind_ue_is_seen_at_azimuth() -> None:
    s = make([[0.0, -2.0, 10.0, -2.0], [-3.0, -5.0, -3.0, 5.0]], waypoints=[[1, 0], [2, 0]])
    scan = EXACT.scan(s, [1.0, 0.0], 0, np.random.default_rng(0))
    np.testing.assert_allclose(scan.detections[:, 0], [2.0, 4.0], atol=1e-8)
    # The true azimuth of the second is pi; tiny noise may wrap it to just above -pi.
    dz = wrap_angle(scan.detections[:, 1] - [-np.pi / 2, np.pi])
    np.testing.assert_allclose(dz, 0.0, atol=1e-8)
    truth = EXACT.visible_landmarks(s, [1.0, 0.0])
    az = np.arctan2(*(truth.xy - [1.0, 0.0]).T[::-1])
    np.testing.assert_allclose(az, [-np.pi / 2, np.pi], atol=1e-15)


def test_occlusion_by_second_wall() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0], [2.0, 1.0, 4.0, 1.0]])
    truth = EXACT.visible_landmarks(s, [3.0, 0.0])
    np.testing.assert_array_equal(truth.source, [1])
    np.testing.assert_allclose(truth.xy, [[3.0, 1.0]])
    truth = EXACT.visible_landmarks(s, [6.0, 0.0])  # beside the short wall: only the far one
    np.testing.assert_array_equal(truth.source, [0])
    # Beyond the short wall's end only the far wall is visible; on its end line it blocks.
    np.testing.assert_array_equal(EXACT.visible_landmarks(s, [4.5, 0.0]).source, [0])
    np.testing.assert_array_equal(EXACT.visible_landmarks(s, [4.0, 0.0]).source, [1])


def test_range_limit() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]], scatterers=[[5.0, 1.0]], max_range_m=2.0)
    truth = EXACT.visible_landmarks(s, [3.0, 0.0])  # wall at exactly 2 m, scatterer at 2.24 m
    np.testing.assert_array_equal(truth.source, [0])
    s = make([[0.0, 2.0, 10.0, 2.0]], scatterers=[[5.0, 1.0]], max_range_m=1.99)
    assert len(EXACT.visible_landmarks(s, [3.0, 0.0])) == 0
    s = make([[0.0, 2.0, 10.0, 2.0]], scatterers=[[5.0, 1.0]], max_range_m=2.5)
    truth = EXACT.visible_landmarks(s, [3.0, 0.0])
    np.testing.assert_array_equal(truth.source, [0, 1])
    np.testing.assert_array_equal(truth.kind, [LandmarkType.REFLECTOR, LandmarkType.SCATTERER])


def test_scatterer_at_wall_endpoint_is_visible() -> None:
    # An L-shaped corner at (10, 2); scatterer on the corner.
    s = make([[0.0, 2.0, 10.0, 2.0], [10.0, 2.0, 10.0, 5.0]], scatterers=[[10.0, 2.0]])
    truth = EXACT.visible_landmarks(s, [8.0, 0.0])
    np.testing.assert_array_equal(truth.source, [0, 2])
    np.testing.assert_allclose(truth.xy, [[8.0, 2.0], [10.0, 2.0]])
    # Also within the 1e-6 m endpoint tolerance.
    s = make([[0.0, 2.0, 10.0, 2.0], [10.0, 2.0, 10.0, 5.0]], scatterers=[[10.0, 2.0 + 5e-7]])
    np.testing.assert_array_equal(EXACT.visible_landmarks(s, [8.0, 0.0]).source, [0, 2])


def test_scatterer_on_wall_interior_is_visible() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]], scatterers=[[7.0, 2.0]])
    np.testing.assert_array_equal(EXACT.visible_landmarks(s, [3.0, 0.0]).source, [0, 1])


def test_scatterer_behind_wall_is_hidden() -> None:
    walls = [[0.0, 2.0, 10.0, 2.0], [10.0, 2.0, 10.0, 5.0]]
    s = make(walls, scatterers=[[5.0, 3.0], [12.0, 5.0], [12.0, 1.0]])
    truth = EXACT.visible_landmarks(s, [8.0, 0.0])
    # (5, 3) behind wall 0; (12, 5) behind wall 1; (12, 1) in the open.
    np.testing.assert_array_equal(truth.source, [0, 4])
    # A scatterer whose line of sight grazes another wall's corner is hidden too.
    s = make(walls, scatterers=[[12.0, 4.0]])
    np.testing.assert_array_equal(EXACT.visible_landmarks(s, [8.0, 0.0]).source, [0])


def test_visibility_from_bad_ue_raises() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]])
    with pytest.raises(ValueError, match="ue_xy"):
        EXACT.visible_landmarks(s, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="ue_xy"):
        EXACT.visible_landmarks(s, [np.nan, 0.0])


# ---------------------------------------------------------------------------------------------
# Noise, misses, clutter


def _many(model: SingleBounceModel, s: Scenario, ue, n: int, seed: int) -> list[Scan]:
    rng = np.random.default_rng(seed)
    return [model.scan(s, ue, k, rng) for k in range(n)]


def test_noise_statistics() -> None:
    cov = np.array([[0.01, 0.002], [0.002, 0.001]])
    model = SingleBounceModel(noise_cov=cov)
    s = make([[0.0, 2.0, 10.0, 2.0]], scatterers=[[6.0, -1.0]])
    scans = _many(model, s, [3.0, 0.0], 6000, seed=11)
    z = np.array([sc.detections[0] for sc in scans])  # the wall's detection
    err = z - [2.0, np.pi / 2]
    n = len(err)
    se = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * se)
    emp = np.cov(err.T)
    np.testing.assert_allclose(emp, cov, rtol=0.08, atol=2e-4)
    # The scatterer's detection has the same statistics around its own true value.
    z2 = np.array([sc.detections[1] for sc in scans])
    err2 = z2 - [math.sqrt(10.0), math.atan2(-1.0, 3.0)]
    assert np.all(np.abs(err2.mean(axis=0)) < 4 * se)


def test_noise_default_matches_paper() -> None:
    np.testing.assert_array_equal(SingleBounceModel().noise_cov, np.diag([0.01, 0.001]))


def test_azimuth_wrapped_near_pi() -> None:
    s = make([[-2.0, -5.0, -2.0, 5.0]], waypoints=[[1.0, -3.0], [2.0, -3.0]])
    model = SingleBounceModel()
    scans = _many(model, s, [0.0, 0.0], 4000, seed=3)
    az = np.array([sc.detections[0, 1] for sc in scans])
    assert np.all(az > -np.pi) and np.all(az <= np.pi)
    assert 0.4 < np.mean(az < 0) < 0.6  # about half wrapped to the negative side
    err = wrap_angle(az - np.pi)
    assert abs(err.mean()) < 4 * math.sqrt(0.001 / len(err))
    assert np.var(err) == pytest.approx(0.001, rel=0.08)


def test_range_stays_positive() -> None:
    s = make([[0.0, 0.05, 10.0, 0.05]], waypoints=[[1.0, -3.0], [2.0, -3.0]])
    model = SingleBounceModel(noise_cov=np.diag([1.0, 0.001]))
    scans = _many(model, s, [3.0, 0.0], 500, seed=5)
    r = np.array([sc.detections[0, 0] for sc in scans])
    assert np.all(r > 0.0)
    assert np.any(r < 1e-3)  # clipped draws exist


def test_detection_probability_fraction() -> None:
    walls = [[0.0, 2.0, 10.0, 2.0], [0.0, -2.0, 10.0, -2.0]]
    s = make(walls, scatterers=[[5.0, 1.0], [1.0, 1.0]], waypoints=[[1.0, 0.5], [2.0, 0.5]])
    model = SingleBounceModel(detection_probability=0.7)
    scans = _many(model, s, [3.0, 0.0], 3000, seed=7)
    n_truth = sum(len(sc.truth) for sc in scans)
    assert n_truth == 4 * len(scans)
    n_det = sum(len(sc.detections) for sc in scans)
    frac = n_det / n_truth
    assert frac == pytest.approx(0.7, abs=4 * math.sqrt(0.7 * 0.3 / n_truth))
    for sc in scans[:200]:
        assert set(sc.detection_source.tolist()) <= set(sc.truth.source.tolist())
        assert len(np.unique(sc.detection_source)) == len(sc.detection_source)
    # Each landmark is missed independently: all four sources are detected about equally.
    per_source = np.bincount(np.concatenate([sc.detection_source for sc in scans]), minlength=4)
    assert np.all(np.abs(per_source / len(scans) - 0.7) < 0.04)


def test_clutter() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]], max_range_m=6.0)
    model = SingleBounceModel(clutter_rate=2.5)
    scans = _many(model, s, [3.0, 0.0], 4000, seed=9)
    counts = np.array([np.sum(sc.detection_source == -1) for sc in scans])
    assert counts.mean() == pytest.approx(2.5, abs=4 * math.sqrt(2.5 / len(counts)))
    assert counts.var() == pytest.approx(2.5, rel=0.1)  # Poisson
    clutter = np.concatenate([sc.detections[sc.detection_source == -1] for sc in scans])
    assert np.all(clutter[:, 0] > 0.0) and np.all(clutter[:, 0] <= 6.0)
    assert np.all(clutter[:, 1] > -np.pi) and np.all(clutter[:, 1] <= np.pi)
    assert clutter[:, 0].mean() == pytest.approx(3.0, abs=0.05)
    assert abs(clutter[:, 1].mean()) < 0.05
    assert np.all(np.array([sc.detection_source[0] for sc in scans]) == 0)  # landmarks first


def test_no_clutter_by_default() -> None:
    s = make([[0.0, 2.0, 10.0, 2.0]])
    scans = _many(SingleBounceModel(), s, [3.0, 0.0], 200, seed=2)
    assert all(len(sc.detections) == 1 for sc in scans)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"noise_cov": np.diag([0.01, 0.001, 1.0])}, "noise_cov"),
        ({"noise_cov": [[0.01, 0.002], [0.0, 0.001]]}, "noise_cov: must be symmetric"),
        ({"noise_cov": [[0.01, 0.0], [0.0, 0.0]]}, "noise_cov: must be positive definite"),
        ({"noise_cov": [[0.01, 0.1], [0.1, 0.01]]}, "noise_cov: must be positive definite"),
        ({"noise_cov": [[np.nan, 0.0], [0.0, 0.01]]}, "noise_cov"),
        ({"detection_probability": 0.0}, "detection_probability"),
        ({"detection_probability": 1.01}, "detection_probability"),
        ({"detection_probability": np.nan}, "detection_probability"),
        ({"clutter_rate": -0.1}, "clutter_rate"),
        ({"clutter_rate": np.inf}, "clutter_rate"),
        ({"clutter_rate": "1"}, "clutter_rate"),
    ],
)
def test_model_validation(kwargs, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SingleBounceModel(**kwargs)


def test_model_equality_and_readonly() -> None:
    a = SingleBounceModel(detection_probability=0.9)
    assert a == SingleBounceModel(noise_cov=np.diag([0.01, 0.001]), detection_probability=0.9)
    assert a != SingleBounceModel()
    assert not a.noise_cov.flags.writeable


# ---------------------------------------------------------------------------------------------
# The built-in corridor


def test_corridor_every_step_sees_landmarks(corridor: Scenario) -> None:
    positions = corridor.ue_positions(0.1)
    walls = corridor.walls
    n_walls = len(walls)
    for ue in positions:
        truth = EXACT.visible_landmarks(corridor, ue)
        assert len(truth) >= 3
        refl = truth.kind == LandmarkType.REFLECTOR
        assert refl.sum() >= 1
        assert np.all(truth.source[refl] < n_walls) and np.all(truth.source[~refl] >= n_walls)
        # Reflector truth points lie on their walls, at the foot of the perpendicular.
        for xy, w in zip(truth.xy[refl], truth.source[refl], strict=True):
            assert point_on_segment(xy, walls[w], tol=1e-9)[0, 0]
            direction = walls[w, 2:] - walls[w, :2]
            assert abs(np.dot(xy - ue, direction)) < 1e-9 * np.linalg.norm(direction)
        # Scatterer truth points are the scatterers themselves.
        np.testing.assert_array_equal(
            truth.xy[~refl], corridor.scatterers[truth.source[~refl] - n_walls]
        )
        assert np.all(np.hypot(*(truth.xy - ue).T) <= corridor.max_range_m)


def test_corridor_sees_both_side_walls_mostly(corridor: Scenario) -> None:
    positions = corridor.ue_positions(0.1)
    n_refl = np.array(
        [
            np.sum(EXACT.visible_landmarks(corridor, ue).kind == LandmarkType.REFLECTOR)
            for ue in positions
        ]
    )
    assert np.mean(n_refl >= 2) > 0.9
    seen = set()
    for ue in positions:
        seen |= set(EXACT.visible_landmarks(corridor, ue).source.tolist())
    n_walls = len(corridor.walls)
    assert {n_walls + i for i in range(len(corridor.scatterers))} <= seen  # every scatterer
    assert sum(1 for i in seen if i < n_walls) >= 12


def test_simulate_scans(corridor: Scenario) -> None:
    model = SingleBounceModel(detection_probability=0.9, clutter_rate=1.0)
    scans = simulate_scans(corridor, model, np.random.default_rng(4), step_m=1.0)
    assert len(scans) == 31
    assert [sc.step for sc in scans] == list(range(31))
    np.testing.assert_allclose(
        np.array([sc.ue_xy for sc in scans]), corridor.ue_positions(1.0), atol=1e-12
    )
    again = simulate_scans(corridor, model, np.random.default_rng(4), step_m=1.0)
    for a, b in zip(scans, again, strict=True):
        np.testing.assert_array_equal(a.detections, b.detections)
        np.testing.assert_array_equal(a.detection_source, b.detection_source)
    assert len(simulate_scans(corridor, model, np.random.default_rng(4))) == 301


def test_scan_speed(corridor: Scenario) -> None:
    model = SingleBounceModel(detection_probability=0.9, clutter_rate=1.0)
    positions = corridor.ue_positions(0.1)
    rng = np.random.default_rng(0)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for k, ue in enumerate(positions):
            model.scan(corridor, ue, k, rng)
        best = min(best, (time.perf_counter() - t0) / len(positions))
    assert best < 1e-3
