"""Fixtures of the recorded-data reader tests: small Kinect-like frame stacks."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.recording import kinect_like_frames


@pytest.fixture(scope="session")
def frames6() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """6 frames of 424 x 512 IR/depth with an asymmetric corner mark (detects flips)."""
    ir, depth, ts = kinect_like_frames(6, seed=3)
    ir[:, 0, 0] = 12345  # top-left marks orientation
    depth[:, 0, 0] = 4321
    return ir, depth, ts
