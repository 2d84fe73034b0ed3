"""Tracklets: conservative frame-to-frame linking of marker candidates in the image, and label voting.

A labeller that decides every frame on its own (the subject model of the paper) makes isolated
mistakes: a foot marker labelled as the other foot's for one frame, a knee left out for one
frame. A marker's image track, however, is unambiguous over most of the trial: consecutive
positions at 30 Hz are a few pixels from a constant-velocity prediction, while two markers are
rarely closer than 5 px. :func:`link_tracklets` joins candidates into tracklets only where the
link is unambiguous (mutual nearest neighbour of the prediction, inside a gate, clearly nearer
than the runner-up), so a tracklet follows one marker; :func:`vote_labels` then gives every
candidate of a tracklet the label most of the tracklet's frames were given (a per-frame
Hungarian assignment keeps the labels of a frame distinct).

Pixel frame: (u, v) = (column, row), px; times in seconds.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["backtrack_labels", "extend_labels", "link_tracklets", "vote_labels", "vote_labels_with_prior"]


def link_tracklets(cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, gate_px: float = 8.0,
                   gate_still_px: float = 3.5, ratio: float = 2.0, margin_px: float = 2.0,
                   max_dt_s: float = 0.1, hint_vel: np.ndarray | None = None) -> np.ndarray:
    """Tracklet id per candidate (T, B) (-1 where ``ok`` is False), ids 0..N-1.

    Candidate k of frame t+1 continues the tracklet of candidate i of frame t when each is the
    other's nearest (distance from the tracklet's constant-velocity prediction, velocity from its
    last two samples and the real time steps), the distance is below ``gate_px`` (``gate_still_px``
    for a tracklet of one sample, predicted to move with the subject, the median velocity of the
    tracklets linked in the previous frame, or to stand still, whichever is nearer), and the runner-up of both the row and
    the column is farther than ``ratio`` times the distance plus ``margin_px``. Frames more than
    ``max_dt_s`` apart (dropped frames) are not linked. ``hint_vel`` (T, B, 2) px/s, NaN where
    unknown, is a velocity guess for a candidate that starts a tracklet (e.g. from the per-frame
    labels: the displacement from the candidate of the same label in the previous frame); such a
    tracklet is linked like one with a known velocity.
    """
    cen = np.asarray(cen, np.float64)
    ok = np.asarray(ok, bool)
    t_n, b_n = ok.shape
    tid = np.full((t_n, b_n), -1, np.int64)
    if t_n == 0:
        return tid
    idx_of = [np.nonzero(row)[0] for row in ok]  # candidates per frame
    hint_ok = None if hint_vel is None else np.isfinite(hint_vel[..., 0])
    prev_idx = idx_of[0]
    tid[0, prev_idx] = np.arange(len(prev_idx))
    nxt = len(prev_idx)
    vel = np.zeros((b_n, 2))  # per slot of the previous frame: velocity of its tracklet, px/s
    has_v = np.zeros(b_n, bool)
    body_v = np.zeros(2)  # the subject's image velocity: median of the linked tracklets', px/s
    c = cen[0, prev_idx]  # the previous frame's candidates' positions
    for t in range(1, t_n):
        cur_idx = idx_of[t]
        new_vel = np.zeros((b_n, 2))
        new_has = np.zeros(b_n, bool)
        if hint_vel is not None and hint_ok is not None:  # tracklets of one sample with a velocity guess
            hint = hint_ok[t - 1] & ~has_v
            if hint.any():  # (vel and has_v are this step's own arrays)
                vel[hint] = hint_vel[t - 1, hint]
                has_v |= hint
        dt = float(time_s[t] - time_s[t - 1])
        linked = np.zeros(len(cur_idx), bool)
        p, c = c, cen[t, cur_idx]
        if len(prev_idx) and len(cur_idx) and 0 < dt <= max_dt_s:
            hv = has_v[prev_idx]
            all_v = bool(hv.all())
            q = p + (vel[prev_idx] if all_v else np.where(hv[:, None], vel[prev_idx], body_v[None, :])) * dt
            dq = q[:, None, :] - c[None, :, :]
            d = np.hypot(dq[..., 0], dq[..., 1])
            d_still = None
            if not all_v:
                # a tracklet of one sample moves with the subject or stands still (a stance foot)
                dp = p[:, None, :] - c[None, :, :]
                d_still = np.hypot(dp[..., 0], dp[..., 1])
                d = np.where(hv[:, None], d, np.minimum(d, d_still))
            gate = np.where(hv, gate_px, gate_still_px)
            n_p, n_c = d.shape
            rows = np.arange(n_p)
            k = d.argmin(axis=1)
            mutual = d.argmin(axis=0)[k] == rows
            dik = d[rows, k]
            # runners-up: the second smallest of the row and of the column (the best is the pair)
            r2 = np.partition(d, 1, axis=1)[:, 1] if n_c > 1 else np.full(n_p, np.inf)
            c2 = np.partition(d, 1, axis=0)[1][k] if n_p > 1 else np.full(n_p, np.inf)
            lim = ratio * dik + margin_px
            acc = mutual & (dik < gate) & (r2 > lim) & (c2 > lim)
            k_acc = k[acc]
            bi, bk = prev_idx[acc], cur_idx[k_acc]
            tid[t, bk] = tid[t - 1, bi]
            vel_acc = (c[k_acc] - p[acc]) / dt
            new_vel[bk] = vel_acc
            new_has[bk] = True
            linked[k_acc] = True
            if len(k_acc) < 2:  # bootstrap: the subject's motion as the median nearest displacement
                if d_still is None:
                    dp = p[:, None, :] - c[None, :, :]
                    d_still = np.hypot(dp[..., 0], dp[..., 1])
                nn = d_still.argmin(axis=1)
                disp = (c[nn] - p) / dt
                body_v = np.sort(disp, axis=0)[len(disp) // 2]
        n_lk = np.count_nonzero(linked)
        if n_lk >= 2:  # upper median (np.median costs more than the rest of the step); per column, so
            # the linked velocities in any row order
            body_v = np.sort(vel_acc, axis=0)[n_lk // 2]
        fresh = cur_idx[~linked]
        tid[t, fresh] = nxt + np.arange(len(fresh))
        nxt += len(fresh)
        vel, has_v, prev_idx = new_vel, new_has, cur_idx
    return tid


def _label_votes(lab: np.ndarray, tid: np.ndarray, weight: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The votes of the tracklets: (label per candidate (T, B), L = none; candidate has a
    tracklet (T, B); frames per tracklet and label (N, L + 1), the last column unlabelled), or
    None without tracklets. ``weight`` (T, L), if given: a labelled frame counts ``weight[t, j]``
    frames for its label j (an unlabelled frame one)."""
    t_n, l_n = lab.shape
    n_tr = int(tid.max()) + 1 if tid.size and tid.max() >= 0 else 0
    if n_tr == 0:
        return None
    cand_lab = np.full((t_n, tid.shape[1]), l_n, np.int64)
    rr, jj = np.nonzero(lab >= 0)
    cand_lab[rr, lab[rr, jj]] = jj
    valid = tid >= 0
    # frames per tracklet and label (np.bincount: np.add.at of ones, cheaper)
    w = None
    if weight is not None:
        w_pad = np.concatenate([np.asarray(weight, np.float64), np.ones((t_n, 1))], axis=1)
        w = np.take_along_axis(w_pad, cand_lab, axis=1)[valid]
    votes = np.bincount(tid[valid] * (l_n + 1) + cand_lab[valid], weights=w, minlength=n_tr * (l_n + 1))
    votes = votes.reshape(n_tr, l_n + 1).astype(np.float64)
    return cand_lab, valid, votes


def vote_labels(lab: np.ndarray, conf: np.ndarray, tid: np.ndarray, score: np.ndarray,
                own_weight: float = 0.5, min_support: float = 0.5, weight: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Labels (T, L) made consistent along tracklets: returns new (lab, conf).

    ``lab`` (T, L) is the candidate index per label (-1 = none) from a per-frame labeller, ``tid``
    (T, B) the tracklet per candidate. Each tracklet's votes are the fractions of its frames given
    each label (or none); in every frame the candidates are assigned to labels by the Hungarian
    method maximising vote fraction + ``own_weight`` x (the frame's own label), and a label is
    kept only when that sum reaches ``min_support`` (a tracklet mostly left unlabelled gives
    none). Confidence: the candidate's detection score times its tracklet's vote fraction.
    ``weight`` (T, L), if given, is what a frame's label counts in its tracklet's votes (default one
    frame each; :func:`_label_votes`).
    """
    l_n = lab.shape[1]
    b_n = tid.shape[1]
    out_lab = np.full_like(lab, -1)
    out_conf = np.zeros_like(conf)
    counted = _label_votes(lab, tid, weight)
    if counted is None:
        return out_lab, out_conf
    cand_lab, valid, votes = counted
    frac = votes[:, :l_n] / votes.sum(axis=1, keepdims=True)
    gain = np.where(valid[..., None], frac[np.maximum(tid, 0)], -1.0)  # (T, B, L)
    tt, bb = np.nonzero(cand_lab < l_n)
    gain[tt, bb, cand_lab[tt, bb]] += own_weight
    best = gain.argmax(axis=2)
    best_gain = np.take_along_axis(gain, best[..., None], axis=2)[..., 0]
    take = valid & (best_gain > -1.0)
    # a frame whose candidates' best labels are all distinct has that as its optimal assignment;
    # only frames with a conflict need the Hungarian method
    key = np.where(take, best, l_n + np.arange(b_n)[None, :])
    srt = np.sort(key, axis=1)
    conflict = (srt[:, 1:] == srt[:, :-1]).any(axis=1)
    rows_t, cols_b = np.nonzero(take & ~conflict[:, None])
    j = best[rows_t, cols_b]
    keep = best_gain[rows_t, cols_b] >= min_support
    out_lab[rows_t[keep], j[keep]] = cols_b[keep]
    out_conf[rows_t[keep], j[keep]] = score[rows_t[keep], cols_b[keep]] * frac[tid[rows_t[keep], cols_b[keep]], j[keep]]
    for t in np.flatnonzero(conflict):
        idx = np.flatnonzero(valid[t])
        g = gain[t, idx]
        rows, cols = linear_sum_assignment(-g)
        ok = g[rows, cols] >= min_support
        out_lab[t, cols[ok]] = idx[rows[ok]]
        out_conf[t, cols[ok]] = score[t, idx[rows[ok]]] * frac[tid[t, idx[rows[ok]]], cols[ok]]
    return out_lab, out_conf


def extend_labels(lab: np.ndarray, cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, gate_px: float = 8.0,
                  ratio: float = 2.0, margin_px: float = 2.0, max_dt_s: float = 0.1, coast: int = 0) -> np.ndarray:
    """Labels (T, L) carried across tracklet breaks in the image, forward then backward in time.

    Where label j is held in frames t-2 and t-1 but in no candidate of frame t, the candidate of
    frame t nearest the label's constant-velocity prediction (px) takes it when it holds no label,
    lies within ``gate_px`` and every other candidate of the frame lies farther than ``ratio`` x
    its distance + ``margin_px`` (the test :func:`link_tracklets` makes, but against the label's
    own track: a tracklet broken where two markers passed each other, or a marker the per-frame
    labeller missed for a few frames, keeps its label). Frames more than ``max_dt_s`` apart are
    not bridged. ``coast`` (subject-model 1.30): a label held in frames t-2-g and t-1-g and in no
    candidate of frames t-g .. t (g = 1 .. ``coast`` frames hidden) is predicted over the gap the same
    way and carried into frame t by the same test (a far knee seen for one frame between two hidden
    ones, restored on the near thigh, stayed unlabelled); 0 = the frames just before only. Returns
    the new labels; the input is not changed.
    """
    out = np.array(lab, np.int64, copy=True)
    cen = np.asarray(cen, np.float64)
    ok = np.asarray(ok, bool)
    for rev in (False, True):
        lb = out[::-1] if rev else out  # a view: the backward pass writes into ``out``
        cc = cen[::-1] if rev else cen
        oo = ok[::-1] if rev else ok
        ts = -np.asarray(time_s, np.float64)[::-1] if rev else np.asarray(time_s, np.float64)
        t_n = lb.shape[0]
        # frames with a label missing after two frames held, on the labels as they come in: a label
        # carried into frame t can only add such frames at t + 1 and t + 2, which are visited too
        has = lb >= 0
        visit = np.zeros(t_n, bool)
        gone = np.ones(has.shape, bool)  # (T, L): the label missing in frames t-g .. t
        for g in range(coast + 1):
            gone[g:] &= ~has[:t_n - g]
            visit[g + 2:] |= (gone[g + 2:] & has[1:t_n - g - 1] & has[:t_n - g - 2]).any(axis=1)
        last_mod = -3 - coast
        for t in range(2, t_n):
            if not visit[t] and t - last_mod > 2 + coast:
                continue
            cand = np.flatnonzero(oo[t])
            if len(cand) == 0:
                continue
            held = (cand[:, None] == lb[t][None, :]).any(axis=1)  # np.isin, cheaper on a few candidates
            missing = lb[t] < 0
            for g in range(min(coast, t - 2) + 1):  # frames hidden before t
                f1, f0 = t - 1 - g, t - 2 - g
                miss = np.flatnonzero(missing & (lb[f1] >= 0) & (lb[f0] >= 0))
                missing &= lb[f1] < 0  # the next gap: hidden in frame f1 too
                if len(miss) == 0:
                    continue
                dt1, dt0 = ts[t] - ts[f1], ts[f1] - ts[f0]
                if not (0 < dt1 <= max_dt_s * (g + 1) and 0 < dt0 <= max_dt_s):
                    continue
                for j in miss:
                    p1, p0 = cc[f1, lb[f1, j]], cc[f0, lb[f0, j]]
                    q = p1 + (p1 - p0) * (dt1 / dt0)
                    d = np.hypot(cc[t, cand, 0] - q[0], cc[t, cand, 1] - q[1])
                    i = int(np.argmin(d))
                    # the runner-up: the smallest distance but the nearest's
                    runner_up = np.partition(d, 1)[1] if len(d) > 1 else np.inf
                    if held[i] or d[i] >= gate_px or runner_up <= ratio * d[i] + margin_px:
                        continue
                    lb[t, j] = cand[i]
                    held[i] = True
                    last_mod = t
    return out


#: the frame's own label's edge where a tracklet's votes tie (``tie_break``): below any difference of two
#: vote shares count / (frames + prior) of trials up to 10^4 frames, summed over a frame's labels
TIE_BREAK = 1e-9


def vote_labels_with_prior(lab: np.ndarray, conf: np.ndarray, tid: np.ndarray, score: np.ndarray,
                           own_weight: float, min_support: float, prior: float,
                           weight: np.ndarray | None = None, tie_break: str = "none") -> tuple[np.ndarray, np.ndarray]:
    """:func:`vote_labels` with the evidence of a tracklet's length (subject-model step 4b):
    labels (T, L), confidences.

    Each tracklet's vote fraction for a label is its share of the tracklet's frames (plus
    ``own_weight`` for the frame's own label), and a label is an option of a candidate only when
    that reaches ``min_support``. The frame's candidates are assigned to labels by the Hungarian
    method on the *shrunk* fractions count / (frames + ``prior``): where two candidates claim one
    label (thighs or knees crossing), the longer tracklet wins (a one-frame tracklet's 1/1 no
    longer beats a four-frame tracklet's 3/4). Confidence: detection score x vote fraction.
    ``weight`` (T, L): what a frame's label counts (as in :func:`vote_labels`; the pseudo-count
    ``prior`` is then in the same units). ``tie_break``: ``"none"``: with ``own_weight`` 0 a tie goes
    to the lower label index (``argmax``, and the first assignment the Hungarian method meets): the
    near side's labels come first (R, then L, as in ``LABELS``); a two-frame tracklet that jumped
    between two markers of a foot (one label in each frame) could give its second candidate the
    first one's label. ``"any"`` (subject-model 1.24): the frame's own label gains :data:`TIE_BREAK`
    in the assignment (not in the support), so it wins every tie. ``"same-side"`` (1.25): it gains
    it where it ties for its candidate's best share and no label of the other side ties too, so
    between the sides the near side's label keeps winning (:func:`own_label_wins_ties`; at a
    hemiparetic foot's toe off the far toe's per-frame label on the near heel had won the tie).
    """
    l_n = lab.shape[1]
    b_n = tid.shape[1]
    out_lab = np.full_like(lab, -1)
    out_conf = np.zeros_like(conf)
    counted = _label_votes(lab, tid, weight)
    if counted is None:
        return out_lab, out_conf
    cand_lab, valid, votes = counted
    n_fr = votes.sum(axis=1, keepdims=True)
    frac = votes[:, :l_n] / n_fr
    support = np.where(valid[..., None], frac[np.maximum(tid, 0)], -1.0)  # (T, B, L)
    gain = np.where(valid[..., None], (votes[:, :l_n] / (n_fr + prior))[np.maximum(tid, 0)], -1.0)
    tt, bb = np.nonzero(cand_lab < l_n)
    support[tt, bb, cand_lab[tt, bb]] += own_weight
    gain[tt, bb, cand_lab[tt, bb]] += own_weight
    if tie_break == "any":
        gain[tt, bb, cand_lab[tt, bb]] += TIE_BREAK
    elif tie_break == "same-side":
        own_label_wins_ties(gain, tt, bb, cand_lab[tt, bb])
    gain = np.where(support >= min_support, gain, -np.inf)  # labels a candidate may take
    best = gain.argmax(axis=2)
    has = np.isfinite(np.take_along_axis(gain, best[..., None], axis=2)[..., 0])
    # frames whose candidates' best labels are distinct take them; the others need the Hungarian method
    key = np.where(has, best, l_n + np.arange(b_n)[None, :])
    srt = np.sort(key, axis=1)
    conflict = (srt[:, 1:] == srt[:, :-1]).any(axis=1)
    rows_t, cols_b = np.nonzero(has & ~conflict[:, None])
    j = best[rows_t, cols_b]
    out_lab[rows_t, j] = cols_b
    out_conf[rows_t, j] = score[rows_t, cols_b] * frac[tid[rows_t, cols_b], j]
    for t in np.flatnonzero(conflict):
        idx = np.flatnonzero(has[t])
        g = gain[t, idx]
        rows, cols = linear_sum_assignment(-np.where(np.isfinite(g), g, -1e3))
        ok = np.isfinite(g[rows, cols])
        out_lab[t, cols[ok]] = idx[rows[ok]]
        out_conf[t, cols[ok]] = score[t, idx[rows[ok]]] * frac[tid[t, idx[rows[ok]]], cols[ok]]
    return out_lab, out_conf


def own_label_wins_ties(gain: np.ndarray, tt: np.ndarray, bb: np.ndarray, own: np.ndarray) -> None:
    """Add :data:`TIE_BREAK` to the gain (T, B, L) of each candidate (``tt``, ``bb``) for its frame's
    own label ``own`` where that label ties for the candidate's best gain and no label of the other
    side ties with it (labels 0 .. L/2 - 1 are the near side's, then the far side's, as in ``LABELS``).
    In place: ``gain`` is the caller's own array."""
    if len(tt) == 0:
        return
    g = gain[tt, bb]
    top = g.max(axis=1)
    half = g.shape[1] // 2
    other = (np.arange(g.shape[1])[None, :] >= half) != (own >= half)[:, None]
    other_top = np.where(other, g, -np.inf).max(axis=1)
    win = (g[np.arange(len(own)), own] >= top) & (other_top < top)
    gain[tt[win], bb[win], own[win]] += TIE_BREAK


_FORBIDDEN = 1e9  # an assignment cost no solution takes (none_cost, 1e3, is a label's worst)


def backtrack_labels(lab: np.ndarray, cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, start: int,
                     hint: np.ndarray | None = None, gate_px: float = 8.0, gate_still_px: float = 3.5,
                     gate_rel: float = 0.3, sigma_px: float = 2.0, change_cost: float = 1.0,
                     hint_cost: float = 1.0, max_coast: int = 2, max_dt_s: float = 0.1,
                     keep: np.ndarray | None = None, keep_margin: float = 1.0,
                     skip_widened: bool = True, hint_fallback: bool = False,
                     image_wh: tuple[int, int] | None = None, release_gate_factor: float = 1.5,
                     release_gone: bool = False) -> np.ndarray:
    """Labels (T, L) of the frames before ``start`` re-assigned by tracking the labels of frame
    ``start`` back in time in the image; returns the new labels (the input is not changed).

    The first frames of a trial (the subject entering the image) give the per-frame labeller the
    least to go on (a foot half in view, the knees overlapping) and the tracklets nothing to link
    (one-frame tracks): their labels are the least reliable of the trial, while the first frames
    labelled well are reliable. Going from ``start`` - 1 down to frame 0, every label is predicted
    in the image from its two latest samples in the frames after (constant velocity, px/s; a label
    with one sample: standing still or moving with the median label velocity, whichever is
    nearer, within ``gate_still_px``), for up to ``max_coast`` frames without a sample. The frame's
    candidates are assigned to the predicted labels by the Hungarian method on the cost
    distance / ``sigma_px`` + ``change_cost`` x (not the label the candidate holds) +
    ``hint_cost`` x (not its label in ``hint`` (T, L), e.g. the per-frame labels before voting),
    gated by ``gate_px`` + ``gate_rel`` x the predicted displacement; a label may stay
    unassigned at the cost of the gate (hidden in this frame): with ``skip_widened`` the widened
    gate, else ``gate_px`` (``gate_still_px`` without a velocity) whatever the label's speed (the
    widening admits a fast label's less certain prediction; charging it for leaving the label
    unassigned made a fast label, e.g. a swing toe coasting over a frame where it is hidden, win a
    stance marker's candidate from the label that marker holds). Labels not assigned that way keep
    their candidate when it is still free (a marker that first appears in this frame). ``keep``
    (T, L) bool: labels whose candidate in ``lab`` rests on more than the prediction (e.g. a long
    image tracklet the vote labelled); the frame's assignment moves such a label (or another label
    onto its candidate) only where that costs less by more than ``keep_margin`` than the best
    assignment with the kept labels (with a prediction) left on their candidates. ``hint_fallback``
    (subject-model 1.22): a label without a prediction in the frame whose candidate in ``lab`` the
    assignment gave another label takes its candidate in ``hint`` where that is free, before the
    other labels keep theirs (the vote had moved it off that candidate onto another marker's tracklet).
    ``image_wh`` (width, height px; subject-model 1.26, the exit): a label whose velocity prediction
    lies outside the image does not keep a candidate beyond its gate, and a candidate so released goes
    to the nearest label with a velocity prediction left unassigned within ``release_gate_factor`` x
    its gate (the near knee tracked out of the image at the exit kept the far knee, alone in view,
    which the per-frame labeller had called the near one; the far knee, accelerating into its swing,
    lay just beyond its own gate). ``release_gone`` (subject-model 1.32, with ``image_wh``): a label so
    tracked out of the image and left unassigned is gone until the assignment gives it a candidate
    again; while it has no prediction (coasted out) it does not keep a candidate either (the near knee
    tracked out of the image at the s09 render's exit, no longer predicted two frames later, kept the
    far knee that the per-frame labeller called the near one).
    """
    out = np.array(lab, np.int64, copy=True)
    cen = np.asarray(cen, np.float64)
    t_n, l_n = out.shape
    start = int(min(start, t_n - 1))
    if start <= 0:
        return out
    ts = np.asarray(time_s, np.float64)
    # per label: the two latest samples (frame index, px) in the frames after the one at hand
    last_t = np.full(l_n, -1)
    last_p = np.full((l_n, 2), np.nan)
    prev_t = np.full(l_n, -1)
    prev_p = np.full((l_n, 2), np.nan)

    def push(t: int) -> None:
        has = out[t] >= 0
        prev_t[has], prev_p[has] = last_t[has], last_p[has]
        last_t[has] = t
        last_p[has] = cen[t, out[t, has]]

    if start + 1 < t_n:  # the frame after the anchor gives the labels their velocity
        push(start + 1)
    push(start)
    none_cost = 1e3
    gone = np.zeros(l_n, bool)  # with image_wh: labels tracked out of the image, not seen since
    for t in range(start - 1, -1, -1):
        cand = np.flatnonzero(ok[t])
        cur = out[t].copy()
        alive = (last_t >= 0) & (last_t - t <= max_coast) & (ts[np.maximum(last_t, 0)] - ts[t] <= max_dt_s * max_coast)
        js = np.flatnonzero(alive)
        if len(cand) == 0 or len(js) == 0:
            if release_gone and image_wh is not None:
                out[t, gone & (out[t] >= 0)] = -1  # a gone label keeps no candidate (1.33: also with none alive)
            push(t)
            continue
        dt = ts[last_t[js]] - ts[t]  # > 0: back in time
        has_v = prev_t[js] >= 0
        span = np.where(has_v, ts[np.maximum(prev_t[js], 0)] - ts[last_t[js]], 1.0)
        vel = np.where(has_v[:, None], (last_p[js] - prev_p[js]) / np.where(span > 0, span, 1.0)[:, None], 0.0)
        q = last_p[js] + vel * dt[:, None]
        c = cen[t, cand]
        d = np.hypot(q[:, None, 0] - c[None, :, 0], q[:, None, 1] - c[None, :, 1])
        if (~has_v).any():
            body_v = np.median(vel[has_v], axis=0) if has_v.any() else np.zeros(2)
            q_b = last_p[js] + body_v * dt[:, None]
            d_b = np.hypot(q_b[:, None, 0] - c[None, :, 0], q_b[:, None, 1] - c[None, :, 1])
            d_s = np.hypot(last_p[js, None, 0] - c[None, :, 0], last_p[js, None, 1] - c[None, :, 1])
            d = np.where(has_v[:, None], d, np.minimum(d_b, d_s))
        step = np.hypot(*(vel * dt[:, None]).T)
        gate = np.where(has_v, gate_px + gate_rel * step, gate_still_px)
        cost = d / sigma_px + change_cost * (cur[js][:, None] != cand[None, :])
        if hint is not None:
            cost += hint_cost * (hint[t, js][:, None] != cand[None, :])
        cost = np.where(d <= gate[:, None], cost, none_cost)
        # "unassigned" columns, one per label, at the cost of its gate
        skip = np.full((len(js), len(js)), none_cost)
        skip_gate = gate if skip_widened else np.where(has_v, gate_px, gate_still_px)
        np.fill_diagonal(skip, skip_gate / sigma_px + change_cost)
        full = np.concatenate([cost, skip], axis=1)
        rows, cols = linear_sum_assignment(full)
        pin = np.zeros(len(js), bool) if keep is None else keep[t, js] & np.isin(cur[js], cand)
        if pin.any():
            # the kept labels' rows hold only their candidate's column, no other row holds it
            pinned = full.copy()
            r_pin = np.flatnonzero(pin)
            c_pin = np.searchsorted(cand, cur[js[r_pin]])
            pinned[:, c_pin] = _FORBIDDEN
            pinned[r_pin] = _FORBIDDEN
            pinned[r_pin, c_pin] = full[r_pin, c_pin]
            rows_p, cols_p = linear_sum_assignment(pinned)
            if pinned[rows_p, cols_p].sum() <= full[rows, cols].sum() + keep_margin:
                rows, cols = rows_p, cols_p
        new = np.full(l_n, -1)
        for r, k in zip(rows, cols, strict=True):
            if k < len(cand) and cost[r, k] < none_cost:
                new[js[r]] = cand[k]
        taken = set(new[new >= 0].tolist())
        if hint_fallback and hint is not None:
            # a label whose voted candidate the tracking gave another label: the vote moved it there
            # from the per-frame labeller's candidate, for a reason now gone; that candidate comes first
            for j in np.flatnonzero((new < 0) & ~alive & ~gone):  # 1.33: not a label gone out of the image
                b = int(hint[t, j])
                if cur[j] >= 0 and cur[j] in taken and b >= 0 and ok[t, b] and b not in taken:
                    new[j] = b
                    taken.add(b)
        released: list[int] = []
        out_img = np.zeros(len(js), bool)
        if image_wh is not None:
            # a label tracked out of the image is not on a candidate inside it
            out_img = has_v & ((q[:, 0] < 0) | (q[:, 0] > image_wh[0] - 1) | (q[:, 1] < 0) | (q[:, 1] > image_wh[1] - 1))
            col = {int(b): k for k, b in enumerate(cand)}
            for r in np.flatnonzero(out_img & (new[js] < 0) & (cur[js] >= 0)):
                b = int(cur[js[r]])
                if b in col and d[r, col[b]] > gate[r]:  # a candidate at the border within the gate may be it
                    released.append(b)
                    cur[js[r]] = -1
            if release_gone:
                gone[js[out_img & (new[js] < 0)]] = True
                gone[new >= 0] = False  # assigned by the tracking: seen again
                # a label that left the image and has no prediction any more does not reappear inside it
                predicted = np.zeros(l_n, bool)
                predicted[js[has_v]] = True
                for j in np.flatnonzero(gone & (new < 0) & (cur >= 0) & ~predicted):
                    released.append(int(cur[j]))
                    cur[j] = -1
        for j in np.flatnonzero(new < 0):
            if cur[j] >= 0 and cur[j] not in taken:
                new[j] = cur[j]
                taken.add(int(cur[j]))
        free = np.array([k for k, b in enumerate(cand) if int(b) in released and int(b) not in taken], np.int64)
        # not back to a label tracked out of the image (1.33: within release_gate_factor x its gate it took back
        # the candidate just released)
        rows_w = np.flatnonzero(has_v & (new[js] < 0) & ~out_img)
        if free.size and rows_w.size:
            wide = d[np.ix_(rows_w, free)] <= release_gate_factor * gate[rows_w, None]
            sub = np.where(wide, d[np.ix_(rows_w, free)], none_cost)
            for r, k in zip(*linear_sum_assignment(sub), strict=True):
                if sub[r, k] < none_cost:
                    new[js[rows_w[r]]] = cand[free[k]]
                    gone[js[rows_w[r]]] = False
        out[t] = new
        push(t)
    return out
