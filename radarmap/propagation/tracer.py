"""A 2-D image-method ray tracer for a monostatic radar among walls and point scatterers.

TX and RX sit at the UE. Three kinds of path are traced, each leaving and returning to the UE:

* **Specular chains** of ``1..max_bounces`` wall reflections (image method). For a wall
  sequence ``w_1 .. w_k`` (no wall twice in a row) the TX images are ``I_0 = UE``,
  ``I_i = mirror(I_{i-1}, w_i)``. Going back from the RX, ``p_k`` is where ``UE -> I_k`` meets
  the line of ``w_k`` and ``p_{i-1}`` where ``p_i -> I_{i-1}`` meets the line of ``w_{i-1}``.
  The chain is valid when every ``p_i`` lies on its wall segment, between the two points it
  joins (a reflection, not a transmission), and no leg ``UE -> p_1 -> .. -> p_k -> UE``
  properly crosses another wall. Both orders of a non-palindromic chain are returned (a
  time-reversed pair, as Sionna RT does); both are real echoes of the monostatic radar. For a
  90 degree concave corner both hits collapse onto the corner (the dihedral return); it is
  kept (Sionna drops it because its middle leg is shorter than 1 cm).
* **Point scatterers**: ``UE -> s -> UE`` when the line of sight is clear, with the radar
  equation amplitude of a target of radar cross-section ``sigma`` (m^2).
* **Edge diffraction / corner scattering**: a wall end point whose free angular sector facing
  the UE is wider than pi (a free wall end, or a convex corner seen from outside) scatters like
  a point target of cross-section ``edge_rcs_m2`` (default 1e-3 m^2, which reproduces the
  Sionna fixture's UTD stub-tip echo at broadside within 0.5 dB). Concave corners and straight
  joints do not diffract.

Complex path gain (including the carrier phase, ``lambda = c / f_c``, ``L`` the unfolded path
length, ``tau = L / c``)::

    specular:   b = lambda / (4 pi L) * prod_i Gamma_i(theta_i) * exp(-j 2 pi f_c tau)
    point:      b = lambda sqrt(sigma) / ((4 pi)^{3/2} d^2) * exp(-j 2 pi f_c tau)

``Gamma_i`` is the TE slab coefficient of the wall's material at its incidence angle
(:mod:`radarmap.propagation.materials`). Angles are azimuths from +x in ``(-pi, pi]``: the AoD
points from the UE to the first interaction, the AoA from the UE to the last one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from radarmap.geometry import point_on_segment, segments_cross
from radarmap.propagation.materials import C0, reflection_coefficient
from radarmap.scenario import Scenario

__all__ = [
    "KIND_EDGE",
    "KIND_SCATTERER",
    "KIND_SPECULAR",
    "PathSet",
    "TracerConfig",
    "diffracting_vertices",
    "trace",
    "trace_track",
]

KIND_SPECULAR = 0
KIND_SCATTERER = 1
KIND_EDGE = 2
_TOL = 1e-9
_ENDPOINT_TOL_M = 1e-6


@dataclass(frozen=True)
class PathSet:
    """The paths at one UE position (all arrays have ``L`` rows, sorted by delay).

    ``delay_s`` round-trip delay; ``gain`` complex baseband coefficient ``b_l`` including the
    carrier phase; ``aod_az``/``aoa_az``/``aod_el``/``aoa_el`` radians; ``bounces`` number of
    interactions; ``first_hit`` ``(L, 3)``; ``kind`` ``KIND_*`` (``-1`` when imported).
    """

    delay_s: np.ndarray
    gain: np.ndarray
    aod_az: np.ndarray
    aod_el: np.ndarray
    aoa_az: np.ndarray
    aoa_el: np.ndarray
    bounces: np.ndarray
    first_hit: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.delay_s)

    @staticmethod
    def concat(parts: list[PathSet]) -> PathSet:
        """All paths of ``parts``, sorted by delay."""
        fields = PathSet.__dataclass_fields__
        merged = {name: np.concatenate([getattr(p, name) for p in parts]) for name in fields}
        order = np.argsort(merged["delay_s"], kind="stable")
        return PathSet(**{name: v[order] for name, v in merged.items()})


@dataclass(frozen=True)
class TracerConfig:
    """Tracer settings.

    ``max_bounces`` the highest specular order; ``scatterer_rcs_m2``/``edge_rcs_m2`` the
    cross-sections of point scatterers and diffracting wall ends; ``diffraction`` whether wall
    ends scatter; ``dihedral_returns`` whether concave-corner double bounces are kept;
    ``ue_z_m`` the height written into the ``z`` of positions and hits.
    """

    carrier_hz: float = 30e9
    max_bounces: int = 3
    scatterer_rcs_m2: float = 0.1
    edge_rcs_m2: float = 1e-3
    diffraction: bool = True
    dihedral_returns: bool = False
    ue_z_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.carrier_hz > 0:
            raise ValueError(f"carrier_hz: must be > 0, got {self.carrier_hz!r}")
        if not (isinstance(self.max_bounces, int) and 0 <= self.max_bounces <= 6):
            raise ValueError(f"max_bounces: must be an integer in 0..6, got {self.max_bounces!r}")
        if self.scatterer_rcs_m2 < 0 or self.edge_rcs_m2 < 0:
            raise ValueError("scatterer_rcs_m2, edge_rcs_m2: must be >= 0")


def _mirror(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Mirror images ``(N, 2)`` of points ``(N, 2)`` across the lines of walls ``(N, 4)``."""
    a = walls[:, :2]
    d = walls[:, 2:] - a
    n = np.column_stack((-d[:, 1], d[:, 0])) / np.hypot(d[:, 0], d[:, 1])[:, None]
    s = np.einsum("ij,ij->i", points - a, n)
    return points - 2.0 * s[:, None] * n


def _line_hit(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where segments ``p -> q`` meet the lines of ``walls``: ``(point (N, 2), valid (N,))``.

    Valid means ``p`` and ``q`` lie strictly on opposite sides of the line (or ``p`` on it) and
    the crossing lies on the closed wall segment.
    """
    a = walls[:, :2]
    d = walls[:, 2:] - a
    length = np.hypot(d[:, 0], d[:, 1])
    n = np.column_stack((-d[:, 1], d[:, 0])) / length[:, None]
    sp = np.einsum("ij,ij->i", p - a, n)
    sq = np.einsum("ij,ij->i", q - a, n)
    denom = sp - sq
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(np.abs(denom) > 0, sp / denom, np.nan)
    hit = p + t[:, None] * (q - p)
    along = np.einsum("ij,ij->i", hit - a, d) / length
    opposite = (sp * sq < 0) | ((np.abs(sp) <= _TOL) & (np.abs(sq) > _TOL))
    on_wall = (along >= -_TOL) & (along <= length + _TOL)
    return hit, opposite & on_wall & np.isfinite(t)


def _blocked(starts: np.ndarray, ends: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Whether each leg ``starts[i] -> ends[i]`` properly crosses any wall: ``(N,)`` bool."""
    if len(starts) == 0 or len(walls) == 0:
        return np.zeros(len(starts), dtype=bool)
    legs = np.hstack((starts, ends))
    out = np.zeros(len(legs), dtype=bool)
    for lo in range(0, len(legs), 4096):
        out[lo : lo + 4096] = segments_cross(legs[lo : lo + 4096], walls).any(axis=1)
    return out


def _azimuth(v: np.ndarray) -> np.ndarray:
    az = np.arctan2(v[:, 1], v[:, 0])
    return np.where(az <= -np.pi, az + 2 * np.pi, az)


def _specular(
    ue: np.ndarray, walls: np.ndarray, materials: tuple[str, ...], cfg: TracerConfig
) -> list[PathSet]:
    n_walls = len(walls)
    mat = np.asarray(materials)
    lam = C0 / cfg.carrier_hz
    out: list[PathSet] = []
    seqs = np.zeros((1, 0), dtype=np.intp)
    images = [ue[None, :]]  # images[i]: (N, 2) TX image after i reflections, per sequence
    for depth in range(1, cfg.max_bounces + 1):
        parent = np.repeat(np.arange(len(seqs)), n_walls)
        nxt = np.tile(np.arange(n_walls), len(seqs))
        if depth > 1:
            keep = seqs[parent, -1] != nxt
            parent, nxt = parent[keep], nxt[keep]
        seqs = np.column_stack((seqs[parent], nxt))
        images = [im[parent] for im in images]
        images.append(_mirror(images[-1], walls[nxt]))
        # Back-track from the RX (at the UE) through the images: hits[i] lies on seqs[:, i].
        n = len(seqs)
        hits: list[np.ndarray] = [np.zeros((n, 2))] * depth
        ok = np.ones(n, dtype=bool)
        cur = np.broadcast_to(ue, (n, 2))
        for i in range(depth - 1, -1, -1):
            hits[i], valid = _line_hit(cur, images[i + 1], walls[seqs[:, i]])
            ok &= valid
            cur = hits[i]
        ue_rows = np.broadcast_to(ue, (n, 2))
        pts = [ue_rows, *hits, ue_rows]
        for k in range(depth + 1):
            ok[ok] &= ~_blocked(pts[k][ok], pts[k + 1][ok], walls)
        # A zero-length leg between two hits is a corner: a dihedral return only if the corner
        # is concave toward the UE (free sector < pi); a convex corner reflects nothing there.
        for k in range(depth - 1):
            gap = np.hypot(*(hits[k + 1] - hits[k]).T) <= _ENDPOINT_TOL_M
            for row in np.flatnonzero(ok & gap):
                concave = _free_sector(walls, hits[k][row], ue) < np.pi - 1e-9
                ok[row] = cfg.dihedral_returns and concave
        if not ok.any():
            continue
        seq_ok = seqs[ok]
        hit_ok = [h[ok] for h in hits]
        # Unfolded length |UE - I_k|; incidence angle at hit i from the direction to I_{i}.
        length = np.hypot(*(images[depth][ok] - ue).T)
        gamma = np.ones(len(seq_ok), dtype=np.complex128)
        for i in range(depth):
            w = walls[seq_ok[:, i]]
            d = w[:, 2:] - w[:, :2]
            nrm = np.column_stack((-d[:, 1], d[:, 0])) / np.hypot(d[:, 0], d[:, 1])[:, None]
            v = images[i][ok] - hit_ok[i]
            cos_t = np.abs(np.einsum("ij,ij->i", v, nrm)) / np.hypot(v[:, 0], v[:, 1])
            names = mat[seq_ok[:, i]]
            for m in np.unique(names):
                sel = names == m
                gamma[sel] *= reflection_coefficient(str(m), cfg.carrier_hz, cos_t[sel])
        delay = length / C0
        gain = lam / (4 * np.pi * length) * gamma * np.exp(-2j * np.pi * cfg.carrier_hz * delay)
        v_dep = hit_ok[0] - ue
        v_arr = hit_ok[-1] - ue
        out.append(_pathset(ue, delay, gain, v_dep, v_arr, hit_ok[0], depth, KIND_SPECULAR, cfg))
    return out


def _pathset(
    ue: np.ndarray,
    delay: np.ndarray,
    gain: np.ndarray,
    v_dep: np.ndarray,
    v_arr: np.ndarray,
    first_hit: np.ndarray,
    bounces: int,
    kind: int,
    cfg: TracerConfig,
) -> PathSet:
    n = len(delay)
    return PathSet(
        delay_s=np.asarray(delay, dtype=np.float64),
        gain=np.asarray(gain, dtype=np.complex128),
        aod_az=_azimuth(v_dep),
        aod_el=np.zeros(n),
        aoa_az=_azimuth(v_arr),
        aoa_el=np.zeros(n),
        bounces=np.full(n, bounces, dtype=np.int64),
        first_hit=np.column_stack((first_hit, np.full(n, cfg.ue_z_m))),
        kind=np.full(n, kind, dtype=np.int64),
    )


def _point_targets(
    ue: np.ndarray, points: np.ndarray, rcs: float, walls: np.ndarray, kind: int, cfg: TracerConfig
) -> PathSet:
    rel = points - ue
    dist = np.hypot(rel[:, 0], rel[:, 1])
    ok = dist > 0
    if len(walls):
        ok &= ~_blocked(np.broadcast_to(ue, points.shape), points, walls)
    points, rel, dist = points[ok], rel[ok], dist[ok]
    lam = C0 / cfg.carrier_hz
    delay = 2 * dist / C0
    amp = lam * np.sqrt(rcs) / ((4 * np.pi) ** 1.5 * dist**2)
    gain = amp * np.exp(-2j * np.pi * cfg.carrier_hz * delay)
    return _pathset(ue, delay, gain, rel, rel, points, 1, kind, cfg)


def _free_sector(walls: np.ndarray, p: np.ndarray, toward: np.ndarray) -> float:
    """The angle of the wall-free sector at vertex ``p`` that contains ``toward - p``."""
    dirs = []
    for w in walls:
        for a, b in ((w[:2], w[2:]), (w[2:], w[:2])):
            if np.hypot(*(a - p)) <= _ENDPOINT_TOL_M:
                dirs.append(np.arctan2(b[1] - p[1], b[0] - p[0]))
    if not dirs:
        return 2 * np.pi
    u = np.arctan2(toward[1] - p[1], toward[0] - p[0])
    ang = np.sort(np.mod(np.asarray(dirs) - u, 2 * np.pi))
    return float(ang[0] + (2 * np.pi - ang[-1]))


def diffracting_vertices(walls: np.ndarray, ue: ArrayLike) -> np.ndarray:
    """Wall end points ``(E, 2)`` whose free sector facing ``ue`` is wider than pi.

    At an end point ``P`` the directions of the walls leaving ``P`` split the plane into
    sectors; the one containing ``ue - P`` is free space. It spans more than pi at a free wall
    end (2 pi) or a convex corner seen from outside (e.g. 3 pi / 2), not at a concave corner
    or a straight joint.
    """
    ue = np.asarray(ue, dtype=np.float64)
    ends = np.unique(np.round(walls.reshape(-1, 2), 9), axis=0)
    out = [p for p in ends if _free_sector(walls, p, ue) > np.pi + 1e-9]
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def trace(scenario: Scenario, ue_xy: ArrayLike, config: TracerConfig | None = None) -> PathSet:
    """Every path from ``ue_xy`` back to itself in ``scenario``, sorted by delay."""
    cfg = config or TracerConfig()
    ue = np.asarray(ue_xy, dtype=np.float64).reshape(2)
    walls = np.asarray(scenario.walls, dtype=np.float64).reshape(-1, 4)
    parts = _specular(ue, walls, tuple(scenario.materials), cfg) if len(walls) else []
    sc = np.asarray(scenario.scatterers, dtype=np.float64).reshape(-1, 2)
    if len(sc):
        parts.append(_point_targets(ue, sc, cfg.scatterer_rcs_m2, walls, KIND_SCATTERER, cfg))
    if cfg.diffraction and len(walls):
        edges = diffracting_vertices(walls, ue)
        if len(sc):  # a scatterer already placed on a corner stands for that corner
            edges = edges[~point_on_segment(edges, np.hstack((sc, sc)), 1e-6).any(axis=1)]
        parts.append(_point_targets(ue, edges, cfg.edge_rcs_m2, walls, KIND_EDGE, cfg))
    if not parts:
        parts.append(_pathset(ue, *(np.zeros(0),) * 2, *(np.zeros((0, 2)),) * 3, 0, 0, cfg))
    return PathSet.concat(parts)


def trace_track(
    scenario: Scenario, positions: np.ndarray, config: TracerConfig | None = None
) -> list[PathSet]:
    """:func:`trace` at every position ``(K, 2)``."""
    return [trace(scenario, p, config) for p in positions]
