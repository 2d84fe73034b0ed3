"""Writers for the report folder: atomic files, C3D (ezc3d) and TRC trajectories, CSV tables.

Every writer writes under a temporary name beside the target and moves it into place with
``os.replace``, so a reader never sees a half-written file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")


def write_atomic(path: Path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` atomically (temp name + os.replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    try:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def json_text(obj: dict[str, Any]) -> str:
    """``obj`` as JSON a person can read: a line per top-level key, and per item or key of a
    top-level list or dict; everything below that on its line.

    Each line is written by json's C encoder; ``json.dumps(indent=...)`` uses the pure-Python
    one, about five times slower (a trial's gait.json took ~10 ms).
    """
    def block(v: Any) -> str:
        if isinstance(v, list) and v:
            return "[\n" + ",\n".join("  " + json.dumps(x) for x in v) + "\n ]"
        if isinstance(v, dict) and v:
            return "{\n" + ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(x)}" for k, x in v.items()) + "\n }"
        return json.dumps(v)

    return "{\n" + ",\n".join(f" {json.dumps(str(k))}: {block(v)}" for k, v in obj.items()) + "\n}\n"


def csv_text(rows: Iterable[dict[str, Any]], columns: list[str] | None = None) -> str:
    rows = list(rows)
    cols = columns or sorted({k for r in rows for k in r})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    return buf.getvalue()


def grid_samples(time_s: np.ndarray, position_m: np.ndarray, rate_hz: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """Samples placed on the uniform frame grid of their real times: ``(grid, frame_time_s, rate)``.

    ``grid`` is (frames, markers, 3) NaN where no sample fell (a frame dropped by the camera) or
    the sample is missing; ``frame_time_s`` = ``time_s[0] + k / rate`` (s). Each sample goes to
    frame ``round((t - t0) * rate)`` (:func:`~kinegait.stages.common.mocap_io.grid_frames`,
    which refines a nominal rate too far off to keep every sample within 0.3 frame of its grid
    point); where two samples fall in one frame (times jittered by more than half a frame) the one
    nearer the frame's time is kept. ``rate_hz`` defaults to ``1 / median(diff(time_s))``.
    The C3D and the TRC export share this grid, so both have the same frames.
    """
    from kinegait.stages.common.mocap_io import grid_frames

    pos = np.asarray(position_m, dtype=np.float64)
    t = np.asarray(time_s, dtype=np.float64)
    if rate_hz is None:
        rate_hz = float(1.0 / np.median(np.diff(t))) if t.size > 1 else 100.0
    t0 = float(t[0]) if t.size else 0.0
    frame, rate = grid_frames(t, float(rate_hz))
    frame = frame - (int(frame.min()) if frame.size else 0)
    n_frames = int(frame.max()) + 1 if frame.size else 0
    # per frame the sample nearest its grid time (a stable sort keeps file order among ties)
    err = np.abs((t - t0) * rate - frame)
    order = np.lexsort((err, frame))
    first = np.ones(order.size, bool)
    first[1:] = frame[order][1:] != frame[order][:-1]
    take = order[first]
    grid = np.full((n_frames, *pos.shape[1:]), np.nan)
    grid[frame[take]] = pos[take]
    return grid, t0 + np.arange(n_frames) / rate, float(rate)


def _axis_vector(axis: str) -> np.ndarray:
    from kinegait.stages.common.sagittal import parse_axis

    i, sign = parse_axis(axis)
    v = np.zeros(3)
    v[i] = sign
    return v


def to_walking_z_up_frame(position_m: np.ndarray, vertical_axis: str, progression_axis: str) -> np.ndarray:
    """Positions rotated to the gait-lab C3D convention: X walking direction, Z up, Y = Z x X
    (to the subject's left); metres, same origin (the camera for image pipelines, else the lab's)."""
    ex, ez = _axis_vector(progression_axis), _axis_vector(vertical_axis)
    rot = np.stack([ex, np.cross(ez, ex), ez])
    return np.asarray(position_m) @ rot.T


def write_c3d(path: Path, labels: list[str], time_s: np.ndarray, position_m: np.ndarray,
              events: list[dict[str, Any]], rate_hz: float | None = None, *,
              x_screen: str = "+X", y_screen: str = "+Z") -> Path:
    """C3D file (ezc3d) of trajectories in millimetres with EVENT Foot Strike / Foot Off parameters.

    ``position_m`` should be in the C3D convention (:func:`to_walking_z_up_frame`: X walking
    direction, Z up); ``x_screen`` / ``y_screen`` go into POINT:X_SCREEN / POINT:Y_SCREEN, the
    axes Mokka or Nexus draw horizontally and upwards: the mocap reader takes its vertical axis
    from POINT:Y_SCREEN. (Report-folder version 4 wrote the camera frame, Y down, without these
    parameters; the reader guessed +Y up from the data and read the knee angle upside down.)

    C3D frames are uniformly spaced: samples are placed on the frame grid of their real times
    (:func:`grid_samples`). Frames with no sample (dropped by the camera) and missing samples are
    invalid points: coordinates 0 and residual -1, the C3D convention ezc3d reads back as NaN.
    Writing the samples one after the other at the mean rate put every sample after a dropped
    frame a frame early against the EVENT times (events shifted by up to 65 ms on read-back
    with 2 dropped frames). Event contexts are ``Left`` / ``Right``, times in seconds from the
    first frame (``time_s[0]``).
    """
    import ezc3d

    t = np.asarray(time_s, dtype=np.float64)
    t0 = float(t[0]) if t.size else 0.0
    grid, _times, rate_hz = grid_samples(t, position_m, rate_hz)
    n_frames, n_markers = grid.shape[0], grid.shape[1]
    seen = np.all(np.isfinite(grid), axis=2)  # (frames, markers)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate_hz)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c.add_parameter("POINT", "X_SCREEN", [x_screen])
    c.add_parameter("POINT", "Y_SCREEN", [y_screen])
    pts = np.ones((4, n_markers, n_frames))
    pts[:3] = np.transpose(np.where(seen[..., None], grid, 0.0), (2, 1, 0)) * 1000.0
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": np.where(seen.T, 0.0, -1.0)[None]}
    if events:
        names = {"heel_strike": "Foot Strike", "toe_off": "Foot Off"}
        ctx = {"L": "Left", "R": "Right"}
        times = np.zeros((2, len(events)))
        times[1] = [float(e["time_s"]) - t0 for e in events]
        c.add_parameter("EVENT", "USED", [len(events)])
        c.add_parameter("EVENT", "LABELS", [names[e["kind"]] for e in events])
        c.add_parameter("EVENT", "CONTEXTS", [ctx[e["side"]] for e in events])
        c.add_parameter("EVENT", "TIMES", times)
        c.add_parameter("EVENT", "ICON_IDS", [1 if e["kind"] == "heel_strike" else 2 for e in events])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path).with_suffix(".c3d")
    try:
        c.write(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def to_opensim_frame(position_m: np.ndarray, vertical_axis: str, progression_axis: str) -> np.ndarray:
    """Positions rotated to OpenSim's convention: X walking direction, Y up, Z = X x Y (metres)."""
    ex, ey = _axis_vector(progression_axis), _axis_vector(vertical_axis)
    rot = np.stack([ex, ey, np.cross(ex, ey)])
    return np.asarray(position_m) @ rot.T


def trc_text(labels: list[str], time_s: np.ndarray, position_m: np.ndarray, rate_hz: float, name: str) -> str:
    """OpenSim TRC text (millimetres, tab separated, each value followed by a tab as OpenSim writes
    it); missing samples are empty fields.

    Rows are written as given, numbered from 1. The report folder gives the frame grid of
    :func:`grid_samples` (the C3D's frames): a frame the camera dropped is a row of empty
    fields at its grid time, which OpenSim's TRC reader takes as missing markers (NaN), so the
    TRC and the C3D have the same NumFrames and frame times (report-folder 4 skipped dropped
    frames: NumFrames 108 against the C3D's 110 at 30 Hz).
    """
    pos = np.asarray(position_m) * 1000.0
    n, m = pos.shape[0], pos.shape[1]
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{rate_hz:g}\t{rate_hz:g}\t{n}\t{m}\tmm\t{rate_hz:g}\t1\t{n}",
             "Frame#\tTime\t" + "\t\t\t".join(labels) + "\t\t",
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(m))]
    # one %-format per row (not per value): NaN stands for every missing sample and prints as
    # "nan", which becomes the empty field. Every value is followed by a tab, as OpenSim's own
    # writer has it: its reader (TRCFileAdapter) counts a row's cells as the text before each tab
    # plus a last cell only when that is not empty, so a row whose last marker was missing had one
    # cell too few and OpenSim refused the file ("RowLengthMismatch") at the first such row
    rows = np.where(np.isfinite(pos), pos, np.nan).reshape(n, 3 * m)
    fmt = "%d\t%.5f\t" + "".join(["%.3f\t"] * (3 * m))
    t = np.asarray(time_s, dtype=np.float64)
    body = "\n".join(fmt % (f + 1, t[f], *rows[f].tolist()) for f in range(n)).replace("nan", "")
    return "\n".join(lines) + "\n" + (body + "\n" if n else "")
