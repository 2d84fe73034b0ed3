"""Framework overhead: a no-op pipeline over many small trials with the `processes` scheduler.

Prints and saves (benchmarks/results/framework_overhead.json) the wall time per (trial, node)
task for a first run (everything computed) and a fully cached rerun.

    python benchmarks/framework_overhead.py [--trials 200] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PLUGINS = REPO / "tests" / "plugins"  # the tiny test plugin package provides the no-op stages
sys.path.insert(0, str(PLUGINS))
os.environ["PYTHONPATH"] = os.pathsep.join([str(PLUGINS), os.environ.get("PYTHONPATH", "")])

from kinegait.cohort import resolve_trials  # noqa: E402
from kinegait.runner import RunOptions, run_pipeline  # noqa: E402
from kinegait.spec import pipeline_from_dict  # noqa: E402
from kinegait.store import TrialStore  # noqa: E402
from kinegait.trial import TrialInfo  # noqa: E402

SPEC = {"kinegait": 1, "name": "noop", "stages": {
    "src": {"use": "trial-store"},
    "det": {"use": "kg-bright"},
    "ident": {"use": "kg-collect"},
    "fill": {"use": "kg-noop"},
    "an": {"use": "kg-summary", "inputs": {"markers": "fill.markers"}},
}}


def make_stores(d: Path, n: int, frames: int) -> list[str]:
    ir = np.zeros((frames, 424, 512), np.uint16)
    ir[:, 100:105, 100:105] = 65535
    depth = np.full((frames, 424, 512), 2000, np.uint16)
    out = []
    for i in range(n):
        p = d / f"trial{i:04d}.zarr"
        with TrialStore.create(p, TrialInfo(trial_id=p.stem)) as s:
            s.frames_writer().append(ir, depth, np.arange(frames, dtype=np.int64) * 33333)
        out.append(str(p))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default="processes")
    args = ap.parse_args()
    pipeline = pipeline_from_dict(SPEC)
    nodes = len(pipeline.order)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        stores = make_stores(d, args.trials, args.frames)
        trials = resolve_trials(stores)
        opts = RunOptions(out_dir=d / "out", scheduler=args.scheduler, workers=args.workers)
        t0 = time.perf_counter()
        first = run_pipeline(pipeline, trials, opts)
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = run_pipeline(pipeline, trials, opts)
        t_cached = time.perf_counter() - t0
    assert not first.failures and not again.failures, first.failures or again.failures
    tasks = args.trials * nodes
    in_task = sum(float(r.get("seconds") or 0) for r in first.results)
    res = {
        "benchmark": "framework_overhead",
        "scheduler": args.scheduler, "workers": args.workers, "trials": args.trials, "nodes": nodes,
        "frames_per_trial": args.frames, "tasks": tasks,
        "first_run_s": round(t_first, 3), "cached_run_s": round(t_cached, 3),
        "wall_ms_per_task_first": round(1000 * t_first / tasks, 2),
        "wall_ms_per_task_cached": round(1000 * t_cached / tasks, 2),
        "in_task_compute_ms_per_task": round(1000 * in_task / tasks, 2),
        "overhead_ms_per_task_first": round(1000 * (t_first * args.workers - in_task) / tasks, 2),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }
    print(f"{tasks} (trial, node) tasks over {args.trials} trials, {args.scheduler} x{args.workers}")
    print(f"  first run : {t_first:7.2f} s  = {res['wall_ms_per_task_first']:.2f} ms wall per task "
          f"(stage compute {res['in_task_compute_ms_per_task']:.2f} ms, framework overhead "
          f"~{res['overhead_ms_per_task_first']:.2f} ms worker-time per task)")
    print(f"  cached run: {t_cached:7.2f} s  = {res['wall_ms_per_task_cached']:.2f} ms wall per task")
    out = REPO / "benchmarks" / "results" / "framework_overhead.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"saved {out}")


if __name__ == "__main__":
    main()
