"""The Warp detector (radarmap.kernels.detection) against the numpy Detector on the CPU device.

Tolerances: every step runs in float64 on both sides from the same float32 ``Hhat``/``r`` (the
pair atoms are float32 in both); the sums differ only in order (zoom DFT by chunks with a
rotation recurrence, normal equations instead of ``lstsq``), ~1e-13 relative in practice, so
ranges must agree to 1e-9 relative and azimuths to 1e-9 rad; the grid decisions (candidates,
beam/bin, acceptance, leakage and ghost decisions) must be identical.
"""

import functools

import numpy as np
import pytest
import warp as wp

from radarmap.geometry import wrap_angle
from radarmap.kernels import detection as detection_kernels
from radarmap.kernels.correlation import correlate_on_device
from radarmap.kernels.detection import (
    ARGMAX_BLOCK,
    ATOM_CHUNK,
    GROUP,
    DeviceDetector,
    leak_argmax,
    leak_group,
    leak_project,
    mat3g,
)
from radarmap.propagation.tracer import PathSet, trace
from radarmap.radar import (
    Detections,
    DetectorConfig,
    Frontend,
    RadarConfig,
    synthesize_sweep,
    two_way_path,
    wall_echo,
)
from radarmap.scenario import load_scenario

wp.config.quiet = True
SMALL = RadarConfig(n_subcarriers=396, n_symbols=2)


@functools.cache
def _detector(radar: RadarConfig, config: DetectorConfig | None = None) -> DeviceDetector:
    return DeviceDetector(radar, config, "cpu")


def assert_same(ref: Detections, dev: Detections) -> None:
    assert len(dev) == len(ref)
    np.testing.assert_array_equal(dev.beam, ref.beam)
    np.testing.assert_array_equal(dev.bin, ref.bin)
    assert dev.beam.dtype == ref.beam.dtype and dev.z.shape == ref.z.shape
    np.testing.assert_allclose(dev.z[:, 0], ref.z[:, 0], rtol=1e-9, atol=0)
    assert np.all(np.abs(wrap_angle(dev.z[:, 1] - ref.z[:, 1])) < 1e-9)
    np.testing.assert_allclose(dev.snr, ref.snr, rtol=1e-12)
    np.testing.assert_allclose(dev.fit, ref.fit, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dev.cov, ref.cov, rtol=1e-12)


def _check(radar: RadarConfig, paths: PathSet, seed: int, config=None) -> Detections:
    sweep = synthesize_sweep(paths, radar, np.random.default_rng(seed))
    h_d, r_d = correlate_on_device(
        sweep.y, sweep.x, radar.window_weights, radar.n_fft, radar.n_bins, "cpu"
    )
    det = _detector(radar, config)
    h = h_d.numpy().view(np.complex64)[..., 0]
    r = r_d.numpy().view(np.complex64)[..., 0]
    ref = det.reference.detect(h, r)
    assert_same(ref, det.detect(h_d, r_d))
    return ref


@pytest.mark.parametrize(("d", "az"), [(1.3, 0.4), (4.0, -2.9), (8.7, np.pi)])
def test_single_echo(d, az):
    ref = _check(SMALL, wall_echo(d, az), seed=int(d * 10))
    assert len(ref) >= 1 and abs(ref.z[0, 0] - d) < 0.1


@pytest.mark.parametrize("lanes", [False, True], ids=["block1", "cpu-blocks"])
def test_multi_echo_close_pairs_and_leakage(monkeypatch, lanes):
    # cpu-blocks: the tiled leakage kernels and range profile with cooperative lanes, as on CUDA
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", lanes)
    g = abs(wall_echo(2.2, 0.0).gain[0])
    up, down = np.pi / 2, -np.pi / 2
    paths = PathSet.concat(
        [
            wall_echo(1.1, up),
            wall_echo(1.1, down),
            two_way_path(2.2, down, up, g),
            two_way_path(2.2, up, down, g),
            wall_echo(4.0, 0.3),
            wall_echo(4.3, 0.3),  # close in range
            wall_echo(6.0, 2.0),
            wall_echo(6.0, 2.0 + np.deg2rad(8.0)),  # close in angle
        ]
    )
    radar = RadarConfig(n_symbols=1)
    ref = _check(radar, paths, seed=1)
    leaky = _check(radar, paths, seed=1, config=DetectorConfig(leakage_suppression=False))
    assert len(leaky) > len(ref) >= 4  # the leakage step dropped something, the walls stay


@pytest.mark.parametrize("rounds_per_read", [1, detection_kernels.LEAK_ROUNDS])
def test_raytraced_corridor_full_size_sweep(monkeypatch, rounds_per_read):
    # 1: every leakage round after the first graph is a follow-up graph with its own read-back
    monkeypatch.setattr(detection_kernels, "LEAK_ROUNDS", rounds_per_read)
    scenario = load_scenario("corridor")
    paths = trace(scenario, scenario.ue_positions(1.0)[3])
    assert paths.bounces.max() >= 2
    radar = RadarConfig(n_symbols=1)  # 180 beams x 3168 subcarriers, 107 bins
    ref = _check(radar, paths, seed=0)
    det = _detector(radar, None)
    assert len(ref) >= 4 and det.rounds >= 2  # leakage decisions interact


def test_noise_only_gives_no_detection():
    empty = PathSet(*(np.zeros(0),) * 7, np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
    assert len(_check(SMALL, empty, seed=2)) == 0


@pytest.mark.parametrize("dtype", [np.complex64, np.complex128], ids=["f32", "f64"])
@pytest.mark.parametrize(
    "config",
    [
        # a narrow leakage context: on white noise a wider one puts two accepted detections
        # on one symmetric atom, where numpy's inv(S^T S) raises (a singular basis)
        DetectorConfig(min_fit=0.0, dynamic_range_db=300.0, leakage_context_bins=0.5),
        DetectorConfig(min_fit=0.0, leakage_suppression=False, shadow_angle_rad=0.5),
    ],
    ids=["all-steps", "no-leakage"],
)
@pytest.mark.parametrize("lanes", [False, True], ids=["block1", "cpu-blocks"])
def test_random_inputs(monkeypatch, dtype, config, lanes):
    # cpu-blocks: angle_finish / mask_accept (one block per candidate) with cooperative lanes
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", lanes)
    rng = np.random.default_rng(0)
    radar = SMALL
    n_b, n_sub, n_k = len(radar.beams_rad), radar.n_subcarriers, radar.n_bins
    h = (rng.standard_normal((n_b, n_sub)) + 1j * rng.standard_normal((n_b, n_sub))).astype(dtype)
    scale = np.sqrt(radar.profile_noise_var * 1e3)
    r = scale * (rng.standard_normal((n_b, n_k)) + 1j * rng.standard_normal((n_b, n_k)))
    r = r.astype(dtype)
    real = np.float64 if dtype == np.complex128 else np.float32
    vec = wp.vec2d if dtype == np.complex128 else wp.vec2f
    h_d = wp.array(h.view(real).reshape(n_b, n_sub, 2), dtype=vec, device="cpu")
    r_d = wp.array(r.view(real).reshape(n_b, n_k, 2), dtype=vec, device="cpu")
    det = _detector(radar, config)
    ref = det.reference.detect(h, r)
    assert len(ref) >= 10
    assert_same(ref, det.detect(h_d, r_d))


def test_frontend_detects_on_device():
    paths = PathSet.concat([wall_echo(2.5, 1.0), wall_echo(6.1, -0.7)])
    host = Frontend(SMALL, backend="warp", device="cpu")
    dev = Frontend(SMALL, backend="warp", device="cpu", detect_on_device=True)
    ref = host.sense(paths, np.random.default_rng(4))
    assert len(ref) == 2
    assert_same(ref, dev.sense(paths, np.random.default_rng(4)))


@pytest.mark.parametrize("lanes", [False, True], ids=["block1", "cpu-blocks"])
def test_leak_argmax_takes_the_first_maximum(monkeypatch, lanes):
    """The two-stage ``np.argmax`` of a leakage round (chunk maxima of ``leak_metric``, then
    ``leak_argmax``): ties go to the smallest atom index, rows past ``n_det`` are left alone;
    ``cpu-blocks`` runs ``ARGMAX_BLOCK`` cooperative lanes on the CPU device, as on CUDA."""
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", lanes)
    rng = np.random.default_rng(5)
    n_d, n_parts, n_atoms = 4, 150, 150 * ATOM_CHUNK
    val = rng.integers(0, 6, (n_d, n_parts)).astype(np.float64)  # many ties
    idx = np.arange(n_parts)[None, :] * ATOM_CHUNK + rng.integers(0, ATOM_CHUNK, (n_d, n_parts))
    best_val = wp.full(n_d, -7.0, dtype=wp.float64, device="cpu")
    best_idx = wp.full(n_d, -7, dtype=wp.int32, device="cpu")

    def launch(values: np.ndarray, go: int) -> None:
        wp.launch_tiled(
            leak_argmax,
            dim=n_d,
            inputs=[
                wp.array(values, dtype=wp.float64, device="cpu"),
                wp.array(idx, dtype=wp.int32, device="cpu"),
                wp.array([n_d - 1], dtype=wp.int32, device="cpu"),
                wp.array([go], dtype=wp.int32, device="cpu"),
                n_atoms,
                best_val,
                best_idx,
            ],
            block_dim=ARGMAX_BLOCK,
            device="cpu",
        )

    launch(val, go=1)
    first = np.argmax(val, axis=1)
    np.testing.assert_array_equal(best_val.numpy()[:-1], val.max(axis=1)[:-1])
    np.testing.assert_array_equal(best_idx.numpy()[:-1], idx[np.arange(n_d), first][:-1])
    assert best_val.numpy()[-1] == -7.0 and best_idx.numpy()[-1] == -7
    launch(val + 100.0, go=0)  # a round after convergence (leak_gate): nothing written
    np.testing.assert_array_equal(best_val.numpy()[:-1], val.max(axis=1)[:-1])


@pytest.mark.parametrize("n_det", [1, GROUP + 3])
def test_leak_project_matches_numpy(n_det):
    """``leak_group`` + ``leak_project`` against ``atoms @ p_d`` and ``atoms @ s_d`` on random
    float32 atoms and float64 profiles; rows past ``n_det`` are left alone."""
    rng = np.random.default_rng(n_det)
    n_b, n_atoms, n_cols, d_max = 37, 301, 11, 2 * GROUP
    prof = rng.standard_normal((d_max, n_b)) + 1j * rng.standard_normal((d_max, n_b))
    sym = rng.standard_normal((n_b, n_cols))
    col = rng.integers(0, n_cols, d_max).astype(np.int32)
    atoms = rng.standard_normal((n_atoms, n_b)).astype(np.float32)
    cpu = functools.partial(wp.array, device="cpu")
    prof_wp = cpu(prof.reshape(-1).view(np.float64).reshape(-1, 2), dtype=wp.vec2d)
    count = cpu([n_det], dtype=wp.int32)
    group = wp.zeros((d_max // GROUP, n_b), dtype=mat3g, device="cpu")
    ap = wp.full((d_max, n_atoms), wp.vec2d(7.0, 7.0), dtype=wp.vec2d, device="cpu")
    asym = wp.full((d_max, n_atoms), 7.0, dtype=wp.float64, device="cpu")
    sym_wp = cpu(sym, dtype=wp.float64)
    wp.launch(
        leak_group,
        dim=group.shape,
        inputs=[prof_wp, sym_wp, cpu(col, dtype=wp.int32), count, group],
        device="cpu",
    )
    wp.launch(
        leak_project,
        dim=(group.shape[0], n_atoms),
        inputs=[group, cpu(np.ascontiguousarray(atoms.T), dtype=wp.float32), count, ap, asym],
        device="cpu",
    )
    a64 = atoms.astype(np.float64)
    ap_np = ap.numpy().view(np.complex128)[..., 0]
    np.testing.assert_allclose(ap_np[:n_det], (a64 @ prof[:n_det].T).T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(asym.numpy()[:n_det], (a64 @ sym[:, col[:n_det]]).T, rtol=1e-12)
    assert np.all(ap_np[n_det:] == 7.0 + 7.0j) and np.all(asym.numpy()[n_det:] == 7.0)
