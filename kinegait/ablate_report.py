"""Ablation outputs: tidy tables (Parquet via pyarrow, and CSV), a JSON record and a
self-contained HTML summary with embedded matplotlib plots (no network access needed).

Files (in the ablation's output folder, each written under a temporary name and renamed):
``results.parquet|csv`` (one row per trial x variant x metric), ``summary.parquet|csv``
(per variant and metric: n, mean, SD, 95 % CI), ``comparisons.parquet|csv`` (paired tests
against the base variant), ``ablation.json`` (variants, factors, union pipeline, failures) and
``report.html``.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from kinegait.ablate import Ablation, AblationResult


def _atomic(path: Path, write: Any) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)
    return path


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(k for r in rows for k in r))


def write_table(rows: list[dict[str, Any]], stem: Path, columns: list[str]) -> dict[str, Path]:
    """``stem``.parquet and ``stem``.csv of ``rows`` (missing values empty / null)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns + [c for c in _columns(rows) if c not in columns]
    data = {c: [r.get(c) for r in rows] for c in cols}
    table = pa.table({c: pa.array(v, type=_arrow_type(v)) for c, v in data.items()})
    out = {"parquet": _atomic(stem.with_suffix(".parquet"), lambda p: pq.write_table(table, p))}

    def write_csv(p: Path) -> None:
        with p.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])

    out["csv"] = _atomic(stem.with_suffix(".csv"), write_csv)
    return out


def _arrow_type(values: list[Any]) -> Any:
    import pyarrow as pa

    kinds = {type(v) for v in values if v is not None}
    if kinds <= {bool} and kinds:
        return pa.bool_()
    if kinds <= {int} and kinds:
        return pa.int64()
    if kinds <= {int, float} and kinds:
        return pa.float64()
    return pa.string()


RESULT_COLUMNS = ["trial", "subject", "variant", "variant_label", "metric", "value", "reference", "unit",
                  "measured", "expected"]
SUMMARY_COLUMNS = ["variant", "variant_label", "metric", "reference", "unit", "n", "mean", "sd", "ci_low", "ci_high"]
COMPARISON_COLUMNS = ["variant", "variant_label", "metric", "reference", "unit", "compared_to", "n_pairs",
                      "mean_diff", "sd_diff", "ci_low", "ci_high", "wilcoxon_w", "p", "p_holm", "significant",
                      "rank_biserial", "cohens_dz"]


def write_outputs(abl: Ablation, res: AblationResult) -> dict[str, Path]:
    out = Path(res.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    for name, rows, cols in (("results", res.rows, RESULT_COLUMNS), ("summary", res.summary, SUMMARY_COLUMNS),
                             ("comparisons", res.comparisons, COMPARISON_COLUMNS)):
        for fmt, p in write_table(rows, out / name, cols).items():
            files[f"{name}.{fmt}"] = p
    record = {
        "ablation": abl.name, "spec": abl.file, "base": abl.base_file, "design": abl.design,
        "metrics": {"set": abl.metrics.set, "nodes": abl.metrics.nodes, "with": abl.metrics.params},
        "factors": [{"key": f.key, "node": f.node, "param": f.param, "levels": list(f.levels)} for f in abl.factors],
        "variants": [{"id": v.id, "label": v.label, "choices": v.choices, "nodes": v.nodes, "roles": abl.roles(v)}
                     for v in abl.variants],
        "left_out": abl.dropped, "union": abl.union.resolved, "trials": len(abl.trials),
        "seconds": res.seconds, "timings": res.timings, "run_id": res.run.run_id, "run_report": str(res.run.report_path),
        "task_failures": [{k: f.get(k) for k in ("trial", "node", "error", "traceback")} for f in res.run.failures],
        "unmeasured": res.failures,
    }
    files["ablation.json"] = _atomic(out / "ablation.json",
                                     lambda p: p.write_text(json.dumps(record, indent=2, default=str)))
    files["report.html"] = _atomic(out / "report.html", lambda p: p.write_text(render_html(abl, res)))
    return files


# ------------------------------------------------------------------------------ HTML
def _figure(width_in: float, height_in: float) -> Any:
    """A matplotlib Figure on an Agg canvas, without pyplot (no figure manager, nothing to close)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Any) -> str:
    # fixed margins (set by the callers) instead of bbox_inches="tight", which draws twice
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def variant_names(rows: list[dict[str, Any]], variants: list[str],
                  labels: dict[str, str] | None = None) -> dict[str, str]:
    """Display name per variant id: the id and what the variant changes versus the base
    (``v2: events.with.min_stance_s=0.3``); the base variant is ``base``. ``labels`` (id -> what
    it changes) default to the rows' ``variant_label``."""
    got = dict(labels or {})
    for r in rows:
        got.setdefault(r["variant"], r.get("variant_label") or "")
    out = {}
    for v in variants:
        lab = got.get(v, "")
        out[v] = v if not lab or lab == v else f"{v}: {lab}"
    return out


def distribution_plot(rows: list[dict[str, Any]], metric: str, variants: list[str],
                      labels: dict[str, str] | None = None) -> str | None:
    """Box plot with the individual trials per variant of one metric (PNG data URI), one
    horizontal box per variant named by its id and what it changes (``variant_names``)."""
    data = [[r["value"] for r in rows if r["metric"] == metric and r["variant"] == v and r["value"] is not None]
            for v in variants]
    if not any(data):
        return None
    names = variant_names(rows, variants, labels)
    keep = [(v, d) for v, d in zip(variants, data, strict=True) if d]
    ticks = [_wrap(names[v]) for v, _ in keep]
    n_lines = sum(t.count("\n") + 1 for t in ticks)
    longest = max(len(line) for t in ticks for line in t.split("\n"))
    label_in = min(5.0, 0.07 * longest + 0.2)  # room for the variant names left of the axes, inches
    width, height = 4.5 + label_in, max(2.4, 0.3 * len(keep) + 0.14 * n_lines + 0.9)
    fig = _figure(width, height)
    ax = fig.subplots()
    fig.subplots_adjust(left=(label_in + 0.1) / width, right=1 - 0.15 / width, top=1 - 0.15 / height,
                        bottom=0.55 / height)
    # the first variant (the base) on top, as in the tables
    pos = list(range(len(keep), 0, -1))
    ax.boxplot([d for _, d in keep], positions=pos, orientation="horizontal", showfliers=False)
    rng = np.random.default_rng(0)
    for y, (_, d) in zip(pos, keep, strict=True):
        ax.plot(d, y + rng.uniform(-0.15, 0.15, len(d)), ".", alpha=0.5, color="C0")
    ax.set_yticks(pos, ticks, fontsize=8)
    unit = next((r["unit"] for r in rows if r["metric"] == metric and r.get("unit")), "")
    ax.set_xlabel(f"{metric}" + (f" ({unit})" if unit else ""))
    ax.grid(alpha=0.3)
    return _png(fig)


def _wrap(name: str, width: int = 60) -> str:
    """A variant name broken after its id and between factors when longer than ``width`` characters."""
    if len(name) <= width:
        return name
    vid, _, rest = name.partition(": ")
    lines, cur = [vid + ":"], ""
    for part in rest.split(", "):
        cand = f"{cur}, {part}" if cur else part
        if cur and len(cand) > width:
            lines.append(cur + ",")
            cur = part
        else:
            cur = cand
    lines.append(cur)
    return "\n".join(lines)


def bland_altman_plot(rows: list[dict[str, Any]], metric: str, variants: list[str],
                      labels: dict[str, str] | None = None) -> str | None:
    """Bland-Altman plots (measured - truth against their mean; bias and 95 % limits of agreement)
    of one metric, one panel per variant named by its id and what it changes (PNG data URI);
    None without measured/expected pairs."""
    from matplotlib.ticker import MaxNLocator

    names = variant_names(rows, variants, labels)

    panels = []
    for v in variants:
        pairs = [(r["measured"], r["expected"]) for r in rows if r["metric"] == metric and r["variant"] == v
                 and r.get("measured") is not None and r.get("expected") is not None]
        if pairs:
            panels.append((v, np.array(pairs, float)))
    if not panels:
        return None
    ncol = min(4, len(panels))
    nrow = (len(panels) + ncol - 1) // ncol
    fig = _figure(3.2 * ncol, 2.8 * nrow)
    axes = fig.subplots(nrow, ncol, squeeze=False, sharey=True)
    fig.subplots_adjust(left=0.08, right=0.98, top=1 - 0.1 / (2.8 * nrow), bottom=0.55 / (2.8 * nrow),
                        wspace=0.12, hspace=0.3)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (v, pts) in zip(axes.flat, panels, strict=False):
        mean = pts.mean(axis=1)
        diff = pts[:, 0] - pts[:, 1]
        bias = float(diff.mean())
        sd = float(diff.std(ddof=1)) if diff.size > 1 else 0.0
        ax.plot(mean, diff, "o", ms=3, alpha=0.7)
        ax.axhline(bias, color="k", lw=1)
        for s in (-1.96, 1.96):
            ax.axhline(bias + s * sd, color="k", ls="--", lw=0.8)
        # a text inside the panel, not a title: title placement measures every tick label again
        ax.text(0.02, 0.98, f"{_wrap(names[v], 40)}\nbias {bias:.3g}, LoA +/-{1.96 * sd:.3g}", transform=ax.transAxes,
                fontsize=7, va="top", ha="left", bbox={"facecolor": "white", "alpha": 0.7, "lw": 0})
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_locator(MaxNLocator(5))
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("measured - truth")
    quantity = metric.replace("_abs_error", "").replace("_abs_diff", "")  # step_length_abs_error_m -> step_length_m
    fig.supxlabel(f"mean of measured and truth ({quantity})", fontsize=9)
    return _png(fig)


def _num(x: Any) -> str:
    if x is None:
        return ""
    if isinstance(x, bool):
        return "yes" if x else ""
    if isinstance(x, float):
        return f"{x:.4g}"
    return html.escape(str(x))


#: Column headers of the HTML tables where the column's name is not self-explanatory.
HEADERS = {"variant_label": "changes vs base"}


def _table(rows: list[dict[str, Any]], cols: list[str]) -> str:
    head = "".join(f"<th>{html.escape(HEADERS.get(c, c))}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_num(r.get(c))}</td>" for c in cols) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


CSS = """body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;font-size:12px;
margin:1em 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#eee}
td:first-child,td:nth-child(2){text-align:left}img{max-width:100%}h2{border-bottom:1px solid #ccc}"""


def render_html(abl: Ablation, res: AblationResult) -> str:
    variants = [v.id for v in abl.variants]
    labels = {v.id: v.label for v in abl.variants}
    metrics = list(dict.fromkeys(r["metric"] for r in res.rows))
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>Ablation {html.escape(abl.name)}</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>Ablation {html.escape(abl.name)}</h1>",
             f"<p>{html.escape(abl.description)}</p>" if abl.description else "",
             f"<p>Base pipeline <code>{html.escape(abl.base_file)}</code>, design {abl.design}, "
             f"{len(abl.variants)} variants, {len(abl.trials)} trials, metric set <code>{html.escape(abl.metrics.set)}"
             f"</code>; run {res.run.run_id} took {res.seconds:.1f} s.</p>",
             "<h2>Variants</h2>",
             _table([{"variant": v.id, "variant_label": v.label, "own nodes": ", ".join(v.own_nodes()) or "-"}
                     for v in abl.variants], ["variant", "variant_label", "own nodes"]),
             "<h2>Summary (mean, SD, 95 % CI per variant)</h2>", _table(res.summary, SUMMARY_COLUMNS),
             "<h2>Paired comparisons with the base variant</h2>",
             "<p>Differences variant - base over the trials both measured; Wilcoxon signed-rank test, "
             "rank-biserial correlation, Cohen's d<sub>z</sub>; p-values Holm-corrected over all comparisons.</p>",
             _table(res.comparisons, COMPARISON_COLUMNS)]
    parts.append("<h2>Distributions per variant</h2>")
    for m in metrics:
        img = distribution_plot(res.rows, m, variants, labels)
        if img:
            parts.append(f"<h3>{html.escape(m)}</h3><img alt='{html.escape(m)}' src='{img}'>")
    ba = [(m, bland_altman_plot(res.rows, m, variants, labels)) for m in metrics]
    if any(img for _, img in ba):
        parts.append("<h2>Bland-Altman against the truth</h2>")
        for m, img in ba:
            if img:
                parts.append(f"<h3>{html.escape(m)}</h3><img alt='Bland-Altman {html.escape(m)}' src='{img}'>")
    if res.failures or res.run.failures:
        parts.append("<h2>Not measured</h2>")
        parts.append(_table(res.failures, ["trial", "variant", "reason"]))
        parts.append(_table(res.run.failures, ["trial", "node", "error"]))
    parts.append("</body></html>")
    return "\n".join(parts)
