from radarmap_client.v1 import types_pb2 as _types_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class CreateDeviceRequest(_message.Message):
    __slots__ = ("device_id", "config", "replace")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    REPLACE_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    config: _types_pb2.FilterConfig
    replace: bool
    def __init__(self, device_id: _Optional[str] = ..., config: _Optional[_Union[_types_pb2.FilterConfig, _Mapping]] = ..., replace: _Optional[bool] = ...) -> None: ...

class CreateDeviceResponse(_message.Message):
    __slots__ = ("device", "created")
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    device: _types_pb2.DeviceInfo
    created: bool
    def __init__(self, device: _Optional[_Union[_types_pb2.DeviceInfo, _Mapping]] = ..., created: _Optional[bool] = ...) -> None: ...

class PushBatchRequest(_message.Message):
    __slots__ = ("batch", "wait_for_step")
    BATCH_FIELD_NUMBER: _ClassVar[int]
    WAIT_FOR_STEP_FIELD_NUMBER: _ClassVar[int]
    batch: _types_pb2.DetectionBatch
    wait_for_step: bool
    def __init__(self, batch: _Optional[_Union[_types_pb2.DetectionBatch, _Mapping]] = ..., wait_for_step: _Optional[bool] = ...) -> None: ...

class PushBatchResponse(_message.Message):
    __slots__ = ("device_id", "seq", "duplicate", "applied", "device_created")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    APPLIED_FIELD_NUMBER: _ClassVar[int]
    DEVICE_CREATED_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    seq: int
    duplicate: bool
    applied: bool
    device_created: bool
    def __init__(self, device_id: _Optional[str] = ..., seq: _Optional[int] = ..., duplicate: _Optional[bool] = ..., applied: _Optional[bool] = ..., device_created: _Optional[bool] = ...) -> None: ...

class StreamBatchesRequest(_message.Message):
    __slots__ = ("batches",)
    BATCHES_FIELD_NUMBER: _ClassVar[int]
    batches: _containers.RepeatedCompositeFieldContainer[_types_pb2.DetectionBatch]
    def __init__(self, batches: _Optional[_Iterable[_Union[_types_pb2.DetectionBatch, _Mapping]]] = ...) -> None: ...

class StreamBatchesResponse(_message.Message):
    __slots__ = ("accepted", "duplicates", "devices_created")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    DUPLICATES_FIELD_NUMBER: _ClassVar[int]
    DEVICES_CREATED_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    duplicates: int
    devices_created: int
    def __init__(self, accepted: _Optional[int] = ..., duplicates: _Optional[int] = ..., devices_created: _Optional[int] = ...) -> None: ...

class GetMapRequest(_message.Message):
    __slots__ = ("device_id", "view")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    VIEW_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    view: _types_pb2.MapView
    def __init__(self, device_id: _Optional[str] = ..., view: _Optional[_Union[_types_pb2.MapView, str]] = ...) -> None: ...

class GetMapResponse(_message.Message):
    __slots__ = ("map",)
    MAP_FIELD_NUMBER: _ClassVar[int]
    map: _types_pb2.DeviceMap
    def __init__(self, map: _Optional[_Union[_types_pb2.DeviceMap, _Mapping]] = ...) -> None: ...

class WatchMapRequest(_message.Message):
    __slots__ = ("device_id", "view")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    VIEW_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    view: _types_pb2.MapView
    def __init__(self, device_id: _Optional[str] = ..., view: _Optional[_Union[_types_pb2.MapView, str]] = ...) -> None: ...

class WatchMapResponse(_message.Message):
    __slots__ = ("map",)
    MAP_FIELD_NUMBER: _ClassVar[int]
    map: _types_pb2.DeviceMap
    def __init__(self, map: _Optional[_Union[_types_pb2.DeviceMap, _Mapping]] = ...) -> None: ...

class ListDevicesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListDevicesResponse(_message.Message):
    __slots__ = ("devices", "stats")
    DEVICES_FIELD_NUMBER: _ClassVar[int]
    STATS_FIELD_NUMBER: _ClassVar[int]
    devices: _containers.RepeatedCompositeFieldContainer[_types_pb2.DeviceInfo]
    stats: _types_pb2.ServiceStats
    def __init__(self, devices: _Optional[_Iterable[_Union[_types_pb2.DeviceInfo, _Mapping]]] = ..., stats: _Optional[_Union[_types_pb2.ServiceStats, _Mapping]] = ...) -> None: ...

class DeleteDeviceRequest(_message.Message):
    __slots__ = ("device_id",)
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    def __init__(self, device_id: _Optional[str] = ...) -> None: ...

class DeleteDeviceResponse(_message.Message):
    __slots__ = ("discarded_batches",)
    DISCARDED_BATCHES_FIELD_NUMBER: _ClassVar[int]
    discarded_batches: int
    def __init__(self, discarded_batches: _Optional[int] = ...) -> None: ...

class GetServiceStatsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetServiceStatsResponse(_message.Message):
    __slots__ = ("stats",)
    STATS_FIELD_NUMBER: _ClassVar[int]
    stats: _types_pb2.ServiceStats
    def __init__(self, stats: _Optional[_Union[_types_pb2.ServiceStats, _Mapping]] = ...) -> None: ...
