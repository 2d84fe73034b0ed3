"""Recordings and motion files that cannot be read (permissions, I/O errors) are refused naming the file,
never a bare PermissionError traceback: a frame image, a frame directory that cannot be listed, an
Azure MKV (auto-detection opened it unguarded) and a C3D (its header is read before ezc3d). The tests
run as any user, so the error is raised where the file is opened."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.mocap_io import MotionFileError, load_motion
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.frame_dir import write_frame_dir
from kinegait.stages.source.recording import open_recording


def _deny(monkeypatch: pytest.MonkeyPatch, victim: Path) -> None:
    """Opening, reading or listing ``victim`` raises PermissionError, as for a file of another user's (mode 000)."""
    real_open, real_fromfile, real_scandir = Path.open, np.fromfile, os.scandir

    def check(p: object) -> None:
        if Path(str(p)) == victim:
            raise PermissionError(13, "Permission denied", str(p))

    def path_open(self: Path, *a: object, **k: object) -> object:
        check(self)
        return real_open(self, *a, **k)

    def fromfile(file: object, *a: object, **k: object) -> object:
        check(file)
        return real_fromfile(file, *a, **k)

    def scandir(p: object = ".") -> object:
        check(p)
        return real_scandir(p)

    monkeypatch.setattr(Path, "open", path_open)
    monkeypatch.setattr(np, "fromfile", fromfile)
    monkeypatch.setattr(os, "scandir", scandir)


def _deny_entries(monkeypatch: pytest.MonkeyPatch, folder: Path) -> None:
    """``Path.is_file`` on an entry of ``folder`` raises PermissionError, as in a 0700 folder of another user."""
    real_is_file = Path.is_file

    def is_file(self: Path) -> bool:
        if self.parent == folder:
            raise PermissionError(13, "Permission denied", str(self))
        return real_is_file(self)

    monkeypatch.setattr(Path, "is_file", is_file)


def _rec(tmp_path: Path) -> Path:
    ir = np.full((2, 424, 512), 100, np.uint16)
    return write_frame_dir(tmp_path / "rec", ir, ir.copy(), [0, 33_333])


def test_unreadable_frame_image_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = _rec(tmp_path)
    _deny(monkeypatch, d / "000001_depth.png")
    with open_recording(d) as r, pytest.raises(RecordingError, match=r"rec/000001_depth\.png: cannot read: .*Permission"):
        list(r.frames())


def test_frame_directory_that_cannot_be_listed_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = _rec(tmp_path)
    _deny(monkeypatch, d)
    with pytest.raises(RecordingError, match=r"rec: cannot list the frame files: .*Permission denied"):
        open_recording(d)


def test_unreadable_mkv_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "r.mkv"
    f.write_bytes(b"\x1a\x45\xdf\xa3" + bytes(60))
    _deny(monkeypatch, f)
    with pytest.raises(RecordingError, match=r"r\.mkv: cannot read: .*Permission denied"):
        open_recording(f).meta  # noqa: B018


def test_unreadable_c3d_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "w.c3d"
    f.write_bytes(bytes(1024))
    _deny(monkeypatch, f)
    with pytest.raises(MotionFileError, match=r"w\.c3d: cannot read C3D: .*Permission denied"):
        load_motion(f)


def test_folder_of_another_user_whose_entries_cannot_be_examined_names_it(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The second review: in a mode-0700 folder of another user, ``Path.is_file`` on an entry raises
    PermissionError (Python ignores only ENOENT, ENOTDIR, EBADF, ELOOP); format detection raised it bare."""
    d = _rec(tmp_path)
    _deny_entries(monkeypatch, d)
    with pytest.raises(RecordingError, match=r"rec: cannot read it \(Permission denied: .*rec/.*\): check its "
                                             r"permissions"):
        open_recording(d)


def test_trial_arguments_and_the_plan_name_a_folder_that_cannot_be_examined(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The third review: resolving the trial arguments raised the bare PermissionError of TrialStore.is_store
    (Path.is_file on zarr.json in another user's folder), and the recording source's refusal (a ValueError)
    escaped the runner's check of each trial, failing the plan of the whole cohort."""
    from kinegait.stages.source.recording import RecordingSource

    from kinegait.cohort import CohortError, resolve_trials
    from kinegait.runner import _unreadable

    d = _rec(tmp_path)
    _deny_entries(monkeypatch, d)
    with pytest.raises(CohortError, match=r"rec: cannot read it: Permission denied \(.*rec/zarr\.json\); check its "
                                          r"permissions"):
        resolve_trials([str(d)])
    why = _unreadable(RecordingSource, str(d))
    assert why is not None and why.startswith(f"{d}: cannot read it (Permission denied") and why.count(str(d)) == 2
