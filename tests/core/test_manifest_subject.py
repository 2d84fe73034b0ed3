"""A manifest row's columns replace a trial store's own: a store once run with a patient's name and
date of birth carried them into every later report of that store, for the next subject given to it
(a new-user walk-through found 'Jane Doe' in the cohort summary of a run whose manifest had no name
column and another subject code) and for the same subject after the name column was left out to
share the outputs, as the README advises. A trial given without a manifest keeps its columns."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinegait.cohort import resolve_trials
from kinegait.runner import RunOptions, manifest_changes, plan_pipeline, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import TrialStore
from kinegait.trial import TrialInfo


def _store(path: Path, info: TrialInfo) -> None:
    with TrialStore.create(path, info) as s:
        s.frames_writer().append(np.zeros((2, 424, 512), np.uint16), np.full((2, 424, 512), 2000, np.uint16),
                                 np.arange(2, dtype=np.int64) * 33333)


def _pipeline(source: str):
    """A two-node pipeline: the given source, then the kgtest plugin kg-bright."""
    return pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": source}, "d": {"use": "kg-bright"}}})


def test_another_subject_replaces_the_manifest_columns() -> None:
    info = TrialInfo(trial_id="t", subject_id="P001", manifest={"name": "Jane Doe", "condition": "pre"})
    assert manifest_changes(info, {"condition": "post"}, "S01", from_manifest=True) == {
        "manifest": {"condition": "post"}, "subject_id": "S01"}
    # the same subject with the name column left out: the name goes too
    assert manifest_changes(info, {"condition": "post"}, "P001", True) == {"manifest": {"condition": "post"}}
    assert manifest_changes(info, {"condition": "pre"}, "P001", True) == {"manifest": {"condition": "pre"}}
    assert manifest_changes(info, {"name": "Jane Doe", "condition": "pre"}, "P001", True) == {}
    # no manifest (the store given on the command line): nothing changes; without from_manifest
    # (a caller of the version before it) given columns are merged over the store's
    assert manifest_changes(info, {}, None) == {}
    assert manifest_changes(info, {"condition": "post"}, None) == {"manifest": {"name": "Jane Doe", "condition": "post"}}
    # ... and another subject replaces the columns, as the three-argument version did
    assert manifest_changes(info, {"condition": "post"}, "S09") == {"manifest": {"condition": "post"},
                                                                    "subject_id": "S09"}
    assert manifest_changes(info, {"condition": "post"}, "P001", from_manifest=False) == {
        "manifest": {"name": "Jane Doe", "condition": "post"}}


def test_a_run_with_another_subject_drops_the_earlier_personal_columns(tmp_path: Path) -> None:
    _store(tmp_path / "t1.zarr", TrialInfo(trial_id="t1", subject_id="S01", manifest={"condition": "healthy"}))
    (tmp_path / "clinic.csv").write_text("trial,subject,condition,name\nt1.zarr,P001,healthy,Jane Doe\n")
    (tmp_path / "study.csv").write_text("trial,subject,condition\nt1.zarr,S01,healthy\n")
    p, opts = _pipeline("trial-store"), RunOptions(out_dir=tmp_path / "o")
    run_pipeline(p, resolve_trials([str(tmp_path / "clinic.csv")]), opts)
    assert TrialStore.open(tmp_path / "t1.zarr").info.manifest["name"] == "Jane Doe"
    rows = {r["node"]: r for r in plan_pipeline(p, resolve_trials([str(tmp_path / "study.csv")]), opts)}
    assert "manifest.name" in rows["d"]["reason"] and "subject_id" in rows["d"]["reason"], rows["d"]
    run_pipeline(p, resolve_trials([str(tmp_path / "study.csv")]), opts)
    info = TrialStore.open(tmp_path / "t1.zarr").info
    assert info.subject_id == "S01" and info.manifest == {"condition": "healthy"}


def test_a_manifest_without_the_name_column_removes_the_name_for_the_same_subject(tmp_path: Path) -> None:
    _store(tmp_path / "t1.zarr", TrialInfo(trial_id="t1", subject_id="P001", manifest={}))
    (tmp_path / "clinic.csv").write_text("trial,subject,condition,name\nt1.zarr,P001,pre,Jane Doe\n")
    (tmp_path / "share.csv").write_text("trial,subject,condition\nt1.zarr,P001,pre\n")
    p, opts = _pipeline("trial-store"), RunOptions(out_dir=tmp_path / "o")
    run_pipeline(p, resolve_trials([str(tmp_path / "clinic.csv")]), opts)
    assert TrialStore.open(tmp_path / "t1.zarr").info.manifest == {"condition": "pre", "name": "Jane Doe"}
    run_pipeline(p, resolve_trials([str(tmp_path / "share.csv")]), opts)
    assert TrialStore.open(tmp_path / "t1.zarr").info.manifest == {"condition": "pre"}
    # the store on its own keeps what the last manifest gave it
    run_pipeline(p, resolve_trials([str(tmp_path / "t1.zarr")]), opts)
    assert TrialStore.open(tmp_path / "t1.zarr").info.manifest == {"condition": "pre"}


def test_a_new_manifest_row_for_an_imported_recording_replaces_its_columns(tmp_path: Path) -> None:
    """The same recording (imported into --out, its input unchanged) given with a new manifest row:
    the row's columns and subject replace the imported store's, in plan and run (the review found
    the name kept: the cached import never looked at the row)."""
    (tmp_path / "walk.synth.yaml").write_text("n_frames: 12\nseed: 1\nsubject: S07\n")  # the recording's own
    (tmp_path / "clinic.csv").write_text("trial,subject,condition,name\nwalk.synth.yaml,P001,pre,Jane Doe\n")
    (tmp_path / "share.csv").write_text("trial,subject,condition\nwalk.synth.yaml,S09,pre\n")
    p, opts = _pipeline("kg-synth"), RunOptions(out_dir=tmp_path / "o")
    run_pipeline(p, resolve_trials([str(tmp_path / "clinic.csv")]), opts)
    store = tmp_path / "o" / "walk.zarr"
    assert TrialStore.open(store).info.manifest == {"condition": "pre", "name": "Jane Doe"}
    rows = {r["node"]: r for r in plan_pipeline(p, resolve_trials([str(tmp_path / "share.csv")]), opts)}
    assert rows["s"]["status"] == "update" and "manifest.name" in rows["s"]["reason"], rows["s"]
    assert rows["d"]["status"] == "run", rows["d"]
    res = run_pipeline(p, resolve_trials([str(tmp_path / "share.csv")]), opts)
    src = next(r for r in res.results if r["node"] == "s")
    assert src["status"] == "cached" and "manifest applied" in src["reason"], src
    info = TrialStore.open(store).info
    assert info.subject_id == "S09" and info.manifest == {"condition": "pre"}
    # the recording on its own (no manifest): the store keeps what the last row gave it
    run_pipeline(p, resolve_trials([str(tmp_path / "walk.synth.yaml")]), opts)
    assert TrialStore.open(store).info.manifest == {"condition": "pre"}
    assert TrialStore.open(store).info.subject_id == "S09"
    # a row with an empty subject cell: the recording's own subject, as a fresh import gives it
    # (the second review: S09 stayed, while --force gave the recording's)
    (tmp_path / "nosubj.csv").write_text("trial,subject,condition\nwalk.synth.yaml,,pre\n")
    rows = {r["node"]: r for r in plan_pipeline(p, resolve_trials([str(tmp_path / "nosubj.csv")]), opts)}
    assert rows["s"]["status"] == "update" and "subject_id" in rows["s"]["reason"], rows["s"]
    run_pipeline(p, resolve_trials([str(tmp_path / "nosubj.csv")]), opts)
    assert TrialStore.open(store).info.subject_id == "S07"
    run_pipeline(p, resolve_trials([str(tmp_path / "nosubj.csv")]), RunOptions(out_dir=tmp_path / "o", force=True))
    assert TrialStore.open(store).info.subject_id == "S07"
