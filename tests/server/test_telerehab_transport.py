"""The telerehab dispatcher sends to https servers only (plain http to this machine only): over
plain http a machine in between reads the API key and the reports, and can answer the
transport-key request with its own key and open the sealed personal fields."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest
from kinegait.server.demo import synthetic_report
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch.telerehab import (
    API_KEY_ENV,
    URL_ENV,
    Sender,
    Telerehab,
    TelerehabError,
    insecure_url,
)

from kinegait.artifacts import GaitResult
from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

FAST = {"attempts": 2, "backoff_base_s": 0.01, "backoff_max_s": 0.02, "max_wait_s": 2.0}
REMOTE = "http://gait.example.org:8765"


@pytest.fixture
def requests(monkeypatch: pytest.MonkeyPatch) -> list[httpx.Request]:
    """Every request the dispatcher makes (answered 503: nothing is reachable)."""
    seen: list[httpx.Request] = []

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        return httpx.Response(503, json={"detail": "down"})

    real = httpx.Client
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: real(transport=httpx.MockTransport(handler)))
    return seen


def test_plain_http_to_another_machine_is_refused(requests, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(URL_ENV, REMOTE)
    monkeypatch.setenv(API_KEY_ENV, "kgk_abc_secret")
    stage = Telerehab(FAST)
    assert "https://" in (stage.preflight() or "")  # `kinegait run` refuses to start
    ctx = StageContext(trial=TrialInfo(trial_id="t1", subject_id="P1",
                                       manifest={"subject": "P1", "name": "Alice Ardent"}), node="tele", out_dir=tmp_path)
    gait = GaitResult(report=synthetic_report("t1", "P1", seed=3), cycle_knee_deg=np.zeros((2, 0, 101)))
    with pytest.raises(TelerehabError, match="plain http") as exc:
        stage.run(ctx, gait=gait)
    assert REMOTE in str(exc.value) and "kgk_abc_secret" not in str(exc.value)
    assert requests == []  # not even the transport key was asked for
    box = Outbox(tmp_path / "telerehab-outbox.sqlite")
    (item,) = box.items("pending")  # nothing lost
    assert item.personal_at_rest and box.personal_fields(item) == {"name": "Alice Ardent"}  # sealed at rest
    with pytest.raises(TelerehabError, match="plain http"):
        stage.finalize_cohort(tmp_path, [])
    # `kinegait dispatch flush` (Sender) keeps the row queued and says why.
    res = Sender(REMOTE, "kgk_abc_secret", outbox=box)(item)
    assert not res.ok and res.hold and "https://" in res.error
    assert requests == [] and box.counts()["pending"] == 1


@pytest.mark.parametrize("url", ["https://gait.example.org", "https://10.0.0.5:8443", "http://127.0.0.1:8765",
                                 "http://localhost:8765", "http://[::1]:8765"])
def test_https_and_this_machine_are_accepted(url: str) -> None:
    assert insecure_url(url) is None


@pytest.mark.parametrize("url", [REMOTE, "http://10.0.0.5:8765", "ftp://gait.example.org", "gait.example.org:8443",
                                 "https://", "http://gait.localhost:8765"])  # *.localhost: resolved by DNS here
def test_other_urls_are_refused(url: str) -> None:
    assert "https://" in (insecure_url(url) or "")
