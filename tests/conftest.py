"""Shared test fixtures. The tiny third-party plugin package ``kgtest`` (tests/plugins) is put on
sys.path and PYTHONPATH so that its entry points are discovered here and in worker processes."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PLUGINS = REPO / "tests" / "plugins"
SHARED = Path(os.environ.get("KINEGAIT_SHARED", REPO.parent / "shared"))

if str(PLUGINS) not in sys.path:
    sys.path.insert(0, str(PLUGINS))
os.environ["PYTHONPATH"] = os.pathsep.join([str(PLUGINS), *filter(None, [os.environ.get("PYTHONPATH")])])


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only ../shared folder (real mocap trials, Kinect sample); skips when absent."""
    if not (SHARED / "data").is_dir():
        pytest.skip(f"shared data not found at {SHARED} (set KINEGAIT_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def realgait_dir(shared_dir: Path) -> Path:
    d = shared_dir / "data" / "realgait"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    return d
