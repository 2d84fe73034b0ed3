"""Tracking labeller: constant-velocity prediction + Hungarian assignment, seeded by the subject model.

An alternative to the subject model's per-frame labelling (shared reference gait_methods.md,
section 4.2): the model-based labelling of the first good frames (``seed_frames`` consecutive
frames with at least ``seed_min_labels`` labels) seeds 14 tracks; every later frame predicts
each track by constant velocity from its last two positions, and assigns candidates to tracks
with ``scipy.optimize.linear_sum_assignment`` on the 3-D distance, gated by ``gate_m``. A track
lost for more than ``max_coast_frames`` is re-seeded from that frame's model label. Frames before
the seed keep the model labels. Depth restoration and the final marker-dependent depth rules
are the subject model's (:mod:`kinegait.stages.identify.subject_model`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from kinegait.stages.identify.subject_model import SubjectModel, identify
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from kinegait.artifacts import Artifact, Blobs, Frames, Scene
from kinegait.stage import IdentifyStage, StageContext

__all__ = ["Tracking", "find_seed", "track_labels"]


def find_seed(lab: np.ndarray, n_frames: int, min_labels: int) -> int | None:
    """Last frame index of the first run of ``n_frames`` frames with >= ``min_labels`` labels (None if none)."""
    good = (lab >= 0).sum(axis=1) >= min_labels
    run = 0
    for t, g in enumerate(good):
        run = run + 1 if g else 0
        if run >= n_frames:
            return t
    return None


def track_labels(lab: np.ndarray, conf: np.ndarray, ok: np.ndarray, pos: np.ndarray, score: np.ndarray, *,
                 seed_frames: int, seed_min_labels: int, gate_m: float, max_coast_frames: int) -> dict:
    """Overwrite ``lab`` / ``conf`` (T, 14) after the seed with tracked labels; returns diagnostics."""
    t_n = lab.shape[0]
    seed = find_seed(lab, seed_frames, seed_min_labels)
    if seed is None:
        return {"seed_frame": None}
    last = np.full((14, 3), np.nan)
    prev = np.full((14, 3), np.nan)
    last_t = np.full(14, -10**9)
    prev_t = np.full(14, -10**9)
    for t in range(seed + 1):
        for j in range(14):
            b = lab[t, j]
            if b >= 0:
                prev[j], prev_t[j] = last[j], last_t[j]
                last[j], last_t[j] = pos[t, b], t
    reseeded = 0
    for t in range(seed + 1, t_n):
        model_lab = lab[t].copy()
        cand = np.flatnonzero(ok[t])
        alive = (t - last_t) <= max_coast_frames
        dt_prev = np.maximum(last_t - prev_t, 1)
        vel = np.where(((t - prev_t) <= 2 * max_coast_frames + 2)[:, None], (last - prev) / dt_prev[:, None], 0.0)
        vel = np.nan_to_num(vel)
        pred = last + vel * (t - last_t)[:, None]
        lab[t] = -1
        conf[t] = 0.0
        js = np.flatnonzero(alive & np.isfinite(pred[:, 0]))
        taken: set[int] = set()
        if len(js) and len(cand):
            cost = np.linalg.norm(pred[js][:, None, :] - pos[t, cand][None, :, :], axis=-1)
            cost = np.where(cost <= gate_m, cost, 1e3)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] < 1e3:
                    lab[t, js[r]] = cand[c]
                    conf[t, js[r]] = score[t, cand[c]] * float(np.exp(-cost[r, c] / gate_m))
                    taken.add(int(cand[c]))
        # lost tracks: re-seed from the model label of this frame
        for jd in np.flatnonzero(~alive).tolist():
            b = int(model_lab[jd])
            if b >= 0 and b not in taken:
                lab[t, jd] = b
                conf[t, jd] = 0.5 * score[t, b]
                taken.add(int(b))
                reseeded += 1
        for j in range(14):
            b = lab[t, j]
            if b >= 0:
                prev[j], prev_t[j] = last[j], last_t[j]
                last[j], last_t[j] = pos[t, b], t
    return {"seed_frame": int(seed), "reseeded": reseeded}


class Tracking(IdentifyStage):
    """Constant-velocity + Hungarian tracking labeller seeded by the subject model's first good frames."""

    name = "tracking"
    version = "1.16"  # 1.16: subject-model 1.36 (step 2e, lateral outliers onto the running median, positions); 1.15: subject-model 1.34 (the near foot's boundary from the first foot labelling's planes seeds the tracks; its 1.35 label-run cuts act in step 4b, which the tracker replaces); 1.14: subject-model 1.31 (the image-edge zones of the feet labelling seed the tracks; its 1.26, 1.32 and 1.33 exit rules act in steps 4b-4e, which the tracker replaces); 1.13: subject-model 1.27 (the far shoulder plane, positions); 1.12: subject-model 1.21's step 2b (a floating candidate retried in a window float_retry_px wider; subject-model 1.20's backward step 4e does not run under the tracker); 1.11: seeded by subject-model 1.19 (the foot evidence off again); 1.10: seeded by subject-model 1.18 (foot-evidence weights in the tracklet vote); 1.9: seeded by subject-model 1.17 (far shoulder height up to its plane); 1.8: seeded by subject-model 1.16 (far-side plane follows the path's drift); 1.7: seeded by subject-model 1.15 (its entry back-tracking costs and reappear cuts); 1.1: the subject model 1.1 (floating markers, foot split) seeds it; 1.2: its 1.3 foot term (toe_behind_cost); 1.3: its 1.4 floor mask; 1.4: its 1.5 thigh depths (thigh_labelling_depth, far_window_max_dev_mm); 1.5: its 1.6 walkway guard; 1.6: its 1.7 stature fit

    class Config(SubjectModel.Config):
        seed_frames: int = Field(3, ge=1, description="consecutive well-labelled frames that seed the tracks")
        seed_min_labels: int = Field(10, ge=0, le=14, description="labels a seed frame needs")
        gate_m: float = Field(0.15, gt=0, description="largest distance between prediction and candidate, m")
        max_coast_frames: int = Field(4, ge=1, description="frames a track may coast without a candidate")
        near_fallback_mm: float = Field(
            0.0, ge=0, description="subject-model step 2c (thin surfaces), off here: the constant-velocity tracks "
                             "followed fewer markers with it on the synthetic walk (89.5 vs 90.2 %), mm")
        foot_midline_offset_m: float = Field(
            0.10, ge=0, description="feet of the seed labelling: the subject model's 1.1 value (its 1.2 value, 0.05 m, "
                              "seeded tracks that followed fewer markers: 74.6 vs 75.2 % on image_quality), m")
        midline_drift: bool = Field(
            False, description="the seed labelling's midplane: one for the trial (subject-model 1.28), not its 1.29 "
                               "per-frame one, which seeded tracks with more labelling errors (the s26 render 251 -> "
                               "382; 8 renders, 2 real_* renders, 60 simulated trials 36705 -> 36844)")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Artifact]:
        frames: Frames = inputs["frames"]
        blobs: Blobs = inputs["blobs"]
        scene: Scene | None = inputs.get("scene")
        cfg = self.config

        def tracker(lab, conf, ok, pos, score) -> None:
            track_labels(lab, conf, ok, pos, score, seed_frames=cfg.seed_frames, seed_min_labels=cfg.seed_min_labels,
                         gate_m=cfg.gate_m, max_coast_frames=cfg.max_coast_frames)

        return {"markers": identify(frames, blobs, scene, ctx, cfg, tracker=tracker)}
