"""The package type-checks with mypy (configured in pyproject.toml's ``[tool.mypy]``).

Checked: the framework core (``kinegait/``), the server (``server/``, installed as ``kinegait.server``)
and the built-in plugins (``stages/``, installed as ``kinegait.stages``): every module must stay clean.

mypy cannot follow setuptools' ``package-dir`` mapping (neither from the source tree nor through the
editable install's import hook), so a plain ``mypy stages`` would name the plugins ``stages.*`` and see
every ``kinegait.stages`` / ``kinegait.server`` import as an unresolved ``Any``. The test therefore
checks ``-p kinegait`` on a tree of symbolic links laid out as installed (built from pyproject's
``[tool.setuptools.package-dir]``), so imports between modules are typed.
"""

from __future__ import annotations

import os
import shutil
import tomllib
from pathlib import Path

from mypy import api

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "kinegait"


def package_dirs() -> dict[str, str]:
    """Package name -> source folder (relative to ROOT), from pyproject's setuptools package-dir."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        cfg = tomllib.load(f)
    dirs: dict[str, str] = cfg["tool"]["setuptools"]["package-dir"]
    return dirs


def build_tree(dest: Path) -> None:
    """Lay ``dest/kinegait/...`` out as installed: one symbolic link per file or folder of each package.

    A package mapped to its own folder (``kinegait.stages`` -> ``stages/``) is a link to that folder.
    """
    dirs = package_dirs()
    if dest.exists():
        shutil.rmtree(dest)
    top = dest / PACKAGE
    top.mkdir(parents=True)
    mapped = {name.split(".")[1] for name in dirs if name.startswith(PACKAGE + ".")}
    for entry in sorted((ROOT / dirs[PACKAGE]).iterdir()):
        if entry.name == "__pycache__" or entry.name in mapped:
            continue
        (top / entry.name).symlink_to(entry)
    for name, folder in dirs.items():
        parts = name.split(".")
        if parts[0] != PACKAGE or len(parts) == 1:
            continue
        assert len(parts) == 2, f"package-dir {name}: only sub-packages of {PACKAGE} are laid out"
        (top / parts[1]).symlink_to(ROOT / folder)


def source_path(line: str) -> str:
    """A mypy message with the tree's path (``kinegait/stages/x.py``) turned back into the repository's."""
    for name, folder in sorted(package_dirs().items(), key=lambda kv: -len(kv[0])):
        prefix = name.replace(".", "/") + "/"
        if line.startswith(prefix):
            return folder.rstrip("/") + "/" + line[len(prefix):]
    return line


def run_mypy() -> tuple[str, str, int]:
    """mypy's report (paths as in the repository), its stderr and its exit status."""
    cache = ROOT / ".mypy_cache"
    tree = cache / "package-tree"  # a fixed place, so mypy's cache stays valid between runs
    build_tree(tree)
    cwd = os.getcwd()
    os.chdir(tree)
    try:
        out, err, status = api.run(["--config-file", str(ROOT / "pyproject.toml"),
                                    "--cache-dir", str(cache), "-p", PACKAGE])
    finally:
        os.chdir(cwd)
    return "\n".join(source_path(line) for line in out.splitlines()), err, status


def test_package_type_checks() -> None:
    report, err, status = run_mypy()
    assert status == 0, f"mypy found type errors:\n{report}\n{err}"
    assert "Success" in report


if __name__ == "__main__":  # python tests/core/test_typing.py: the same check, report on stdout
    report, err, status = run_mypy()
    print(report, err, sep="\n")
    raise SystemExit(status)
