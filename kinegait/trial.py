"""Per-trial facts: what a stage may know about a recording besides its arrays.

These models are the attributes of a trial store's root group (``data_schema/trial.schema.json``).
Parameters of algorithms never live here; they live in each stage's frozen Config.
"""

from __future__ import annotations

import math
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


#: Largest plausible floor-corner coordinate, m: a Kinect sees 0.5-8 m (millimetres given for metres read 1750).
MAX_FLOOR_COORD_M = 20.0
#: Smallest plausible floor square, m^2 (four corners at one point or on one line span none).
MIN_FLOOR_AREA_M2 = 0.01


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _triangle_area(a: Any, b: Any, c: Any) -> float:
    u = [b[i] - a[i] for i in range(3)]
    v = [c[i] - a[i] for i in range(3)]
    cross = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
    return 0.5 * math.sqrt(sum(x * x for x in cross))


#: Depth units a 16-bit depth sensor's counts can have, mm per count (Kinect v2 and Azure Kinect: 1).
DEPTH_UNIT_RANGE_MM = (0.01, 100.0)


def fact_problems(*, frame_rate_hz: float, depth_unit_mm: float, width: int, height: int,
                  intrinsics: Intrinsics | None, floor_corners_camera_m: Any) -> list[tuple[str, str]]:
    """``(key, what is wrong)`` for each trial fact no stage can use: a rate, depth unit or size not
    finite and positive, a focal length not finite and positive (px), a principal point or
    distortion term not finite, floor corners that are not 4 finite (x, y, z) points in metres
    spanning a floor square. Stages divide by and project with these; such values gave overflow
    errors or undistortion failures stages later, or a silent run with wrong figures."""
    out: list[tuple[str, str]] = []
    for key, v, unit in (("frame_rate_hz", frame_rate_hz, "Hz"), ("depth_unit_mm", depth_unit_mm, "mm per count"),
                         ("width", width, "px"), ("height", height, "px")):
        if not (_finite(v) and v > 0):
            out.append((key, f"{v!r}, expected a positive number ({unit})"))
    lo, hi = DEPTH_UNIT_RANGE_MM
    if _finite(depth_unit_mm) and depth_unit_mm > 0 and not lo <= depth_unit_mm <= hi:
        # 16-bit counts of 0.001 mm end at 65 mm: every depth would lie before the sensor's range
        out.append(("depth_unit_mm", f"{depth_unit_mm!r} mm per count, expected {lo:g}-{hi:g} (Kinect: 1; a unit "
                                     "in metres or micrometres?)"))
    if intrinsics is not None:
        for key in ("fx", "fy"):
            v = getattr(intrinsics, key)
            if not (_finite(v) and v > 0):
                out.append((f"intrinsics.{key}", f"{v!r}, expected a positive focal length in px"))
        for key in ("cx", "cy", "k1", "k2", "k3", "p1", "p2", "k4", "k5", "k6"):
            v = getattr(intrinsics, key)
            if not _finite(v):
                out.append((f"intrinsics.{key}", f"{v!r}, expected a finite number"))
    if floor_corners_camera_m is not None:
        c = floor_corners_camera_m
        rows = c if isinstance(c, list | tuple) else None
        ok = rows is not None and len(rows) == 4 and all(isinstance(r, list | tuple) and len(r) == 3 for r in rows)
        key = "scene.floor_corners_camera_m"
        if not ok or rows is None:
            out.append((key, f"{c!r}, expected 4 corners of 3 coordinates (x, y, z) in m"))
        elif not all(_finite(v) for r in rows for v in r):
            out.append((key, f"{c!r}, expected finite coordinates in m"))
        elif max(abs(v) for r in rows for v in r) > MAX_FLOOR_COORD_M:
            out.append((key, f"{c!r}: a coordinate beyond {MAX_FLOOR_COORD_M:g} m (millimetres given for metres?)"))
        else:
            area = max(_triangle_area(rows[i], rows[j], rows[k]) for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)))
            if area < MIN_FLOOR_AREA_M2 / 2:
                # any order of the corners: the stages fit a plane through them
                out.append((key, f"{c!r}: the corners lie on one point or line, expected the corners of a floor square"))
    return out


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


def trial_fact_problems(info: TrialInfo) -> list[tuple[str, str]]:
    """:func:`fact_problems` of a trial store's facts (keys as there; the floor corners under ``scene.``)."""
    return fact_problems(frame_rate_hz=info.frame_rate_hz, depth_unit_mm=info.depth_unit_mm, width=info.width,
                         height=info.height, intrinsics=info.intrinsics,
                         floor_corners_camera_m=info.scene.floor_corners_camera_m)
