"""From the filter's per-step posteriors to a map: landmark extraction and the paper's
post-processing (Sec. IV-A.2, NOTES 7).

A *landmark* is a birth id: both type hypotheses born from one detection share it. At every
step, :func:`extract_landmarks` summarises the posterior per (birth id, type): its PHD mass and
its heaviest component. A birth is *present* at a step when its mass over both types reaches
the extraction threshold; its *trajectory* is the list of steps where it is present.

Post-processing (offline, :func:`postprocess`): drop trajectories of fewer than
``min_track_samples`` samples (the paper: three or fewer), and keep for each birth the type
with the highest average weight over its trajectory (radarmap adds two optional conditions
for a scatterer, off in the paper's preset: see :func:`choose_type`). Each reflector becomes a
wall segment, each scatterer a point. :class:`OnlineMap` applies the same rules causally, with
only the steps seen so far, as a live map would.
"""

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from radarmap.filter.config import PhdConfig
from radarmap.filter.mixture import GaussianMixture
from radarmap.filter.models import wrap_angle
from radarmap.landmark import LandmarkType
from radarmap.rows import row_index, take_rows


@dataclass(slots=True)
class LandmarkEstimates:
    """The per-step estimates: one row per (birth id, type) present in the posterior.

    Not modified once made (not ``frozen``: a service makes two per device and step, and a
    frozen dataclass's ``__init__`` costs ~3x as much)."""

    step: int
    ue_xy: np.ndarray  # (2,)
    birth_ids: np.ndarray  # (L,) int64
    types: np.ndarray  # (L,) int8
    xy: np.ndarray  # (L, 2) mean of the heaviest component of the group
    covs: np.ndarray  # (L, 2, 2) its covariance
    weights: np.ndarray  # (L,) summed weight of the group

    def select(self, rows: np.ndarray) -> "LandmarkEstimates":
        """The estimates of ``rows`` (indices or a boolean mask) at the same step."""
        rows = row_index(rows, len(self.birth_ids))
        return LandmarkEstimates(
            self.step,
            self.ue_xy,
            take_rows(self.birth_ids, rows),
            take_rows(self.types, rows),
            take_rows(self.xy, rows),
            take_rows(self.covs, rows),
            take_rows(self.weights, rows),
        )

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "step": self.step,
            "ue": self.ue_xy.tolist(),
            "landmarks": [
                {
                    "type": LandmarkType(int(t)).label,
                    "birth_id": int(b),
                    "x": float(p[0]),
                    "y": float(p[1]),
                    "covariance": c.tolist(),
                    "weight": float(w),
                }
                for b, t, p, c, w in zip(
                    self.birth_ids, self.types, self.xy, self.covs, self.weights, strict=True
                )
            ],
        }


LandmarkRow = tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""A :class:`LandmarkEstimates` as an exact tuple of its fields in order (``row[0]`` is the
step). What a long-running service keeps per step and device: CPython's garbage collector
untracks a tuple of arrays and ints, while each dataclass instance stays tracked, so a
history of 1 000 devices x 2 000 steps as instances would add ~0.2 s to every full
collection (a pause of the whole process)."""

HistoryRef = tuple[
    int, int, int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray
]
"""One UE's rows of a :class:`LandmarkTable`, by reference: ``(step, ue, lo, hi, ue_xy,
birth_ids, types, xy, covs, weights)``, the arrays being the table's whole columns, UE
``ue``'s rows ``lo:hi`` of them (:meth:`LandmarkTable.history_refs`; ``ref[0]`` is the step).
What a long-running service keeps per step and device: unlike a :data:`LandmarkRow`, it
makes no array of its own (a row's six views took ~0.8 KB, more than half of what a typical
row holds), and the garbage collector untracks it too. :func:`refs_to_rows` gives the rows."""


def refs_to_rows(refs: Sequence[HistoryRef]) -> list[LandmarkRow]:
    """The :data:`LandmarkRow` of each ref (views of its table)."""
    return [
        (k, ue_xy[b], ids[lo:hi], types[lo:hi], xy[lo:hi], covs[lo:hi], weights[lo:hi])
        for k, b, lo, hi, ue_xy, ids, types, xy, covs, weights in refs
    ]


@dataclass(frozen=True)
class LandmarkTable:
    """The per-step estimates of many UEs in one table: the rows of :class:`LandmarkEstimates`
    of every UE, concatenated, UE ``b``'s rows being ``bounds[b]:bounds[b + 1]``.

    The service's step worker keeps a step of many devices in this form from the extraction
    to the online maps, and splits it per device once (one object per device, not one per
    stage and device)."""

    steps: np.ndarray  # (B,) int64
    ue_xy: np.ndarray  # (B, 2)
    owner: np.ndarray  # (L,) the UE of each row, non-decreasing
    birth_ids: np.ndarray  # (L,) int64
    types: np.ndarray  # (L,) int8
    xy: np.ndarray  # (L, 2)
    covs: np.ndarray  # (L, 2, 2)
    weights: np.ndarray  # (L,)

    @property
    def bounds(self) -> np.ndarray:
        """(B + 1,) row offsets per UE."""
        return np.searchsorted(self.owner, np.arange(len(self.steps) + 1))

    @classmethod
    def from_estimates(cls, ests: Sequence[LandmarkEstimates]) -> "LandmarkTable":
        """The table of per-UE estimates (concatenated in order)."""
        counts = np.fromiter((len(e.birth_ids) for e in ests), np.int64, len(ests))
        return cls(
            steps=np.fromiter((e.step for e in ests), np.int64, len(ests)),
            ue_xy=np.stack([np.asarray(e.ue_xy, np.float64).reshape(2) for e in ests]).reshape(
                -1, 2
            ),
            owner=np.repeat(np.arange(len(ests)), counts),
            birth_ids=np.concatenate([e.birth_ids for e in ests] + [np.zeros(0, np.int64)]),
            types=np.concatenate([e.types for e in ests] + [np.zeros(0, np.int8)]),
            xy=np.concatenate([e.xy.reshape(-1, 2) for e in ests] + [np.zeros((0, 2))]),
            covs=np.concatenate([e.covs.reshape(-1, 2, 2) for e in ests] + [np.zeros((0, 2, 2))]),
            weights=np.concatenate([e.weights for e in ests] + [np.zeros(0)]),
        )

    @classmethod
    def from_refs(cls, refs: Sequence[HistoryRef]) -> "LandmarkTable":
        """The rows the refs name, copied into one table of their own (UE k: ``refs[k]``)."""
        counts = np.fromiter((r[3] - r[2] for r in refs), np.int64, len(refs))
        return cls(
            steps=np.fromiter((r[0] for r in refs), np.int64, len(refs)),
            ue_xy=np.array([r[4][r[1]] for r in refs], np.float64).reshape(-1, 2),
            owner=np.repeat(np.arange(len(refs)), counts),
            birth_ids=np.concatenate([r[5][r[2] : r[3]] for r in refs] + [np.zeros(0, np.int64)]),
            types=np.concatenate([r[6][r[2] : r[3]] for r in refs] + [np.zeros(0, np.int8)]),
            xy=np.concatenate([r[7][r[2] : r[3]] for r in refs] + [np.zeros((0, 2))]),
            covs=np.concatenate([r[8][r[2] : r[3]] for r in refs] + [np.zeros((0, 2, 2))]),
            weights=np.concatenate([r[9][r[2] : r[3]] for r in refs] + [np.zeros(0)]),
        )

    def history_refs(self) -> list[HistoryRef]:
        """One :data:`HistoryRef` per UE: references to this table's columns (each keeps the
        whole table alive), no array made per UE."""
        bounds = self.bounds.tolist()  # Python ints
        ue_xy = self.ue_xy.copy()  # (B, 2): as in split_rows, not the caller's array
        columns = (ue_xy, self.birth_ids, self.types, self.xy, self.covs, self.weights)
        steps = zip(self.steps.tolist(), bounds[:-1], bounds[1:], strict=True)
        return [(k, b, lo, hi, *columns) for b, (k, lo, hi) in enumerate(steps)]

    def select(self, rows: np.ndarray) -> "LandmarkTable":
        """The table of ``rows`` (a boolean mask, or indices whose owners do not decrease)."""
        rows = row_index(rows, len(self.owner))
        return LandmarkTable(
            self.steps,
            self.ue_xy,
            take_rows(self.owner, rows),
            take_rows(self.birth_ids, rows),
            take_rows(self.types, rows),
            take_rows(self.xy, rows),
            take_rows(self.covs, rows),
            take_rows(self.weights, rows),
        )

    def split(self) -> list[LandmarkEstimates]:
        """One :class:`LandmarkEstimates` per UE (copies: a view would pin the whole table)."""
        return [LandmarkEstimates(*row) for row in self.split_rows()]

    def split_rows(self, copy: bool = True) -> list[LandmarkRow]:
        """:meth:`split` as :data:`LandmarkRow` tuples; ``copy=False``: views of the table
        (cheaper, but each keeps the whole table alive)."""
        bounds = self.bounds.tolist()  # Python ints: slicing with them is cheaper
        ue_xy = self.ue_xy.copy()  # (B, 2): each UE's row is a view of this private copy
        ids, types, xy, covs, weights = self.birth_ids, self.types, self.xy, self.covs, self.weights
        steps = zip(self.steps.tolist(), bounds[:-1], bounds[1:], strict=True)
        if not copy:
            return [
                (k, ue_xy[b], ids[lo:hi], types[lo:hi], xy[lo:hi], covs[lo:hi], weights[lo:hi])
                for b, (k, lo, hi) in enumerate(steps)
            ]
        return [
            (
                k,
                ue_xy[b],
                ids[lo:hi].copy(),
                types[lo:hi].copy(),
                xy[lo:hi].copy(),
                covs[lo:hi].copy(),
                weights[lo:hi].copy(),
            )
            for b, (k, lo, hi) in enumerate(steps)
        ]


def extract_landmarks(
    step: int, ue_xy: np.ndarray, posterior: GaussianMixture
) -> LandmarkEstimates:
    """Group the posterior by (birth id, type): summed weight, heaviest component's moments."""
    return extract_landmark_table([step], np.reshape(ue_xy, (1, 2)), [posterior]).split()[0]


def extract_landmarks_many(
    steps: Sequence[int], ue_xy: np.ndarray, posteriors: Sequence[GaussianMixture]
) -> list[LandmarkEstimates]:
    """:func:`extract_landmarks` of many UEs (``ue_xy`` ``(B, 2)``) in one sort over all."""
    return extract_landmark_table(steps, ue_xy, posteriors).split()


def _run_starts(sorted_keys: np.ndarray) -> np.ndarray:
    """The mask of the first row of each run of equal keys (``sorted_keys`` grouped)."""
    starts = np.empty(len(sorted_keys), dtype=bool)  # not np.r_: ~15 us of Python per call
    starts[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=starts[1:])
    return starts


def extract_landmark_table(
    steps: Sequence[int], ue_xy: np.ndarray, posteriors: Sequence[GaussianMixture]
) -> LandmarkTable:
    """:func:`extract_landmarks` of many UEs (``ue_xy`` ``(B, 2)``) as one table, in one sort
    over all their components."""
    counts = np.fromiter((len(p) for p in posteriors), np.int64, len(posteriors))
    return extract_landmark_table_flat(
        steps, ue_xy, GaussianMixture.concatenate(posteriors), counts
    )


def extract_landmark_table_flat(
    steps: Sequence[int], ue_xy: np.ndarray, posterior: GaussianMixture, counts: np.ndarray
) -> LandmarkTable:
    """:func:`extract_landmark_table` of the posteriors of B UEs given as one flat mixture:
    UE b's components are the next ``counts[b]`` rows (a batched step's flat result)."""
    ue_xy = np.asarray(ue_xy, dtype=np.float64).reshape(-1, 2)
    steps = np.asarray(steps, dtype=np.int64).reshape(-1)
    owner = np.repeat(np.arange(len(counts)), counts)
    weights, birth_ids = posterior.weights, posterior.birth_ids
    types = posterior.types
    key = birth_ids * 2 + types
    span = int(key.max(initial=0)) + 1
    if span * max(len(counts), 1) >= 2**62:
        raise ValueError("extract_landmark_table: birth ids too large for one key space")
    # one stable sort by (UE, birth id, type) groups the rows; a group's head is its heaviest
    # row, the first in input order on ties
    group_key = owner * span + key
    order = np.argsort(group_key, kind="stable")
    sorted_key = group_key[order]
    new_group = _run_starts(sorted_key)
    first = np.flatnonzero(new_group)
    sorted_weights = weights[order]
    if len(first):
        group = np.cumsum(new_group) - 1
        top = np.flatnonzero(sorted_weights == np.maximum.reduceat(sorted_weights, first)[group])
        heads = order[top[_run_starts(group[top])]]
        summed = np.add.reduceat(sorted_weights, first)
    else:
        heads, summed = np.zeros(0, dtype=np.intp), np.zeros(0)
    return LandmarkTable(
        steps=steps,
        ue_xy=ue_xy,
        owner=owner[heads],
        birth_ids=birth_ids[heads],
        types=types[heads].astype(np.int8, copy=False),
        xy=take_rows(posterior.means.reshape(-1, 2), heads),
        covs=take_rows(posterior.covs.reshape(-1, 2, 2), heads),
        weights=summed,
    )


@dataclass
class Landmark:
    """One post-processed landmark: a birth, its chosen type, and its trajectory."""

    birth_id: int
    type: LandmarkType
    mean_weight: float
    steps: np.ndarray  # (n,) steps where the birth was present with this type
    xy: np.ndarray  # (n, 2) the estimate of this type at those steps
    weights: np.ndarray  # (n,) the weight of this type at those steps
    ue_xy: np.ndarray  # (n, 2) the UE position at those steps

    def wall_segment(self) -> np.ndarray:
        """[x1, y1, x2, y2] of the wall a reflector lies on.

        The wall through incidence point m seen from ue is perpendicular to m - ue; its
        direction is the weighted mean of those perpendiculars (sign-aligned), through the mean
        point, and the segment spans the extreme projections of the trajectory onto it. This
        also works when the UE approaches the wall head-on and the point does not move.
        """
        normals = self.xy - self.ue_xy
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        directions = np.stack([-normals[:, 1], normals[:, 0]], axis=1)
        reference = directions[0]
        directions *= np.where(directions @ reference < 0.0, -1.0, 1.0)[:, None]
        direction = directions.sum(axis=0)
        direction /= np.linalg.norm(direction)
        centre = self.xy.mean(axis=0)
        along = (self.xy - centre) @ direction
        return np.concatenate([centre + along.min() * direction, centre + along.max() * direction])

    def position(self) -> np.ndarray:
        """The scatterer estimate: its last posterior mean, which has seen every detection."""
        return self.xy[-1]


@dataclass
class MapEstimate:
    """The post-processed map of one run."""

    landmarks: list[Landmark] = field(default_factory=list)

    @property
    def walls(self) -> np.ndarray:
        """(R, 4) wall segments from the reflectors."""
        segments = [lm.wall_segment() for lm in self.landmarks if lm.type == LandmarkType.REFLECTOR]
        return np.array(segments).reshape(-1, 4)

    @property
    def scatterers(self) -> np.ndarray:
        """(S, 2) scatterer positions."""
        points = [lm.position() for lm in self.landmarks if lm.type == LandmarkType.SCATTERER]
        return np.array(points).reshape(-1, 2)

    def at_step(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The landmark estimates at ``step``: positions (L, 2), types (L,), weights (L,)."""
        xy, types, weights = [], [], []
        for lm in self.landmarks:
            hit = np.searchsorted(lm.steps, step)
            if hit < len(lm.steps) and lm.steps[hit] == step:
                xy.append(lm.xy[hit])
                types.append(int(lm.type))
                weights.append(lm.weights[hit])
        return np.array(xy).reshape(-1, 2), np.array(types, dtype=np.int8), np.array(weights)

    def to_dict(self) -> dict:
        """JSON-ready form: walls as segments, scatterers as points, with their lineage."""
        walls, scatterers = [], []
        for lm in self.landmarks:
            entry = {
                "birth_id": lm.birth_id,
                "mean_weight": lm.mean_weight,
                "first_step": int(lm.steps[0]),
                "last_step": int(lm.steps[-1]),
                "samples": len(lm.steps),
            }
            if lm.type == LandmarkType.REFLECTOR:
                walls.append({"segment": lm.wall_segment().tolist(), **entry})
            else:
                scatterers.append({"position": lm.position().tolist(), **entry})
        return {"walls": walls, "scatterers": scatterers}


def _rows_by_birth(est: LandmarkEstimates) -> tuple[dict[int, dict[int, int]], dict[int, float]]:
    """Per birth id: its row per type in ``est``, and its mass summed over types."""
    rows: dict[int, dict[int, int]] = defaultdict(dict)
    mass: dict[int, float] = defaultdict(float)
    for r, (b, t, w) in enumerate(zip(est.birth_ids, est.types, est.weights, strict=True)):
        rows[int(b)][int(t)] = r
        mass[int(b)] += float(w)
    return rows, mass


def _birth_tracks(
    history: list[LandmarkEstimates], extraction_threshold: float
) -> dict[int, list[tuple[int, LandmarkEstimates, dict[int, int]]]]:
    """For each birth id, the steps where it is present and its rows there, per type."""
    tracks: dict[int, list[tuple[int, LandmarkEstimates, dict[int, int]]]] = defaultdict(list)
    for k, est in enumerate(history):
        rows, mass = _rows_by_birth(est)
        for b, by_type in rows.items():
            if mass[b] >= extraction_threshold:
                tracks[b].append((k, est, by_type))
    return tracks


def choose_type(type_weight: np.ndarray, aspect_spread_rad: float, config: PhdConfig) -> int:
    """The type with the highest (summed or average) weight, where a scatterer must outweigh
    the reflector by ``scatterer_weight_ratio`` and must have been seen over an aspect spread of
    at least ``scatterer_min_aspect_deg`` (a point seen from one direction only is as much a
    head-on wall as a scatterer: the two models predict the same detections)."""
    scatterer = type_weight[LandmarkType.SCATTERER]
    reflector = type_weight[LandmarkType.REFLECTOR]
    seen_around = aspect_spread_rad >= np.deg2rad(config.scatterer_min_aspect_deg)
    if scatterer > config.scatterer_weight_ratio * reflector and seen_around:
        return int(LandmarkType.SCATTERER)
    return int(LandmarkType.REFLECTOR)


class AspectSpread:
    """The spread of the bearings from which a landmark was seen, accumulated step by step.

    Bearings are measured relative to the first one, so the spread is exact below pi.
    """

    def __init__(self) -> None:
        self.reference: float | None = None
        self.low = self.high = 0.0

    def add(self, landmark_xy: np.ndarray, ue_xy: np.ndarray) -> None:
        """Add the line of sight from ``ue_xy`` to ``landmark_xy``."""
        d = landmark_xy - ue_xy
        bearing = float(np.arctan2(d[1], d[0]))
        if self.reference is None:
            self.reference = bearing
        relative = float(wrap_angle(np.array(bearing - self.reference)))
        self.low, self.high = min(self.low, relative), max(self.high, relative)

    @property
    def spread_rad(self) -> float:
        """max - min of the relative bearings."""
        return self.high - self.low


def _choose_track_type(
    track: list[tuple[int, LandmarkEstimates, dict[int, int]]], config: PhdConfig
) -> tuple[int, float]:
    """The chosen type over the trajectory, and its average weight."""
    totals = np.zeros(len(LandmarkType))
    aspect = AspectSpread()
    for _, est, by_type in track:
        for t, r in by_type.items():
            totals[t] += est.weights[r]
        aspect.add(est.xy[next(iter(by_type.values()))], est.ue_xy)
    best = choose_type(totals, aspect.spread_rad, config)
    return best, float(totals[best] / len(track))


def _landmark(birth_id: int, track: list, landmark_type: int, mean_weight: float) -> Landmark:
    rows = [
        (k, est, by_type[landmark_type]) for k, est, by_type in track if landmark_type in by_type
    ]
    return Landmark(
        birth_id=birth_id,
        type=LandmarkType(landmark_type),
        mean_weight=mean_weight,
        steps=np.array([k for k, _, _ in rows], dtype=np.int64),
        xy=np.array([est.xy[r] for _, est, r in rows]).reshape(-1, 2),
        weights=np.array([est.weights[r] for _, est, r in rows]),
        ue_xy=np.array([est.ue_xy for _, est, _ in rows]).reshape(-1, 2),
    )


def postprocess(history: list[LandmarkEstimates], config: PhdConfig | None = None) -> MapEstimate:
    """The paper's post-processing over a whole run (non-causal)."""
    config = config or PhdConfig()
    landmarks = []
    for b, track in sorted(_birth_tracks(history, config.extraction_threshold).items()):
        if len(track) < config.min_track_samples:
            continue
        landmark_type, mean_weight = _choose_track_type(track, config)
        landmarks.append(_landmark(b, track, landmark_type, mean_weight))
    return MapEstimate([lm for lm in landmarks if len(lm.steps) > 0])


def _chosen_types(
    type_weight: np.ndarray, aspect_spread_rad: np.ndarray, config: PhdConfig
) -> np.ndarray:
    """:func:`choose_type` for many births at once (``type_weight`` ``(L, 2)``)."""
    scatterer = type_weight[:, LandmarkType.SCATTERER]
    reflector = type_weight[:, LandmarkType.REFLECTOR]
    seen_around = aspect_spread_rad >= np.deg2rad(config.scatterer_min_aspect_deg)
    is_scatterer = (scatterer > config.scatterer_weight_ratio * reflector) & seen_around
    return np.where(is_scatterer, int(LandmarkType.SCATTERER), int(LandmarkType.REFLECTOR))


class OnlineMap:
    """The causal counterpart of :func:`postprocess`: the map as known at each step.

    A birth is shown at step k when it is present at k and has been present at
    ``min_track_samples`` steps up to k; its type is chosen by :func:`choose_type` from the
    summed type weights and the bearing spread of those steps.

    The per-birth counters live in two arrays, vectorised over the births of a step (a
    service updates thousands of these per second): the live birth ids, sorted, and one
    float64 row of ``_COLUMNS`` per birth (samples, exact as a float; the
    summed weight of each type; the first bearing, NaN before the first sample; the lowest and
    highest bearing relative to it), so that many maps concatenate and split in two copies
    each. A birth that has left the posterior never returns (its components were pruned or
    merged into another lineage), so its row is dropped: memory stays bounded by the number of
    live births.
    """

    _FIELDS = ("birth_id", "samples", "type_weight", "reference_rad", "low_rad", "high_rad")
    _SAMPLES = 0
    _TYPE_WEIGHT = slice(1, 1 + len(LandmarkType))
    _REFERENCE, _LOW, _HIGH = (1 + len(LandmarkType) + k for k in range(3))
    _COLUMNS = 4 + len(LandmarkType)
    _NEW_ROW = np.zeros(_COLUMNS)  # a birth's counters before its first step
    _NEW_ROW[_REFERENCE] = np.nan  # no bearing before the first sample

    def __init__(self, config: PhdConfig | None = None) -> None:
        self.config = config or PhdConfig()
        self._births = np.zeros(0, dtype=np.int64)  # live birth ids, sorted
        self._counters = np.zeros((0, self._COLUMNS))

    def update(self, est: LandmarkEstimates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Add one step; return the shown landmarks: positions (L, 2), types (L,), birth ids."""
        rows = self.update_rows(est)
        return est.xy[rows].reshape(-1, 2), est.types[rows].astype(np.int8), est.birth_ids[rows]

    def update_rows(self, est: LandmarkEstimates) -> np.ndarray:
        """Add one step; return the rows of ``est`` that the map shows (one per landmark)."""
        return OnlineMap.update_many([self], [est])[0][0]

    @staticmethod
    def update_many(
        maps: Sequence["OnlineMap"], ests: Sequence[LandmarkEstimates]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """:meth:`update_rows` of many maps (one step each) in one pass (:meth:`update_table`).

        Per map: the rows of its ``est`` that it shows, and which rows belong to a birth
        present at this step (mass over both types >= the extraction threshold; the only rows
        :func:`postprocess` reads).
        """
        table = LandmarkTable.from_estimates(ests)
        present, shown = OnlineMap.update_table(maps, table)
        row_bounds = table.bounds
        shown_bounds = np.searchsorted(table.owner[shown], np.arange(len(maps) + 1))
        return [
            (
                shown[shown_bounds[i] : shown_bounds[i + 1]] - row_bounds[i],
                present[row_bounds[i] : row_bounds[i + 1]],
            )
            for i in range(len(maps))
        ]

    @staticmethod
    def update_table(
        maps: Sequence["OnlineMap"], table: LandmarkTable
    ) -> tuple[np.ndarray, np.ndarray]:
        """Add one step to each map (map i: the rows of UE i of ``table``) in one pass, with
        the extraction rules of ``maps[0].config`` for all of them (the caller groups maps by
        config). Returns the table's rows of present births (a mask) and the rows the maps
        show (indices, one per shown landmark, grouped by map).

        The counters of all maps are concatenated and keyed by (map, birth id), updated with
        array operations over every birth of every map at once, and split back into the maps.
        """
        config = maps[0].config
        n_maps = len(maps)
        live_counts = np.fromiter((len(m._births) for m in maps), np.int64, n_maps)
        row_owner, birth_ids = table.owner, table.birth_ids
        live = np.concatenate([m._births for m in maps] + [np.zeros(0, np.int64)])
        span = int(max(birth_ids.max(initial=0), live.max(initial=0))) + 1
        if span * n_maps * len(LandmarkType) >= 2**62:
            raise ValueError("update_table: birth ids too large for one key space")
        # (map, birth id) as one sortable key; live keys are sorted (maps in order, ids sorted)
        row_key = row_owner * span + birth_ids
        live_key = np.repeat(np.arange(n_maps), live_counts) * span + live
        keys = row_key * len(LandmarkType) + table.types
        if (keys[1:] > keys[:-1]).all():  # extraction order: rows sorted by (map, birth, type)
            new = _run_starts(row_key)
            first = np.flatnonzero(new)
            births, inverse, order = row_key[first], np.cumsum(new) - 1, None
        else:  # any other order (e.g. a selection in another order): sort
            births, first, inverse = np.unique(row_key, return_index=True, return_inverse=True)
            order = np.argsort(keys, kind="stable")
        if len(live):
            pos = np.minimum(np.searchsorted(live_key, births), len(live) - 1)
            counters = take_rows(np.concatenate([m._counters for m in maps]), pos)
            new_birth = live_key[pos] != births
            counters[new_birth] = OnlineMap._NEW_ROW
        else:
            counters = np.tile(OnlineMap._NEW_ROW, (len(births), 1))
        samples = counters[:, OnlineMap._SAMPLES]  # views: updated in place
        type_weight = counters[:, OnlineMap._TYPE_WEIGHT]
        reference = counters[:, OnlineMap._REFERENCE]
        low, high = counters[:, OnlineMap._LOW], counters[:, OnlineMap._HIGH]

        weights, types, xy = table.weights, table.types.astype(np.intp), table.xy
        mass = np.bincount(inverse, weights=weights, minlength=len(births))
        present = mass >= config.extraction_threshold
        samples[present] += 1
        row_present = present[inverse]
        np.add.at(type_weight, (inverse[row_present], types[row_present]), weights[row_present])
        seen_at = first[present]
        sight = take_rows(xy, seen_at) - take_rows(table.ue_xy, row_owner[seen_at])
        bearing = np.arctan2(sight[:, 1], sight[:, 0])
        ref = np.where(np.isnan(reference[present]), bearing, reference[present])
        relative = wrap_angle(bearing - ref)
        reference[present] = ref
        low[present] = np.minimum(low[present], relative)
        high[present] = np.maximum(high[present], relative)

        best = _chosen_types(type_weight, high - low, config)
        wanted = births * len(LandmarkType) + best
        shown = present & (samples >= config.min_track_samples)
        if len(keys):
            sorted_keys = keys if order is None else keys[order]
            pos = np.minimum(np.searchsorted(sorted_keys, wanted), len(keys) - 1)
            shown &= sorted_keys[pos] == wanted
            # births are sorted by map: rows are grouped by map
            rows = pos[shown] if order is None else order[pos[shown]]
        else:
            rows = np.zeros(0, dtype=np.intp)
        birth_bounds = np.searchsorted(births // span, np.arange(n_maps + 1)).tolist()
        ids = births - np.repeat(np.arange(n_maps) * span, np.diff(birth_bounds))
        # views of this step's arrays (each map's are replaced at its next update; a map that
        # stops being updated keeps them alive until it is compacted)
        for m, lo, hi in zip(maps, birth_bounds[:-1], birth_bounds[1:], strict=True):
            m._births, m._counters = ids[lo:hi], counters[lo:hi]
        return row_present, rows

    def compact(self) -> bool:
        """Give the map counters of its own (after :meth:`update_table` they are views of
        the arrays of every map updated with it); whether they were views."""
        if self._counters.base is None:
            return False
        self._births, self._counters = self._births.copy(), self._counters.copy()
        return True

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The counters as plain arrays (for snapshots), keyed by :attr:`_FIELDS`."""
        c = self._counters
        values = (self._births, c[:, self._SAMPLES].astype(np.int64), c[:, self._TYPE_WEIGHT],
                  c[:, self._REFERENCE], c[:, self._LOW], c[:, self._HIGH])  # fmt: skip
        return {name: value.copy() for name, value in zip(self._FIELDS, values, strict=True)}

    @classmethod
    def from_arrays(cls, config: PhdConfig, arrays: dict[str, np.ndarray]) -> "OnlineMap":
        """An OnlineMap with the counters of :meth:`to_arrays`."""
        online = cls(config)
        online._births = np.asarray(arrays["birth_id"], dtype=np.int64)
        counters = np.zeros((len(online._births), cls._COLUMNS))
        counters[:, cls._SAMPLES] = np.asarray(arrays["samples"], dtype=np.int64)
        counters[:, cls._TYPE_WEIGHT] = np.asarray(arrays["type_weight"], np.float64).reshape(
            -1, len(LandmarkType)
        )
        counters[:, cls._REFERENCE] = np.asarray(arrays["reference_rad"], dtype=np.float64)
        counters[:, cls._LOW] = np.asarray(arrays["low_rad"], dtype=np.float64)
        counters[:, cls._HIGH] = np.asarray(arrays["high_rad"], dtype=np.float64)
        online._counters = counters
        return online
