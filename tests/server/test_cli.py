"""``kinegait server ...`` administration commands and ``kinegait serve`` argument checks."""

from __future__ import annotations

from pathlib import Path

import typer
from kg_server_helpers import commands_app  # type: ignore[import-not-found]
from kinegait.stages.commands.serve import register
from typer.testing import CliRunner


def _app() -> typer.Typer:
    return commands_app(register)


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
    assert r.exit_code == 2 and "no clinician" in r.output  # a bad command-line value
    r = go("rotate-key", "--retire")
    assert r.exit_code == 0 and "version 2 active; 2 records re-wrapped" in r.output and "[1]" in r.output
    assert go("revoke-api-key", key.split("_")[1]).exit_code == 0
    assert go("revoke-api-key", "nope").exit_code == 2


def test_bad_names_exit_2_with_the_closest_names(tmp_path: Path) -> None:
    """A typo in a clinic, role or clinician name is a usage error (exit 2) naming the closest names."""
    app, run = _app(), CliRunner()
    common = ["--db", f"sqlite:///{tmp_path / 's.db'}", "--key-file", str(tmp_path / "k.key")]
    pw = {"PW": "a long password"}

    def go(*args: str, env: dict[str, str] | None = None):  # type: ignore[no-untyped-def]
        return run.invoke(app, ["server", *args, *common], env=env)

    assert go("init").exit_code == 0
    for name in ("Gait Lab North", "Gait Lab South", "Rehab Centre"):
        assert go("create-clinic", name).exit_code == 0
    r = go("create-user", "alice", "--role", "clinician", "--clinic", "Gait Lab Nort", "--password-env", "PW", env=pw)
    assert r.exit_code == 2, r.output
    assert "no clinic named 'Gait Lab Nort'" in r.output and "did you mean 'Gait Lab North'" in r.output
    assert "'Rehab Centre'" not in r.output  # only the close ones
    r = go("create-user", "alice", "--role", "clinican", "--clinic", "Gait Lab North", "--password-env", "PW",
           env=pw)
    assert r.exit_code == 2 and "did you mean 'clinician'?" in r.output, r.output
    r = go("create-api-key", "--clinic", "gait lab south")
    assert r.exit_code == 2 and "did you mean 'Gait Lab South'" in r.output, r.output
    r = go("create-api-key", "--clinic", "Elsewhere")  # nothing close: the clinics are listed
    assert r.exit_code == 2 and "clinics: 'Gait Lab North', 'Gait Lab South', 'Rehab Centre'" in r.output, r.output
    assert go("create-user", "alice", "--role", "clinician", "--clinic", "Gait Lab North", "--password-env", "PW",
              env=pw).exit_code == 0
    r = go("assign", "alcie", "1")
    assert r.exit_code == 2 and "did you mean 'alice'?" in r.output, r.output
    r = go("create-user", "alice", "--role", "admin", "--password-env", "PW", env=pw)
    assert r.exit_code == 1 and "already exists" in r.output  # a conflict, not a bad value


def test_serve_checks_tls_arguments(tmp_path: Path) -> None:
    r = CliRunner().invoke(_app(), ["serve", "--tls-cert", str(tmp_path / "c.pem")])
    assert r.exit_code == 2 and "both --tls-cert and --tls-key" in r.output
    r = CliRunner().invoke(_app(), ["serve", "--tls-cert", str(tmp_path / "c.pem"), "--tls-key", str(tmp_path / "k")])
    assert r.exit_code == 2 and "file not found" in r.output


def test_serve_refuses_plain_http_on_a_network(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Over plain http on a network interface the passwords, session cookies and reports travel
    readable: refused unless TLS is given or terminated by a proxy (then the cookies are Secure)."""
    import uvicorn
    from kinegait.stages.common.hosts import is_loopback_host

    ran: list[dict] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: ran.append({"app": app, **kw}))
    common = ["--db", f"sqlite:///{tmp_path / 's.db'}", "--key-file", str(tmp_path / "k.key")]
    r = CliRunner().invoke(_app(), ["serve", "--host", "0.0.0.0", *common])
    assert r.exit_code == 2 and "--host 0.0.0.0: serving on a network without TLS" in r.output, r.output
    assert not ran
    for host in ("127.0.0.1", "localhost", "::1"):
        r = CliRunner().invoke(_app(), ["serve", "--host", host, *common])
        assert r.exit_code == 0, r.output
    assert [k["host"] for k in ran] == ["127.0.0.1", "localhost", "::1"]
    assert not ran[0]["app"].state.service.settings.secure_cookies
    r = CliRunner().invoke(_app(), ["serve", "--host", "0.0.0.0", "--tls-proxy", *common])
    assert r.exit_code == 0, r.output
    assert ran[-1]["host"] == "0.0.0.0" and ran[-1]["app"].state.service.settings.secure_cookies
    assert [is_loopback_host(h) for h in ("127.0.0.2", "[::1]", "10.0.0.5", "gait.example.org", "x.localhost")] == [
        True, True, False, False, False]
