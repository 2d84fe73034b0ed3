"""Motion-capture input: C3D (ezc3d), OpenSim TRC and the shared ``realgait`` npz layout.

``load_motion(path)`` returns a :class:`Motion` (marker trajectories in the file's lab frame, metres,
NaN = missing; the vertical axis is a C3D's POINT:Y_SCREEN where given, the Y of a TRC, else
guessed from the data: :func:`guess_axes`), ``map_to_model(motion)`` renames/derives the 14 markers of kinegait's sagittal
model (:data:`MODEL_MARKERS`) with a YAML marker map from ``marker_maps/``.

Marker map format (``marker_maps/<name>.yaml``)::

    name: plug-in-gait
    description: ...
    markers:                 # model name -> candidates, in order of preference
      R_HIP: [RTRC, RASI]    # a string = one source marker
      R_FEM: [[RTHI], ...]   # a list = the mean of several source markers (e.g. a thigh cluster)
    notes:                   # why a candidate stands in for the model's landmark
      R_HIP: "ASIS stands in for the greater trochanter"

For each model marker the first candidate whose source markers are all present in the file (and
not entirely NaN) is used for the whole trial; per-frame switching would put jumps into the
trajectories. Source names are matched exactly, then case-insensitively, then with any
``Subject:`` prefix removed (Vicon Nexus style).
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import yaml
from kinegait.stages.common.sagittal import MODEL_LABELS

__all__ = [
    "MODEL_MARKERS",
    "MarkerMap",
    "Motion",
    "MotionFileError",
    "available_marker_maps",
    "grid_frames",
    "load_marker_map",
    "load_motion",
    "map_to_model",
]

#: The sagittal model's 14 markers, in array order (:data:`~kinegait.stages.common.sagittal.MODEL_LABELS`).
MODEL_MARKERS: tuple[str, ...] = MODEL_LABELS

MAPS_DIR = Path(__file__).with_name("marker_maps")
_AXES = ("X", "Y", "Z")


class MotionFileError(ValueError):
    """A motion file or marker map is unreadable or not what was expected (names the file)."""


@dataclass(frozen=True)
class Motion:
    """Marker trajectories of one capture.

    ``positions_m`` is (T, M, 3) float64 in the lab frame of the source file, metres, NaN = missing;
    frame i is at ``i / rate_hz`` seconds from the first stored frame. ``events`` are dicts
    ``{side: "L"|"R", kind: "heel_strike"|"toe_off", time_s}`` on the same time base.
    ``vertical_axis`` / ``progression_axis`` are signed lab axes ("+Z", "-X" ...).
    ``knee_ref`` is (time_s (N,), flexion deg (N, 2) columns L, R) where the file has a reference.
    """

    names: list[str]
    positions_m: np.ndarray
    rate_hz: float
    events: list[dict[str, Any]] = field(default_factory=list)
    vertical_axis: str = "+Z"
    progression_axis: str = "+X"
    knee_ref: tuple[np.ndarray, np.ndarray] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.positions_m.shape[0])

    @property
    def time_s(self) -> np.ndarray:
        """Sample times from the first stored frame, s."""
        return np.arange(self.n_frames) / self.rate_hz

    def marker(self, name: str) -> np.ndarray:
        """(T, 3) trajectory of marker ``name``."""
        try:
            return self.positions_m[:, self.names.index(name)]
        except ValueError:
            raise KeyError(f"marker {name!r} not in motion (have {', '.join(self.names)})") from None


# ------------------------------------------------------------------------------------ helpers
def normalize_axis(axis: str) -> str:
    """'X-', '-x', '+Y', 'Z' -> canonical signed form '-X', '+Y', '+Z'."""
    a = axis.strip().upper()
    sign = "-" if "-" in a else "+"
    letters = [c for c in a if c in _AXES]
    if len(letters) != 1:
        raise ValueError(f"not a signed axis: {axis!r} (expected e.g. '+Z' or 'X-')")
    return sign + letters[0]


def guess_axes(positions_m: np.ndarray) -> tuple[str, str]:
    """Guess (vertical, progression) signed axes from the data.

    Progression = the axis with the largest net displacement of the marker centroid (sign of the
    displacement); vertical = of the two others, the one with the larger spread between markers
    within a frame (a standing body is ~1-1.7 m tall but ~0.3-0.5 m wide), signed so that the
    markers' median height is positive (lab origins are on the floor).
    """
    pos = np.asarray(positions_m, dtype=np.float64)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            cen = np.nanmean(pos, axis=1)  # (T, 3)
            ok = np.all(np.isfinite(cen), axis=1)
            if ok.sum() < 2:
                return "+Z", "+X"
            c = cen[ok]
            disp = c[-1] - c[0]
            prog = int(np.argmax(np.abs(disp)))
            spread = np.nanmedian(np.nanmax(pos, axis=1) - np.nanmin(pos, axis=1), axis=0)
    others = [i for i in range(3) if i != prog]
    vert = max(others, key=lambda i: spread[i] if np.isfinite(spread[i]) else -1.0)
    vsign = "+" if np.nanmedian(pos[..., vert]) >= 0 else "-"
    psign = "+" if disp[prog] >= 0 else "-"
    return vsign + _AXES[vert], psign + _AXES[prog]


def grid_frames(time_s: np.ndarray, rate_hz: float, tol_frames: float = 0.3) -> tuple[np.ndarray, float]:
    """Frame numbers of samples taken at ``time_s`` on a uniform grid at about ``rate_hz``.

    Returns ``(frame, rate)``: ``frame[i] = round((time_s[i] - time_s[0]) * rate)`` (int64, 0 for
    the first sample; a dropped frame is a skipped number) and the grid's rate. ``rate`` is
    ``rate_hz`` when every sample lies within ``tol_frames`` of its grid point. Otherwise (a
    nominal rate slightly off, e.g. the median of jittered intervals, drifts by frames over a
    long trial) the frames are counted interval by interval (each interval is a round number of
    nominal periods, so the rate error does not accumulate) and the rate is the least-squares
    fit of the times against them. Frame numbers are non-decreasing for sorted times; two
    samples share a frame only where the times are more irregular than half a frame.
    """
    t = np.asarray(time_s, dtype=np.float64).ravel()
    rate = float(rate_hz)
    if t.size == 0:
        return np.zeros(0, np.int64), rate
    rel = t - t[0]
    frame = np.rint(rel * rate).astype(np.int64)
    if t.size < 3 or np.max(np.abs(rel * rate - frame)) <= tol_frames:
        return frame, rate
    counted = np.concatenate([[0], np.cumsum(np.rint(np.diff(rel) * rate))])
    if counted[-1] <= 0:
        return frame, rate
    period = float(np.polyfit(counted, rel, 1)[0])
    if not period > 0:
        return frame, rate
    rate = 1.0 / period
    return np.rint(rel * rate).astype(np.int64), rate


def _events_from_array(arr: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for e in arr:
        out.append({"side": str(e["side"]), "kind": str(e["kind"]), "time_s": float(e["time_s"])})
    return sorted(out, key=lambda e: e["time_s"])


# ------------------------------------------------------------------------------------ readers
def _load_npz(path: Path) -> Motion:
    try:  # not _starts_with: a file that cannot be read is not "not an npz file"
        with path.open("rb") as f:
            head = f.read(2)
    except OSError as exc:
        raise MotionFileError(f"{path}: cannot read npz: {exc}") from exc
    if head != b"PK":
        # np.load takes any other bytes for a pickle and says "contains pickled (object) data"
        raise MotionFileError(f"{path}: not an npz file (an npz is a zip archive; this file is "
                              f"{'empty' if path.stat().st_size == 0 else 'something else, or damaged'})")
    try:
        d = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise MotionFileError(f"{path}: cannot read npz: {exc}") from exc
    with d:
        for key in ("markers", "marker_names", "rate_hz"):
            if key not in d:
                raise MotionFileError(f"{path}: npz has no {key!r} array (expected the realgait layout: "
                                      "markers, marker_names, rate_hz, events, meta_json)")
        pos = np.asarray(d["markers"], dtype=np.float64)
        names = [str(n) for n in d["marker_names"]]
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[1] != len(names):
            raise MotionFileError(f"{path}: markers has shape {pos.shape}, expected (T, {len(names)}, 3)")
        raw_rate = np.asarray(d["rate_hz"])
        if raw_rate.size != 1 or raw_rate.dtype.kind not in "iuf":
            # float() of it raised "TypeError: only 0-dimensional arrays ..." naming no file
            raise MotionFileError(f"{path}: rate_hz is {raw_rate.tolist()!r}, expected one rate in Hz")
        rate = _check_rate(float(raw_rate.ravel()[0]), f"{path}: rate_hz")
        meta: dict[str, Any] = {}
        if "meta_json" in d:
            try:
                meta = json.loads(str(d["meta_json"]))
            except ValueError as exc:
                raise MotionFileError(f"{path}: meta_json is not JSON: {exc}") from exc
        try:
            events = _events_from_array(d["events"]) if "events" in d else []
        except (IndexError, KeyError, TypeError, ValueError) as exc:  # was a bare IndexError
            raise MotionFileError(f"{path}: events is not a list of (side, kind, time_s) records: "
                                  f"{type(exc).__name__}: {exc}") from exc
        for e in events:
            if not math.isfinite(e["time_s"]):  # was a reference event at NaN s
                raise MotionFileError(f"{path}: events: the {e['side']} {e['kind']} event is at {e['time_s']:g} s, "
                                      "expected a finite time")
        knee = None
        if "ref_knee_flexion_deg" in d and "ref_knee_time_s" in d:
            knee = (np.asarray(d["ref_knee_time_s"], np.float64), np.asarray(d["ref_knee_flexion_deg"], np.float64))
            if "ref_knee_source" in d:
                meta.setdefault("ref_knee_source", str(d["ref_knee_source"]))
    gv, gp = guess_axes(pos)
    try:
        vert = normalize_axis(meta["vertical_axis"]) if meta.get("vertical_axis") else gv
        prog = normalize_axis(meta["progression_axis"]) if meta.get("progression_axis") else gp
    except ValueError as exc:  # named no file
        raise MotionFileError(f"{path}: meta_json: {exc}") from exc
    meta = {**meta, "format": "npz", "path": str(path)}
    return Motion(names, pos, rate, events, vert, prog, knee, meta)


def _starts_with(path: Path, magic: bytes, n: int | None = None) -> bool:
    """Whether the file's first ``n`` (default ``len(magic)``) bytes are ``magic`` (for hints in errors)."""
    try:
        with path.open("rb") as f:
            head = f.read(n or len(magic))
    except OSError:
        return False
    return head == magic[: n or len(magic)]


def _c3d_labels(params: dict[str, Any]) -> list[str]:
    point = params["POINT"]
    labels = list(point["LABELS"]["value"])
    i = 2
    while f"LABELS{i}" in point:
        labels += list(point[f"LABELS{i}"]["value"])
        i += 1
    return [str(s).strip() for s in labels]


#: The values POINT:X_SCREEN / Y_SCREEN take (the C3D manual); 'Z', 'Z+', 'x-' read as these (normalize_axis).
_SCREEN_AXES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")


def _screen_axis(path: Path, point: dict[str, Any], name: str) -> str | None:
    """POINT:X_SCREEN / Y_SCREEN as a signed axis ('+Z'), None when absent or blank.

    The sign may come before or after the letter, or be left out ('Z', 'X-': as 4193efb read them);
    any other value is refused: it was taken as absent and the axes guessed without a word, and
    there is no option to give the axes instead (the file must be mended or the parameter removed).
    """
    value = point.get(name, {}).get("value")
    if not value or not str(value[0]).strip():
        return None
    text = str(value[0]).strip().upper()
    if re.fullmatch(r"[+-]?[XYZ]|[XYZ][+-]", text):
        return normalize_axis(text)
    raise MotionFileError(f"{path}: POINT:{name} is {str(value[0]).strip()!r}, expected a lab axis such as "
                          f"{', '.join(_SCREEN_AXES)} or 'Z', 'X-' (mend the parameter, e.g. in Mokka, or remove it "
                          "to have the axes guessed from the markers; no option sets them)")


def _c3d_header(path: Path) -> tuple[int, int] | None:
    """(frames the C3D header announces, byte where its data section starts), None when it cannot tell.

    Read from the raw bytes: ezc3d shortens its header copy to the frames a truncated file holds.
    A last frame of 65535 is the long-capture convention (TRIAL:ACTUAL_END_FIELD): frames -1 then
    (not checked).
    """
    try:
        with path.open("rb") as f:
            head = f.read(512)
            if len(head) < 20 or head[0] < 2:
                return None
            f.seek((head[0] - 1) * 512)
            pblock = f.read(4)
    except OSError as exc:  # read before ezc3d, whose message named the file: keep it one
        raise MotionFileError(f"{path}: cannot read C3D: {exc}") from exc
    if len(pblock) < 4:
        return None
    order = ">" if pblock[3] - 83 == 3 else "<"  # processor 3 (MIPS) is big-endian
    first, last = (int(x) for x in np.frombuffer(head[6:10], order + "u2"))
    data_block = int(np.frombuffer(head[16:18], order + "u2")[0])
    frames = -1 if last == 65535 or last < first else last - first + 1
    return frames, max(0, data_block - 1) * 512


def _load_c3d(path: Path) -> Motion:
    import ezc3d

    header = _c3d_header(path)
    size = path.stat().st_size
    if header is not None and header[0] != 0 and size <= header[1]:
        # cut in its parameter section: ezc3d read garbage for every frame (or failed with "Data::frame
        # method is trying to access the frame 0"), named as units that cannot be the coordinates'
        raise MotionFileError(f"{path}: the file ends at byte {size}, before its data section (byte {header[1]}, "
                              "from the header): truncated file?")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:
        hint = " (it is a TRC text file: rename it .trc)" if _starts_with(path, b"PathFileType") else ""
        raise MotionFileError(f"{path}: cannot read C3D with ezc3d: {exc}{hint}") from exc
    params = c["parameters"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, M, T)
    announced = header[0] if header is not None and header[0] >= 0 else None
    if announced is not None and pts.shape[2] < announced:
        # ezc3d reads a cut file's frames up to the cut without a word
        raise MotionFileError(f"{path}: the file holds {pts.shape[2]} of the {announced} frames its header "
                              f"announces (frames {pts.shape[2] + 1}-{announced} missing: truncated file?)")
    labels = _c3d_labels(params)[: pts.shape[1]]
    rate = _check_rate(float(np.asarray(params["POINT"]["RATE"]["value"]).ravel()[0]), f"{path}: POINT:RATE")
    # absent or blank: the C3D default, millimetres (ezc3d reads a blank string as no value: was an IndexError);
    # units that cannot be the coordinates' are refused by _check_positions
    unit = str((list(params["POINT"].get("UNITS", {}).get("value") or []) or ["mm"])[0]).strip().lower() or "mm"
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}.get(unit)
    if scale is None:
        raise MotionFileError(f"{path}: POINT:UNITS is {unit!r}, expected mm, cm or m")
    xyz = np.transpose(pts[:3], (2, 1, 0)) * scale  # (T, M, 3)
    res = c["data"]["meta_points"].get("residuals")
    if res is not None and np.size(res):
        bad = np.transpose(np.asarray(res)[0], (1, 0)) < 0
        xyz[bad] = np.nan
    xyz[np.all(xyz == 0.0, axis=2)] = np.nan  # (0,0,0) is the C3D convention for "not seen"
    # Model outputs stored as points (Plug-in-Gait angles, forces ...) are not markers.
    model_outputs: set[str] = set()
    for grp in ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS"):
        if grp in params["POINT"]:
            model_outputs |= {str(s).strip() for s in params["POINT"][grp]["value"]}
    keep = [i for i, n in enumerate(labels) if n not in model_outputs]
    names = [labels[i] for i in keep]
    t0 = 0.0
    trial = params.get("TRIAL", {})
    if "ACTUAL_START_FIELD" in trial:
        v = np.asarray(trial["ACTUAL_START_FIELD"]["value"]).ravel()
        # Two 16-bit words (low, high) for long captures; 1-based frame number.
        start = int(v[0]) + (int(v[1]) * 65536 if v.size > 1 else 0)
        t0 = (start - 1) / rate
    events: list[dict[str, Any]] = []
    ev = params.get("EVENT", {})
    if "TIMES" in ev and "LABELS" in ev and "CONTEXTS" in ev:
        times = np.asarray(ev["TIMES"]["value"], dtype=np.float64)
        if times.shape == (2,):  # one event stored with dims [2] (ezc3d writes the list [min, s] so)
            times = times.reshape(2, 1)
        if times.ndim != 2 or times.shape[0] != 2:  # was numpy's "cannot reshape array of size 3", naming no file
            raise MotionFileError(f"{path}: EVENT:TIMES has shape {times.shape}, expected (2, events): minutes and "
                                  "seconds of each event")
        for lab, ctx, mins, secs in zip(ev["LABELS"]["value"], ev["CONTEXTS"]["value"], times[0], times[1], strict=False):
            kind = {"foot strike": "heel_strike", "foot off": "toe_off"}.get(str(lab).strip().lower())
            side = {"right": "R", "left": "L"}.get(str(ctx).strip().lower())
            if kind and side:
                if not (math.isfinite(mins) and math.isfinite(secs)):  # was a reference event at NaN s
                    raise MotionFileError(f"{path}: EVENT:TIMES: the {str(ctx).strip()} {str(lab).strip()} event is at "
                                          f"{mins:g} min {secs:g} s, expected a finite time")
                events.append({"side": side, "kind": kind, "time_s": float(mins * 60.0 + secs - t0)})
    events.sort(key=lambda e: e["time_s"])
    knee = None
    if "LKneeAngles" in labels and "RKneeAngles" in labels:
        raw = np.transpose(pts[:3], (2, 1, 0))
        kl, kr = raw[:, labels.index("LKneeAngles"), 0], raw[:, labels.index("RKneeAngles"), 0]
        deg = np.stack([kl, kr], axis=1)
        deg[deg == 0.0] = np.nan
        knee = (np.arange(len(deg)) / rate, deg)
    pos = xyz[:, keep]
    gv, gp = guess_axes(pos)
    meta = {"format": "c3d", "path": str(path), "original_units": unit, "time_of_first_frame_in_file_s": t0,
            "axes_guessed": True}
    screen_up = _screen_axis(path, params["POINT"], "Y_SCREEN")
    screen_x = _screen_axis(path, params["POINT"], "X_SCREEN")
    if screen_up is not None and screen_x is not None and screen_up[1] == screen_x[1]:
        # a screen's two axes on one lab axis: no vertical can be read from them
        raise MotionFileError(f"{path}: POINT:X_SCREEN is {screen_x!r} and POINT:Y_SCREEN {screen_up!r}, expected "
                              "two different lab axes (e.g. +X and +Z; mend the parameters, e.g. in Mokka, or remove "
                              "them to have the axes guessed from the markers; no option sets them)")
    if screen_up is not None and screen_up[1:] != gp[1:]:
        # POINT:Y_SCREEN is the axis a C3D viewer draws upwards (Mokka, Nexus): the lab's vertical.
        # The guess's sign assumes the origin on the floor, which a camera-origin export breaks.
        gv = screen_up
        meta["axes_guessed"] = "progression"
        meta["vertical_axis_from"] = "POINT:Y_SCREEN"
    if knee is not None:
        meta["ref_knee_source"] = "C3D PiG model output LKneeAngles/RKneeAngles, X component (flexion +)"
    return Motion(names, pos, rate, events, gv, gp, knee, meta)


def _infinite_at(pos: np.ndarray) -> tuple[int, int] | None:
    """(row, marker) of the first infinite coordinate of (rows, markers, 3) ``pos``, None when all finite or NaN."""
    inf = np.isinf(pos)
    if not inf.any():
        return None
    r, j = (int(v) for v in np.argwhere(inf)[0][:2])
    return r, j


def _infinite_message(path: Path, lineno: int, name: str) -> str:
    return (f"{path}: line {lineno}: marker {name!r} has an infinite coordinate, expected finite X/Y/Z (or empty "
            "cells for a missing marker)")


def _frame_number(cell: str) -> int | None:
    """A TRC row's Frame# cell as an integer, None when empty or not a whole number."""
    try:
        v = float(cell)
    except ValueError:
        return None
    return int(v) if math.isfinite(v) and v == int(v) else None


def _time_back_message(t: float, t_prev: float, frame_cell: str, prev_line: str, prev_lineno: int) -> str:
    """Why a TRC row whose Time is not after the previous row's is refused, with what its Frame# says."""
    how = "the same as" if t == t_prev else "before"
    f, f_prev = _frame_number(frame_cell), _frame_number(prev_line.split("\t", 1)[0])
    if f is None or f_prev is None:
        which = ""
    elif f > f_prev:
        cause = "written with too few decimals for its rate?" if t == t_prev else "edited or damaged?"
        which = f" Frame# goes on from {f_prev} to {f}: the Time column is wrong ({cause})"
    else:
        which = f" Frame# goes back too, from {f_prev} to {f}: two captures in one file (concatenated)?"
    return (f"Time {t:.10g} s is {how} line {prev_lineno}'s {t_prev:.10g} s; expected times increasing row by row "
            f"(a corrupt or concatenated file).{which}")


def _load_trc(path: Path) -> Motion:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MotionFileError(f"{path}: cannot read TRC: {exc}") from exc
    encoding = "utf-8"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        if not (data.startswith(b"PathFileType") and b"\x00" not in data):
            # a C3D's second byte is 0x50 ('P'), its parameter section's key
            kind = "a C3D file: rename it .c3d" if data[:2] == b"\x02\x50" else "a binary file"
            raise MotionFileError(f"{path}: not a TRC text file ({kind}; {exc})") from exc
        # a TRC text in a Windows code page (an accented name in its path or marker names): it was
        # refused as "a binary file"; its numbers are ASCII in any code page
        encoding = "cp1252"
        try:
            text = data.decode("cp1252")
        except UnicodeDecodeError:
            encoding, text = "latin-1", data.decode("latin-1")
    lines = text.splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise MotionFileError(f"{path}: line 1: expected a TRC header starting with 'PathFileType'")
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    if len(keys) != len(vals):
        # OpenSim's own example TRC (motion_capture_walk.trc) pads the values with empty cells
        # (double tabs); OpenSim's reader skips empty tokens in these header lines
        keys, vals = [k for k in keys if k.strip()], [v for v in vals if v.strip()]
    if len(keys) != len(vals):
        raise MotionFileError(f"{path}: line 3: {len(vals)} values for {len(keys)} header keys")
    hdr = {k.strip(): v.strip() for k, v in zip(keys, vals, strict=True)}
    try:
        rate = float(hdr["DataRate"])
        n_markers = int(hdr["NumMarkers"])
    except (KeyError, ValueError) as exc:
        raise MotionFileError(f"{path}: line 2-3: need numeric DataRate and NumMarkers ({exc})") from exc
    # 0 or negative left a store at that rate in --out; nan or inf an "SVD did not converge"
    _check_rate(rate, f"{path}: line 3: DataRate")
    unit = hdr.get("Units", "mm").lower()
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}.get(unit)
    if scale is None:
        raise MotionFileError(f"{path}: line 3: Units {unit!r}, expected mm, cm or m")
    name_cells = lines[3].split("\t")
    if len(name_cells) < 2 or name_cells[0].strip() != "Frame#":
        raise MotionFileError(f"{path}: line 4: expected 'Frame#<TAB>Time<TAB>names...'")
    names = [c.strip() for c in name_cells[2:] if c.strip()]
    if len(names) != n_markers:
        raise MotionFileError(f"{path}: line 4: {len(names)} marker names but NumMarkers = {n_markers}")
    rows: list[list[float]] = []
    row_lines: list[int] = []  # each row's line in the file, for the messages
    times: list[float] = []
    ncol = 2 + 3 * n_markers

    def fail(lineno: int, why: str, n_before: int | None = None) -> NoReturn:
        """Refuse the file at ``lineno``, or at an earlier row (of the ``n_before`` read before it, default
        all) with an infinite coordinate: the message names the first bad line (the infinity test is
        vectorised after the loop, and a later bad row was named before an earlier infinity)."""
        before = rows if n_before is None else rows[:n_before]
        if before:
            earlier = _infinite_at(np.asarray(before, dtype=np.float64).reshape(len(before), n_markers, 3))
            if earlier is not None:
                r, j = earlier
                raise MotionFileError(_infinite_message(path, row_lines[r], names[j]))
        raise MotionFileError(f"{path}: line {lineno}: {why}")

    # a Time column that is one value throughout was never filled in (rows in file order); any other
    # time not after the previous row's is a corrupt or concatenated file (it was read in file order)
    constant_time = True
    repeat: tuple[int, str, int] | None = None  # (line, message, rows before it) of the first repeated time
    # a Time repeating while Frame# rises by one on every row (120 Hz written with 2 decimals): the rows
    # are placed by Frame# at DataRate, noted (the fault is kept, and raised if Frame# breaks); a Time
    # going back is refused whatever Frame# says (a damaged or edited file)
    frame_numbers: list[int | None] = []
    frames_consecutive = True
    frame_break = ""  # where Frame# stopped rising by one, for the messages
    time_fault: tuple[int, str, int] | None = None

    def bad_time(lineno: int, why: str, n_before: int) -> None:
        nonlocal time_fault
        if not frames_consecutive:
            fail(lineno, why + frame_break, n_before)
        time_fault = time_fault or (lineno, why, n_before)

    # a file cut inside its last row: that row reads as one leaving out its trailing markers
    cut_line = len(lines) if not text.endswith(("\n", "\r")) else None
    n_cells = ncol
    max_cells = 0  # the widest row: a header naming markers no row has cells for is another layout's
    for lineno, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        cells = line.split("\t")
        if len(cells) < 2:
            fail(lineno, "expected tab-separated Frame#, Time, X1, Y1, Z1 ...")
        extra = [c for c in cells[ncol:] if c.strip()]
        if extra:
            # a row of another trial's layout, or two rows run together: cutting it would misplace data
            fail(lineno, f"{len(cells)} tab-separated cells, expected {ncol} (Frame#, Time and X/Y/Z of "
                         f"{n_markers} markers); extra {extra[0].strip()!r}")
        # A row may leave out trailing missing markers (OpenSim reads them as NaN)
        n_cells = len(cells)
        if n_cells > max_cells:
            max_cells = n_cells
        cells = cells[:ncol] + [""] * max(0, ncol - len(cells))
        try:
            t = float(cells[1])
            row = [float(x) if x.strip() else math.nan for x in cells[2:]]
        except ValueError as exc:
            fail(lineno, f"not a number ({exc})")
        if not math.isfinite(t):  # was "SVD did not converge" placing the rows
            fail(lineno, f"Time is {cells[1].strip()!r}, expected a finite time in s")
        f_no = _frame_number(cells[0])
        if frames_consecutive and (f_no is None or (frame_numbers and f_no != (frame_numbers[-1] or 0) + 1)):
            frames_consecutive = False
            frame_break = (f" Not placed by Frame#: it goes from {frame_numbers[-1]} to {cells[0].strip()!r} at line "
                           f"{lineno}." if frame_numbers else f" Not placed by Frame#: it is {cells[0].strip()!r} at "
                           f"line {lineno}.")
        frame_numbers.append(f_no)
        if time_fault is not None and not frames_consecutive:
            fail(time_fault[0], time_fault[1] + frame_break, time_fault[2])
        if times and t <= times[-1]:
            why = _time_back_message(t, times[-1], cells[0], lines[row_lines[-1] - 1], row_lines[-1])
            if t < times[-1]:
                fail(lineno, why)
            if not constant_time:
                bad_time(lineno, why, len(rows))
            else:
                repeat = repeat or (lineno, why, len(rows))
        elif times:
            if repeat is not None:  # a Time column that repeats and then goes on: the first repeat is bad
                bad_time(*repeat)
                repeat = None
            constant_time = False
        for j in range(n_markers):
            xyz = row[3 * j:3 * j + 3]
            if any(math.isnan(v) for v in xyz) and not all(math.isnan(v) for v in xyz):
                # a row cut short inside a marker's X/Y/Z, or a lost cell that shifts the rest
                have = sum(not math.isnan(v) for v in xyz)
                why = ("the file ends inside this line: truncated file?" if lineno == cut_line else
                       "a cell lost earlier in the row shifts the values after it")
                fail(lineno, f"marker {names[j]!r} has {have} of its X/Y/Z values (expected all 3, or all 3 "
                             f"empty for a missing marker; the row has {n_cells} of {ncol} cells: {why})")
        times.append(t)
        rows.append(row)
        row_lines.append(lineno)
    if not rows:
        raise MotionFileError(f"{path}: no data rows after line 5")
    # A last row without an end of line that leaves out its trailing markers is a complete file
    # (OpenSim writes no empty cells for missing markers) when those markers are missing in the row
    # before it too; else it was cut, maybe inside a number ('500.000' cut to '50'), and refused
    # (a cut inside a marker's X/Y/Z is refused above)
    cut_short = row_lines[-1] == cut_line and n_cells < ncol
    if cut_short:
        left_out = slice(3 * ((n_cells - 2) // 3), 3 * n_markers)
        if len(rows) < 2 or not all(math.isnan(v) for v in rows[-2][left_out]):
            fail(row_lines[-1], f"the file ends inside this row ({n_cells} of {ncol} cells, no end of line, and the markers "
                           "it leaves out are in the row before): truncated file?")
    seen_markers = max(0, (max_cells - 2) // 3)  # markers with their three cells in some row
    if 0 < seen_markers < n_markers:
        # each row read as one leaving out its trailing markers: those markers were NaN throughout, unsaid
        # (OpenSim refuses any row shorter than the header's columns); rows without any marker cell are a
        # file without positions, said where the markers are mapped
        gone = names[seen_markers:]
        raise MotionFileError(f"{path}: line 4: {n_markers} marker names (NumMarkers {n_markers}), but no data row has "
                              f"a cell for the last {len(gone)} ({', '.join(gone[:4])}{' ...' if len(gone) > 4 else ''}):"
                              f" rows have at most {max_cells} of {ncol} cells. The header is not this data's (another "
                              "trial's?); a marker never seen still needs its empty cells")
    pos = np.asarray(rows, dtype=np.float64).reshape(len(rows), n_markers, 3)
    inf = _infinite_at(pos)
    if inf is not None:  # NaN is a missing marker; inf was read as a position (one vectorised test, then the line)
        raise MotionFileError(_infinite_message(path, row_lines[inf[0]], names[inf[1]]))
    pos = pos * scale
    meta: dict[str, Any] = {"format": "trc", "path": str(path), "original_units": unit,
                            "time_of_first_frame_in_file_s": times[0]}
    if cut_short:
        meta["last_row"] = (f"line {cut_line} ends without an end of line after {n_cells} of {ncol} cells: its "
                            f"last {(ncol - n_cells) // 3} markers read as missing (or the file was cut there)")
    if time_fault is not None:
        meta["time_column"] = (f"ignored: line {time_fault[0]}: {time_fault[1]} Frame# rises by one on every row: "
                               "rows placed by Frame# at DataRate")
        f0 = frame_numbers[0] or 0
        times = [times[0] + ((f or 0) - f0) / rate for f in frame_numbers]
    if encoding != "utf-8":
        meta["text_encoding"] = encoding
    # The Time column places each row: a row missing from the file (a dropped frame) becomes a
    # frame of NaN, so frame i stays at i / rate_hz. Rows whose times do not fit a uniform grid
    # (two rows in one frame slot, or one Time throughout) are read in file order, as before;
    # times that go back or repeat were refused above.
    frame, grid_rate = grid_frames(np.asarray(times), rate)
    if len(rows) > 1 and np.all(np.diff(frame) >= 1):
        if frame[-1] + 1 != len(rows):
            full = np.full((int(frame[-1]) + 1, n_markers, 3), np.nan)
            full[frame] = pos
            pos = full
            meta["missing_frames"] = int(pos.shape[0] - len(rows))
        if not math.isclose(grid_rate, rate, rel_tol=1e-9):
            meta["data_rate_in_file_hz"] = rate
            rate = grid_rate
    elif len(rows) > 1:
        meta.setdefault("time_column", "ignored: the Time values do not fit a uniform grid at DataRate; rows taken "
                                       "in order")
    # frames on the Time grid, not rows: a writer may leave dropped frames' rows out
    try:
        n_frames = int(float(hdr.get("NumFrames", "")))
    except ValueError:  # absent or not a number: nothing to check against
        n_frames = None
    if n_frames is not None and pos.shape[0] < n_frames:
        raise MotionFileError(f"{path}: line {len(lines)}: the file ends after {len(rows)} data rows "
                              f"({pos.shape[0]} frames), NumFrames = {n_frames} (truncated file?)")
    # OpenSim TRC files are Y-up by convention; progression is guessed from the data.
    _, gp = guess_axes(pos)
    return Motion(names, pos, rate, [], "+Y", gp, None, meta)


def load_motion(path: str | Path) -> Motion:
    """Read a motion file (.npz realgait layout, .c3d, .trc) into a :class:`Motion`."""
    p = Path(path)
    if p.is_dir():  # "no such motion file" sent the user looking for a file that is there
        raise MotionFileError(f"{p}: is a folder, expected a motion file (.c3d, .trc or .npz)")
    if not p.is_file():
        raise MotionFileError(f"{p}: no such motion file")
    suffix = p.suffix.lower()
    loaders = {".npz": _load_npz, ".c3d": _load_c3d, ".trc": _load_trc}
    if suffix not in loaders:
        raise MotionFileError(f"{p}: unknown motion format {suffix!r} (expected .npz, .c3d or .trc)")
    motion = loaders[suffix](p)
    _check_positions(motion, p)
    return motion


#: Plausible extent of a capture's markers within one frame (median over frames), m: the real
#: captures span 0.35 m (lower-body markers only) to 1.8 m; millimetres read as metres span ~1000,
#: metres read as millimetres ~0.0015.
MARKER_EXTENT_RANGE_M = (0.005, 20.0)


def _check_rate(rate: float, where: str) -> float:
    """``rate`` when it is a finite positive rate in Hz, else a :class:`MotionFileError` at ``where``."""
    if not (math.isfinite(rate) and rate > 0):
        raise MotionFileError(f"{where} is {rate:g}, expected a positive rate in Hz")
    return rate


def _check_positions(motion: Motion, path: Path) -> None:
    """Refuse infinite coordinates (NaN is a missing marker) and units that cannot be the file's:
    markers spanning metres-as-millimetres within a frame (Units 'm' on a file in mm ran to figures
    1000 times too large)."""
    pos = motion.positions_m
    if np.isinf(pos).any():
        t, j = (int(v) for v in np.argwhere(np.isinf(pos))[0][:2])
        raise MotionFileError(f"{path}: frame {t + 1}, marker {motion.names[j]!r}: an infinite coordinate, expected "
                              "a finite position (or a missing marker)")
    seen = np.isfinite(pos).all(axis=2)  # (T, M)
    frames = seen.sum(axis=1) >= 3
    if not frames.any():
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sub = pos[frames]
        extent = float(np.nanmedian(np.nanmax(np.nanmax(sub, axis=1) - np.nanmin(sub, axis=1), axis=1)))
    lo, hi = MARKER_EXTENT_RANGE_M
    if not lo <= extent <= hi:
        unit = motion.meta.get("original_units", "the file's units")
        raise MotionFileError(f"{path}: the markers span {extent:.4g} m within a frame (median) read as {unit!r}, "
                              f"expected {lo:g}-{hi:g} m for a body: are the units ({unit!r}) those of the "
                              "coordinates?")


# ------------------------------------------------------------------------------------ marker maps
@dataclass(frozen=True)
class MarkerMap:
    """A YAML marker map: model marker -> candidate source markers (see module docstring)."""

    name: str
    path: Path
    markers: dict[str, list[list[str]]]
    notes: dict[str, str]
    description: str = ""


def load_marker_map(path: str | Path) -> MarkerMap:
    p = Path(path)
    if not p.is_file():
        named = MAPS_DIR / f"{p.name}.yaml" if not p.suffix else MAPS_DIR / p.name
        if named.is_file():
            p = named
        else:
            raise MotionFileError(f"{path}: no such marker map (shipped: {', '.join(available_marker_maps())})")
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise MotionFileError(f"{p}: invalid YAML: {exc}") from exc
    except UnicodeDecodeError as exc:  # the error named the trial, not this file
        raise MotionFileError(f"{p}: not a marker map: not a UTF-8 text file ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("markers"), dict):
        raise MotionFileError(f"{p}: expected a mapping with a 'markers' mapping")
    markers: dict[str, list[list[str]]] = {}
    for model, cands in doc["markers"].items():
        if model not in MODEL_MARKERS:
            raise MotionFileError(f"{p}: markers.{model}: not a model marker (expected one of {', '.join(MODEL_MARKERS)})")
        if cands is None:
            markers[model] = []
            continue
        if isinstance(cands, str):
            cands = [cands]
        if not isinstance(cands, list):
            raise MotionFileError(f"{p}: markers.{model}: expected a list of candidates")
        out = []
        for c in cands:
            if isinstance(c, str):
                out.append([c])
            elif isinstance(c, list) and c and all(isinstance(x, str) for x in c):
                out.append(list(c))
            else:
                raise MotionFileError(f"{p}: markers.{model}: candidate {c!r} is neither a name nor a list of names")
        markers[model] = out
    notes = {str(k): str(v) for k, v in (doc.get("notes") or {}).items()}
    return MarkerMap(str(doc.get("name", p.stem)), p, markers, notes, str(doc.get("description", "")))


def available_marker_maps() -> list[str]:
    return sorted(p.stem for p in MAPS_DIR.glob("*.yaml"))


def _lookup(names: list[str]) -> dict[str, int]:
    """Name -> index with exact, case-folded and prefix-stripped ('Subject:RKNE') keys."""
    idx: dict[str, int] = {}
    for i, n in enumerate(names):
        idx.setdefault(n, i)
    for i, n in enumerate(names):
        idx.setdefault(n.lower(), i)
        if ":" in n:
            short = n.split(":", 1)[1]
            idx.setdefault(short, i)
            idx.setdefault(short.lower(), i)
    return idx


def _find(idx: dict[str, int], name: str) -> int | None:
    return idx.get(name, idx.get(name.lower()))


def _resolve(mm: MarkerMap, motion: Motion) -> dict[str, tuple[list[int], list[str], int]]:
    """model marker -> (source indices, source names, candidate rank) for the first usable candidate."""
    idx = _lookup(motion.names)
    out: dict[str, tuple[list[int], list[str], int]] = {}
    for model, cands in mm.markers.items():
        for rank, cand in enumerate(cands):
            ii = [_find(idx, n) for n in cand]
            if any(i is None for i in ii):
                continue
            ids = [int(i) for i in ii if i is not None]
            if not np.any(np.isfinite(motion.positions_m[:, ids, 0])):
                continue
            out[model] = (ids, [motion.names[i] for i in ids], rank)
            break
    return out


def _score(mm: MarkerMap, motion: Motion) -> tuple[int, int]:
    res = _resolve(mm, motion)
    return len(res), -sum(r[2] for r in res.values())


def map_to_model(motion: Motion, marker_map: str | Path | None = None) -> Motion:
    """A Motion with the 14 model markers (:data:`MODEL_MARKERS`), NaN where the map has no source.

    ``marker_map`` is a YAML path or a shipped map's name; ``None`` picks the shipped map that
    resolves the most model markers (ties: the one using more first-choice candidates). The
    result's ``meta`` records ``marker_map``, ``marker_sources`` (model -> source names) and
    ``marker_notes`` (the map's notes for the candidates used).
    """
    if marker_map is None:
        maps = [load_marker_map(MAPS_DIR / f"{n}.yaml") for n in available_marker_maps()]
        if not maps:
            raise MotionFileError(f"{MAPS_DIR}: no marker maps shipped")
        scored = sorted(maps, key=lambda m: _score(m, motion), reverse=True)
        mm = scored[0]
        if _score(mm, motion)[0] == 0 and not np.isfinite(motion.positions_m).any():
            # every map failed because nothing was seen, not because the names are foreign
            raise MotionFileError(f"{motion.meta.get('path', 'motion')}: no marker has a position in any of its "
                                  f"{motion.n_frames} frames (every value empty, NaN or 0,0,0)")
        if _score(mm, motion)[0] == 0:
            raise MotionFileError(f"{motion.meta.get('path', 'motion')}: no shipped marker map matches its markers "
                                  f"({', '.join(motion.names[:12])} ...); write one (see {MAPS_DIR})")
    else:
        mm = load_marker_map(marker_map)
    res = _resolve(mm, motion)
    T = motion.n_frames
    out = np.full((T, len(MODEL_MARKERS), 3), np.nan)
    sources: dict[str, list[str]] = {}
    notes: dict[str, str] = {}
    for j, model in enumerate(MODEL_MARKERS):
        if model not in res:
            continue
        ids, srcs, _rank = res[model]
        # Mean of a cluster: NaN where any member is missing, so gaps stay gaps.
        out[:, j] = np.mean(motion.positions_m[:, ids], axis=1)
        sources[model] = srcs
        # Notes may be keyed by the source marker used ("RASI") or by the model marker ("R_HIP").
        for key in ("+".join(srcs), *srcs, model):
            if key in mm.notes:
                notes[model] = mm.notes[key]
                break
    meta = {**motion.meta, "marker_map": mm.name, "marker_map_path": str(mm.path), "marker_sources": sources,
            "marker_notes": notes, "source_names": list(motion.names)}
    return replace(motion, names=list(MODEL_MARKERS), positions_m=out, meta=meta)
