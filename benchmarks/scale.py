"""Cohort reprocessing at scale on dask.distributed (issue 7).

Measures, on a cohort of trial stores (default 40 trials x 150 frames = 5 s at 30 frames/s,
424 x 512 IR + depth) processed by a detect -> identify -> fill -> analyze pipeline of the test
plugins (kg-bright does real per-frame thresholding and connected components):

* total time with 1 and 2 worker processes of a ``distributed.LocalCluster`` (scaling efficiency
  = speed-up / workers), dask tasks per second, peak RSS per worker (psutil, sampled every 50 ms);
* an ablation grid of 8 variants varying only trajectory stages (identify x fill) with
  shared-prefix reuse (``kinegait ablate``'s union pipeline) and without it (each variant as its
  own pipeline), relative to one single run;
* memory: a long recording (10 min at 30 frames/s = 18,000 frames, generated streaming through
  ``store.frames_writer()``, cheaply compressible frames) processed in frame chunks, peak RSS per
  worker.

Every run recomputes everything (``force``), so cached products do not flatter the figures.

    python benchmarks/scale.py [--trials 40] [--frames 150] [--long-frames 18000]

Prints the figures and writes benchmarks/results/scale.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PLUGINS = REPO / "tests" / "plugins"  # kg-* test stages
sys.path.insert(0, str(PLUGINS))
os.environ["PYTHONPATH"] = os.pathsep.join([str(PLUGINS), os.environ.get("PYTHONPATH", "")])

from kinegait.ablate import load_ablation, run_ablation  # noqa: E402
from kinegait.cohort import TrialInput  # noqa: E402
from kinegait.runner import RunOptions, run_pipeline, summarize  # noqa: E402
from kinegait.spec import Pipeline, pipeline_from_dict  # noqa: E402
from kinegait.store import TrialStore  # noqa: E402
from kinegait.trial import TrialInfo  # noqa: E402

BASE = {"kinegait": 1, "name": "scale", "stages": {
    "src": {"use": "trial-store"},
    "det": {"use": "kg-bright"},
    "ident": {"use": "kg-collect", "with": {"n_markers": 3}},
    "fill": {"use": "kg-shift", "with": {"offset_m": 0.0}},
    "an": {"use": "kg-summary", "inputs": {"markers": "fill.markers"}},
}}
ABLATION = """kinegait: 1
ablation: scale-grid
base: base.yaml
design: grid
factors:
  ident.with.n_markers: [2, 3]
  fill.with.offset_m: [0.0, 0.01, 0.02, 0.03]
metrics: markers
"""


def frames_block(t0: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """IR + depth of frames t0..t0+n: a smooth background and three bright 5x5 markers moving
    right 1 px per frame (compressible, like the floor and wall of a real recording)."""
    rng = np.random.default_rng(seed)
    ir = np.full((n, 424, 512), 300, np.uint16)
    depth = np.full((n, 424, 512), 2500, np.uint16)
    starts = rng.integers(20, 150, size=(3, 2))
    for k in range(n):
        t = t0 + k
        for u0, v0 in starts:
            u, v = 10 + (u0 + t) % 490, v0 + 40
            ir[k, v - 2:v + 3, u - 2:u + 3] = 65535
            depth[k, v - 2:v + 3, u - 2:u + 3] = 0
    return ir, depth


def make_store(path: Path, n_frames: int, seed: int, block: int = 256) -> str:
    """A trial store written streaming, ``block`` frames at a time (never the whole recording in memory)."""
    with TrialStore.create(path, TrialInfo(trial_id=path.stem, subject_id=f"S{seed % 5}", frame_rate_hz=30.0)) as s:
        w = s.frames_writer()
        for a in range(0, n_frames, block):
            n = min(block, n_frames - a)
            ir, depth = frames_block(a, n, seed)
            w.append(ir, depth, (np.arange(a, a + n, dtype=np.int64) * 33333) + 1_000_000)
    return str(path)


class PeakRSS:
    """Samples the RSS of the cluster's worker processes (and their children) every ``dt`` s."""

    def __init__(self, pids: dict[str, int], dt: float = 0.05) -> None:
        import psutil

        self.procs = {a: psutil.Process(p) for a, p in pids.items()}
        self.peak = dict.fromkeys(pids, 0)
        self.dt = dt
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        import psutil

        while not self._stop.is_set():
            for a, p in self.procs.items():
                try:
                    rss = p.memory_info().rss + sum(c.memory_info().rss for c in p.children(recursive=True))
                except psutil.Error:
                    continue
                self.peak[a] = max(self.peak[a], rss)
            time.sleep(self.dt)

    def __enter__(self) -> PeakRSS:
        self._th.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._th.join()


def n_dask_tasks(p: Pipeline, n_trials: int, n_frames: int, chunk: int) -> int:
    """prepare + finish per (trial, node) and one task per frame chunk of frame-wise nodes."""
    per = 0
    for nid in p.order:
        if nid == p.source:
            continue
        per += 2 + (-(-n_frames // chunk) if p.nodes[nid].plugin.framewise else 0)
    return n_trials * (per + 1)  # + the source task


def cluster_run(workers: int, fn: Any) -> tuple[float, dict[str, int], Any]:
    """Run ``fn(scheduler_address)`` on a fresh LocalCluster; (seconds, peak RSS per worker, result)."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      memory_limit=0) as cluster, Client(cluster) as client:
        # warm the workers (imports, registry) so the figure measures the pipeline, not start-up
        client.run(lambda: __import__("kinegait.runner"))
        pids = client.run(os.getpid)
        with PeakRSS(pids) as mem:
            t0 = time.perf_counter()
            out = fn(cluster.scheduler_address)
            dt = time.perf_counter() - t0
    return dt, mem.peak, out


def check(res: Any) -> None:
    """Stop when a benchmark run had failures (a figure of a broken run means nothing)."""
    fails = (res.run.failures + res.failures) if hasattr(res, "run") else res.failures
    if fails:
        raise SystemExit(f"benchmark run failed: {fails[:3]}")


PAPER_GRID = """kinegait: 1
ablation: paper-trajectory-grid
base: {base}
design: grid
factors:
  fill: [bezier, linear, cubic-spline, rigid-segment]
  fill.with.max_gap_s: [0.3, 0.5]
metrics: gait
"""


def paper_grid(manifest: Path, d: Path, repeat: int = 1) -> dict[str, Any]:
    """The real pipeline (pipelines/paper.yaml) on a simulated cohort: one run of the base
    variant (dispatch left out, as in the ablation) against an 8-variant grid varying only
    trajectory stages (fill plugin x max_gap_s; events and analyze follow). With ``repeat``
    the two alternate and the fastest of each counts (the machine is shared)."""
    from kinegait.cohort import resolve_trials

    spec = d / "paper-grid.yaml"
    spec.write_text(PAPER_GRID.format(base=REPO / "pipelines" / "paper.yaml"))
    abl = load_ablation(spec, trials=[str(manifest)])
    assert len(abl.variants) == 8, len(abl.variants)
    base = abl.base_variant.pipeline
    assert base is not None
    trials = resolve_trials([str(manifest)])

    def single(addr: str) -> Any:
        return run_pipeline(base, trials, RunOptions(out_dir=d / "paper-out", force=True, scheduler=addr))

    def shared(addr: str) -> Any:
        return run_ablation(abl, RunOptions(out_dir=d / "paper-abl", force=True, scheduler=addr))

    singles, grids = [], []
    for _ in range(max(1, repeat)):
        singles.append(cluster_run(2, single))
        check(singles[-1][2])
        grids.append(cluster_run(2, shared))
        check(grids[-1][2])
    dt_single, peak1, res1 = min(singles, key=lambda r: r[0])
    dt_shared, peak2, res = min(grids, key=lambda r: r[0])
    mib = 2**20
    per_node = {n: row["seconds"] for n, row in summarize(res.run.results).items()}
    per_node_single = {n: row["seconds"] for n, row in summarize(res1.results).items()}
    out = {"trials": len(trials), "variants": 8, "workers": 2, "repeat": repeat, "single_run_s": dt_single,
           "with_sharing_s": dt_shared, "with_sharing_timings_s": res.timings,
           "with_sharing_vs_single": dt_shared / dt_single,
           "with_sharing_compute_vs_single": res.timings["run_s"] / dt_single,
           "single_node_seconds": per_node_single, "node_seconds": per_node,
           "peak_rss_mib_per_worker": [v / mib for v in {**peak1, **peak2}.values()], "load_avg": os.getloadavg()}
    print(f"paper.yaml, {len(trials)} simulated trials, 8-variant fill grid, 2 workers: single {dt_single:.1f} s, "
          f"with sharing {dt_shared:.1f} s ({dt_shared / dt_single:.2f}x; compute {res.timings['run_s'] / dt_single:.2f}x, "
          f"metrics {res.timings['metrics_s']:.1f} s, HTML report {res.timings['report_s']:.1f} s)", flush=True)
    print("  node seconds, single run: " + ", ".join(f"{k} {v:.1f}" for k, v in per_node_single.items()))
    print("  node seconds, grid:       " + ", ".join(f"{k} {v:.1f}" for k, v in per_node.items()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--chunk-frames", type=int, default=64)
    ap.add_argument("--long-frames", type=int, default=18000)
    ap.add_argument("--long-chunk-frames", type=int, default=256)
    ap.add_argument("--parts", default="scaling,grid,long",
                    help="comma list of scaling, grid, long (results of other parts in --out are kept)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per scaling figure; the fastest counts")
    ap.add_argument("--sim", type=Path, default=None,
                    help="manifest.csv of a simulated cohort (kinegait simulate cohort): also time paper.yaml's grid")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "scale.json")
    args = ap.parse_args()
    mib = 2**20
    results: dict[str, Any] = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                           "load_avg_at_start": os.getloadavg()},
                               "cohort": {"trials": args.trials, "frames_per_trial": args.frames,
                                          "chunk_frames": args.chunk_frames}}
    with tempfile.TemporaryDirectory(prefix="kg-scale-") as tmp:
        d = Path(tmp)
        t0 = time.perf_counter()
        stores = [make_store(d / f"trial{i:03d}.zarr", args.frames, i) for i in range(args.trials)]
        results["cohort"]["generate_s"] = time.perf_counter() - t0
        trials = [TrialInput(s) for s in stores]
        base = pipeline_from_dict(BASE)
        n_tasks = n_dask_tasks(base, args.trials, args.frames, args.chunk_frames)

        def single(addr: str) -> Any:
            return run_pipeline(base, trials, RunOptions(out_dir=d / "out", force=True, scheduler=addr,
                                                         chunk_frames=args.chunk_frames))

        parts = set(args.parts.split(","))
        # ---- scaling: 1 vs 2 worker processes
        scaling = {}
        for w in (1, 2) if "scaling" in parts else ():
            runs = [cluster_run(w, single) for _ in range(args.repeat)]
            for _, _, res in runs:
                check(res)
            dt, peak, res = min(runs, key=lambda r: r[0])
            scaling[w] = {"seconds": dt, "tasks": n_tasks, "tasks_per_s": n_tasks / dt,
                          "trials_per_s": args.trials / dt, "peak_rss_mib_per_worker": [v / mib for v in peak.values()]}
            print(f"{w} worker(s): {dt:.2f} s, {n_tasks / dt:.1f} tasks/s, peak RSS per worker "
                  f"{', '.join(f'{v / mib:.0f}' for v in peak.values())} MiB", flush=True)
        if scaling:
            speedup = scaling[1]["seconds"] / scaling[2]["seconds"]
            results["scaling"] = {"1": scaling[1], "2": scaling[2], "speedup_2_vs_1": speedup,
                                  "efficiency_2": speedup / 2, "goal_speedup": 1.8, "repeat": args.repeat,
                                  "load_avg": os.getloadavg()}
            print(f"speed-up 2 vs 1 workers: {speedup:.2f}x (efficiency {speedup / 2:.0%}; goal >= 1.8x)", flush=True)

        # ---- ablation grid: 8 variants varying identify x fill, with and without sharing
        import yaml

        (d / "base.yaml").write_text(yaml.safe_dump(BASE, sort_keys=False))
        (d / "grid.yaml").write_text(ABLATION)
        abl = load_ablation(d / "grid.yaml", trials=stores)
        assert len(abl.variants) == 8, len(abl.variants)
        if "grid" in parts:
            results["ablation_grid"] = ablation_grid(abl, d, trials, single, args.chunk_frames)
        if "long" in parts:
            results["long_recording"] = long_recording(d, base, args.long_frames, args.long_chunk_frames)
        if args.sim:
            results["paper_grid"] = paper_grid(args.sim, d, args.repeat)
    results["machine"]["load_avg_at_end"] = os.getloadavg()
    old = json.loads(args.out.read_text()) if args.out.is_file() else {}
    old.update(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(old, indent=2))
    print(f"wrote {args.out}")


def ablation_grid(abl: Any, d: Path, trials: list[TrialInput], single: Any, chunk_frames: int) -> dict[str, Any]:
    """8 variants with the union pipeline (shared prefixes) and as 8 separate pipelines, against one run."""
    mib = 2**20

    def shared(addr: str) -> Any:
        return run_ablation(abl, RunOptions(out_dir=d / "abl", force=True, scheduler=addr, chunk_frames=chunk_frames))

    def unshared(addr: str) -> Any:
        out = []
        for v in abl.variants:  # each variant as its own pipeline: detect runs 8 times per trial
            assert v.pipeline is not None
            out.append(run_pipeline(v.pipeline, trials, RunOptions(out_dir=d / f"solo-{v.id}", force=True,
                                                                   scheduler=addr, chunk_frames=chunk_frames)))
        return out

    dt_single, _, res = cluster_run(2, single)
    check(res)
    dt_shared, peak_shared, res = cluster_run(2, shared)
    check(res)
    dt_unshared, _, res_list = cluster_run(2, unshared)
    for r in res_list:
        check(r)
    print(f"8-variant grid (identify x fill), 2 workers: single run {dt_single:.2f} s, with sharing "
          f"{dt_shared:.2f} s ({dt_shared / dt_single:.2f}x; goal < 1.5x), without sharing {dt_unshared:.2f} s "
          f"({dt_unshared / dt_single:.2f}x); of the shared run: compute {res.timings['run_s']:.2f} s "
          f"({res.timings['run_s'] / dt_single:.2f}x), metrics {res.timings['metrics_s']:.2f} s, "
          f"report {res.timings['report_s']:.2f} s", flush=True)
    return {"variants": len(abl.variants), "workers": 2, "single_run_s": dt_single,
            "with_sharing_s": dt_shared, "with_sharing_timings_s": res.timings, "without_sharing_s": dt_unshared,
            "with_sharing_compute_vs_single": res.timings["run_s"] / dt_single,
            "with_sharing_vs_single": dt_shared / dt_single, "without_sharing_vs_single": dt_unshared / dt_single,
            "goal_with_sharing_vs_single": 1.5, "union_nodes": len(abl.union.order),
            "peak_rss_mib_per_worker": [v / mib for v in peak_shared.values()], "metric_rows": len(res.rows),
            "load_avg": os.getloadavg()}


def long_recording(d: Path, base: Pipeline, n_frames: int, chunk_frames: int) -> dict[str, Any]:
    """One long recording (streamed into its store) processed in frame chunks: peak RSS per worker."""
    mib = 2**20
    t0 = time.perf_counter()
    long_store = make_store(d / "long.zarr", n_frames, 7)
    gen_s = time.perf_counter() - t0
    raw_gib = n_frames * 424 * 512 * 2 * 2 / 2**30
    disk_mib = sum(f.stat().st_size for f in (d / "long.zarr").rglob("*") if f.is_file()) / mib

    def long_run(addr: str) -> Any:
        return run_pipeline(base, [TrialInput(long_store)], RunOptions(
            out_dir=d / "out-long", force=True, scheduler=addr, chunk_frames=chunk_frames))

    dt, peak, res = cluster_run(2, long_run)
    check(res)
    peaks = [v / mib for v in peak.values()]
    print(f"long recording {n_frames} frames ({raw_gib:.1f} GiB raw, {disk_mib:.0f} MiB stored): "
          f"{dt:.1f} s ({n_frames / dt:.0f} frames/s), peak RSS per worker "
          f"{', '.join(f'{v:.0f}' for v in peaks)} MiB (goal < 1024)", flush=True)
    return {"frames": n_frames, "duration_min": n_frames / 30 / 60, "raw_gib": raw_gib, "store_mib": disk_mib,
            "generate_s": gen_s, "chunk_frames": chunk_frames, "workers": 2, "seconds": dt,
            "frames_per_s": n_frames / dt, "peak_rss_mib_per_worker": peaks, "goal_peak_mib": 1024,
            "under_goal": max(peaks) < 1024}


if __name__ == "__main__":
    main()
