import datetime

from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ReflectorJacobian(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REFLECTOR_JACOBIAN_UNSPECIFIED: _ClassVar[ReflectorJacobian]
    REFLECTOR_JACOBIAN_EXACT: _ClassVar[ReflectorJacobian]
    REFLECTOR_JACOBIAN_PAPER: _ClassVar[ReflectorJacobian]

class LandmarkType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LANDMARK_TYPE_UNSPECIFIED: _ClassVar[LandmarkType]
    LANDMARK_TYPE_SCATTERER: _ClassVar[LandmarkType]
    LANDMARK_TYPE_REFLECTOR: _ClassVar[LandmarkType]

class MapView(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MAP_VIEW_UNSPECIFIED: _ClassVar[MapView]
    MAP_VIEW_ONLINE: _ClassVar[MapView]
    MAP_VIEW_FULL: _ClassVar[MapView]
REFLECTOR_JACOBIAN_UNSPECIFIED: ReflectorJacobian
REFLECTOR_JACOBIAN_EXACT: ReflectorJacobian
REFLECTOR_JACOBIAN_PAPER: ReflectorJacobian
LANDMARK_TYPE_UNSPECIFIED: LandmarkType
LANDMARK_TYPE_SCATTERER: LandmarkType
LANDMARK_TYPE_REFLECTOR: LandmarkType
MAP_VIEW_UNSPECIFIED: MapView
MAP_VIEW_ONLINE: MapView
MAP_VIEW_FULL: MapView

class Point2(_message.Message):
    __slots__ = ("x_m", "y_m")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    x_m: float
    y_m: float
    def __init__(self, x_m: _Optional[float] = ..., y_m: _Optional[float] = ...) -> None: ...

class Matrix2(_message.Message):
    __slots__ = ("m00", "m01", "m10", "m11")
    M00_FIELD_NUMBER: _ClassVar[int]
    M01_FIELD_NUMBER: _ClassVar[int]
    M10_FIELD_NUMBER: _ClassVar[int]
    M11_FIELD_NUMBER: _ClassVar[int]
    m00: float
    m01: float
    m10: float
    m11: float
    def __init__(self, m00: _Optional[float] = ..., m01: _Optional[float] = ..., m10: _Optional[float] = ..., m11: _Optional[float] = ...) -> None: ...

class Detection(_message.Message):
    __slots__ = ("range_m", "azimuth_rad", "covariance")
    RANGE_M_FIELD_NUMBER: _ClassVar[int]
    AZIMUTH_RAD_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_FIELD_NUMBER: _ClassVar[int]
    range_m: float
    azimuth_rad: float
    covariance: Matrix2
    def __init__(self, range_m: _Optional[float] = ..., azimuth_rad: _Optional[float] = ..., covariance: _Optional[_Union[Matrix2, _Mapping]] = ...) -> None: ...

class UePose(_message.Message):
    __slots__ = ("position",)
    POSITION_FIELD_NUMBER: _ClassVar[int]
    position: Point2
    def __init__(self, position: _Optional[_Union[Point2, _Mapping]] = ...) -> None: ...

class DetectionBatch(_message.Message):
    __slots__ = ("device_id", "seq", "timestamp", "ue_pose", "detections")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    UE_POSE_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    seq: int
    timestamp: _timestamp_pb2.Timestamp
    ue_pose: UePose
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    def __init__(self, device_id: _Optional[str] = ..., seq: _Optional[int] = ..., timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., ue_pose: _Optional[_Union[UePose, _Mapping]] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ...) -> None: ...

class FilterConfig(_message.Message):
    __slots__ = ("measurement_cov", "clutter_intensity", "detection_probability", "survival_probability", "birth_weight", "prune_threshold", "merge_threshold", "max_components", "gate_threshold", "extraction_threshold", "min_track_samples", "reflector_jacobian", "scatterer_weight_ratio")
    MEASUREMENT_COV_FIELD_NUMBER: _ClassVar[int]
    CLUTTER_INTENSITY_FIELD_NUMBER: _ClassVar[int]
    DETECTION_PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    SURVIVAL_PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    BIRTH_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    PRUNE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    MERGE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    MAX_COMPONENTS_FIELD_NUMBER: _ClassVar[int]
    GATE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    EXTRACTION_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    MIN_TRACK_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    REFLECTOR_JACOBIAN_FIELD_NUMBER: _ClassVar[int]
    SCATTERER_WEIGHT_RATIO_FIELD_NUMBER: _ClassVar[int]
    measurement_cov: Matrix2
    clutter_intensity: float
    detection_probability: float
    survival_probability: float
    birth_weight: float
    prune_threshold: float
    merge_threshold: float
    max_components: int
    gate_threshold: float
    extraction_threshold: float
    min_track_samples: int
    reflector_jacobian: ReflectorJacobian
    scatterer_weight_ratio: float
    def __init__(self, measurement_cov: _Optional[_Union[Matrix2, _Mapping]] = ..., clutter_intensity: _Optional[float] = ..., detection_probability: _Optional[float] = ..., survival_probability: _Optional[float] = ..., birth_weight: _Optional[float] = ..., prune_threshold: _Optional[float] = ..., merge_threshold: _Optional[float] = ..., max_components: _Optional[int] = ..., gate_threshold: _Optional[float] = ..., extraction_threshold: _Optional[float] = ..., min_track_samples: _Optional[int] = ..., reflector_jacobian: _Optional[_Union[ReflectorJacobian, str]] = ..., scatterer_weight_ratio: _Optional[float] = ...) -> None: ...

class Landmark(_message.Message):
    __slots__ = ("type", "position", "covariance", "weight", "birth_id")
    TYPE_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    BIRTH_ID_FIELD_NUMBER: _ClassVar[int]
    type: LandmarkType
    position: Point2
    covariance: Matrix2
    weight: float
    birth_id: int
    def __init__(self, type: _Optional[_Union[LandmarkType, str]] = ..., position: _Optional[_Union[Point2, _Mapping]] = ..., covariance: _Optional[_Union[Matrix2, _Mapping]] = ..., weight: _Optional[float] = ..., birth_id: _Optional[int] = ...) -> None: ...

class Wall(_message.Message):
    __slots__ = ("start", "end", "birth_id", "mean_weight", "first_step", "last_step", "samples")
    START_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    BIRTH_ID_FIELD_NUMBER: _ClassVar[int]
    MEAN_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    LAST_STEP_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    start: Point2
    end: Point2
    birth_id: int
    mean_weight: float
    first_step: int
    last_step: int
    samples: int
    def __init__(self, start: _Optional[_Union[Point2, _Mapping]] = ..., end: _Optional[_Union[Point2, _Mapping]] = ..., birth_id: _Optional[int] = ..., mean_weight: _Optional[float] = ..., first_step: _Optional[int] = ..., last_step: _Optional[int] = ..., samples: _Optional[int] = ...) -> None: ...

class Scatterer(_message.Message):
    __slots__ = ("position", "birth_id", "mean_weight", "first_step", "last_step", "samples")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    BIRTH_ID_FIELD_NUMBER: _ClassVar[int]
    MEAN_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    LAST_STEP_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    position: Point2
    birth_id: int
    mean_weight: float
    first_step: int
    last_step: int
    samples: int
    def __init__(self, position: _Optional[_Union[Point2, _Mapping]] = ..., birth_id: _Optional[int] = ..., mean_weight: _Optional[float] = ..., first_step: _Optional[int] = ..., last_step: _Optional[int] = ..., samples: _Optional[int] = ...) -> None: ...

class DeviceMap(_message.Message):
    __slots__ = ("device_id", "steps", "last_seq", "last_batch_time", "updated_time", "ue_pose", "landmarks", "walls", "scatterers", "view", "history_steps")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    LAST_BATCH_TIME_FIELD_NUMBER: _ClassVar[int]
    UPDATED_TIME_FIELD_NUMBER: _ClassVar[int]
    UE_POSE_FIELD_NUMBER: _ClassVar[int]
    LANDMARKS_FIELD_NUMBER: _ClassVar[int]
    WALLS_FIELD_NUMBER: _ClassVar[int]
    SCATTERERS_FIELD_NUMBER: _ClassVar[int]
    VIEW_FIELD_NUMBER: _ClassVar[int]
    HISTORY_STEPS_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    steps: int
    last_seq: int
    last_batch_time: _timestamp_pb2.Timestamp
    updated_time: _timestamp_pb2.Timestamp
    ue_pose: UePose
    landmarks: _containers.RepeatedCompositeFieldContainer[Landmark]
    walls: _containers.RepeatedCompositeFieldContainer[Wall]
    scatterers: _containers.RepeatedCompositeFieldContainer[Scatterer]
    view: MapView
    history_steps: int
    def __init__(self, device_id: _Optional[str] = ..., steps: _Optional[int] = ..., last_seq: _Optional[int] = ..., last_batch_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., updated_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., ue_pose: _Optional[_Union[UePose, _Mapping]] = ..., landmarks: _Optional[_Iterable[_Union[Landmark, _Mapping]]] = ..., walls: _Optional[_Iterable[_Union[Wall, _Mapping]]] = ..., scatterers: _Optional[_Iterable[_Union[Scatterer, _Mapping]]] = ..., view: _Optional[_Union[MapView, str]] = ..., history_steps: _Optional[int] = ...) -> None: ...

class DeviceInfo(_message.Message):
    __slots__ = ("device_id", "config", "steps", "last_accepted_seq", "pending_batches", "duplicate_batches", "rejected_batches", "auto_created", "create_time")
    DEVICE_ID_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    LAST_ACCEPTED_SEQ_FIELD_NUMBER: _ClassVar[int]
    PENDING_BATCHES_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_BATCHES_FIELD_NUMBER: _ClassVar[int]
    REJECTED_BATCHES_FIELD_NUMBER: _ClassVar[int]
    AUTO_CREATED_FIELD_NUMBER: _ClassVar[int]
    CREATE_TIME_FIELD_NUMBER: _ClassVar[int]
    device_id: str
    config: FilterConfig
    steps: int
    last_accepted_seq: int
    pending_batches: int
    duplicate_batches: int
    rejected_batches: int
    auto_created: bool
    create_time: _timestamp_pb2.Timestamp
    def __init__(self, device_id: _Optional[str] = ..., config: _Optional[_Union[FilterConfig, _Mapping]] = ..., steps: _Optional[int] = ..., last_accepted_seq: _Optional[int] = ..., pending_batches: _Optional[int] = ..., duplicate_batches: _Optional[int] = ..., rejected_batches: _Optional[int] = ..., auto_created: _Optional[bool] = ..., create_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ...) -> None: ...

class ServiceStats(_message.Message):
    __slots__ = ("devices", "batches_accepted", "batches_applied", "batches_duplicate", "grpc_rejected", "zenoh_samples_received", "zenoh_samples_dropped", "zenoh_dropped_by_reason", "stepper_calls", "pending_batches", "backend", "zenoh_maps_published", "backpressure_seconds")
    class ZenohDroppedByReasonEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    DEVICES_FIELD_NUMBER: _ClassVar[int]
    BATCHES_ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    BATCHES_APPLIED_FIELD_NUMBER: _ClassVar[int]
    BATCHES_DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    GRPC_REJECTED_FIELD_NUMBER: _ClassVar[int]
    ZENOH_SAMPLES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    ZENOH_SAMPLES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    ZENOH_DROPPED_BY_REASON_FIELD_NUMBER: _ClassVar[int]
    STEPPER_CALLS_FIELD_NUMBER: _ClassVar[int]
    PENDING_BATCHES_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    ZENOH_MAPS_PUBLISHED_FIELD_NUMBER: _ClassVar[int]
    BACKPRESSURE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    devices: int
    batches_accepted: int
    batches_applied: int
    batches_duplicate: int
    grpc_rejected: int
    zenoh_samples_received: int
    zenoh_samples_dropped: int
    zenoh_dropped_by_reason: _containers.ScalarMap[str, int]
    stepper_calls: int
    pending_batches: int
    backend: str
    zenoh_maps_published: int
    backpressure_seconds: float
    def __init__(self, devices: _Optional[int] = ..., batches_accepted: _Optional[int] = ..., batches_applied: _Optional[int] = ..., batches_duplicate: _Optional[int] = ..., grpc_rejected: _Optional[int] = ..., zenoh_samples_received: _Optional[int] = ..., zenoh_samples_dropped: _Optional[int] = ..., zenoh_dropped_by_reason: _Optional[_Mapping[str, int]] = ..., stepper_calls: _Optional[int] = ..., pending_batches: _Optional[int] = ..., backend: _Optional[str] = ..., zenoh_maps_published: _Optional[int] = ..., backpressure_seconds: _Optional[float] = ...) -> None: ...
