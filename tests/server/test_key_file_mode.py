"""The master key file is owner-only (0600) however it is written."""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

from kinegait.server import crypto


def test_saved_over_a_leftover_temporary_file_is_owner_only(tmp_path: Path) -> None:
    key = tmp_path / "master.key"
    leftover = tmp_path / "master.key.tmp"  # from an interrupted save, or made by someone else
    leftover.write_text("x")
    leftover.chmod(0o644)
    ring = crypto.Keyring.generate(key)
    ring.save()
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert crypto.Keyring.load(key).keys == ring.keys


def test_a_symlink_in_the_temporary_files_place_is_not_written_through(tmp_path: Path) -> None:
    """The review: the save opened master.key.tmp without O_EXCL, so a symlink planted there was
    followed and the keys written to its target."""
    key = tmp_path / "master.key"
    target = tmp_path / "elsewhere.txt"
    target.write_text("not yours")
    (tmp_path / "master.key.tmp").symlink_to(target)
    ring = crypto.Keyring.generate(key)
    ring.save()
    assert target.read_text() == "not yours"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and not key.is_symlink()
    assert crypto.Keyring.load(key).keys == ring.keys
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere.txt", "master.key", "master.key.tmp"]


def test_temporaries_a_crash_left_are_removed_by_the_next_save(tmp_path: Path) -> None:
    """A hard crash between mkstemp and the rename left master.key.XXXXXXXX.tmp, a copy of the keys,
    for ever. The next save removes such leftovers (of this user, older than a minute); a save in
    progress, a symlink and other files are left alone."""
    key = tmp_path / "master.key"
    ring = crypto.Keyring.generate(key)
    ring.save()
    crashed = tmp_path / "master.key.k3j_9x0a.tmp"  # the shape of mkstemp's name for this key file
    crashed.write_text("copy of the keys")
    old = time.time() - 3600
    os.utime(crashed, (old, old))
    in_progress = tmp_path / "master.key.abcdefgh.tmp"  # another save's, a moment old
    in_progress.write_text("x")
    other = tmp_path / "other.key.k3j_9x0a.tmp"
    other.write_text("x")
    os.utime(other, (old, old))
    link = tmp_path / "master.key.zzzzzzzz.tmp"
    link.symlink_to(other)
    os.utime(link, (old, old), follow_symlinks=False)
    ring.add_version()
    ring.save()
    assert not crashed.exists()
    assert in_progress.exists() and other.exists() and link.is_symlink()
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and crypto.Keyring.load(key).keys == ring.keys
    # a save's own temporary is never left: only the key file and the files above remain
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["master.key", in_progress.name, other.name, link.name])


def test_temporaries_a_crash_left_are_removed_when_the_key_file_is_loaded(tmp_path: Path) -> None:
    """The reviewer: a crash during a retirement left a copy of the retired keys until the next rotation;
    every server start loads the key file and now removes them (the same rules as the save)."""
    key = tmp_path / "master.key"
    crypto.Keyring.generate(key).save()
    crashed = tmp_path / "master.key.k3j_9x0a.tmp"
    crashed.write_text("copy of the keys being retired")
    old = time.time() - 3600
    os.utime(crashed, (old, old))
    fresh = tmp_path / "master.key.abcdefgh.tmp"  # a concurrent save's, a moment old
    fresh.write_text("x")
    crypto.Keyring.load(key)
    assert not crashed.exists() and fresh.exists()


def test_a_key_folder_that_cannot_be_listed_still_loads_and_says_so(tmp_path: Path, monkeypatch, caplog) -> None:
    """The second review: the clean-up's scandir made every start fail with a bare PermissionError where the
    key folder can be traversed but not listed (mode 0711); the key file itself is readable."""
    key = tmp_path / "master.key"
    ring = crypto.Keyring.generate(key)
    ring.save()
    real = os.scandir

    def denied(path):  # type: ignore[no-untyped-def]
        if Path(path) == tmp_path:
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(crypto.os, "scandir", denied)
    with caplog.at_level("WARNING"):
        assert crypto.Keyring.load(key).keys == ring.keys
    assert "cannot look for temporaries" in caplog.text and "master.key.XXXXXXXX.tmp" in caplog.text
