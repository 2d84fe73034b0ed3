"""A visit's date is an ISO date (or date and time) of at most 32 characters, from the upload's
visit or, when it gives none, the report's manifest; anything else is refused naming the field."""

from __future__ import annotations

import pytest
from kinegait.server.demo import synthetic_report
from kinegait.server.models import Visit


@pytest.mark.parametrize("visit, manifest, field", [
    ({"date": "2026-02-01<b>x</b>"}, {}, "metadata.visit.date"),
    ({"date": "2026-02-30"}, {}, "metadata.visit.date"),
    ({}, {"visit_date": "2026-02-01 " + "x" * 300}, "metadata.report.manifest.visit_date"),
    ({}, {"visit_date": "05/02/2026"}, "metadata.report.manifest.visit_date"),
])
def test_bad_visit_dates_are_refused(world, visit, manifest, field) -> None:  # type: ignore[no-untyped-def]
    r = world.upload("dispA", "A040", synthetic_report("A040-v1", "A040", seed=40, manifest=manifest), visit=visit)
    assert r.status_code == 400 and field in r.json()["detail"], r.text


@pytest.mark.parametrize("visit, manifest, stored", [
    ({"date": "2026-02-01"}, {"visit_date": "not a date"}, "2026-02-01"),  # the manifest's is not used
    ({"date": "2026-02-01T09:30:00+01:00"}, {}, "2026-02-01T09:30:00+01:00"),
    ({}, {"visit_date": "2026-03-04"}, "2026-03-04"),
])
def test_good_visit_dates_are_stored(world, visit, manifest, stored) -> None:  # type: ignore[no-untyped-def]
    r = world.upload("dispA", "A041", synthetic_report("A041-v1", "A041", seed=41, manifest=manifest), visit=visit)
    assert r.status_code == 201, r.text
    with world.svc.sessions() as s:
        assert s.get(Visit, r.json()["visit_id"]).visit_date == stored  # type: ignore[union-attr]
