"""Dispatch: a local report folder per trial and a cohort summary.

Per trial, under ``<out>/<trial-id>/``: ``gait.json`` (the GaitReport), a self-contained
``report.html`` (figures embedded as base64 PNG or inline SVG, no network needed),
``spatiotemporal.csv`` (steps and strides), ``trajectories.c3d`` (labelled filled trajectories
in mm, EVENT Foot Strike / Foot Off, via ezc3d, in the trajectories' own frame) and
``trajectories.trc`` (OpenSim: mm, X walking direction, Y up). After all
trials, ``finalize_cohort`` writes ``cohort_summary.csv``, ``cohort_summary.json`` and
``cohort.html`` in ``<out>/``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import warnings
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from kinegait.stages.common.exporters import csv_text, to_opensim_frame, trc_text, write_atomic, write_c3d
from kinegait.stages.common.sagittal import sagittal
from pydantic import Field
from scipy.interpolate import PchipInterpolator

from kinegait.artifacts import Artifact, DispatchReceipt, GaitResult, Markers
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


def _figure_html(fig: Any, fmt: str, dpi: int) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format=fmt, dpi=dpi)
    plt.close(fig)
    if fmt == "svg":
        return buf.getvalue().decode("utf-8").split("?>", 1)[-1]
    return f'<img alt="figure" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">'


def knee_cycle_figure(report: dict[str, Any], cycles: np.ndarray) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    mean_n, sd_n = normative_knee(cycles.shape[-1] if cycles.size else 101)
    pct = np.linspace(0, 100, mean_n.size)
    toe_off = {s: report["summary"].get("per_side", {}).get("stance_pct", {}).get(s, {}).get("mean") for s in "LR"}
    for ax, (k, side) in zip(axes, enumerate("LR"), strict=True):
        ax.fill_between(pct, mean_n - sd_n, mean_n + sd_n, color="0.85", label="healthy (approx.) ±1 SD")
        c = cycles[k] if cycles.size else np.zeros((0, 101))
        c = c[np.isfinite(c).any(axis=1)] if c.size else c
        if c.shape[0]:
            ax.plot(pct, c.T, color=SIDE_COLOURS[side], alpha=0.25, lw=0.8)
        if c.shape[0]:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                m = np.nanmean(c, axis=0)
                sd = np.nanstd(c, axis=0)
            ax.fill_between(pct, m - sd, m + sd, color=SIDE_COLOURS[side], alpha=0.2)
            ax.plot(pct, m, color=SIDE_COLOURS[side], lw=2, label=f"{side} mean ({c.shape[0]} strides)")
        if toe_off[side] is not None:
            ax.axvline(toe_off[side], color=SIDE_COLOURS[side], ls="--", lw=1, label="toe off")
        ax.set_title(f"{'Left' if side == 'L' else 'Right'} knee")
        ax.set_xlabel("gait cycle (%)")
        ax.set_xlim(0, 100)
        ax.legend(fontsize=7, loc="upper left")
    axes[0].set_ylabel("knee flexion (deg)")
    return fig


def heel_figure(report: dict[str, Any], markers: Markers | None) -> Any | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if markers is None or markers.position_m.shape[0] == 0:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(9, 4.6), sharex=True)
    t = np.asarray(markers.time_s)
    h, v = sagittal(markers.position_m, markers.vertical_axis, markers.progression_axis)
    filled = np.asarray(markers.filled)
    for side in "LR":
        for part in ("HEE", "ANK"):
            name = f"{side}_{part}"
            if name in markers.labels and np.isfinite(h[:, markers.labels.index(name)]).any():
                j = markers.labels.index(name)
                for ax, y in ((axes[0], h[:, j]), (axes[1], v[:, j])):
                    ax.plot(t, y, color=SIDE_COLOURS[side], lw=1.2, label=f"{name}")
                    if filled[:, j].any():
                        ax.plot(t[filled[:, j]], y[filled[:, j]], "o", ms=2.5, color="orange",
                                label="filled" if side == "L" else None)
                break
    for side in "LR":
        for kind, ls in (("heel_strike", "-"), ("toe_off", ":")):
            ts = [e["time_s"] for e in report.get("events", []) if e["side"] == side and e["kind"] == kind]
            for ax in axes:  # one line collection per side and kind: fast to draw
                ax.vlines(ts, 0, 1, transform=ax.get_xaxis_transform(), colors=SIDE_COLOURS[side], lw=0.8,
                          linestyles=ls)
    axes[0].set_ylabel("forward (m)")
    axes[1].set_ylabel("up (m)")
    axes[1].set_xlabel("time (s) (heel strike: solid line, toe off: dotted)")
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    axes[0].legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper left")
    axes[0].set_title("Heel trajectories and detected events")
    return fig


def _fmt(x: Any, nd: int = 2) -> str:
    return "&ndash;" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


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
    return overall + f"<table>{head}{''.join(rows)}</table>"


def quality_html(report: dict[str, Any]) -> str:
    q = report["quality"]
    items = [f"<li>Filled samples: {100 * q.get('filled_fraction', 0):.1f} % of present marker samples.</li>"]
    found = q.get("markers_found", {})
    if found:
        low = [f"{k} {100 * v:.0f} %" for k, v in found.items() if v < 0.95]
        items.append("<li>Markers seen in fewer than 95 % of frames: " + (html.escape(", ".join(low)) or "none") + "</li>")
    for ex in q.get("excluded_strides", []):
        items.append(f"<li>Excluded {ex['side']} stride at {ex['start_s']:.2f} s: {html.escape(ex['reason'])}</li>")
    for n in q.get("notes", []):
        items.append(f"<li>{html.escape(n)}</li>")
    return "<ul>" + "".join(items) + "</ul>"


CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:960px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}
td:first-child,th:first-child{text-align:left}h1{font-size:1.5em}h2{font-size:1.15em;margin-top:1.6em}
img,svg{max-width:100%;height:auto}.meta{color:#666;font-size:.9em}"""


def render_html(report: dict[str, Any], cycles: np.ndarray, markers: Markers | None, fmt: str = "png",
                dpi: int = 110) -> str:
    """The self-contained report page of one trial."""
    figs = [_figure_html(knee_cycle_figure(report, cycles), fmt, dpi)]
    hf = heel_figure(report, markers)
    if hf is not None:
        figs.append(_figure_html(hf, fmt, dpi))
    man = ", ".join(f"{k}: {v}" for k, v in report.get("manifest", {}).items())
    prov = report.get("provenance", {})
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>Gait report {html.escape(report['trial'])}</title>
<style>{CSS}</style></head><body>
<h1>Gait report &mdash; trial {html.escape(report['trial'])}</h1>
<p class="meta">Subject {html.escape(str(report['subject']))}{' · ' + html.escape(man) if man else ''} ·
events: {html.escape(str(prov.get('events_method', '?')))} · analysis {html.escape(str(prov.get('analyze', '?')))}</p>
<h2>Knee angle over the gait cycle</h2>{figs[0]}
<p class="meta">Grey band: approximate healthy knee flexion (±1 SD) from published landmarks; not a lab-matched norm.</p>
<h2>Spatio-temporal parameters</h2>{spatiotemporal_table(report)}
{'<h2>Heel trajectories</h2>' + figs[1] if len(figs) > 1 else ''}
<h2>Data quality</h2>{quality_html(report)}
</body></html>"""


STEP_COLS = ["kind", "side", "start_s", "end_s", "duration_s", "length_m", "length_hs_m", "stance_s", "swing_s",
             "stance_pct", "swing_pct", "double_support_s", "double_support_pct", "knee_peak_flexion_deg"]


class ReportFolder(DispatchStage):
    """Local report folder: gait.json, report.html, C3D/TRC trajectories, CSV, cohort summary."""

    name = "report-folder"
    version = "1"
    inputs: ClassVar = {"gait": Port(GaitResult), "markers": Port(Markers, "filled trajectories to export",
                                                                   optional=True)}

    class Config(StageConfig):
        subdir: str = Field("", description="folder under the run's output folder for the reports ('' = the output folder)")
        figure_format: Literal["png", "svg"] = Field("png", description="embedded figure format")
        dpi: int = Field(110, description="resolution of PNG figures, dots per inch")
        export_c3d: bool = Field(True, description="write trajectories.c3d with EVENT parameters")
        export_trc: bool = Field(True, description="write trajectories.trc")

    def _root(self, out_dir: Path | None) -> Path:
        if out_dir is None:
            raise RuntimeError("report-folder needs the run's output folder (ctx.out_dir is None)")
        return Path(out_dir) / self.config.subdir if self.config.subdir else Path(out_dir)

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        gait: GaitResult = inputs["gait"]  # type: ignore[assignment]
        markers: Markers | None = inputs.get("markers")  # type: ignore[assignment]
        report = GaitReport.model_validate(gait.report).model_dump(mode="json")
        folder = self._root(ctx.out_dir) / ctx.trial.trial_id
        items: list[dict[str, Any]] = []

        def rec(path: Path, kind: str) -> None:
            items.append({"kind": kind, "path": str(path), "bytes": path.stat().st_size})

        rec(write_atomic(folder / "gait.json", json.dumps(report, indent=1)), "gait.json")
        rows = [{"kind": "step", **s} for s in report["steps"]] + [{"kind": "stride", **s} for s in report["strides"]]
        rec(write_atomic(folder / "spatiotemporal.csv", csv_text(rows, STEP_COLS)), "csv")
        cycles = np.asarray(gait.cycle_knee_deg)
        rec(write_atomic(folder / "report.html", render_html(report, cycles, markers, self.config.figure_format,
                                                             self.config.dpi)), "html")
        if markers is not None and markers.position_m.shape[0] > 1:
            t = np.asarray(markers.time_s)
            rate = float(1.0 / np.median(np.diff(t)))
            if self.config.export_c3d:
                rec(write_c3d(folder / "trajectories.c3d", list(markers.labels), t, markers.position_m,
                              report["events"], rate), "c3d")
            if self.config.export_trc:
                pos_os = to_opensim_frame(markers.position_m, markers.vertical_axis, markers.progression_axis)
                rec(write_atomic(folder / "trajectories.trc", trc_text(list(markers.labels), t, pos_os, rate,
                                                                       "trajectories.trc")), "trc")
        return {"receipt": DispatchReceipt(destination=str(folder), items=items)}

    def finalize_cohort(self, out_dir: Path, receipts: list[tuple[TrialInfo, DispatchReceipt]]) -> None:
        rows = []
        for info, rc in receipts:
            gj = next((Path(i["path"]) for i in rc.items if i.get("kind") == "gait.json"), None)
            if gj is None or not gj.is_file():
                continue
            rep = json.loads(gj.read_text())
            rows.append(cohort_row(info, rep))
        root = self._root(out_dir)
        cols = ["trial", "subject", *sorted({k for r in rows for k in r.get("manifest", {})}), *COHORT_COLS]
        flat = [{**r, **r.get("manifest", {})} for r in rows]
        write_atomic(root / "cohort_summary.csv", csv_text(flat, cols))
        write_atomic(root / "cohort_summary.json", json.dumps({"trials": rows}, indent=1))
        head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
        body = []
        for r in flat:
            cells = []
            for c in cols:
                v = r.get(c)
                text = _fmt(v, 3) if isinstance(v, float) else html.escape("" if v is None else str(v))
                if c == "trial":
                    text = f'<a href="{html.escape(str(v))}/report.html">{text}</a>'
                cells.append(f"<td>{text}</td>")
            body.append("<tr>" + "".join(cells) + "</tr>")
        write_atomic(root / "cohort.html", f"<!doctype html><html><head><meta charset='utf-8'><title>Cohort summary"
                     f"</title><style>{CSS}</style></head><body><h1>Cohort summary ({len(rows)} trials)</h1>"
                     f"<table><tr>{head}</tr>{''.join(body)}</table></body></html>")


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
