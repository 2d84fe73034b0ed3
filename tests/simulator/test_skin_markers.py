"""Real-capture leg markers are moved onto the simulated body's surface facing the camera (Y only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.mocap_io import MODEL_MARKERS
from kinegait.stages.source.simulator.body import SKIN_MARKER_SEGMENTS, body_primitives, place_markers_on_body
from kinegait.stages.source.simulator.engine import SimParams, prepare
from kinegait.stages.source.simulator.gaitgen import GaitParams, generate_gait

R = 0.0125


def _surface_gap_mm(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    """Distance (mm) of marker centres p (T, 3) from the surface of the capsule a-b, minus the marker radius."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    return (np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - r - R) * 1000


@pytest.fixture(scope="module")
def lab_like() -> tuple[np.ndarray, np.ndarray, object]:
    """A generated body with a gait lab's marker set: thigh markers on 6 cm wands (lateral on the
    right, medial-mirrored on the left), ankle markers 3 cm behind the surface facing the camera,
    toe markers on the foot's midline. Returns (lab markers, skin markers, body)."""
    g = generate_gait(GaitParams(pattern="healthy", n_strides=1), seed=3, marker_radius_m=R)
    skin = g.motion.positions_m
    lab = skin.copy()
    j = {n: MODEL_MARKERS.index(n) for n in MODEL_MARKERS}
    for s in "RL":
        lab[:, j[f"{s}_FEM"], 1] -= 0.06  # wand: floats towards the camera
        lab[:, j[f"{s}_ANK"], 1] += 0.03  # behind the surface facing the camera
        lab[:, j[f"{s}_TOE"], 1] = g.body.joints[f"{s}_toe"][:, 1]  # 2nd metatarsal head: foot midline
    return lab, skin, g.body


def test_placed_markers_sit_on_the_surface_facing_the_camera(lab_like) -> None:
    lab, _, body = lab_like
    out = place_markers_on_body(lab, body, R)
    caps = {n: (a, b, r) for n, a, b, r, _ in body_primitives(body).capsules}
    for s in "RL":
        for key in ("FEM", "ANK", "TOE"):
            m = MODEL_MARKERS.index(f"{s}_{key}")
            seg = SKIN_MARKER_SEGMENTS[key][0]
            a, b, r = caps[f"{s}_{seg}"]
            gap = _surface_gap_mm(out[:, m], a, b, r)
            assert np.abs(gap).max() < 1.0, f"{s}_{key}: {np.abs(gap).max():.2f} mm off the {seg} surface"
            # on the camera's side (the camera is at -Y)
            t = np.clip(np.sum((out[:, m] - a) * (b - a), 1) / np.sum((b - a) ** 2, 1), 0, 1)
            assert (out[:, m, 1] < (a + t[:, None] * (b - a))[:, 1]).all()
            # the lab's sagittal trajectory is kept
            np.testing.assert_array_equal(out[:, m, [0, 2]], lab[:, m, [0, 2]])
    # the lab placement was off the surface: the test is not passing by doing nothing
    m = MODEL_MARKERS.index("R_FEM")
    a, b, r = caps["R_thigh"]
    assert np.median(_surface_gap_mm(lab[:, m], a, b, r)) > 50


def test_markers_without_body_under_them_and_knees_hips_are_kept(lab_like) -> None:
    lab, _, body = lab_like
    out = place_markers_on_body(lab, body, R)
    for n in ("R_HEE", "L_HEE", "R_KNE", "L_KNE", "R_HIP", "L_HIP", "R_SHO", "L_SHO"):
        m = MODEL_MARKERS.index(n)
        np.testing.assert_array_equal(out[:, m], lab[:, m], err_msg=n)  # posterior heel: nothing under it along Y
    # a wand marker held in front of the thigh (no thigh under it along Y) keeps its place
    front = lab.copy()
    m = MODEL_MARKERS.index("R_FEM")
    front[:, m, 0] += 0.15
    np.testing.assert_array_equal(place_markers_on_body(front, body, R)[:, m], front[:, m])
    # gaps stay gaps
    gappy = lab.copy()
    gappy[5:9, MODEL_MARKERS.index("R_TOE")] = np.nan
    assert np.isnan(place_markers_on_body(gappy, body, R)[5:9, MODEL_MARKERS.index("R_TOE")]).all()


@pytest.mark.shared
def test_real_capture_wand_markers_are_put_on_the_thigh(realgait_dir: Path) -> None:
    """gait-pig-nz's thigh wands float ~8 cm off the simulated thigh without the placement."""
    from kinegait.stages.common.mocap_io import load_motion, map_to_model

    f = realgait_dir / "c3dorg" / "s03_gait-pig-nz.npz"
    if not f.exists():
        pytest.skip(f"{f} not found (../shared/data/realgait without the gait-pig-nz trial)")
    prep = prepare(map_to_model(load_motion(f)), SimParams(drop_prob=0.0), 0)
    caps = {n: (a, b, r) for n, a, b, r, _ in prep.prims_cam.capsules}
    a, b, r = caps["R_thigh"]
    gap = _surface_gap_mm(prep.markers_cam[:, MODEL_MARKERS.index("R_FEM")], a, b, r)
    assert np.nanmedian(np.abs(gap)) < 2.0


def test_joint_centre_hip_markers_move_onto_the_trochanter(lab_like) -> None:
    """Simulator 6: a capture's virtual hip joint centres become skin markers lateral of the hip joint."""
    from kinegait.stages.source.simulator.body import trochanter_markers

    lab, _, body = lab_like
    hjc = lab.copy()
    for s in "RL":
        hjc[:, MODEL_MARKERS.index(f"{s}_HIP")] = body.joints[f"{s}_hip"]
    hjc[5, MODEL_MARKERS.index("R_HIP")] = np.nan
    out = trochanter_markers(hjc, body, R)
    sc = body.dims["height_m"] / 1.75
    for s, sign in (("R", -1.0), ("L", 1.0)):
        j = MODEL_MARKERS.index(f"{s}_HIP")
        ok = np.isfinite(hjc[:, j, 0])
        np.testing.assert_array_equal(out[ok][:, j, [0, 2]], hjc[ok][:, j, [0, 2]])  # sagittal trajectory kept
        np.testing.assert_allclose(out[ok, j, 1] - body.joints[f"{s}_hip"][ok, 1], sign * (0.08 * sc + R))
    assert np.isnan(out[5, MODEL_MARKERS.index("R_HIP")]).all()
    others = [j for j, n in enumerate(MODEL_MARKERS) if not n.endswith("_HIP")]
    np.testing.assert_array_equal(out[:, others], hjc[:, others])


def test_opencap_hip_marker_is_seen_by_the_camera(realgait_dir: Path) -> None:
    """OpenCap's hip markers are virtual joint centres: rendered inside the pelvis they were hidden
    in every frame (simulator 5), and no knee angle could be measured from the render."""
    from kinegait.stages.common.mocap_io import load_motion, map_to_model
    from kinegait.stages.source.simulator.engine import render_frames

    f = realgait_dir / "opencap" / "subject4_walking4.npz"
    if not f.exists():
        pytest.skip(f"{f} not found")
    params = SimParams(drop_prob=0.0)
    prep = prepare(map_to_model(load_motion(f)), params, 0)
    for _ in render_frames(prep, params, 0):
        pass
    vis = prep.truth.visibility[:, MODEL_MARKERS.index("R_HIP")]
    assert (vis == 0).mean() > 0.6, np.bincount(vis)


def test_pelvis_midline_bridges_a_missing_hip_marker() -> None:
    """simulator 8: where one hip marker is missing the midline is the other one shifted by half their
    median separation, so the mirrored far leg does not jump half a pelvis width (version 7: the mean
    of the markers present)."""
    from kinegait.stages.source.simulator.body import mirror_far_leg_markers, pelvis_midline_y

    t = np.arange(10, dtype=np.float64)
    hips = np.stack([-0.12 + 0.001 * t, 0.12 + 0.001 * t], axis=1)  # right, left; drifting 1 mm a sample
    truth = hips.mean(axis=1)
    hips[:3, 1] = np.nan  # the left one missing at the start
    hips[8:, 0] = np.nan  # the right one at the end
    np.testing.assert_allclose(pelvis_midline_y(hips), truth, atol=1e-12)
    none = np.full((4, 2), np.nan)
    np.testing.assert_array_equal(pelvis_midline_y(none), np.zeros(4))
    markers = np.zeros((10, len(MODEL_MARKERS), 3))
    markers[:, MODEL_MARKERS.index("R_HIP"), 1], markers[:, MODEL_MARKERS.index("L_HIP"), 1] = hips[:, 0], hips[:, 1]
    knee_y = mirror_far_leg_markers(markers, R)[:, MODEL_MARKERS.index("L_KNE"), 1]
    assert np.abs(np.diff(knee_y)).max() < 0.0011  # follows the drift only
