"""The research export suppresses small groups (k-anonymity over condition and visit label).

A (condition, visit) group of fewer than k patients (``Settings.research_min_group``, default 5,
``serve --research-min-group``) can name its patients to someone who knows who was seen for that
condition; its rows are left out and counted under ``suppression``. The export had no such rule.
"""

from __future__ import annotations

from kinegait.server.demo import synthetic_report
from kinegait.server.service import Settings


def _add_group(world, condition: str, n_patients: int, extra_visits: int = 0) -> None:  # type: ignore[no-untyped-def]
    for i in range(n_patients):
        code = f"{condition[:3].upper()}{i:02d}"
        for v in range(1 + (extra_visits if i == 0 else 0)):
            r = world.upload("dispA", code, synthetic_report(f"{code}-{v}", code, seed=100 + i * 10 + v),
                             visit={"label": "week6", "date": f"2026-03-{v + 1:02d}", "condition": condition})
            assert r.status_code == 201, r.text


def _export(world):  # type: ignore[no-untyped-def]
    r = world.client.get("/api/v1/research/export", headers=world.h("research"))
    assert r.status_code == 200, r.text
    return r.json()


def test_default_k_is_5() -> None:
    assert Settings().research_min_group == 5


def test_a_group_of_4_patients_is_suppressed_one_of_5_is_not(world) -> None:  # type: ignore[no-untyped-def]
    # 4 patients (one of them with two visits: 5 visits, still 4 patients) and 5 patients
    _add_group(world, "parkinson", 4, extra_visits=1)
    _add_group(world, "stroke", 5)
    world.svc.settings.research_min_group = 5
    got = _export(world)
    groups = {}
    for row in got["rows"]:
        groups.setdefault((row["condition"], row["visit"]), set()).add(row["pseudo_id"])
    assert groups == {("stroke", "week6"): groups[("stroke", "week6")]}
    assert len(groups[("stroke", "week6")]) == 5 and len(got["rows"]) == 5
    # the world's three patients (post-stroke, week0) are a group of 3: suppressed too
    assert got["suppression"] == {**got["suppression"], "k": 5, "groups": 3, "suppressed_groups": 2,
                                  "suppressed_rows": 5 + 3, "quasi_identifiers": ["condition", "visit"]}
    audit = world.client.get("/api/v1/admin/audit", headers=world.h("admin")).json()
    assert any(a["action"] == "research.export" and "8 suppressed" in a["detail"] for a in audit)

    world.svc.settings.research_min_group = 4  # configurable: the group of 4 is exported now
    got = _export(world)
    assert {r["condition"] for r in got["rows"]} == {"stroke", "parkinson"}
    assert len([r for r in got["rows"] if r["condition"] == "parkinson"]) == 5
    assert got["suppression"]["suppressed_groups"] == 1 and got["suppression"]["suppressed_rows"] == 3
    # the cohort aggregates use the same k
    cohort = world.client.get("/api/v1/research/cohort", headers=world.h("research")).json()
    by = {(g["condition"], g["visit"]): g for g in cohort["groups"]}
    assert "suppressed" not in by[("parkinson", "week6")] and by[("parkinson", "week6")]["patients"] == 4
    # a suppressed group's counts are not given either (3 patients with that condition and visit)
    assert by[("post-stroke", "week0")] == {"condition": "post-stroke", "visit": "week0",
                                            "suppressed": "fewer than 4 patients"}


def test_days_count_from_the_first_exported_visit(world) -> None:  # type: ignore[no-untyped-def]
    """A day 55 counted from a suppressed visit told of that visit (the reviewer's finding)."""
    _add_group(world, "stroke", 5)
    # A001's first visit (2026-01-05) is in the suppressed post-stroke group (3 patients)
    r = world.upload("dispA", "A001", synthetic_report("A001-v2", "A001", seed=77),
                     visit={"label": "week6", "date": "2026-03-01", "condition": "stroke"})
    assert r.status_code == 201, r.text
    world.svc.settings.research_min_group = 1
    every = _export(world)["rows"]
    a001 = {r["pseudo_id"] for r in every if r["condition"] == "post-stroke"} & {r["pseudo_id"] for r in every if r["day"] == 55}
    assert len(a001) == 1  # with nothing suppressed, A001's stroke visit is day 55
    world.svc.settings.research_min_group = 5
    kept = _export(world)["rows"]
    assert len(kept) == 6 and {r["condition"] for r in kept} == {"stroke"}
    assert [r["day"] for r in kept] == [0] * 6  # A001's too: its first exported visit


def _linked_cohort(world) -> None:  # type: ignore[no-untyped-def]
    """9 patients with condition 'ms': LNK00 at week0 and week6, LNK01-04 at week0, LNK05-08 at week6."""
    for i in range(9):
        code = f"LNK{i:02d}"
        labels = ["week0", "week6"] if i == 0 else (["week0"] if i < 5 else ["week6"])
        for v, label in enumerate(labels):
            r = world.upload("dispA", code, synthetic_report(f"{code}-{label}", code, seed=300 + 10 * i + v),
                             visit={"label": label, "date": f"2026-04-{1 + 14 * v:02d}", "condition": "ms"})
            assert r.status_code == 201, r.text


def test_linked_rows_do_not_single_out_a_patient(world) -> None:  # type: ignore[no-untyped-def]
    """Two groups of 5 with one patient in both: the rows, linked by the pseudonymous id, name the only
    patient seen at both visits; every patient whose set of (condition, visit) pairs fewer than k share
    is left out (here all: 1 with both visits, 4 with only week0, 4 with only week6)."""
    _linked_cohort(world)
    world.svc.settings.research_min_group = 5
    got = _export(world)
    assert not [r for r in got["rows"] if r["condition"] == "ms"]
    assert got["suppression"]["suppressed_patients"] == 9
    world.svc.settings.research_min_group = 4  # profiles of 4: the two single-visit profiles are kept
    got = _export(world)
    ms = [r for r in got["rows"] if r["condition"] == "ms"]
    assert len({r["pseudo_id"] for r in ms}) == 8 and len(ms) == 8
    assert got["suppression"]["suppressed_patients"] == 1


def test_cohort_aggregates_are_over_the_exported_rows_only(world) -> None:  # type: ignore[no-untyped-def]
    """The second review: the aggregates applied the group rule only, so a patient the export leaves out
    whole (LNK00, seen at both visits) was read back as the cohort mean x n minus the exported rows."""
    _linked_cohort(world)
    world.svc.settings.research_min_group = 4
    exp = _export(world)
    assert exp["suppression"]["suppressed_patients"] == 1
    cohort = world.client.get("/api/v1/research/cohort", headers=world.h("research")).json()
    by = {(g["condition"], g["visit"]): g for g in cohort["groups"]}
    for label in ("week0", "week6"):
        rows = [r for r in exp["rows"] if (r["condition"], r["visit"]) == ("ms", label)]
        g = by[("ms", label)]
        assert g["patients"] == len(rows) == 4 and g["speed_m_per_s"]["n"] == 4
        assert abs(g["speed_m_per_s"]["mean"] * 4 - sum(r["speed_m_per_s"] for r in rows)) < 1e-9
    # a group the rules leave out is named without counts
    assert by[("post-stroke", "week0")] == {"condition": "post-stroke", "visit": "week0",
                                            "suppressed": "fewer than 4 patients"}


def test_a_group_the_profile_rule_empties_says_why(world) -> None:  # type: ignore[no-untyped-def]
    """The third review: a group of k or more patients left out by the profile rule read 'fewer than k patients'."""
    _linked_cohort(world)
    world.svc.settings.research_min_group = 5  # ms week0 and week6 have 5 patients each; no profile has 5
    cohort = world.client.get("/api/v1/research/cohort", headers=world.h("research")).json()
    by = {(g["condition"], g["visit"]): g for g in cohort["groups"]}
    assert by[("ms", "week0")]["suppressed"] == "its patients' sets of visits are shared by fewer than 5 patients"
    assert by[("post-stroke", "week0")]["suppressed"] == "fewer than 5 patients"
