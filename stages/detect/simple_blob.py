"""OpenCV SimpleBlobDetector on the IR image (ablation of kernel-cluster)."""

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

__all__ = ["SimpleBlob", "make_detector", "simple_blob_chunk"]


def make_detector(cfg: SimpleBlob.Config) -> cv2.SimpleBlobDetector:
    """A SimpleBlobDetector for bright, roughly circular blobs on an 8-bit IR image."""
    p = cv2.SimpleBlobDetector.Params()
    p.filterByColor = True
    p.blobColor = 255
    p.minThreshold = cfg.min_threshold_8bit
    p.maxThreshold = 255
    p.thresholdStep = cfg.threshold_step_8bit
    p.minRepeatability = 1
    p.minDistBetweenBlobs = cfg.min_dist_px
    p.filterByArea = True
    p.minArea = cfg.min_area_px
    p.maxArea = cfg.max_area_px
    p.filterByCircularity = cfg.min_circularity > 0
    p.minCircularity = cfg.min_circularity
    p.filterByInertia = False
    p.filterByConvexity = False
    return cv2.SimpleBlobDetector.create(p)


def simple_blob_chunk(ir: np.ndarray, depth_mm: np.ndarray, cfg: SimpleBlob.Config, k: Intrinsics,
                      roi: dict | None, crop: tuple[int, int, int, int]) -> tuple[list[list], np.ndarray]:
    """Keypoints of SimpleBlobDetector on ``IR >> 8`` per frame; ROI test on the surface depth."""
    u0, v0, u1, v1 = crop
    irc = ir[:, v0:v1, u0:u1]
    dc = depth_mm[:, v0:v1, u0:u1]
    n = ir.shape[0]
    det = make_detector(cfg)
    uvs, rad, frm = [], [], []
    for t in range(n):
        img8 = (irc[t] >> 8).astype(np.uint8)
        for kp in det.detect(img8):
            uvs.append(kp.pt)
            rad.append(kp.size / 2)
            frm.append(t)
    out: list[list] = [[] for _ in range(n)]
    if uvs:
        uv = np.asarray(uvs, np.float64)
        r = np.asarray(rad, np.float64)
        fi = np.asarray(frm)
        half = np.minimum(np.ceil(r).astype(np.int64), 8) + cfg.window_px
        _, inside = roi_filter(dc, uv, half, roi if cfg.use_roi else None, k, (u0, v0), cfg.pixel_offset_px,
                               ir.shape[1:], fi)
        for i in np.flatnonzero(inside):
            out[fi[i]].append((float(uv[i, 0] + u0), float(uv[i, 1] + v0), float(r[i]), 1.0, 0))
    return out, np.full(n, cfg.min_threshold_8bit * 256.0)


class SimpleBlob(DetectStage):
    """OpenCV SimpleBlobDetector marker detector (multi-threshold, circularity filter)."""

    name = "simple-blob"
    version = "1.0"

    class Config(BaselineDetectorConfig):
        min_threshold_8bit: float = Field(40.0, ge=0, lt=255, description="lowest threshold on IR / 256")
        threshold_step_8bit: float = Field(40.0, gt=0, description="threshold step on IR / 256")
        min_area_px: float = Field(2.0, ge=0, description="smallest blob area, pixels (px^2)")
        max_area_px: float = Field(400.0, gt=0, description="largest blob area, pixels (px^2)")
        min_circularity: float = Field(0.5, ge=0, le=1, description="smallest circularity 4 pi A / P^2 (0 = off)")
        min_dist_px: float = Field(2.0, ge=0, description="smallest distance between blobs, px")

        @model_validator(mode="after")
        def _area_range(self) -> SimpleBlob.Config:
            # OpenCV keeps minArea <= area < maxArea: an empty range keeps no blob
            if self.min_area_px >= self.max_area_px:
                raise ValueError(f"min_area_px ({self.min_area_px}) must be below max_area_px ({self.max_area_px})")
            return self

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Artifact]:
        frames: Frames = inputs["frames"]
        scene: Scene | None = inputs.get("scene")
        return {"blobs": run_detector(frames, scene, ctx, self.config, simple_blob_chunk)}
