"""The trace / sense / map stages end to end, and the scan builders for `simulate`."""

import argparse
import json
from pathlib import Path

import numpy as np
import warp as wp

from radarmap.filter import PhdConfig
from radarmap.frontend_cli import raytrace_scans, register, scans_from_paths
from radarmap.propagation import load_paths
from radarmap.scenario import scenario_from_dict
from radarmap.simulate import evaluate_run

wp.config.quiet = True
FIXTURE = Path(__file__).parent / "fixtures" / "sionna" / "room_20cm.json.xz"
ROOM = {
    "name": "room",
    "walls": [[0, 0, 6, 0], [6, 0, 6, 4], {"xy": [6, 4, 0, 4], "material": "glass"}, [0, 4, 0, 0]],
    "scatterers": [[4.5, 1.0]],
    "trajectory": {"waypoints": [[1.0, 2.0], [3.0, 2.0]], "step_m": 1.0},
}


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="radarmap")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_trace_sense_map(tmp_path, capsys):
    scenario = tmp_path / "room.json"
    scenario.write_text(json.dumps(ROOM))
    paths, dets, out = tmp_path / "paths.json", tmp_path / "det.jsonl", tmp_path / "map.json"
    assert _run(["trace", str(scenario), "-o", str(paths), "--step", "0.5"]) == 0
    doc = load_paths(paths)
    assert len(doc.paths) == 5 and doc.walls.shape == (4, 4)
    assert _run(["sense", str(paths), "-o", str(dets), "--seed", "1"]) == 0
    lines = [json.loads(t) for t in dets.read_text().splitlines()]
    assert [ln["step"] for ln in lines] == list(range(5))
    first = np.array(lines[0]["detections"])
    # The four walls are seen at their perpendicular feet from (1, 2): 2, 5, 2, 1 m.
    for rng_m, az in ((2.0, -np.pi / 2), (5.0, 0.0), (2.0, np.pi / 2), (1.0, np.pi)):
        err = np.hypot(first[:, 0] - rng_m, np.angle(np.exp(1j * (first[:, 1] - az))))
        assert err.min() < 0.02
    assert _run(["map", str(dets), "-o", str(out)]) == 0
    assert "landmarks" in capsys.readouterr().out
    assert isinstance(json.loads(out.read_text()), dict)


def test_raytrace_scans_feed_evaluate_run():
    sc = scenario_from_dict(ROOM)
    scans = raytrace_scans(sc, 1.0, seed=0)
    assert len(scans) == 3
    for scan in scans:
        assert len(scan.truth) >= 4
        found = set(scan.detection_source[scan.detection_source >= 0])
        assert set(scan.truth.source[:4]) <= found  # every visible wall detected
    result = evaluate_run(0, 0, sc, scans, PhdConfig())
    assert len(result.history) == 3


def test_scans_from_sionna_paths():
    doc = load_paths(FIXTURE)
    doc = type(doc)(doc.carrier_hz, doc.walls, doc.scatterers, doc.ue[::8], doc.paths[::8])
    scenario, scans = scans_from_paths(doc, seed=0)
    assert len(scans) == 3 and scenario.walls.shape == (5, 4)
    for scan in scans:
        # Walls only: the truth point of the 0.3 m pillar is its centre, its echo the face.
        matched = (scan.detection_source >= 0) & (scan.detection_source < len(scenario.walls))
        assert matched.sum() >= 3
        z = scan.detections[matched]
        src = scan.detection_source[matched]
        idx = [list(scan.truth.source).index(s) for s in src]
        rel = scan.truth.xy[idx] - scan.ue_xy
        np.testing.assert_allclose(z[:, 0], np.hypot(rel[:, 0], rel[:, 1]), atol=0.05)


def test_raytrace_preset_and_detection_attribution():
    from radarmap.filter.config import preset_config
    from radarmap.frontend_cli import ATTRIBUTION_LABELS, attribute_detections, make_frontend
    from radarmap.propagation import trace

    cfg = preset_config("raytrace")
    np.testing.assert_allclose(np.diag(cfg.measurement_cov), [0.05**2, np.deg2rad(1.0) ** 2])
    assert cfg.gate_threshold == preset_config("tuned").gate_threshold
    sc = scenario_from_dict(ROOM)
    fe = make_frontend("numpy")
    paths = trace(sc, [1.0, 2.0])
    dets = fe.sense(paths, np.random.default_rng(0))
    origin = attribute_detections(paths, dets, fe.radar)
    assert len(origin) == len(dets)
    labels = {ATTRIBUTION_LABELS[i] for i in origin}
    assert "single-bounce wall" in labels and "scatterer" in labels
