"""Fixtures of the server tests: a server with two clinics, one user per role and some visits."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("fastapi")

# Helper modules of this folder (kg_server_helpers) are imported by the tests.
if str(Path(__file__).parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).parent))

from kg_server_helpers import World, make_world  # type: ignore[import-not-found]


@pytest.fixture(autouse=True)
def _outbox_key_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The dispatcher's outbox key (it seals queued personal fields at rest) in the test's folder,
    not in the user's ~/.config."""
    path = tmp_path / "outbox-key" / "outbox.key"
    monkeypatch.setenv("KINEGAIT_OUTBOX_KEY_FILE", str(path))
    return path


@pytest.fixture
def world(tmp_path: Path) -> World:
    return make_world(tmp_path)


@pytest.fixture(scope="module")
def mworld(tmp_path_factory: pytest.TempPathFactory) -> World:
    """A world shared by a module's read-mostly tests."""
    return make_world(tmp_path_factory.mktemp("world"))
