"""Static scene of the simulated gait lab: camera pose, floor, walls, furniture, reflective distractors.

Gait-lab frame: metres, X = walking direction, Y = the subject's left, Z = up, origin on the floor
on the line of progression. The camera stands on the subject's RIGHT at ``distance_m`` from the
line of progression and ``height_m`` above the floor (about hip height), optical axis horizontal
and perpendicular to the walkway (issue 3), so

* camera X = lab +X (the subject walks to the right in the image: ``walking_direction = "+X"``),
* camera Y = lab -Z (down), camera Z = lab +Y (towards the walkway).

The lab -> camera rotation is a signed permutation, so lab axis-aligned boxes stay axis-aligned
in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Rows: camera X, Y, Z axes expressed in the lab frame.
LAB_TO_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class CameraPose:
    """Camera position in the lab frame (m) and the lab -> camera rotation."""

    position_lab_m: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: LAB_TO_CAMERA.copy())

    def to_camera(self, p_lab: np.ndarray) -> np.ndarray:
        """(..., 3) lab points -> camera frame (X right, Y down, Z forward), m."""
        return (np.asarray(p_lab, np.float64) - self.position_lab_m) @ self.rotation.T

    def dir_to_camera(self, v_lab: np.ndarray) -> np.ndarray:
        return np.asarray(v_lab, np.float64) @ self.rotation.T


def camera_pose(center_x_m: float, distance_m: float = 2.75, height_m: float = 0.9) -> CameraPose:
    """Camera at lab (center_x, -distance, height), looking along lab +Y (towards the walkway)."""
    return CameraPose(np.array([center_x_m, -distance_m, height_m]))


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in the lab frame with a diffuse IR albedo (0..1)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    albedo: float
    name: str = ""


@dataclass(frozen=True)
class Scene:
    """Static lab content relative to the camera's lab X (``cx``) and the walkway (y = 0).

    Albedos are relative IR reflectances (assumed: painted wall 0.6, floor 0.3, wood 0.45).
    Distractors are small retro-reflective spheres (screw heads, reflective tape on furniture).
    """

    camera: CameraPose
    wall_y_m: float
    ceiling_z_m: float
    floor_albedo: float
    wall_albedo: float
    ceiling_albedo: float
    boxes: tuple[Box, ...]
    distractors_lab_m: np.ndarray  # (K, 3) centres
    distractor_radius_m: float

    def floor_corners_camera_m(self, half_side_m: float = 1.0) -> list[list[float]]:
        """4 corners of a 2 x 2 m floor square centred on the walkway in front of the camera
        (camera frame; order near-left, near-right, far-right, far-left as seen by the camera)."""
        cx = float(self.camera.position_lab_m[0])
        lab = np.array([[cx - half_side_m, -half_side_m, 0.0], [cx + half_side_m, -half_side_m, 0.0],
                        [cx + half_side_m, half_side_m, 0.0], [cx - half_side_m, half_side_m, 0.0]])
        return self.camera.to_camera(lab).round(6).tolist()


def default_scene(center_x_m: float, distance_m: float = 2.75, height_m: float = 0.9,
                  wall_behind_m: float = 1.6) -> Scene:
    """A small gait lab: back wall ``wall_behind_m`` behind the walkway, a cabinet, a table and a
    chair against it, and four reflective distractors (one at leg height, 0.40 m, on the chair)."""
    cx = center_x_m
    wy = wall_behind_m
    boxes = (
        Box((cx - 2.3, wy - 0.45, 0.0), (cx - 1.5, wy, 1.80), 0.45, "cabinet"),
        Box((cx + 0.8, wy - 0.70, 0.70), (cx + 2.0, wy, 0.75), 0.45, "table top"),
        Box((cx + 0.85, wy - 0.65, 0.0), (cx + 0.92, wy - 0.58, 0.70), 0.45, "table leg"),
        Box((cx + 1.88, wy - 0.65, 0.0), (cx + 1.95, wy - 0.58, 0.70), 0.45, "table leg"),
        Box((cx - 0.70, wy - 0.55, 0.0), (cx - 0.20, wy - 0.05, 0.45), 0.35, "chair"),
    )
    distractors = np.array([
        [cx - 1.10, wy - 0.01, 1.55],   # on the wall
        [cx - 1.90, wy - 0.46, 1.20],   # on the cabinet front
        [cx - 0.45, wy - 0.56, 0.40],   # on the chair front, at leg height
        [cx + 1.40, wy - 0.71, 0.725],  # on the table edge
    ])
    return Scene(camera_pose(cx, distance_m, height_m), wy, 2.7, 0.30, 0.60, 0.70, boxes, distractors, 0.008)
