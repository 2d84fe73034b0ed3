"""A new SQLite server database (and its WAL files) is readable by its owner only: it holds the
visits' gait reports and artifacts in clear."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from kinegait.server.service import Service, Settings


def test_new_sqlite_database_is_owner_only(tmp_path: Path) -> None:
    old = os.umask(0o022)  # the usual default: new files are world-readable
    try:
        svc = Service(Settings(db_url=f"sqlite:///{tmp_path / 'srv.db'}", key_file=tmp_path / "srv.key",
                               argon2_time_cost=1, argon2_memory_kib=1024))
        svc.create_clinic("Clinic A")
    finally:
        os.umask(old)
    files = sorted(p.name for p in tmp_path.glob("srv.db*"))
    assert "srv.db" in files and "srv.db-wal" in files, files
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.glob("srv.db*")}
    assert all(m & 0o077 == 0 for m in modes.values()), {k: oct(v) for k, v in modes.items()}
    svc.engine.dispose()


def test_memory_database_and_existing_file_are_left_alone(tmp_path: Path) -> None:
    from kinegait.server.db import make_engine

    make_engine("sqlite://").dispose()
    make_engine("sqlite:///:memory:").dispose()
    existing = tmp_path / "old.db"
    existing.touch(0o640)
    make_engine(f"sqlite:///{existing}").dispose()
    assert stat.S_IMODE(existing.stat().st_mode) == 0o640 & ~_umask()


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m
