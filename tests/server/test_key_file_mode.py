"""The master key file is owner-only (0600) however it is written."""

from __future__ import annotations

import stat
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
