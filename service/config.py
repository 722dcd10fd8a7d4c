"""Service configuration: command-line flags with ``RADARMAP_*`` environment fallbacks."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field, fields

from radarmap.filter.config import PRESETS
from radarmap.service.partition import DevicePartition

BACKENDS = ("numpy", "vectorized", "warp")
ZENOH_MODES = ("peer", "client", "off")
FSYNC_POLICIES = ("always", "interval", "never")


def _env_bool(value: str) -> bool:
    v = value.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected a boolean, got {value!r}")


def _endpoints(value: str) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()]


@dataclass
class ServiceConfig:
    """Every setting of the service; defaults run on one laptop.

    Each field has a flag ``--field-name`` and an environment fallback ``RADARMAP_FIELD_NAME``
    (flags win). Lists (endpoints) are comma-separated in the environment.
    """

    grpc_address: str = "127.0.0.1:50051"
    zenoh_mode: str = "peer"  # peer (embedded, listening), client (toward a router), off
    zenoh_listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_multicast_scouting: bool = False
    zenoh_publish_maps: bool = True
    zenoh_map_congestion: str = "drop"  # drop: latest-wins map updates; block: never lose one
    zenoh_map_interval_ms: float = 500.0  # drop: at most one map update per device per interval
    zenoh_rx_linger_ms: float = 2.0  # after a sample, wait this long for more (one hand-over)
    zenoh_max_pause_ms: float = 2000.0  # longest back-pressure hold of Zenoh publishers
    device_patterns: list[str] = field(default_factory=lambda: ["*"])  # service.partition
    backend: str = "vectorized"  # radarmap.filter.vectorized; "numpy" is the reference
    filter_preset: str = "paper"
    auto_create: bool = True
    history_steps: int = 2000
    max_pending_per_device: int = 4096
    max_pending_total: int = 16384  # this many waiting batches: ingestion pauses (back-pressure)
    max_detections: int = 1024
    batch_linger_ms: float = 10.0
    batch_min_devices: int = 64  # fewer ready devices: linger batch_linger_ms before a step
    max_batch_devices: int = 4096
    step_threads: int = 1  # >1: large steps in parallel chunks (numpy backends)
    pipeline_steps: bool = True  # filter step k + 1 while step k is recorded
    gc_young_threshold: int = 10000  # the garbage collector's generation-0 threshold; 0: Python's
    shutdown_grace_s: float = 10.0
    log_level: str = "INFO"
    log_json: bool = True
    state_dir: str | None = None  # None: in-memory only (nothing survives a restart)
    fsync: str = "interval"  # always, interval (group commit) or never
    fsync_interval_ms: float = 5.0
    snapshot_interval_s: float = 30.0
    tokens_file: str | None = None  # None: no token authorisation
    tls_cert: str | None = None  # None: no TLS
    tls_key: str | None = None
    tls_client_ca: str | None = None  # set: mutual TLS (client certificates required)

    def validate(self) -> ServiceConfig:
        """Raise ValueError naming the setting when one is out of range."""
        if self.zenoh_mode not in ZENOH_MODES:
            raise ValueError(f"zenoh_mode: must be one of {ZENOH_MODES}, got {self.zenoh_mode!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: must be one of {BACKENDS}, got {self.backend!r}")
        if self.filter_preset not in PRESETS:
            raise ValueError(
                f"filter_preset: must be one of {sorted(PRESETS)}, got {self.filter_preset!r}"
            )
        if self.zenoh_map_congestion not in ("drop", "block"):
            raise ValueError("zenoh_map_congestion: must be 'drop' or 'block'")
        for name in (
            "history_steps",
            "max_pending_per_device",
            "max_pending_total",
            "max_detections",
            "max_batch_devices",
            "batch_min_devices",
            "step_threads",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1")
        if self.gc_young_threshold < 0:
            raise ValueError("gc_young_threshold: must be >= 0")
        for name in (
            "zenoh_map_interval_ms",
            "zenoh_rx_linger_ms",
            "zenoh_max_pause_ms",
            "batch_linger_ms",
            "shutdown_grace_s",
            "fsync_interval_ms",
        ):
            if not getattr(self, name) >= 0:  # NaN fails too
                raise ValueError(f"{name}: must be >= 0")
        DevicePartition(self.device_patterns)  # raises ValueError naming device_patterns
        if self.fsync not in FSYNC_POLICIES:
            raise ValueError(f"fsync: must be one of {FSYNC_POLICIES}, got {self.fsync!r}")
        if not self.snapshot_interval_s > 0:
            raise ValueError("snapshot_interval_s: must be > 0")
        for name in ("state_dir", "tokens_file", "tls_cert", "tls_key", "tls_client_ca"):
            if getattr(self, name) == "":
                setattr(self, name, None)
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert, tls_key: set both (TLS) or neither")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise ValueError("tls_client_ca: needs tls_cert and tls_key (mutual TLS)")
        return self


_HELP = {
    "grpc_address": "gRPC listen address host:port (port 0: any free port)",
    "zenoh_mode": "Zenoh session mode: peer (embedded, listens), client (connects to a "
    "router), off (no Zenoh)",
    "zenoh_listen": "Zenoh listen endpoints, comma-separated (peer mode)",
    "zenoh_connect": "Zenoh endpoints to connect to, comma-separated (routers or peers)",
    "zenoh_multicast_scouting": "enable Zenoh multicast scouting (off by default)",
    "zenoh_publish_maps": "publish each device's map updates on radarmap/v1/ue/{id}/map",
    "zenoh_map_congestion": "congestion control of map updates: drop (latest wins) or block",
    "zenoh_map_interval_ms": "with --zenoh-map-congestion drop: publish each device's map at "
    "most once per this many ms, the latest one (0: after every step); block publishes all",
    "zenoh_rx_linger_ms": "after a detection sample arrives, wait this many ms for more before "
    "handing them to the service loop in one bulk (one loop wake-up per bulk, not per sample: "
    "15 %% less CPU in the rx and loop threads at 7 000 samples/s; 0: hand over at once)",
    "zenoh_max_pause_ms": "longest the Zenoh reception holds the publishers while the service "
    "is backlogged (--max-pending-total); past it, samples that arrive while it still is are "
    "dropped and counted (reason backlog). Keep it under the UEs' Zenoh "
    "transport/link/tx/queue/congestion_control/block/wait_before_close (5 s by default): "
    "Zenoh closes a link whose BLOCK put waited that long and loses its queued samples",
    "device_patterns": "the device ids this process serves, as Zenoh key-expression chunks, "
    "comma-separated: * (every device), $*0 (ids ending in 0), north-$* (ids starting with "
    "north-). Several processes with disjoint patterns split a fleet (docs/operations.md)",
    "backend": "batched filter stepper: numpy (reference), vectorized "
    "(radarmap.filter.vectorized, numpy over all UEs at once) or warp (radarmap.kernels)",
    "filter_preset": "filter parameters of devices created without a config: paper, matched "
    "or tuned (see radarmap.filter.PhdConfig)",
    "auto_create": "create unknown devices with the default config on their first batch",
    "history_steps": "per-device landmark history kept for post-processing (steps)",
    "max_pending_per_device": "accepted-but-unapplied batches per device before RESOURCE_EXHAUSTED",
    "max_pending_total": "accepted-but-unapplied batches of all devices at which ingestion "
    "pauses until the filter catches up (back-pressure): the Zenoh reception stops taking "
    "samples, so reliable BLOCK publishers block (for at most --zenoh-max-pause-ms), and gRPC "
    "pushes and streams wait (a push past its deadline ends DEADLINE_EXCEEDED, unaccepted). "
    "Bounds the memory and the latency of an overloaded service",
    "max_detections": "maximum detections per batch",
    "batch_linger_ms": "at most how long the step loop waits for more devices before a step "
    "while fewer than --batch-min-devices are ready (it starts once that many are): a step "
    "has a fixed cost, so small steps cost more per device (10 ms instead of 2: unary gRPC "
    "+25-35 %% batches/s, and 17 %% less service CPU at 300 Zenoh UEs for +8 ms p50 latency)",
    "batch_min_devices": "with this many devices ready, a step starts without lingering",
    "max_batch_devices": "maximum devices in one stepper call",
    "step_threads": "threads that step the devices of one large step in parallel chunks "
    "(numpy releases the GIL inside its array operations; on the 2-core CPU machine 2 threads "
    "measured slower than 1: the Python parts contend for the GIL)",
    "pipeline_steps": "filter the next step while the last one is recorded, for steps of at "
    "least --batch-min-devices devices (the step and record threads overlap; smaller steps, and "
    "every step with --no-pipeline-steps, take turns). On the 2-core CPU machine, "
    "1 000 Zenoh UEs over two partitions: p99 58-85 ms with it, 168-185 ms without; unary gRPC "
    "within the noise (bench/RESULTS.md)",
    "gc_young_threshold": "threshold of the cyclic garbage collector's youngest generation, "
    "set when the service starts (Python's default: 700; 0 keeps the process's setting). A "
    "step allocates thousands of short-lived objects, so 700 runs a collection every few "
    "hundred devices recorded; objects alive at start-up are frozen out of collections too",
    "shutdown_grace_s": "on SIGTERM: grace period for in-flight RPCs",
    "log_level": "log level (DEBUG, INFO, WARNING, ...)",
    "log_json": "structured JSON logs on stderr (false: plain text)",
    "state_dir": "directory of the durable state (write-ahead log + snapshots); unset: "
    "in-memory only, nothing survives a restart (docs/operations.md)",
    "fsync": "with --state-dir: always (fsync per record, shared by concurrent ones), "
    "interval (group commit every --fsync-interval-ms) or never (page cache only)",
    "fsync_interval_ms": "with --fsync interval: at most one fsync per WAL shard per this many ms",
    "snapshot_interval_s": "with --state-dir: snapshot every changed device about once per this "
    "many seconds (spread over the interval) and compact the log once per interval",
    "tokens_file": "JSON tokens file (operator and per-device tokens); unset: no "
    "authorisation (docs/operations.md)",
    "tls_cert": "PEM server certificate (with --tls-key): serve gRPC over TLS",
    "tls_key": "PEM private key of --tls-cert",
    "tls_client_ca": "PEM CA of client certificates: mutual TLS (clients must present one)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one flag per ServiceConfig field (defaults resolved later, env first)."""
    for f in fields(ServiceConfig):
        flag = "--" + f.name.replace("_", "-")
        env = "RADARMAP_" + f.name.upper()
        help_text = f"{_HELP[f.name]} (env {env})"
        if f.type == "bool":
            parser.add_argument(
                flag,
                dest=f.name,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=help_text,
            )
        else:
            parser.add_argument(
                flag,
                dest=f.name,
                default=None,
                help=help_text,
                metavar=f.name.split("_")[-1].upper(),
            )


def from_args(args: argparse.Namespace, environ: dict[str, str] | None = None) -> ServiceConfig:
    """Flags, else ``RADARMAP_*`` environment variables, else the defaults."""
    env = os.environ if environ is None else environ
    cfg = ServiceConfig()
    for f in fields(ServiceConfig):
        raw = getattr(args, f.name, None)
        source = "flag"
        if raw is None:
            raw = env.get("RADARMAP_" + f.name.upper())
            source = "env"
        if raw is None:
            continue
        try:
            current = getattr(cfg, f.name)
            if isinstance(current, bool):
                value = raw if isinstance(raw, bool) else _env_bool(raw)
            elif isinstance(current, list):
                value = list(raw) if isinstance(raw, list) else _endpoints(raw)
            elif isinstance(current, int):
                value = int(raw)
            elif isinstance(current, float):
                value = float(raw)
            else:
                value = str(raw)
        except ValueError as exc:
            raise ValueError(f"{f.name} ({source}): {exc}") from None
        setattr(cfg, f.name, value)
    return cfg.validate()
