"""The SD of a single stride's value is unknown (null), not 0.0: a report printed a side's one
double-support value as "21.5 ± 0.0 (n=1)", as if there were no variability."""

from __future__ import annotations

import pytest
from kinegait.stages.analyze.spatiotemporal import _stat
from kinegait.stages.dispatch.report_folder import spatiotemporal_table

from kinegait.gait_report import Stat


def test_one_value_has_no_sd() -> None:
    assert _stat([0.7]) == {"mean": 0.7, "sd": None, "n": 1}
    assert _stat([1.0, 2.0, None])["sd"] == pytest.approx(0.5 ** 0.5)  # the sample SD from two on
    assert _stat([]) == {"mean": None, "sd": None, "n": 0}
    Stat.model_validate(_stat([0.7]))  # the report schema takes it


def test_the_report_shows_no_sd_for_one_value() -> None:
    one = _stat([21.5])
    report = {"summary": {"per_side": {"double_support_pct": {"L": _stat([22.0, 23.0]), "R": one}}},
              "steps": [], "strides": []}
    html = spatiotemporal_table(report)
    assert "21.5 ± &ndash; (n=1)" in html and "± 0.0" not in html
