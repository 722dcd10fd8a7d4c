"""``radarmap service-demo``: the service, simulated UEs over Zenoh, maps through the SDK.

Starts the service in-process (gRPC and an embedded Zenoh peer), lets ``devices`` simulated
UEs walk the built-in corridor (one pass each) publishing over Zenoh, follows their online
map updates over Zenoh, then fetches every full map through the SDK and writes
``map_<device>.png``, ``summary.json`` and ``summary.md`` into ``out``.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from radarmap.evaluation import score_steps
from radarmap.landmark import LandmarkType
from radarmap.mapping import Landmark, MapEstimate
from radarmap.scenario import load_scenario
from radarmap.service.config import ServiceConfig
from radarmap.service.server import ServiceThread
from radarmap.service.uesim import make_fleet, pingpong_index, publish_fleet
from radarmap_client import RadarmapClient
from radarmap_client.publisher import zenoh_config
from radarmap_client.v1 import types_pb2


def estimate_from_map(m: types_pb2.DeviceMap) -> MapEstimate:
    """A MapEstimate whose walls and scatterers are the DeviceMap's (for plotting)."""
    out = []
    for w in m.walls:
        a, b = np.array([w.start.x_m, w.start.y_m]), np.array([w.end.x_m, w.end.y_m])
        d = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
        n = np.array([-d[1], d[0]])
        xy = np.stack([a, b])
        out.append(
            Landmark(
                w.birth_id,
                LandmarkType.REFLECTOR,
                w.mean_weight,
                np.array([w.first_step, w.last_step]),
                xy,
                np.ones(2),
                xy + n,
            )
        )
    for s in m.scatterers:
        xy = np.array([[s.position.x_m, s.position.y_m]])
        out.append(
            Landmark(
                s.birth_id,
                LandmarkType.SCATTERER,
                s.mean_weight,
                np.array([s.last_step]),
                xy,
                np.ones(1),
                xy,
            )
        )
    return MapEstimate(out)


def run_demo(
    out: Path,
    devices: int = 3,
    rate_hz: float = 50.0,
    cfg: ServiceConfig | None = None,
    scenario_name: str = "corridor",
    seed: int = 0,
) -> list[dict]:
    """Run the demo; one summary row per device."""
    import zenoh

    from radarmap.plotting import save_map_figure

    out.mkdir(parents=True, exist_ok=True)
    cfg = cfg or ServiceConfig()
    cfg.zenoh_map_congestion = "block"  # the demo scores every online map update
    scenario = load_scenario(scenario_name)
    fleet = make_fleet(scenario, devices, seed=seed)
    steps = len(fleet[0].scans)
    online: dict[str, dict[int, np.ndarray]] = {ue.device_id: {} for ue in fleet}
    lock = threading.Lock()

    def on_map(sample) -> None:
        m = types_pb2.DeviceMap()
        m.ParseFromString(sample.payload.to_bytes())
        xy = np.array([(lm.position.x_m, lm.position.y_m) for lm in m.landmarks]).reshape(-1, 2)
        with lock:
            if m.device_id in online:
                online[m.device_id][m.last_seq] = xy

    with ServiceThread(cfg) as svc:
        connect = svc.service.cfg.zenoh_listen
        watcher = zenoh.open(zenoh_config("peer", connect=connect))
        sub = watcher.declare_subscriber("radarmap/v1/ue/*/map", on_map)
        sent = publish_fleet(fleet, connect, rate_hz, steps=steps)
        with RadarmapClient(svc.target) as client:
            deadline = time.monotonic() + 120
            while client.stats().batches_applied < sent and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(0.3)
            maps = {ue.device_id: client.get_map(ue.device_id) for ue in fleet}
        sub.undeclare()
        watcher.close()

    rows = []
    for ue in fleet:
        m = maps[ue.device_id]
        truth, est = [], []
        for k in range(steps):
            j = pingpong_index(k, len(ue.scans), ue.start)
            truth.append(ue.scans[j].truth.xy)
            est.append(online[ue.device_id].get(k + 1, np.zeros((0, 2))))
        scores = score_steps(truth, est)
        track = np.array(
            [ue.scans[pingpong_index(k, len(ue.scans), ue.start)].ue_xy for k in range(steps)]
        )
        save_map_figure(
            out / f"map_{ue.device_id}.png",
            scenario,
            track,
            estimate_from_map(m),
            title=f"{ue.device_id}: {len(m.walls)} walls, "
            f"{len(m.scatterers)} scatterers after {m.steps} steps",
        )
        rows.append(
            {
                "device": ue.device_id,
                "steps": int(m.steps),
                "online_landmarks": len(m.landmarks),
                "walls": len(m.walls),
                "scatterers": len(m.scatterers),
                "online_updates_seen": len(online[ue.device_id]),
                "online_rmse_m": scores.rmse_run_m,
                "online_gospa_mean": float(np.mean(scores.gospa)),
            }
        )
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    lines = [
        "| device | steps | landmarks (online) | walls | scatterers | RMSE [m] | GOSPA |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['device']} | {r['steps']} | {r['online_landmarks']} | {r['walls']} "
            f"| {r['scatterers']} | {r['online_rmse_m']:.3f} "
            f"| {r['online_gospa_mean']:.3f} |"
        )
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return rows
