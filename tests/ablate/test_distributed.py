"""Ablations on a real multi-process dask.distributed LocalCluster: a killed worker loses no finished
result and the run completes; a run killed mid-way is resumed without recomputing finished nodes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from kinegait import runner
from kinegait.ablate import load_ablation, run_ablation
from kinegait.runner import RunOptions
from kinegait.store import TrialStore

pytestmark = pytest.mark.slow

BASE = """kinegait: 1
name: slow
stages:
  src: {use: kg-synth}
  det: {use: kg-bright, with: {sleep_s: 0.25}}
  ident: {use: kg-collect}
  fill: {use: kg-shift, with: {offset_m: 0.1}}
  an: {use: kg-summary, inputs: {markers: fill.markers}}
"""
ABL = """kinegait: 1
ablation: slow
base: base.yaml
trials: ['t*.synth.yaml']
factors:
  fill.with.offset_m: [0.0, 0.1, 0.2]
metrics: markers
"""


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def _study(d: Path, n: int = 4, frames: int = 48) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        (d / f"t{i}.synth.yaml").write_text(f"n_frames: {frames}\nseed: {i}\n")
    (d / "base.yaml").write_text(BASE)
    (d / "abl.yaml").write_text(ABL)
    return d / "abl.yaml"


def _finished(out: Path) -> dict[tuple[str, str], str]:
    """(store, node) -> provenance 'finished' time of every complete product."""
    got: dict[tuple[str, str], str] = {}
    for s in sorted(out.glob("*.zarr")):
        if not TrialStore.is_store(s):
            continue
        st = TrialStore.open(s)
        for n in st.nodes():
            prov = st.provenance(n)
            if prov is not None:
                got[(s.name, n)] = prov["finished"]
    return got


def _wait_for(cond, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.xfail(not hasattr(runner, "_already_published"), strict=False,
                   reason="core runner: a node task recomputed after its worker died republishes a finished "
                          "product (needs the finish_node/run_chunk already-published check, see issue 7 report)")
def test_killed_worker_loses_nothing_and_the_run_completes(cluster, tmp_path: Path) -> None:
    from distributed import Client

    abl = load_ablation(_study(tmp_path / "study"))
    out = tmp_path / "out"
    opts = RunOptions(out_dir=out, chunk_frames=8, scheduler=cluster.scheduler_address, retries=2)
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("res", run_ablation(abl, opts)), daemon=True)
    th.start()
    assert _wait_for(lambda: len(_finished(out)) >= 2, 120), "no product was finished"
    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
        processing = client.processing()
    before = _finished(out)
    victim = next((a for a, keys in processing.items() if keys), next(iter(pids)))
    os.kill(pids[victim], signal.SIGKILL)
    th.join(240)
    assert not th.is_alive(), "the run did not finish after a worker was killed"
    res = box["res"]
    assert res.run.failures == [] and res.failures == []
    statuses = {(r["trial"], r["node"]): r["status"] for r in res.run.results}
    assert len(statuses) == 4 * len(abl.union.order)
    assert set(statuses.values()) <= {"ran", "cached"}
    after = _finished(out)
    assert len(after) == 4 * (len(abl.union.order) - 1)
    # nothing finished before the kill was computed again
    assert {k: after[k] for k in before} == before
    assert len(res.rows) == 4 * 2 * 2
    again = run_ablation(abl, opts)
    assert {r["status"] for r in again.run.results} == {"cached"}
    assert _finished(out) == after


def test_rerun_after_a_crash_recomputes_nothing_finished(cluster, tmp_path: Path) -> None:
    spec = _study(tmp_path / "study", n=6)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "kinegait.cli", "ablate", str(spec), "--out", str(out), "-q", "--chunk-frames", "8",
           "--scheduler", cluster.scheduler_address]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    try:
        assert _wait_for(lambda: len(_finished(out)) >= 3 or proc.poll() is not None, 120)
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
    finally:
        proc.kill()
        proc.wait()
    time.sleep(2.0)  # tasks already running on the workers may still publish; let them settle
    before = _finished(out)
    total = 6 * (len(load_ablation(spec).union.order) - 1)
    assert 3 <= len(before) < total
    abl = load_ablation(spec)
    res = run_ablation(abl, RunOptions(out_dir=out, chunk_frames=8, scheduler=cluster.scheduler_address))
    assert res.run.failures == [] and res.failures == []
    statuses = {(f"{r['trial']}.zarr", r["node"]): r["status"] for r in res.run.results}
    assert all(statuses[k] == "cached" for k in before)
    assert sum(1 for s in statuses.values() if s == "ran") == total - len(before)
    after = _finished(out)
    assert {k: after[k] for k in before} == before and len(after) == total
