"""The run contract runs a marker stage on markers with a gap: a fill that writes into its input fails it."""

from __future__ import annotations

import numpy as np
import pytest

from kinegait.artifacts import Markers
from kinegait.stage import FillStage, StageContext
from kinegait.testing import check_run_contract, gappy_markers


class HoldInPlace(FillStage):
    """Holds the last position by writing into the input (the mistake)."""

    name = "hold-in-place"
    version = "1"

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        pos = markers.position_m  # no copy
        for i in range(1, pos.shape[0]):
            bad = ~np.isfinite(pos[i]).all(-1)
            pos[i, bad] = pos[i - 1, bad]
        return markers


class HoldCopy(HoldInPlace):
    """Holds the last position in a copy (right)."""

    name = "hold-copy"

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        pos = np.array(markers.position_m)
        for i in range(1, pos.shape[0]):
            bad = ~np.isfinite(pos[i]).all(-1)
            pos[i, bad] = pos[i - 1, bad]
        return markers.replace(position_m=pos)


class CrashOnGap(HoldCopy):
    """Indexes past its data on a gap (a crash, not a refusal)."""

    name = "crash-on-gap"

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        pos = np.asarray(markers.position_m)
        if np.isnan(pos).any():
            pos = pos[[10**6]]
        return markers.replace(position_m=pos)


class RefuseGap(HoldCopy):
    """Refuses a gap with a clear error."""

    name = "refuse-gap"

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        if np.isnan(np.asarray(markers.position_m)).any():
            raise ValueError("refuse-gap: markers with a gap are not filled (expected none)")
        return markers


def test_a_crash_on_a_gap_fails_the_contract_and_a_refusal_does_not() -> None:
    """The second review: any exception counted as a refusal, so an IndexError passed the contract."""
    with pytest.raises(AssertionError, match="crash-on-gap: run crashed on markers with a gap: IndexError"):
        check_run_contract(CrashOnGap)
    assert check_run_contract(RefuseGap) == ["markers with a gap: ValueError: refuse-gap: markers with a gap are "
                                             "not filled (expected none)"]


def test_a_fill_writing_into_its_input_fails_the_contract() -> None:
    """The walk-through: the README's hold-last without its np.array copy passed the contract tests (their
    markers inputs had no marker, so its loop never ran) and failed every run ('assignment destination is
    read-only')."""
    with pytest.raises(AssertionError, match="hold-in-place: run tried to write into its inputs"):
        check_run_contract(HoldInPlace)
    assert check_run_contract(HoldCopy) == []


def test_gappy_markers_have_a_gap_and_are_read_only() -> None:
    m = gappy_markers(30)
    assert np.isnan(m.position_m[10:13, 0]).all() and np.isfinite(m.position_m[:, 1]).all()
    assert not m.position_m.flags.writeable
