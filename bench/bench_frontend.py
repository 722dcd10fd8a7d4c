"""Benchmark of the radar front end: one full sweep (180 beams x 14 symbols x 3168 subcarriers)
correlated (Warp kernel) and detected, plus the single-path detection accuracy.

    python bench/bench_frontend.py --device cuda:0 --out DIR   # or --device cpu

Timings (median of ``--repeats``): ``correlate_device_s`` the two kernel launches on data
already on the device (synchronised); ``correlate_total_s`` including the host -> device copy
of ``y`` and ``x`` and the copy back; ``detect_s`` the detector (numpy, host);
``sweep_s`` = correlate_total + detect; ``detect_device_s`` the Warp detector
(:class:`radarmap.kernels.detection.DeviceDetector`) on the correlation output already on the
device, including its read-backs (packed rows + status, one per leakage round);
``sweep_device_s`` the two correlation launches plus the device detection (data on the
device); ``corridor`` the same device sweep on a ray-traced corridor position (3 m along the
built-in corridor at 1 m steps, up to 3 bounces: tens of detections and several leakage
rounds, the realistic load). Bytes moved by launch 1: ``y`` and ``x`` complex64 (2 x 63.9
MB) read plus ``Hhat`` written; the floor at 3.35 TB/s (H100 SXM HBM3) is reported.
Writes ``DIR/bench_frontend.json``.

``--profile`` adds Warp's CUDA activity timing (:func:`warp.timing_begin`) of one warmed-up
correlation and one warmed-up device detection: device time per kernel / memcpy / memset name
(calls, total ms) next to the host wall time of the same call, printed and stored under
``"profile"`` in the JSON (no activity is recorded on the CPU device). The detection is
profiled twice: as replayed (one CUDA graph, not itemised) and as plain launches
(``DeviceDetector.use_graph = False``, ``"detection_kernels"``: device ms per kernel); the
range-profile launch is timed per ``PROFILE_VARIANTS`` layout (``"range_profile_variants"``).

``--compare-l1`` instead compares the detector's estimator (parabolic + zoom-DFT range, ML
beam-pattern angle) with the l1-regularised least-squares estimator of
:mod:`radarmap.radar.sparse` on the same sweeps (single wall echoes at 1-10 m, pairs of close
echoes) and writes ``DIR/compare_l1.json`` and ``DIR/compare_l1.md``::

    python bench/bench_frontend.py --compare-l1 --trials 20 --out docs/results/raytrace
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import warp as wp
from benchlib import use_source_tree

use_source_tree()
from radarmap.kernels.correlation import (  # noqa: E402
    _as_vec2,
    correlate_warp,
    correlation_kernels,
    correlation_tables,
    launch_correlation,
    launch_range_profile,
)
from radarmap.kernels.detection import DeviceDetector  # noqa: E402
from radarmap.propagation import PathSet  # noqa: E402
from radarmap.propagation.tracer import trace  # noqa: E402
from radarmap.radar import Frontend, RadarConfig, single_path_accuracy, wall_echo  # noqa: E402
from radarmap.radar.correlation import correlate_numpy  # noqa: E402
from radarmap.radar.detection import Detections, Detector  # noqa: E402
from radarmap.radar.sparse import L1Config, compare_estimators  # noqa: E402
from radarmap.radar.synthesis import synthesize_sweep  # noqa: E402
from radarmap.scenario import load_scenario  # noqa: E402

HBM_BYTES_PER_S = 3.35e12


def _median_time(fn, repeats: int, sync: str | None = None) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if sync is not None:
            wp.synchronize_device(sync)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _agreement(device: Detections, reference: Detections) -> tuple[bool, float]:
    """Same count, beams and bins; then the largest ``|dz|`` (NaN where they differ)."""
    same = len(device) == len(reference) and bool(
        np.array_equal(device.beam, reference.beam) and np.array_equal(device.bin, reference.bin)
    )
    dz = float(np.max(np.abs(device.z - reference.z), initial=0.0)) if same else float("nan")
    return same, dz


def profile(name: str, fn: Callable[[], object], device: str) -> dict:
    """Device time per activity name of one call of ``fn`` (CUDA activity timing) and its host
    wall time; the table is printed."""
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    t0 = time.perf_counter()
    fn()
    wp.synchronize_device(device)
    wall_s = time.perf_counter() - t0
    results = wp.timing_end()
    per_name: dict[str, list[float]] = {}
    for res in results:
        per_name.setdefault(res.name, []).append(res.elapsed)
    rows = sorted(
        ({"name": k, "calls": len(v), "ms": float(sum(v))} for k, v in per_name.items()),
        key=lambda row: -row["ms"],
    )
    device_ms = float(sum(row["ms"] for row in rows))
    print(f"\n| {name}: activity | calls | device ms |\n|---|---|---|")
    for row in rows:
        print(f"| {row['name']} | {row['calls']} | {row['ms']:.4f} |")
    print(f"| all device activity | {sum(r['calls'] for r in rows)} | {device_ms:.4f} |")
    print(f"| host wall time | 1 | {wall_s * 1e3:.4f} |")
    return {"activities": rows, "device_ms": device_ms, "wall_ms": wall_s * 1e3}


PROFILE_VARIANTS = ((1, 128), (4, 128), (8, 64), (8, 128), (16, 128), (16, 256))
"""``(bins per block, threads per block)`` of the range-profile table of ``--profile``."""


def tune_range_profile(h: wp.array, r: wp.array, tables: tuple, device: str) -> list[dict]:
    """Median device time of the range-profile launch per ``PROFILE_VARIANTS`` entry (printed)."""
    rows = []
    print("\n| range profile: bins per block | threads | ms |\n|---|---|---|")
    for bins, block in PROFILE_VARIANTS:

        def run(bins: int = bins, block: int = block) -> None:
            launch_range_profile(h, r, tables, device, bins, block)

        run()
        sec = _median_time(run, 20, sync=device)
        rows.append({"bins": bins, "block_dim": block, "ms": sec * 1e3})
        print(f"| {bins} | {block} | {sec * 1e3:.4f} |")
    return rows


def compare_l1(trials: int, out: Path) -> list[dict]:
    """The estimator comparison table (module docstring)."""
    rng = np.random.default_rng(7)
    single = [[(rng.uniform(1.0, 10.0), rng.uniform(-np.pi, np.pi))] for _ in range(trials)]
    cases = {"single path, 1-10 m": single}
    for sep in (0.3, 0.5, 0.8):
        cases[f"two paths, {sep:g} m apart in range"] = [[(4.0, 0.3), (4.0 + sep, 0.3)]] * 2
    for sep in (8, 14, 20):
        cases[f"two paths, {sep} deg apart"] = [[(4.0, 0.3), (4.0, 0.3 + np.deg2rad(sep))]] * 2
    l1 = L1Config(patch_bins=4.0, grid_half_bins=3.0, grid_half_deg=6.0, grid_step_deg=0.5)
    t0 = time.perf_counter()
    rows = compare_estimators(Detector(RadarConfig()), cases, seed=3, l1=l1)
    lines = [
        "| case | estimator | paths | resolved | range RMSE [m] | azimuth RMSE [deg] |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        rr = "-" if r["range_rmse_m"] is None else f"{r['range_rmse_m']:.2e}"
        ar = "-" if r["azimuth_rmse_deg"] is None else f"{r['azimuth_rmse_deg']:.2e}"
        lines.append(
            f"| {r['case']} | {r['estimator']} | {r['paths']} | {r['resolved']} | {rr} | {ar} |"
        )
    out.mkdir(parents=True, exist_ok=True)
    doc = {"l1_config": l1.__dict__, "rows": rows, "seconds": time.perf_counter() - t0}
    (out / "compare_l1.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "compare_l1.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--trials", type=int, default=20, help="single-path accuracy trials")
    ap.add_argument("--compare-l1", action="store_true", help="estimator comparison only")
    ap.add_argument("--profile", action="store_true", help="CUDA activity timing per kernel")
    args = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    if args.compare_l1:
        compare_l1(args.trials, Path(args.out))
        return 0
    cfg = RadarConfig()
    rng = np.random.default_rng(0)
    paths = PathSet.concat([wall_echo(1.5, 0.3), wall_echo(4.2, -2.0), wall_echo(7.7, 2.4)])
    t0 = time.perf_counter()
    sweep = synthesize_sweep(paths, cfg, rng)
    synth_s = time.perf_counter() - t0
    detector = Detector(cfg)
    dev = args.device

    # Warm-up (kernel compilation) and agreement with the numpy twin.
    h, r = correlate_warp(sweep.y, sweep.x, cfg.window_weights, cfg.n_fft, cfg.n_bins, dev)
    _, r_np = correlate_numpy(sweep.y, sweep.x, cfg.window_weights, cfg.n_fft, cfg.n_bins)
    rel_err = float(np.max(np.abs(r - r_np)) / np.max(np.abs(r_np)))

    total_s = _median_time(
        lambda: correlate_warp(sweep.y, sweep.x, cfg.window_weights, cfg.n_fft, cfg.n_bins, dev),
        args.repeats,
    )
    # Device-resident data: only the two launches, into the device detector's input buffers.
    device_detector = DeviceDetector(cfg, detector.config, dev)
    est_k, _ = correlation_kernels(False)
    y_d, x_d = _as_vec2(sweep.y, np.float32, dev), _as_vec2(sweep.x, np.float32, dev)
    h_d, r_d = device_detector.inputs
    tables = correlation_tables(tuple(cfg.window_weights), cfg.n_fft, dev, False)

    def launches() -> None:
        launch_correlation(y_d, x_d, h_d, r_d, tables, dev)

    launches()
    wp.synchronize_device(dev)
    device_s = _median_time(launches, max(args.repeats, 20), sync=dev)

    def est_only() -> None:
        wp.launch(est_k, dim=h_d.shape, inputs=[y_d, x_d, h_d], device=dev)

    est_s = _median_time(est_only, max(args.repeats, 20), sync=dev)
    detect_s = _median_time(lambda: detector.detect(h, r), args.repeats)
    dets = detector.detect(h, r)

    # Device detection on the correlation output left on the device (warm-up compiles).
    dets_dev = device_detector.detect(h_d, r_d)
    detect_device_s = _median_time(lambda: device_detector.detect(h_d, r_d), args.repeats, dev)

    def sweep_device() -> None:
        launches()
        device_detector.detect(h_d, r_d)

    sweep_device_s = _median_time(sweep_device, args.repeats, sync=dev)
    same, dz = _agreement(dets_dev, dets)
    profiles = {}
    if args.profile:
        profiles["correlation"] = profile("correlation", launches, dev)
        profiles["detection"] = profile("detection", lambda: device_detector.detect(h_d, r_d), dev)
        device_detector.use_graph = False
        profiles["detection_kernels"] = profile(
            "detection, no graph", lambda: device_detector.detect(h_d, r_d), dev
        )
        device_detector.use_graph = True
        profiles["range_profile_variants"] = tune_range_profile(h_d, r_d, tables, dev)

    # The realistic load: a ray-traced corridor sweep, into the same device buffers.
    scenario = load_scenario("corridor")
    corridor = synthesize_sweep(trace(scenario, scenario.ue_positions(1.0)[3]), cfg, rng)
    y_d.assign(_as_vec2(corridor.y, np.float32, dev))
    x_d.assign(_as_vec2(corridor.x, np.float32, dev))
    launches()
    hc, rc = correlate_numpy(corridor.y, corridor.x, cfg.window_weights, cfg.n_fft, cfg.n_bins)
    corridor_ref = detector.detect(hc, rc)
    corridor_dev = device_detector.detect(h_d, r_d)
    corridor_same, corridor_dz = _agreement(corridor_dev, corridor_ref)
    corridor_s = _median_time(sweep_device, args.repeats, sync=dev)
    corridor_out = {
        "sweep_device_s": corridor_s,
        "detections": len(corridor_dev),
        "leakage_rounds": device_detector.rounds,
        "device_detections_match": corridor_same,
        "device_detections_max_abs_dz": corridor_dz,
    }
    if args.profile:
        device_detector.use_graph = False
        profiles["corridor_detection_kernels"] = profile(
            "corridor detection, no graph", lambda: device_detector.detect(h_d, r_d), dev
        )
        device_detector.use_graph = True

    bytes_moved = sweep.y.nbytes + sweep.x.nbytes + h.nbytes
    rep = single_path_accuracy(Frontend(cfg, detector, "warp", dev), args.trials, seed=1)
    low = Frontend(RadarConfig(tx_power_dbm=-37.0), backend="warp", device=dev)
    rep_low = single_path_accuracy(low, max(args.trials // 2, 1), seed=2)
    out = {
        "device": dev,
        "warp_device_name": str(wp.get_device(dev).name),
        "sweep_shape": list(sweep.y.shape),
        "range_bins": cfg.n_bins,
        "synthesis_s": synth_s,
        "correlate_device_s": device_s,
        "channel_estimate_launch_s": est_s,
        "correlate_total_s": total_s,
        "detect_s": detect_s,
        "sweep_s": total_s + detect_s,
        "detect_device_s": detect_device_s,
        "sweep_device_s": sweep_device_s,
        "device_detections_match": same,
        "device_detections_max_abs_dz": dz,
        "leakage_rounds": device_detector.rounds,
        "bytes_moved_launch1": bytes_moved,
        "bandwidth_floor_s_at_3.35TBps": bytes_moved / HBM_BYTES_PER_S,
        "achieved_bandwidth_launch1_GBps": bytes_moved / est_s / 1e9,
        "kernel_vs_numpy_rel_err": rel_err,
        "detections": dets.z.tolist(),
        "corridor": corridor_out,
        "profile": profiles,
        "accuracy_documented_snr": rep.to_dict(),
        "accuracy_minus_60dB_tx": rep_low.to_dict(),
    }
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "bench_frontend.json").write_text(json.dumps(out, indent=2) + "\n")
    print(
        json.dumps({k: v for k, v in out.items() if k not in ("detections", "profile")}, indent=2)
    )
    rows = [
        ("correlation launches (device)", device_s),
        ("correlation incl. copies", total_s),
        ("detection, numpy (host)", detect_s),
        ("detection, Warp (device)", detect_device_s),
        ("sweep, correlation + numpy detection", total_s + detect_s),
        ("sweep on the device (launches + detection)", sweep_device_s),
        (f"corridor sweep on the device ({len(corridor_dev)} detections)", corridor_s),
    ]
    print(f"\n| stage ({dev}, {len(dets)} detections) | ms |\n|---|---|")
    for name, sec in rows:
        print(f"| {name} | {sec * 1e3:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
