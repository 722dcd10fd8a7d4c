"""Small 2-D geometry helpers shared by the scenario and measurement modules.

Conventions: a point is an ``(..., 2)`` array ``[x, y]``; a segment (a wall) is a row
``[x1, y1, x2, y2]`` of an ``(N, 4)`` array. All tolerances are metric (metres), not
parametric, so they mean the same thing for a 1 m and a 30 m wall.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "TOL",
    "cross2",
    "foot_of_perpendicular",
    "occluded",
    "point_on_segment",
    "point_segment_distance",
    "segment_lengths",
    "segments_cross",
    "segments_intersect",
    "wrap_angle",
]

TOL = 1e-9
"""Default geometric tolerance in metres."""


def cross2(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """The z component of the cross product of 2-D vectors, broadcasting over leading axes."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def wrap_angle(angle: ArrayLike) -> np.ndarray:
    """Wrap angles in radians into ``(-pi, pi]``."""
    a = np.asarray(angle, dtype=float)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi  # in [-pi, pi)
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def _as_segments(segments: ArrayLike) -> np.ndarray:
    seg = np.asarray(segments, dtype=float)
    if seg.ndim == 1:
        seg = seg[None, :]
    if seg.ndim != 2 or seg.shape[1] != 4:
        raise ValueError(f"segments: expected shape (N, 4), got {seg.shape}")
    return seg


def _as_points(points: ArrayLike) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points: expected shape (N, 2), got {pts.shape}")
    return pts


def segment_lengths(segments: ArrayLike) -> np.ndarray:
    """Lengths ``(N,)`` of segments ``(N, 4)``."""
    seg = _as_segments(segments)
    return np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])


def foot_of_perpendicular(point: ArrayLike, segments: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Foot of the perpendicular from one point onto the *line* of each segment.

    Returns ``(feet, along)``: ``feet`` ``(N, 2)`` and ``along`` ``(N,)``, the signed distance in
    metres from the segment's first endpoint to the foot, measured along the segment. The foot
    lies on the closed segment when ``-tol <= along <= length + tol``. Segments must not be
    degenerate.
    """
    p = np.asarray(point, dtype=float).reshape(2)
    seg = _as_segments(segments)
    a = seg[:, :2]
    d = seg[:, 2:] - a
    length = np.hypot(d[:, 0], d[:, 1])
    unit = d / length[:, None]
    along = np.einsum("ij,ij->i", p - a, unit)
    feet = a + along[:, None] * unit
    return feet, along


def point_segment_distance(points: ArrayLike, segments: ArrayLike) -> np.ndarray:
    """Euclidean distance ``(P, N)`` from each point to each closed segment ``(N, 4)``."""
    pts = _as_points(points)
    seg = _as_segments(segments)
    a = seg[None, :, :2]
    d = seg[None, :, 2:] - a
    length2 = np.einsum("...k,...k->...", d, d)
    rel = pts[:, None, :] - a
    dot = np.einsum("...k,...k->...", rel, d)
    t = np.divide(dot, length2, out=np.zeros_like(dot), where=length2 > 0.0)  # degenerate: t=0
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * d
    diff = pts[:, None, :] - closest
    return np.hypot(diff[..., 0], diff[..., 1])


def point_on_segment(points: ArrayLike, segments: ArrayLike, tol: float = TOL) -> np.ndarray:
    """Whether each point lies on each closed segment, within ``tol`` metres: ``(P, N)`` bool."""
    return point_segment_distance(points, segments) <= tol


def _signed_line_distance(seg: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Signed distance of points from the lines of segments (positive to the left).

    ``seg`` is ``(..., 4)`` and ``pts`` ``(..., 2)``; the two broadcast against each other.
    """
    a = seg[..., :2]
    d = seg[..., 2:] - a
    length = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        return cross2(d, pts - a) / length


def segments_cross(segs_a: ArrayLike, segs_b: ArrayLike, tol: float = TOL) -> np.ndarray:
    """Proper crossings ``(A, B)``: the segments cut each other at a single interior point.

    Every endpoint must lie more than ``tol`` metres off the other segment's line, on opposite
    sides; touching, endpoint contact and collinear overlap are *not* proper crossings.
    """
    sa = _as_segments(segs_a)[:, None, :]
    sb = _as_segments(segs_b)[None, :, :]
    # Endpoints of b relative to line a, and of a relative to line b.
    db1 = _signed_line_distance(sa, sb[..., :2])
    db2 = _signed_line_distance(sa, sb[..., 2:])
    da1 = _signed_line_distance(sb, sa[..., :2])
    da2 = _signed_line_distance(sb, sa[..., 2:])
    return ((db1 > tol) & (db2 < -tol) | (db1 < -tol) & (db2 > tol)) & (
        (da1 > tol) & (da2 < -tol) | (da1 < -tol) & (da2 > tol)
    )


def segments_intersect(segs_a: ArrayLike, segs_b: ArrayLike, tol: float = TOL) -> np.ndarray:
    """Closed-segment intersection ``(A, B)``: crossing, touching or collinear overlap.

    Two closed segments meet if they cross properly or an endpoint of one lies within ``tol``
    metres of the other (this covers touching, T-junctions and collinear overlap).
    """
    sa = _as_segments(segs_a)
    sb = _as_segments(segs_b)
    hit = segments_cross(sa, sb, tol)
    hit |= point_on_segment(sa[:, :2], sb, tol)
    hit |= point_on_segment(sa[:, 2:], sb, tol)
    hit |= point_on_segment(sb[:, :2], sa, tol).T
    hit |= point_on_segment(sb[:, 2:], sa, tol).T
    return hit


def occluded(
    origin: ArrayLike,
    targets: ArrayLike,
    walls: ArrayLike,
    ignore: ArrayLike | None = None,
    tol: float = TOL,
) -> np.ndarray:
    """Whether the *open* segment from ``origin`` to each target meets any wall: ``(R,)`` bool.

    A wall blocks the ray ``origin -> targets[r]`` when it shares a point with the ray that is
    more than ``tol`` metres from both ray ends, the wall being taken as a closed segment
    (a ray through a wall's endpoint is blocked; so is a ray running along a wall). Contact at
    the ray ends (for example the target lying on the wall) does not block. ``ignore`` is an
    optional ``(R, W)`` bool mask of walls to leave out for each ray.
    """
    o = np.asarray(origin, dtype=float).reshape(2)
    q = _as_points(targets)
    seg = _as_segments(walls)
    n_rays, n_walls = q.shape[0], seg.shape[0]
    if n_rays == 0 or n_walls == 0:
        return np.zeros(n_rays, dtype=bool)

    r = q - o  # (R, 2) ray directions (unnormalised, ray parameter t in [0, 1])
    a = seg[:, :2] - o  # (W, 2) wall starts relative to the origin
    s = seg[:, 2:] - seg[:, :2]  # (W, 2) wall directions
    r_len = np.hypot(r[:, 0], r[:, 1])[:, None]  # (R, 1)
    s_len = np.hypot(s[:, 0], s[:, 1])[None, :]  # (1, W)

    denom = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]  # (R, W)
    a_x_s = cross2(a, s)[None, :]  # (1, W)
    a_x_r = a[None, :, 0] * r[:, None, 1] - a[None, :, 1] * r[:, None, 0]  # (R, W)

    with np.errstate(divide="ignore", invalid="ignore"):
        # Non-parallel: o + t r = a + u s.
        parallel = np.abs(denom) <= 1e-12 * r_len * s_len
        safe = np.where(parallel, 1.0, denom)
        t = a_x_s / safe
        u = a_x_r / safe
        t_m = t * r_len  # metres along the ray
        u_m = u * s_len  # metres along the wall
        hit = ~parallel & (t_m > tol) & (t_m < r_len - tol) & (u_m >= -tol) & (u_m <= s_len + tol)

        # Parallel and collinear: the wall overlaps the open ray interval.
        if parallel.any():
            line_dist = np.abs(a_x_r) / r_len  # distance of the wall start from the ray line
            collinear = parallel & (line_dist <= tol)
            if collinear.any():
                b = a + s  # (W, 2) wall ends relative to the origin
                ta = (r @ a.T) / r_len  # (R, W) metres along the ray
                tb = (r @ b.T) / r_len
                lo = np.minimum(ta, tb)
                hi = np.maximum(ta, tb)
                hit |= collinear & (hi > tol) & (lo < r_len - tol)

    hit &= r_len > 0
    if ignore is not None:
        mask = np.asarray(ignore, dtype=bool)
        if mask.shape != (n_rays, n_walls):
            raise ValueError(f"ignore: expected shape {(n_rays, n_walls)}, got {mask.shape}")
        hit &= ~mask
    return hit.any(axis=1)
