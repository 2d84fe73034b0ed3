"""Per-trial facts: what a stage may know about a recording besides its arrays.

These models are the attributes of a trial store's root group (``data_schema/trial.schema.json``).
Parameters of algorithms never live here; they live in each stage's frozen Config.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

STORE_FORMAT = "kinegait-trial"
STORE_VERSION = 1


class Intrinsics(BaseModel):
    """Pinhole + Brown distortion intrinsics of the depth/IR camera (libfreenect2 IrCameraParams).

    Distortion follows OpenCV's ``[k1, k2, p1, p2, k3]`` convention in normalised coordinates.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")
    fx: float = Field(description="focal length, px")
    fy: float = Field(description="focal length, px")
    cx: float = Field(description="principal point column, px")
    cy: float = Field(description="principal point row, px")
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k4: float = Field(0.0, description="rational-model numerator term (Azure Kinect); 0 for Kinect v2")
    k5: float = Field(0.0, description="rational-model numerator term (Azure Kinect); 0 for Kinect v2")
    k6: float = Field(0.0, description="rational-model numerator term (Azure Kinect); 0 for Kinect v2")


#: Factory-like Kinect v2 intrinsics (see shared reference kinect_v2.md, section 1.3).
KINECT_V2_DEFAULT_INTRINSICS = Intrinsics(
    fx=365.456, fy=365.456, cx=254.878, cy=205.395, k1=0.0905474, k2=-0.26819, k3=0.0950862
)


class SceneCalibration(BaseModel):
    """Scene facts measured when the recording was made."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    floor_corners_camera_m: list[list[float]] | None = Field(
        None, description="4x3 corners of the floor square in camera space (X right, Y down, Z forward), m"
    )


#: key of an imported store's ``source`` record: the subject the recording itself gave (or
#: "unknown"), before a manifest row's; not part of the input's identity
OWN_SUBJECT = "own_subject"


def source_identity(source: dict[str, Any] | None) -> dict[str, Any]:
    """What an imported store's ``source`` record says of its input (plugin, version, config, input
    file, fingerprint): the record without :data:`OWN_SUBJECT`."""
    return {k: v for k, v in (source or {}).items() if k != OWN_SUBJECT}


class TrialInfo(BaseModel):
    """Root attributes of a trial store."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    format: str = STORE_FORMAT
    format_version: int = STORE_VERSION
    trial_id: str
    subject_id: str = "unknown"
    sensor: str = "kinect-v2"
    width: int = 512
    height: int = 424
    frame_rate_hz: float = 30.0
    depth_unit_mm: float = 1.0
    mirrored: bool = Field(False, description="True when images are horizontally flipped (libfreenect2)")
    intrinsics: Intrinsics = KINECT_V2_DEFAULT_INTRINSICS
    scene: SceneCalibration = SceneCalibration()
    subject_model: dict[str, Any] = Field(
        default_factory=dict, description="measured subject dimensions (H0, H7, W4..W8, D0, D1, D2, W), m"
    )
    manifest: dict[str, str] = Field(default_factory=dict, description="cohort manifest columns (condition, visit ...)")
    source: dict[str, Any] = Field(default_factory=dict, description="how the raw data were obtained")
