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
