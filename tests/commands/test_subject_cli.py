"""`kinegait subject measure` refuses bad --out values before running anything."""

from __future__ import annotations

from pathlib import Path

from kinegait.stages.commands.subject import subject_app
from kinegait.stages.source.simulated import simulate_trial
from typer.testing import CliRunner

from kinegait.store import TrialStore


def test_measure_out_that_is_a_folder_is_refused_before_the_pipeline(tmp_path: Path) -> None:
    """QA: `--out FOLDER --overwrite` ran the static pipeline (writing its products into the store),
    then ended in an IsADirectoryError traceback."""
    store = tmp_path / "static.zarr"
    simulate_trial(store, {"pattern": "static", "duration_s": 0.3, "seed": 2})
    folder = tmp_path / "subjects"
    folder.mkdir()
    for extra in ([], ["--overwrite"]):
        r = CliRunner().invoke(subject_app, ["measure", str(store), "--out", str(folder), *extra])
        assert r.exit_code == 2, r.output
        assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
        assert f"--out {folder}: is a folder" in r.output
    assert not any(folder.iterdir())
    assert "products" not in TrialStore.open(store).root  # nothing ran
