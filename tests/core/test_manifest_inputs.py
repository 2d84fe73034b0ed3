"""Cohort manifests that are broken are refused with the manifest's file and line, never handed to
the pipeline's source as a recording ("unknown motion format '.csv'") or read with made-up values."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from kinegait.cohort import CohortError, resolve_trials


def _trial(tmp_path: Path) -> Path:
    f = tmp_path / "a.trc"
    f.write_text("x")  # resolve_trials only needs the path to exist
    return f


@pytest.mark.parametrize(("name", "text", "msg"), [
    ("empty.csv", "", r"empty\.csv:1: the manifest is empty"),
    ("cols.csv", "file,subject\na.trc,S01\n", r"cols\.csv:1: manifest needs a 'trial' column"),
    ("broken.yaml", "- {trial: a.trc, subject: S01\n", r"broken\.yaml:2:1: invalid YAML"),
    ("typo.yaml", "- {trail: a.trc, subject: S01}\n", r"typo\.yaml:1: trials\[0\]: .*did you mean 'trial'"),
    ("list.yaml", "- {trial: [a.trc], subject: S01}\n",
     r"list\.yaml:1: trials\[0\]\.trial: expected a single value .*got a list \['a\.trc'\]"),
    ("map.yaml", "trials:\n  - {trial: a.trc}\n  - {trial: {x: 1}}\n", r"map\.yaml:3: trials\[1\]\.trial: .*a mapping"),
    ("notrial.yaml", "- {trial: , subject: S01}\n", r"notrial\.yaml:1: trials\[0\]: empty 'trial' value"),
])
def test_broken_manifest_names_file_and_line(tmp_path: Path, name: str, text: str, msg: str) -> None:
    _trial(tmp_path)
    m = tmp_path / name
    m.write_text(text)
    with pytest.raises(CohortError, match=msg):
        resolve_trials([str(m)])


def test_empty_yaml_value_is_an_empty_cell_as_in_csv(tmp_path: Path) -> None:
    a = _trial(tmp_path)
    m = tmp_path / "m.yaml"
    m.write_text("- {trial: a.trc, subject: S01, visit: }\n")
    (t,) = resolve_trials([str(m)])
    assert t.src == str(a) and t.manifest == {"visit": ""}  # was the text "None"


def test_sim_descriptions_and_bag_metadata_are_not_manifests(tmp_path: Path) -> None:
    for name in ("walk.sim.yaml", "metadata.yaml"):
        f = tmp_path / name
        f.write_text("- {a: [1\n")  # unparsable, but its reader's to report
        (t,) = resolve_trials([str(f)])
        assert t.src == str(f)


@pytest.mark.parametrize("name", ["m.csv", "m.yaml"])
def test_binary_manifest_is_refused_not_a_traceback(tmp_path: Path, name: str) -> None:
    m = tmp_path / name
    m.write_bytes(b"\x02\x50\x0e\x00\x80\xbf\xff")  # a C3D's bytes under a manifest's name
    with pytest.raises(CohortError, match=re.escape(f"{name}: cannot read the manifest: ")):
        resolve_trials([str(m)])


@pytest.mark.parametrize("name", ["COHORT.CSV", "Cohort.Yaml"])
def test_manifest_suffix_in_capitals_is_a_manifest(tmp_path: Path, name: str) -> None:
    """A manifest saved as COHORT.CSV (spreadsheet tools on Windows) is read as one; its suffix was
    compared case-sensitively, and the source then said "unknown motion format '.CSV'"."""
    trial = _trial(tmp_path)
    m = tmp_path / name
    m.write_text(f"trial,subject\n{trial.name},S07\n" if name.endswith("CSV") else f"- {{trial: {trial.name}, subject: S07}}\n")
    (got,) = resolve_trials([str(m)])
    assert Path(got.src) == trial and got.subject_id == "S07"
