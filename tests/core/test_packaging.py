"""`stages/` ships as `kinegait.stages`: every module and entry point is in the wheel; `import stages` fails."""

from __future__ import annotations

import configparser
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_import_stages_is_impossible_after_installation(tmp_path: Path) -> None:
    code = ("import importlib.util, sys\n"
            "import kinegait.stages.source.trial_store\n"
            "assert importlib.util.find_spec('stages') is None, 'top-level stages importable'\n"
            "assert 'stages' not in sys.modules\n")
    r = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_all_plugin_modules_import_as_kinegait_stages() -> None:
    import kinegait.stages

    assert Path(kinegait.stages.__file__).parent == REPO / "stages"
    assert "stages" not in sys.modules


def test_every_stages_package_is_listed_in_pyproject() -> None:
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    for init in (REPO / "stages").rglob("__init__.py"):
        rel = init.parent.relative_to(REPO / "stages")
        pkg = ".".join(("kinegait", "stages", *rel.parts)) if rel.parts else "kinegait.stages"
        assert pkg in listed, f"{pkg} is missing from [tool.setuptools] packages: the wheel would lack it"


@pytest.mark.slow
def test_wheel_contains_every_stage_module_and_entry_point(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path), str(REPO)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("kinegait-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        eps_txt = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
        eps = configparser.ConfigParser(delimiters=("=",))
        eps.optionxform = str  # keep case of plugin names
        eps.read_string(z.read(eps_txt).decode())
    assert not any(n.startswith("stages/") for n in names), "a top-level stages package leaked into the wheel"
    for py in (REPO / "stages").rglob("*.py"):
        want = "kinegait/stages/" + str(py.relative_to(REPO / "stages"))
        assert want in names, f"{want} missing from the wheel"
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["entry-points"]["kinegait.stages"]
    assert dict(eps["kinegait.stages"]) == declared
    for target in declared.values():
        mod = target.split(":")[0].replace(".", "/") + ".py"
        assert mod in names, f"entry point target {target} is not in the wheel"
