"""Beam-sweep IQ synthesis, detection accuracy and ghost suppression."""

import numpy as np
import pytest
import warp as wp

from radarmap.geometry import wrap_angle
from radarmap.propagation.materials import C0
from radarmap.propagation.tracer import PathSet
from radarmap.radar import (
    Detections,
    DetectorConfig,
    Frontend,
    RadarConfig,
    correlate,
    single_path_accuracy,
    suppress_ghosts,
    synthesize_sweep,
    two_way_path,
    wall_echo,
)
from radarmap.radar.array import beam_gains, beamformers, element_directivity
from radarmap.radar.detection import Detector

wp.config.quiet = True
SMALL = RadarConfig(n_subcarriers=396, n_symbols=2)


def test_link_budget_and_grid():
    cfg = RadarConfig()
    assert cfg.snr_tx_db == pytest.approx(101.2, abs=0.05)
    assert cfg.bin_m == pytest.approx(C0 / (2 * 4 * 3168 * 120e3))
    assert len(cfg.beams_rad) == 180 and cfg.beams_rad[0] == pytest.approx(-np.pi)
    assert 10 * np.log10(element_directivity(cfg)) == pytest.approx(8.3, abs=0.1)
    f = beamformers(cfg)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0)
    g = np.abs(beam_gains(cfg, f[45:46], cfg.beams_rad[45:46]))[0, 0] ** 2
    assert 10 * np.log10(g) == pytest.approx(12.04 + 8.29, abs=0.1)  # 16 elements + element


def test_single_path_peaks_at_its_range_bin_and_beam():
    d, az = 4.0, np.deg2rad(-31.6)
    sweep = synthesize_sweep(wall_echo(d, az), SMALL, np.random.default_rng(1))
    assert sweep.y.shape == (180, 2, 396) and sweep.y.dtype == np.complex64
    _, r = correlate(sweep.y, sweep.x, SMALL, backend="numpy")
    b, k = np.unravel_index(np.argmax(np.abs(r)), r.shape)
    assert k == round(d / SMALL.bin_m)
    assert b == np.argmin(np.abs(wrap_angle(SMALL.beams_rad - az)))


def test_profile_noise_variance_is_calibrated():
    empty = PathSet(*(np.zeros(0),) * 7, np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
    sweep = synthesize_sweep(empty, SMALL, np.random.default_rng(2))
    _, r = correlate(sweep.y, sweep.x, SMALL, backend="numpy")
    assert np.mean(np.abs(r) ** 2) == pytest.approx(SMALL.profile_noise_var, rel=0.05)


def test_detection_accuracy_on_single_wall_echoes():
    rep = single_path_accuracy(Frontend(), trials=4, seed=3)
    assert rep.missed == 0
    assert rep.range_rmse_m < 0.02
    assert np.rad2deg(rep.azimuth_rmse_rad) < 0.5


def test_detection_accuracy_at_low_snr():
    # 60 dB less transmit power: still well inside the goal at 1-10 m.
    fe = Frontend(RadarConfig(tx_power_dbm=-37.0), backend="warp")
    rep = single_path_accuracy(fe, trials=3, seed=4, min_m=6.0, max_m=10.0)
    assert rep.missed == 0
    assert rep.range_rmse_m < 0.02 and np.rad2deg(rep.azimuth_rmse_rad) < 0.5


def test_two_separated_targets_are_both_found():
    a, b = wall_echo(2.0, 0.5), wall_echo(5.0, -2.0)
    both = PathSet.concat([a, b])
    fe = Frontend(RadarConfig(n_symbols=1), backend="numpy")
    dets = fe.sense(both, np.random.default_rng(5))
    assert len(dets) == 2
    z = dets.z[np.argsort(dets.z[:, 0])]
    np.testing.assert_allclose(z[:, 0], [2.0, 5.0], atol=0.02)
    np.testing.assert_allclose(z[:, 1], [0.5, -2.0], atol=np.deg2rad(0.5))
    assert (np.linalg.eigvalsh(dets.cov) > 0).all()


def test_ghost_behind_a_nearer_stronger_echo_is_dropped():
    z = np.array([[1.0, 0.5], [3.0, 0.52], [3.0, 1.5], [1.1, 0.5]])
    dets = Detections(
        z,
        np.tile(np.eye(2), (4, 1, 1)),
        np.array([100.0, 10.0, 10.0, 50.0]),
        np.zeros(4, np.intp),
        np.zeros(4, np.intp),
        np.ones(4),
    )
    kept = suppress_ghosts(dets, DetectorConfig())
    np.testing.assert_array_equal(kept.z, z[[0, 2, 3]])


def test_l1_estimator_matches_a_single_path():
    from radarmap.radar.sparse import L1Config, l1_estimates

    cfg = RadarConfig(n_symbols=1)
    fe = Frontend(cfg, backend="numpy")
    sweep = synthesize_sweep(wall_echo(3.3, 0.7), cfg, np.random.default_rng(2))
    h, r = correlate(sweep.y, sweep.x, cfg, "numpy")
    det = Detector(cfg)
    dets = det.detect(h, r)
    z = l1_estimates(det, h, dets, L1Config(iterations=100))
    assert len(z) >= 1
    best = z[np.argmin(np.abs(z[:, 0] - 3.3))]
    assert abs(best[0] - 3.3) < 0.01 and abs(wrap_angle(best[1] - 0.7)) < np.deg2rad(0.3)
    assert fe.radar is cfg


def test_leakage_of_a_wall_to_wall_double_bounce_is_dropped():
    # A corridor 2.2 m wide: both walls 1.1 m away, and the double bounce south -> north wall
    # (and its time reverse) at 2.2 m with AoD != AoA, seen only through the beam sidelobes.
    g = abs(wall_echo(2.2, 0.0).gain[0])
    up, down = np.pi / 2, -np.pi / 2
    paths = PathSet.concat(
        [
            wall_echo(1.1, up),
            wall_echo(1.1, down),
            two_way_path(2.2, down, up, g),
            two_way_path(2.2, up, down, g),
        ]
    )
    cfg = RadarConfig(n_symbols=1)
    off = Frontend(cfg, Detector(cfg, DetectorConfig(leakage_suppression=False)), "numpy")
    on = Frontend(cfg, Detector(cfg), "numpy")
    leaky = off.sense(paths, np.random.default_rng(1))
    clean = on.sense(paths, np.random.default_rng(1))
    assert (np.abs(leaky.z[:, 0] - 2.2) < 0.15).sum() >= 2  # sidelobe leakage is detected
    assert not (np.abs(clean.z[:, 0] - 2.2) < 0.15).any()
    for az in (up, down):
        err = np.hypot(clean.z[:, 0] - 1.1, wrap_angle(clean.z[:, 1] - az))
        assert err.min() < 0.02
