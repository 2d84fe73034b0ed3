"""The framework core (``kinegait/``) and the server type-check with mypy (configured in pyproject.toml).

The built-in plugins (``stages/``) are not checked yet; the core is what plugin authors build on.
"""

from __future__ import annotations

import os
from pathlib import Path

from mypy import api

ROOT = Path(__file__).resolve().parents[2]


def test_core_and_server_type_check(tmp_path: Path) -> None:
    cwd = os.getcwd()
    os.chdir(ROOT)  # the config's `files` are relative to the repository root
    try:
        out, err, status = api.run(["--config-file", str(ROOT / "pyproject.toml"),
                                    "--cache-dir", str(ROOT / ".mypy_cache")])
    finally:
        os.chdir(cwd)
    assert status == 0, f"mypy found type errors:\n{out}{err}"
    assert "Success" in out
