"""Radar front-end stages of the ``radarmap`` command line: ``trace``, ``sense`` and ``map``.

* ``radarmap trace SCENARIO -o paths.json [--step M] [--max-bounces 3]``: image-method paths
  at every UE position of the scenario's track (:mod:`radarmap.propagation`).
* ``radarmap sense paths.json -o detections.jsonl``: beam-sweep IQ synthesis, OFDM correlation
  and range-angle detection (:mod:`radarmap.radar`) for every position; each line is
  ``{"step": k, "ue": [x, y], "detections": [[range_m, azimuth_rad], ...],
  "covariances": [[[...], [...]], ...]}``.
* ``radarmap map detections.jsonl -o map.json [--preset raytrace]``: the EK-PHD filter and
  the paper's post-processing; writes the map (``MapEstimate.to_dict()``).
* ``radarmap evaluate-raytrace [SCENARIO] --out DIR``: the paper's realistic evaluation (its
  Fig. 2) on the full chain at 1 m and 0.1 m steps, for several filter presets and seeds:
  ``fig2_1m.png``, ``fig2_0.1m.png``, ``results.md``, ``results.json``
  (:func:`evaluate_raytrace`). Each detection is also attributed to the path that dominates
  its cell (:func:`attribute_detections`), which shows where ghosts come from.

:func:`raytrace_scans` (trace + sense for a scenario, truth from the single-bounce visibility
model) and :func:`scans_from_paths` (sense for a paths document whose ``scene`` is the truth)
return :class:`radarmap.measurement.Scan` lists for ``radarmap.simulate.evaluate_run``.
A detection's ``detection_source`` is the truth landmark within ``MATCH_RADIUS_M`` of its point
(nearest), else ``-1`` (a ghost or clutter).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from radarmap.filter.config import PRESETS, preset_config
from radarmap.geometry import wrap_angle
from radarmap.mapping import postprocess
from radarmap.measurement import CLUTTER_SOURCE, Scan, SingleBounceModel, VisibleLandmarks
from radarmap.propagation import (
    PathsDocument,
    PathSet,
    TracerConfig,
    load_paths,
    save_paths,
    trace_track,
)
from radarmap.propagation.materials import C0
from radarmap.propagation.tracer import KIND_EDGE, KIND_SCATTERER
from radarmap.radar.array import beamformers, steering
from radarmap.radar.config import RadarConfig
from radarmap.radar.detection import Detections, Detector, DetectorConfig
from radarmap.radar.pipeline import Frontend
from radarmap.scenario import DEFAULT_MAX_RANGE_M, Scenario, load_scenario
from radarmap.simulate import evaluate_run, run_filter

__all__ = [
    "MATCH_RADIUS_M",
    "attribute_detections",
    "evaluate_raytrace",
    "make_frontend",
    "raytrace_scans",
    "read_detections",
    "register",
    "scans_from_paths",
    "scenario_from_paths",
    "sense_paths",
    "sensed_scans",
    "trace_scenario",
    "write_detections",
]

MATCH_RADIUS_M = 0.3
"""A detection within this distance of a truth landmark is attributed to it."""


def make_frontend(
    backend: str = "warp",
    device: str = "cpu",
    radar: RadarConfig | None = None,
    detector: DetectorConfig | None = None,
) -> Frontend:
    """A :class:`Frontend` with the paper's radar (default) and the given detector settings."""
    radar = radar or RadarConfig()
    return Frontend(radar, Detector(radar, detector), backend, device)


def trace_scenario(
    scenario: Scenario, step_m: float | None = None, config: TracerConfig | None = None
) -> PathsDocument:
    """Paths at every UE position of ``scenario.ue_positions(step_m)``."""
    cfg = config or TracerConfig()
    ue = scenario.ue_positions(step_m)
    paths = trace_track(scenario, ue, cfg)
    ue3 = np.column_stack((ue, np.full(len(ue), cfg.ue_z_m)))
    return PathsDocument(
        cfg.carrier_hz, scenario.walls.copy(), scenario.scatterers.copy(), ue3, paths
    )


def _position_rngs(seed: int, count: int) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(count)]


def sense_paths(
    doc: PathsDocument, seed: int, frontend: Frontend | None = None
) -> list[Detections]:
    """Detections at every position of ``doc`` (position k uses child k of ``seed``)."""
    fe = frontend or make_frontend()
    if doc.carrier_hz != fe.radar.carrier_hz:
        raise ValueError(
            f"carrier_hz: the paths are at {doc.carrier_hz:g} Hz, the radar at "
            f"{fe.radar.carrier_hz:g} Hz"
        )
    rngs = _position_rngs(seed, len(doc.paths))
    return [fe.sense(ps, rng) for ps, rng in zip(doc.paths, rngs, strict=True)]


def _scan(step: int, ue: np.ndarray, dets: Detections, truth: VisibleLandmarks) -> Scan:
    z = dets.z.reshape(-1, 2)
    source = np.full(len(z), CLUTTER_SOURCE, dtype=np.intp)
    if len(z) and len(truth.xy):
        xy = ue + z[:, :1] * np.column_stack((np.cos(z[:, 1]), np.sin(z[:, 1])))
        dist = np.linalg.norm(xy[:, None, :] - truth.xy[None, :, :], axis=2)
        near = dist.argmin(axis=1)
        hit = dist[np.arange(len(z)), near] <= MATCH_RADIUS_M
        source[hit] = truth.source[near[hit]]
    return Scan(
        step=step,
        ue_xy=np.asarray(ue, dtype=np.float64),
        detections=z,
        detection_source=source,
        truth=truth,
    )


def raytrace_scans(
    scenario: Scenario,
    step_m: float | None,
    seed: int,
    tracer: TracerConfig | None = None,
    frontend: Frontend | None = None,
) -> list[Scan]:
    """Trace + sense along the scenario's track; the truth is the single-bounce visibility."""
    return sensed_scans(trace_scenario(scenario, step_m, tracer), scenario, seed, frontend)


def sensed_scans(
    doc: PathsDocument, scenario: Scenario, seed: int, frontend: Frontend | None = None
) -> list[Scan]:
    """Sense every position of ``doc`` (IQ noise from ``seed``); truth from ``scenario``."""
    dets = sense_paths(doc, seed, frontend)
    model = SingleBounceModel()
    ue = doc.ue[:, :2]
    return [
        _scan(k, ue[k], d, model.visible_landmarks(scenario, ue[k])) for k, d in enumerate(dets)
    ]


def scenario_from_paths(doc: PathsDocument, name: str = "paths") -> Scenario:
    """A scenario whose walls and scatterers are the paths' ``scene`` and whose track is the
    polyline of the UE positions (repeated positions dropped; a single position gets a 1 mm
    second waypoint). Materials are ``concrete`` (the truth needs none)."""
    if len(doc.ue) == 0:
        raise ValueError("positions: empty")
    ue = doc.ue[:, :2]
    keep = np.concatenate(([True], np.hypot(*np.diff(ue, axis=0).T) > 1e-6))
    wp = ue[keep]
    if len(wp) == 1:
        wp = np.vstack((wp, wp + np.array([1e-3, 0.0])))
    steps = np.hypot(*np.diff(wp, axis=0).T)
    return Scenario(
        name=name,
        walls=doc.walls,
        materials=("concrete",) * len(doc.walls),
        scatterers=doc.scatterers,
        waypoints=wp,
        step_m=float(np.mean(steps)),
        max_range_m=DEFAULT_MAX_RANGE_M,
    )


def scans_from_paths(
    doc: PathsDocument, seed: int, frontend: Frontend | None = None, name: str = "paths"
) -> tuple[Scenario, list[Scan]]:
    """Sense every position of ``doc``; the truth is its scene (:func:`scenario_from_paths`)."""
    scenario = scenario_from_paths(doc, name)
    return scenario, sensed_scans(doc, scenario, seed, frontend)


def write_detections(path: Path, ue: np.ndarray, dets: list[Detections]) -> None:
    """detections.jsonl: one line per position (module docstring)."""
    with path.open("w", encoding="utf-8") as f:
        for k, (p, d) in enumerate(zip(ue, dets, strict=True)):
            line = {
                "step": k,
                "ue": [float(p[0]), float(p[1])],
                "detections": d.z.tolist(),
                "covariances": d.cov.tolist(),
            }
            f.write(json.dumps(line) + "\n")


def read_detections(path: str | Path) -> list[Scan]:
    """Scans (with empty truth) from a detections.jsonl file; errors name the line and key."""
    empty = VisibleLandmarks(np.zeros((0, 2)), np.zeros(0, np.int8), np.zeros(0, np.intp))
    scans = []
    for i, text in enumerate(Path(path).read_text(encoding="utf-8").splitlines()):
        if not text.strip():
            continue
        line = json.loads(text)
        for key in ("step", "ue", "detections"):
            if key not in line:
                raise ValueError(f"{path}:{i + 1}: {key}: missing")
        z = np.asarray(line["detections"], dtype=np.float64).reshape(-1, 2)
        scans.append(
            Scan(
                step=int(line["step"]),
                ue_xy=np.asarray(line["ue"], dtype=np.float64).reshape(2),
                detections=z,
                detection_source=np.full(len(z), CLUTTER_SOURCE, dtype=np.intp),
                truth=empty,
            )
        )
    return scans


ATTRIBUTION_LABELS = (
    "single-bounce wall",
    "scatterer",
    "wall end (diffraction)",
    "multi-bounce, on its path",
    "leakage (beam sidelobes)",
)


def attribute_detections(paths: PathSet, dets: Detections, radar: RadarConfig) -> np.ndarray:
    """For every detection, the index into :data:`ATTRIBUTION_LABELS` of its origin.

    The dominating path of a detection is the one that contributes most power to its cell: the
    two-way gain of a beam steered at the detected azimuth toward the path's AoD and AoA times
    the window response at the range offset. A detection within 0.1 m and 3 degrees of its
    dominating path's AoD is *on* that path (single-bounce wall, scatterer, wall end or
    multi-bounce); otherwise it is *leakage*: energy of a path seen through the beam pattern's
    sidelobes, mostly paths with AoD != AoA (wall -> opposite wall), whose product of two
    sidelobe gains peaks away from both angles.
    """
    out = np.zeros(len(dets), dtype=np.int64)
    if len(dets) == 0 or len(paths) == 0:
        return np.full(len(dets), 4, dtype=np.int64)
    det = Detector(radar, DetectorConfig())
    f = beamformers(radar, dets.z[:, 1])
    a_r = np.conj(f) @ steering(radar, paths.aoa_az, paths.aoa_el).T
    a_t = np.conj(np.conj(f) @ steering(radar, paths.aod_az, paths.aod_el).T)
    rng = paths.delay_s * C0 / 2
    win = det._window_power((dets.z[:, :1] - rng[None, :]) / radar.bin_m)
    contrib = np.abs(a_r * a_t * paths.gain[None, :]) ** 2 * win
    for j, i in enumerate(np.argmax(contrib, axis=1)):
        on = abs(dets.z[j, 0] - rng[i]) < 0.1
        on &= abs(wrap_angle(dets.z[j, 1] - paths.aod_az[i])) < np.deg2rad(3.0)
        if not on:
            out[j] = 4
        elif paths.kind[i] == KIND_SCATTERER:
            out[j] = 1
        elif paths.kind[i] == KIND_EDGE:
            out[j] = 2
        else:
            out[j] = 0 if paths.bounces[i] == 1 else 3
    return out


def _run_numbers(result) -> dict:
    q = result.quality
    return {
        "rmse_m": result.postprocessed.rmse_run_m,
        "gospa": float(np.mean(result.postprocessed.gospa)),
        "landmarks": q.landmarks,
        "reflectors": q.reflectors,
        "scatterers": q.scatterers,
        "ghosts": q.ghosts,
        "walls_as_scatterers": q.walls_as_scatterers,
        "scatterers_as_walls": q.scatterers_as_walls,
    }


def evaluate_raytrace(
    scenario: Scenario,
    out: Path,
    presets: list[str],
    seeds: int = 3,
    fine_seeds: int = 1,
    fine_positions: int | None = None,
    seed: int = 0,
    backend: str = "warp",
    log=print,
) -> dict:
    """The paper's realistic evaluation on the full chain (module docstring); returns the
    results document also written to ``out/results.json``."""
    from radarmap.plotting import detections_xy, save_map_figure

    out.mkdir(parents=True, exist_ok=True)
    fe = make_frontend(backend)
    doc: dict = {"scenario": scenario.name, "presets": presets, "steps": {}}
    for step_m, n_seeds, tag in ((1.0, seeds, "1m"), (0.1, fine_seeds, "0.1m")):
        paths = trace_scenario(scenario, step_m)
        if step_m < 1.0 and fine_positions is not None:
            paths = PathsDocument(
                paths.carrier_hz,
                paths.walls,
                paths.scatterers,
                paths.ue[:fine_positions],
                paths.paths[:fine_positions],
            )
        runs: dict[str, list] = {p: [] for p in presets}
        counts = np.zeros(len(ATTRIBUTION_LABELS), dtype=np.int64)
        drawn = None
        for s in range(seed, seed + n_seeds):
            dets = sense_paths(paths, s, fe)
            model = SingleBounceModel()
            ue = paths.ue[:, :2]
            scans = [
                _scan(k, ue[k], d, model.visible_landmarks(scenario, ue[k]))
                for k, d in enumerate(dets)
            ]
            if s == seed:
                for ps, d in zip(paths.paths, dets, strict=True):
                    counts += np.bincount(
                        attribute_detections(ps, d, fe.radar), minlength=len(counts)
                    )
            for p in presets:
                result = evaluate_run(0, s, scenario, scans, preset_config(p))
                runs[p].append({"seed": s, **_run_numbers(result)})
                if s == seed and p == presets[0]:
                    drawn = result
                log(f"{tag} seed {s} {p}: {runs[p][-1]}")
        summary = {
            p: {
                k: float(np.mean([r[k] for r in rs]))
                for k in rs[0]
                if k != "seed" and rs[0][k] is not None
            }
            for p, rs in runs.items()
        }
        doc["steps"][tag] = {
            "step_m": step_m,
            "positions": len(paths.paths),
            "seeds": list(range(seed, seed + n_seeds)),
            "detections_by_origin": dict(zip(ATTRIBUTION_LABELS, counts.tolist(), strict=True)),
            "runs": runs,
            "mean": summary,
        }
        if drawn is not None:
            m = summary[presets[0]]
            xy = np.vstack(
                [detections_xy(sc.ue_xy, sc.detections) for sc in drawn.scans if len(sc.detections)]
            )
            title = (
                f"{scenario.name}, ray traced, {step_m:g} m steps ({len(paths.paths)} positions), "
                f"preset {presets[0]}: RMSE {m['rmse_m']:.3f} m, ghosts {m['ghosts']:g}, "
                f"walls as scatterers {m['walls_as_scatterers']:g}, "
                f"scatterers as walls {m['scatterers_as_walls']:g}"
            )
            track = np.array([sc.ue_xy for sc in drawn.scans])
            save_map_figure(out / f"fig2_{tag}.png", scenario, track, drawn.map, xy, title)
    (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "results.md").write_text(_results_markdown(doc))
    return doc


def _results_markdown(doc: dict) -> str:
    lines = [
        f"# Ray-traced evaluation: {doc['scenario']}",
        "",
        "Full chain: image-method tracer (<= 3 bounces, scatterers, wall-end diffraction), "
        "180-beam IQ synthesis, OFDM correlation, detection, EK-PHD filter, post-processing. "
        "Means over seeds (IQ noise and symbols); the paper: one triple-reflection ghost and "
        "three walls taken for scatterers, ~10 cm landmark accuracy.",
        "",
        "| step | positions | seeds | preset | RMSE post [m] | GOSPA | landmarks | ghosts "
        "| walls as scatterers | scatterers as walls |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for st in doc["steps"].values():
        for p, m in st["mean"].items():
            lines.append(
                f"| {st['step_m']:g} m | {st['positions']} | {len(st['seeds'])} | {p} "
                f"| {m['rmse_m']:.3f} | {m['gospa']:.3f} | {m['landmarks']:.1f} "
                f"| {m['ghosts']:.1f} | {m['walls_as_scatterers']:.1f} "
                f"| {m['scatterers_as_walls']:.1f} |"
            )
    lines += ["", "Detections by origin (first seed):", ""]
    lines += ["| step | " + " | ".join(ATTRIBUTION_LABELS) + " |"]
    lines += ["|---" * (len(ATTRIBUTION_LABELS) + 1) + "|"]
    for st in doc["steps"].values():
        c = st["detections_by_origin"]
        lines.append(f"| {st['step_m']:g} m | " + " | ".join(str(c[k]) for k in c) + " |")
    lines += [
        "",
        "A ghost lies (median over its samples) more than 0.5 m from every true wall and "
        "scatterer; a misclassified landmark is of the other type than the true landmarks "
        "nearest to its samples (`radarmap.evaluation.map_quality`). RMSE and GOSPA (c = 1 m, "
        "p = 2) are per step against the visible single-bounce truth, pooled over the run. "
        "Leakage (paths with AoD != AoA through the beam sidelobes) is what the detector's "
        "leakage test (`radarmap/radar/detection.py`, *Leakage*) leaves; the IQ noise is "
        "30-80 dB below the echoes, so seeds differ by micrometres and the spread over seeds "
        "is negligible. Command: `radarmap evaluate-raytrace --out DIR`.",
    ]
    return "\n".join(lines) + "\n"


def _cmd_evaluate_raytrace(args: argparse.Namespace) -> int:
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    for p in presets:
        if p not in PRESETS:
            raise SystemExit(f"--presets: unknown preset {p!r}; one of {sorted(PRESETS)}")
    evaluate_raytrace(
        load_scenario(args.scenario),
        Path(args.out),
        presets,
        args.seeds,
        args.fine_seeds,
        args.fine_positions,
        args.seed,
        args.backend,
    )
    print((Path(args.out) / "results.md").read_text(), end="")
    print(f"wrote {args.out}/fig2_1m.png, fig2_0.1m.png, results.md, results.json")
    return 0


def _cmd_trace(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    doc = trace_scenario(scenario, args.step, TracerConfig(max_bounces=args.max_bounces))
    save_paths(args.output, doc)
    n = sum(len(p) for p in doc.paths)
    print(f"wrote {args.output}: {len(doc.paths)} positions, {n} paths")
    return 0


def _cmd_sense(args: argparse.Namespace) -> int:
    doc = load_paths(args.paths)
    fe = make_frontend(args.backend, args.device, RadarConfig(max_range_m=args.max_range))
    dets = sense_paths(doc, args.seed, fe)
    write_detections(Path(args.output), doc.ue[:, :2], dets)
    print(f"wrote {args.output}: {len(dets)} scans, {sum(len(d) for d in dets)} detections")
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    scans = read_detections(args.detections)
    config = preset_config(args.preset)
    history = run_filter(scans, config)
    estimate = postprocess(history, config)
    Path(args.output).write_text(json.dumps(estimate.to_dict(), indent=1) + "\n")
    print(f"wrote {args.output}: {len(estimate.landmarks)} landmarks")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``trace``, ``sense`` and ``map`` sub-commands to radarmap's parser."""
    tr = subparsers.add_parser(
        "trace",
        help="image-method ray tracing along a scenario's track",
        description="Trace specular (up to --max-bounces), scatterer and wall-end diffraction "
        "paths at every UE position and write them in the paths JSON format.",
    )
    tr.add_argument("scenario", help="a scenario JSON file or a built-in name")
    tr.add_argument("-o", "--output", required=True, metavar="PATHS.json")
    tr.add_argument(
        "--step",
        type=float,
        default=None,
        metavar="M",
        help="sampling interval along the track (default: the scenario's)",
    )
    tr.add_argument(
        "--max-bounces",
        type=int,
        default=3,
        metavar="N",
        help="highest specular reflection order (default 3)",
    )
    tr.set_defaults(func=_cmd_trace)

    se = subparsers.add_parser(
        "sense",
        help="beam-sweep IQ synthesis, correlation and detection from a paths file",
        description="For every position of a paths file (radarmap's or an imported tracer's), "
        "synthesise the 180-beam sweep of eq. (1), correlate it (Warp kernel) and detect "
        "range-azimuth targets; writes one JSON line per position.",
    )
    se.add_argument("paths", help="paths JSON (.json, .json.xz, .json.gz)")
    se.add_argument("-o", "--output", required=True, metavar="DETECTIONS.jsonl")
    se.add_argument("--seed", type=int, default=0, help="random seed (symbols and noise)")
    se.add_argument("--backend", choices=["warp", "numpy"], default="warp")
    se.add_argument("--device", default="cpu", help="Warp device (default: cpu)")
    se.add_argument(
        "--max-range",
        type=float,
        default=DEFAULT_MAX_RANGE_M,
        metavar="M",
        help="largest range processed (default 10 m)",
    )
    se.set_defaults(func=_cmd_sense)

    mp = subparsers.add_parser(
        "map",
        help="EK-PHD mapping of a detections file",
        description="Run the EK-PHD filter (--preset) over detections.jsonl, "
        "post-process the landmark tracks and write the map as JSON.",
    )
    mp.add_argument("detections", help="detections.jsonl from `radarmap sense`")
    mp.add_argument("-o", "--output", required=True, metavar="MAP.json")
    mp.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="raytrace",
        help="filter parameters (default raytrace: Sigma matched to the front end's accuracy; "
        "'paper' for the paper's values)",
    )
    mp.set_defaults(func=_cmd_map)

    ev = subparsers.add_parser(
        "evaluate-raytrace",
        help="the paper's realistic evaluation (Fig. 2) on the full ray-traced chain",
        description="Trace the scenario at 1 m and 0.1 m steps, sense every position (IQ "
        "synthesis, correlation, detection) for several seeds, map with several filter "
        "presets, and write fig2_1m.png, fig2_0.1m.png, results.md and results.json.",
    )
    ev.add_argument("scenario", nargs="?", default="corridor", help="scenario (default corridor)")
    ev.add_argument("--out", default="docs/results/raytrace", metavar="DIR")
    ev.add_argument("--seeds", type=int, default=3, metavar="N", help="seeds at 1 m (default 3)")
    ev.add_argument(
        "--fine-seeds", type=int, default=1, metavar="N", help="seeds at 0.1 m (default 1)"
    )
    ev.add_argument(
        "--fine-positions",
        type=int,
        default=None,
        metavar="N",
        help="only the first N positions of the 0.1 m track (default: all)",
    )
    ev.add_argument(
        "--presets",
        default="raytrace,tuned,matched,paper",
        help="comma-separated filter presets; the first is drawn (default %(default)s)",
    )
    ev.add_argument("--seed", type=int, default=0, help="first seed")
    ev.add_argument("--backend", choices=["warp", "numpy"], default="warp")
    ev.set_defaults(func=_cmd_evaluate_raytrace)
