"""Dispatch products are cached in the trial store, their files live in the run's output folder."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_a_cached_report_is_written_again_where_its_files_are_missing(tmp_path) -> None:
    """The report's product sits in the trial store, its files in the run's --out: a stored trial
    run into another folder, or after its folder was deleted, gets its report again (the QA found
    neither did, while cohort.html linked to it); an intact delivery stays cached."""
    import shutil

    from kinegait.stages.commands.demo import write_walker_cohort

    from kinegait.cohort import resolve_trials
    from kinegait.runner import RunOptions, plan_pipeline, run_pipeline
    from kinegait.spec import load_pipeline

    (npz,) = write_walker_cohort(tmp_path / "in", 1, 1, 3.0, seed=2)
    p = load_pipeline(REPO / "pipelines" / "mocap.yaml")
    first = run_pipeline(p, resolve_trials([str(npz)]), RunOptions(out_dir=tmp_path / "a"))
    assert not first.failures
    (store,) = sorted((tmp_path / "a").glob("*.zarr"))
    tid = store.stem

    def report_status(out: str) -> tuple[str, str]:
        res = run_pipeline(p, resolve_trials([str(store)]), RunOptions(out_dir=tmp_path / out))
        assert not res.failures, res.failures
        (r,) = [r for r in res.results if r["node"] == "report"]
        return r["status"], r.get("reason", "")

    plan = {r["node"]: r for r in plan_pipeline(p, resolve_trials([str(store)]), RunOptions(out_dir=tmp_path / "b"))}
    assert plan["report"]["status"] == "run" and "not in" in plan["report"]["reason"], plan["report"]
    assert plan["analyze"]["status"] == "cached"
    assert report_status("b")[0] == "ran"
    assert (tmp_path / "b" / tid / "report.html").is_file() and (tmp_path / "b" / "cohort.html").is_file()
    assert report_status("b")[0] == "cached"
    shutil.rmtree(tmp_path / "b" / tid)
    status, reason = report_status("b")
    assert status == "ran" and "missing" in reason, reason
    assert (tmp_path / "b" / tid / "gait.json").is_file()
