"""Python SDK of the radarmap mapping service.

* :class:`RadarmapClient`: the gRPC API (create_device, push, stream, get_map, watch_map,
  list_devices, delete_device, stats) with deadlines and retries on UNAVAILABLE.
* :class:`UePublisher`: publishes a UE's detection batches over Zenoh (optional extra
  ``radarmap-client[zenoh]``; zenoh is imported only when a publisher is created).
* :func:`make_batch`, :func:`detections_key`, :func:`map_key`: message and key helpers.

The generated messages live in :mod:`radarmap_client.v1` (``types_pb2``,
``mapping_service_pb2``, ``mapping_service_pb2_grpc``).
"""

from radarmap_client.batches import (
    DETECTIONS_KEY_PATTERN,
    detections_key,
    make_batch,
    map_key,
)
from radarmap_client.client import RadarmapClient, RetryPolicy
from radarmap_client.publisher import UePublisher
from radarmap_client.v1 import mapping_service_pb2, types_pb2

__all__ = [
    "DETECTIONS_KEY_PATTERN",
    "RadarmapClient",
    "RetryPolicy",
    "UePublisher",
    "detections_key",
    "make_batch",
    "map_key",
    "mapping_service_pb2",
    "types_pb2",
]
