from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Orientation(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ORIENTATION_NONE: _ClassVar[Orientation]
    ORIENTATION_CONSISTENT: _ClassVar[Orientation]
    ORIENTATION_VIEWPOINT: _ClassVar[Orientation]
    ORIENTATION_SENSOR: _ClassVar[Orientation]
ORIENTATION_NONE: Orientation
ORIENTATION_CONSISTENT: Orientation
ORIENTATION_VIEWPOINT: Orientation
ORIENTATION_SENSOR: Orientation

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("points_f32le", "points", "model", "outputs", "orient", "viewpoint", "rotations", "refine", "file", "file_type", "answer_file_type")
    POINTS_F32LE_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    OUTPUTS_FIELD_NUMBER: _ClassVar[int]
    ORIENT_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINT_FIELD_NUMBER: _ClassVar[int]
    ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    REFINE_FIELD_NUMBER: _ClassVar[int]
    FILE_FIELD_NUMBER: _ClassVar[int]
    FILE_TYPE_FIELD_NUMBER: _ClassVar[int]
    ANSWER_FILE_TYPE_FIELD_NUMBER: _ClassVar[int]
    points_f32le: bytes
    points: _containers.RepeatedScalarFieldContainer[float]
    model: str
    outputs: _containers.RepeatedScalarFieldContainer[str]
    orient: Orientation
    viewpoint: Vec3
    rotations: int
    refine: int
    file: bytes
    file_type: str
    answer_file_type: str
    def __init__(self, points_f32le: _Optional[bytes] = ..., points: _Optional[_Iterable[float]] = ..., model: _Optional[str] = ..., outputs: _Optional[_Iterable[str]] = ..., orient: _Optional[_Union[Orientation, str]] = ..., viewpoint: _Optional[_Union[Vec3, _Mapping]] = ..., rotations: _Optional[int] = ..., refine: _Optional[int] = ..., file: _Optional[bytes] = ..., file_type: _Optional[str] = ..., answer_file_type: _Optional[str] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("decode", "tiling", "queue", "inference", "merge", "orient", "total")
    DECODE_FIELD_NUMBER: _ClassVar[int]
    TILING_FIELD_NUMBER: _ClassVar[int]
    QUEUE_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_FIELD_NUMBER: _ClassVar[int]
    MERGE_FIELD_NUMBER: _ClassVar[int]
    ORIENT_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    decode: float
    tiling: float
    queue: float
    inference: float
    merge: float
    orient: float
    total: float
    def __init__(self, decode: _Optional[float] = ..., tiling: _Optional[float] = ..., queue: _Optional[float] = ..., inference: _Optional[float] = ..., merge: _Optional[float] = ..., orient: _Optional[float] = ..., total: _Optional[float] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("model", "points", "patches", "normals", "sharp", "sharp_probability", "timings", "orient_confidence", "file", "file_type")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    PATCHES_FIELD_NUMBER: _ClassVar[int]
    NORMALS_FIELD_NUMBER: _ClassVar[int]
    SHARP_FIELD_NUMBER: _ClassVar[int]
    SHARP_PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ORIENT_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    FILE_FIELD_NUMBER: _ClassVar[int]
    FILE_TYPE_FIELD_NUMBER: _ClassVar[int]
    model: str
    points: int
    patches: int
    normals: _containers.RepeatedScalarFieldContainer[float]
    sharp: _containers.RepeatedScalarFieldContainer[bool]
    sharp_probability: _containers.RepeatedScalarFieldContainer[float]
    timings: Timings
    orient_confidence: _containers.RepeatedScalarFieldContainer[float]
    file: bytes
    file_type: str
    def __init__(self, model: _Optional[str] = ..., points: _Optional[int] = ..., patches: _Optional[int] = ..., normals: _Optional[_Iterable[float]] = ..., sharp: _Optional[_Iterable[bool]] = ..., sharp_probability: _Optional[_Iterable[float]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., orient_confidence: _Optional[_Iterable[float]] = ..., file: _Optional[bytes] = ..., file_type: _Optional[str] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("id", "request", "scan_id", "accumulate")
    ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_FIELD_NUMBER: _ClassVar[int]
    SCAN_ID_FIELD_NUMBER: _ClassVar[int]
    ACCUMULATE_FIELD_NUMBER: _ClassVar[int]
    id: int
    request: PredictRequest
    scan_id: str
    accumulate: bool
    def __init__(self, id: _Optional[int] = ..., request: _Optional[_Union[PredictRequest, _Mapping]] = ..., scan_id: _Optional[str] = ..., accumulate: _Optional[bool] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "kind", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: str
    kind: str
    message: str
    def __init__(self, code: _Optional[str] = ..., kind: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("id", "scan_id", "final", "result", "error", "context_points")
    ID_FIELD_NUMBER: _ClassVar[int]
    SCAN_ID_FIELD_NUMBER: _ClassVar[int]
    FINAL_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_POINTS_FIELD_NUMBER: _ClassVar[int]
    id: int
    scan_id: str
    final: bool
    result: PredictResponse
    error: Error
    context_points: int
    def __init__(self, id: _Optional[int] = ..., scan_id: _Optional[str] = ..., final: _Optional[bool] = ..., result: _Optional[_Union[PredictResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., context_points: _Optional[int] = ...) -> None: ...
