"""Every CLI command explains each of its arguments and options in --help."""

from __future__ import annotations

from typing import Any

import typer

from kinegait.cli import get_app


def _commands(cmd: Any, path: str = "kinegait") -> list[tuple[str, Any]]:
    found = [(path, cmd)]
    for name, sub in getattr(cmd, "commands", {}).items():  # groups (typer's, not click.Group here)
        found += _commands(sub, f"{path} {name}")
    return found


def test_every_argument_and_option_has_help() -> None:
    root = typer.main.get_command(get_app())
    missing = [f"{path} {p.name}" for path, cmd in _commands(root) for p in cmd.params
               if p.name != "help" and not (getattr(p, "help", None) or "").strip()]
    assert not missing, "no --help text: " + ", ".join(missing)
