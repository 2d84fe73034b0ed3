"""Small motion files for the reader tests: a 6-marker walk of T frames at 100 Hz, as TRC and C3D."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np

NAMES = ("RASI", "RKNE", "RANK", "LASI", "LKNE", "LANK")
HEIGHTS_M = (0.95, 0.5, 0.08, 0.95, 0.5, 0.08)
T = 8


def pos_m() -> np.ndarray:
    """(T, 6, 3) positions, m: the markers move 12 mm a frame along X, right side at +0.1 m Y, Z up."""
    pos = np.zeros((T, len(NAMES), 3))
    for j, h in enumerate(HEIGHTS_M):
        pos[:, j, 0] = 0.012 * np.arange(T)
        pos[:, j, 1] = 0.1 if NAMES[j][0] == "R" else -0.1
        pos[:, j, 2] = h
    return pos


def trc_lines(path: Path, rate: str = "100", units: str = "mm", scale: float = 1000.0, num_frames: str = str(T),
              edit: dict[int, dict[int, str]] | None = None) -> list[str]:
    """The TRC's lines (data on lines 7..); ``edit`` = {line: {cell: text}}."""
    pos = pos_m() * scale
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate}\t{rate}\t{num_frames}\t{len(NAMES)}\t{units}\t{rate}\t1\t{T}",
        "Frame#\tTime\t" + "\t\t\t".join(NAMES) + "\t\t",
        "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(len(NAMES)) for a in "XYZ"),
        "",
    ]
    lines += [f"{f + 1}\t{f / 100:.5f}\t" + "\t".join(f"{v:.3f}" for v in pos[f].ravel()) for f in range(T)]
    for line, cells in (edit or {}).items():
        row = lines[line - 1].split("\t")
        for i, text in cells.items():
            row[i] = text
        lines[line - 1] = "\t".join(row)
    return lines


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def c3d(path: Path, units: str = "mm", times: object = None, point: dict[str, str] | None = None,
        n_events: int | None = None) -> Path:
    """A C3D of the walk (mm); ``times``: EVENT:TIMES with ``n_events`` right Foot Strikes (default: its
    columns, or its values when it is flat); ``point``: more POINT parameters (X_SCREEN ...)."""
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(NAMES)
    pts = np.ones((4, len(NAMES), T))
    pts[:3] = np.transpose(pos_m() * 1000.0, (2, 1, 0))
    c["data"]["points"] = pts
    c.add_parameter("POINT", "UNITS", [units])
    for name, value in (point or {}).items():
        c.add_parameter("POINT", name, [value])
    if times is not None:
        n = n_events if n_events is not None else np.size(times) // 2 if np.ndim(times) == 2 else np.size(times)
        c.add_parameter("EVENT", "LABELS", ["Foot Strike"] * n)
        c.add_parameter("EVENT", "CONTEXTS", ["Right"] * n)
        c.add_parameter("EVENT", "TIMES", times)
    c.write(str(path))
    return path
