"""Tracklet-based repair of per-frame marker labels: steps 4b-4e of the subject-model labeller.

The subject-model labeller (:mod:`kinegait.stages.identify.subject_model`; paper, Section II-C;
these repairs are ours) labels every frame on its own and makes isolated mistakes; the
candidates' image tracks (:mod:`kinegait.stages.common.tracklets`) correct them:

* step 4b, :func:`tracklet_vote`: the candidates linked into image tracklets (velocity guesses
  from the frame's labels, :func:`label_velocity_hint`), every tracklet given its majority label,
  voted again on tracklets linked backward and forward in time;
* step 4d, :func:`reappear_cuts` / :func:`cut_tracklets`: the links cut where a marker hidden for
  a frame or two reappears on another marker's tracklet; :func:`label_run_cuts` (version 1.35): the
  weak links between two runs of different per-frame labels;
* step 4c, :func:`entry_anchor`, :func:`backtrack_entry`, :func:`entry_tracklet_labels`: the labels
  of the frames where the subject enters (and leaves) the image, tracked back from the first
  (forward from the last) well-labelled frames;
* step 4e, :func:`short_track_check`: labels on one-frame tracklets (markers passing each other)
  re-assigned from the labels' own image tracks;
* :func:`tracklet_steady`: the labels an image tracklet carries firmly, which step 5 (the Bezier
  relabelling) leaves alone.

Arrays: labels ``lab`` (T, L), candidate index per label (-1 = none); candidates ``cen`` (T, B, 2)
in image pixels (u, v) = (column, row), px; ``ok`` (T, B) valid candidates; ``score`` (T, B)
detection scores; ``time_s`` (T,) s; tracklet ids ``tid`` (T, B) (-1 = none). The settings come
as the plugin's Config (``SubjectModel.Config``; the attributes read are listed by
:class:`VoteSettings` and :class:`EntrySettings`). Version numbers are the subject-model plugin's.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from kinegait.stages.common.tracklets import (
    backtrack_labels,
    link_tracklets,
    vote_labels,
    vote_labels_with_prior,
)
from scipy.optimize import linear_sum_assignment

__all__ = [
    "EntrySettings",
    "VoteSettings",
    "backtrack_entry",
    "cut_tracklets",
    "entry_anchor",
    "entry_tracklet_labels",
    "label_run_cuts",
    "label_velocity_hint",
    "reappear_cuts",
    "short_track_check",
    "tracklet_steady",
    "tracklet_vote",
]


class VoteSettings(Protocol):
    """The settings :func:`tracklet_vote` reads (fields of ``SubjectModel.Config``, described there)."""

    tracklet_gate_px: float
    tracklet_gate_still_px: float
    tracklet_own_weight: float
    tracklet_min_support: float
    tracklet_vote_prior: float
    tracklet_passes: int
    tracklet_reappear_frames: int
    tracklet_foot_evidence: float
    tracklet_foot_evidence_frames: int
    tracklet_vote_tie_break: str
    tracklet_reappear_label: str
    tracklet_label_run_frames: int
    tracklet_label_run_weak: float


class EntrySettings(Protocol):
    """The settings :func:`backtrack_entry` reads (fields of ``SubjectModel.Config``, described there)."""

    tracklet_gate_px: float
    tracklet_gate_still_px: float
    entry_anchor_frames: int
    entry_sigma_px: float
    entry_change_cost: float
    entry_hint_cost: float
    entry_keep_frames: int
    entry_keep_margin: float
    entry_skip_widened: bool
    entry_hint_fallback: bool
    exit_release_gate_factor: float
    exit_release_gone: bool


def label_velocity_hint(lab: np.ndarray, cen: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """Image velocity guess (T, B, 2) px/s per candidate: its displacement from the candidate that
    had the same label in the previous frame (NaN where the label is new or absent)."""
    t_n, b_n = cen.shape[:2]
    hint = np.full((t_n, b_n, 2), np.nan)
    if t_n < 2:
        return hint
    both = (lab[1:] >= 0) & (lab[:-1] >= 0)
    tt, jj = np.nonzero(both)
    b1, b0 = lab[tt + 1, jj], lab[tt, jj]
    dt = np.diff(time_s)[tt]
    good = dt > 0
    hint[tt[good] + 1, b1[good]] = (cen[tt[good] + 1, b1[good]] - cen[tt[good], b0[good]]) / dt[good, None]
    return hint


FOOT_GROUPS = ((4, 5, 6), (11, 12, 13))  # marker columns of (R_ANK, R_HEE, R_TOE), (L_ANK, L_HEE, L_TOE)


def foot_vote_weights(lab: np.ndarray, evidence: float, tid: np.ndarray | None = None,
                      min_frames: int = 0) -> np.ndarray:
    """Vote weight (T, L) of each frame's label in the tracklet vote (subject-model 1.18,
    ``tracklet_foot_evidence``): a foot label counts 1 + ``evidence`` x the other labels of its
    foot in that frame, every other label 1.

    A foot marker labelled alone (its foot's other markers hidden) is labelled by the priors
    (heights, the far foot's visibility prior: a lone far-foot marker is the heel) and not by the
    foot triangle, which the labeller fits only with two or three of the foot's markers: a far
    toe seen alone for 8 frames of stance and labelled heel outvoted the 8 frames its triangle
    was seen whole and it was labelled toe. With ``tid`` (T, B) the candidates' tracklets, a label
    on a tracklet of fewer than ``min_frames`` frames counts 1: a short tracklet may have jumped
    between two markers of one foot (the far ankle alone in one frame, the heel beside it in the
    next), and there the weights would hand one marker's label to the other."""
    lab = np.asarray(lab)
    w = np.ones(lab.shape, np.float64)
    for cols in FOOT_GROUPS:
        if max(cols) >= lab.shape[1]:
            continue
        has = lab[:, list(cols)] >= 0
        w[:, list(cols)] = 1.0 + evidence * (has.sum(axis=1, keepdims=True) - 1).clip(min=0)
    if tid is not None and min_frames > 1:
        valid = tid >= 0
        n_tr = int(tid.max()) + 1 if valid.any() else 0
        length = np.bincount(tid[valid], minlength=n_tr)
        tt, jj = np.nonzero(lab >= 0)
        t_id = tid[tt, lab[tt, jj]]
        short = (t_id < 0) | (length[np.maximum(t_id, 0)] < min_frames)
        w[tt[short], jj[short]] = 1.0
    return w


def tracklet_vote(lab: np.ndarray, conf: np.ndarray, cen: np.ndarray, ok: np.ndarray, score: np.ndarray,
                  time_s: np.ndarray, cfg: VoteSettings, tracks_out: list[np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Temporal consistency of the per-frame labels (step 4b): link the candidates into image
    tracklets (:func:`kinegait.stages.common.tracklets.link_tracklets`, velocity guesses from
    the labels) and give each tracklet its majority label
    (:func:`kinegait.stages.common.tracklets.vote_labels`, or ``vote_labels_with_prior`` there).
    With ``cfg.tracklet_passes`` > 1 (version 1.1) the voted labels are voted again, alternately on
    tracklets linked in reverse time and forward: linked forward, the first frames' tracklets
    start without a velocity (a swing foot moves 15 px a frame) and break or jump to a neighbour;
    linked backward they arrive with the velocity of the later frames. Returns the new labels,
    confidences and the forward tracklet id per candidate (T, B); ``tracks_out``, a list, receives
    the forward and (with more than one pass) the backward tracklet ids, both in frame order."""
    def vote(lb: np.ndarray, cf: np.ndarray, tr: np.ndarray, sc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = None
        if cfg.tracklet_foot_evidence > 0:
            w = foot_vote_weights(lb, cfg.tracklet_foot_evidence, tr, cfg.tracklet_foot_evidence_frames)
        if cfg.tracklet_vote_prior > 0:
            return vote_labels_with_prior(lb, cf, tr, sc, cfg.tracklet_own_weight, cfg.tracklet_min_support,
                                          cfg.tracklet_vote_prior, weight=w, tie_break=cfg.tracklet_vote_tie_break)
        return vote_labels(lb, cf, tr, sc, own_weight=cfg.tracklet_own_weight, min_support=cfg.tracklet_min_support,
                           weight=w)

    tid = link_tracklets(cen, ok, time_s, gate_px=cfg.tracklet_gate_px, gate_still_px=cfg.tracklet_gate_still_px,
                         hint_vel=label_velocity_hint(lab, cen, time_s))
    t_n = lab.shape[0]
    cuts = np.zeros((0, 3), np.int64)
    if cfg.tracklet_reappear_frames > 0:  # version 1.12
        cuts = reappear_cuts(tid, cen, lab, time_s, cfg.tracklet_gate_px, cfg.tracklet_reappear_frames,
                             y_label=cfg.tracklet_reappear_label)
        tid = cut_tracklets(tid, cuts)
    runs = np.zeros((0, 3), np.int64)
    if cfg.tracklet_label_run_frames > 0:  # version 1.35
        runs = label_run_cuts(tid, cen, lab, time_s, cfg.tracklet_gate_px, cfg.tracklet_label_run_frames,
                              cfg.tracklet_label_run_weak)
        tid = cut_tracklets(tid, runs)
    out_lab, out_conf = vote(lab, conf, tid, score)
    tid_b = None
    for p in range(1, cfg.tracklet_passes):
        if p % 2 == 1:  # backward: reversed arrays, reversed time (increasing)
            rev_s = -time_s[::-1]
            rev_lab, rev_cen = out_lab[::-1], cen[::-1]
            if tid_b is None:
                tid_b = link_tracklets(rev_cen, ok[::-1], rev_s, gate_px=cfg.tracklet_gate_px,
                                       gate_still_px=cfg.tracklet_gate_still_px,
                                       hint_vel=label_velocity_hint(rev_lab, rev_cen, rev_s))
                if cfg.tracklet_reappear_frames > 0:
                    # a link is cut in both directions: the marker changed whichever way it is linked
                    # (reversed, the cut (f, b, b0) is (T - f, b0, b)); on the per-frame labels
                    back = reappear_cuts(tid_b, rev_cen, lab[::-1], rev_s, cfg.tracklet_gate_px,
                                         cfg.tracklet_reappear_frames, y_label=cfg.tracklet_reappear_label)
                    off = np.array([t_n, 0, 0])
                    tid_b = cut_tracklets(tid_b, np.concatenate([back, off + cuts @ _REVERSE_CUT]))
                    tid = cut_tracklets(tid, off + back @ _REVERSE_CUT)
                if len(runs):  # the same links, reversed (the labeller's runs do not depend on the direction)
                    tid_b = cut_tracklets(tid_b, np.array([t_n, 0, 0]) + runs @ _REVERSE_CUT)
            lab_b, conf_b = vote(rev_lab, out_conf[::-1], tid_b, score[::-1])
            out_lab, out_conf = lab_b[::-1].copy(), conf_b[::-1].copy()
        else:
            out_lab, out_conf = vote(out_lab, out_conf, tid, score)
    if tracks_out is not None:
        tracks_out.extend([tid] if tid_b is None else [tid, tid_b[::-1]])
    return out_lab, out_conf, tid


def reappear_cuts(tid: np.ndarray, cen: np.ndarray, lab: np.ndarray, time_s: np.ndarray, gate_px: float,
                  max_gap: int, y_label: str = "last") -> np.ndarray:
    """Version 1.12: the image tracklet links where a marker that vanished reappears on another
    marker's tracklet (the links to cut).

    The linker (:func:`kinegait.stages.common.tracklets.link_tracklets`) links frame to frame: where
    a marker is hidden for a frame or two (a femur behind the other thigh, the thighs crossing) and
    another marker's tracklet passes its place, that tracklet takes the marker when it reappears,
    and the vote spreads the tracklet's majority label over the other marker's frames. A tracklet X
    is cut before its frame f when its candidate there lies within ``gate_px`` of the
    constant-velocity prediction (last two samples, real time) of a tracklet Y of at least two
    samples that ended 1..``max_gap`` frames before f (hidden), X holds two frames before f, the
    per-frame labeller (``lab`` (T, L) candidate per label) gave that candidate Y's last label, X's
    candidate in frame f - 1 had another label, and that label is in no candidate of frame f (X's
    own marker hidden now). Returns rows (f, candidate in f, candidate in f - 1), (n, 3). The
    labeller and the image must agree that the marker changed, so a one-frame labelling mistake
    on a tracklet is still outvoted, and two markers passing each other in view (both labels in
    the frame, perhaps swapped by the labeller) are not cut.

    ``y_label``: Y's label is the per-frame label of its last frame (``"last"``, version 1.12) or
    the label most of its frames were given (``"majority"``, version 1.28; a tie goes to the last
    frame's label): a one-frame labelling mistake at Y's end (the s06 render's far femur called the
    near femur in the frame before it was hidden) made Y's "label" the one the reappearing marker
    rightly had, and cut that marker's own tracklet."""
    if y_label not in ("last", "majority"):
        raise ValueError(f"reappear_cuts: y_label must be 'last' or 'majority', got {y_label!r}")
    t_n, b_n = tid.shape
    tt, bb = np.nonzero(tid >= 0)
    none = np.zeros((0, 3), np.int64)
    if max_gap < 1 or len(tt) == 0:
        return none
    ids = tid[tt, bb]
    n_id = int(ids.max()) + 1
    cand_lab = np.full((t_n, b_n + 1), -1, np.int64)  # per-frame label per candidate (column b_n: none)
    rows, cols = np.nonzero(lab >= 0)
    cand_lab[rows, lab[rows, cols]] = cols
    first = np.full(n_id, t_n, np.int64)
    last = np.full(n_id, -1, np.int64)
    np.minimum.at(first, ids, tt)
    np.maximum.at(last, ids, tt)
    cand_at = np.full((t_n, n_id), b_n, np.int64)  # candidate of a tracklet per frame (b_n: none)
    cand_at[tt, ids] = bb
    ys = np.flatnonzero((last - first >= 1) & (last + 2 < t_n))
    if len(ys) == 0:
        return none
    e = last[ys]
    b1, b0 = cand_at[e, ys], cand_at[e - 1, ys]
    y_lab = cand_lab[e, b1]
    if y_label == "majority":
        y_lab = _majority_labels(tid, cand_lab[:, :b_n], ys, y_lab, lab.shape[1])
    keep = y_lab >= 0
    ys, e, b1, b0, y_lab = ys[keep], e[keep], b1[keep], b0[keep], y_lab[keep]
    dt0 = time_s[e] - time_s[e - 1]
    vel = np.where((dt0 > 0)[:, None], (cen[e, b1] - cen[e - 1, b0]) / np.where(dt0 > 0, dt0, 1.0)[:, None], np.nan)
    cuts: list[np.ndarray] = []
    for gap in range(1, max_gap + 1):
        f = e + gap + 1
        inside = f < t_n
        if not inside.any():
            break
        yi, fi = np.flatnonzero(inside), f[inside]
        pred = cen[e[yi], b1[yi]] + vel[yi] * (time_s[fi] - time_s[e[yi]])[:, None]  # (n, 2)
        dist = np.linalg.norm(cen[fi] - pred[:, None, :], axis=-1)  # (n, B), NaN where no candidate
        x_id = tid[fi]  # (n, B)
        # X tracked for two frames before f at least (a one-sample tracklet is no marker's track yet)
        linked = (x_id >= 0) & (first[np.maximum(x_id, 0)] < fi[:, None] - 1)
        prev_b = cand_at[fi[:, None] - 1, np.maximum(x_id, 0)]
        prev_lab = cand_lab[fi[:, None] - 1, prev_b]
        # X's own label must have left frame f (X's marker hidden now): where both labels are in
        # the frame the two markers passed each other, and the labeller may have swapped them
        gone = lab[fi[:, None], np.maximum(prev_lab, 0)] < 0
        hit = (linked & (dist < gate_px) & (cand_lab[fi, :b_n] == y_lab[yi][:, None]) & (prev_lab >= 0)
               & (prev_lab != y_lab[yi][:, None]) & gone)
        r, b = np.nonzero(hit)
        cuts.append(np.stack([fi[r], b, prev_b[r, b]], axis=1))
    return np.unique(np.concatenate(cuts), axis=0) if cuts else none


def _majority_labels(tid: np.ndarray, cand_lab: np.ndarray, ys: np.ndarray, last_lab: np.ndarray,
                     n_lab: int) -> np.ndarray:
    """The per-frame label most frames of each tracklet ``ys`` (n,) carry (``cand_lab`` (T, B) label
    per candidate, -1 = none); where labels tie, ``last_lab`` (n,) (the last frame's) if it is among
    them, else the lowest; -1 where no frame is labelled."""
    tt, bb = np.nonzero((tid >= 0) & (cand_lab >= 0))
    counts = np.zeros((int(tid.max()) + 1, n_lab), np.int64)
    np.add.at(counts, (tid[tt, bb], cand_lab[tt, bb]), 1)
    c = counts[ys]  # (n, L)
    best = c.max(axis=1)
    out = np.where(best > 0, c.argmax(axis=1), -1)
    last_ok = last_lab >= 0
    last_ties = last_ok & (c[np.arange(len(ys)), np.maximum(last_lab, 0)] == best)
    return np.where(last_ties, last_lab, out)


#: A cut (f, b, b0) of a tracklet linked forward as the same link of the tracklet linked on reversed
#: arrays: (T - f, b0, b) after adding (T, 0, 0).
_REVERSE_CUT = np.array([[-1, 0, 0], [0, 0, 1], [0, 1, 0]])


def label_run_cuts(tid: np.ndarray, cen: np.ndarray, lab: np.ndarray, time_s: np.ndarray, gate_px: float,
                   min_run: int, weak_frac: float) -> np.ndarray:
    """Version 1.35: the image tracklet links between two markers that the per-frame labeller tells
    apart (the links to cut).

    A link of tracklet X into frame f is cut when the per-frame labeller (``lab`` (T, L) candidate per
    label) gave X's candidates one label in the ``min_run`` frames before f and another label in the
    ``min_run`` frames from f on, and the link is weak: X's candidate in f lies farther than
    ``weak_frac`` x ``gate_px`` from X's constant-velocity prediction (its two samples before f, real
    time). The linker (:func:`kinegait.stages.common.tracklets.link_tracklets`) links a marker that
    vanishes to another one that appears near its path (a far femur hidden behind the near thigh
    while the near femur, hidden by the arm, reappears 8 px from the far one's prediction), and the
    vote then gives both markers' frames the label of the longer run (a hemiparetic trial's far femur
    was called the near one for 8 frames). A labelling mistake is short, and a tracklet the labeller
    got wrong for a while (an entering foot) holds its marker by strong links, so neither is cut.
    Returns rows (f, candidate in f, candidate in f - 1), (n, 3)."""
    none = np.zeros((0, 3), np.int64)
    if min_run < 1:
        return none
    t_n, b_n = tid.shape
    cand_lab = np.full((t_n, b_n), -1, np.int64)  # per-frame label per candidate
    rows, cols = np.nonzero(lab >= 0)
    cand_lab[rows, lab[rows, cols]] = cols
    tt, bb = np.nonzero(tid >= 0)
    ids = tid[tt, bb]
    order = np.lexsort((tt, ids))  # by tracklet, then frame (a tracklet holds consecutive frames)
    tt, bb, ids = tt[order], bb[order], ids[order]
    labs = cand_lab[tt, bb]
    n = len(ids)
    if n < 2:
        return none
    new_run = np.concatenate([[True], (ids[1:] != ids[:-1]) | (labs[1:] != labs[:-1])])
    run_of = np.cumsum(new_run) - 1
    run_len = np.bincount(run_of)
    j = np.flatnonzero(new_run)
    j = j[(j >= 2) & (j < n)]
    # the two samples before the link are the tracklet's own (with min_run 1 the run before can be one)
    j = j[(ids[j] == ids[j - 1]) & (ids[j] == ids[j - 2]) & (labs[j] >= 0) & (labs[j - 1] >= 0)]
    j = j[(run_len[run_of[j - 1]] >= min_run) & (run_len[run_of[j]] >= min_run)]
    if len(j) == 0:
        return none
    t0, t1, t2 = tt[j], tt[j - 1], tt[j - 2]
    p1, p2 = cen[t1, bb[j - 1]], cen[t2, bb[j - 2]]
    dt = time_s[t1] - time_s[t2]
    ok = dt > 0
    vel = (p1 - p2) / np.where(ok, dt, 1.0)[:, None]
    dist = np.linalg.norm(cen[t0, bb[j]] - (p1 + vel * (time_s[t0] - time_s[t1])[:, None]), axis=-1)
    cut = ok & (dist > weak_frac * gate_px)
    return np.stack([t0[cut], bb[j][cut], bb[j - 1][cut]], axis=1).astype(np.int64)


def cut_tracklets(tid: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    """Tracklet ids (T, B) with the links ``cuts`` (n, 3) (frame f, candidate in f, candidate in
    f - 1) cut where the two candidates share a tracklet: its part from f on takes a fresh id."""
    if len(cuts) == 0:
        return tid
    out = tid.copy()
    nxt = int(tid.max()) + 1
    for f, b, b0 in cuts.tolist():
        cur = out[f, b]
        if f < 1 or cur < 0 or out[f - 1, b0] != cur:
            continue
        later = out[f:] == cur
        out[f:][later] = nxt
        nxt += 1
    return out


def entry_anchor(lab: np.ndarray, run: int) -> int:
    """First frame of the first ``run`` consecutive frames that each hold at least the trial's median
    number of labels (0 when there is none): the subject is in view and labelled well from there."""
    count = (lab >= 0).sum(axis=1)
    if not (count > 0).any():
        return 0
    full = count >= np.median(count[count > 0])
    if run > 1 and len(full) >= run:
        full = np.lib.stride_tricks.sliding_window_view(full, run).all(axis=1)
    idx = np.flatnonzero(full)
    return int(idx[0]) if len(idx) else 0


def backtrack_entry(lab: np.ndarray, conf: np.ndarray, lab_frame: np.ndarray, cen: np.ndarray, ok: np.ndarray,
                    score: np.ndarray, time_s: np.ndarray, cfg: EntrySettings, exit_: bool = False,
                    tids: list[np.ndarray] | None = None,
                    image_wh: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Step 4c (version 1.3): the labels of the entry frames, before :func:`entry_anchor`, from the
    anchor's labels tracked back in the image (:func:`kinegait.stages.common.tracklets.backtrack_labels`,
    the per-frame labels ``lab_frame`` as a hint); ``exit_``: the same for the exit frames (the
    subject leaving the image), after the last run of well-labelled frames, tracked forward.
    Version 1.14: with image tracklet ids ``tids`` (a list of (T, B), e.g. linked forward and
    backward) and ``cfg.entry_keep_frames`` > 0, the labels :func:`entry_tracklet_labels` finds on
    any of them move only where that saves more than ``cfg.entry_keep_margin``. Returns new labels
    and confidences (a label that moved to another candidate: half its detection score)."""
    if exit_:  # the exit is the entry of the reversed trial
        new, nconf = backtrack_entry(lab[::-1], conf[::-1], lab_frame[::-1], cen[::-1], ok[::-1], score[::-1],
                                     -np.asarray(time_s, np.float64)[::-1], cfg,
                                     tids=None if tids is None else [t[::-1] for t in tids], image_wh=image_wh)
        return new[::-1].copy(), nconf[::-1].copy()
    start = entry_anchor(lab, cfg.entry_anchor_frames)
    if start <= 0:
        return lab, conf
    keep = None
    if tids and cfg.entry_keep_frames > 0:  # version 1.14
        keep = np.logical_or.reduce([entry_tracklet_labels(lab, t, start, cfg.entry_keep_frames) for t in tids])
    new = backtrack_labels(lab, cen, ok, time_s, start, hint=lab_frame, gate_px=cfg.tracklet_gate_px,
                           gate_still_px=cfg.tracklet_gate_still_px, sigma_px=cfg.entry_sigma_px,
                           change_cost=cfg.entry_change_cost, hint_cost=cfg.entry_hint_cost, keep=keep,
                           skip_widened=cfg.entry_skip_widened,
                           keep_margin=cfg.entry_keep_margin, hint_fallback=cfg.entry_hint_fallback,
                           image_wh=image_wh,
                           release_gate_factor=cfg.exit_release_gate_factor,
                           release_gone=cfg.exit_release_gone)
    moved = (new != lab) & (new >= 0)
    conf = np.where(moved, 0.5 * np.take_along_axis(score, np.maximum(new, 0), axis=1), np.where(new >= 0, conf, 0.0))
    return new, conf


def entry_tracklet_labels(lab: np.ndarray, tid: np.ndarray, start: int, min_frames: int) -> np.ndarray:
    """Version 1.14 (step 4c): the labels (T, L) bool of the entry frames (before ``start``) that
    step 4c moves only with a margin: held by an image tracklet (``tid`` (T, B)) of at least ``min_frames`` frames that
    reaches frame ``start`` (the anchor) and holds that one label in all its frames (the vote gave
    it the label, nothing moved it). Such a label rests on many frames, the back-tracking's
    prediction on two frames, carried over a frame or two where a marker was hidden."""
    t_n, l_n = lab.shape
    support = _tracklet_label_frames(lab, tid)
    if support is None or start <= 0:
        return np.zeros((t_n, l_n), bool)
    tr, length, count = support
    last = np.full(len(length), -1)
    t_of = np.broadcast_to(np.arange(t_n)[:, None], tid.shape)
    np.maximum.at(last, tid[tid >= 0], t_of[tid >= 0])
    trc = np.maximum(tr, 0)
    keep = (tr >= 0) & (length[trc] >= min_frames) & (last[trc] >= start) & (count[trc, np.arange(l_n)[None, :]] == length[trc])
    keep[start:] = False
    return keep


def short_track_check(lab: np.ndarray, cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, tid: np.ndarray,
                      span: tuple[int, int], gate_px: float = 4.0, margin_px: float = 2.0, rel: float = 0.3,
                      max_dt_s: float = 0.1, backward: bool = False) -> np.ndarray:
    """Step 4e (version 1.13): labels (T, L) of one-frame image tracklets re-assigned from the labels'
    own image tracks, in the frames ``span`` = (first, stop) between the entry and the exit; returns
    the new labels (the input is not changed).

    Where two markers pass within a few pixels (a swing heel over the other foot's toe) the linker
    refuses the ambiguous links, each candidate of that frame is a tracklet of one frame, and the
    vote keeps the per-frame labeller's labels there, which may be swapped. In frame t, every label
    is predicted in the image (px) at constant velocity from its candidates of frames t-1, t-2 and,
    separately, of frames t+1, t+2 (real time steps, each at most ``max_dt_s``); its distance from a
    candidate is the smaller of the two (a marker hidden on one side still has the other), each divided
    by 1 + ``rel`` x that prediction's step (px): extrapolated, a swing foot decelerating before heel
    strike lands centimetres off, and the two markers of one fast foot would trade places. The
    labels held by one-frame tracklets or missing, and the candidates of one-frame tracklets not held
    by another label, are assigned by the Hungarian method on that distance (gated by ``gate_px``;
    a label may stay out at the cost ``gate_px``); the frame takes the new assignment only where
    it lowers the summed cost of its current labels by more than ``margin_px``. A label the
    assignment leaves out keeps its candidate when that is still free. Labels on longer tracklets,
    whose image track the vote already followed, and the entry and exit frames (step 4c's) are
    left alone.

    The frames are visited in time order, so a frame's predictions from the two frames after see
    those frames' labels before they are repaired. ``backward`` (version 1.20): the result is checked
    again visiting the frames in reverse order (the same check on the time-reversed trial), whose
    predictions from the frames after are the repaired ones. A marker hidden for a frame that
    reappears for two frames beside another marker (a far knee behind the near thigh, then next to
    the near femur marker) has no prediction from before, and from after only once the later frame
    took its label: forward, the repair reached only the last of those frames.
    """
    out = _short_track_pass(lab, cen, ok, time_s, tid, span, gate_px, margin_px, rel, max_dt_s)
    if not backward:
        return out
    t_n = out.shape[0]
    rev = _short_track_pass(out[::-1], np.asarray(cen)[::-1], np.asarray(ok)[::-1],
                            -np.asarray(time_s, np.float64)[::-1], tid[::-1], (t_n - span[1], t_n - span[0]),
                            gate_px, margin_px, rel, max_dt_s)
    return rev[::-1].copy()


def label_image_prediction(lab: np.ndarray, cen: np.ndarray, time_s: np.ndarray, t: int, s: int,
                           max_dt_s: float = 0.1) -> tuple[np.ndarray, np.ndarray] | None:
    """Constant-velocity image prediction of each label's candidate in frame ``t`` from its candidates
    in frames t + s and t + 2s (``s`` = -1: the two frames before, +1: the two after), with real time
    steps (each at most ``max_dt_s``, s). ``lab`` (T, L) candidate per label (-1 = none), ``cen``
    (T, B, 2) px. Returns (prediction (L, 2) px, NaN where the label lacks either candidate; the
    predicted step (L, 2) px), or None where those frames are missing or too far apart in time."""
    f1, f2 = t + s, t + 2 * s
    if not 0 <= f2 < len(time_s):
        return None
    d1, d0 = s * (time_s[f1] - time_s[t]), s * (time_s[f2] - time_s[f1])
    if not (0 < d1 <= max_dt_s and 0 < d0 <= max_dt_s):
        return None
    b1, b2 = lab[f1], lab[f2]
    q1, q2 = cen[f1, np.maximum(b1, 0)], cen[f2, np.maximum(b2, 0)]
    dq = (q1 - q2) * (d1 / d0)
    return np.where(((b1 >= 0) & (b2 >= 0))[:, None], q1 + dq, np.nan), dq


def _short_track_pass(lab: np.ndarray, cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, tid: np.ndarray,
                      span: tuple[int, int], gate_px: float, margin_px: float, rel: float,
                      max_dt_s: float) -> np.ndarray:
    """One pass of :func:`short_track_check`, visiting the frames of ``span`` in time order."""
    out = np.array(lab, np.int64, copy=True)
    cen = np.asarray(cen, np.float64)
    ts = np.asarray(time_s, np.float64)
    t_n = out.shape[0]
    if t_n < 3 or not (tid >= 0).any():
        return out
    length = np.bincount(tid[tid >= 0], minlength=int(tid.max()) + 1)
    single = (tid >= 0) & (length[np.maximum(tid, 0)] == 1) & np.asarray(ok, bool)
    big = 1e6
    # frames worth a look, on the labels as they come in: the new labels cost >= 0, so a frame whose
    # current labels cost at most the margin keeps them (exact but in the two frames after a changed
    # one, whose forward predictions changed: those are visited too)
    fr = np.arange(t_n)[:, None]
    pos = np.where((out >= 0)[..., None], cen[fr, np.maximum(out, 0)], np.nan)  # (T, L, 2)
    predicted = np.zeros(out.shape, bool)
    cost_now = np.full(out.shape, np.inf)
    for s in (-1, 1):
        p1, p2 = np.roll(pos, s, axis=0), np.roll(pos, 2 * s, axis=0)  # frames t - s, t - 2s
        t1, t2 = np.roll(ts, s), np.roll(ts, 2 * s)
        dt1, dt0 = s * (ts - t1), s * (t1 - t2)
        good = (dt1 > 0) & (dt1 <= max_dt_s) & (dt0 > 0) & (dt0 <= max_dt_s)
        if s == 1:
            good[:2] = False
        else:
            good[-2:] = False
        step = (p1 - p2) * np.where(good, dt1 / np.where(good, dt0, 1.0), np.nan)[:, None, None]
        predicted |= np.isfinite(step[..., 0])
        dist = np.hypot(*(pos - p1 - step).transpose(2, 0, 1)) / (1.0 + rel * np.hypot(*step.transpose(2, 0, 1)))
        cost_now = np.fmin(cost_now, np.where(np.isnan(dist), np.inf, dist))
    judged = predicted & np.where(out >= 0, single[fr, np.maximum(out, 0)], True)
    c0_all = np.where(judged, np.minimum(cost_now, gate_px), 0.0).sum(axis=1)
    look = single.any(axis=1) & (c0_all > margin_px)
    last_mod = -3
    for t in range(max(1, span[0]), min(t_n - 1, span[1])):
        if not single[t].any() or (not look[t] and t - last_mod > 2):
            continue
        cur = out[t]
        preds = []
        for s in (-1, 1):  # the two frames before, the two after
            got = label_image_prediction(out, cen, ts, t, s, max_dt_s)
            if got is not None:
                q, dq = got
                preds.append((q, 1.0 + rel * np.hypot(dq[:, 0], dq[:, 1])))
        if not preds:
            continue
        known = np.isfinite(np.stack([q[:, 0] for q, _ in preds])).any(axis=0)
        js = np.flatnonzero(known & ((cur < 0) | single[t, np.maximum(cur, 0)]))
        held = set(cur[cur >= 0].tolist()) - set(cur[js][cur[js] >= 0].tolist())  # by the labels left alone
        cand = np.array([b for b in np.flatnonzero(single[t]) if b not in held], np.int64)
        if len(js) == 0 or len(cand) == 0:
            continue
        c = cen[t, cand]
        d = np.fmin.reduce([np.hypot(q[js, None, 0] - c[None, :, 0], q[js, None, 1] - c[None, :, 1]) / u[js, None]
                            for q, u in preds])  # NaN only where no side predicts
        d = np.where(np.isnan(d), np.inf, d)
        cost = np.where(d < gate_px, d, big)
        col = {int(b): i for i, b in enumerate(cand)}
        now = [col.get(int(cur[j]), -1) for j in js]
        c0 = sum(min(cost[r, i], gate_px) if i >= 0 else gate_px for r, i in enumerate(now))
        skip = np.full((len(js), len(js)), big)
        np.fill_diagonal(skip, gate_px)
        full = np.concatenate([cost, skip], axis=1)
        rows, cols = linear_sum_assignment(full)
        if c0 - float(full[rows, cols].sum()) <= margin_px:
            continue
        new = cur.copy()
        new[js] = -1
        for r, k in zip(rows, cols, strict=True):
            if k < len(cand):
                new[js[r]] = cand[k]
        taken = set(new[new >= 0].tolist())
        for j in js:
            if new[j] < 0 and cur[j] >= 0 and cur[j] not in taken:
                new[j] = cur[j]
                taken.add(int(cur[j]))
        out[t] = new
        last_mod = t
    return out


def _tracklet_label_frames(lab: np.ndarray, tid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(tracklet of each label (T, L), -1 = none; frames per tracklet (N,); frames per tracklet and
    label (N, L)), or None without tracklets: how firmly the vote's labels rest on image tracklets."""
    t_n, l_n = lab.shape
    n_tr = int(tid.max()) + 1 if tid.size and tid.max() >= 0 else 0
    if n_tr == 0:
        return None
    tr = np.where(lab >= 0, tid[np.arange(t_n)[:, None], np.maximum(lab, 0)], -1)  # tracklet of each label
    length = np.bincount(tid[tid >= 0], minlength=n_tr)
    has = tr >= 0
    # frames per tracklet and label (np.bincount: np.add.at of ones, cheaper)
    count = np.bincount(tr[has] * l_n + np.nonzero(has)[1], minlength=n_tr * l_n).reshape(n_tr, l_n)
    return tr, length, count


def tracklet_steady(lab: np.ndarray, tid: np.ndarray, min_frames: int) -> np.ndarray:
    """Labels (T, 14) held by a tracklet of at least ``min_frames`` frames that carries that label in
    most of its frames: an image track that long follows one marker, so step 5 leaves them alone."""
    support = _tracklet_label_frames(lab, tid)
    if support is None:
        return np.zeros(lab.shape, bool)
    tr, length, count = support
    trc = np.maximum(tr, 0)
    return (tr >= 0) & (length[trc] >= min_frames) & (2 * count[trc, np.arange(lab.shape[1])[None, :]] > length[trc])
