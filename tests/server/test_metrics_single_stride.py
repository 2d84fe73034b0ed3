"""The server's knee-cycle summary has the local report's SD: the sample SD (n - 1), null where
fewer than two strides have a value (spatiotemporal 3's knee_cycle); before, the server gave the
population SD, and 0.0 for one stride, as if there were no variability."""

from __future__ import annotations

import numpy as np
from kinegait.server.metrics import CYCLE_SAMPLES, cycle_knee_from_array


def test_one_stride_has_a_null_sd_and_two_a_real_one() -> None:
    one = np.zeros((2, 1, CYCLE_SAMPLES))
    one[0, 0] = np.linspace(0, 60, CYCLE_SAMPLES)
    got = cycle_knee_from_array(one)
    assert got["L"]["n"] == 1 and got["L"]["sd"] == [None] * CYCLE_SAMPLES
    assert got["L"]["mean"][-1] == 60.0
    two = np.concatenate([one, one + 2.0], axis=1)
    sd = cycle_knee_from_array(two)["L"]["sd"]
    assert sd[0] == round(float(np.nanstd(two[0, :, 0], ddof=1)), 3) == 1.414 and all(v is not None for v in sd)
    two[0, 1, :10] = np.nan  # the second stride misses the first samples: one value there, no SD
    sd = cycle_knee_from_array(two)["L"]["sd"]
    assert sd[:10] == [None] * 10 and sd[10] == 1.414
