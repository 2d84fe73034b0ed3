"""`kinegait import` into a path that cannot be written says so (it was a FileNotFoundError /
NotADirectoryError traceback), and a motion-capture file given as a recording is told which source
reads it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from kinegait.stages.commands.recording import register
from kinegait.stages.source.frame_dir import write_frame_dir
from typer.testing import CliRunner


def _cli() -> typer.Typer:
    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop() -> None:  # a second command keeps typer's subcommand form ("import SRC OUT")
        """Nothing."""

    return app


def test_unwritable_out_is_an_error_not_a_traceback(tmp_path: Path) -> None:
    ir = np.full((3, 8, 10), 100, np.uint16)
    src = write_frame_dir(tmp_path / "rec", ir, ir.copy(), np.arange(3) * 33333)
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "afile" / "t.zarr"  # its parent is a file
    r = CliRunner().invoke(_cli(), ["import", str(src), str(out)])
    assert r.exit_code == 1, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    assert f"cannot import {src} into {out}: " in r.output


def test_motion_file_given_to_import_is_told_its_source(tmp_path: Path) -> None:
    trc = tmp_path / "walk.trc"
    trc.write_text("PathFileType\t4\t(X/Y/Z)\twalk.trc\n")
    r = CliRunner().invoke(_cli(), ["import", str(trc), str(tmp_path / "t.zarr")])
    assert r.exit_code == 1, r.output
    assert "walk.trc: not a recognised recording" in r.output and "source is 'mocap'" in r.output


def test_trial_store_with_a_cut_zarr_json_says_so(tmp_path: Path) -> None:
    """It was 'not a recognised recording (expected a frame directory ...)'."""
    from kinegait.store import TrialStore
    from kinegait.trial import TrialInfo

    st = tmp_path / "s.zarr"
    with TrialStore.create(st, TrialInfo(trial_id="s", width=10, height=8)) as s:
        s.frames_writer(8, 10).append(np.ones((2, 8, 10), np.uint16), np.ones((2, 8, 10), np.uint16),
                                      np.array([0, 33333], np.int64))
    text = (st / "zarr.json").read_text()
    (st / "zarr.json").write_text(text[: len(text) // 2])
    r = CliRunner().invoke(_cli(), ["import", str(st), str(tmp_path / "t.zarr")])
    assert r.exit_code == 1, r.output
    assert "s.zarr/zarr.json: cannot open zarr group" in r.output and "a damaged trial store" in r.output
