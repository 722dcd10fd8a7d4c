"""The service's sub-commands of ``radarmap``: ``serve``, ``ue-sim`` and ``service-demo``.

``radarmap.cli`` calls :func:`register` with its sub-parsers; every import of the service,
gRPC and Zenoh happens only when one of these commands runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cmd_serve(args: argparse.Namespace) -> int:
    from radarmap.service.server import serve_from_args

    return serve_from_args(args)


def _cmd_ue_sim(args: argparse.Namespace) -> int:
    from radarmap.scenario import load_scenario
    from radarmap.service.uesim import make_fleet, publish_fleet

    if args.devices < 1 or not args.rate > 0:
        print("radarmap ue-sim: error: --devices must be >= 1 and --rate > 0", file=sys.stderr)
        return 2
    scenario = load_scenario(args.scenario)
    fleet = make_fleet(
        scenario,
        args.devices,
        seed=args.seed,
        step_m=args.step,
        detections=args.detections,
        prefix=args.prefix,
    )
    steps = (
        args.steps
        if args.steps is not None
        else (None if args.duration is not None else len(fleet[0].scans))
    )
    sent = publish_fleet(
        fleet,
        [e.strip() for e in args.connect.split(",")],
        args.rate,
        steps=steps,
        duration_s=args.duration,
        mode=args.mode,
    )
    print(json.dumps({"devices": args.devices, "batches_published": sent}))
    return 0


def _cmd_service_demo(args: argparse.Namespace) -> int:
    from radarmap.service import config as service_config
    from radarmap.service.demo import run_demo
    from radarmap.service.logs import setup_logging

    cfg = service_config.from_args(args)
    setup_logging("WARNING" if args.quiet else cfg.log_level, cfg.log_json)
    rows = run_demo(Path(args.out), devices=args.devices, rate_hz=args.rate, cfg=cfg)
    print((Path(args.out) / "summary.md").read_text(), end="")
    print(f"wrote {args.out}/summary.json, summary.md and {len(rows)} map_<device>.png")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``serve``, ``ue-sim`` and ``service-demo`` to radarmap's sub-commands."""
    from radarmap.service import config as service_config

    serve = subparsers.add_parser(
        "serve",
        help="run the mapping service (gRPC + Zenoh)",
        description="Run the mapping service: gRPC on --grpc-address (health, reflection), an "
        "embedded Zenoh peer subscribing to radarmap/v1/ue/*/detections. Every flag falls back "
        "to the RADARMAP_* environment variable named in its help. SIGTERM drains gracefully.",
    )
    service_config.add_arguments(serve)
    serve.set_defaults(func=_cmd_serve)

    sim = subparsers.add_parser(
        "ue-sim",
        help="simulated UEs publishing detections over Zenoh",
        description="N simulated UEs, each on its own variant of the scenario's track (offset, "
        "reversed for odd UEs, shifted start, ping-pong), single-bounce model with seed "
        "seed+i, publishing DetectionBatch messages reliably (CongestionControl.BLOCK).",
    )
    sim.add_argument("--devices", type=int, default=3, metavar="N")
    sim.add_argument("--scenario", default="corridor")
    sim.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="scans/s per UE")
    sim.add_argument(
        "--connect",
        default="tcp/127.0.0.1:7447",
        metavar="ENDPOINTS",
        help="Zenoh endpoints (comma-separated) of the service or a router",
    )
    sim.add_argument("--mode", choices=["peer", "client"], default="peer")
    sim.add_argument(
        "--steps",
        type=int,
        default=None,
        help="scans per UE (default: one pass of the track, or --duration)",
    )
    sim.add_argument("--duration", type=float, default=None, metavar="S")
    sim.add_argument(
        "--step",
        type=float,
        default=None,
        metavar="M",
        help="sampling interval along the track (default: the scenario's)",
    )
    sim.add_argument(
        "--detections",
        type=int,
        default=0,
        metavar="M",
        help="pad (clutter) or cut each scan to M detections (0: as simulated)",
    )
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--prefix", default="ue", help="device ids are PREFIX-0000, ...")
    sim.set_defaults(func=_cmd_ue_sim)

    demo = subparsers.add_parser(
        "service-demo",
        help="service + simulated UEs over Zenoh + maps through the SDK",
        description="Start the service in-process with the embedded defaults, run a few "
        "simulated UEs through the corridor over Zenoh, fetch their maps with the SDK, and "
        "write map_<device>.png, summary.json and summary.md into --out.",
    )
    demo.add_argument("--out", default="out/service-demo", metavar="DIR")
    demo.add_argument("--devices", type=int, default=3, metavar="N")
    demo.add_argument("--rate", type=float, default=50.0, metavar="HZ")
    demo.add_argument("--quiet", action="store_true")
    service_config.add_arguments(demo)
    demo.set_defaults(func=_cmd_service_demo)
