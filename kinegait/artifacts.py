"""Artifact models: the typed values that travel along a pipeline's edges.

An artifact is a frozen pydantic model whose fields are either numpy arrays (declared as
``Annotated[Any, ArraySpec(dtype, dims, unit)]``, stored as zarr arrays) or JSON-able values
(stored in the product group's attributes). The core defines the *shapes* of the data exchanged between stage kinds; it holds
no algorithm. Arrays handed to a stage are read-only, so a stage cannot mutate its inputs.

Coordinate frames used by the built-in artifact types:

* **pixel**: (u, v) = (column, row) in the 512 x 424 depth/IR image, origin at the top-left
  pixel's centre (OpenCV convention).
* **camera**: metres, X right, Y down, Z forward along the optical axis (OpenCV convention,
  *not* the Kinect SDK's X-left/Y-up), origin at the IR sensor's optical centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, GetCoreSchemaHandler
from pydantic_core import CoreSchema, core_schema

__all__ = [
    "ArraySpec",
    "Artifact",
    "Blobs",
    "DispatchReceipt",
    "Frames",
    "GaitEvent",
    "GaitEvents",
    "GaitResult",
    "Markers",
    "Scene",
    "artifact_types",
]


@dataclass(frozen=True)
class ArraySpec:
    """Declared dtype and dimension names of an array field.

    ``dims[0] == "frame"`` marks a frame-wise array: it is split into frame chunks for
    frame-wise stages and concatenated when stored.
    """

    dtype: str
    dims: tuple[str, ...]
    unit: str = ""
    lazy_ok: bool = False

    @property
    def framewise(self) -> bool:
        return bool(self.dims) and self.dims[0] == "frame"

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> CoreSchema:
        # Used as ``Annotated[Any, ArraySpec(...)]``: coerce to a read-only array of the declared
        # dtype and rank on validation; serialise as its dtype and shape (the data go to zarr).
        return core_schema.no_info_before_validator_function(
            _coerce(self), handler(source),
            serialization=core_schema.plain_serializer_function_ser_schema(
                _serialize_array(self), return_schema=core_schema.dict_schema()))


def _is_lazy(value: Any) -> bool:
    # zarr arrays (and our slicing views) are accepted as lazy values for big frame stacks.
    return hasattr(value, "shape") and hasattr(value, "dtype") and not isinstance(value, np.ndarray)


def _coerce(spec: ArraySpec):
    def convert(value: Any) -> Any:
        if spec.lazy_ok and _is_lazy(value):
            if str(value.dtype) != spec.dtype:
                raise ValueError(f"expected dtype {spec.dtype}, got {value.dtype}")
            if len(value.shape) != len(spec.dims):
                raise ValueError(f"expected {len(spec.dims)} dims {spec.dims}, got shape {value.shape}")
            return value
        arr = np.asarray(value)
        if arr.dtype != np.dtype(spec.dtype):
            if arr.size and not np.can_cast(arr.dtype, spec.dtype, casting="same_kind"):
                raise ValueError(f"expected dtype {spec.dtype}, got {arr.dtype}")
            arr = arr.astype(spec.dtype)
        if arr.ndim != len(spec.dims):
            raise ValueError(f"expected {len(spec.dims)} dims {spec.dims}, got shape {arr.shape}")
        if arr.flags.writeable:
            # A private read-only view: the producer keeps its buffer, consumers cannot write.
            arr = arr.view()
            arr.flags.writeable = False
        return arr

    return convert


def _serialize_array(spec: ArraySpec) -> Any:
    return lambda a: {"dtype": spec.dtype, "shape": list(a.shape)}


class Artifact(BaseModel):
    """Base class of all artifact models (frozen; arrays read-only)."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    #: Short type name used in pipeline validation messages and JSON Schemas.
    type_name: ClassVar[str] = "artifact"

    @classmethod
    def array_specs(cls) -> dict[str, ArraySpec]:
        out: dict[str, ArraySpec] = {}
        for name, info in cls.model_fields.items():
            for meta in info.metadata:
                if isinstance(meta, ArraySpec):
                    out[name] = meta
        return out

    @classmethod
    def is_framewise(cls) -> bool:
        """True when the artifact has frame-wise arrays (it can be split into frame chunks)."""
        return any(s.framewise for s in cls.array_specs().values())

    @classmethod
    def attr_fields(cls) -> list[str]:
        specs = cls.array_specs()
        return [n for n in cls.model_fields if n not in specs]

    def n_frames(self) -> int | None:
        for name, spec in self.array_specs().items():
            if spec.framewise:
                return int(getattr(self, name).shape[0])
        return None

    def replace(self, **changes: Any) -> Self:
        """A new, validated artifact with some fields changed (``model_copy`` skips validation)."""
        values = {name: getattr(self, name) for name in type(self).model_fields}
        values.update(changes)
        return type(self)(**values)

    def attrs_json(self) -> dict[str, Any]:
        """The non-array fields, JSON-ready."""
        return self.model_dump(mode="json", include=set(self.attr_fields()))


# --------------------------------------------------------------------------------------------
# Built-in artifact types. They describe data, never how it is computed.


class Frames(Artifact):
    """Synchronised IR and depth frames of one trial (pixel frame, 424 rows x 512 columns)."""

    type_name: ClassVar[str] = "frames"
    ir: Annotated[Any, ArraySpec("uint16", ("frame", "y", "x"), "counts", lazy_ok=True)] = Field(
        description="active IR intensity, 0..65535 counts; 65535 = saturated"
    )
    depth: Annotated[Any, ArraySpec("uint16", ("frame", "y", "x"), "mm", lazy_ok=True)] = Field(
        description="depth (Z, not radial distance) in mm; 0 = invalid"
    )
    timestamp_us: Annotated[Any, ArraySpec("int64", ("frame",), "us")] = Field(
        description="device-clock timestamp of each frame, microseconds"
    )


class Scene(Artifact):
    """The walkway region of interest (trapezoidal cylinder) in camera space."""

    type_name: ClassVar[str] = "scene"
    floor_corners_m: Annotated[Any, ArraySpec("float64", ("corner", "xyz"), "m")] = Field(
        description="the floor square's 4 corners in camera space, metres"
    )
    floor_normal: list[float] = Field(description="unit normal of the floor plane, pointing up (camera frame)")
    floor_offset_m: float = Field(description="plane offset d in n.p + d = 0, metres")
    params: dict[str, Any] = Field(default_factory=dict, description="model-specific parameters (L_m, bounds ...)")


class Blobs(Artifact):
    """Marker candidates per frame, padded to ``max_blobs`` with NaN (pixel frame)."""

    type_name: ClassVar[str] = "blobs"
    centroid_px: Annotated[Any, ArraySpec("float32", ("frame", "blob", "uv"), "px")] = Field(
        description="sub-pixel centroid (u, v); NaN = no blob in this slot"
    )
    radius_px: Annotated[Any, ArraySpec("float32", ("frame", "blob"), "px")] = Field(description="equivalent radius")
    score: Annotated[Any, ArraySpec("float32", ("frame", "blob"))] = Field(description="detector confidence 0..1")
    n_contours: Annotated[Any, ArraySpec("int16", ("frame", "blob"))] = Field(description="concentric contours; 0 = n/a")
    threshold: Annotated[Any, ArraySpec("float32", ("frame",), "counts")] = Field(description="IR threshold used per frame")


class Markers(Artifact):
    """Labelled marker trajectories of one trial.

    ``position_m`` is in the frame named by ``frame`` (``camera`` for image pipelines,
    ``lab`` for motion capture); ``vertical_axis`` and ``progression_axis`` say which signed
    axis points up and in the walking direction (e.g. ``"-Y"``, ``"+X"``).
    """

    type_name: ClassVar[str] = "markers"
    labels: list[str] = Field(description="marker names, in array order")
    time_s: Annotated[Any, ArraySpec("float64", ("frame",), "s")] = Field(description="time since the first frame, s")
    position_m: Annotated[Any, ArraySpec("float64", ("frame", "marker", "xyz"), "m")] = Field(description="NaN = not found")
    centroid_px: Annotated[Any, ArraySpec("float32", ("frame", "marker", "uv"), "px")] = Field(description="NaN = not found / n.a.")
    confidence: Annotated[Any, ArraySpec("float32", ("frame", "marker"))] = Field(description="0..1; 0 where not found")
    filled: Annotated[Any, ArraySpec("bool", ("frame", "marker"))] = Field(description="True where a gap was filled")
    valid: Annotated[Any, ArraySpec("bool", ("frame",))] = Field(description="per-frame validity mask")
    frame: Literal["camera", "lab"] = "camera"
    vertical_axis: str = Field("-Y", description="signed axis pointing up, e.g. '-Y' (camera) or '+Z'")
    progression_axis: str = Field("+X", description="signed axis of walking direction")
    gaps: list[dict[str, Any]] = Field(default_factory=list, description="unfilled gaps: marker, start_s, end_s")


class GaitEvent(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    side: Literal["L", "R"]
    kind: Literal["heel_strike", "toe_off"]
    time_s: float = Field(description="seconds from the recording's first frame")


class GaitEvents(Artifact):
    """Heel strikes and toe offs, sorted by time."""

    type_name: ClassVar[str] = "events"
    events: list[GaitEvent] = Field(default_factory=list)
    method: str = ""


class GaitResult(Artifact):
    """Clinical gait measures of one trial (the content of ``gait.json``, see data_schema)."""

    type_name: ClassVar[str] = "gait"
    report: dict[str, Any] = Field(description="gait report document (gait_report.schema.json)")
    cycle_knee_deg: Annotated[Any, ArraySpec("float64", ("side", "stride", "cycle_pct"), "deg")] = Field(
        description="knee angle normalised to 0..100 % of each stride (101 samples), NaN padded"
    )


class DispatchReceipt(Artifact):
    """What a dispatcher did: where it put the results."""

    type_name: ClassVar[str] = "receipt"
    destination: str
    items: list[dict[str, Any]] = Field(default_factory=list, description="file or upload records")
    queued: int = 0


def artifact_types() -> dict[str, type[Artifact]]:
    """All artifact classes by ``type_name`` (subclasses defined anywhere are included)."""
    out: dict[str, type[Artifact]] = {}
    stack = list(Artifact.__subclasses__())
    while stack:
        cls = stack.pop()
        out.setdefault(cls.type_name, cls)
        stack.extend(cls.__subclasses__())
    return out
