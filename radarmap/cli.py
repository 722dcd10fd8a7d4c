"""The ``radarmap`` command line."""

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

from tqdm import tqdm

from radarmap.filter import PhdConfig
from radarmap.filter.config import PRESETS, preset_config
from radarmap.frontend_cli import register as register_frontend
from radarmap.frontend_cli import scenario_from_paths, sensed_scans, trace_scenario
from radarmap.measurement import SingleBounceModel
from radarmap.propagation import PathsFormatError, load_paths
from radarmap.scenario import Scenario, ScenarioError, builtin_scenarios, load_scenario
from radarmap.service_cli import register as register_service
from radarmap.simulate import RunResult, ScanSource, monte_carlo, single_bounce_source
from radarmap.study import reproduce_paper, write_simulation

DESCRIPTION = """\
radarmap maps walls (specular reflectors) and point scatterers from the range-azimuth
detections of a UE-centric mmWave radar, with the EK-PHD filter of Talvitie et al. (2021)."""


def _progress(enabled: bool) -> Callable[[str, int], Callable[[RunResult], None]]:
    def make(label: str, total: int) -> Callable[[RunResult], None]:
        bar = tqdm(total=total, desc=label, unit="run", disable=not enabled, leave=True)

        def on_run(_: RunResult) -> None:
            bar.update(1)
            if bar.n >= total:
                bar.close()

        return on_run

    return make


def _add_filter_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("filter")
    group.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="filter parameters: 'paper' = every value of the paper, Sigma = diag(0.1 m^2, "
        "0.01 rad^2) (the default for the single-bounce model, as the paper ran it); "
        "'matched' = the same with the data's noise diag(0.01, 0.001); 'tuned' = radarmap's "
        "settings (matched noise, 99.9 %% gate, merging U = 4, head-on points are walls); "
        "'raytrace' = tuned with Sigma = diag((5 cm)^2, (1 deg)^2), the front end's accuracy "
        "(the default for --model raytrace and paths files)",
    )
    group.add_argument(
        "--jacobian",
        choices=["exact", "paper"],
        default="exact",
        help="reflector prediction Jacobian: exact derivative (default) or the paper's form",
    )
    group.add_argument(
        "--merge-threshold",
        type=float,
        default=None,
        metavar="U",
        help="merge same-type components within this squared Mahalanobis distance "
        "(default: the preset's; the paper's 50)",
    )


def _config_from_args(args: argparse.Namespace) -> PhdConfig:
    overrides: dict = {"reflector_jacobian": args.jacobian}
    if args.merge_threshold is not None:
        overrides["merge_threshold"] = args.merge_threshold
    return preset_config(args.preset, **overrides)


def is_paths_file(source: str) -> bool:
    """Whether ``source`` names a multipath (paths JSON) file rather than a scenario."""
    path = Path(source)
    if not path.is_file():
        return False
    if path.name.endswith((".xz", ".gz")):
        return True
    try:
        return "positions" in json.loads(path.read_text())
    except (OSError, ValueError):
        return False


def _scan_source(args: argparse.Namespace) -> tuple[Scenario, ScanSource, float, str]:
    """The truth scenario, the runs' scan source, the sampling interval and the model's name.

    A paths file is sensed as given (its ``scene`` is the truth); a scenario is sampled with
    the single-bounce model or ray traced once and sensed per run (IQ noise per seed).
    """
    if is_paths_file(args.scenario):
        doc = load_paths(args.scenario)
        scenario = scenario_from_paths(doc, Path(args.scenario).name.split(".")[0])
        return scenario, partial(sensed_scans, doc, scenario), scenario.step_m, "paths"
    scenario = load_scenario(args.scenario)
    step_m = args.step if args.step is not None else scenario.step_m
    if args.model == "raytrace":
        doc = trace_scenario(scenario, step_m)
        return scenario, partial(sensed_scans, doc, scenario), step_m, "raytrace"
    model = SingleBounceModel(
        detection_probability=args.detection_probability, clutter_rate=args.clutter_rate
    )
    return scenario, single_bounce_source(scenario, model, step_m), step_m, "single-bounce"


def _cmd_simulate(args: argparse.Namespace) -> int:
    scenario, source, step_m, model_name = _scan_source(args)
    if args.preset is None:
        args.preset = "paper" if model_name == "single-bounce" else "raytrace"
    config = _config_from_args(args)
    on_run = _progress(not args.quiet)(f"{scenario.name} @ {step_m:g} m", args.runs)
    results = monte_carlo(scenario, source, args.runs, args.seed, config, on_run)
    extra = {
        "seed": args.seed,
        "model": model_name,
        "preset": args.preset,
        "merge_threshold": config.merge_threshold,
        "jacobian": args.jacobian,
        "detection_probability": args.detection_probability,
        "clutter_rate": args.clutter_rate,
    }
    metrics = write_simulation(Path(args.out), scenario, results, step_m, extra)
    summary = {k: metrics[k] for k in ("runs", "step_m", "gospa_mean", "rmse_mean_m")}
    summary["online_gospa_mean"] = metrics["online"]["gospa_mean"]
    summary["online_rmse_mean_m"] = metrics["online"]["rmse_mean_m"]
    print(json.dumps(summary))
    print(
        f"wrote {args.out}/metrics.json, estimates.jsonl, maps.json, landmarks.jsonl, map.png, "
        "per_step.png"
    )
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    steps = tuple(args.steps)
    doc = reproduce_paper(
        Path(args.out), scenario, args.runs, args.seed, steps, _progress(not args.quiet)
    )
    print((Path(args.out) / "results.md").read_text(), end="")
    print(f"wrote {args.out}/fig3_maps_*.png, fig4_sampling.png, fig5_per_sample_*.png, results.*")
    return 0 if doc["table"] else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    """The main job: the corridor offline (metrics, map figure), then the service with UEs."""
    out = Path(args.out)
    simulate = build_parser().parse_args(
        ["simulate", "corridor", "--step", "0.1", "--preset", args.preset,
         "--out", str(out / "simulate")] + (["--quiet"] if args.quiet else [])
    )  # fmt: skip
    code = _cmd_simulate(simulate)
    if code != 0 or args.offline_only:
        return code
    service = build_parser().parse_args(
        ["service-demo", "--out", str(out / "service"), "--filter-preset", args.preset]
        + (["--quiet"] if args.quiet else [])
    )
    return service.func(service)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(prog="radarmap", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser(
        "simulate",
        help="simulate a UE walking a scenario, map it, and score the map",
        description="Simulate detections along the scenario's UE track with the single-bounce "
        "model, run the EK-PHD filter, post-process the map and score it against the truth "
        "(GOSPA with c = 1 m, p = 2, alpha = 2; RMSE over assigned pairs). Writes "
        "metrics.json, estimates.jsonl (one line per run and step), maps.json, "
        "landmarks.jsonl (run 0's filter estimates per step), map.png and per_step.png "
        "into --out.",
    )
    sim.add_argument(
        "scenario",
        help=f"a scenario JSON file, a built-in name ({', '.join(builtin_scenarios())}), or a "
        "paths (multipath) JSON file, whose scene is then the truth",
    )
    sim.add_argument(
        "--model",
        choices=["single-bounce", "raytrace"],
        default="single-bounce",
        help="measurements of a scenario: the paper's simplified single-bounce model "
        "(default) or the full chain: ray tracing, IQ synthesis, correlation, detection",
    )
    sim.add_argument(
        "--step",
        type=float,
        default=None,
        metavar="M",
        help="sampling interval along the track in metres (default: the scenario's)",
    )
    sim.add_argument("--runs", type=int, default=1, metavar="N", help="Monte Carlo runs")
    sim.add_argument("--seed", type=int, default=0, help="random seed of the whole study")
    sim.add_argument("--out", default="out/simulate", metavar="DIR", help="output folder")
    sim.add_argument(
        "--detection-probability",
        type=float,
        default=1.0,
        metavar="P",
        help="probability that a visible landmark is detected (default 1)",
    )
    sim.add_argument(
        "--clutter-rate",
        type=float,
        default=0.0,
        metavar="RATE",
        help="mean number of clutter detections per scan (default 0)",
    )
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_filter_options(sim)
    sim.set_defaults(func=_cmd_simulate)

    rep = sub.add_parser(
        "reproduce",
        help="the paper's Fig. 3, 4 and 5 and their table (single-bounce model)",
        description="Run the paper's single-bounce study at several sampling intervals, for "
        "each filter preset (paper, matched, tuned), and write fig3_maps_PRESET.png, "
        "fig4_sampling.png, fig5_per_sample_PRESET.png (PRESET: paper, tuned), results.json "
        "and results.md.",
    )
    rep.add_argument("--scenario", default="corridor", help="scenario (default: corridor)")
    rep.add_argument("--runs", type=int, default=100, metavar="N", help="runs per setting")
    rep.add_argument("--seed", type=int, default=0)
    rep.add_argument("--steps", type=float, nargs="+", default=[1.0, 0.5, 0.1], metavar="M")
    rep.add_argument("--out", default="out/paper", metavar="DIR")
    rep.add_argument("--quiet", action="store_true")
    rep.set_defaults(func=_cmd_reproduce)

    demo = sub.add_parser(
        "demo",
        help="the main job: the corridor mapped offline, then live through the service",
        description="Map the built-in corridor offline (one run at 0.1 m: metrics.json, "
        "estimates.jsonl, map.png in DIR/simulate), then start the mapping service, stream "
        "three simulated UEs into it over Zenoh and fetch their maps with the SDK "
        "(map_<device>.png and summary.md in DIR/service).",
    )
    demo.add_argument("--out", default="out/demo", metavar="DIR")
    demo.add_argument("--preset", choices=sorted(PRESETS), default="tuned")
    demo.add_argument("--offline-only", action="store_true", help="skip the service part")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_cmd_demo)
    register_frontend(sub)
    register_service(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``radarmap`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "runs", 1) < 1:
        parser.error("--runs: must be >= 1")
    if getattr(args, "step", None) is not None and not args.step > 0:
        parser.error("--step: must be > 0")
    try:
        return args.func(args)
    except (ScenarioError, PathsFormatError, ValueError) as exc:
        print(f"radarmap: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
