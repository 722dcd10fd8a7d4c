"""Radar front-end stages of the ``radarmap`` command line: ``trace``, ``sense`` and ``map``.

* ``radarmap trace SCENARIO -o paths.json [--step M] [--max-bounces 3]``: image-method paths
  at every UE position of the scenario's track (:mod:`radarmap.propagation`).
* ``radarmap sense paths.json -o detections.jsonl``: beam-sweep IQ synthesis, OFDM correlation
  and range-angle detection (:mod:`radarmap.radar`) for every position; each line is
  ``{"step": k, "ue": [x, y], "detections": [[range_m, azimuth_rad], ...],
  "covariances": [[[...], [...]], ...]}``.
* ``radarmap map detections.jsonl -o map.json``: the EK-PHD filter and the paper's
  post-processing; writes the map (``MapEstimate.to_dict()``).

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

from radarmap.filter import PhdConfig
from radarmap.mapping import postprocess
from radarmap.measurement import CLUTTER_SOURCE, Scan, SingleBounceModel, VisibleLandmarks
from radarmap.propagation import (
    PathsDocument,
    TracerConfig,
    load_paths,
    save_paths,
    trace_track,
)
from radarmap.radar.config import RadarConfig
from radarmap.radar.detection import Detections, Detector, DetectorConfig
from radarmap.radar.pipeline import Frontend
from radarmap.scenario import DEFAULT_MAX_RANGE_M, Scenario, load_scenario
from radarmap.simulate import run_filter

__all__ = [
    "MATCH_RADIUS_M",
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
    config = PhdConfig()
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
        description="Run the EK-PHD filter (the paper's parameters) over detections.jsonl, "
        "post-process the landmark tracks and write the map as JSON.",
    )
    mp.add_argument("detections", help="detections.jsonl from `radarmap sense`")
    mp.add_argument("-o", "--output", required=True, metavar="MAP.json")
    mp.set_defaults(func=_cmd_map)
