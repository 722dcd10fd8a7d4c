"""The part of a fleet one service process serves.

One ``radarmap serve`` process is one Python interpreter: its ingestion, validation and map
bookkeeping share one GIL, which caps what one process applies per second (see
bench/RESULTS.md). A fleet larger than that is split over several processes, each serving a
disjoint set of device ids given as Zenoh key-expression chunks (``device_patterns``):
``*`` (the default) is every device; ``$*0`` every id ending in ``0``; ``north-$*`` every id
starting with ``north-``. A process subscribes to ``radarmap/v1/ue/{pattern}/detections``
and answers map queries on ``radarmap/v1/ue/{pattern}/map`` for each of its patterns only, so
Zenoh routes each UE's samples to the one process that serves it; over gRPC it refuses to
create or take batches of a device outside its patterns (FAILED_PRECONDITION), so no two
processes keep the same device. Which process serves which device is the operator's
deployment (one gRPC address per process, the patterns disjoint and covering the fleet).
"""

from __future__ import annotations

from collections.abc import Sequence

from radarmap_client.batches import detections_key, map_key


class DevicePartition:
    """The device ids matching any of ``patterns`` (Zenoh key-expression chunks)."""

    def __init__(self, patterns: Sequence[str] = ("*",)) -> None:
        import zenoh

        if not patterns:
            raise ValueError("device_patterns: give at least one pattern ('*': every device)")
        self.patterns = list(patterns)
        self._exprs = []
        for p in self.patterns:
            if not p or "/" in p or "**" in p:
                raise ValueError(
                    f"device_patterns: {p!r} must be one key-expression chunk"
                    " (no '/', no '**'), e.g. '*', '$*0', 'north-$*'"
                )
            try:
                self._exprs.append(zenoh.KeyExpr(detections_key(p)))
            except zenoh.ZError as exc:
                raise ValueError(
                    f"device_patterns: {p!r} is not a key-expression chunk: {exc}"
                ) from None
        self.everything = "*" in self.patterns
        self._zenoh = zenoh

    @property
    def detections_keys(self) -> list[str]:
        """The key expressions this process subscribes to for detections."""
        return [detections_key(p) for p in self.patterns]

    @property
    def map_keys(self) -> list[str]:
        """The key expressions on which this process answers map queries."""
        return [map_key(p) for p in self.patterns]

    def serves(self, device_id: str) -> bool:
        """Whether ``device_id`` (a valid id) is one of this process's devices."""
        if self.everything:
            return True
        key = self._zenoh.KeyExpr(detections_key(device_id))
        return any(e.includes(key) for e in self._exprs)
