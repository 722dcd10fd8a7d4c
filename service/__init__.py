"""The radarmap mapping service (installed as ``radarmap.service``).

A long-running grpc.aio server that keeps one EK-PHD filter per device (UE), ingests detection
batches from gRPC and Zenoh through one path, applies them micro-batched across devices with a
pluggable batched stepper (``numpy`` or ``warp``), and serves the maps over gRPC and Zenoh.

Entry points: ``radarmap serve`` (:func:`radarmap.service.server.main`),
:class:`radarmap.service.server.ServiceThread` (in-process, for tests and demos).
"""

from radarmap.service.config import ServiceConfig

__all__ = ["ServiceConfig"]
