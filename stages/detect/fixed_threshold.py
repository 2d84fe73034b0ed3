"""Naive baseline detector: fixed IR threshold + connected components (ablation of kernel-cluster)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from kinegait.stages.common.blobs import BaselineDetectorConfig
from kinegait.stages.detect.kernel_cluster import roi_filter, run_detector
from pydantic import Field, model_validator

from kinegait.artifacts import Artifact, Frames, Scene
from kinegait.stage import DetectStage, StageContext
from kinegait.trial import Intrinsics

__all__ = ["FixedThreshold", "fixed_threshold_chunk"]


def fixed_threshold_chunk(ir: np.ndarray, depth_mm: np.ndarray, cfg: FixedThreshold.Config, k: Intrinsics,
                          roi: dict | None, crop: tuple[int, int, int, int]) -> tuple[list[list], np.ndarray]:
    """Components of ``IR >= threshold`` per frame; centroid = component mean; ROI test on the surface depth."""
    u0, v0, u1, v1 = crop
    irc = ir[:, v0:v1, u0:u1]
    dc = depth_mm[:, v0:v1, u0:u1]
    n = ir.shape[0]
    uvs, areas, frm = [], [], []
    for t in range(n):
        mask = (irc[t] >= cfg.threshold_counts).view(np.uint8)
        num, _lab, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for c in range(1, num):
            a = stats[c, cv2.CC_STAT_AREA]
            if cfg.min_area_px <= a <= cfg.max_area_px:
                uvs.append(cents[c])
                areas.append(a)
                frm.append(t)
    out: list[list] = [[] for _ in range(n)]
    if uvs:
        uv = np.asarray(uvs, np.float64)
        area = np.asarray(areas, np.float64)
        fi = np.asarray(frm)
        r = np.sqrt(area / np.pi)
        half = np.minimum(np.ceil(r).astype(np.int64), 8) + cfg.window_px
        _z, inside = roi_filter(dc, uv, half, roi if cfg.use_roi else None, k, (u0, v0), cfg.pixel_offset_px,
                               ir.shape[1:], fi)
        for i in np.flatnonzero(inside):
            out[fi[i]].append((float(uv[i, 0] + u0), float(uv[i, 1] + v0), float(r[i]), 1.0, 0))
    return out, np.full(n, float(cfg.threshold_counts))


class FixedThreshold(DetectStage):
    """Fixed-threshold connected-components marker detector (the naive baseline)."""

    name = "fixed-threshold"
    version = "1.0"

    class Config(BaselineDetectorConfig):
        threshold_counts: int = Field(32768, ge=1, le=65535, description="IR threshold, counts")
        min_area_px: int = Field(1, ge=1, description="smallest component kept, pixels (px^2)")
        max_area_px: int = Field(400, ge=1, description="largest component kept, pixels (px^2)")

        @model_validator(mode="after")
        def _area_range(self) -> FixedThreshold.Config:
            if self.min_area_px > self.max_area_px:
                raise ValueError(f"min_area_px ({self.min_area_px}) must not exceed max_area_px ({self.max_area_px})")
            return self

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Artifact]:
        frames: Frames = inputs["frames"]
        scene: Scene | None = inputs.get("scene")
        return {"blobs": run_detector(frames, scene, ctx, self.config, fixed_threshold_chunk)}
