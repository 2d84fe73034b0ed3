"""`kinegait subject apply --replace EMPTY.yaml` cleared the trials' subject models without a word (an
empty file read as "no dimensions"); an empty file is refused, '{}' still gives none on purpose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from kinegait.stages.commands.subject import subject_app
from typer.testing import CliRunner

from kinegait.store import TrialStore
from kinegait.trial import TrialInfo


def _store(path: Path) -> Path:
    with TrialStore.create(path, TrialInfo(trial_id="t", subject_model={"height_m": 1.75})) as s:
        s.frames_writer(4, 6).append(np.ones((2, 4, 6), np.uint16), np.ones((2, 4, 6), np.uint16),
                                     np.array([0, 33333], np.int64))
    return path


def test_empty_subject_file_is_refused_and_the_model_kept(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")
    empty = tmp_path / "S01.yaml"
    for text in ("", "\n  \n"):
        empty.write_text(text)
        r = CliRunner().invoke(subject_app, ["apply", str(empty), str(st), "--replace"])
        assert r.exit_code == 2, r.output
        assert "S01.yaml: the file is empty" in r.output and "a file of only '{}' gives none" in r.output
        assert TrialStore.open(st).info.subject_model == {"height_m": 1.75}
    empty.write_text("{}\n")
    r = CliRunner().invoke(subject_app, ["apply", str(empty), str(st), "--replace"])
    assert r.exit_code == 0, r.output
    assert TrialStore.open(st).info.subject_model == {}
