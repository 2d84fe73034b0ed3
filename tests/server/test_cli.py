"""``kinegait server ...`` administration commands and ``kinegait serve`` argument checks."""

from __future__ import annotations

from pathlib import Path

import typer
from kinegait.stages.commands.serve import register
from typer.testing import CliRunner


def _app() -> typer.Typer:
    app = typer.Typer()
    register(app)

    @app.callback()
    def _cb() -> None: ...

    return app


def test_admin_commands_end_to_end(tmp_path: Path) -> None:
    app, run = _app(), CliRunner()
    common = ["--db", f"sqlite:///{tmp_path / 's.db'}", "--key-file", str(tmp_path / "k.key")]

    def go(*args: str, env: dict[str, str] | None = None):  # type: ignore[no-untyped-def]
        return run.invoke(app, ["server", *args, *common], env=env)

    r = go("create-clinic", "X")
    assert r.exit_code == 2 and "kinegait server init" in r.output  # no key file yet
    assert go("init").exit_code == 0 and (tmp_path / "k.key").stat().st_mode & 0o077 == 0
    assert go("create-clinic", "North").exit_code == 0
    r = go("create-clinic", "North")
    assert r.exit_code == 1 and "already exists" in r.output
    r = go("create-user", "ann", "--role", "clinician", "--clinic", "North", "--password-env", "PW",
           env={"PW": "a long password"})
    assert r.exit_code == 0 and "clinician 'ann' created" in r.output
    r = go("create-user", "bob", "--role", "wizard", "--password-env", "PW", env={"PW": "a long password"})
    assert r.exit_code == 2 and "role must be one of" in r.output
    r = go("create-user", "cat", "--role", "admin", "--password-env", "PW", env={"PW": "short"})
    assert r.exit_code == 2 and "at least 8" in r.output
    r = go("create-api-key", "--clinic", "North")
    assert r.exit_code == 0
    key = next(line for line in r.output.splitlines() if line.startswith("kgk_"))
    r = go("demo", "--clinic", "North", "--patients", "2", "--visits", "2")
    assert r.exit_code == 0 and "4 synthetic visits" in r.output
    assert go("assign", "ann", "1").exit_code == 0
    r = go("assign", "nobody", "1")
    assert r.exit_code == 1 and "no clinician" in r.output
    r = go("rotate-key", "--retire")
    assert r.exit_code == 0 and "version 2 active; 2 records re-wrapped" in r.output and "[1]" in r.output
    assert go("revoke-api-key", key.split("_")[1]).exit_code == 0
    assert go("revoke-api-key", "nope").exit_code == 1


def test_serve_checks_tls_arguments(tmp_path: Path) -> None:
    r = CliRunner().invoke(_app(), ["serve", "--tls-cert", str(tmp_path / "c.pem")])
    assert r.exit_code == 2 and "both --tls-cert and --tls-key" in r.output
    r = CliRunner().invoke(_app(), ["serve", "--tls-cert", str(tmp_path / "c.pem"), "--tls-key", str(tmp_path / "k")])
    assert r.exit_code == 2 and "file not found" in r.output
