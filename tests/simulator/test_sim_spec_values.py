"""A *.sim.yaml trial description's values are checked when it is read, naming the file and key: a
negative speed, an affected side 'X' or a misspelt camera key rendered a trial without a word; a
cadence of 0, a seed 'abc', a nan speed or a camera given as a number ended in a bare
ZeroDivisionError / ValueError / AttributeError naming no file."""

from __future__ import annotations

from pathlib import Path

import pytest
from kinegait.stages.source.simulated import SimSpecError, read_sim_spec


@pytest.mark.parametrize(("line", "msg"), [
    ("speed_m_s: -1", r"speed_m_s: -1 is outside the accepted range 0\.05-3 m/s"),
    ("speed_m_s: .nan", r"speed_m_s: nan is outside the accepted range"),
    ("cadence_steps_min: 0", r"cadence_steps_min: 0 is outside the accepted range 10-250 steps/min"),
    ("seed: abc", r"seed: 'abc', expected a whole number"),
    ("seed: -1", r"seed: -1, expected a whole number from 0 to 2\*\*63 - 1"),  # the review: numpy's bare ValueError
    ("seed: 123456789012345678901234567890", r"seed: 123456789012345678901234567890, expected a whole number"),
    ("affected_side: X", r"affected_side: 'X', expected 'L' or 'R'"),
    ("camera: {distnce_m: 3}", r"camera\.distnce_m: unknown key; did you mean 'distance_m'\?"),
    ("camera: {distance_m: 30}", r"camera\.distance_m: 30 is outside the accepted range 0\.5-4\.5 m"),
    ("camera: 5", r"camera: 5, expected a mapping"),
    ("anthropometry: {heigth_m: 1.7}", r"anthropometry\.heigth_m: unknown dimension; did you mean 'height_m'\?"),
    ("anthropometry: {thigh_m: -0.4}", r"anthropometry\.thigh_m: -0\.4, expected a positive length in m"),
    ("subject: [a, b]", r"subject: \['a', 'b'\], expected a single value"),
])
def test_bad_value_names_file_and_key(tmp_path: Path, line: str, msg: str) -> None:
    f = tmp_path / "t.sim.yaml"
    f.write_text(f"pattern: hemiparetic\nn_strides: 2\n{line}\n")
    with pytest.raises(SimSpecError, match=r"t\.sim\.yaml: " + msg):
        read_sim_spec(f)


def test_good_description_reads(tmp_path: Path) -> None:
    f = tmp_path / "t.sim.yaml"
    f.write_text("pattern: hemiparetic\nseed: 3\nsubject: S01\nspeed_m_s: 0.6\ncadence_steps_min: 84\n"
                 "affected_side: L\nanthropometry: {height_m: 1.68}\ncamera: {distance_m: 2.6, height_m: 0.95}\n")
    spec = read_sim_spec(f)
    assert (spec["seed"], spec["affected_side"], spec["camera"]["distance_m"]) == (3, "L", 2.6)
