"""Alembic 0004: a database migrated by the first 0003 (patients.personal_bound varchar(400)) gets Text,
so a long non-ASCII patient code's binding fits (review 3, item 9). PostgreSQL enforces the length."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from kinegait.server.db import make_engine, migrate
from sqlalchemy import inspect, text

PG_URL = os.environ.get("KINEGAIT_TEST_PG_URL", "")


def _wipe(engine) -> None:  # type: ignore[no-untyped-def]
    with engine.begin() as conn:
        for t in inspect(conn).get_table_names():
            conn.execute(text(f'DROP TABLE IF EXISTS "{t}" CASCADE'))


@pytest.mark.skipif(not PG_URL, reason="needs KINEGAIT_TEST_PG_URL (set by .ci/services.sh)")
def test_a_0003_varchar_database_is_upgraded_to_text() -> None:
    engine = make_engine(PG_URL)
    try:
        _wipe(engine)
        migrate(engine, "0003")
        with engine.begin() as conn:  # as the first 0003 made it
            conn.execute(text("ALTER TABLE patients ALTER COLUMN personal_bound TYPE varchar(400)"))
            assert any(c["name"] == "personal_bound" and getattr(c["type"], "length", None) == 400
                       for c in inspect(conn).get_columns("patients"))
        migrate(engine)
        with engine.connect() as conn:
            col = {c["name"]: c for c in inspect(conn).get_columns("patients")}["personal_bound"]
            assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0004"
            typ = conn.execute(text("SELECT data_type FROM information_schema.columns WHERE table_name = 'patients' "
                                    "AND column_name = 'personal_bound'")).scalar()
        assert typ == "text" and getattr(col["type"], "length", None) is None
        migrate(engine)  # at head: nothing to do
    finally:
        _wipe(engine)
        engine.dispose()


def test_0004_is_a_no_op_on_sqlite(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'd.db'}")
    migrate(engine)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0004"
        assert "personal_bound" in {c["name"] for c in inspect(conn).get_columns("patients")}
    engine.dispose()
