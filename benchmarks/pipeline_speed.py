"""The paper pipeline's speed on one core, per stage (issue 5: >= 300 frames/s end to end).

Simulates trial stores (``kinegait simulate``'s cohort: healthy walks, 424 x 512 IR + depth),
then runs ``pipelines/paper.yaml`` on them with the ``sync`` scheduler in this process, pinned
to one CPU (``sched_setaffinity``: zarr's and Blosc's helper threads would otherwise use a second
core), BLAS and OpenCV limited to one thread. Two ways of running, ``--mode``:

* ``first`` (default headline): a stored trial processed for the first time: before each timed
  pass (untimed) the trials' products and the output folder are removed, as a newly recorded
  or imported trial has none;
* ``rerun``: ``--force`` over the previous pass's products (each node's old product is
  replaced, which costs its removal: a few dozen ``rmdir``/``unlink`` calls a trial).

The first pass warms the imports and per-process caches (matplotlib, ray tables) and is not
counted; the fastest of ``--repeat`` timed passes is, each starting with the process's caches
empty (no frames decoded and no trajectories resampled by an earlier pass). Prints and saves
(``benchmarks/results/pipeline_speed.json``):

* per trial length (``--strides``: the default 3 strides, ~110 frames, and a long walk), frames
  per second of every node (frames / node seconds) and of the whole pipeline (frames / wall);
* the same without the report node (the trajectory result without the HTML/C3D/TRC folder);
* a fixed-cost fit: node seconds = a + b * frames over the trial lengths, so the per-frame rate
  (1 / b) and the per-trial cost (a) are both visible.

    python benchmarks/pipeline_speed.py [--strides 3 12] [--trials 2] [--repeat 2] [--mode first rerun]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # before numpy is imported: one core

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from kinegait.cohort import resolve_trials  # noqa: E402
from kinegait.framereader import frame_cache_clear  # noqa: E402
from kinegait.runner import RunOptions, run_pipeline, summarize  # noqa: E402
from kinegait.spec import load_pipeline  # noqa: E402
from kinegait.store import TrialStore  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "pipeline_speed.json"
PAPER = REPO / "pipelines" / "paper.yaml"


def simulate(d: Path, strides: int, trials: int) -> Path:
    from kinegait.stages.source.simulated import simulate_cohort

    out = d / f"strides{strides}"
    simulate_cohort(out, subjects=1, trials=trials, pattern="healthy", n_strides=strides, static=False)
    return out / "manifest.csv"


def clear_process_caches() -> None:
    """A pass starts as a new process would: no decoded frame chunks and no shared results of an
    earlier pass (the timed passes process the same trials again)."""
    frame_cache_clear()
    try:
        from kinegait.stages.common.gaitprep import clear_prepared
    except ImportError:  # code from before the shared prepare() (A/B runs of older commits)
        return
    clear_prepared()


def remove_products(stores: list[Path], out: Path) -> None:
    """The state of a stored trial never processed: no products, no output folder."""
    for s in stores:
        shutil.rmtree(s / "products", ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)


def timed_run(manifest: Path, out: Path, repeat: int, mode: str) -> dict[str, Any]:
    pipe = load_pipeline(PAPER)
    trials = resolve_trials([str(manifest)])
    stores = [Path(t.src) for t in trials]
    frames = sum(TrialStore.open(s).n_frames for s in stores)
    first = mode == "first"
    opts = RunOptions(out_dir=out, force=not first, scheduler="sync")
    run_pipeline(pipe, trials, opts)  # warm-up, not counted
    best: tuple[float, dict[str, float]] | None = None
    for _ in range(max(1, repeat)):
        if first:
            remove_products(stores, out)
        clear_process_caches()
        t0 = time.perf_counter()
        res = run_pipeline(pipe, trials, opts)
        wall = time.perf_counter() - t0
        if res.failures:
            raise SystemExit(f"pipeline failed: {res.failures[0]}")
        nodes = {n: row["seconds"] for n, row in summarize(res.results).items()}
        if best is None or wall < best[0]:
            best = (wall, nodes)
    assert best is not None
    wall, nodes = best
    no_report = sum(v for k, v in nodes.items() if k != "report")
    return {"mode": mode, "trials": len(trials), "frames": frames, "frames_per_trial": frames / len(trials), "wall_s": wall,
            "node_seconds": nodes, "frames_per_s": frames / wall,
            "frames_per_s_nodes": frames / sum(nodes.values()),
            "frames_per_s_without_report": frames / no_report if no_report else None,
            "node_frames_per_s": {k: (frames / v if v else None) for k, v in nodes.items()}}


def fit_fixed_costs(runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per node, least squares of seconds per trial = a + b * frames per trial (runs of one mode)."""
    out: dict[str, dict[str, float]] = {}
    if len({r["frames_per_trial"] for r in runs}) < 2:
        return out
    x = np.array([r["frames_per_trial"] for r in runs])
    for node in runs[0]["node_seconds"]:
        y = np.array([r["node_seconds"][node] / r["trials"] for r in runs])
        b, a = np.polyfit(x, y, 1)
        out[node] = {"per_trial_s": float(a), "per_frame_ms": float(b * 1e3),
                     "frames_per_s_marginal": float(1.0 / b) if b > 0 else float("inf")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--strides", type=int, nargs="+", default=[3, 12], help="strides per simulated trial")
    ap.add_argument("--trials", type=int, default=2, help="trials per length")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--mode", nargs="+", choices=["first", "rerun"], default=["first", "rerun"],
                    help="first: products removed before each pass; rerun: --force over the last pass's")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    pinned = None
    if hasattr(os, "sched_setaffinity"):
        pinned = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {pinned})
    runs = []
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1):
        d = Path(tmp)
        for s in args.strides:
            manifest = simulate(d, s, args.trials)
            for mode in args.mode:
                r = timed_run(manifest, d / f"out{s}", args.repeat, mode)
                r["strides"] = s
                runs.append(r)
                print(f"{s} strides, {mode}, {r['trials']} trials x {r['frames_per_trial']:.0f} frames: "
                      f"{r['frames_per_s']:.0f} frames/s end to end on one core "
                      f"({r['frames_per_s_without_report']:.0f} without the report node); per node "
                      + ", ".join(f"{k} {v:.0f}" for k, v in r["node_frames_per_s"].items() if v), flush=True)
    fixed = fit_fixed_costs([r for r in runs if r["mode"] == args.mode[0]])
    for node, f in fixed.items():
        print(f"  {node:9s} {f['per_trial_s'] * 1e3:7.1f} ms per trial + {f['per_frame_ms']:.3f} ms per frame ({args.mode[0]})")
    out = {"created": time.strftime("%Y-%m-%dT%H:%M:%S"), "goal_frames_per_s_one_core": 300, "runs": runs,
           "fixed_cost_fit": fixed, "fixed_cost_fit_mode": args.mode[0], "load_avg_at_end": os.getloadavg(), "pinned_cpu": pinned,
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": sys.platform}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
