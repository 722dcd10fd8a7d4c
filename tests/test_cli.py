"""The ``radarmap`` command line end to end, on short tracks."""

import json
from pathlib import Path

import pytest

from radarmap.cli import main
from radarmap.scenario import load_scenario


def test_simulate_writes_metrics_estimates_and_figures(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sim"
    code = main(
        [
            "simulate",
            "corridor",
            "--step",
            "1.0",
            "--runs",
            "2",
            "--seed",
            "3",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("gospa_mean", "rmse_mean_m", "runs", "step_m", "postprocessed", "online"):
        assert key in metrics
    assert metrics["runs"] == 2 and metrics["step_m"] == 1.0
    assert 0.0 < metrics["gospa_mean"] < 1.0
    assert 0.0 < metrics["rmse_mean_m"] < 0.5
    assert metrics["online"]["gospa_mean"] >= metrics["gospa_mean"] - 0.2
    lines = [json.loads(x) for x in (out / "estimates.jsonl").read_text().splitlines()]
    assert len(lines) == 2 * 31
    assert {(x["run"], x["step"]) for x in lines} == {(r, k) for r in range(2) for k in range(31)}
    assert any(x["landmarks"] for x in lines)
    for landmark in (lm for x in lines for lm in x["landmarks"]):
        assert landmark["type"] in ("reflector", "scatterer")
        assert set(landmark) == {"type", "x", "y", "weight"}
    filtered = [json.loads(x) for x in (out / "landmarks.jsonl").read_text().splitlines()]
    assert [x["step"] for x in filtered] == list(range(31))
    entry = next(lm for x in filtered for lm in x["landmarks"])
    assert set(entry) == {"type", "birth_id", "x", "y", "covariance", "weight"}
    maps = json.loads((out / "maps.json").read_text())
    assert len(maps) == 2 and maps[0]["walls"]
    assert (out / "map.png").stat().st_size > 10_000
    assert (out / "per_step.png").stat().st_size > 10_000
    assert json.loads(capsys.readouterr().out.splitlines()[0])["runs"] == 2


def test_simulate_is_reproducible_with_a_seed(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        main(
            [
                "simulate",
                "corridor",
                "--step",
                "1.0",
                "--seed",
                "9",
                "--out",
                str(out),
                "--quiet",
                "--preset",
                "tuned",
            ]
        )
    assert (a / "estimates.jsonl").read_text() == (b / "estimates.jsonl").read_text()


def test_simulate_accepts_a_scenario_file(tmp_path: Path) -> None:
    scenario = load_scenario("corridor").to_dict()
    scenario["name"] = "copy"
    path = tmp_path / "copy.json"
    path.write_text(json.dumps(scenario))
    assert (
        main(["simulate", str(path), "--step", "2.0", "--out", str(tmp_path / "o"), "--quiet"]) == 0
    )
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["scenario"] == "copy"


def test_bad_scenario_is_refused_naming_the_field(tmp_path: Path, capsys) -> None:
    path = tmp_path / "bad.json"
    path.write_text(
        json.dumps(
            {
                "name": "x",
                "walls": [[0, 0, 0, 0]],
                "trajectory": {"waypoints": [[1, 1], [2, 1]], "step_m": 0.1},
            }
        )
    )
    assert main(["simulate", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "walls[0]" in capsys.readouterr().err
    assert main(["simulate", "no-such-scenario", "--quiet"]) == 2


@pytest.mark.parametrize(
    "argv", [["simulate", "corridor", "--runs", "0"], ["simulate", "corridor", "--step", "-1"]]
)
def test_bad_arguments_exit_with_usage_error(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2


def test_reproduce_writes_the_paper_figures(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    assert (
        main(["reproduce", "--runs", "2", "--steps", "2.0", "1.0", "--out", str(out), "--quiet"])
        == 0
    )
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["table"]) == {
        f"{p}/{s}" for p in ("paper", "matched", "tuned") for s in ("2", "1")
    }
    names = ["fig3_maps_paper.png", "fig3_maps_tuned.png", "fig4_sampling.png"]
    names += ["fig5_per_sample_paper.png", "fig5_per_sample_tuned.png", "results.md"]
    for name in names:
        assert (out / name).stat().st_size > 500


ROOM = {
    "name": "room",
    "walls": [[0, 0, 6, 0], [6, 0, 6, 4], [6, 4, 0, 4], [0, 4, 0, 0]],
    "scatterers": [],
    "trajectory": {"waypoints": [[1.5, 2.0], [4.5, 2.0]], "step_m": 0.5},
    "max_range_m": 10.0,
}


def test_simulate_full_chain_and_from_a_paths_file(tmp_path: Path) -> None:
    """--model raytrace runs trace + sense + map; a paths file in place of a scenario is sensed
    as given, with its scene as the truth."""
    scenario = tmp_path / "room.json"
    scenario.write_text(json.dumps(ROOM))
    out = tmp_path / "rt"
    assert (
        main(
            [
                "simulate",
                str(scenario),
                "--model",
                "raytrace",
                "--out",
                str(out),
                "--quiet",
                "--preset",
                "tuned",
            ]
        )
        == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["model"] == "raytrace" and metrics["steps"] == 7
    assert metrics["rmse_mean_m"] < 0.1
    paths = tmp_path / "paths.json"
    assert main(["trace", str(scenario), "-o", str(paths)]) == 0
    out2 = tmp_path / "from-paths"
    assert main(["simulate", str(paths), "--out", str(out2), "--quiet", "--preset", "tuned"]) == 0
    metrics2 = json.loads((out2 / "metrics.json").read_text())
    assert metrics2["model"] == "paths" and metrics2["steps"] == 7
    assert metrics2["rmse_mean_m"] == metrics["rmse_mean_m"]
