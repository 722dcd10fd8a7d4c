"""VectorizedBatchStepper against the reference NumpyBatchStepper, component for component."""

import copy

import numpy as np
import pytest

from radarmap.filter import VectorizedBatchStepper
from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.phd import FilterState, NumpyBatchStepper
from radarmap.kernels.synthetic import corridor_walk, dense_batch, with_empty_ues
from radarmap.measurement import SingleBounceModel, simulate_scans
from radarmap.scenario import load_scenario

RTOL = 1e-9
ATOL = 1e-12


def same_mixture(ref: GaussianMixture, got: GaussianMixture) -> None:
    assert len(ref) == len(got)
    np.testing.assert_array_equal(got.types, ref.types)
    np.testing.assert_array_equal(got.birth_ids, ref.birth_ids)
    assert got.types.dtype == ref.types.dtype and got.birth_ids.dtype == ref.birth_ids.dtype
    for name in ("weights", "means", "covs"):
        a, b = getattr(ref, name), getattr(got, name)
        assert a.shape == b.shape and np.all(np.isfinite(b))
        np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL)


def run_both(config: PhdConfig, steps, states: list[FilterState] | None = None):
    """Step copies of the same states with both steppers; every result and state must agree."""
    ref_states = states if states is not None else [FilterState() for _ in steps[0][1]]
    got_states = copy.deepcopy(ref_states)
    ref, got = NumpyBatchStepper(config), VectorizedBatchStepper(config)
    for ue, dets in steps:
        ref_out = ref.step(ref_states, ue, dets)
        got_out = got.step(got_states, ue, dets)
        assert len(got_out) == len(ref_out)
        for r, g, rs, gs in zip(ref_out, got_out, ref_states, got_states, strict=True):
            assert g.step == r.step
            np.testing.assert_array_equal(g.ue_xy, r.ue_xy)
            np.testing.assert_array_equal(g.gated, r.gated)
            assert g.gated.dtype == bool
            same_mixture(r.posterior, g.posterior)
            same_mixture(r.births, g.births)
            same_mixture(rs.mixture, gs.mixture)
            np.testing.assert_array_equal(gs.ue_xy, rs.ue_xy)
            assert (gs.next_birth_id, gs.steps) == (rs.next_birth_id, rs.steps)
    return ref_states


CONFIGS = [
    PhdConfig(),
    PhdConfig(reflector_jacobian="paper"),
    PhdConfig(max_components=4, merge_threshold=4.0),
    PhdConfig.tuned(reflector_jacobian="paper", max_components=4),
]
IDS = ["exact-U50", "paper-U50", "exact-U4-cap4", "tuned-paper-U4-cap4"]


@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_corridor_walk(config: PhdConfig) -> None:
    states = run_both(config, corridor_walk(6, 10, seed=6, clutter=3))
    assert sum(len(s.mixture) for s in states) > 20


@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_dense_batch_drifting(config: PhdConfig) -> None:
    """Many components and detections per UE: many gated pairs, merges and capping."""
    states, ue, dets = dense_batch(12, 50, 30, seed=3)
    steps = [(ue + 0.3 * k, [z + np.array([0.02 * k, 0.0]) for z in dets]) for k in range(3)]
    run_both(config, steps, states)


@pytest.mark.parametrize("config", [PhdConfig(), PhdConfig.tuned()], ids=["paper", "tuned"])
def test_builtin_corridor_scans(config: PhdConfig) -> None:
    """The built-in corridor, one UE per seed, all walking it at once."""
    model = SingleBounceModel(detection_probability=0.9, clutter_rate=1.0)
    corridor = load_scenario("corridor")
    runs = [simulate_scans(corridor, model, np.random.default_rng(s), 1.0)[:12] for s in (1, 2, 3)]
    steps = [
        (np.array([r[k].ue_xy for r in runs]), [r[k].detections for r in runs]) for k in range(12)
    ]
    states = run_both(config, steps)
    assert all(len(s.mixture) > 0 for s in states)


def test_empty_ues() -> None:
    """UEs without components, without detections, or without both, beside normal ones."""
    run_both(PhdConfig(), with_empty_ues(corridor_walk(4, 5, seed=7)))


def test_single_ue() -> None:
    run_both(PhdConfig(), corridor_walk(1, 8, seed=8))
    run_both(PhdConfig(max_components=4, merge_threshold=4.0), corridor_walk(1, 8, seed=9))


def test_ues_far_apart_in_size() -> None:
    big, ue_big, dets_big = dense_batch(1, 200, 60, seed=9)
    small, ue_small, dets_small = dense_batch(2, 1, 1, seed=10)
    states = big + small + [FilterState()]
    ue = np.concatenate([ue_big, ue_small, [[3.0, 4.0]]])
    dets = dets_big + dets_small + [np.array([[2.0, 0.5]])]
    drift = [(ue + 0.3 * k, [z + np.array([0.01 * k, 0.0]) for z in dets]) for k in range(3)]
    run_both(PhdConfig(), drift, states)


def test_standing_ue_weight_ties() -> None:
    """A UE that stands still and sees the same detections: the scatterer and reflector
    components of one birth stay identical, so their weights tie exactly at every step. Both
    steppers break ties by the position in the unreduced posterior (a stable sort), so even
    these orders agree exactly."""
    states, ue, dets = dense_batch(3, 20, 10, seed=11)
    states.append(FilterState())
    ue = np.concatenate([ue, [[0.0, 0.0]]])
    dets.append(np.array([[1.0, 0.0], [2.0, 1.0]]))
    config = PhdConfig(prune_threshold=0.0, max_components=30)
    run_both(config, [(ue, dets)] * 4, states)


def test_no_ues_and_input_checks() -> None:
    stepper = VectorizedBatchStepper()
    assert stepper.step([], np.zeros((0, 2)), []) == []
    with pytest.raises(ValueError, match="one entry per UE"):
        stepper.step([FilterState()], np.zeros((2, 2)), [np.zeros((0, 2))])


def test_results_do_not_alias_the_state() -> None:
    """The state's mixture is its own copy: editing a result leaves the next step alone."""
    steps = corridor_walk(2, 3, seed=12)
    states = [FilterState() for _ in range(2)]
    stepper = VectorizedBatchStepper()
    for ue, dets in steps:
        before = copy.deepcopy(states)
        out = stepper.step(states, ue, dets)
        for r in out:
            r.posterior.weights[:] = -1.0
            r.births.means[:] = np.nan
        assert all(np.all(s.mixture.weights >= 0) for s in states)
        assert all(s.steps == b.steps + 1 for s, b in zip(states, before, strict=True))
