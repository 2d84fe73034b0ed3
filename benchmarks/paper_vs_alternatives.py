"""The provided ablation, pipelines/ablations/paper-vs-alternatives.yaml, on a simulated cohort.

Simulates a cohort (``kinegait simulate cohort``; or uses ``--cohort MANIFEST``), runs the
ablation on a LocalCluster (incremental: a rerun on the same ``--out`` reuses every finished
node), and prints per variant the mean of each gait metric against the simulator's truth and
the paired comparison with the paper's method (Holm-corrected Wilcoxon p). Writes
benchmarks/results/paper_vs_alternatives.json (and the ablation's own tables and report.html
in ``--out``).

    python benchmarks/paper_vs_alternatives.py [--subjects 5] [--trials 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SPEC = REPO / "pipelines" / "ablations" / "paper-vs-alternatives.yaml"
METRICS = ["event_f1", "hs_timing_abs_error_s", "to_timing_abs_error_s", "step_length_abs_error_m",
           "stride_length_abs_error_m", "stride_time_abs_error_s", "stance_abs_error_pct", "knee_rmse_deg"]
SHORT = {"event_f1": "event F1", "hs_timing_abs_error_s": "HS err ms", "to_timing_abs_error_s": "TO err ms",
         "step_length_abs_error_m": "step err cm", "stride_length_abs_error_m": "stride err cm",
         "stride_time_abs_error_s": "stride time err ms", "stance_abs_error_pct": "stance err %",
         "knee_rmse_deg": "knee RMSE deg"}
SCALE = {"hs_timing_abs_error_s": 1000, "to_timing_abs_error_s": 1000, "step_length_abs_error_m": 100,
         "stride_length_abs_error_m": 100, "stride_time_abs_error_s": 1000}


def markdown(summary: list[dict[str, Any]], comparisons: list[dict[str, Any]], labels: dict[str, str]) -> str:
    """A table: one row per variant, the mean of each metric (* = Holm p < 0.05 against the base)."""
    mean = {(s["variant"], s["metric"]): s["mean"] for s in summary}
    sig = {(c["variant"], c["metric"]) for c in comparisons if c["significant"]}
    head = "| variant | " + " | ".join(SHORT[m] for m in METRICS) + " |"
    lines = [head, "|" + "---|" * (len(METRICS) + 1)]
    for vid, label in labels.items():
        cells = []
        for m in METRICS:
            v = mean.get((vid, m))
            cells.append("-" if v is None else f"{v * SCALE.get(m, 1):.{3 if m == 'event_f1' else 1}f}"
                         + ("*" if (vid, m) in sig else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save_figures(rows: list[dict[str, Any]], variants: list[str], out: Path) -> list[Path]:
    """PNG copies of the report's plots for the README: event F1 and knee RMSE per variant, and the
    Bland-Altman plots of step length."""
    import base64

    from kinegait.ablate_report import bland_altman_plot, distribution_plot

    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, uri in (("event_f1", distribution_plot(rows, "event_f1", variants)),
                      ("knee_rmse", distribution_plot(rows, "knee_rmse_deg", variants)),
                      ("bland_altman_step_length", bland_altman_plot(rows, "step_length_abs_error_m", variants))):
        if uri:
            f = out / f"paper_vs_alternatives_{name}.png"
            f.write_bytes(base64.b64decode(uri.split(",", 1)[1]))
            files.append(f)
    return files


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=5)
    ap.add_argument("--trials", type=int, default=2, help="walking trials per subject")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cohort", type=Path, default=None, help="an existing simulated cohort's manifest.csv")
    ap.add_argument("--out", type=Path, default=None, help="ablation output folder (default: temporary)")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "paper_vs_alternatives.json")
    args = ap.parse_args()
    from kinegait.ablate import load_ablation, run_ablation
    from kinegait.runner import RunOptions, local_cluster

    with tempfile.TemporaryDirectory(prefix="kg-pva-") as tmp:
        manifest = args.cohort
        sim_s = 0.0
        if manifest is None:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "kinegait.cli", "simulate", "cohort", str(Path(tmp) / "sim"),
                            "--subjects", str(args.subjects), "--trials", str(args.trials), "--no-static"],
                           check=True, env=os.environ.copy())
            sim_s = time.perf_counter() - t0
            manifest = Path(tmp) / "sim" / "manifest.csv"
        out = args.out or Path(tmp) / "ablation"
        abl = load_ablation(SPEC, trials=[str(manifest)])
        cluster = local_cluster(args.workers)
        try:
            t0 = time.perf_counter()
            res = run_ablation(abl, RunOptions(out_dir=out, scheduler=cluster.scheduler_address))
            dt = time.perf_counter() - t0
        finally:
            cluster.close()
        labels = {v.id: (f"{v.id}: {v.label}" if v.id != "base" else "base: paper's method") for v in abl.variants}
        table = markdown(res.summary, res.comparisons, labels)
        print(table)
        ran = sum(1 for r in res.run.results if r["status"] == "ran")
        record = {"spec": str(SPEC.relative_to(REPO)), "trials": len(abl.trials), "variants": len(abl.variants),
                  "simulate_s": sim_s, "ablation_s": dt, "timings_s": res.timings, "tasks_ran": ran,
                  "task_failures": [{k: f.get(k) for k in ("trial", "node", "error")} for f in res.run.failures],
                  "unmeasured": res.failures, "labels": labels, "summary": res.summary,
                  "comparisons": res.comparisons, "markdown": table}
        figures = save_figures(res.rows, [v.id for v in abl.variants], args.json.parent)
        record["figures"] = [str(f.relative_to(REPO)) if f.is_relative_to(REPO) else str(f) for f in figures]
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=2, default=str))
        print(f"{len(abl.trials)} trials x {len(abl.variants)} variants in {dt:.0f} s ({ran} tasks ran); "
              f"wrote {args.json}")


if __name__ == "__main__":
    main()
