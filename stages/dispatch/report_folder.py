"""Dispatch: a local report folder per trial and a cohort summary.

Per trial, under ``<out>/<trial-id>/``: ``gait.json`` (the GaitReport), a self-contained
``report.html`` (figures embedded as base64 PNG or inline SVG, no network needed),
``spatiotemporal.csv`` (steps and strides), ``trajectories.c3d`` (labelled filled trajectories
in mm, EVENT Foot Strike / Foot Off, via ezc3d; the gait-lab convention X walking direction,
Z up, Y to the subject's left, with POINT:X_SCREEN +X / Y_SCREEN +Z) and ``trajectories.trc``
(OpenSim: mm, X walking direction, Y up, Z to the subject's right). Both have the origin of the
trajectories (the camera for image pipelines, the lab's for motion capture) and the same frames:
the frame grid of the samples' real times at the trial's rate, a dropped frame being an invalid
point in the C3D and a row of empty fields in the TRC. The report's heel figure plots the height
above the floor and the position along the floor where the clean stage's floor plane is given
(``scene`` input, image pipelines), else the trajectories' own axes, named with their frame
(:func:`heel_coordinates`). After all
trials, ``finalize_cohort`` writes ``cohort_summary.csv``, ``cohort_summary.json`` and
``cohort.html`` in ``<out>/``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
import threading
import warnings
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from kinegait.stages.common.exporters import (
    csv_text,
    grid_samples,
    json_text,
    to_opensim_frame,
    to_walking_z_up_frame,
    trc_text,
    write_atomic,
    write_c3d,
)
from kinegait.stages.common.sagittal import parse_axis, sagittal
from pydantic import Field
from scipy.interpolate import PchipInterpolator

from kinegait.artifacts import Artifact, DispatchReceipt, GaitResult, Markers, Scene
from kinegait.gait_report import GaitReport
from kinegait.stage import DispatchStage, Port, StageConfig, StageContext
from kinegait.trial import TrialInfo

#: Approximate healthy knee flexion over the gait cycle: (% cycle, degrees) landmarks after
#: Perry / Winter (IC ~5, loading-response peak ~18 at 12 %, mid-stance extension ~5 at 40 %,
#: swing peak ~62 at 72 %) [unverified primary values, see shared reference gait_methods.md 3].
NORMATIVE_KNEE_LANDMARKS = ((0, 5.0), (12, 18.0), (40, 5.0), (60, 38.0), (72, 62.0), (87, 30.0), (100, 5.0))
NORMATIVE_KNEE_SD_DEG = 5.0
SIDE_COLOURS = {"L": "#c0392b", "R": "#27ae60"}  # clinical convention: left red, right green


def normative_knee(points: int = 101) -> tuple[np.ndarray, np.ndarray]:
    """(mean, sd) degrees of the approximate healthy knee curve at ``points`` cycle samples."""
    x, y = zip(*NORMATIVE_KNEE_LANDMARKS, strict=True)
    pct = np.linspace(0, 100, points)
    return PchipInterpolator(x, y)(pct), np.full(points, NORMATIVE_KNEE_SD_DEG)


def _new_figure(width_in: float, height_in: float, dpi: int) -> Any:
    """A matplotlib Figure on an Agg canvas, without pyplot (no global figure manager, no GUI backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _fixed_layout(ax: Any, title: str, xlabel: str | None, ylabel: str | None, *, xlabel_y: float,
                  ylabel_x: float) -> None:
    """Title and axis labels at fixed positions (axes fraction).

    Matplotlib otherwise measures every tick label at draw time to place them (and tight_layout
    measures the whole figure once more): most of a small figure's drawing time.
    """
    ax.set_title(title, y=1.0, pad=4, fontsize=10)  # an explicit y turns off the automatic title placement
    if xlabel is not None:
        ax.set_xlabel(xlabel)
        ax.xaxis.set_label_coords(0.5, xlabel_y)  # fixed coordinates turn off the automatic label placement
    if ylabel is not None:
        ax.set_ylabel(ylabel)
        ax.yaxis.set_label_coords(ylabel_x, 0.5)


class ReportFigure:
    """A report figure whose axes and fixed decorations are built once and reused per trial.

    Building axes and ticks costs about as much as drawing them, so a figure is built once per
    thread (matplotlib figures are not thread-safe) and only the trial's artists (``add``) are
    replaced. With ``blit``, the fixed part (axes, ticks, labels, static artists) is also drawn
    only once, into a background image onto which each trial's artists are drawn; that needs
    limits fixed at build time, so such figures are cached per limits. Every limit is set from
    the trial's data, so nothing of an earlier trial carries over: tests compare a reused
    figure's output with a fresh one's, byte for byte.
    """

    def __init__(self, fig: Any, axes: list[Any], blit: bool = False) -> None:
        self.fig, self.axes, self.blit = fig, axes, blit
        self._dynamic: list[Any] = []
        self._background: Any = None
        self.caption = ""  # per-trial text for the page, set by the figure's function
        if blit:
            fig.canvas.draw()
            self._background = fig.canvas.copy_from_bbox(fig.bbox)

    def add(self, artist: Any) -> Any:
        """Register a per-trial artist (removed before the next trial)."""
        self._dynamic.append(artist)
        return artist

    def reset(self) -> None:
        for a in self._dynamic:
            a.remove()
        self._dynamic.clear()
        self.caption = ""

    def draw(self) -> None:
        """Render into the Agg canvas: everything, or the trial's artists over the cached background."""
        if not self.blit:
            self.fig.canvas.draw()
            return
        self.fig.canvas.restore_region(self._background)
        # the order of a full draw: by zorder, then insertion order (sorted is stable)
        for a in sorted(self._dynamic, key=lambda a: a.get_zorder()):
            a.axes.draw_artist(a)

    def png(self) -> bytes:
        """PNG bytes: a 256-colour palette image (plots have few colours: ~4 x smaller than RGB); zlib level 3
        (level 6 took 3 x as long for files ~15 % smaller)."""
        from PIL import Image

        self.draw()
        w, h = self.fig.canvas.get_width_height()
        rgb = Image.frombuffer("RGBA", (w, h), self.fig.canvas.buffer_rgba(), "raw", "RGBA", 0, 1).convert("RGB")
        buf = io.BytesIO()
        rgb.quantize(256, method=Image.Quantize.FASTOCTREE).save(buf, format="png", compress_level=3)
        return buf.getvalue()

    def svg(self) -> str:
        """An inline ``<svg>`` element (text as text: smaller and faster than glyph outlines)."""
        import matplotlib

        buf = io.BytesIO()
        with matplotlib.rc_context({"svg.fonttype": "none"}):
            self.fig.savefig(buf, format="svg")
        return buf.getvalue().decode("utf-8").split("?>", 1)[-1]

    def html(self, fmt: str) -> str:
        """The figure as an embedded ``<img>`` (PNG, base64 data URI) or inline ``<svg>`` element."""
        if fmt == "svg":
            return self.svg()
        return f'<img alt="figure" src="data:image/png;base64,{base64.b64encode(self.png()).decode()}">'


_FIGURES = threading.local()
_MAX_CACHED_FIGURES = 16  # per thread; blitted figures are cached per limits


def _cached_figure(key: tuple[Any, ...], build: Any) -> ReportFigure:
    """The thread's figure for ``key`` (built by ``build()`` when missing), cleared of the last trial."""
    cache: dict[tuple[Any, ...], ReportFigure] | None = getattr(_FIGURES, "cache", None)
    if cache is None:
        cache = _FIGURES.cache = {}
    if key in cache:
        rf = cache.pop(key)  # re-inserted below: the dict's order is the least-recently-used order
    else:
        if len(cache) >= _MAX_CACHED_FIGURES:
            cache.pop(next(iter(cache)))
        rf = build()
    cache[key] = rf
    rf.reset()
    return rf


def clear_figure_cache() -> None:
    """Forget this thread's cached figures (tests: a fresh figure must draw the same as a reused one)."""
    _FIGURES.cache = {}


def _build_knee(dpi: int, n_points: int, ylim: tuple[float, float]) -> ReportFigure:
    from matplotlib.artist import Artist
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import FixedLocator

    fig = _new_figure(9.0, 3.5, dpi)
    axes = list(fig.subplots(1, 2, sharey=True))
    fig.subplots_adjust(left=0.075, right=0.985, bottom=0.235, top=0.915, wspace=0.06)
    mean_n, sd_n = normative_knee(n_points)
    pct = np.linspace(0, 100, n_points)
    for ax, side in zip(axes, "LR", strict=True):
        _fixed_layout(ax, f"{'Left' if side == 'L' else 'Right'} knee", "gait cycle (%)",
                      "knee flexion (deg)" if side == "L" else None, xlabel_y=-0.13, ylabel_x=-0.075)
        ax.fill_between(pct, mean_n - sd_n, mean_n + sd_n, color="0.85", lw=0)
        ax.set_xlim(0, 100)
        ax.xaxis.set_major_locator(FixedLocator([0, 20, 40, 60, 80, 100]))
    # One legend below the panels, in the blitted background: drawing a legend per panel and
    # trial was a third of the figure's time; the stride counts go into the page's caption.
    handles: list[Artist] = [Patch(color="0.85", label="healthy (approx.) ±1 SD")]
    for side in "LR":
        c = SIDE_COLOURS[side]
        handles += [Line2D([], [], color=c, lw=2, label=f"{side} mean ±1 SD"),
                    Line2D([], [], color=c, lw=0.8, alpha=0.4, label=f"{side} strides"),
                    Line2D([], [], color=c, lw=1, ls="--", label=f"{side} mean toe off")]
    fig.legend(handles=handles, loc="lower center", ncol=7, fontsize=7, frameon=False, bbox_to_anchor=(0.5, 0.0),
               handlelength=1.8, columnspacing=1.2)
    y0, y1 = ylim
    axes[0].set_ylim(y0, y1)
    step = 20.0 if y1 - y0 > 60 else 10.0
    axes[0].yaxis.set_major_locator(FixedLocator(np.arange(np.ceil(y0 / step) * step, y1 + 1e-9, step).tolist()))
    return ReportFigure(fig, axes, blit=True)


def cycle_mean_sd(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample SD (ddof 1, NaN for one stride) of (stride, cycle sample) curves, degrees: the
    statistics of gait.json's ``knee_cycle``. The figure drew the population SD (ddof 0), a band
    0.71 x as wide as the table's SD for two strides, 0.82 x for three."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns where a marker was missing
        m = np.nanmean(c, axis=0)
        sd = np.nanstd(c, axis=0, ddof=1) if c.shape[0] > 1 else np.full(c.shape[1], np.nan)
    return m, sd


def knee_cycle_figure(report: dict[str, Any], cycles: np.ndarray, dpi: int = 100) -> ReportFigure:
    """Knee flexion over the normalised gait cycle, one panel per side, over the normative band.

    ``cycles`` (side L/R, stride, cycle sample) degrees, NaN padded. Each panel: the healthy band
    (±1 SD), every stride (one line collection), the side's mean ±1 SD and the mean toe off.
    The y limits are the data's and the band's, rounded out to 10 degrees.
    """
    from matplotlib.collections import LineCollection

    n_points = cycles.shape[-1] if cycles.size else 101
    mean_n, sd_n = normative_knee(n_points)
    pct = np.linspace(0, 100, n_points)
    toe_off = {s: report["summary"].get("per_side", {}).get("stance_pct", {}).get(s, {}).get("mean") for s in "LR"}
    per_side = []
    lo, hi = float((mean_n - sd_n).min()), float((mean_n + sd_n).max())
    for k in range(2):
        c = cycles[k] if cycles.size else np.zeros((0, n_points))
        c = c[np.isfinite(c).any(axis=1)] if c.size else c
        if c.shape[0]:
            lo, hi = min(lo, float(np.nanmin(c))), max(hi, float(np.nanmax(c)))
        per_side.append(c)
    ylim = (float(np.floor((lo - 2.0) / 10.0) * 10.0), float(np.ceil((hi + 2.0) / 10.0) * 10.0))
    rf = _cached_figure(("knee", dpi, n_points, ylim), lambda: _build_knee(dpi, n_points, ylim))
    for ax, side, c in zip(rf.axes, "LR", per_side, strict=True):
        colour = SIDE_COLOURS[side]
        if c.shape[0]:
            # one collection for all strides: one artist to draw instead of one line each
            segs = np.stack([np.broadcast_to(pct, c.shape), c], axis=-1)
            rf.add(ax.add_collection(LineCollection(list(segs), colors=colour, alpha=0.25, lw=0.8), autolim=False))
            m, sd = cycle_mean_sd(c)
            if np.isfinite(sd).any():  # one stride has no SD: no band (gait.json's sd is null)
                rf.add(ax.fill_between(pct, m - sd, m + sd, color=colour, alpha=0.2, lw=0))
            rf.add(ax.plot(pct, m, color=colour, lw=2)[0])
        if toe_off[side] is not None:
            rf.add(ax.axvline(toe_off[side], color=colour, ls="--", lw=1))
    return rf


#: candidate tick steps per decade; limits are rounded out to a multiple of the step
_NICE_STEPS = (1.0, 2.0, 2.5, 5.0, 10.0)


def nice_limits(lo: float, hi: float, max_ticks: int) -> tuple[float, float, float]:
    """(low, high, step) of an axis: ticks every ``step``, the smallest 1/2/2.5/5 x 10^k step giving
    at most ``max_ticks`` intervals over the data; the limits are the data range padded by 2 % and
    rounded out to a fifth of the step.

    Rounded limits repeat from trial to trial of similar walks, so a figure's axes, ticks and
    labels are drawn once per distinct set of limits and cached (see :class:`ReportFigure`).
    """
    if not (np.isfinite(lo) and np.isfinite(hi)):
        lo, hi = 0.0, 1.0
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.02 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    decade = 10.0 ** np.floor(np.log10((hi - lo) / max_ticks))
    step = 10.0 * decade
    for m in _NICE_STEPS:
        if (hi - lo) / (m * decade) <= max_ticks:
            step = float(m * decade)
            break
    grid = step / 5.0
    # round() keeps the limits exact decimals (0.30000000000000004 would be a distinct cache key)
    return round(float(np.floor(lo / grid) * grid), 10), round(float(np.ceil(hi / grid) * grid), 10), step


def _ticks(lo: float, hi: float, step: float) -> np.ndarray:
    """Multiples of ``step`` within [lo, hi]."""
    return np.arange(np.ceil(lo / step - 1e-9), np.floor(hi / step + 1e-9) + 1) * step


#: heel figure axis labels (forward, up) by the frame of the plotted coordinates
FLOOR_LABELS = ("forward along floor (m)", "height above floor (m)")


def heel_coordinates(markers: Markers, scene: Scene | None = None) -> tuple[np.ndarray, np.ndarray, tuple[str, str], str]:
    """The heel figure's (forward, up) coordinates (frame, marker) in m, their axis labels and a
    sentence naming their frame.

    With ``scene`` (the clean stage's floor plane n.p + d = 0 in the camera frame, n up) and
    camera-frame markers: up is the height above the floor, n.p + d; forward the walking
    direction (``progression_axis``) projected onto the floor, 0 below the camera. Without it,
    the trajectories' own signed axes (:func:`~kinegait.stages.common.sagittal.sagittal`), named
    with their frame: for image pipelines the camera's, origin at the camera, so "up" (camera -Y)
    is about minus the camera's height at the floor, not a height above it.
    """
    if scene is None:
        h, v = sagittal(markers.position_m, markers.vertical_axis, markers.progression_axis)
        labels = (f"forward: {markers.frame} {markers.progression_axis} (m)",
                  f"up: {markers.frame} {markers.vertical_axis} (m)")
        if markers.frame == "camera":
            note = (f"Positions in the camera frame, origin at the camera: up is the camera's {markers.vertical_axis} "
                    "axis (0 at the camera, not the floor; vertical only for a level camera). The floor plane is "
                    "not an input of this report.")
        else:
            note = (f"Positions in the motion-capture lab frame: its {markers.progression_axis} and "
                    f"{markers.vertical_axis} axes and origin.")
        return h, v, labels, note
    if markers.frame != "camera":
        raise ValueError(f"report-folder: the scene input's floor plane is in the camera frame, but the markers are "
                         f"in the {markers.frame!r} frame; connect 'scene' only where the markers are camera-frame")
    n = np.asarray(scene.floor_normal, np.float64)
    if n.shape != (3,) or not np.isfinite(n).all() or abs(np.linalg.norm(n) - 1.0) > 1e-3 \
            or not np.isfinite(scene.floor_offset_m):
        raise ValueError(f"report-folder: scene floor_normal {scene.floor_normal} / floor_offset_m "
                         f"{scene.floor_offset_m}: expected a finite unit normal (3 values) and a finite offset")
    ip, sp = parse_axis(markers.progression_axis)
    e = np.zeros(3)
    e[ip] = sp
    f = e - (e @ n) * n
    if np.linalg.norm(f) < 0.5:  # the walking axis would be within 30 degrees of the floor's normal
        raise ValueError(f"report-folder: the markers' progression axis {markers.progression_axis} is nearly "
                         f"normal to the scene's floor (normal {n.round(3).tolist()})")
    f /= np.linalg.norm(f)
    p = np.asarray(markers.position_m, np.float64)
    # f is parallel to the floor, so p.f is measured from the camera's foot point on the floor
    note = ("Heel marker height above the floor plane measured in this recording; forward: distance along "
            "the floor in the walking direction, 0 below the camera.")
    return p @ f, p @ n + float(scene.floor_offset_m), FLOOR_LABELS, note


def _build_heel(dpi: int, xlim: tuple[float, float, float], ylims: tuple[tuple[float, float, float], ...],
                labels: tuple[str, str]) -> ReportFigure:
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FixedLocator

    fig = _new_figure(9.0, 4.4, dpi)
    axes = list(fig.subplots(2, 1, sharex=True))
    fig.subplots_adjust(left=0.075, right=0.985, bottom=0.125, top=0.93, hspace=0.08)
    _fixed_layout(axes[0], "", None, labels[0], xlabel_y=0.0, ylabel_x=-0.06)
    axes[0].set_title("Heel trajectories and detected events", loc="left", y=1.0, pad=4, fontsize=10)
    _fixed_layout(axes[1], "", "time (s)", labels[1], xlabel_y=-0.2, ylabel_x=-0.06)
    # a fixed legend above the panels, in the cached background: per-trial legends were a third
    # of the figure's drawing time; which marker stood in for a heel goes into the caption
    handles = [Line2D([], [], color=SIDE_COLOURS["L"], lw=1.2, label="L heel"),
               Line2D([], [], color=SIDE_COLOURS["R"], lw=1.2, label="R heel"),
               Line2D([], [], color="orange", ls="", marker="o", ms=2.5, label="filled"),
               Line2D([], [], color="0.3", lw=0.8, label="heel strike"),
               Line2D([], [], color="0.3", lw=0.8, ls=":", label="toe off")]
    fig.legend(handles=handles, loc="upper right", ncol=5, fontsize=7, frameon=False,
               bbox_to_anchor=(0.985, 0.995), handlelength=1.8, columnspacing=1.2)
    x0, x1, xs = xlim
    axes[0].set_xlim(x0, x1)
    axes[1].xaxis.set_major_locator(FixedLocator(_ticks(x0, x1, xs).tolist()))
    for ax, (y0, y1, ys) in zip(axes, ylims, strict=True):
        ax.set_ylim(y0, y1)
        ax.yaxis.set_major_locator(FixedLocator(_ticks(y0, y1, ys).tolist()))
    return ReportFigure(fig, axes, blit=True)


def heel_figure(report: dict[str, Any], markers: Markers | None, dpi: int = 100,
                scene: Scene | None = None) -> ReportFigure | None:
    """Forward and vertical heel trajectories (the ankle where the heel was never seen) with events,
    in the coordinates of :func:`heel_coordinates` (height above the floor with ``scene``).

    The limits are the data's, rounded out (:func:`nice_limits`), so that trials of similar
    walks share one cached background. ``caption`` names the coordinates' frame and which side's
    ankle stood in for the heel.
    """
    from matplotlib.collections import LineCollection

    if markers is None or markers.position_m.shape[0] == 0:
        return None
    t = np.asarray(markers.time_s)
    h, v, labels, frame_note = heel_coordinates(markers, scene)
    filled = np.asarray(markers.filled)
    chosen: list[tuple[str, int]] = []
    for side in "LR":
        for part in ("HEE", "ANK"):
            name = f"{side}_{part}"
            if name in markers.labels and np.isfinite(h[:, markers.labels.index(name)]).any():
                chosen.append((name, markers.labels.index(name)))
                break
    cols = [j for _, j in chosen]
    seen = np.isfinite(h[:, cols]).any(axis=1) if cols else np.ones(t.size, dtype=bool)
    lims = [(float(t[seen].min()), float(t[seen].max()))]
    for a in (h, v):
        vals = a[:, cols][np.isfinite(a[:, cols])]
        lims.append((float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0))
    xlim = nice_limits(*lims[0], 8)
    ylims = (nice_limits(*lims[1], 4), nice_limits(*lims[2], 4))
    rf = _cached_figure(("heel", dpi, xlim, ylims, labels), lambda: _build_heel(dpi, xlim, ylims, labels))
    axes = rf.axes
    for name, j in chosen:
        colour = SIDE_COLOURS[name[0]]
        for ax, y in ((axes[0], h[:, j]), (axes[1], v[:, j])):
            rf.add(ax.plot(t, y, color=colour, lw=1.2)[0])
            if filled[:, j].any():
                rf.add(ax.plot(t[filled[:, j]], y[filled[:, j]], "o", ms=2.5, color="orange")[0])
    style = {"heel_strike": "-", "toe_off": ":"}
    ev = [e for e in report.get("events", []) if e["kind"] in style and e["side"] in SIDE_COLOURS]
    if ev:
        segs = [[(e["time_s"], 0.0), (e["time_s"], 1.0)] for e in ev]
        for ax in axes:  # one collection of all events per panel (ax.vlines per side and kind cost more)
            rf.add(ax.add_collection(LineCollection(
                segs, colors=[SIDE_COLOURS[e["side"]] for e in ev], linestyles=[style[e["kind"]] for e in ev],
                linewidths=0.8, transform=ax.get_xaxis_transform()), autolim=False))
    stand_ins = [name[0] for name, _ in chosen if name.endswith("ANK")]
    rf.caption = frame_note + (f" The {' and '.join(stand_ins)} heel was never seen: the ankle marker is drawn "
                               "instead." if stand_ins else "")
    return rf


def _fmt(x: Any, nd: int = 2) -> str:
    """``x`` with ``nd`` decimals, an en dash for none; a value that rounds to zero has no sign (an SI of
    -0.008 % read "-0.0")."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "&ndash;"
    text = f"{x:.{nd}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


TABLE_ROWS = (
    ("step_length_m", "Step length (m)", 3), ("stride_length_m", "Stride length (m)", 3),
    ("step_time_s", "Step time (s)", 3), ("stride_time_s", "Stride time (s)", 3),
    ("stance_s", "Stance (s)", 3), ("swing_s", "Swing (s)", 3), ("stance_pct", "Stance (% cycle)", 1),
    ("swing_pct", "Swing (% cycle)", 1), ("double_support_pct", "Double support (% cycle)", 1),
    ("knee_peak_flexion_deg", "Knee peak flexion (deg)", 1),
)


def spatiotemporal_table(report: dict[str, Any]) -> str:
    s = report["summary"]
    ps, si = s.get("per_side", {}), s.get("symmetry_index_pct", {})
    rows = []
    for key, label, nd in TABLE_ROWS:
        cell = []
        for side in "LR":
            st = ps.get(key, {}).get(side, {})
            m, sd, n = st.get("mean"), st.get("sd"), st.get("n", 0)
            cell.append(f"{_fmt(m, nd)} ± {_fmt(sd, nd)} (n={n})" if m is not None else "&ndash;")
        rows.append(f"<tr><td>{label}</td><td>{cell[0]}</td><td>{cell[1]}</td><td>{_fmt(si.get(key), 1)}</td></tr>")
    head = "<tr><th>Measure</th><th>Left mean ± SD</th><th>Right mean ± SD</th><th>SI (%)</th></tr>"
    overall = (f"<p>Cadence {_fmt(s.get('cadence_steps_per_min'), 1)} steps/min · speed "
               f"{_fmt(s.get('speed_m_per_s'), 2)} m/s · {s.get('n_steps', len(report['steps']))} steps, "
               f"{s.get('n_strides', len(report['strides']))} strides. SI = (R - L) / (0.5 (R + L)) x 100.</p>")
    return overall + f"<table>{head}{''.join(rows)}</table>" + table_note(report)


#: How the table's lengths were measured, by the analysis's ``length_method`` (spatiotemporal)
LENGTH_NOTES = {
    "flat-foot": ("Step length: along the walking direction from the trailing heel to the leading heel, each where "
                  "its foot stood flat; stride length: between two successive flat-foot positions of the same heel."),
    "heel-strike": ("Step length: along the walking direction between the two heels at the leading heel's strike; "
                    "stride length: the heel's displacement between its two heel strikes."),
}


def table_note(report: dict[str, Any]) -> str:
    """How to read the table (spatiotemporal's definitions, its module docstring), for a clinician who
    has only the page: which side a step belongs to, what the lengths and percentages are of, and which
    way the symmetry index points (it has no reference side: each side is compared with their mean)."""
    method = (report.get("provenance", {}).get("config") or {}).get("length_method", "flat-foot")
    return ('<p class="meta">A step is named by its leading foot (left step: the left heel lands ahead of the '
            f"right). {LENGTH_NOTES.get(method, '')} Stance, swing and double support (initial + terminal) are % "
            "of that side's gait cycle, heel strike to its next heel strike. Knee peak flexion: the largest knee "
            "flexion of the stride (in swing). SI: 0 = symmetric, positive when the right value is the larger, "
            "negative when the left is; neither side is the reference (both are compared with their mean). n: "
            "steps or strides measured; ± &ndash;: a single value has no SD.</p>")


#: The model's 14 markers (the simulator's and subject-model's set, README), for the data-quality notes
MARKER_NAMES = {"SHO": "shoulder", "HIP": "greater trochanter", "FEM": "mid-thigh", "KNE": "lateral femoral epicondyle",
                "ANK": "lateral malleolus", "HEE": "heel", "TOE": "5th metatarsal head"}


def quality_html(report: dict[str, Any]) -> str:
    q = report["quality"]
    items = [f"<li>Gap-filled positions: {100 * q.get('filled_fraction', 0):.1f} % of the marker positions were "
             "filled in across short gaps (interpolated), not measured.</li>"]
    found = q.get("markers_found", {})
    if found:
        low = [f"{k} {100 * v:.0f} %" for k, v in found.items() if v < 0.95]
        items.append("<li>Markers seen in fewer than 95 % of frames: " + (html.escape(", ".join(low)) or "none") + "</li>")
        parts = [p for p in MARKER_NAMES if any(k.endswith(f"_{p}") for k in found)]
        if parts:
            items.append("<li>Markers: L_ / R_ left / right; " + ", ".join(f"{p} {MARKER_NAMES[p]}" for p in parts)
                         + ".</li>")
    for ex in q.get("excluded_strides", []):
        items.append(f"<li>Excluded {ex['side']} stride at {ex['start_s']:.2f} s: {html.escape(ex['reason'])}</li>")
    for n in q.get("notes", []):
        items.append(f"<li>{html.escape(n)}</li>")
    return "<ul>" + "".join(items) + "</ul>"


CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:960px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}
td:first-child,th:first-child{text-align:left}h1{font-size:1.5em}h2{font-size:1.15em;margin-top:1.6em}
img,svg{max-width:100%;height:auto}.meta{color:#666;font-size:.9em}"""


#: The report page's manifest (cohort manifest columns of the trial) is this element; the
#: telerehab dispatcher replaces it by the manifest without the personal columns before upload.
MANIFEST_SPAN = '<span class="manifest">{}</span>'


def manifest_html(manifest: dict[str, Any]) -> str:
    """The report page's manifest element: ``' · column: value, ...'`` (escaped; empty for none)."""
    man = ", ".join(f"{k}: {v}" for k, v in manifest.items())
    return MANIFEST_SPAN.format(" · " + html.escape(man) if man else "")


def render_html(report: dict[str, Any], cycles: np.ndarray, markers: Markers | None, fmt: str = "png",
                dpi: int = 100, scene: Scene | None = None) -> str:
    """The self-contained report page of one trial (``scene``: the floor plane, see :func:`heel_coordinates`)."""
    figs = [knee_cycle_figure(report, cycles, dpi).html(fmt)]
    hf = heel_figure(report, markers, dpi, scene)
    if hf is not None:
        figs.append(hf.html(fmt) + (f'<p class="meta">{html.escape(hf.caption)}</p>' if hf.caption else ""))
    prov = report.get("provenance", {})
    n_cycles = [int(np.isfinite(cycles[k]).any(axis=-1).sum()) if cycles.size else 0 for k in range(2)]
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>Gait report {html.escape(report['trial'])}</title>
<style>{CSS}</style></head><body>
<h1>Gait report &mdash; trial {html.escape(report['trial'])}</h1>
<p class="meta">Subject {html.escape(str(report['subject']))}{manifest_html(report.get("manifest", {}))} ·
events: {html.escape(str(prov.get('events_method', '?')))} · analysis {html.escape(str(prov.get('analyze', '?')))}</p>
<h2>Knee angle over the gait cycle</h2>{figs[0]}
<p class="meta">Strides: left {n_cycles[0]}, right {n_cycles[1]}. 0 % and 100 %: heel strike of that foot; dashed line: its mean toe off; coloured band: ±1 SD over its strides (none for a single stride). Grey band: approximate healthy knee flexion (±1 SD) from published landmarks; not a lab-matched norm.</p>
<h2>Spatio-temporal parameters</h2>{spatiotemporal_table(report)}
{'<h2>Heel trajectories</h2>' + figs[1] if len(figs) > 1 else ''}
<h2>Data quality</h2>{quality_html(report)}
</body></html>"""


STEP_COLS = ["kind", "side", "start_s", "end_s", "duration_s", "length_m", "length_hs_m", "stance_s", "swing_s",
             "stance_pct", "swing_pct", "double_support_s", "double_support_pct", "knee_peak_flexion_deg"]


class ReportFolder(DispatchStage):
    """Local report folder: gait.json, report.html, C3D/TRC trajectories, CSV, cohort summary."""

    name = "report-folder"
    version = "8"  # 2: one legend below the knee panels (stride counts in the caption); 3: heel figure
    # over a cached background (rounded limits, fixed legend above the panels); gait.json one line per
    # item (json_text); PNG zlib level 3; 4: trajectories.c3d on the frame grid of the samples' real
    # times (dropped frames are invalid points, residual -1) at the trial's nominal rate, so the
    # EVENT times line up with the frames (write_c3d); 5: the C3D in X walking, Z up (was the
    # trajectories' own frame, the camera's Y down for image pipelines, read back with the knee
    # upside down) with POINT:X_SCREEN/Y_SCREEN; the TRC on the C3D's frame grid (dropped frames
    # are empty rows; was skipped); report.html's manifest in <span class="manifest"> (manifest_html);
    # 6: the heel figure's axes name their frame ("up (m)" was the camera's -Y, ~ -0.9 m at the floor,
    # for image pipelines); with the optional scene input, height above the floor (heel_coordinates)
    # 7: report.html for clinicians: the knee band is the sample SD as in gait.json (was the population SD,
    # 0.71 x as wide for two strides; no band for one stride); how to read the table (step side, lengths,
    # % of the cycle, the SI's sign); the data-quality list names the markers; the heel caption without
    # "clean stage"; cohort.html per subject, in visit order, headings with units, the report's decimals
    # 8: trajectories.trc rows end with a tab, as OpenSim writes them: OpenSim 4's reader refused every
    # file in which the last marker (L_TOE) was missing in some frame (exporters.trc_text)
    inputs: ClassVar = {"gait": Port(GaitResult), "markers": Port(Markers, "filled trajectories to export",
                                                                   optional=True),
                        "scene": Port(Scene, "floor plane (clean stage): heel heights above the floor",
                                      optional=True)}

    class Config(StageConfig):
        subdir: str = Field("", description="folder under the run's output folder for the reports ('' = the output folder)")
        figure_format: Literal["png", "svg"] = Field("png", description="embedded figure format")
        dpi: int = Field(100, description="resolution of PNG figures, dots per inch")
        export_c3d: bool = Field(True, description="write trajectories.c3d with EVENT parameters")
        export_trc: bool = Field(True, description="write trajectories.trc")
        c3d_frame: Literal["walking-z-up", "native"] = Field(
            "walking-z-up", description="frame of trajectories.c3d: walking-z-up = X walking direction, Z up "
            "(the C3D convention); native = the trajectories' own frame (version 4; camera: X right, Y down), "
            "now with POINT:X_SCREEN/Y_SCREEN naming its axes")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def _root(self, out_dir: Path | None) -> Path:
        if out_dir is None:
            raise RuntimeError("report-folder needs the run's output folder (ctx.out_dir is None)")
        return Path(out_dir) / self.config.subdir if self.config.subdir else Path(out_dir)

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        gait: GaitResult = inputs["gait"]  # type: ignore[assignment]
        markers: Markers | None = inputs.get("markers")  # type: ignore[assignment]
        scene: Scene | None = inputs.get("scene")  # type: ignore[assignment]
        report = GaitReport.model_validate(gait.report).model_dump(mode="json")
        folder = self._root(ctx.out_dir) / ctx.trial.trial_id
        items: list[dict[str, Any]] = []

        def rec(path: Path, kind: str) -> None:
            items.append({"kind": kind, "path": str(path), "bytes": path.stat().st_size})

        rec(write_atomic(folder / "gait.json", json_text(report)), "gait.json")
        rows = [{"kind": "step", **s} for s in report["steps"]] + [{"kind": "stride", **s} for s in report["strides"]]
        rec(write_atomic(folder / "spatiotemporal.csv", csv_text(rows, STEP_COLS)), "csv")
        cycles = np.asarray(gait.cycle_knee_deg)
        rec(write_atomic(folder / "report.html", render_html(report, cycles, markers, self.config.figure_format,
                                                             self.config.dpi, scene)), "html")
        if markers is not None and markers.position_m.shape[0] > 1:
            t = np.asarray(markers.time_s)
            # nominal rate for the C3D frame grid / TRC header: the trial's frame rate where the
            # sample times agree with it (a median of jittered intervals is off by ~0.1 %, a
            # frame of drift over a 30 s trial), else the median sample interval
            rate = float(1.0 / np.median(np.diff(t)))
            if abs(ctx.trial.frame_rate_hz / rate - 1.0) < 0.02:
                rate = float(ctx.trial.frame_rate_hz)
            if self.config.export_c3d:
                if self.config.c3d_frame == "native":
                    pos_c3d, screen = markers.position_m, {"x_screen": markers.progression_axis,
                                                           "y_screen": markers.vertical_axis}
                else:
                    pos_c3d = to_walking_z_up_frame(markers.position_m, markers.vertical_axis,
                                                    markers.progression_axis)
                    screen = {"x_screen": "+X", "y_screen": "+Z"}
                rec(write_c3d(folder / "trajectories.c3d", list(markers.labels), t, pos_c3d, report["events"],
                              rate, **screen), "c3d")
            if self.config.export_trc:
                pos_os = to_opensim_frame(markers.position_m, markers.vertical_axis, markers.progression_axis)
                grid, grid_t, grid_rate = grid_samples(t, pos_os, rate)  # the C3D's frames
                rec(write_atomic(folder / "trajectories.trc", trc_text(list(markers.labels), grid_t, grid,
                                                                       grid_rate, "trajectories.trc")), "trc")
        return {"receipt": DispatchReceipt(destination=str(folder), items=items)}

    def finalize_cohort(self, out_dir: Path, receipts: list[tuple[TrialInfo, DispatchReceipt]],
                        failures: list[dict[str, str]] | None = None) -> list[str]:
        """``cohort_summary.csv`` / ``.json`` and ``cohort.html``: one row per reported trial, and the
        trials the run could not report (``failures``: trial, subject, node, error), so that a cohort with a
        failed trial does not read as complete (before, they were left out). Returns a note per trial
        reported without a complete stride (:func:`empty_report_note`)."""
        failed = [{"trial": f.get("trial", ""), "subject": f.get("subject", ""), "node": f.get("node", ""),
                   "error": f.get("error", "")} for f in failures or []]
        rows = []
        notes: list[str] = []
        for info, rc in receipts:
            gj = next((Path(i["path"]) for i in rc.items if i.get("kind") == "gait.json"), None)
            if gj is None or not gj.is_file():
                continue
            rep = json.loads(gj.read_text())
            rows.append(cohort_row(info, rep))
            if (note := empty_report_note(info.trial_id, rep, gj.parent / "report.html")) is not None:
                notes.append(note)
        root = self._root(out_dir)
        rows.sort(key=cohort_order)
        cols = ["trial", "subject", *sorted({k for r in rows for k in r.get("manifest", {})}), *COHORT_COLS]
        flat = [{**r, **r.get("manifest", {})} for r in rows]
        # a failed trial is a row with its error and no values (spreadsheets show it where it belongs)
        csv_cols = [*cols, "error"] if failed else cols
        write_atomic(root / "cohort_summary.csv", csv_text(flat + [{"trial": f["trial"], "subject": f["subject"],
                                                                    "error": f"{f['node']}: {f['error']}"}
                                                                   for f in failed], csv_cols))
        write_atomic(root / "cohort_summary.json", json_text({"trials": rows, "not_reported": failed}))
        write_atomic(root / "cohort.html", cohort_html(cols, flat, failed))
        return notes


def empty_report_note(trial_id: str, rep: dict[str, Any], report_html: Path) -> str | None:
    """What the run tells the user about a trial whose report has no complete stride, or None. A
    recording with no marker in view (the Azure Kinect sample: a mug) ran to exit 0 with empty
    reports, and only gait.json's quality notes said why."""
    if rep.get("strides"):
        return None
    found = (rep.get("quality") or {}).get("markers_found") or {}
    if found and not any(found.values()):
        return (f"{trial_id}: no marker was identified in any frame, so there are no gait measures (a walk "
                f"past the camera with the markers on? `kinegait inspect` draws the detections of a frame)")
    n_steps = len(rep.get("steps") or [])
    return (f"{trial_id}: no complete stride ({n_steps} step{'' if n_steps == 1 else 's'}): stride, stance and "
            f"swing are unavailable; {report_html} says which markers were found")


def _trials(n: int) -> str:
    return f"{n} trial" if n == 1 else f"{n} trials"


def _natural(text: str) -> tuple[Any, ...]:
    """Sort key of a text with numbers in it: visit '2' before '10', 'S2_T9' before 'S2_T10'."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", text))


def cohort_order(row: dict[str, Any]) -> tuple[Any, ...]:
    """The cohort's row order: per subject, then by visit date and visit, then trial. The run's order
    (the manifest's, or the order the trials were given in) mixed patients and put visit 10 before 2."""
    man = row.get("manifest", {})
    return (_natural(str(row.get("subject", ""))), str(man.get("visit_date", "")), _natural(str(man.get("visit", ""))),
            _natural(str(row.get("trial", ""))))


#: cohort.html's column headings and decimals (the trial report's rules: lengths and times 3, % and
#: degrees 1, speed 2), and a scale to apply (the filled fraction is shown in %); the CSV and JSON keep
#: the plain column names and full values
COHORT_HEADINGS: dict[str, tuple[str, int, float]] = {
    "n_steps": ("Steps", 0, 1.0), "n_strides": ("Strides", 0, 1.0),
    "cadence_steps_per_min": ("Cadence (steps/min)", 1, 1.0), "speed_m_per_s": ("Speed (m/s)", 2, 1.0),
    "step_length_m": ("Step length (m)", 3, 1.0), "stride_length_m": ("Stride length (m)", 3, 1.0),
    "stride_time_s": ("Stride time (s)", 3, 1.0), "stance_pct": ("Stance (% cycle)", 1, 1.0),
    "swing_pct": ("Swing (% cycle)", 1, 1.0), "double_support_pct": ("Double support (% cycle)", 1, 1.0),
    "si_step_length_pct": ("SI step length (%)", 1, 1.0), "si_stance_pct": ("SI stance (%)", 1, 1.0),
    "knee_peak_L_deg": ("Knee peak flexion L (deg)", 1, 1.0), "knee_peak_R_deg": ("Knee peak flexion R (deg)", 1, 1.0),
    "excluded_strides": ("Strides excluded", 0, 1.0), "filled_fraction": ("Gap-filled positions (%)", 1, 100.0),
}


def cohort_html(cols: list[str], flat: list[dict[str, Any]], failed: list[dict[str, str]]) -> str:
    """cohort.html: one table, a heading row per subject (rows in :func:`cohort_order`), clinical column
    headings with units and the trial report's decimals, and the trials the run could not report."""
    head = "".join(f"<th>{html.escape(COHORT_HEADINGS.get(c, (c,))[0])}</th>" for c in cols)
    body = []
    for i, r in enumerate(flat):
        subject = str(r.get("subject", ""))
        if i == 0 or subject != str(flat[i - 1].get("subject", "")):
            n = sum(1 for x in flat if str(x.get("subject", "")) == subject)
            body.append(f'<tr class="subject"><th colspan="{len(cols)}">Subject {html.escape(subject)} '
                        f"({_trials(n)})</th></tr>")
        cells = []
        for c in cols:
            v = r.get(c)
            if c in COHORT_HEADINGS and isinstance(v, int | float) and not isinstance(v, bool):
                _, nd, scale = COHORT_HEADINGS[c]
                text = _fmt(float(v) * scale, nd)
            else:
                text = html.escape("" if v is None else str(v))
            if c == "trial":
                text = f'<a href="{html.escape(str(v))}/report.html">{text}</a>'
            cells.append(f"<td>{text}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    missing = ""
    if failed:
        items = "".join(f"<tr><td>{html.escape(f['trial'])}</td><td>{html.escape(f['subject'])}</td>"
                        f"<td>{html.escape(f['node'])}</td><td>{html.escape(f['error'])}</td></tr>" for f in failed)
        missing = (f"<h2>Not reported ({_trials(len(failed))})</h2><table><tr><th>trial</th><th>subject</th>"
                   f"<th>failed at</th><th>error</th></tr>{items}</table>")
    title = _trials(len(flat)) + (f", {len(failed)} not reported" if failed else "")
    note = ('<p class="meta">Means over each trial\'s steps and strides; knee peak flexion per side. SI = (R - L) / '
            "(0.5 (R + L)) x 100: positive when the right value is the larger. Strides excluded: see each trial's "
            "report (the last stride of each foot, cut by the recording's end, is among them). "
            "cohort_summary.csv has every value unrounded.</p>")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>Cohort summary</title><style>{CSS}"
            f"{COHORT_CSS}</style></head><body><h1>Cohort summary ({title})</h1>{note}"
            f"<table><tr>{head}</tr>{''.join(body)}</table>{missing}</body></html>")


#: the cohort table is wider than a report page: let it use the window, headings wrap
COHORT_CSS = "body{max-width:none}th{white-space:normal;vertical-align:bottom}tr.subject th{text-align:left;background:#eee}"


COHORT_COLS = ["n_steps", "n_strides", "cadence_steps_per_min", "speed_m_per_s", "step_length_m", "stride_length_m",
               "stride_time_s", "stance_pct", "swing_pct", "double_support_pct", "si_step_length_pct",
               "si_stance_pct", "knee_peak_L_deg", "knee_peak_R_deg", "excluded_strides", "filled_fraction"]


def cohort_row(info: TrialInfo, rep: dict[str, Any]) -> dict[str, Any]:
    s = rep.get("summary", {})
    ps = s.get("per_side", {})
    m = lambda k: (s.get(k) or {}).get("mean")  # noqa: E731
    return {"trial": info.trial_id, "subject": info.subject_id, "manifest": dict(info.manifest),
            "n_steps": len(rep.get("steps", [])), "n_strides": len(rep.get("strides", [])),
            "cadence_steps_per_min": s.get("cadence_steps_per_min"), "speed_m_per_s": s.get("speed_m_per_s"),
            "step_length_m": m("step_length_m"), "stride_length_m": m("stride_length_m"),
            "stride_time_s": m("stride_time_s"), "stance_pct": m("stance_pct"), "swing_pct": m("swing_pct"),
            "double_support_pct": m("double_support_pct"),
            "si_step_length_pct": s.get("symmetry_index_pct", {}).get("step_length_m"),
            "si_stance_pct": s.get("symmetry_index_pct", {}).get("stance_pct"),
            "knee_peak_L_deg": ps.get("knee_peak_flexion_deg", {}).get("L", {}).get("mean"),
            "knee_peak_R_deg": ps.get("knee_peak_flexion_deg", {}).get("R", {}).get("mean"),
            "excluded_strides": len(rep.get("quality", {}).get("excluded_strides", [])),
            "filled_fraction": rep.get("quality", {}).get("filled_fraction")}
