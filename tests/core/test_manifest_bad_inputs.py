"""Manifests the audit of bad inputs found read without a word or refused without their file: a CSV
column given twice (csv.DictReader kept the last one's values), a manifest of no trials (the CLI said
"no trials given"), an empty YAML file or a 'trials:' that is not a list (handed to the source as
a recording: "not a recognised recording"), a YAML manifest that is not UTF-8 (Python's codec
message, not the other readers' wording)."""

from __future__ import annotations

from pathlib import Path

import pytest

from kinegait.cohort import CohortError, resolve_trials


@pytest.mark.parametrize(("name", "data", "msg"), [
    ("dup.csv", b"trial,subject,subject\na.trc,S01,S02\n", r"dup\.csv:1: column 'subject' given twice"),
    ("header.csv", b"trial,subject\n\n", r"header\.csv: the manifest lists no trials"),
    ("empty.yaml", b"", r"empty\.yaml:1: expected a list of trials .*got an empty file"),
    ("map.yaml", b"trials:\n  a: a.trc\n", r"map\.yaml:1: expected a list of trials .*got trials: dict"),
    ("none.yaml", b"trials: []\n", r"none\.yaml:1: the manifest lists no trials"),
    ("latin1.yaml", b"trials:\n  - {trial: a.trc, subject: Jos\xe9}\n",
     r"latin1\.yaml: cannot read the manifest: not a UTF-8 text file \(byte 39 is 0xe9\); expected YAML text"),
])
def test_manifest_problem_names_the_file(tmp_path: Path, name: str, data: bytes, msg: str) -> None:
    (tmp_path / "a.trc").write_text("x")  # resolve_trials only needs the path to exist
    m = tmp_path / name
    m.write_bytes(data)
    with pytest.raises(CohortError, match=msg):
        resolve_trials([str(m)])


def test_distinct_columns_still_read(tmp_path: Path) -> None:
    (tmp_path / "a.trc").write_text("x")
    m = tmp_path / "ok.csv"
    m.write_text("trial,subject,condition,operator\na.trc,S01,pre,JD\n")
    (t,) = resolve_trials([str(m)])
    assert (t.subject_id, t.manifest) == ("S01", {"condition": "pre", "operator": "JD"})
