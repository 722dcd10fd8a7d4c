"""Image-method tracer, materials and the paths JSON format (incl. the Sionna RT fixture)."""

import json
import lzma
from pathlib import Path

import numpy as np
import pytest

from radarmap.propagation import (
    PathsFormatError,
    TracerConfig,
    load_paths,
    paths_from_dict,
    reflection_coefficient,
    save_paths,
    trace,
)
from radarmap.propagation.materials import C0
from radarmap.propagation.tracer import KIND_EDGE, KIND_SCATTERER, KIND_SPECULAR
from radarmap.scenario import Scenario

FIXTURE = Path(__file__).parent / "fixtures" / "sionna" / "room_20cm.json.xz"
LAM = C0 / 30e9
NO_EDGES = TracerConfig(diffraction=False)


def scene(walls, materials=None, scatterers=(), track=((-0.5, 0.0), (0.5, 0.0))) -> Scenario:
    walls = np.asarray(walls, dtype=float).reshape(-1, 4)
    return Scenario(
        name="t",
        walls=walls,
        materials=tuple(materials or ["concrete"] * len(walls)),
        scatterers=np.asarray(scatterers, dtype=float).reshape(-1, 2),
        waypoints=np.asarray(track, dtype=float),
        step_m=0.5,
    )


def test_single_wall_gives_the_perpendicular_echo():
    ps = trace(scene([[-5, 2, 5, 2]]), [0.0, 0.0], NO_EDGES)
    assert len(ps) == 1
    assert ps.delay_s[0] == pytest.approx(4.0 / C0, rel=1e-12)
    assert ps.aod_az[0] == pytest.approx(np.pi / 2) and ps.aoa_az[0] == pytest.approx(np.pi / 2)
    assert ps.bounces[0] == 1 and ps.kind[0] == KIND_SPECULAR
    np.testing.assert_allclose(ps.first_hit[0], [0.0, 2.0, 0.0], atol=1e-12)
    gamma = reflection_coefficient("concrete", 30e9, 1.0)
    expected = LAM / (4 * np.pi * 4.0) * gamma * np.exp(-2j * np.pi * 30e9 * ps.delay_s[0])
    assert ps.gain[0] == pytest.approx(complex(expected), rel=1e-9)


def test_concrete_matches_sionna_itu_model():
    gamma = complex(reflection_coefficient("concrete", 30e9, 1.0))
    assert abs(gamma) == pytest.approx(0.393, abs=5e-4)
    assert np.angle(gamma) == pytest.approx(3.101, abs=1e-3)


def test_materials_lower_the_gain():
    gains = {}
    for m in ("metal", "concrete", "glass", "plasterboard"):
        gains[m] = abs(trace(scene([[-5, 2, 5, 2]], [m]), [0, 0], NO_EDGES).gain[0])
    assert gains["metal"] == pytest.approx(LAM / (4 * np.pi * 4.0))
    assert gains["metal"] > gains["concrete"] > gains["glass"] > 0
    assert gains["concrete"] > gains["plasterboard"] > 0
    with pytest.raises(ValueError, match="unknown 'cheese'"):
        reflection_coefficient("cheese", 30e9, 1.0)


def test_parallel_walls_give_double_and_triple_bounces():
    ps = trace(scene([[-5, -1, 5, -1], [-5, 2, 5, 2]]), [0, 0], NO_EDGES)
    two = ps.bounces == 2
    # UE -> y=-1 -> y=2 -> UE and its time-reversed twin: length 1 + 3 + 2 = 6 m.
    assert two.sum() == 2
    np.testing.assert_allclose(ps.delay_s[two], 6.0 / C0)
    assert {round(a, 6) for a in ps.aod_az[two]} == {round(-np.pi / 2, 6), round(np.pi / 2, 6)}
    np.testing.assert_allclose(np.abs(ps.aod_az[two] - ps.aoa_az[two]), np.pi)
    three = ps.bounces == 3
    assert three.sum() == 2  # palindromes S-N-S (length 8) and N-S-N (length 10), AoD = AoA
    np.testing.assert_allclose(np.sort(ps.delay_s[three]) * C0, [8.0, 10.0])
    np.testing.assert_allclose(ps.aod_az[three], ps.aoa_az[three])


def test_corner_of_two_walls_gives_the_dihedral_double_bounce():
    sc = scene([[3, -4, 3, 2], [3, 2, -4, 2]])  # concave corner at (3, 2) seen from the UE
    ps = trace(sc, [0, 0], TracerConfig(diffraction=False, dihedral_returns=True))
    two = ps.bounces == 2
    assert two.sum() == 2  # both orders (a time-reversed pair)
    np.testing.assert_allclose(ps.delay_s[two], 2 * np.hypot(3, 2) / C0)
    np.testing.assert_allclose(ps.first_hit[two, :2], [[3, 2], [3, 2]], atol=1e-9)
    np.testing.assert_allclose(ps.aod_az[two], np.arctan2(2, 3))
    # Sionna's convention (the default) drops it; a convex corner never gives one.
    assert (trace(sc, [0, 0], NO_EDGES).bounces == 2).sum() == 0
    convex = scene([[3, 2, 3, 6], [3, 2, 8, 2]])
    cfg = TracerConfig(diffraction=False, dihedral_returns=True)
    assert (trace(convex, [0, 0], cfg).bounces == 2).sum() == 0


def test_occlusion_by_another_wall():
    sc = scene([[-5, 2, 5, 2], [-0.5, 1, 0.5, 1]], track=((-0.2, 0.0), (0.2, 0.0)))
    ps = trace(sc, [0, 0], TracerConfig(max_bounces=1, diffraction=False))
    np.testing.assert_allclose(ps.delay_s, [2.0 / C0])  # only the blocking wall's echo
    ps = trace(sc, [3, 0], TracerConfig(max_bounces=1, diffraction=False))
    np.testing.assert_allclose(ps.delay_s, [4.0 / C0])  # the far wall, seen past the short one


def test_scatterer_path_and_its_occlusion():
    sc = scene([], scatterers=[[0, 3]])
    ps = trace(sc, [0, 0], TracerConfig(scatterer_rcs_m2=0.5))
    assert len(ps) == 1 and ps.kind[0] == KIND_SCATTERER
    assert ps.delay_s[0] == pytest.approx(6.0 / C0)
    assert abs(ps.gain[0]) == pytest.approx(LAM * np.sqrt(0.5) / ((4 * np.pi) ** 1.5 * 9.0))
    blocked = scene([[-1, 1, 1, 1]], scatterers=[[0, 3]], track=((-0.2, 0), (0.2, 0)))
    assert KIND_SCATTERER not in trace(blocked, [0, 0]).kind


def test_free_wall_end_diffracts():
    sc = scene([[2, 1, 2, 5]])  # wall ends at (2, 1) and (2, 5)
    ps = trace(sc, [0, 0], TracerConfig(max_bounces=1))
    edges = ps.kind == KIND_EDGE
    np.testing.assert_allclose(
        np.sort(ps.delay_s[edges]) * C0 / 2, [np.hypot(2, 1), np.hypot(2, 5)]
    )


def test_paths_json_round_trip(tmp_path):
    sc = scene([[-5, -1, 5, -1], [-5, 2, 5, 2], [4, -1, 4, 2]], scatterers=[[1, 1.5]])
    ps = trace(sc, [0, 0])
    doc = paths_from_dict(
        {
            "carrier_hz": 30e9,
            "scene": {"walls": sc.walls.tolist(), "scatterers": sc.scatterers.tolist()},
            "positions": [{"ue": [0, 0, 0], "paths": []}],
        }
    )
    doc = type(doc)(doc.carrier_hz, doc.walls, doc.scatterers, doc.ue, [ps])
    for name in ("p.json", "p.json.xz"):
        save_paths(tmp_path / name, doc)
        back = load_paths(tmp_path / name)
        np.testing.assert_array_equal(back.walls, sc.walls)
        np.testing.assert_allclose(back.paths[0].delay_s, ps.delay_s, rtol=1e-15)
        np.testing.assert_allclose(back.paths[0].gain, ps.gain, rtol=1e-15)
        np.testing.assert_array_equal(back.paths[0].bounces, ps.bounces)
        np.testing.assert_allclose(back.paths[0].first_hit, ps.first_hit)


def _minimal() -> dict:
    path = {
        "delay_s": 1e-8,
        "gain_re": 1e-4,
        "gain_im": 0.0,
        "aod_az": 0.1,
        "aod_el": 0.0,
        "aoa_az": 0.1,
        "aoa_el": 0.0,
        "bounces": 1,
        "first_hit": [1, 0, 0],
    }
    return {"carrier_hz": 30e9, "positions": [{"ue": [0, 0, 0], "paths": [path] * 2}] * 4}


def test_missing_keys_are_named_and_unknown_keys_ignored():
    data = _minimal()
    data["future_key"] = {"x": 1}
    data["positions"][0]["paths"][0] = {**data["positions"][0]["paths"][0], "types": ["x"]}
    doc = paths_from_dict(data)
    assert len(doc.paths) == 4 and len(doc.walls) == 0
    broken = json.loads(json.dumps(_minimal()))
    del broken["positions"][3]["paths"][0]["delay_s"]
    with pytest.raises(PathsFormatError, match=r"^positions\[3\]\.paths\[0\]\.delay_s: missing"):
        paths_from_dict(broken)
    broken = _minimal()
    del broken["carrier_hz"]
    with pytest.raises(PathsFormatError, match=r"^carrier_hz: missing"):
        paths_from_dict(broken)
    broken = json.loads(json.dumps(_minimal()))
    del broken["positions"][1]["ue"]
    with pytest.raises(PathsFormatError, match=r"^positions\[1\]\.ue: missing"):
        paths_from_dict(broken)


def test_sionna_fixture_imports_and_matches_the_tracer():
    doc = load_paths(FIXTURE)
    raw = json.loads(lzma.open(FIXTURE).read())
    assert len(doc.paths) == 23 and sum(len(p) for p in doc.paths) == 3142
    assert doc.walls.shape == (5, 4) and doc.scatterers.shape == (1, 2)
    # The file's gains include the carrier phase: b e^{+j 2 pi f tau} has arg Gamma = 3.101.
    k = 6  # x = 2.0
    np.testing.assert_allclose(doc.ue[k], [2.0, 1.8, 1.5])
    items = raw["positions"][k]["paths"]
    single = np.array([p["types"] == ["specular"] for p in items])
    ps = doc.paths[k]
    base = ps.gain[single] * np.exp(2j * np.pi * doc.carrier_hz * ps.delay_s[single])
    np.testing.assert_allclose(np.angle(base), 3.101, atol=2e-3)
    # Our tracer on the same walls (room, stub, pillar faces) finds the same echoes.
    faces = raw["scene"]["scatterer_faces"]
    walls = np.vstack((doc.walls, faces))
    sc = scene(walls, track=((1.0, 1.8), (2.5, 1.8)))
    ours = trace(sc, doc.ue[k, :2], TracerConfig(max_bounces=1, diffraction=False))
    np.testing.assert_allclose(np.sort(ours.delay_s), np.sort(ps.delay_s[single]), atol=1e-14)
    order = np.argsort(ps.delay_s[single])
    np.testing.assert_allclose(
        20 * np.log10(np.abs(ours.gain[np.argsort(ours.delay_s)])),
        20 * np.log10(np.abs(ps.gain[single][order])),
        atol=0.01,
    )
    # Reading with carrier_phase_included=False multiplies by exp(-j 2 pi f tau).
    raw_doc = paths_from_dict(raw, carrier_phase_included=False)
    ratio = raw_doc.paths[k].gain / ps.gain
    np.testing.assert_allclose(ratio, np.exp(-2j * np.pi * doc.carrier_hz * ps.delay_s))
