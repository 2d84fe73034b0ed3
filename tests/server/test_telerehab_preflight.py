"""A pipeline with the telerehab dispatcher but no server URL or API key: `kinegait run` refuses to
start (exit 2) naming the spec's line, the node and what to set; `plan` warns. It ran every trial,
queued the uploads for no server and exited 0 (the walk-through's leftover c)."""

from __future__ import annotations

from pathlib import Path

import pytest
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV
from typer.testing import CliRunner

from kinegait.cli import get_app

SPEC = """kinegait: 1
name: tele
stages:
  src: {use: kg-synth}
  det: {use: kg-bright}
  ident: {use: kg-collect}
  an: {use: kg-summary}
  tele:
    use: telerehab
    inputs: {gait: an.gait}
"""


def _files(tmp_path: Path) -> tuple[Path, Path]:
    spec = tmp_path / "tele.yaml"
    spec.write_text(SPEC)
    trial = tmp_path / "t0.synth.yaml"
    trial.write_text("n_frames: 12\nseed: 0\n")
    return spec, trial


def test_run_without_server_url_refuses_to_start(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(URL_ENV, raising=False)
    monkeypatch.setenv(API_KEY_ENV, "kgk_x")
    spec, trial = _files(tmp_path)
    out = tmp_path / "out"
    r = CliRunner().invoke(get_app(), ["run", str(spec), str(trial), "--out", str(out)])
    assert r.exit_code == 2, r.output
    assert f"{spec}:8: stages.tele (telerehab): no server URL" in r.output and URL_ENV in r.output, r.output
    assert not out.exists()  # nothing ran
    r = CliRunner().invoke(get_app(), ["plan", str(spec), str(trial), "--out", str(out)])
    assert r.exit_code == 0 and "warning:" in r.output and "no server URL" in r.output, r.output


def test_run_without_api_key_refuses_to_start(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(URL_ENV, "http://127.0.0.1:9")
    monkeypatch.delenv(API_KEY_ENV, raising=False)
    spec, trial = _files(tmp_path)
    r = CliRunner().invoke(get_app(), ["run", str(spec), str(trial), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2, r.output
    assert "no API key for http://127.0.0.1:9" in r.output and API_KEY_ENV in r.output, r.output


def test_run_with_both_starts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An unreachable server is no preflight problem: the uploads stay queued, the run succeeds."""
    monkeypatch.setenv(URL_ENV, "http://127.0.0.1:9")  # nothing listens on the discard port
    monkeypatch.setenv(API_KEY_ENV, "kgk_x")
    spec, trial = _files(tmp_path)
    cfg = "--set", "tele.with.max_wait_s=0.5", "--set", "tele.with.attempts=1"
    r = CliRunner().invoke(get_app(), ["run", str(spec), str(trial), "--out", str(tmp_path / "out"), *cfg])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "telerehab-outbox.sqlite").exists()
