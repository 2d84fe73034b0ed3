"""The server's knee-cycle summary of one stride has no SD (null), as the local report's
knee_cycle (spatiotemporal 3) has it; before, the server gave 0.0, as if there were no variability."""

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
    assert sd[0] == 1.0 and all(v is not None for v in sd)
