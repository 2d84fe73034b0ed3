"""kinegait inspect draws a legend explaining its marks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from kinegait.stages.commands import inspect as inspect_cmd
from kinegait.stages.commands.inspect import LEGEND
from kinegait.stages.source.simulated import simulate_trial
from typer.testing import CliRunner


def _app() -> typer.Typer:
    app = typer.Typer()
    inspect_cmd.register(app)
    app.command("noop")(lambda: None)  # a second command keeps 'inspect' a sub-command
    return app


def test_inspect_png_has_a_legend_band(tmp_path: Path) -> None:
    import cv2

    store = tmp_path / "s.zarr"
    simulate_trial(store, {"pattern": "static", "duration_s": 0.5, "seed": 1})
    app = _app()
    png = tmp_path / "f.png"
    r = CliRunner().invoke(app, ["inspect", str(store), "--frame", "3", "--png", str(png), "--scale", "2"])
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(png))
    band = img[2 * 424:]
    assert band.shape[0] >= 9 * 2 * len(LEGEND), img.shape  # one line per legend row (truth present)
    for colour, _symbol, _text in LEGEND:
        assert (np.abs(band.astype(int) - colour).sum(axis=-1) < 60).sum() > 20, colour


def test_inspect_png_that_is_a_folder_is_refused(tmp_path: Path) -> None:
    """QA: `--png FOLDER` ended in an IsADirectoryError traceback (exit 1) after rendering, and
    left FOLDER.tmp.png beside the folder."""
    store = tmp_path / "s.zarr"
    simulate_trial(store, {"pattern": "static", "duration_s": 0.3, "seed": 1})
    app = _app()
    folder = tmp_path / "pngs"
    folder.mkdir()
    r = CliRunner().invoke(app, ["inspect", str(store), "--png", str(folder)])
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    assert f"--png {folder}: is a folder" in r.output
    assert not list(tmp_path.glob("*.png")), list(tmp_path.iterdir())
    assert not any(folder.iterdir())


def test_inspect_a_store_without_frames_says_so(tmp_path: Path) -> None:
    """A motion-capture store (trajectories only) said 'frame 0 out of range (the store has 0
    frames, 0..-1)'."""
    from kinegait.store import TrialStore
    from kinegait.trial import TrialInfo

    store = tmp_path / "walk.zarr"
    with TrialStore.create(store, TrialInfo(trial_id="walk")):
        pass
    app = _app()
    r = CliRunner().invoke(app, ["inspect", str(store), "--png", str(tmp_path / "f.png")])
    assert r.exit_code == 2 and "no IR / depth frames to draw" in r.output and "0..-1" not in r.output
    assert not (tmp_path / "f.png").exists()


def test_inspect_says_what_it_drew(tmp_path: Path) -> None:
    """The walk-through: a recording with nothing found drew the same picture as one whose pipeline
    had not run, and the command said only 'wrote inspect.png'."""
    from kinegait.artifacts import Blobs
    from kinegait.cohort import resolve_trials
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import pipeline_from_dict
    from kinegait.store import TrialStore

    store = tmp_path / "s.zarr"
    simulate_trial(store, {"pattern": "static", "duration_s": 0.3, "seed": 1})
    app = _app()
    png = tmp_path / "f.png"
    r = CliRunner().invoke(app, ["inspect", str(store), "--frame", "3", "--png", str(png)])
    assert r.exit_code == 0 and "no detect or identify products to draw yet" in r.output, r.output
    pipe = pipeline_from_dict({"kinegait": 1, "name": "d", "stages": {
        "src": {"use": "trial-store"}, "det": {"use": "kernel-cluster"}}})
    assert not run_pipeline(pipe, resolve_trials([str(store)]), RunOptions(out_dir=tmp_path / "o")).failures
    blobs = TrialStore.open(store).read_product("det", "blobs", Blobs, frames=range(3, 4))
    n = int(np.isfinite(np.asarray(blobs.centroid_px[0])[:, 0]).sum())
    assert n > 0
    r = CliRunner().invoke(app, ["inspect", str(store), "--frame", "3", "--png", str(png)])
    assert r.exit_code == 0 and f"frame 3: {n} blob(s) from det" in r.output, r.output


def test_inspect_names_what_is_wrong_with_its_arguments(tmp_path: Path) -> None:
    """The bad-input review: a missing path was 'not a kinegait trial store', a frame folder got no
    hint to import it, and '--png x.jpg' wrote PNG data under a .jpg name."""
    store = tmp_path / "s.zarr"
    simulate_trial(store, {"pattern": "static", "duration_s": 0.3, "seed": 1})
    app = _app()
    r = CliRunner().invoke(app, ["inspect", str(tmp_path / "gone.zarr")])
    assert r.exit_code == 2 and "gone.zarr: no such file or directory" in r.output, r.output
    (tmp_path / "rec").mkdir()
    r = CliRunner().invoke(app, ["inspect", str(tmp_path / "rec")])
    assert r.exit_code == 2 and "not a kinegait trial store" in r.output and "kinegait import" in r.output, r.output
    assert f"{tmp_path / 'rec'} {tmp_path / 'rec.zarr'}" in " ".join(r.output.split()), r.output
    (tmp_path / "rec2.zarr").mkdir()  # a folder named like a store: a hint import would refuse
    r = CliRunner().invoke(app, ["inspect", str(tmp_path / "rec2.zarr")])
    assert f"{tmp_path / 'rec2-import.zarr'}" in " ".join(r.output.split()), r.output
    r = CliRunner().invoke(app, ["inspect", str(store), "--png", str(tmp_path / "x.jpg")])
    assert r.exit_code == 2 and "ending in .png" in r.output, r.output
    assert not list(tmp_path.glob("x.*"))
