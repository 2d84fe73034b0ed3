"""How much two busy CPUs of this machine slow each other down: the ceiling of any 2-worker speed-up.

A cohort run with two worker processes can be at most twice as fast as one only if the two CPUs
do not share a physical core (SMT siblings on the virtual machine's host), caches or memory
bandwidth. This script times fixed kernels on one pinned CPU while the other is idle, then on
both CPUs at once (one process pinned to each), and prints and saves
(``benchmarks/results/cpu_contention.json``) per kernel:

* ``alone_s`` and ``together_s`` (the slower of the two concurrent runs) of ``--repeat`` alternations;
* ``speedup_ceiling`` = 2 x alone / together: the 2-worker speed-up that kernel could reach
  (median and range over the alternations).

Kernels: a pure-Python integer loop (interpreter, no memory traffic), a numpy sort of an array
that fits in L2 (the pipeline's per-frame windows) and a 64 MiB array copy (memory bandwidth:
frame decoding and image thresholds). Run it on an otherwise idle machine.

    python benchmarks/cpu_contention.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_contention.json"


def _python_loop() -> None:
    s = 0
    for i in range(10_000_000):
        s += i * i % 7


def _small_sort() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 4500, size=(200, 256)).astype(np.int32)  # 200 kB: fits in L2
    for _ in range(1500):
        b = a.copy()
        b.sort(axis=1)


def _big_copy() -> None:
    a = np.ones(8 * 1024 * 1024, np.float64)  # 64 MiB: far beyond the caches
    b = np.empty_like(a)
    for _ in range(80):
        np.copyto(b, a)


KERNELS = {"python_loop": _python_loop, "numpy_sort_l2": _small_sort, "memory_copy_64mib": _big_copy}


def _timed(kernel: str, cpu: int, start: Any, out: Any) -> None:
    os.sched_setaffinity(0, {cpu})
    start.wait()
    t0 = time.perf_counter()
    KERNELS[kernel]()
    out.put(time.perf_counter() - t0)


def run(kernel: str, cpus: list[int]) -> float:
    """Wall seconds of the slowest of ``len(cpus)`` concurrent runs of ``kernel``, one per CPU."""
    ctx = mp.get_context("fork")
    start, out = ctx.Barrier(len(cpus)), ctx.Queue()
    procs = [ctx.Process(target=_timed, args=(kernel, c, start, out)) for c in cpus]
    for p in procs:
        p.start()
    times = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return max(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise SystemExit("needs two CPUs")
    pair = cpus[:2]
    rows: dict[str, dict[str, float]] = {}
    for name in KERNELS:
        # alternated, so that a drift of the machine's speed (a shared host) hits both alike
        pairs = [(run(name, pair[:1]), run(name, pair)) for _ in range(args.repeat)]
        ceilings = [2 * a / b for a, b in pairs]
        rows[name] = {"alone_s": [a for a, _ in pairs], "together_s": [b for _, b in pairs],
                      "speedup_ceiling_median": float(np.median(ceilings)),
                      "speedup_ceiling_range": [min(ceilings), max(ceilings)]}
        print(f"{name:18s} alone {np.median([a for a, _ in pairs]):.3f} s, both CPUs busy "
              f"{np.median([b for _, b in pairs]):.3f} s: 2-worker ceiling {np.median(ceilings):.2f}x "
              f"({min(ceilings):.2f}-{max(ceilings):.2f} over {len(pairs)} alternations)", flush=True)
    res = {"created": time.strftime("%Y-%m-%dT%H:%M:%S"), "cpus": pair, "load_avg_at_end": os.getloadavg(),
           "kernels": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
