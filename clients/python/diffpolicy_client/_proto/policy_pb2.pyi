from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_FLOAT64: _ClassVar[DType]
    DTYPE_UINT8: _ClassVar[DType]
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
DTYPE_UINT8: DType

class Tensor(_message.Message):
    __slots__ = ("shape", "dtype", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    data: bytes
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("height", "width", "channels", "data", "jpeg")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    JPEG_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    channels: int
    data: bytes
    jpeg: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., channels: _Optional[int] = ..., data: _Optional[bytes] = ..., jpeg: _Optional[bytes] = ...) -> None: ...

class Value(_message.Message):
    __slots__ = ("tensor", "image")
    TENSOR_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    tensor: Tensor
    image: Image
    def __init__(self, tensor: _Optional[_Union[Tensor, _Mapping]] = ..., image: _Optional[_Union[Image, _Mapping]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("features",)
    class FeaturesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Value
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Value, _Mapping]] = ...) -> None: ...
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    features: _containers.MessageMap[str, Value]
    def __init__(self, features: _Optional[_Mapping[str, Value]] = ...) -> None: ...

class InfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class FeatureInfo(_message.Message):
    __slots__ = ("key", "shape", "dtype")
    KEY_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    key: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: str
    def __init__(self, key: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[str] = ...) -> None: ...

class InfoResponse(_message.Message):
    __slots__ = ("features", "action_shape", "n_obs_steps", "horizon", "n_action_steps", "num_inference_steps", "model_hash", "format", "policy", "temporal_ensemble_coeff", "max_batch", "max_message_bytes", "execution", "delay_steps")
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    ACTION_SHAPE_FIELD_NUMBER: _ClassVar[int]
    N_OBS_STEPS_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    N_ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    NUM_INFERENCE_STEPS_FIELD_NUMBER: _ClassVar[int]
    MODEL_HASH_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    TEMPORAL_ENSEMBLE_COEFF_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    EXECUTION_FIELD_NUMBER: _ClassVar[int]
    DELAY_STEPS_FIELD_NUMBER: _ClassVar[int]
    features: _containers.RepeatedCompositeFieldContainer[FeatureInfo]
    action_shape: _containers.RepeatedScalarFieldContainer[int]
    n_obs_steps: int
    horizon: int
    n_action_steps: int
    num_inference_steps: int
    model_hash: str
    format: str
    policy: str
    temporal_ensemble_coeff: float
    max_batch: int
    max_message_bytes: int
    execution: str
    delay_steps: int
    def __init__(self, features: _Optional[_Iterable[_Union[FeatureInfo, _Mapping]]] = ..., action_shape: _Optional[_Iterable[int]] = ..., n_obs_steps: _Optional[int] = ..., horizon: _Optional[int] = ..., n_action_steps: _Optional[int] = ..., num_inference_steps: _Optional[int] = ..., model_hash: _Optional[str] = ..., format: _Optional[str] = ..., policy: _Optional[str] = ..., temporal_ensemble_coeff: _Optional[float] = ..., max_batch: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., execution: _Optional[str] = ..., delay_steps: _Optional[int] = ...) -> None: ...

class ResetRequest(_message.Message):
    __slots__ = ("session", "execution", "delay_steps")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    EXECUTION_FIELD_NUMBER: _ClassVar[int]
    DELAY_STEPS_FIELD_NUMBER: _ClassVar[int]
    session: str
    execution: str
    delay_steps: int
    def __init__(self, session: _Optional[str] = ..., execution: _Optional[str] = ..., delay_steps: _Optional[int] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("session", "observation", "seed")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    session: str
    observation: Observation
    seed: int
    def __init__(self, session: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., seed: _Optional[int] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("action", "predicted", "batch_size", "compute_us", "requested", "waited_us")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    PREDICTED_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_US_FIELD_NUMBER: _ClassVar[int]
    REQUESTED_FIELD_NUMBER: _ClassVar[int]
    WAITED_US_FIELD_NUMBER: _ClassVar[int]
    action: _containers.RepeatedScalarFieldContainer[float]
    predicted: bool
    batch_size: int
    compute_us: int
    requested: bool
    waited_us: int
    def __init__(self, action: _Optional[_Iterable[float]] = ..., predicted: _Optional[bool] = ..., batch_size: _Optional[int] = ..., compute_us: _Optional[int] = ..., requested: _Optional[bool] = ..., waited_us: _Optional[int] = ...) -> None: ...

class PredictChunkRequest(_message.Message):
    __slots__ = ("window", "seed", "noise")
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    NOISE_FIELD_NUMBER: _ClassVar[int]
    window: _containers.RepeatedCompositeFieldContainer[Observation]
    seed: int
    noise: Tensor
    def __init__(self, window: _Optional[_Iterable[_Union[Observation, _Mapping]]] = ..., seed: _Optional[int] = ..., noise: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class PredictChunkResponse(_message.Message):
    __slots__ = ("actions", "action_pred", "batch_size", "compute_us")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    ACTION_PRED_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_US_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    action_pred: Tensor
    batch_size: int
    compute_us: int
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., action_pred: _Optional[_Union[Tensor, _Mapping]] = ..., batch_size: _Optional[int] = ..., compute_us: _Optional[int] = ...) -> None: ...
