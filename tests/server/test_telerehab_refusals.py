"""The telerehab dispatcher against an in-process server that refuses: a wrong API key (401), a key
that may not upload (403) and a refused upload (422) fail the node with the server's URL and detail,
are not retried, and lose nothing (the row stays in the outbox)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from kinegait.server.demo import synthetic_report
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV, Telerehab, TelerehabError

from kinegait.artifacts import GaitResult
from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

URL = "https://telerehab.test:8765"
FAST = {"attempts": 6, "backoff_base_s": 0.01, "backoff_max_s": 0.02, "max_wait_s": 5.0}


@pytest.fixture
def server(world, monkeypatch):  # type: ignore[no-untyped-def]
    """The world's app behind the dispatcher's HTTP client; returns the list of POSTed paths."""
    posts: list[str] = []

    def client(*_a, **_k) -> httpx.Client:  # type: ignore[no-untyped-def]
        c = TestClient(world.client.app)
        c.event_hooks["request"].append(lambda r: posts.append(r.url.path) if r.method == "POST" else None)
        return c

    monkeypatch.setattr(httpx, "Client", client)
    monkeypatch.setenv(URL_ENV, URL)
    return posts


def _ctx(out: Path, i: int = 0) -> StageContext:
    return StageContext(trial=TrialInfo(trial_id=f"trial{i}", subject_id="A001", manifest={"subject": "A001"}),
                        node="tele", out_dir=out)


def _gait(i: int = 0) -> GaitResult:
    return GaitResult(report=synthetic_report(f"trial{i}", "A001", seed=10 + i), cycle_knee_deg=np.zeros((2, 0, 101)))


def test_wrong_api_key_fails_the_node_without_retries(world, server, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(API_KEY_ENV, "kgk_bogus_key")
    out = tmp_path / "out"
    t0 = time.perf_counter()
    with pytest.raises(TelerehabError) as exc:
        Telerehab(FAST).run(_ctx(out), gait=_gait())
    msg = str(exc.value)
    assert URL in msg and "HTTP 401" in msg and "unknown or revoked API key" in msg and API_KEY_ENV in msg
    assert "kgk_bogus_key" not in msg
    assert server == ["/api/v1/visits"]  # one try, no retries
    box = Outbox(out / "telerehab-outbox.sqlite")
    assert box.counts() == {"pending": 1, "sent": 0, "rejected": 0}  # nothing lost
    # The cohort's last delivery pass does not send it again with the same key, and says why.
    with pytest.raises(TelerehabError, match="refused the API key"):
        Telerehab(FAST).finalize_cohort(out, [])
    assert server == ["/api/v1/visits"]
    status = json.loads((out / "telerehab-status.json").read_text())
    assert status["counts"]["pending"] == 1 and "HTTP 401" in status["queued"][0]["error"]
    assert time.perf_counter() - t0 < 5.0
    # With a valid key the queued upload goes out.
    monkeypatch.setenv(API_KEY_ENV, world.tokens["dispA"])
    Telerehab(FAST).finalize_cohort(out, [])
    assert box.counts() == {"pending": 0, "sent": 1, "rejected": 0} and len(server) == 2


def test_key_that_may_not_upload_is_reported(world, server, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(API_KEY_ENV, world.tokens["docA"])  # a clinician's session token, not a dispatcher key
    with pytest.raises(TelerehabError, match=r"HTTP 403: .*dispatcher API key") as exc:
        Telerehab(FAST).run(_ctx(tmp_path), gait=_gait())
    assert URL in str(exc.value) and len(server) == 1
    assert Outbox(tmp_path / "telerehab-outbox.sqlite").counts()["pending"] == 1


def test_rejected_upload_is_reported_and_kept(world, server, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(API_KEY_ENV, world.tokens["dispA"])
    bad = GaitResult(report={"not": "a gait report"}, cycle_knee_deg=np.zeros((2, 0, 101)))
    with pytest.raises(TelerehabError, match=r"rejected the upload of trial trial0 \(HTTP 422") as exc:
        Telerehab(FAST).run(_ctx(tmp_path), gait=bad)
    assert URL in str(exc.value) and "--retry-rejected" in str(exc.value) and len(server) == 1
    assert Outbox(tmp_path / "telerehab-outbox.sqlite").counts() == {"pending": 0, "sent": 0, "rejected": 1}


def test_unreachable_server_is_still_transient(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(URL_ENV, "http://127.0.0.1:9")  # nothing listens on the discard port
    monkeypatch.setenv(API_KEY_ENV, "kgk_whatever")
    rc = Telerehab({**FAST, "attempts": 2, "timeout_s": 2.0}).run(_ctx(tmp_path), gait=_gait())["receipt"]
    assert rc.queued == 1 and rc.items[0]["attempts"] == 2 and rc.items[0]["error"]
