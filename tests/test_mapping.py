"""Landmark extraction and the paper's post-processing."""

import numpy as np

from radarmap.filter import GaussianMixture, PhdConfig
from radarmap.landmark import LandmarkType
from radarmap.mapping import (
    LandmarkTable,
    OnlineMap,
    extract_landmarks,
    extract_landmarks_many,
    postprocess,
)

S, R = int(LandmarkType.SCATTERER), int(LandmarkType.REFLECTOR)


def _mixture(rows: list[tuple[int, int, float, float, float]]) -> GaussianMixture:
    """rows of (birth id, type, weight, x, y)."""
    n = len(rows)
    return GaussianMixture(
        weights=np.array([r[2] for r in rows], dtype=float),
        means=np.array([[r[3], r[4]] for r in rows], dtype=float).reshape(n, 2),
        covs=np.tile(np.eye(2) * 0.01, (n, 1, 1)),
        types=np.array([r[1] for r in rows], dtype=np.int8),
        birth_ids=np.array([r[0] for r in rows], dtype=np.int64),
    )


def test_extract_groups_by_birth_and_type() -> None:
    est = extract_landmarks(
        3, np.zeros(2), _mixture([(1, R, 0.2, 0, 1), (1, R, 0.6, 0, 2), (1, S, 0.1, 5, 5)])
    )
    assert est.step == 3
    rows = {
        (int(b), int(t)): i for i, (b, t) in enumerate(zip(est.birth_ids, est.types, strict=True))
    }
    r = rows[(1, R)]
    assert est.weights[r] == np.float64(0.8)
    np.testing.assert_allclose(est.xy[r], [0, 2])  # the heaviest component's mean
    assert est.weights[rows[(1, S)]] == np.float64(0.1)


def _history(per_step: list[list[tuple]], ue: list[tuple[float, float]]) -> list:
    return [
        extract_landmarks(k, np.array(u), _mixture(rows))
        for k, (rows, u) in enumerate(zip(per_step, ue, strict=True))
    ]


def test_short_trajectories_are_dropped_and_type_is_chosen_by_average_weight() -> None:
    ue = [(float(k), 0.0) for k in range(6)]
    steps = []
    for k in range(6):
        rows = [(0, R, 0.7, float(k), 2.0), (0, S, 0.3, float(k), 2.0)]  # a wall, 6 samples
        if k < 3:
            rows.append((1, S, 0.9, 3.0, -2.0))  # 3 samples: dropped
        steps.append(rows)
    estimate = postprocess(_history(steps, ue))
    assert [lm.birth_id for lm in estimate.landmarks] == [0]
    wall = estimate.landmarks[0]
    assert wall.type == LandmarkType.REFLECTOR
    assert np.isclose(wall.mean_weight, 0.7)
    segment = estimate.walls[0]
    np.testing.assert_allclose(sorted(segment[[0, 2]]), [0, 5], atol=1e-12)
    np.testing.assert_allclose(segment[[1, 3]], [2, 2], atol=1e-12)
    assert len(estimate.at_step(2)[0]) == 1 and len(estimate.at_step(7)[0]) == 0


def test_scatterer_weight_ratio_settles_ties_on_the_wall() -> None:
    ue = [(0.0, float(k)) for k in range(5)]
    steps = [[(0, S, 0.55, 0.0, 6.0), (0, R, 0.45, 0.0, 6.0)] for _ in range(5)]
    history = _history(steps, ue)
    assert postprocess(history).landmarks[0].type == LandmarkType.SCATTERER
    tuned = postprocess(history, PhdConfig(scatterer_weight_ratio=2.0))
    assert tuned.landmarks[0].type == LandmarkType.REFLECTOR
    # head-on: the point does not move, but the wall is perpendicular to the line of sight
    np.testing.assert_allclose(tuned.walls[0][[1, 3]], [6.0, 6.0])


def test_online_map_is_causal_and_waits_for_min_samples() -> None:
    ue = [(float(k), 0.0) for k in range(6)]
    steps = [[(0, R, 0.9, float(k), 2.0)] for k in range(6)]
    online = OnlineMap()
    shown = [len(online.update(est)[0]) for est in _history(steps, ue)]
    assert shown == [0, 0, 0, 1, 1, 1]


def test_mass_below_extraction_threshold_is_not_a_sample() -> None:
    ue = [(float(k), 0.0) for k in range(8)]
    steps = [[(0, R, 0.9 if k % 2 else 0.3, float(k), 2.0)] for k in range(8)]
    estimate = postprocess(_history(steps, ue))
    np.testing.assert_array_equal(estimate.landmarks[0].steps, [1, 3, 5, 7])


def test_a_point_seen_from_one_direction_only_is_taken_for_a_wall() -> None:
    """Head-on: the bearing never changes, so the min-aspect rule makes it a wall; the same
    weights seen while passing by (bearing sweeping ~60 degrees) stay a scatterer."""
    config = PhdConfig(scatterer_min_aspect_deg=10.0)
    head_on = _history(
        [[(0, S, 0.9, 0.0, 6.0), (0, R, 0.2, 0.0, 6.0)]] * 5, [(0.0, float(k)) for k in range(5)]
    )
    assert postprocess(head_on).landmarks[0].type == LandmarkType.SCATTERER
    assert postprocess(head_on, config).landmarks[0].type == LandmarkType.REFLECTOR
    passing = _history(
        [[(0, S, 0.9, 0.0, 2.0), (0, R, 0.2, 0.0, 2.0)]] * 5,
        [(float(k) - 2.0, 0.0) for k in range(5)],
    )
    assert postprocess(passing, config).landmarks[0].type == LandmarkType.SCATTERER
    online = OnlineMap(config)
    types = [online.update(est)[1] for est in passing]
    assert types[-1].tolist() == [int(LandmarkType.SCATTERER)]


def test_many_maps_at_once_equal_each_map_alone() -> None:
    """extract_landmarks_many and OnlineMap.update_many over maps of different sizes (one
    empty, births shared by id across maps) equal the per-map functions."""
    rng = np.random.default_rng(5)
    config = PhdConfig(min_track_samples=2, scatterer_min_aspect_deg=5.0)
    n_maps = 5
    together = [OnlineMap(config) for _ in range(n_maps)]
    alone = [OnlineMap(config) for _ in range(n_maps)]
    for k in range(30):
        mixtures, ues = [], rng.normal(size=(n_maps, 2))
        for i in range(n_maps):
            n = 0 if i == 2 else int(rng.integers(0, 12))
            rows = [
                (int(rng.integers(0, 6)), int(rng.integers(0, 2)), rng.uniform(0, 1),
                 *rng.normal(size=2))
                for _ in range(n)
            ]  # fmt: skip
            mixtures.append(_mixture(rows))
        many = extract_landmarks_many([k] * n_maps, ues, mixtures)
        shown = OnlineMap.update_many(together, many)
        for i in range(n_maps):
            one = extract_landmarks(k, ues[i], mixtures[i])
            for name in ("birth_ids", "types", "xy", "covs", "weights", "ue_xy"):
                np.testing.assert_array_equal(getattr(many[i], name), getattr(one, name))
            np.testing.assert_array_equal(shown[i][0], alone[i].update_rows(one))
            mass = {int(b): 0.0 for b in one.birth_ids}
            for b, w in zip(one.birth_ids, one.weights, strict=True):
                mass[int(b)] += float(w)
            want = [mass[int(b)] >= config.extraction_threshold for b in one.birth_ids]
            assert shown[i][1].tolist() == want
            a, b = together[i].to_arrays(), alone[i].to_arrays()
            for name in a:
                np.testing.assert_array_equal(a[name], b[name])
    assert sum(len(s[0]) for s in shown) > 0


def test_landmark_table_selects_and_splits_like_each_ue_alone() -> None:
    """A table of several UEs (one empty) splits back into their estimates, and a selection
    (a mask, or rows grouped by UE in any order within a UE) splits into each UE's own."""
    rng = np.random.default_rng(8)
    mixtures = [
        _mixture([(int(rng.integers(0, 5)), int(rng.integers(0, 2)), rng.uniform(), 0.0, 1.0)
                  for _ in range(n)])
        for n in (4, 0, 7, 1)
    ]  # fmt: skip
    ests = [extract_landmarks(9, rng.normal(size=2), m) for m in mixtures]
    table = LandmarkTable.from_estimates(ests)
    bounds = table.bounds
    masks = [rng.uniform(size=len(e.weights)) < 0.5 for e in ests]
    local = [np.arange(len(e.weights))[::-1] for e in ests]  # reversed within each UE
    selections = [
        (None, ests),
        (np.concatenate(masks), [e.select(m) for e, m in zip(ests, masks, strict=True)]),
        (
            np.concatenate([lo + r for lo, r in zip(bounds, local, strict=False)]),
            [e.select(r) for e, r in zip(ests, local, strict=True)],
        ),
    ]
    for rows, want in selections:
        parts = (table if rows is None else table.select(rows)).split()
        for est, part, expected in zip(ests, parts, want, strict=True):
            assert part.step == 9
            np.testing.assert_array_equal(part.ue_xy, est.ue_xy)
            for name in ("birth_ids", "types", "xy", "covs", "weights"):
                np.testing.assert_array_equal(getattr(part, name), getattr(expected, name))


def test_a_history_of_present_births_only_post_processes_to_the_same_map() -> None:
    """The service keeps only the rows of births present at each step (update_many's mask):
    postprocess reads no other row, so the map is the same."""
    from radarmap.filter.config import preset_config
    from radarmap.measurement import SingleBounceModel, simulate_scans
    from radarmap.scenario import load_scenario
    from radarmap.simulate import run_filter

    config = preset_config("paper")
    scans = simulate_scans(
        load_scenario("corridor"), SingleBounceModel(), np.random.default_rng(2), 0.5
    )
    full = run_filter(scans, config)
    online = OnlineMap(config)
    kept = [est.select(OnlineMap.update_many([online], [est])[0][1]) for est in full]
    assert sum(len(e.birth_ids) for e in kept) < sum(len(e.birth_ids) for e in full)
    a, b = postprocess(full, config), postprocess(kept, config)
    assert [(lm.birth_id, lm.type) for lm in a.landmarks] == [
        (lm.birth_id, lm.type) for lm in b.landmarks
    ]
    np.testing.assert_array_equal(a.walls, b.walls)
    np.testing.assert_array_equal(a.scatterers, b.scatterers)


def test_extraction_equals_a_plain_python_grouping_ties_included() -> None:
    """Per UE and (birth id, type), sorted by that key: the summed weight and the moments of
    the heaviest component, the first in input order where weights tie."""
    rng = np.random.default_rng(11)
    mixtures = []
    for n in (0, 9, 40, 1, 25):
        rows = [(int(rng.integers(0, 8)), int(rng.integers(0, 2)),
                 float(rng.choice([0.05, 0.1, 0.3])), *rng.normal(size=2))
                for _ in range(n)]  # fmt: skip
        mixtures.append(_mixture(rows))
    ests = extract_landmarks_many(list(range(5)), rng.normal(size=(5, 2)), mixtures)
    for mix, est in zip(mixtures, ests, strict=True):
        groups: dict[tuple[int, int], list[int]] = {}
        for i, (b, t) in enumerate(zip(mix.birth_ids.tolist(), mix.types.tolist(), strict=True)):
            groups.setdefault((b, t), []).append(i)
        keys = sorted(groups)
        assert list(zip(est.birth_ids.tolist(), est.types.tolist(), strict=True)) == keys
        for r, key in enumerate(keys):
            members = groups[key]
            head = max(members, key=lambda i: (mix.weights[i], -i))  # first of the heaviest
            np.testing.assert_array_equal(est.xy[r], mix.means[head])
            np.testing.assert_array_equal(est.covs[r], mix.covs[head])
            assert np.isclose(est.weights[r], sum(mix.weights[i] for i in members), rtol=1e-12)


def test_online_maps_take_the_same_births_in_any_order_within_a_ue() -> None:
    """update_table's shortcut for extraction-ordered tables and its sorting path for any
    other order (here: each UE's births in reverse, a birth's rows kept in order, since its
    first row is its bearing reference) give the same counters and shown landmarks."""
    rng = np.random.default_rng(12)
    config = PhdConfig(min_track_samples=2)
    sorted_maps = [OnlineMap(config) for _ in range(3)]
    other_maps = [OnlineMap(config) for _ in range(3)]
    for k in range(12):
        mixtures = [
            _mixture([(int(rng.integers(0, 5)), int(rng.integers(0, 2)), rng.uniform(0, 0.9),
                       *rng.normal(size=2)) for _ in range(n)])
            for n in (6, 0, 10)
        ]  # fmt: skip
        table = LandmarkTable.from_estimates(
            extract_landmarks_many([k] * 3, rng.normal(size=(3, 2)), mixtures)
        )
        # rows sorted by (UE, -birth id, type): births reversed, types in order
        order = np.lexsort((table.types, -table.birth_ids, table.owner))
        assert len(table.owner) > 0 and not np.array_equal(order, np.arange(len(order)))
        present_a, shown_a = OnlineMap.update_table(sorted_maps, table)
        present_b, shown_b = OnlineMap.update_table(other_maps, table.select(order))
        np.testing.assert_array_equal(present_a[order], present_b)
        assert sorted(shown_a.tolist()) == sorted(order[shown_b].tolist())
        for a, b in zip(sorted_maps, other_maps, strict=True):
            for name, value in a.to_arrays().items():
                np.testing.assert_array_equal(value, b.to_arrays()[name], err_msg=name)


def test_split_rows_are_tuples_the_garbage_collector_untracks() -> None:
    """The service's history keeps LandmarkRow tuples: equal to split()'s estimates, and
    untracked by the cyclic garbage collector once it has seen them (so a long history adds
    nothing to its full collections)."""
    import gc

    rng = np.random.default_rng(13)
    mixtures = [_mixture([(i, i % 2, 0.5, *rng.normal(size=2)) for i in range(n)]) for n in (3, 5)]
    table = LandmarkTable.from_estimates(extract_landmarks_many([1, 2], np.zeros((2, 2)), mixtures))
    rows = table.split_rows()
    gc.collect()
    assert not any(gc.is_tracked(r) for r in rows)
    for row, est in zip(rows, table.split(), strict=True):
        assert type(row) is tuple and row[0] == est.step
        fields = (est.ue_xy, est.birth_ids, est.types, est.xy, est.covs, est.weights)
        for x, y in zip(row[1:], fields, strict=True):
            np.testing.assert_array_equal(x, y)
