"""Two processes opening an outbox of before at once: the one that adds the personal_rest column
second no longer fails with 'duplicate column name' (review 3, item 8)."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import pytest
from kinegait.stages.common import outbox as outbox_mod
from kinegait.stages.common.outbox import Outbox


def _old_outbox(path: Path) -> None:
    schema = outbox_mod.SCHEMA.replace(",\n    personal_rest TEXT\n", "\n")
    assert "personal_rest" not in schema
    db = sqlite3.connect(path)
    db.executescript(schema)
    db.close()


def test_the_column_added_meanwhile_by_another_process(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "o.sqlite"
    _old_outbox(path)
    real = sqlite3.connect

    class Racy(sqlite3.Connection):
        def execute(self, sql: str, *args: Any) -> Any:  # type: ignore[override]
            if not sql.startswith("PRAGMA table_info(items)"):
                return super().execute(sql, *args)
            rows = list(super().execute(sql, *args))
            other = real(path, timeout=30)  # the other process, between this one's check and its ALTER
            other.execute("ALTER TABLE items ADD COLUMN personal_rest TEXT")
            other.commit()
            other.close()
            return rows

    monkeypatch.setattr(outbox_mod.sqlite3, "connect", lambda *a, **k: real(*a, factory=Racy, **k))
    Outbox(path, key_file=tmp_path / "k")  # raised sqlite3.OperationalError: duplicate column name
    monkeypatch.setattr(outbox_mod.sqlite3, "connect", real)
    box = Outbox(path, key_file=tmp_path / "k")
    assert box.enqueue("k1", "t1", "", {"patient": {"code": "A1"}}, {"name": "N"}, False, [])
    assert box.get("k1") is not None


def test_another_error_is_not_swallowed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "o.sqlite"
    _old_outbox(path)
    real = sqlite3.connect

    class Failing(sqlite3.Connection):
        def execute(self, sql: str, *args: Any) -> Any:  # type: ignore[override]
            if sql.startswith("ALTER TABLE"):
                raise sqlite3.OperationalError("database is locked")
            return super().execute(sql, *args)

    monkeypatch.setattr(outbox_mod.sqlite3, "connect", lambda *a, **k: real(*a, factory=Failing, **k))
    with pytest.raises(sqlite3.OperationalError, match="database is locked"):
        Outbox(path, key_file=tmp_path / "k")
