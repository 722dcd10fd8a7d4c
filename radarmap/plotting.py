"""Figures in the style of the paper: maps (Fig. 2, 3) and metric curves (Fig. 4, 5)."""

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from radarmap.landmark import LandmarkType
from radarmap.mapping import MapEstimate
from radarmap.scenario import Scenario

REFLECTOR_COLOUR = "tab:orange"
SCATTERER_COLOUR = "tab:green"


def detections_xy(ue_xy: np.ndarray, detections: np.ndarray) -> np.ndarray:
    """Range-azimuth detections (M, 2) as points in the scene frame."""
    return ue_xy + detections[:, :1] * np.stack(
        [np.cos(detections[:, 1]), np.sin(detections[:, 1])], axis=1
    )


def draw_map(
    ax: Axes,
    scenario: Scenario,
    ue_track: np.ndarray,
    estimate: MapEstimate,
    measurements_xy: np.ndarray | None = None,
    title: str = "",
) -> None:
    """True walls, UE track, optional measurements, estimated walls and scatterers."""
    for i, wall in enumerate(scenario.walls):
        ax.plot(
            wall[[0, 2]], wall[[1, 3]], color="0.55", lw=1.2, label="true wall" if i == 0 else None
        )
    if len(scenario.scatterers):
        ax.plot(*scenario.scatterers.T, "o", mfc="none", mec="0.4", ms=7, label="true scatterer")
    ax.plot(*ue_track.T, "k^", ms=3, label="UE")
    if measurements_xy is not None and len(measurements_xy):
        ax.plot(*measurements_xy.T, "x", color="tab:blue", ms=3, alpha=0.5, label="detections")
    first_wall = True
    for lm in estimate.landmarks:
        if lm.type == LandmarkType.REFLECTOR:
            seg = lm.wall_segment()
            ax.plot(
                seg[[0, 2]],
                seg[[1, 3]],
                color=REFLECTOR_COLOUR,
                lw=2.2,
                label="estimated wall" if first_wall else None,
            )
            ax.plot(*lm.xy.T, "x", color=REFLECTOR_COLOUR, ms=4)
            first_wall = False
    scatterers = estimate.scatterers
    if len(scatterers):
        ax.plot(
            *scatterers.T, "h", color=SCATTERER_COLOUR, ms=9, mec="k", label="estimated scatterer"
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)


def save_map_figure(
    path: Path,
    scenario: Scenario,
    ue_track: np.ndarray,
    estimate: MapEstimate,
    measurements_xy: np.ndarray | None = None,
    title: str = "",
) -> None:
    """One map figure, with the legend below."""
    fig, ax = plt.subplots(figsize=(12, 4.2))
    draw_map(ax, scenario, ue_track, estimate, measurements_xy, title)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=6, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def save_maps_figure(
    path: Path, scenario: Scenario, panels: list[tuple[str, np.ndarray, MapEstimate]]
) -> None:
    """Stacked maps, one per (title, UE track, estimate), like the paper's Fig. 3."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(12, 3.6 * len(panels)), squeeze=False)
    for ax, (title, track, estimate) in zip(axes[:, 0], panels, strict=True):
        draw_map(ax, scenario, track, estimate, title=title)
    axes[-1, 0].legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=6, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_per_step_figure(
    path: Path, series: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], title: str = ""
) -> None:
    """Metric against sample number: mean line and 95 % band per metric (the paper's Fig. 5)."""
    fig, axes = plt.subplots(len(series), 1, figsize=(9, 2.8 * len(series)), squeeze=False)
    for ax, (name, (mean, low, high)) in zip(axes[:, 0], series.items(), strict=True):
        k = np.arange(len(mean))
        ax.fill_between(k, low, high, color="tab:red", alpha=0.25, lw=0, label="95 % CI")
        ax.plot(k, mean, color="tab:red", lw=1.2, label="mean")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("sample number")
    if title:
        axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_sweep_figure(
    path: Path,
    step_m: list[float],
    series: dict[str, dict[str, tuple[list[float], list[float], list[float]]]],
) -> None:
    """GOSPA and RMSE against the sampling interval (the paper's Fig. 4).

    ``series[metric][label] = (mean, low, high)`` lists over ``step_m``.
    """
    fig, axes = plt.subplots(1, len(series), figsize=(5 * len(series), 3.6), squeeze=False)
    for ax, (metric, lines) in zip(axes[0], series.items(), strict=True):
        for label, (mean, low, high) in lines.items():
            err = [np.subtract(mean, low), np.subtract(high, mean)]
            ax.errorbar(step_m, mean, yerr=err, marker="o", capsize=3, label=label)
        ax.set_xlabel("sampling interval [m]")
        ax.set_ylabel(metric)
        ax.set_xticks(step_m)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
