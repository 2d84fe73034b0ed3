"""Bezier gap detection and relabelling: step 5 of the subject-model labeller.

Paper, Section II-C: per label, the next position is predicted by a cubic Bezier curve (four
control points, least-squares fitted to the last samples and evaluated one frame ahead;
:func:`bezier_predict`); labels whose position jumps from the prediction are re-assigned among the
free candidates by the Hungarian method, and left as gaps where nothing fits
(:func:`relabel_with_bezier`). Labels on their image track (:func:`on_image_track`, version 1.23)
or on a steady image tracklet (version 1.1) never jump.

Arrays: labels ``lab`` (T, 14), candidate index per label (-1 = none); candidate positions ``pos``
(T, B, 3), m; centroids ``cen`` (T, B, 2), px; ``time_s`` (T,) s. ``cfg`` is the plugin's Config
(``SubjectModel.Config``). Version numbers are the subject-model plugin's
(:mod:`kinegait.stages.identify.subject_model`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from kinegait.stages.common.label_repair import label_image_prediction
from scipy.optimize import linear_sum_assignment

__all__ = ["bezier_predict", "on_image_track", "relabel_with_bezier"]


@lru_cache(maxsize=32)
def _bezier_weights(n: int) -> np.ndarray:
    """Weights (n,) predicting sample n from n consecutive samples by a least-squares cubic Bezier."""
    tau = np.arange(n) / (n - 1)
    def basis(x: np.ndarray) -> np.ndarray:
        return np.stack([(1 - x) ** 3, 3 * x * (1 - x) ** 2, 3 * x ** 2 * (1 - x), x ** 3], axis=-1)
    b = basis(tau)
    nxt = basis(np.array([n / (n - 1)]))
    return (nxt @ np.linalg.pinv(b))[0]


def bezier_predict(history: np.ndarray) -> np.ndarray:
    """Next sample (..., 3) after ``history`` (n, ..., 3) of consecutive samples (n >= 4): cubic Bezier LS fit."""
    n = history.shape[0]
    if n < 4:
        raise ValueError(f"Bezier prediction needs at least 4 samples, got {n}")
    # the product np.tensordot(w, history, axes=(0, 0)) forms, without its per-call overhead
    return np.dot(_bezier_weights(n)[None, :], history.reshape(n, -1)).reshape(history.shape[1:])


def relabel_with_bezier(lab: np.ndarray, conf: np.ndarray, ok: np.ndarray, pos: np.ndarray, cfg,
                        steady: np.ndarray | None = None, cen: np.ndarray | None = None,
                        time_s: np.ndarray | None = None) -> None:
    """Step 5: Bezier-predicted gap detection and Hungarian relabelling (in place).

    A label "jumps" when its position is farther than ``jump_gate_m + jump_gate_rel * |step|``
    from the Bezier prediction (|step| = predicted displacement since the last frame: fast swing
    feet get a wider gate), or when it is missing while predicted. Jumped labels are assigned
    among the candidates not held by steady labels (Hungarian, gated); a jumped label with no
    candidate in its gate keeps its model label with halved confidence (a gap in the track, not
    in the data). Labels marked in ``steady`` (T, 14)
    (:func:`~kinegait.stages.common.label_repair.tracklet_steady`) never jump: their
    candidates stay taken (version 1.1; a noisy 3-D track made correct labels jump). With the
    candidates' centroids ``cen`` (T, B, 2) px and ``time_s`` (T,) s, nor do the labels
    :func:`on_image_track` finds on their image track (``cfg.relabel_image_gate_px`` > 0, version 1.23).
    """
    t_n = lab.shape[0]
    n_h = max(4, cfg.bezier_history)
    img_gate = float(cfg.relabel_image_gate_px)
    free_lab = np.ones(lab.shape, bool) if steady is None else ~steady
    rows = np.arange(t_n)
    track0 = np.where((lab >= 0)[..., None], pos[rows[:, None], np.maximum(lab, 0)], np.nan)
    track = track0.copy()
    # frames where some label jumps, judged on the labels as they come in (all frames at once);
    # the sequential pass below needs to visit only those, and the frames whose history it changed
    may_jump = np.zeros(t_n, bool)
    if t_n > n_h:
        win = np.lib.stride_tricks.sliding_window_view(track0, n_h, axis=0)[:t_n - n_h]  # (T-n, 14, 3, n)
        full_all = np.isfinite(win[:, :, 0, :]).all(axis=-1)
        pred_all = win @ _bezier_weights(n_h)
        step_all = np.linalg.norm(pred_all - track0[n_h - 1:t_n - 1], axis=-1)
        gate_all = cfg.jump_gate_m + cfg.jump_gate_rel * np.where(np.isnan(step_all), 0.0, step_all)
        dev_all = np.linalg.norm(track0[n_h:] - pred_all, axis=-1)
        may_jump[n_h:] = (full_all & free_lab[n_h:] & ((lab[n_h:] < 0) | ~(dev_all <= gate_all))).any(axis=1)
    last_mod = -n_h - 1  # last frame whose track differs from track0
    for t in range(n_h, t_n):
        if not may_jump[t] and t - last_mod > n_h:
            continue  # same history, same labels: nothing jumps (track[t] is track0[t])
        cur = lab[t].copy()
        p_cur = np.where((cur >= 0)[:, None], pos[t, np.maximum(cur, 0)], np.nan)
        hist = track[t - n_h:t]
        full = np.isfinite(hist[..., 0]).all(axis=0)
        if full.any():
            pred = np.full((14, 3), np.nan)
            pred[full] = bezier_predict(hist[:, full])
            step = np.linalg.norm(pred - track[t - 1], axis=1)
            # labels without a prediction: no widening (step is NaN there, never infinite)
            gate = cfg.jump_gate_m + cfg.jump_gate_rel * np.where(np.isnan(step), 0.0, step)
            dev = np.linalg.norm(p_cur - pred, axis=1)
            jumped = full & free_lab[t] & ((cur < 0) | ~(dev <= gate))
            if jumped.any() and img_gate > 0 and cen is not None and time_s is not None:
                # version 1.23: a candidate where its label's image track predicts it is that marker,
                # its 3-D jump a depth error
                jumped &= ~on_image_track(lab, cen, time_s, t, img_gate)
            if jumped.any():
                keep = (~jumped) & (cur >= 0)
                taken = set(cur[keep].tolist())
                free = [b for b in np.flatnonzero(ok[t]) if b not in taken]
                js = np.flatnonzero(jumped)
                if free:
                    cost = np.linalg.norm(pred[js][:, None, :] - pos[t, free][None, :, :], axis=-1)
                    cost = np.where(cost <= gate[js][:, None], cost, 1e3)
                    rows, cols = linear_sum_assignment(cost)
                    got = {js[r]: free[c] for r, c in zip(rows, cols, strict=True) if cost[r, c] < 1e3}
                else:
                    got = {}
                used = set(got.values())
                for j in js:
                    if j in got:
                        if got[j] != cur[j]:
                            conf[t, j] = 0.8 * conf[t, j] if cur[j] >= 0 else 0.5
                        lab[t, j] = got[j]
                    elif cur[j] >= 0 and cur[j] not in used:
                        conf[t, j] *= 0.5
                    else:
                        lab[t, j] = -1
                        conf[t, j] = 0.0
                cur = lab[t]
                p_cur = np.where((cur >= 0)[:, None], pos[t, np.maximum(cur, 0)], np.nan)
        track[t] = p_cur
        if not np.array_equal(p_cur, track0[t], equal_nan=True):
            last_mod = t


def on_image_track(lab: np.ndarray, cen: np.ndarray, time_s: np.ndarray, t: int, gate_px: float,
                   max_dt_s: float = 0.1) -> np.ndarray:
    """Labels (L,) of frame t that follow their image track (version 1.23, step 5): the label's candidate
    lies within ``gate_px`` of its constant-velocity image prediction (px; from its candidates of frames
    t - 1 and t - 2, real time steps of at most ``max_dt_s``), and no other label's prediction lies that
    near the candidate (where two markers coincide in the image, one hidden behind the other, the
    image cannot tell which one is seen). False where the label or a frame is missing.

    ``lab`` (T, L) candidate per label (-1 = none), ``cen`` (T, B, 2) candidate centroids, px;
    ``time_s`` (T,) s."""
    got = label_image_prediction(lab, cen, time_s, t, -1, max_dt_s)
    if got is None:
        return np.zeros(lab.shape[1], bool)
    pred = got[0]  # (L, 2), NaN where the label lacks a candidate in either frame
    b0 = lab[t]
    c = cen[t, np.maximum(b0, 0)]
    d = np.hypot(c[:, None, 0] - pred[None, :, 0], c[:, None, 1] - pred[None, :, 1])  # (label's cand, prediction)
    near = d <= gate_px  # NaN (no prediction) compares False
    own = np.diagonal(near).copy()
    np.fill_diagonal(near, False)
    return (b0 >= 0) & own & ~near.any(axis=1)
