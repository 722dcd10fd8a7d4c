"""One simulated run end to end, and Monte Carlo studies over seeds.

scenario -> single-bounce measurements -> EK-PHD filter -> per-step landmark estimates ->
post-processed map (offline) and online map (causal) -> per-step scores.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from radarmap.evaluation import MapQuality, StepScores, map_quality, score_steps
from radarmap.filter import EKPHDFilter, PhdConfig
from radarmap.mapping import (
    LandmarkEstimates,
    MapEstimate,
    OnlineMap,
    extract_landmarks,
    postprocess,
)
from radarmap.measurement import Scan, SingleBounceModel, simulate_scans
from radarmap.metrics import mean_ci
from radarmap.scenario import Scenario


@dataclass
class RunResult:
    """Everything one run produced, and its scores."""

    run: int
    seed: int
    scans: list[Scan]
    history: list[LandmarkEstimates]
    map: MapEstimate
    online_xy: list[np.ndarray]  # per step, the landmarks the causal map shows
    postprocessed: StepScores
    online: StepScores
    quality: MapQuality


def run_filter(scans: list[Scan], config: PhdConfig) -> list[LandmarkEstimates]:
    """Run the EK-PHD filter over the scans; the per-step landmark estimates."""
    phd = EKPHDFilter(config)
    history = []
    for scan in scans:
        result = phd.step(scan.ue_xy, scan.detections)
        history.append(extract_landmarks(scan.step, scan.ue_xy, result.posterior))
    return history


def evaluate_run(
    run: int, seed: int, scenario: Scenario, scans: list[Scan], config: PhdConfig
) -> RunResult:
    """Filter, post-process and score the scans of one run."""
    history = run_filter(scans, config)
    estimate = postprocess(history, config)
    online = OnlineMap(config)
    online_xy = [online.update(est)[0] for est in history]
    truth = [scan.truth.xy for scan in scans]
    post_xy = [estimate.at_step(k)[0] for k in range(len(scans))]
    return RunResult(
        run=run,
        seed=seed,
        scans=scans,
        history=history,
        map=estimate,
        online_xy=online_xy,
        postprocessed=score_steps(truth, post_xy),
        online=score_steps(truth, online_xy),
        quality=map_quality(estimate, scenario, scans),
    )


ScanSource = Callable[[int], list[Scan]]  # seed -> the scans of one run


def single_bounce_source(scenario: Scenario, model: SingleBounceModel, step_m: float) -> ScanSource:
    """Runs of the single-bounce model along the scenario's track, sampled every ``step_m``."""
    return lambda seed: simulate_scans(scenario, model, np.random.default_rng(seed), step_m)


def run_once(
    scenario: Scenario,
    step_m: float,
    model: SingleBounceModel,
    config: PhdConfig,
    seed: int,
    run: int = 0,
) -> RunResult:
    """One run with the single-bounce model; ``seed`` makes it reproducible."""
    scans = single_bounce_source(scenario, model, step_m)(seed)
    return evaluate_run(run, seed, scenario, scans, config)


def monte_carlo(
    scenario: Scenario,
    source: ScanSource,
    runs: int,
    seed: int,
    config: PhdConfig,
    on_run: Callable[[RunResult], None] | None = None,
) -> list[RunResult]:
    """``runs`` independent runs of ``source``; run r's seed is the r-th spawn of ``seed``."""
    children = np.random.SeedSequence(seed).spawn(runs)
    results = []
    for r, child in enumerate(children):
        run_seed = int(child.generate_state(1)[0])
        result = evaluate_run(r, run_seed, scenario, source(run_seed), config)
        if on_run is not None:
            on_run(result)
        results.append(result)
    return results


def _variant_summary(scores: list[StepScores]) -> dict:
    gospa_runs = mean_ci([np.mean(s.gospa) for s in scores])
    rmse_runs = mean_ci([s.rmse_run_m for s in scores])
    return {
        "gospa_mean": gospa_runs.mean,
        "gospa_ci95": [gospa_runs.low, gospa_runs.high],
        "rmse_mean_m": rmse_runs.mean,
        "rmse_ci95_m": [rmse_runs.low, rmse_runs.high],
    }


def summarize(results: list[RunResult], step_m: float) -> dict:
    """metrics.json: means over runs with 95 % confidence intervals, for both map variants.

    Per run, GOSPA is averaged over the steps and the RMSE pooled over every assigned pair of
    the run; the top-level ``gospa_mean`` and ``rmse_mean_m`` are the post-processed map's.
    """
    post = _variant_summary([r.postprocessed for r in results])
    quality = {
        name: float(np.mean([getattr(r.quality, name) for r in results]))
        for name in MapQuality.__dataclass_fields__
    }
    return {
        "runs": len(results),
        "step_m": step_m,
        "steps": len(results[0].scans) if results else 0,
        **post,
        "postprocessed": post,
        "online": _variant_summary([r.online for r in results]),
        "map_quality_mean": quality,
    }
