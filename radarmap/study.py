"""Studies that write files: ``radarmap simulate`` and the paper's figures (``reproduce``)."""

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from radarmap.filter.config import preset_config
from radarmap.measurement import SingleBounceModel
from radarmap.metrics import mean_ci, mean_ci_per_step
from radarmap.plotting import (
    detections_xy,
    save_map_figure,
    save_maps_figure,
    save_per_step_figure,
    save_sweep_figure,
)
from radarmap.scenario import Scenario
from radarmap.simulate import RunResult, monte_carlo, single_bounce_source, summarize

STUDY_PRESETS = ("paper", "matched", "tuned")  # the presets made for the single-bounce data
FIGURE_PRESETS = ("paper", "tuned")  # the presets drawn in Fig. 3 and Fig. 5


def write_estimates(path: Path, results: list[RunResult]) -> None:
    """estimates.jsonl: one line per run and step with the post-processed estimates there."""
    with path.open("w") as f:
        for result in results:
            for scan in result.scans:
                xy, types, weights = result.map.at_step(scan.step)
                landmarks = [
                    {"type": "reflector" if t else "scatterer", "x": p[0], "y": p[1], "weight": w}
                    for p, t, w in zip(xy.tolist(), types.tolist(), weights.tolist(), strict=True)
                ]
                line = {
                    "run": result.run,
                    "step": scan.step,
                    "ue": scan.ue_xy.tolist(),
                    "landmarks": landmarks,
                }
                f.write(json.dumps(line) + "\n")


def write_simulation(
    out: Path, scenario: Scenario, results: list[RunResult], step_m: float, extra: dict
) -> dict:
    """metrics.json, estimates.jsonl, maps.json, landmarks.jsonl (run 0's per-step filter
    estimates: type, position, covariance, weight, birth id) and the figures."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = {"scenario": scenario.name, **summarize(results, step_m), **extra}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    write_estimates(out / "estimates.jsonl", results)
    maps = [{"run": r.run, "seed": r.seed, **r.map.to_dict()} for r in results]
    (out / "maps.json").write_text(json.dumps(maps) + "\n")
    with (out / "landmarks.jsonl").open("w") as f:  # run 0's filter output, every step
        for est in results[0].history:
            f.write(json.dumps(est.to_dict()) + "\n")
    first = results[0]
    track = np.array([s.ue_xy for s in first.scans])
    points = np.concatenate([detections_xy(s.ue_xy, s.detections) for s in first.scans])
    save_map_figure(
        out / "map.png",
        scenario,
        track,
        first.map,
        points,
        f"{scenario.name}: run 0, {step_m:g} m sampling",
    )
    series = {
        "GOSPA": mean_ci_per_step(np.array([r.postprocessed.gospa for r in results])),
        "RMSE [m]": mean_ci_per_step(np.array([r.postprocessed.rmse_m for r in results])),
    }
    save_per_step_figure(out / "per_step.png", series, f"{len(results)} runs, {step_m:g} m")
    return metrics


def reproduce_paper(
    out: Path,
    scenario: Scenario,
    runs: int,
    seed: int,
    step_sizes_m: tuple[float, ...] = (1.0, 0.5, 0.1),
    progress: Callable[[str, int], Callable[[RunResult], None]] | None = None,
) -> dict:
    """The paper's Fig. 3, 4 and 5 on the single-bounce model, for every filter preset.

    Writes fig3_maps_{paper,tuned}.png, fig4_sampling.png, fig5_per_sample_{paper,tuned}.png,
    results.json and a Markdown table results.md under ``out``.
    """
    out.mkdir(parents=True, exist_ok=True)
    model = SingleBounceModel()
    table: dict = {}
    panels: dict[str, list] = {}
    sweep: dict[str, dict[str, tuple[list, list, list]]] = {"GOSPA": {}, "RMSE [m]": {}}
    for preset in STUDY_PRESETS:
        config = preset_config(preset)
        for step_m in step_sizes_m:
            label = f"{preset}, {step_m:g} m"
            on_run = progress(label, runs) if progress else None
            source = single_bounce_source(scenario, model, step_m)
            results = monte_carlo(scenario, source, runs, seed, config, on_run)
            table[f"{preset}/{step_m:g}"] = {"preset": preset, **summarize(results, step_m)}
            for variant in ("postprocessed", "online"):
                gospa_runs = mean_ci([np.mean(getattr(r, variant).gospa) for r in results])
                rmse_runs = mean_ci([getattr(r, variant).rmse_run_m for r in results])
                for metric, ci in (("GOSPA", gospa_runs), ("RMSE [m]", rmse_runs)):
                    lines = sweep[metric].setdefault(f"{preset}, {variant}", ([], [], []))
                    lines[0].append(ci.mean)
                    lines[1].append(ci.low)
                    lines[2].append(ci.high)
            if preset in FIGURE_PRESETS:
                track = np.array([s.ue_xy for s in results[0].scans])
                panels.setdefault(preset, []).append(
                    (f"{preset}: {step_m * 100:g} cm sampling", track, results[0].map)
                )
                if step_m == min(step_sizes_m):
                    series = {
                        "GOSPA": mean_ci_per_step(
                            np.array([r.postprocessed.gospa for r in results])
                        ),
                        "RMSE [m]": mean_ci_per_step(
                            np.array([r.postprocessed.rmse_m for r in results])
                        ),
                    }
                    save_per_step_figure(
                        out / f"fig5_per_sample_{preset}.png",
                        series,
                        f"{runs} runs, {step_m * 100:g} cm sampling, preset {preset}",
                    )
    for preset, preset_panels in panels.items():
        save_maps_figure(out / f"fig3_maps_{preset}.png", scenario, preset_panels)
    save_sweep_figure(out / "fig4_sampling.png", list(step_sizes_m), sweep)
    results_doc = {"scenario": scenario.name, "runs": runs, "seed": seed, "table": table}
    (out / "results.json").write_text(json.dumps(results_doc, indent=2) + "\n")
    (out / "results.md").write_text(results_markdown(results_doc))
    return results_doc


def results_markdown(doc: dict) -> str:
    """The reproduction table in Markdown."""
    lines = [
        "| preset | step [m] | GOSPA post (95 % CI) | RMSE post [m] (95 % CI) "
        "| GOSPA online | RMSE online [m] | landmarks | ghosts | walls as scatterers |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in doc["table"].values():
        post, online, q = row["postprocessed"], row["online"], row["map_quality_mean"]
        lines.append(
            f"| {row['preset']} | {row['step_m']:g} "
            f"| {post['gospa_mean']:.3f} ({post['gospa_ci95'][0]:.3f}-{post['gospa_ci95'][1]:.3f}) "
            f"| {post['rmse_mean_m']:.4f} ({post['rmse_ci95_m'][0]:.4f}-"
            f"{post['rmse_ci95_m'][1]:.4f}) "
            f"| {online['gospa_mean']:.3f} | {online['rmse_mean_m']:.4f} "
            f"| {q['landmarks']:.1f} | {q['ghosts']:.2f} | {q['walls_as_scatterers']:.2f} |"
        )
    return "\n".join(lines) + "\n"
