"""End-to-end tests of the clinician viewer in headless Chromium (Debian's package) at a phone viewport.

Skipped with a message when Playwright or /usr/bin/chromium is missing (``.ci/services.sh``
installs chromium). The server is a real uvicorn subprocess on 127.0.0.1.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from kg_server_helpers import ServerProcess  # type: ignore[import-not-found]
from kinegait.server.demo import load_demo
from kinegait.server.models import Patient
from kinegait.server.service import Service, Settings

CHROMIUM = os.environ.get("KINEGAIT_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
PHONE = {"width": 390, "height": 844}
PASSWORD = "viewer test password"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed (test extra)")
    if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
        pytest.skip(f"chromium not found at {CHROMIUM}: apt-get install -y chromium (done by .ci/services.sh)")
    tmp = tmp_path_factory.mktemp("viewer")
    db, key = f"sqlite:///{tmp / 'viewer.db'}", tmp / "viewer.key"
    svc = Service(Settings(db_url=db, key_file=key, argon2_time_cost=1, argon2_memory_kib=1024))
    load_demo(svc, "Clinic A", 2, 3)
    load_demo(svc, "Clinic B", 1, 1)
    svc.create_user("docA", PASSWORD, "clinician", clinic="Clinic A")
    with svc.sessions() as s:
        ids = {(p.clinic_id, p.code): p.id for p in s.query(Patient)}
    svc.engine.dispose()
    srv = ServerProcess(db, key)
    srv.start()
    yield {"url": srv.url, "own": ids[(1, "DEMO001")], "other": ids[(2, "DEMO001")], "tmp": tmp}
    srv.stop()


@pytest.fixture
def page(site, tmp_path: Path):  # type: ignore[no-untyped-def]
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=CHROMIUM, args=ARGS, headless=True, viewport=PHONE,
            device_scale_factor=2, is_mobile=True, has_touch=True, accept_downloads=True)
        try:
            pg = ctx.new_page()
            pg.set_default_timeout(15_000)
            yield pg
        finally:
            ctx.close()


def _login(page, url: str) -> None:  # type: ignore[no-untyped-def]
    page.goto(url + "/app/patients")
    assert "/app/login" in page.url  # not logged in yet: sent to the log-in form
    page.fill("#username", "docA")
    page.fill("#password", PASSWORD)
    page.click("#login")
    page.wait_for_url("**/app/patients")


def _fits_phone(page) -> bool:  # type: ignore[no-untyped-def]
    return bool(page.evaluate("document.documentElement.scrollWidth <= window.innerWidth + 1"))


def test_login_list_patient_visit_and_download(site, page) -> None:  # type: ignore[no-untyped-def]
    url = site["url"]
    page.goto(url + "/app/login")
    page.fill("#username", "docA")
    page.fill("#password", "wrong password!")
    page.click("#login")
    assert "Wrong username or password" in page.inner_text("#login-error")

    _login(page, url)
    names = page.locator("#patient-list .patient .name").all_inner_texts()
    assert names == ["Ada Lovelace", "Alan Turing"]  # clinic A only, sorted
    assert _fits_phone(page)

    page.click("text=Ada Lovelace")
    page.wait_for_url(f"**/app/patients/{site['own']}")
    assert "MRN7000" in page.inner_text("dl.personal")
    for chart in ("#chart-speed", "#chart-symmetry", "#chart-knee"):
        assert page.locator(f"{chart} svg circle.pt").count() == 3  # one point per visit
    assert page.locator("#visit-list .visit").count() == 3
    assert _fits_phone(page)

    page.locator("#visit-list .visit").first.click()
    page.wait_for_url("**/app/visits/*")
    assert page.locator("#knee-chart polygon.band").count() == 1
    assert page.locator("#knee-chart polyline.knee-L").count() >= 1
    assert page.locator("#knee-chart polyline.knee-R").count() >= 1
    table = page.inner_text("#st-table")
    assert "Step length" in table and "Symmetry" in table and "Walking speed" in table
    assert page.locator("#events-table tbody tr").count() > 4
    assert _fits_phone(page)

    with page.expect_download() as dl_info:
        page.click("#downloads a.download")
    dl = dl_info.value
    assert dl.suggested_filename == "report.html"
    saved = site["tmp"] / "downloaded.html"
    dl.save_as(str(saved))
    assert b"DEMO001" in saved.read_bytes()


def test_other_clinics_patient_cannot_be_opened_by_url(site, page) -> None:  # type: ignore[no-untyped-def]
    url = site["url"]
    _login(page, url)
    resp = page.goto(f"{url}/app/patients/{site['other']}")
    assert resp is not None and resp.status == 404
    assert "not found or is not accessible" in page.inner_text("#not-found")
    assert "Ada" not in page.content() and "MRN7000" not in page.content()
    api = page.request.get(f"{url}/api/v1/patients/{site['other']}")  # the session cookie goes along
    assert api.status == 404
    own = page.request.get(f"{url}/api/v1/patients/{site['own']}")
    assert own.status == 200 and own.json()["name"] == "Ada Lovelace"
    page.click("#logout")
    page.wait_for_url("**/app/login")
    page.goto(f"{url}/app/patients/{site['own']}")
    assert "/app/login" in page.url
