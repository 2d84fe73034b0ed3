"""Running pipelines: caching and invalidation, failure isolation, schedulers, crash safety."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kinegait.cohort import resolve_trials
from kinegait.runner import RunOptions, plan_pipeline, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import TMP_DIRNAME, TrialStore

SPEC = {"kinegait": 1, "name": "t", "stages": {
    "src": {"use": "kg-synth"},
    "det": {"use": "kg-bright"},
    "ident": {"use": "kg-collect"},
    "fill": {"use": "kg-shift", "with": {"offset_m": 0.1}},
    "an": {"use": "kg-summary", "inputs": {"markers": "fill.markers"}},
}}


def make_trials(d: Path, n: int, frames: int = 40, bad: int = 0) -> list[str]:
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        name = f"bad{i}" if i < bad else f"t{i}"
        f = d / f"{name}.synth.yaml"
        f.write_text(f"n_frames: {frames}\nseed: {i}\nsubject: S{i % 2}\n")
        out.append(str(f))
    return out


def spec(**changes: dict) -> dict:
    s = json.loads(json.dumps(SPEC))
    for node, body in changes.items():
        s["stages"][node] = {**s["stages"].get(node, {}), **body}
    return s


def statuses(result) -> dict[tuple[str, str], str]:
    return {(r["trial"], r["node"]): r["status"] for r in result.results}


@pytest.fixture
def cohort(tmp_path: Path) -> tuple[list[str], RunOptions]:
    return make_trials(tmp_path / "in", 2), RunOptions(out_dir=tmp_path / "out", chunk_frames=16)


def test_first_run_computes_everything_and_writes_provenance(cohort) -> None:
    trials, opts = cohort
    res = run_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), opts)
    assert set(statuses(res).values()) == {"ran"}
    store = TrialStore.open(opts.out_dir / "t0.zarr")
    prov = store.provenance("det")
    assert prov["plugin"] == "kg-bright" and prov["version"] == "1" and prov["complete"]
    assert prov["config"]["threshold_counts"] == 60000
    assert prov["input_keys"]["frames"] == store.frames_key
    assert set(prov["input_keys"]) == {"frames", "@trial"}
    assert store.provenance("ident")["input_keys"]["blobs"] == prov["key"]
    blobs = store.read_product("det", "blobs")
    assert blobs.centroid_px.shape == (40, 8, 2)
    # three spots of 5x5 px moving right one pixel per frame
    assert np.isfinite(blobs.centroid_px[:, :3, 0]).all()
    np.testing.assert_allclose(np.diff(blobs.centroid_px[:, 0, 0]), 1.0, atol=1e-4)
    report = json.loads((opts.out_dir / "run-report.json").read_text())
    assert report["summary"]["det"]["ran"] == 2 and report["failures"] == []


def test_rerun_is_fully_cached(cohort) -> None:
    trials, opts = cohort
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(trials), opts)
    res = run_pipeline(p, resolve_trials(trials), opts)
    assert set(statuses(res).values()) == {"cached"}


def test_changing_detect_reruns_detect_and_downstream_only(cohort) -> None:
    trials, opts = cohort
    run_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), opts)
    p2 = pipeline_from_dict(spec(det={"with": {"threshold_counts": 50000}}))
    rows = plan_pipeline(p2, resolve_trials(trials), opts)
    plan = {(r["trial"], r["node"]): (r["status"], r["reason"]) for r in rows}
    assert plan[("t0", "src")][0] == "cached"
    assert plan[("t0", "det")] == ("run", "config changed (threshold_counts: 60000 -> 50000)")
    assert plan[("t0", "ident")] == ("run", "input changed (blobs)")
    res = run_pipeline(p2, resolve_trials(trials), opts)
    st = statuses(res)
    assert st[("t0", "src")] == "cached"
    assert st[("t0", "det")] == "ran"
    assert [st[("t0", n)] for n in ("ident", "fill", "an")] == ["ran", "ran", "ran"]
    assert TrialStore.open(opts.out_dir / "t0.zarr").provenance("ident")["reason"] == "input changed (blobs)"


def test_changing_fill_reruns_fill_and_analyze(cohort) -> None:
    trials, opts = cohort
    run_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), opts)
    res = run_pipeline(pipeline_from_dict(spec(fill={"with": {"offset_m": 0.2}})), resolve_trials(trials), opts)
    st = statuses(res)
    assert [st[("t1", n)] for n in ("src", "det", "ident", "fill", "an")] == ["cached", "cached", "cached", "ran", "ran"]
    store = TrialStore.open(opts.out_dir / "t1.zarr")
    assert store.provenance("fill")["reason"] == "config changed (offset_m: 0.1 -> 0.2)"


def test_plugin_version_change_is_explained(cohort, monkeypatch) -> None:
    from kgtest.plugins import ShiftMarkers

    trials, opts = cohort
    run_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), opts)
    monkeypatch.setattr(ShiftMarkers, "version", "2")
    rows = plan_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), opts)
    assert {"trial": "t0", "node": "fill", "status": "run", "reason": "plugin version changed (1 -> 2)"} in rows


def test_force_and_from(cohort) -> None:
    trials, opts = cohort
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(trials), opts)
    opts.from_node = "ident"
    st = statuses(run_pipeline(p, resolve_trials(trials), opts))
    assert [st[("t0", n)] for n in ("src", "det", "ident", "fill", "an")] == ["cached", "cached", "ran", "ran", "ran"]
    opts.from_node, opts.force = None, True
    assert set(statuses(run_pipeline(p, resolve_trials(trials), opts)).values()) == {"ran"}


def test_input_change_reimports_and_invalidates(cohort) -> None:
    trials, opts = cohort
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(trials), opts)
    time.sleep(0.01)
    Path(trials[0]).write_text("n_frames: 30\nseed: 7\n")
    st = statuses(run_pipeline(p, resolve_trials(trials), opts))
    assert st[("t0", "src")] == "ran" and st[("t0", "det")] == "ran" and st[("t0", "an")] == "ran"
    assert st[("t1", "src")] == "cached" and st[("t1", "det")] == "cached"
    assert TrialStore.open(opts.out_dir / "t0.zarr").n_frames == 30


def test_changed_trial_facts_recompute_with_the_same_frames(cohort) -> None:
    """A measured subject or a new floor calibration changes what stages compute from the same
    frames: every node reruns, and the plan says why; an unchanged trial stays cached."""
    trials, opts = cohort
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(trials), opts)
    store = TrialStore.open(opts.out_dir / "t0.zarr", mode="r+")
    frames_key = store.frames_key
    store.update_info(subject_model={"height_m": 1.81})
    assert TrialStore.open(opts.out_dir / "t0.zarr").frames_key == frames_key
    plan = {(r["trial"], r["node"]): (r["status"], r["reason"]) for r in plan_pipeline(p, resolve_trials(trials), opts)}
    assert plan[("t0", "src")][0] == "cached"
    # the plan names the fact that changed (its value is not stored: manifests may be personal)
    assert plan[("t0", "det")] == ("run", "trial facts changed (subject_model.height_m)")
    assert plan[("t0", "ident")] == ("run", "input changed (blobs) and trial facts changed (subject_model.height_m)")
    assert plan[("t1", "det")] == ("cached", "up to date")
    st = statuses(run_pipeline(p, resolve_trials(trials), opts))
    assert [st[("t0", n)] for n in ("det", "ident", "fill", "an")] == ["ran"] * 4
    assert st[("t1", "an")] == "cached"
    assert set(statuses(run_pipeline(p, resolve_trials(trials), opts)).values()) == {"cached"}


def test_one_trials_failure_does_not_stop_the_cohort(tmp_path: Path) -> None:
    trials = make_trials(tmp_path / "in", 3, bad=1)
    opts = RunOptions(out_dir=tmp_path / "out", chunk_frames=16)
    p = pipeline_from_dict(spec(fill={"use": "kg-fail", "with": {"trial_pattern": "bad*"}}))
    res = run_pipeline(p, resolve_trials(trials), opts)
    st = statuses(res)
    assert st[("bad0", "fill")] == "failed" and st[("bad0", "an")] == "skipped"
    assert st[("t1", "an")] == "ran" and st[("t2", "an")] == "ran"
    (fail,) = res.failures
    assert "deliberate failure for trial bad0" in fail["error"]
    assert "RuntimeError" in Path(fail["traceback"]).read_text()
    report = json.loads(res.report_path.read_text())
    assert report["failures"][0]["trial"] == "bad0" and report["failures"][0]["node"] == "fill"


def test_bad_trial_input_is_a_trial_failure_naming_the_file(tmp_path: Path) -> None:
    trials = make_trials(tmp_path / "in", 2)
    broken = tmp_path / "in" / "broken.synth.yaml"
    broken.write_text("just text\n")
    res = run_pipeline(pipeline_from_dict(SPEC), resolve_trials([*trials, str(broken)]),
                       RunOptions(out_dir=tmp_path / "out"))
    st = statuses(res)
    assert st[("broken", "src")] == "failed" and st[("broken", "det")] == "skipped"
    assert st[("t1", "an")] == "ran"
    assert f"reading {broken}" in res.failures[0]["error"] and "expected a mapping with n_frames" in res.failures[0]["error"]
    assert not (tmp_path / "out" / "broken.zarr").exists()


def test_zero_frames_trial(tmp_path: Path) -> None:
    trials = make_trials(tmp_path / "in", 1, frames=0)
    res = run_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), RunOptions(out_dir=tmp_path / "out"))
    assert set(statuses(res).values()) == {"ran"}
    m = TrialStore.open(tmp_path / "out" / "t0.zarr").read_product("ident", "markers")
    assert m.position_m.shape[0] == 0


def test_dag_with_two_branches(cohort) -> None:
    trials, opts = cohort
    s = spec(fill2={"use": "kg-shift", "with": {"offset_m": 1.0}, "inputs": {"markers": "ident.markers"}},
             an2={"use": "kg-summary", "inputs": {"markers": "fill2.markers"}})
    s["stages"]["fill"]["inputs"] = {"markers": "ident.markers"}
    res = run_pipeline(pipeline_from_dict(s), resolve_trials(trials), opts)
    assert statuses(res)[("t0", "an2")] == "ran"
    store = TrialStore.open(opts.out_dir / "t0.zarr")
    a = store.read_product("fill", "markers").position_m
    b = store.read_product("fill2", "markers").position_m
    np.testing.assert_allclose(b[..., 0] - a[..., 0], 0.9)


def _products(out: Path) -> dict[str, bytes]:
    got = {}
    for store in sorted(out.glob("*.zarr")):
        s = TrialStore.open(store)
        for node in s.nodes():
            for port in ("blobs", "markers"):
                try:
                    art = s.read_product(node, port)
                except Exception:
                    continue
                got[f"{store.name}/{node}/{port}"] = np.asarray(art.position_m if port == "markers"
                                                                else art.centroid_px).tobytes()
    return got


@pytest.mark.slow
def test_processes_scheduler_matches_sync(tmp_path: Path) -> None:
    trials = make_trials(tmp_path / "in", 3)
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(trials), RunOptions(out_dir=tmp_path / "a", chunk_frames=16))
    res = run_pipeline(p, resolve_trials(trials), RunOptions(out_dir=tmp_path / "b", chunk_frames=16,
                                                             scheduler="processes", workers=2))
    assert set(statuses(res).values()) == {"ran"}
    a, b = _products(tmp_path / "a"), _products(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) == 9
    assert all(a[k] == b[k] for k in a)


@pytest.mark.slow
def test_distributed_localcluster_matches_sync_bit_for_bit(tmp_path: Path) -> None:
    from distributed import LocalCluster

    trials = make_trials(tmp_path / "in", 3)
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(trials), RunOptions(out_dir=tmp_path / "a", chunk_frames=16))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        res = run_pipeline(p, resolve_trials(trials), RunOptions(out_dir=tmp_path / "b", chunk_frames=16,
                                                                 scheduler=cluster.scheduler_address))
    assert set(statuses(res).values()) == {"ran"}, res.failures
    a, b = _products(tmp_path / "a"), _products(tmp_path / "b")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def _cli(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1] / "plugins"),
                                                         os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-m", "kinegait.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _write_spec(tmp_path: Path, s: dict) -> Path:
    import yaml

    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump(s))
    return f


@pytest.mark.slow
def test_killed_mid_write_then_rerun_recomputes_only_unfinished(tmp_path: Path) -> None:
    trials = make_trials(tmp_path / "in", 1, frames=96)
    # Chunks after the first sleep, so the kill lands while det's temporary product is half written.
    f = _write_spec(tmp_path, spec(det={"with": {"sleep_s": 3.0}}))
    proc = _cli("run", str(f), *trials, "--out", str(tmp_path / "out"), "--chunk-frames", "16", "-q", cwd=tmp_path)
    store_path = tmp_path / "out" / "t0.zarr"
    tmp_root = tmp_path / "out" / TMP_DIRNAME
    deadline = time.time() + 60
    while time.time() < deadline and not any(tmp_root.glob("t0.zarr.det.*")):
        time.sleep(0.05)
    assert any(tmp_root.glob("t0.zarr.det.*")), "the partial product never appeared"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    store = TrialStore.open(store_path)
    assert store.provenance("det") is None, "a half-written product must not look complete"
    with pytest.raises(Exception, match="missing or incomplete"):
        store.read_product("det", "blobs")
    # Rerun (fast): the source is reused, det is recomputed, the leftovers are cleaned.
    f = _write_spec(tmp_path, SPEC)
    proc = _cli("run", str(f), *trials, "--out", str(tmp_path / "out"), "--chunk-frames", "16", "-v", cwd=tmp_path)
    _stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "t0 src" not in stderr.replace("t0 src: cached", "")  # src not recomputed
    assert "t0 det: ran" in stderr
    assert not any(tmp_root.glob("t0.zarr.det.*"))
    assert TrialStore.open(store_path).read_product("det", "blobs").centroid_px.shape[0] == 96


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_rerun_resumes(tmp_path: Path) -> None:
    trials = make_trials(tmp_path / "in", 2, frames=16)
    f = _write_spec(tmp_path, spec(fill={"use": "kg-slow", "with": {"sleep_s": 5.0}}))
    proc = _cli("run", str(f), *trials, "--out", str(tmp_path / "out"), cwd=tmp_path)
    deadline = time.time() + 60
    while time.time() < deadline and TrialStore.is_store(tmp_path / "out" / "t0.zarr") is False:
        time.sleep(0.05)
    while time.time() < deadline and TrialStore.open(tmp_path / "out" / "t0.zarr").provenance("ident") is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    store = TrialStore.open(tmp_path / "out" / "t0.zarr")
    assert store.provenance("det") is not None and store.provenance("fill") is None
    f = _write_spec(tmp_path, spec(fill={"use": "kg-slow", "with": {"sleep_s": 0.0}}))
    proc = _cli("run", str(f), *trials, "--out", str(tmp_path / "out"), "-v", cwd=tmp_path)
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "t0 det: cached" in err and "t0 fill: ran" in err


def test_dispatch_gets_the_spec_and_its_receipts_reach_the_run_report(cohort) -> None:
    trials, opts = cohort
    s = spec(note={"use": "kg-note"})
    res = run_pipeline(pipeline_from_dict(s), resolve_trials(trials), opts)
    assert not res.failures, res.failures
    note = json.loads((opts.out_dir / "t0.note.json").read_text())
    assert note["pipeline"] == "t" and note["report"]["trial"] == "t0"
    assert (opts.out_dir / "notes-summary.txt").read_text().split() == ["t0", "t1"]
    report = json.loads(res.report_path.read_text())
    assert report["dispatch"]["queued"] == 2 and len(report["dispatch"]["receipts"]) == 2


@pytest.mark.slow
def test_local_scheduler_starts_a_cluster_for_the_run(cohort) -> None:
    trials, opts = cohort
    opts.scheduler, opts.workers = "local", 2
    res = run_pipeline(pipeline_from_dict(SPEC), resolve_trials(trials), opts)
    assert set(statuses(res).values()) == {"ran"}, res.failures


def test_dispatch_cohort_step_hears_of_the_trials_it_could_not_deliver(tmp_path: Path) -> None:
    """finalize_cohort gets the failed trials (the node that failed and its error) when its plugin
    takes a ``failures`` argument; one written without it is called as before."""
    trials = make_trials(tmp_path / "in", 3, bad=1)
    fail = {"use": "kg-fail", "with": {"trial_pattern": "bad*"}}
    out = tmp_path / "out"
    run_pipeline(pipeline_from_dict(spec(fill=fail, note={"use": "kg-note-failures"})), resolve_trials(trials),
                 RunOptions(out_dir=out, chunk_frames=16))
    (got,) = json.loads((out / "notes-failures.json").read_text())
    assert (got["trial"], got["node"]) == ("bad0", "fill") and "deliberate failure for trial bad0" in got["error"]
    assert got["subject"] == "S0"  # its store's (the synthetic source's `subject:`), for the summary's row
    assert (out / "notes-summary.txt").read_text().split() == ["t1", "t2"]
    out2 = tmp_path / "out2"
    res = run_pipeline(pipeline_from_dict(spec(fill=fail, note={"use": "kg-note"})), resolve_trials(trials),
                       RunOptions(out_dir=out2, chunk_frames=16))
    assert (out2 / "notes-summary.txt").read_text().split() == ["t1", "t2"]
    assert [f["trial"] for f in res.failures] == ["bad0"]  # the cohort step itself did not fail


def test_a_trial_whose_store_cannot_be_read_is_still_listed_as_not_delivered(tmp_path: Path) -> None:
    """The cohort step's failure list gives a failed trial's subject from its store; a store that
    cannot be read (often why the trial failed) gives none, and the run still finishes (the review:
    the StoreError escaped _subject_of and no cohort summary was written)."""
    trials = make_trials(tmp_path / "in", 2)
    out = tmp_path / "out"
    p = pipeline_from_dict(spec(note={"use": "kg-note-failures"}))
    run_pipeline(p, resolve_trials(trials), RunOptions(out_dir=out, chunk_frames=16))
    meta = out / "t0.zarr" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["kinegait"]["format_version"] = 99
    meta.write_text(json.dumps(doc))
    res = run_pipeline(p, resolve_trials(trials), RunOptions(out_dir=out, chunk_frames=16, force=True))
    assert [f["trial"] for f in res.failures] == ["t0"] and "newer" in res.failures[0]["error"], res.failures
    (got,) = json.loads((out / "notes-failures.json").read_text())
    assert got["trial"] == "t0" and got["subject"] == "" and "newer" in got["error"]
    assert (out / "notes-summary.txt").read_text().split() == ["t1"]


def test_another_file_under_an_imported_trial_id_is_named(tmp_path: Path) -> None:
    """A different file with the id of a trial already imported into --out replaces that store: the
    plan and the run say so, naming the earlier input (the audit's case: it was only 'input changed',
    which reads as an edit of the same file)."""
    a = make_trials(tmp_path / "a", 1)
    b = make_trials(tmp_path / "b", 1)  # b/t0.synth.yaml: the same trial id t0
    opts = RunOptions(out_dir=tmp_path / "out", chunk_frames=16)
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(a), opts)
    plan = {(r["trial"], r["node"]): r["reason"] for r in plan_pipeline(p, resolve_trials(b), opts)}
    want = f"replaces the store imported from {a[0]} (the same trial id)"
    assert plan[("t0", "src")] == want
    res = run_pipeline(p, resolve_trials(b), opts)
    assert {(r["node"], r["reason"]) for r in res.results if r["node"] == "src"} == {("src", want)}
    Path(b[0]).write_text(Path(b[0]).read_text().replace("seed: 0", "seed: 5"))  # the same file, edited
    assert {r["reason"] for r in plan_pipeline(p, resolve_trials(b), opts) if r["node"] == "src"} == {"input changed"}


def test_another_store_under_a_trial_id_already_in_out_is_named(tmp_path: Path) -> None:
    """Two trial stores with one trial id (a replayed copy keeps its source's id), run one after the
    other into the same --out: the second run's outputs replace the first's under that id, and the
    run says so (the new-user walk-through: they were overwritten without a word). The same store
    again, or an imported recording (its store is --out's own), gives no note."""
    make = make_trials(tmp_path / "in", 1)
    opts = RunOptions(out_dir=tmp_path / "stores", chunk_frames=16)
    p = pipeline_from_dict(SPEC)
    run_pipeline(p, resolve_trials(make), opts)  # imports t0 into stores/t0.zarr
    copy = tmp_path / "copy" / "t0.zarr"
    shutil.copytree(tmp_path / "stores" / "t0.zarr", copy)
    out = RunOptions(out_dir=tmp_path / "out", chunk_frames=16)
    assert run_pipeline(p, resolve_trials([str(tmp_path / "stores" / "t0.zarr")]), out).notes == []
    assert run_pipeline(p, resolve_trials([str(tmp_path / "stores" / "t0.zarr")]), out).notes == []
    res = run_pipeline(p, resolve_trials([str(copy)]), out)
    (note,) = res.notes
    assert note.startswith(f"t0: the last run into {out.out_dir} took this trial id from another store, "
                           f"{(tmp_path / 'stores' / 't0.zarr').resolve()}") and note.endswith("in their place")
    assert str(copy) in note
    assert json.loads((out.out_dir / "run-report.json").read_text())["notes"] == [note]
    assert run_pipeline(p, resolve_trials(make), opts).notes == []  # the recording again: its own store
    # a run report of unexpected shape (hand-edited, another tool's) gives no note and no traceback
    for bad in ({"trials": 5}, {"trials": [{"trial": "t0", "store_path": 7}]}, [1, 2],
                {"trials": [{"trial": "t0", "store_path": "relative/t0.zarr"}]}):
        (out.out_dir / "run-report.json").write_text(json.dumps(bad))
        assert run_pipeline(p, resolve_trials([str(copy)]), out).notes == [], bad
