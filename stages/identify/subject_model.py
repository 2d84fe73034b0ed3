"""Identify stage of the method: depth restoration and subject-model labelling (paper, Section II-C).

Steps (each a plain numpy function below):

1. **Static reflectors**: candidates that stay on the same pixel (within ``static_tol_px``) for
   longer than ``static_max_s`` in total are scene objects, not markers (a walking subject's
   markers rest at most for one stance phase); they are dropped.
2. **Depth restoration** (:mod:`kinegait.stages.common.depth_restore`): histogram clustering of
   the valid depth in the marker region grown by delta = 3, with the marker-dependent rules
   T0 = Min(D) (knee, ankle, heel, toe, shoulder) and T1 = Max(D1), T0 = T1 - W (hip, femur);
   alternatives ``ring-median`` and ``sphere-centre`` (Config ``depth_method``). Version 1.4
   (ours, :func:`~kinegait.stages.common.depth_restore.floor_mask`): the pixels less than
   ``floor_margin_m`` above the scene's floor
   plane are left out of the windows (seen from above, the floor just below a foot marker is
   nearer than the foot: the near rule took it for a toe's surface), unless fewer than
   ``floor_min_pixels`` would remain.
2b. **Floating markers** (ours, version 1.1): a candidate whose restored depths all lie outside
   the walkway ROI (a wand marker off the limb's silhouette sees only background in its window)
   takes the nearest surface of a window ``float_window_px`` wider (its limb), instead of being
   dropped. Version 1.21 (``float_retry_px``): where that surface (the window's 10th percentile)
   still lies outside the ROI, the limb's edge filled less than a tenth of the window (a wand
   marker farther off its limb: one frame of the s00 render's thigh wand, the thigh 11 px from the
   marker's centre in a window of half size 14), and a window ``float_retry_px`` wider again is
   tried; only candidates that were dropped can change.
2c. **Thin surfaces** (ours, version 1.1): where the near cluster lies more than
   ``near_fallback_mm`` behind the nearest surface of the window (a heel or toe marker at the
   silhouette, whose surface holds too little of the window to form a cluster), the nearest
   surface (10th percentile) is the near-rule depth.
2d. **Far-side planes** (ours; applied to the final positions, after labelling): a far-leg marker
   restored on the near leg where the legs cross goes back along its ray onto its own lateral plane
   (version 1.8, :mod:`~kinegait.stages.common.side_planes`). Version 1.27
   (``far_shoulder_separation_m``, :func:`~kinegait.stages.common.side_planes.snap_far_shoulder`):
   the far shoulder, seen past the trunk, has the trunk in front of it in its window in every frame
   and was restored on the trunk's surface, 0.19-0.29 m too near in every frame of every render with
   it in view, so its own plane is the trunk's; it goes onto the near shoulder's plane plus the
   acromion markers' left-right separation (a trial's ``shoulder_separation_m``, else 0.32 m, the
   median of four real captures' 0.26-0.34 m; the simulator's subjects have 0.38-0.42 m). Its error
   is then that of the separation (the s06 / s26 renders: 0.22 / 0.23 -> 0.02 / 0.07 m).
3. **Subject model**: floor coordinates (s along the walk, w lateral from the camera, h up) from
   the Scene; the walking direction from the candidates' drift; the body's sagittal midplane
   w_mid from the nearest group of upper-body candidates (the camera sees the RIGHT side, nearer)
   plus half the pelvis width (:func:`~kinegait.stages.common.subject_estimate.body_midline`).
   Version 1.29 (``midline_drift``): the labelling's midplane follows the path's lateral drift, one
   per frame (:func:`~kinegait.stages.common.subject_estimate.body_midline_drift`: the near group's
   Theil-Sen line in time, like the foot and far-side planes of versions 1.11 and 1.16); a real walk
   drifted 0.08-0.11 m away from the camera, and at its exit the near hip marker lay on the trial's
   one midplane and was labelled the far hip. The side split for the dimension estimates uses it too.
   Dimensions (marker heights above the floor, foot triangle, D0 = shoulder-hip, D1 = hip-femur,
   D2 = femur-knee) are estimated robustly from the trial itself
   (:mod:`kinegait.stages.common.subject_estimate`: medians over frames where the simple ordering
   is unambiguous); D0, D1, D2 in ``ctx.trial.subject_model`` (m) override
   the estimates. The floor coordinates the labelling sees use the marker rules by height zone
   (``labelling_depth`` "rules": the near rule, and at hip / femur height the far window).
   Version 1.5 (ours, ``thigh_labelling_depth``): at hip / femur height the labelling sees the
   ring median instead of the far window. Where the thighs overlap in the sagittal view the far
   window of the near (right) thigh's femur marker reaches the far thigh behind it (T1 = Max(D1)
   is the far thigh's far edge, ~150 mm behind), and the far thigh's marker, seen past the near
   thigh's silhouette, has the near thigh as its nearest cluster and its own surface just beyond
   ``body_span_mm``: both took the other thigh's depth and the joint labelling swapped or dropped
   the femur labels. Most of the window is the marker's own thigh, so its median is right (40
   simulated trials, detected markers with a depth error over 70 mm, far window / ring median:
   R_FEM 127 / 0 of 4362, L_FEM 626 / 33 of 2572, R_HIP 0 / 0; the arm in front of the hip that
   the far window is for makes the near rule wrong, 301 of 4047, not the median). For the same
   reason the hip and femur *positions* (step 5's far-window rule) take the ring median where the
   far window lies more than ``far_window_max_dev_mm`` from it (version 1.5; the femur markers
   now labelled right in those frames were placed on the other thigh, 150 mm too far). Version
   1.6: the ring median stands in for the far window only where it lies inside the walkway ROI
   (a marker on a thigh wand has mostly background around it: 1.5 put the codamotion trial's
   femur markers 0.6-1 m behind). Version 1.7: without a given height the stature fit lets the thigh
   marker sit anywhere between knee and hip and needs candidates at the knee level
   (:func:`~kinegait.stages.common.subject_estimate.fit_stature`).
4. **Labelling** per frame: the upper group (above the feet) of each side is ordered by height
   and assigned SHO, HIP, FEM, KNE by a gated assignment on the model heights, then validated
   with D0, D1, D2 (confidence halved when a distance is off by more than ``distance_tol``).
   Version 1.17 (ours, ``far_shoulder_plane_m``, :func:`far_plane_heights`): the far-side shoulder
   label pays the height error of the best point of the candidate's ray between its restored depth
   and the far shoulder's lateral plane. A far shoulder seen past the trunk (the subject entering
   the view) has the trunk in front of it in its depth window: the near rule put it 0.2-0.3 m too
   near, on the near side of the midline and 3-5 cm low, and the capped lateral term plus that
   height error cost more than leaving it unlabelled (80 simulated trials: 227 of its 1134
   detected frames; where the vote then kept none of a run's labels, as in one seed-17 cohort
   trial, 9 of its 14 frames stayed unlabelled).
   The (up to) 6 lowest markers below ``foot_max_m`` (``foot_knee_frac`` of the way from the foot
   markers to the knee; version 1.0: half way, which cut off a swing heel) are the feet: *all*
   groupings into a right and a left foot triangle and all label orders are tested against the
   foot triangle model (pairwise distances ankle-heel, ankle-toe, heel-toe, heel behind toe,
   model heights), and the left foot is placed by its lateral position relative to the right
   knee / foot (must be farther; version 1.2: its lateral markers beyond the knee + 0.05 m,
   ``foot_midline_offset_m``; 1.1: 0.10 m). Version 1.3: a toe label behind its foot's ankle
   costs ``toe_behind_cost`` (a heel left with the ankle when the toe is out of view was the toe).
   Version 1.10 (``foot_label_planes``): the feet are then labelled again, the triangle terms
   (heights, distances, order, shank) of each hypothesis computed on the candidate's ray cut with
   the lateral plane of the label it would get (:func:`foot_label_planes`: medians of the first
   labelling): near the image edge the rays are oblique, and a far-foot marker restored on the near
   foot's surface looked centimetres behind its own foot. Version 1.11: the planes follow the path's
   lateral drift (a robust line in time, ``foot_plane_drift``; a real walk drifted 0.12 m across the
   walkway, and its feet moved onto the trial-median plane misfitted the triangle), and a heel label
   whose foot has no ankle label pays its knee-heel distance misfit where the knee is known
   (``heel_knee_cost``), as the ankle label pays the shank's: calling a present ankle the heel, with
   the ankle label left empty, escaped the shank term when the heel was out of view.
   Version 1.31 (``border_foot_cost``, :func:`border_foot_zones`): a foot crossing the image's side
   edge shows its front first (entering) and its back last (leaving); within one foot length of the
   edge the subject comes from a heel label whose foot has no toe label costs ``border_foot_cost``
   (its toe would lie in view), and within one foot length of the edge it walks to a toe label whose
   foot has no heel label (a lone far toe at the entry was labelled heel by the far-foot visibility
   prior for 12 frames, and the vote then kept that label over its whole stance).
4b. **Temporal consistency** (ours; the per-frame labelling makes isolated one-frame mistakes):
   candidates are linked into image tracklets only where the link is unambiguous
   (:mod:`kinegait.stages.common.tracklets`; velocity guesses from the frame's labels), and every
   candidate takes the label most of its tracklet's frames were given (per-frame Hungarian
   assignment keeps labels distinct). Config ``tracklet_voting``. Version 1.1: the majority
   decides (``tracklet_own_weight`` 0), a label needs ``tracklet_min_support`` = 30 % of the
   tracklet's frames, and where two candidates claim one label the longer tracklet wins
   (``tracklets.vote_labels_with_prior``, ``tracklet_vote_prior``); the voted labels are voted again
   alternately on tracklets linked backward and forward in time (``tracklet_passes``: the subject
   entering the image has no velocity history forward); version 1.24 (``tracklet_vote_tie_break``): where
   the vote shares tie, the frame's own label decides; since 1.25 only where no label of the other side
   ties too (between the sides the near side's label wins, as before 1.24). Version 1.2: after the vote, foot
   candidates left unlabelled take their frame's free foot labels (:func:`fill_unlabelled_feet`,
   ``fill_feet``) and a label missing in a frame is carried across an image tracklet break
   (:func:`kinegait.stages.common.tracklets.extend_labels`, ``extend_labels``); since version 1.30 also
   across a gap of up to ``extend_coast_frames`` frames where the label was hidden (predicted from its
   two frames before the gap: a far knee seen for one frame between hidden ones, restored on the near
   thigh's surface, was left unlabelled by the per-frame labeller). Version 1.18: a foot
   label's vote counts 1 + ``tracklet_foot_evidence`` x the other labels of its foot in that frame
   (:func:`~kinegait.stages.common.label_repair.foot_vote_weights`, on tracklets of at least
   ``tracklet_foot_evidence_frames`` frames): a foot marker seen alone is labelled by the priors
   (the far foot's visibility prior calls a lone far-foot marker the heel), one seen with its foot's
   other markers by the foot triangle, and a far toe's stance tracklet labelled heel alone in 8 frames
   and toe with its triangle in 8 kept the heel, and lent the toe label to the heel when it appeared.
4c. **Entry back-tracking** (ours, version 1.3): the frames before the first well-labelled frames
   (:func:`~kinegait.stages.common.label_repair.entry_anchor`: the first ``entry_anchor_frames``
   consecutive frames that each hold the
   trial's median number of labels) are the subject entering the image: half a foot in view, the
   knees overlapping, one-frame tracklets the vote cannot correct (it even spreads a label over a
   tracklet that jumped between two markers passing each other). Their labels are re-assigned by
   tracking the anchor's labels back in time in the image
   (:func:`kinegait.stages.common.tracklets.backtrack_labels`: constant-velocity prediction from
   the two frames after, Hungarian assignment on distance / ``entry_sigma_px`` plus
   ``entry_change_cost`` for leaving the voted label and ``entry_hint_cost`` for leaving the
   per-frame label). Config ``entry_backtrack`` (False = version 1.2). The exit (the subject
   leaving the image, after the last such run) likewise, its labels tracked forward
   (``exit_track``). Version 1.26 (``exit_release_outside``): at the exit, a label whose track is
   predicted outside the image does not keep a candidate beyond its gate, and a candidate so released
   goes to the nearest unassigned predicted label within ``exit_release_gate_factor`` x its gate (the
   near knee leaving the image kept the far knee, alone in view, which the per-frame labeller called
   the near one; the far knee, accelerating into its swing, lay 0.2 px beyond its own gate). Version
   1.32 (``exit_release_gone``): such a label stays gone until the tracking assigns it again, and once
   it has no prediction either (coasted out) it keeps no candidate (the near knee, two frames after it
   left, kept the far knee the per-frame labeller called the near one). Version 1.14
   (:func:`~kinegait.stages.common.label_repair.entry_tracklet_labels`): a label the vote gave an image
   tracklet (linked forward or backward) of at least ``entry_keep_frames`` frames that reaches the
   anchor and holds that label throughout rests on many frames, the back-tracking's prediction on
   two, carried over the frames where a marker was hidden (a knee behind the other knee, its
   prediction 3-5 px off) and the per-frame hint may be wrong; the frame's assignment moves such a
   label only where that costs more than ``entry_keep_margin`` less than the assignment that leaves
   it (default 1, the hint's cost: a wrong hint alone cannot move it). 20 simulated trials (seed 3,
   simulator 4): 49 -> 44 labelling errors (the entry knee swaps of 2 trials and a knee taken at a
   third trial's entry), no trial worse, the same for 2-8 frames and margins 0.75-2.5 (a margin of
   3 let a hidden knee's tracklet take the other knee); the 4 benchmark trials unchanged.
   ``entry_keep_frames`` 0 = version 1.13. Version 1.22 (``entry_hint_fallback``): a label without
   a prediction in the frame (no samples in the frames after it) whose voted candidate the
   back-tracking gave another label takes the candidate the per-frame labeller gave it, where that is
   free, before the labels left unassigned keep their candidates: the vote had moved it onto a longer
   tracklet, which the back-tracking found to be another marker, and the free-foot fill had given its
   own candidate another label (the s00 render's entry frame: a far heel seen once at the image edge
   labelled right per frame, its label voted onto the far toe's tracklet, the heel then filled in as the
   ankle).
4d. **Reappearing markers** (ours, version 1.12; step 4b's linking): the linker links frame to
   frame, so where a marker is hidden for a frame or two (the far femur behind the near thigh, the
   thighs crossing) and another marker's tracklet passes its place, that tracklet takes the marker
   when it reappears and the vote gives it the other marker's label (or the other marker's frames
   its label). Such links are cut in both linking directions
   (:func:`~kinegait.stages.common.label_repair.reappear_cuts`): the
   candidate lies at the constant-velocity prediction of a tracklet that ended up to
   ``tracklet_reappear_frames`` frames before, the per-frame labeller gave it that tracklet's label,
   and the label the candidate's own tracklet (two frames or more) had the frame before is in no
   candidate of the frame (20 simulated trials, simulator 4: 65 -> 54 labelling errors, femur labels
   on the other femur 9 -> 3). Version 1.28 (``tracklet_reappear_label``): the vanished tracklet's
   label is the per-frame label most of its frames carry, not its last frame's (a one-frame mistake
   there, the far femur called the near femur just before it was hidden, cut the reappearing near
   femur's own tracklet; a toe called the ankle left uncut the tracklet that took the toe back).
4e. **Markers passing each other** (ours, version 1.13,
   :func:`~kinegait.stages.common.label_repair.short_track_check`): where two markers
   pass within a few pixels (a swing heel over the other foot's stance toe) the linker refuses the
   ambiguous links, each candidate of that frame is a tracklet of one frame, and the vote keeps the
   per-frame labeller's labels there, which may be swapped. From the entry anchor to the exit's
   (step 4c's frames are left alone), the labels held by one-frame tracklets (or missing) and the
   free one-frame candidates of a frame are assigned by the Hungarian method on the distance from
   each label's constant-velocity prediction out of its two frames before or its two frames after
   (the nearer; a marker hidden on one side has the other), divided by 1 + ``short_track_rel`` x the
   predicted step (a fast marker's prediction is the less certain) and gated by
   ``short_track_gate_px``; the frame takes the new labels where their summed distance drops by more
   than ``short_track_margin_px``. Config ``short_track_check`` (False = version 1.12). 20 simulated
   trials (seed 3, simulator 4): 54 -> 49 labelling errors, the heel / toe swaps of passing feet
   4 -> 0; the 4 benchmark trials unchanged. Version 1.20 (``short_track_backward``): the frames are
   visited forward and then again backward in time; forward, a frame's prediction from the two frames
   after sees their labels before they are repaired, so a far knee hidden for a frame and then seen for
   two frames beside the near femur marker got its label back only in the second (the s00 render: 5 ->
   3 labelling errors; the 80 development trials' counts unchanged).
5. **Gaps and relabelling**: per label, the next position is predicted by a cubic Bezier curve
   (four control points, least-squares fitted to the last ``bezier_history`` samples and
   evaluated one frame ahead; our reading of the paper's "4th cubic Bezier curve"); labels
   whose position jumps more than ``jump_gate_m`` from the prediction are re-assigned among the
   free candidates by the Hungarian method, and left as gaps when nothing fits. Version 1.1:
   labels on an image tracklet of at least ``relabel_protect_frames`` frames that carries them in
   most frames never jump (the 3-D track of a far-side or silhouette marker is noisy; the image
   track is not). Version 1.23 (``relabel_image_gate_px``, :func:`on_image_track`): nor does a label
   whose candidate lies at its constant-velocity image prediction (within the gate, and no other
   label's prediction as near that candidate). Where the feet touch or pass, their image tracklets
   break (so 1.1 does not protect them) and a foot marker restored on the other foot's surface
   jumps in 3-D: step 5 moved correct labels onto the neighbouring marker or dropped them.
"""

from __future__ import annotations

import itertools
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from kinegait.stages.common.blobs import scene_roi_params
from kinegait.stages.common.camera import pixel_rays
from kinegait.stages.common.depth_restore import along_ray, floor_mask, restore_depths, wide_nearest_depth
from kinegait.stages.common.label_repair import (
    backtrack_entry,
    entry_anchor,
    label_image_prediction,
    short_track_check,
    tracklet_steady,
    tracklet_vote,
)
from kinegait.stages.common.side_planes import far_side, snap_far_shoulder, snap_to_side_plane, theil_sen_slope
from kinegait.stages.common.subject_estimate import (
    UPPER,
    body_midline,
    body_midline_drift,
    estimate_heights,
    estimate_model,
    heel_knee_distance,
)
from kinegait.stages.common.tracklets import extend_labels
from kinegait.stages.common.walkway import roi_contains, to_floor_coords
from pydantic import Field, field_validator, model_validator
from scipy.optimize import linear_sum_assignment

from kinegait.artifacts import Artifact, Blobs, Frames, Markers, Scene
from kinegait.stage import IdentifyStage, StageConfig, StageContext

__all__ = [
    "LABELS",
    "SubjectModel",
    "bezier_predict",
    "border_foot_zones",
    "far_plane_heights",
    "label_feet",
    "label_feet_batch",
    "label_frames",
    "label_upper",
    "label_upper_joint",
    "label_upper_joint_batch",
    "on_image_track",
    "relabel_with_bezier",
    "static_candidates",
]

LABELS: list[str] = ["R_SHO", "R_HIP", "R_FEM", "R_KNE", "R_ANK", "R_HEE", "R_TOE",
                     "L_SHO", "L_HIP", "L_FEM", "L_KNE", "L_ANK", "L_HEE", "L_TOE"]
FAR_RULE = {1, 2, 8, 9}  # hip and femur: T1 = Max(D1), T0 = T1 - W
FOOT_COLUMNS = [4, 5, 6, 11, 12, 13]  # R_ANK, R_HEE, R_TOE, L_ANK, L_HEE, L_TOE
#: joint upper-body labels (label_upper_joint_batch: 0-3 right, 4-7 left) whose height is judged up to the far
#: side's shoulder plane (version 1.17): the far shoulder, seen past the trunk in front of it (the far hip is
#: labelled on the ring median, and no development trial had it detected)
FAR_SHOULDER = [4]
_LATERAL = np.array([1.0, 0.0, 1.0, 1.0, 0.0, 1.0])  # foot labels on the foot's lateral side: ankle, toe


# ------------------------------------------------------------------------------------------------
# 1. static reflectors

def static_candidates(cen: np.ndarray, ok: np.ndarray, max_frames: int, tol_px: float = 1.0) -> np.ndarray:
    """True for candidates (T, B) whose pixel is occupied in more than ``max_frames`` frames (within tol)."""
    if not ok.any():
        return np.zeros_like(ok)
    iu = np.rint(cen[..., 0][ok]).astype(np.int64)
    iv = np.rint(cen[..., 1][ok]).astype(np.int64)
    r = max(1, int(np.ceil(tol_px)))
    u0, v0 = iu.min() - r, iv.min() - r
    grid = np.zeros((iv.max() - v0 + r + 1, iu.max() - u0 + r + 1), np.int32)
    # count each frame once per pixel
    fr = np.nonzero(ok)[0]
    # the distinct (frame, pixel) pairs, by one integer key (np.unique over rows costs several times more)
    pix = (iv - v0) * grid.shape[1] + (iu - u0)
    keys = np.unique(fr * grid.size + pix)
    grid += np.bincount(keys % grid.size, minlength=grid.size).reshape(grid.shape).astype(grid.dtype)
    # box sum over the tolerance neighbourhood
    pad = np.pad(grid, r)
    acc = np.zeros_like(grid)
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            acc += pad[r + dv:r + dv + grid.shape[0], r + du:r + du + grid.shape[1]]
    out = np.zeros_like(ok)
    out[ok] = acc[iv - v0, iu - u0] > max_frames
    return out


# ------------------------------------------------------------------------------------------------
# 4. labelling

def label_upper(h: np.ndarray, heights: dict[int, float], gate_m: float) -> list[int]:
    """Assign candidates (heights h (k,)) of one side to SHO, HIP, FEM, KNE: label per candidate (-1 = none)."""
    k = len(h)
    if k == 0:
        return []
    exp = np.array([heights[j] for j in UPPER])
    cost = np.abs(h[:, None] - exp[None, :])
    big = np.concatenate([cost, np.full((k, k), gate_m)], axis=1)  # "none" columns
    rows, cols = linear_sum_assignment(big)
    out = [-1] * k
    for r, c in zip(rows, cols, strict=True):
        if c < len(UPPER):
            out[r] = UPPER[c]
    return out


def _sum_columns(terms: list[np.ndarray]) -> np.ndarray:
    """``np.stack(terms, axis=-1).sum(axis=-1)`` bit for bit, without the (F, M, k) temporary and
    numpy's slow reduction over a short last axis: numpy adds fewer than 8 elements in order (its
    pairwise summation starts at 8 elements), so fewer than 8 terms are added one after the other."""
    if len(terms) >= 8:
        return np.stack(terms, axis=-1).sum(axis=-1)
    out = terms[0]
    for term in terms[1:]:
        out = out + term
    return out


@lru_cache(maxsize=1024)
def _injective_combos(options: tuple[tuple[int, ...], ...]) -> dict[str, np.ndarray]:
    """All label combinations (M, k) picking one option per candidate, no label twice (-1 = none),
    with the index tables the cost needs (label -> candidate, k = unused). Cached: callers only read."""
    k = len(options)
    grid = np.stack(np.meshgrid(*[np.asarray(o) for o in options], indexing="ij"), axis=-1).reshape(-1, k)
    keep = np.ones(len(grid), bool)
    for i in range(k):
        for j in range(i + 1, k):
            keep &= (grid[:, i] != grid[:, j]) | (grid[:, i] < 0)
    combos = grid[keep]
    inv = np.full((len(combos), 8), k)
    rows = np.repeat(np.arange(len(combos)), k)
    flat = combos.reshape(-1)
    sel = flat >= 0
    inv[rows[sel], flat[sel]] = np.tile(np.arange(k), len(combos))[sel]
    pairs = []
    for base in (0, 4):
        for a, b, key in ((0, 1, "D0"), (1, 2, "D1"), (2, 3, "D2")):
            ia, ib = inv[:, base + a], inv[:, base + b]
            pairs.append((key, ia, ib, (ia < k) & (ib < k)))
    # flat (k, M) index of each candidate's label (option -1 = column 0) in a (F, k, 9) table, and of
    # each pair's candidates (k = unused) in a (F, k + 1, k + 1) table
    cols = np.arange(k)[:, None] * 9 + (combos.T + 1)
    flat_pairs = [ia * (k + 1) + ib for _, ia, ib, _ in pairs]
    return {"combos": combos, "used": combos >= 0, "lab": np.maximum(combos, 0), "left": combos >= 4,
            "pairs": pairs, "cols": cols.reshape(-1), "flat_pairs": flat_pairs}


def _pair_misfit(d: np.ndarray, dm: float, both: np.ndarray) -> np.ndarray:
    """Pair term of a segment of model length ``dm`` (m) over distances ``d`` (m) where ``both``
    candidates are labelled: a fitting pair earns up to -1, a misfit costs up to +1."""
    return both * (np.minimum(np.abs(d - dm) / (0.25 * dm), 2.0) - 1.0)


def label_upper_joint(fc: np.ndarray, model: dict[str, Any], w_mid: float, gate_m: float,
                      lateral_scale_m: float = 0.06, none_cost: float = 1.5, lateral_cap: float = 1.0,
                      h_far: np.ndarray | None = None) -> np.ndarray:
    """Joint labelling of the upper-body candidates of both sides (fc (k, 3) = forward, w, h).

    Labels 0-3 = R_SHO, R_HIP, R_FEM, R_KNE and 4-7 = L_SHO ... L_KNE. Each candidate may take a
    label whose model height is within ``gate_m``, or none; every injective combination is scored
    by the height error, a soft lateral side term (a marker seen through a gap takes the depth of
    the occluding limb, so the side is not decided by depth alone), and the sagittal segment
    lengths D0 (shoulder-hip), D1 (hip-femur), D2 (femur-knee) between labels of one side
    (fitting pairs earn up to -1). ``h_far`` (k,): see :func:`label_upper_joint_batch`. Returns the
    label per candidate (-1 = none).
    """
    k = len(fc)
    if k == 0:
        return np.zeros(0, np.int64)
    return label_upper_joint_batch(np.asarray(fc)[None], model, w_mid, gate_m, lateral_scale_m, none_cost,
                                   lateral_cap, None if h_far is None else np.asarray(h_far)[None])[0]


def label_upper_joint_batch(fc: np.ndarray, model: dict[str, Any], w_mid: float | np.ndarray, gate_m: float,
                            lateral_scale_m: float = 0.06, none_cost: float = 1.5, lateral_cap: float = 1.0,
                            h_far: np.ndarray | None = None) -> np.ndarray:
    """:func:`label_upper_joint` for F frames with k >= 1 upper-body candidates each (fc (F, k, 3)).

    Frames whose candidates have the same gated label options share one table of combinations
    and are scored together, each exactly as :func:`label_upper_joint` scores it alone (the same
    operations per element); batching only removes the per-frame numpy overhead. ``h_far`` (F, k)
    (version 1.17, :func:`far_plane_heights`): each candidate's height on its ray at the far
    shoulder's lateral plane; the far-side shoulder label (L_SHO) then pays the height error of the
    nearest point of the ray between the restored point and that plane (the near rule restores a far
    shoulder seen past the trunk on the trunk in front of it, up to 0.3 m too near, and along the ray
    several centimetres low), the lateral term still the restored point's. None = version 1.16 (the
    restored height). ``w_mid``: the midplane, m, one for all frames or (F,) one per frame
    (``midline_drift``). Returns the labels (F, k) (-1 = none).
    """
    n_f, k = fc.shape[:2]
    out = np.empty((n_f, k), np.int64)
    w_mids = np.broadcast_to(np.asarray(w_mid, np.float64), (n_f,))[:, None]  # one per frame (midline_drift)
    hexp = np.array([model["heights_m"][j] for j in UPPER] * 2)
    h_err = np.abs(fc[..., 2][..., None] - hexp)  # (F, k, 8) height error per label
    if h_far is not None:
        lo = np.minimum(fc[..., 2], h_far)[..., None]
        hi = np.maximum(fc[..., 2], h_far)[..., None]
        band = np.maximum(np.maximum(lo - hexp[FAR_SHOULDER], hexp[FAR_SHOULDER] - hi), 0.0)
        h_err[..., FAR_SHOULDER] = np.where(np.isfinite(band), band, h_err[..., FAR_SHOULDER])
    near = h_err <= gate_m  # (F, k, 8) labels within the gate
    groups: dict[bytes, list[int]] = {}  # frames by their (k, 8) option mask
    for i in range(n_f):
        groups.setdefault(near[i].tobytes(), []).append(i)
    # the pair terms' "both labelled": a padded candidate k stands for "unused"
    both_pad = np.zeros((k + 1, k + 1), bool)
    both_pad[:k, :k] = True
    for members in groups.values():
        idx = np.array(members)
        n_g = len(idx)
        options = tuple((-1, *np.flatnonzero(row).tolist()) for row in near[members[0]])
        tab = _injective_combos(options)
        w = fc[idx, :, 1]
        # each term per candidate and label (F, k, 9; label -1 = none first), then gathered per
        # combination: the same operations per element as on the (F, M) arrays, on 9 values a candidate
        h_tab = np.empty((n_g, k, 9))
        h_tab[..., 0] = none_cost
        h_tab[..., 1:] = h_err[idx] / 0.05
        lat_l = np.minimum(np.maximum(w_mids[idx] - w, 0) / lateral_scale_m, lateral_cap)
        lat_r = np.minimum(np.maximum(w - w_mids[idx], 0) / lateral_scale_m, lateral_cap)
        lat_tab = np.empty((n_g, k, 9))
        lat_tab[..., 0] = lat_r * 0.0  # no label: False * the right side's term
        lat_tab[..., 1:5] = lat_r[..., None]
        lat_tab[..., 5:] = lat_l[..., None]
        m_n = len(tab["combos"])
        hg = np.take(h_tab.reshape(n_g, -1), tab["cols"], axis=1).reshape(n_g, k, m_n)
        cost = _sum_columns([hg[:, i] for i in range(k)])
        # capped: a marker seen through a gap between the legs carries the nearer leg's depth
        lg = np.take(lat_tab.reshape(n_g, -1), tab["cols"], axis=1).reshape(n_g, k, m_n)
        cost += _sum_columns([lg[:, i] for i in range(k)])
        sag = fc[idx][..., [0, 2]]
        d = np.zeros((n_g, k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        terms: dict[str, np.ndarray] = {}  # per segment: the same table for both sides
        for (key, _, _, _), flat in zip(tab["pairs"], tab["flat_pairs"], strict=True):
            if key not in terms:
                dm = model[key]
                terms[key] = _pair_misfit(d, dm, both_pad).reshape(n_g, -1)
            cost += np.take(terms[key], flat, axis=1)
        out[idx] = tab["combos"][np.argmin(cost, axis=1)]
    return out


@lru_cache(maxsize=8)
def _foot_maps(k: int) -> dict[str, np.ndarray]:
    """All injective maps of k candidates into the 6 foot labels (0-2 right A/H/T, 3-5 left), with
    the per-map index tables the cost needs (label -> candidate, -1 = unused)."""
    maps = np.array(list(itertools.permutations(range(6), k)), np.int64).reshape(-1, k)
    inv = np.full((len(maps), 6), -1)
    np.put_along_axis(inv, maps, np.arange(k)[None, :].repeat(len(maps), 0), axis=1)
    inv_p = np.where(inv >= 0, inv, k)  # a padded candidate k stands for "unused"
    return {"maps": maps, "inv": inv, "side": maps >= 3, "lateral": np.isin(maps, (0, 2, 3, 5)),
            "far_lateral": ((maps == 3) | (maps == 5)).sum(axis=1),
            # flat (k, M) index of each candidate's label in a (F, k, 6) table, and flat (M,) index of
            # label pair (a, b)'s candidates in a (F, k + 1, k + 1) table
            "cols": (np.arange(k)[:, None] * 6 + maps.T).reshape(-1), "inv_p": inv_p,
            "pair": {(a, b): inv_p[:, a] * (k + 1) + inv_p[:, b] for a in range(6) for b in range(6) if a != b}}


def label_feet(fc: np.ndarray, model: dict[str, Any], w_mid: float, knees: tuple[np.ndarray | None, np.ndarray | None]
               = (None, None), lateral_scale_m: float = 0.04, far_lateral_cost: float = 1.0,
               lateral_cap: float = float("inf"), toe_behind_cost: float = 0.0,
               heel_knee_cost: float = 0.0) -> tuple[np.ndarray, float]:
    """Foot labels of up to 6 candidates (floor coords fc (k, 3) = forward, w, h).

    Tests every grouping and label order against the foot triangle model, in the sagittal
    plane (forward, h), where the foot moves and which does not depend on the restored depth:
    pairwise distances ankle-heel, ankle-toe, heel-toe, knee-ankle (shank) when the knee of that
    side is known (``knees`` = (right, left) sagittal positions or None), heel behind ankle and
    toe, and the model heights. The lateral side enters through the lateral markers (ankle and
    5th metatarsal; the posterior heel marker sits near the midline and its surface depth is
    unreliable): ``w_mid`` is the boundary between the feet (the caller places it beyond the
    right knee: the left foot lies farther from the camera). Returns per candidate an index
    into (R_ANK, R_HEE, R_TOE, L_ANK, L_HEE, L_TOE) and the best cost.

    ``far_lateral_cost`` is a visibility prior: the lateral markers of the far (left) foot face
    away from the camera, so a lone far-foot marker is most likely the posterior heel marker.
    One frame of :func:`label_feet_batch`.
    """
    k = len(fc)
    if k == 0:
        return np.zeros(0, np.int64), 0.0
    nan2 = np.full((1, 2), np.nan)
    kr, kl = (nan2 if kn is None else np.asarray(kn, np.float64).reshape(1, 2) for kn in knees)
    labels, cost = label_feet_batch(np.asarray(fc)[None], model, np.array([w_mid], np.float64), kr, kl,
                                    lateral_scale_m, far_lateral_cost, lateral_cap, toe_behind_cost=toe_behind_cost,
                                    heel_knee_cost=heel_knee_cost)
    return labels[0], float(cost[0])


def label_feet_batch(fc: np.ndarray, model: dict[str, Any], w_mid: np.ndarray, knee_r: np.ndarray,
                     knee_l: np.ndarray, lateral_scale_m: float = 0.04, far_lateral_cost: float = 1.0,
                     lateral_cap: float = float("inf"), prior: np.ndarray | None = None,
                     toe_behind_cost: float = 0.0,
                     fc_labels: np.ndarray | None = None,
                     heel_knee_cost: float = 0.0, shared: dict[str, np.ndarray] | None = None,
                     edge_zones: tuple[np.ndarray, np.ndarray] | None = None, edge_cost: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`label_feet` for F frames with k >= 1 foot candidates each, at once.

    ``fc`` (F, k, 3) floor coords, ``w_mid`` (F,) m, ``knee_r`` / ``knee_l`` (F, 2) sagittal knee
    positions (NaN row = knee not known). Every frame is scored exactly as :func:`label_feet`
    scores it alone (the same operations per element, so the same labels bit for bit); batching
    only removes the per-frame numpy overhead. ``prior`` (F, k, 6), if given, is added to the cost
    of giving candidate i foot label l. ``toe_behind_cost`` is charged for a toe label behind its
    foot's ankle label (the 5th metatarsal head lies in front of the malleolus in every phase;
    subject-model 1.3). ``fc_labels`` (F, k, 6, 3): each candidate's floor coordinates on each foot
    label's lateral plane (:func:`label_plane_coords`, version 1.10); the heights and sagittal terms
    of a label hypothesis then use the coordinates on that label's plane, the lateral term still
    ``fc``. ``heel_knee_cost`` (version 1.11): a heel label whose foot has no ankle label costs this
    times its knee-heel misfit ``|d - KH| / (0.1 KH)``
    (:func:`~kinegait.stages.common.subject_estimate.heel_knee_distance`) where the knee
    is known, as the ankle label pays its shank misfit; 0 = version 1.10 (leaving the ankle label
    empty and calling the ankle marker the heel escaped the shank term). ``shared``: a dict the
    caller passes to calls on the same ``fc``, ``w_mid``, ``lateral_scale_m`` and ``lateral_cap``
    (the two labellings of :func:`label_frames`): the lateral term, which uses ``fc`` alone, is
    computed once. ``edge_zones`` ((F, k) bool, (F, k) bool; :func:`border_foot_zones`, version 1.31):
    a heel label on a candidate of the first zone whose foot has no toe label, and a toe label on one
    of the second whose foot has no heel label, cost ``edge_cost``. Returns labels (F, k) and best
    costs (F,).
    """
    n_f, k = fc.shape[:2]
    tab = _foot_maps(k)
    maps, inv_p, pair = tab["maps"], tab["inv_p"], tab["pair"]
    hexp = np.array([model["heights_m"][j] for j in (4, 5, 6)] * 2)
    w, h = fc[..., 1], fc[..., 2]
    m_n = len(maps)

    # every term is computed per candidate and label (F, k, 6) or per candidate pair (F, k + 1,
    # k + 1; row / column k = unused) and then gathered per map: the same operations per element as
    # on the (F, M) arrays (so the same costs bit for bit), on a few values a frame instead of M
    def per_map(table: np.ndarray) -> list[np.ndarray]:
        g = np.take(table.reshape(n_f, -1), tab["cols"], axis=1).reshape(n_f, k, m_n)
        return [g[:, i] for i in range(k)]

    def per_pair(table: np.ndarray, key: tuple[int, int]) -> np.ndarray:
        return np.take(table.reshape(n_f, -1), pair[key], axis=1)

    # per-candidate terms: height prior (soft: the foot rotates) and lateral side
    if fc_labels is None:
        cost = _sum_columns(per_map(np.abs(h[..., None] - hexp) / 0.08))
    else:
        fl = np.asarray(fc_labels, np.float64)
        cost = _sum_columns(per_map(np.abs(fl[..., 2] - hexp) / 0.08))
    if shared is None or "lateral" not in shared:
        lat_r = np.minimum(np.maximum(w - w_mid[:, None], 0) / lateral_scale_m, lateral_cap)
        lat_l = np.minimum(np.maximum(w_mid[:, None] - w, 0) / lateral_scale_m, lateral_cap)
        # the lateral markers (ankle, 5th metatarsal) only; the left labels 3-5 take lat_l
        lat_tab = np.concatenate([lat_r[..., None] * _LATERAL[:3], lat_l[..., None] * _LATERAL[3:]], axis=-1)
        lateral = _sum_columns(per_map(lat_tab))
        if shared is not None:
            shared["lateral"] = lateral
    else:
        lateral = shared["lateral"]
    cost += lateral
    cost += far_lateral_cost * tab["far_lateral"]
    if prior is not None:
        cost += prior[:, np.arange(k)[None, :], maps].sum(axis=2)
    if edge_zones is not None and edge_cost > 0:
        inv = tab["inv"]
        for zone, lab_at, missing in ((edge_zones[0], 1, 2), (edge_zones[1], 2, 1)):  # heel at entry, toe at exit
            zp = np.concatenate([np.asarray(zone, np.float64), np.zeros((n_f, 1))], axis=1)  # column k = unused
            for s0 in (0, 3):
                cost += edge_cost * zp[:, inv_p[:, s0 + lab_at]] * (inv[:, s0 + missing] < 0)[None, :]
    # pairwise sagittal triangle terms
    both_pad = np.zeros((k + 1, k + 1), bool)
    both_pad[:k, :k] = True
    if fc_labels is None:
        sag = fc[..., [0, 2]]
        d = np.zeros((n_f, k + 1, k + 1))
        d[:, :k, :k] = np.linalg.norm(sag[:, :, None, :] - sag[:, None, :, :], axis=-1)
        fpad = np.concatenate([fc[..., 0], np.zeros((n_f, 1))], axis=1)
    else:  # (F, k + 1, 6, 2) sagittal position of each candidate on each label's plane
        sag_l = np.concatenate([fl[..., [0, 2]], np.zeros((n_f, 1, 6, 2))], axis=1)
        fpad_l = sag_l[..., 0]
    pair_model = {(0, 1): model["AH"], (0, 2): model["AT"], (1, 2): model["HT"]}
    if fc_labels is None:  # without the label planes both sides share the tables
        pair_tabs = {ab: _pair_misfit(d, dm, both_pad) for ab, dm in pair_model.items()}
        behind = both_pad & (fpad[:, :, None] > fpad[:, None, :])
        order_tabs = (5.0 * behind, 3.0 * behind,
                      toe_behind_cost * (both_pad & (fpad[:, :, None] < fpad[:, None, :])) if toe_behind_cost else None)
    for s0, knee in ((0, knee_r), (3, knee_l)):
        for (a, b), dm in pair_model.items():
            if fc_labels is None:
                term = pair_tabs[(a, b)]
            else:  # candidate i on label a's plane to candidate j on label b's
                d = np.linalg.norm(sag_l[:, :, None, s0 + a] - sag_l[:, None, :, s0 + b], axis=-1)
                term = _pair_misfit(d, dm, both_pad)
            # a fitting pair earns up to -1, a misfit costs up to +1: triangles are kept together
            cost += per_pair(term, (s0 + a, s0 + b))
        if fc_labels is None:
            ht, ha, ta = order_tabs
        else:
            fa, fh, ft = fpad_l[..., s0], fpad_l[..., s0 + 1], fpad_l[..., s0 + 2]
            ht = 5.0 * (both_pad & (fh[:, :, None] > ft[:, None, :]))
            ha = 3.0 * (both_pad & (fh[:, :, None] > fa[:, None, :]))
            ta = toe_behind_cost * (both_pad & (ft[:, :, None] < fa[:, None, :])) if toe_behind_cost else None
        cost += per_pair(ht, (s0 + 1, s0 + 2))  # heel behind toe
        cost += per_pair(ha, (s0 + 1, s0))  # heel behind ankle
        if ta is not None:  # toe ahead of the ankle
            cost += per_pair(ta, (s0 + 2, s0))
        has = np.isfinite(knee).all(axis=1)
        if has.any() and model.get("KA"):
            n_h = int(has.sum())
            ia, ih = inv_p[:, s0], inv_p[:, s0 + 1]
            ank = sag if fc_labels is None else sag_l[:, :k, s0]  # the ankle's plane
            dk = np.concatenate([np.linalg.norm(ank[has] - knee[has][:, None, :], axis=-1),
                                 np.full((n_h, 1), model["KA"])], axis=1)
            _add_rows(cost, np.take(both_pad[0] * np.abs(dk - model["KA"]) / (0.1 * model["KA"]), ia, axis=1), has)
            if heel_knee_cost:
                # a heel without its ankle is tied to the shank through the knee alone: without
                # this a present ankle called "heel" escaped the shank term the ankle label pays
                kh = heel_knee_distance(model)
                hee = sag if fc_labels is None else sag_l[:, :k, s0 + 1]  # the heel's plane
                dh = np.concatenate([np.linalg.norm(hee[has] - knee[has][:, None, :], axis=-1),
                                     np.full((n_h, 1), kh)], axis=1)
                alone = np.zeros((k + 1, k + 1), bool)  # (ankle, heel) candidates: heel used, ankle not
                alone[k, :k] = True
                term = (heel_knee_cost * alone) * np.abs(dh - kh)[:, None, :] / (0.1 * kh)
                _add_rows(cost, np.take(term.reshape(n_h, -1), ia * (k + 1) + ih, axis=1), has)
    best = np.argmin(cost, axis=1)
    return maps[best], cost[np.arange(n_f), best]


def _add_rows(cost: np.ndarray, term: np.ndarray, rows: np.ndarray) -> None:
    """``cost[rows] += term`` in place (``term`` holds the ``rows`` only); every row: without a fancy index."""
    if len(term) == len(cost):
        cost += term
    else:
        cost[rows] += term


def foot_label_planes(fwd: np.ndarray, lab: np.ndarray, min_frames: int = 10, drift: bool = False) -> np.ndarray:
    """Lateral plane w (m) of each foot label (R_ANK, R_HEE, R_TOE, L_ANK, L_HEE, L_TOE) from the
    lateral floor coordinates of its candidates (``lab`` (T, 14) candidate per label); NaN for a
    label found in fewer than ``min_frames`` frames. Version 1.10: their median over the trial, (6,).

    ``drift`` (version 1.11): per frame, (T, 6), a robust line in time (:func:`theil_sen_slope`, the
    intercept the median residual). A subject whose path crosses the walkway (a real walk drifted 0.12 m
    in 3 s) is far from the trial median near the ends of the walk: moved onto it along the oblique
    rays, a foot's markers changed height and forward position by centimetres and the triangle
    misfitted. A trend over the whole trial, unlike a median over a few frames, is not led by a
    run of wrong first-pass labels (the walk's exit, where version 1.10 was needed)."""
    t_n = lab.shape[0]
    out = np.full((t_n, 6) if drift else 6, np.nan)
    frames = np.arange(t_n, dtype=np.float64)
    for i, col in enumerate(FOOT_COLUMNS):
        has = lab[:, col] >= 0
        w = fwd[np.arange(t_n)[has], lab[has, col], 1]
        keep = np.isfinite(w)
        w, tw = w[keep], frames[has][keep]
        if w.size < min_frames:
            continue
        if drift:
            slope = theil_sen_slope(tw, w)
            out[:, i] = float(np.median(w - slope * tw)) + slope * frames
        else:
            out[i] = float(np.median(w))
    return out


def label_plane_coords(fwd: np.ndarray, planes: np.ndarray, camera_fc: np.ndarray) -> np.ndarray:
    """Floor coordinates (T, B, 6, 3) of every candidate moved along its ray onto each foot label's
    lateral plane ``planes`` (6,) (version 1.10) or (T, 6) per frame (version 1.11); a NaN plane keeps
    the restored coordinates.

    A foot marker's restored depth errs by up to a leg separation (a far-foot marker takes the near
    foot's surface), and away from the image centre the ray is oblique, so the error moves the
    forward coordinate too (about 0.75 x the depth error at the image edge): the foot triangle
    then misfits, while the pixel is right. On the plane of the label a hypothesis gives it, the
    marker's forward position and height are right up to that marker's lateral sway.
    ``camera_fc``: the camera centre in the same coordinates (the rays pass through it; floor
    coordinates are affine in camera space).
    """
    rel = fwd - camera_fc
    planes = np.asarray(planes, np.float64)
    if planes.ndim == 2:  # per-frame planes (T, 6), version 1.11
        planes = planes[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (planes - camera_fc[1]) / rel[..., 1, None]  # (T, B, 6)
    # a ray parallel to the plane, behind the camera, or a label without a plane: restored coordinates
    lam = np.where(np.isfinite(lam) & (lam > 0), lam, 1.0)
    return camera_fc + lam[..., None] * rel[..., None, :]


def far_plane_heights(fwd: np.ndarray, camera_fc: np.ndarray, w_plane: float | np.ndarray) -> np.ndarray:
    """Height (m) of each candidate (``fwd`` (..., 3) floor coordinates) on its ray at the lateral plane
    ``w_plane`` (m) where that plane lies beyond the restored point (away from the camera), else the
    restored height (version 1.17).

    A far-side shoulder marker is seen past the trunk that stands between it and the camera, so the
    near rule's depth is that of the trunk's surface in front of it (80 simulated trials: 0.20-0.30 m
    too near, median 0.25 m), the marker on the near side of the midline and, along the ray from a
    camera below the shoulder, 3-5 cm low. The marker lies somewhere on the ray behind the restored
    point, no farther than the far shoulder's plane (0.20-0.28 m beyond the midline estimate ``w_mid``
    in those trials). ``camera_fc``: the camera centre in the same coordinates."""
    rel = fwd - camera_fc
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (w_plane - camera_fc[1]) / rel[..., 1]
    beyond = np.isfinite(lam) & (lam > 1.0)
    return np.where(beyond, camera_fc[2] + lam * rel[..., 2], fwd[..., 2])


def border_foot_zones(cen_x_px: np.ndarray, z_m: np.ndarray, heel_toe_m: float, fx_px: float, width_px: int,
                      toward_plus_x: bool) -> tuple[np.ndarray, np.ndarray]:
    """Candidates (T, B) within one foot length of the image's side edges (version 1.31): (near the
    edge the subject comes from, near the edge it walks to).

    A foot crossing the image edge is cut: entering, its front is in view first; leaving, its back
    stays in view last. A candidate less than one foot length (``heel_toe_m`` at its depth ``z_m``,
    camera Z, through ``fx_px``) from the edge the subject comes from (the left one when walking
    towards +x, ``toward_plus_x``) has the space behind it outside the image: as a toe its heel and
    ankle are out of view, as a heel its toe would lie in view. :func:`label_feet_batch` charges a heel
    label there whose foot has no toe label (and a toe label near the other edge whose foot has no
    heel label): a lone far toe at the entry was labelled heel by the far foot's visibility prior for
    12 frames, and the tracklet vote then kept that label over the toe's whole stance.
    ``cen_x_px``: centroid columns (T, B), px."""
    with np.errstate(invalid="ignore", divide="ignore"):
        foot_px = heel_toe_m * fx_px / np.asarray(z_m, np.float64)
    x = np.asarray(cen_x_px, np.float64)
    to_entry = x if toward_plus_x else (width_px - 1) - x
    to_exit = (width_px - 1) - x if toward_plus_x else x
    return np.nan_to_num(to_entry < foot_px).astype(bool), np.nan_to_num(to_exit < foot_px).astype(bool)


# ------------------------------------------------------------------------------------------------
# 5. Bezier prediction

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


# ------------------------------------------------------------------------------------------------

#: subject-file keys of the frontal model's offsets -> the marker type they move
#: (stages.common.subject_dims.SubjectDimensions)
SUBJECT_OFFSET_KEYS = {"heel_offset_m": "HEE", "shoulder_offset_m": "SHO"}


def frontal_offsets(config_offsets_m: dict[str, float], subject_model: dict[str, object]) -> dict[str, float]:
    """Depth of each marker type behind the surface seen around it, m: the Config's values with the
    trial's measured ones over them: ``heel_offset_m`` / ``shoulder_offset_m`` (a subject file's
    names) or ``<type>_offset_m`` for any marker type (``kne_offset_m``)."""
    types = {name[2:] for name in LABELS}
    measured = {}
    for k, v in subject_model.items():
        if not k.endswith("_offset_m") or not isinstance(v, int | float) or isinstance(v, bool):
            continue
        kind = SUBJECT_OFFSET_KEYS.get(k, k[:-len("_offset_m")].upper())
        if kind in types:
            measured[kind] = float(v)
    return {**config_offsets_m, **measured}


class SubjectModel(IdentifyStage):
    """The method's identifier: histogram-clustering depth restoration and subject-model labelling."""

    name = "subject-model"
    version = "1.33"  # 1.33 (review fixes of 1.26-1.32; outputs of the 130 development trials unchanged): a candidate
    # released at the exit is not given back to the label tracked out of the image (within 1.5 x its gate it was); a
    # gone label keeps no candidate in frames where no label is alive, and the hint fallback no longer revives it;
    # far_shoulder_separation_m 0 restores 1.26 also for trials that give shoulder_separation_m; the free-foot fill
    # (step 4b) charges 1.31's image-edge terms too;
    # 1.32: at the exit a label tracked out of the image stays gone until the forward tracking
    # assigns it again, and without a prediction keeps no candidate (exit_release_gone): the s09 render's near knee,
    # coasted out, kept the far knee for 3 frames; r8 207 -> 199 (s09 16 -> 13, s26 5 -> 3, BTS 183 -> 180), the other
    # 122 trials identical per trial;
    # 1.31: near the image's side edges a heel label whose foot has no toe label (the edge the
    # subject comes from) and a toe label whose foot has no heel label (the edge it walks to) cost border_foot_cost 0.25
    # (border_foot_zones): a foot cut by the edge shows its front first and its back last; a lone far toe at the entry
    # was labelled heel by the far-foot visibility prior for 12 frames and the vote kept it over the whole stance
    # (seed-13 S03_T03 23 -> 1 errors, seed-17 S03_T01 10 -> 2, 130 trials 492 -> 460, one trial worse by 1: a merged
    # heel / hidden toe blob; costs 0.15-0.25 the same, 0.5: 5 trials worse);
    # 1.30: extend_labels carries a label over up to extend_coast_frames (1) frames where it was
    # hidden (predicted from its two frames before the gap, the same gate and ambiguity test): a far knee seen for one
    # frame between hidden ones (behind the near thigh), restored on the near thigh, stayed unlabelled (s09 render t=44,
    # 2 seed-13 simulator-7 trials); 130 trials: 495 -> 492, none worse, no label added on a hidden marker;
    # 1.29: the labelling's sagittal midplane follows the path's lateral drift per frame (midline_drift,
    # cherry-picked from the s09fix branch, kept off there for the s06 render's 3 femur errors, which 1.28 removed):
    # the s09 render drifted ~0.1 m away from the camera and at its exit the near hip marker lay on the trial's one
    # midplane, labelled the far hip (t=103-108); 130 trials: 502 -> 495 (s09 23 -> 17, s26 6 -> 5), none worse,
    # the simulated cohorts (no drift) identical;
    # 1.28: step 4d knows the vanished tracklet by its majority per-frame label, not its last frame's
    # (tracklet_reappear_label "majority"; "last" = 1.27): a one-frame mistake at its end made the cut follow the mistake
    # (the s03 render's toe called the ankle: the tracklet that took the reappearing toe was not cut, 2 errors; with
    # midline_drift the s06 render's far femur called the near femur before hidden: the reappearing near femur's own
    # tracklet was cut and the vote no longer fixed its 3 frames); 130 trials: 504 -> 502, none worse;
    # 1.27: the far shoulder's position on the near shoulder's lateral plane plus the shoulder
    # separation where restored more than far_plane_max_dev_mm nearer (far_shoulder_separation_m 0.32 m; step 2d): it
    # was on the trunk's surface, 0.19-0.29 m too near, in every frame of the renders and simulated trials with it in
    # view (per-frame median errors 0.22-0.29 m -> 0.02-0.12 m); labels unchanged (positions only);
    # 1.26: at the exit a label tracked out of the image does not keep a candidate beyond its gate,
    # which goes to the nearest unassigned predicted label within 1.5 x its gate (exit_release_outside): the s26
    # render's near knee leaving the image kept the far knee, alone in view and called the near knee per frame, for 2
    # frames (s26 render 8 -> 6 errors; the other 9 renders, 80 development and 40 hemiparetic trials unchanged; at the
    # entry too it cost 4 errors in 2 trials, whose edge predictions rest on border-cut centroids and swapped labels);
    # 1.25: the 1.24 tie-break only within a side (tracklet_vote_tie_break "same-side"; "any" = 1.24,
    # "none" = 1.23): between the sides the near side's label wins a tie again; with 1.24 the far toe's per-frame label
    # on the near heel won at 4 toe-off frames of the accuracy benchmark's hemiparetic cohort (event F1 98.8 -> 98.2 %,
    # swing SD 2.90 -> 4.66 %); 1.24: in the tracklet vote a tie of vote shares goes to the frame's own label (tracklet_vote_tie_break;
    # the Hungarian method took the first tied assignment: the s26 render's decelerating swing heel and its ankle, one
    # two-frame backward tracklet jumping between them, swapped, 2 errors); 90 trials: 360 -> 350, none worse; 1.23: step 5 leaves a label whose candidate lies at its constant-velocity image prediction
    # (relabel_image_gate_px 4 px, no other label's prediction as near: on_image_track): its 3-D jump is a depth error
    # (feet touching: the s09 render's heel and ankle labels moved onto the other foot's markers, 5 errors); 90 trials
    # (8 real-walk renders, 2 real_* renders, 4 x 20 simulated): 373 -> 360 labelling errors, none worse; 1.22: step 4c's labels without a prediction fall back to their per-frame candidate where the
    # back-tracking gave their voted candidate another label (entry_hint_fallback; the s00 render's entry heel had been
    # filled in as the ankle: s00 render 2 -> 1 labelling errors, the 80 development trials' Markers identical); 1.21: a floating candidate whose widened window still finds no surface in the walkway tries a
    # window float_retry_px wider again (step 2b): a thigh-wand marker of the s00 render was dropped in one frame (the
    # thigh under 10 % of the window; s00 render 3 -> 2 labelling errors, 3 candidates of the 80 development trials
    # retried, their Markers identical); 1.20: step 4e (short_track_check) is run a second time backward in time (short_track_backward):
    # forward, a frame's predictions from the frames after saw their labels before the repair, and a far knee
    # hidden for a frame and then seen for two frames beside the near femur marker (the simulator's render of the
    # s00 Codamotion walk) got its label only in the second frame (s00 render: 5 -> 3 labelling errors; the 80
    # development trials' error counts unchanged); 1.19: the 1.18 foot evidence is off by default (tracklet_foot_evidence 0: outputs as 1.17); on,
    # it made the simulator's render of realgait s09 lose its near knee (knee 3.3 -> 14.4 deg against the same analysis
    # of its truth trajectories) while it fixed one development trial; 1.18: in the tracklet vote a foot label counts 1 + tracklet_foot_evidence x the other labels of
    # its foot in the frame, on tracklets of >= tracklet_foot_evidence_frames frames (label_repair.foot_vote_weights):
    # a far toe seen alone through stance was labelled heel by the far-foot visibility prior in 8 frames and toe
    # with its triangle in 8, and the vote kept the heel (a seed-13 trial: 26 errors -> 2);
    # 1.17: the far shoulder label's height is judged up to the far shoulder's plane along the
    # candidate's ray (far_shoulder_plane_m, far_plane_heights: seen past the trunk it was restored 0.2-0.3 m too near and
    # 3-5 cm low, and the joint labeller left it unlabelled in 20 % of its frames; a seed-17 trial lost 9 of 14);
    # 1.16: the far-side plane constraint's plane follows the path's lateral drift
    # (far_plane_drift: a line in time, one Theil-Sen slope for the far leg; a walk crossing the walkway had its far
    # ankle, right 6-9 cm nearer than the trial median, pushed back onto the median plane, and kept a far knee
    # restored 12 cm too near, on the near knee); 1.15: step 4c leaves a label unassigned at the cost of the plain gate, not its speed-widened
    # one (entry_skip_widened; a swing toe hidden over the stance foot, or a heel missing in the anchor frame, lost
    # the back-tracking its candidate to a fast neighbour's prediction), leaving the voted label costs 1.5 (was
    # 0.5, below the per-frame hint's 1: the per-frame labeller is what the vote corrected) and tracklets are cut
    # where a marker hidden for up to 3 frames (was 2) reappears on another's tracklet;
    # 1.14: step 4c keeps an entry / exit label a long image tracklet of the vote carries unless
    # moving it saves more than entry_keep_margin (entry_keep_frames; a wrong per-frame hint and the hidden knee's
    # coasted prediction swapped the knees at the walkway entry); 1.13: labels on one-frame tracklets between the
    # entry and the exit re-assigned from the labels' own image tracks (short_track_check; a swing heel passing the other foot's toe kept the per-frame
    # labeller's swapped labels); 1.12: image tracklets are cut where a marker hidden for up to tracklet_reappear_frames
    # reappears on another marker's tracklet (reappear_cuts; simulator 4's thighs crossing gave the reappearing
    # femur the other femur's label); 1.11: the foot label planes follow the path's lateral drift (foot_plane_drift) and a
    # heel label without its ankle pays its knee-heel misfit (heel_knee_cost): a drifting walk's hidden heel
    # put L_HEE on the ankle; 1.10: the feet are labelled again on the foot labels' lateral planes
    # (foot_label_planes: a far-foot marker restored on the near foot no longer looks behind its foot
    # near the image edge); 1.9: a subject file's heel_offset_m / shoulder_offset_m applied (were read as
    # "HEEL" / "SHOULDER", matching no marker type, so ignored); 1.8: far-side plane constraint (far_plane_max_dev_mm); 1.6: version 1.5's ring median only inside the walkway ROI (thigh wands); 1.7: stature
    # fit with a thigh band and knee support (stature_thigh_band_cost_m, stature_knee_support_frac)

    class Config(StageConfig):
        depth_method: Literal["histogram", "ring-median", "sphere-centre"] = Field(
            "sphere-centre", description="depth restoration: histogram clusters, ring median, or histogram "
                                         "+ marker-radius push along the ray")
        marker_diameter_m: float = Field(0.025, gt=0, description="marker diameter (sphere-centre correction), m")
        sphere_direction: float = Field(-1.0, ge=-1, le=1, description="sphere-centre push: -1 towards the camera, +1 away")
        grow_delta_px: int = Field(3, ge=0, description="delta: growth of the marker region for depth restoration, px")
        max_window_half_px: int = Field(8, ge=0, description="largest marker half size used for the window, px")
        cluster_gap_mm: float = Field(30.0, gt=0, description="histogram clustering: empty-bin width separating clusters, mm")
        min_cluster_weight: float = Field(0.15, ge=0, le=1, description="fraction of the window weight a cluster needs")
        frontal_offsets_m: dict[str, float] = Field(
            default_factory=lambda: {"HEE": 0.045, "SHO": 0.03},
            description="frontal model: depth of a marker type (SHO, HIP, ..., TOE) behind the surface seen "
                        "around it, m; overridden per trial by subject_model keys like heel_offset_m")
        shoulder_rule: Literal["near", "far"] = Field(
            "near", description="shoulder depth: T0 = Min(D1) as published (near), or the hip/femur far window")
        floor_margin_m: float = Field(0.01, ge=0.0, description="depth restoration leaves out the pixels less "
                                      "than this above the scene's floor plane (the floor below a foot marker in "
                                      "the image is nearer the camera than the foot), m; version 1.4; 0 = 1.3")
        floor_min_pixels: int = Field(50, ge=0, description="floor_margin_m: a window keeps the floor when fewer "
                                      "than this many valid pixels off it would remain (a posterior heel marker has "
                                      "little but floor and background around it, and the floor below it lies at "
                                      "about its depth; 44 simulated trials: 0 -> 874, 50 -> 800 labelling errors, "
                                      "794 without the floor rule), px")
        near_quantile: float = Field(0.1, le=1, description="near rule: depth quantile of the near cluster (its near "
                                                       "edge); negative = the closeness-weighted mean")
        body_span_mm: float = Field(150.0, ge=0, description="far-window rule: clusters within this span of the nearest, mm")
        hip_window_mm: float = Field(80.0, ge=0, description="W of the far-window rule T0 = T1 - W (hip, femur), mm")
        stature_thigh_band_cost_m: float = Field(
            0.02, ge=0.0, description="stature fit without a given height: a thigh marker may sit anywhere between "
                                      "knee and hip at this cost (version 1.7; its height depends on the protocol: a "
                                      "Plug-in-Gait render was fitted 1.465 m for 1.749 m), m; 0 = the thigh marker "
                                      "at its template height (version 1.6)")
        stature_knee_support_frac: float = Field(
            0.1, ge=0.0, le=1.0, description="stature fit without a given height: a stature whose knee level holds "
                                             "fewer of the candidate heights than this is charged for the missing "
                                             "knee markers (version 1.7; hip markers read as shoulders fitted a "
                                             "1.90 m subject at 1.30 m); 0 = off (version 1.6)")
        thigh_labelling_depth: Literal["far-window", "ring-median", "dominant"] = Field(
            "ring-median", description="depth the labelling sees at hip / femur height (labelling_depth rules; for "
                                       "the positions see far_window_max_dev_mm): version 1.5 the ring median (where the "
                                       "thighs overlap in the image the far window reaches the other thigh: the "
                                       "femur labels were swapped; 40 simulated trials: 232 -> 162 labelling errors "
                                       "inside the walkway ROI), far-window = version 1.4 (with "
                                       "far_window_max_dev_mm 0)")
        far_plane_max_dev_mm: float = Field(
            50.0, ge=0, description="far-side plane constraint (version 1.8): a far-leg marker whose lateral "
                                    "floor coordinate lies more than this nearer the camera than its trial median "
                                    "(restored on the near leg where the legs cross) moves along its ray onto that "
                                    "median plane, mm; 0 = off (version 1.7)")
        far_shoulder_separation_m: float = Field(
            0.32, ge=0.0, le=1.0,
            description="far shoulder plane (version 1.27): the far-side shoulder marker, restored on the trunk "
                        "in front of it, moves along its ray onto the near shoulder's lateral plane plus this "
                        "left-right separation of the acromion markers where it lies more than "
                        "far_plane_max_dev_mm nearer; a trial's subject_model shoulder_separation_m overrides it; "
                        "0 = off (version 1.26), m")
        far_plane_drift: bool = Field(
            True, description="far-side plane constraint (version 1.16): the plane follows the path's lateral drift "
                              "(per marker a line in time, one Theil-Sen slope for the far leg) instead of the "
                              "trial median (False = version 1.15; a walk that crossed the walkway by 0.19 m had "
                              "correct far-ankle points pushed 6-10 cm too far)")
        far_window_max_dev_mm: float = Field(
            50.0, ge=0.0, description="hip / femur positions: where the far window's depth lies more than this from "
                                      "the ring median (the far window reached the other thigh), the ring median is "
                                      "taken, mm; version 1.5 (40 simulated trials, correctly labelled hip and femur "
                                      "markers more than 50 mm off: 933 -> 47 of 10943), 0 = version 1.4 (the far "
                                      "window always)")
        labelling_depth: Literal["rules", "dominant", "ring-median", "near"] = Field(
            "rules", description="depth seen by the labelling: the marker rules by height zone (at hip/femur "
                                 "height thigh_labelling_depth, near elsewhere), the dominant cluster, the ring "
                                 "median, or near")
        near_group_m: float = Field(0.12, ge=0, description="midline: lateral spread of the near (right-side) group, m")
        midline_offset_m: float = Field(0.10, ge=0, description="midline: offset beyond the right-side markers, m")
        far_lateral_cost: float = Field(0.5, ge=0, description="feet: prior cost of labelling a far-foot lateral marker "
                                                         "(they face away from the camera)")
        border_foot_cost: float = Field(
            0.25, ge=0, description="feet (version 1.31): a heel label within one foot length of the image edge the "
                                   "subject comes from whose foot has no toe label, and a toe label within one foot "
                                   "length of the edge it walks to whose foot has no heel label, cost this (the "
                                   "missing marker would lie in view; border_foot_zones); 0 = version 1.30")
        toe_behind_cost: float = Field(
            1.0, ge=0, description="feet: cost of a toe label behind its foot's ankle label in the walking direction "
                             "(the 5th metatarsal head lies in front of the malleolus; a heel left alone with "
                             "the ankle after the toe leaves the view was labelled toe; version 1.3), 0 = "
                             "version 1.2")
        foot_midline_offset_m: float = Field(
            0.05, ge=0, description="feet: the left foot's lateral markers lie beyond the right knee + this, m; version "
                              "1.2: 0.05 (simulated truth: right ankle and toe about 0.035 m beyond the knee, left "
                              "0.125 m, but the restored depth of a far-foot toe lies 0.03-0.06 m nearer: the "
                              "observed midpoint; 16 simulated trials: 167 -> 141 errors), version 1.1: 0.10")
        foot_label_planes: bool = Field(
            True, description="feet: after a first labelling the feet are labelled again with the foot triangle "
                              "scored on each candidate's ray cut with the lateral plane of the label a "
                              "hypothesis gives it (its median over the first labelling; the lateral side "
                              "still from the restored depth), version 1.10: near the image edge the rays are "
                              "oblique and a far-foot marker restored on the near foot looked centimetres "
                              "behind its foot, so the walk's exit put the right heel label on the left foot "
                              "(10 of 40 tuning trials); False = version 1.9 (restored coordinates)")
        foot_plane_drift: bool = Field(
            True, description="feet (foot_label_planes): each foot label's lateral plane follows the path's "
                              "drift across the walkway (a Theil-Sen line in time over the first labelling); "
                              "version 1.11: a real walk drifted 0.12 m, its foot markers were moved onto the "
                              "trial median along oblique rays and the foot triangle misfitted (the left ankle "
                              "was called the hidden heel, a step read 7 % long); False = version 1.10 (the "
                              "trial median)")
        heel_knee_cost: float = Field(
            1.0, ge=0, le=10, description="feet: weight of a heel label's knee-heel distance misfit where its foot "
                                          "has no ankle label and the knee is known (the same scale as the ankle's "
                                          "shank term, |d - KH| / (0.1 KH), KH measured from the trial), version "
                                          "1.11: a present ankle marker called the heel, with the ankle label left "
                                          "empty, escaped the shank term (a hidden far heel put L_HEE on the ankle); "
                                          "0 = version 1.10")
        static_max_s: float = Field(1.2, gt=0, description="candidates on one pixel longer than this are scene objects, s")
        static_tol_px: float = Field(1.0, ge=0, description="pixel tolerance of the static-reflector test, px")
        upper_labelling: Literal["joint", "per-side"] = Field(
            "joint", description="upper body: both sides jointly with segment lengths, or each side by height")
        upper_gate_m: float = Field(0.15, gt=0, description="largest height error of an upper-body label, m")
        far_shoulder_plane_m: float = Field(
            0.3, ge=0, description="upper body (version 1.17): the far-side shoulder label takes the height of the "
                                   "best point of the candidate's ray between its restored depth and the lateral "
                                   "plane this far beyond the midline w_mid (the near rule restores a far shoulder "
                                   "seen past the trunk on the trunk's surface, 0.2-0.3 m too near and 3-5 cm low, "
                                   "and the labeller left it unlabelled in 20 % of its frames, 64 % in one trial; "
                                   "80 simulated trials: the far shoulder lies 0.20-0.28 m beyond w_mid; 0.2 and 0.4 "
                                   "label the same), m; 0 = version 1.16 (the restored height)")
        distance_tol: float = Field(0.25, ge=0, description="relative tolerance of the D0-D2 validation")
        bezier_history: int = Field(6, ge=4, description="samples of the cubic Bezier prediction (>= 4)")
        jump_gate_m: float = Field(0.06, gt=0, description="largest distance from the Bezier prediction, m")
        jump_gate_rel: float = Field(0.5, ge=0, description="gate growth per metre of predicted displacement")
        relabel: bool = Field(True, description="gap detection and Bezier-guided relabelling")
        relabel_protect_frames: int = Field(
            5, ge=0, description="version 1.1: labels on an image tracklet of at least this many frames that carries "
                           "them in most frames are kept by the Bezier relabelling (step 5); 0 = version 1.0 "
                           "(every label may jump)")
        midline_drift: bool = Field(
            True, description="version 1.29: the sagittal midplane w_mid of the labelling (joint upper labeller, foot "
                              "jobs, the 1.17 far-shoulder label plane) follows the path's lateral drift, one value per frame "
                              "(body_midline_drift: the near group's Theil-Sen line in time) instead of one for the "
                              "trial. The s09 render drifted 0.08-0.11 m away from the camera: at its exit the near hip "
                              "marker lay on the trial's midplane and was labelled the far hip (6 errors); False = "
                              "version 1.28 (with 1.27's step 4d it cost the s06 render 3 errors, fixed by 1.28)")
        relabel_image_gate_px: float = Field(
            4.0, ge=0, description="version 1.23 (step 5): a label whose candidate lies within this of the label's "
                                   "constant-velocity image prediction (its candidates of the two frames before) "
                                   "has not jumped, whatever its 3-D track says, unless another label's prediction "
                                   "lies as near that candidate (two markers coinciding in the image). The 3-D "
                                   "jumps of feet touching or passing are depth errors (a foot marker restored on "
                                   "the other foot's surface): step 5 moved correct labels onto the neighbour "
                                   "marker or dropped them (90 trials: 16 of its 20 changes of a correct or "
                                   "missing label made it wrong, 4 made it right); the gate of step 4e "
                                   "(short_track_gate_px), px; 0 = version 1.22")
        extend_labels: bool = Field(
            True, description="after the tracklet vote, a label missing in a frame is carried across the "
                               "break to the unlabelled candidate at its image track's constant-velocity "
                               "prediction, forward and backward in time (unambiguous matches only; "
                               "version 1.2), False = version 1.1")
        extend_coast_frames: int = Field(
            1, ge=0, le=3, description="version 1.30 (extend_labels): a label hidden in up to this many frames just "
                                       "before is carried over them too (predicted from its two frames before the "
                                       "gap; the same gate and ambiguity test): a far knee seen for one frame between "
                                       "hidden ones, restored on the near thigh, stayed unlabelled; 0 = version 1.29")
        fill_feet: bool = Field(
            True, description="after the tracklet vote, foot candidates left unlabelled take the foot labels "
                               "still free in their frame (foot model with the voted labels fixed; "
                               "version 1.2), False = version 1.1")
        entry_backtrack: bool = Field(
            True, description="version 1.3 (step 4c): the labels of the frames before the first well-labelled "
                              "frames (the subject entering the image) re-assigned by tracking those frames' "
                              "labels back in the image (Hungarian on the distance to the constant-velocity "
                              "prediction, the frame's own labels as a tie-break); False = version 1.2")
        exit_track: bool = Field(
            True, description="version 1.3 (step 4c): the same for the frames after the last well-labelled frames "
                              "(the subject leaving the image), their labels tracked forward; False = version 1.2")
        entry_anchor_frames: int = Field(
            3, ge=1, description="step 4c: the entry ends at the first run of this many frames that each hold at "
                                 "least the trial's median number of labels")
        entry_sigma_px: float = Field(2.0, gt=0, description="step 4c: image distance worth one unit of cost, px")
        entry_change_cost: float = Field(1.5, ge=0, description="step 4c: cost of moving a label off the candidate the "
                                                           "vote gave it (version 1.15: 1.5, above the per-frame "
                                                           "hint's cost: the vote corrected the per-frame labels; "
                                                           "1.14: 0.5)")
        entry_skip_widened: bool = Field(
            False, description="step 4c: a label left unassigned costs its speed-widened gate (True = version 1.14: "
                               "a fast label, e.g. a hidden swing toe coasting over the stance foot, took the stance "
                               "marker's candidate), False = the plain gate (version 1.15)")
        entry_hint_fallback: bool = Field(
            True, description="version 1.22 (step 4c): a label the back-tracking cannot predict (no samples in the "
                              "frames after) whose voted candidate it gave another label takes its per-frame "
                              "candidate where that is free, before the labels left unassigned keep theirs (the vote "
                              "had moved it onto the other marker's tracklet; a filled-in foot label then held its "
                              "own marker); False = version 1.21")
        exit_release_outside: bool = Field(
            True, description="version 1.26 (step 4c, the exit): a label the forward tracking predicts outside the "
                              "image does not keep a candidate beyond its gate, which goes to the nearest unassigned "
                              "predicted label within exit_release_gate_factor x its gate (the near knee leaving the "
                              "image kept the far knee's candidate); False = version 1.25")
        exit_release_gone: bool = Field(
            True, description="version 1.32 (step 4c, the exit): a label tracked out of the image stays gone until "
                              "the forward tracking assigns it again, and without a prediction (coasted out) keeps no "
                              "candidate (the near knee, gone two frames, kept the far knee's); False = version 1.31 with 1.33's "
                              "fixes")
        exit_release_gate_factor: float = Field(
            1.5, ge=1.0, description="version 1.26 (step 4c, the exit): gate factor for a candidate released by "
                                     "exit_release_outside or exit_release_gone (a knee accelerating into its swing moves beyond the "
                                     "constant-velocity gate), ratio")
        entry_hint_cost: float = Field(1.0, ge=0, description="step 4c: cost of a label the per-frame labeller did not "
                                                         "give the candidate")
        entry_keep_frames: int = Field(
            5, ge=0, description="version 1.14 (step 4c): an entry / exit label held by an image tracklet of at least "
                                 "this many frames that reaches the anchor and holds that label in all its frames "
                                 "stays where the vote put it (the back-tracking's two-frame prediction, carried over "
                                 "a hidden knee's frames, and a wrong per-frame hint swapped the knees); "
                                 "0 = version 1.13")
        entry_keep_margin: float = Field(
            1.0, ge=0, description="step 4c (version 1.14): such a label moves only where the frame's assignment "
                                   "costs less by more than this without it (cost units: entry_sigma_px of "
                                   "distance; a knee hidden behind the other, the vote's tracklet took the visible "
                                   "one)")
        tracklet_voting: bool = Field(True, description="temporal consistency: each image tracklet of a candidate "
                                                        "takes the label most of its frames were given")
        tracklet_gate_px: float = Field(8.0, gt=0, description="tracklets: largest distance from the constant-velocity "
                                                         "prediction, px")
        tracklet_gate_still_px: float = Field(3.5, gt=0, description="tracklets: gate of a one-sample tracklet without "
                                                               "a velocity guess (still, or moving with the body), px")
        tracklet_own_weight: float = Field(
            0.0, ge=0, le=1, description="tracklets: weight of a frame's own label against its tracklet's vote fraction (0-1); "
                             "version 1.1: 0 (the majority decides, as step 4b says; 12 simulated trials: fewer "
                             "errors in all but one), version 1.0: 0.5 (a frame kept its own label unless its "
                             "tracklet's majority was more than half the frames ahead)")
        tracklet_passes: int = Field(
            3, ge=1, description="tracklets: votes alternating between tracklets linked forward and backward in "
                                 "time, each on the previous vote's labels (backward, the first frames' tracklets "
                                 "carry the later frames' velocity); version 1.1: 3 (forward, backward, forward), "
                                 "1 = version 1.0 (forward only)")
        tracklet_vote_prior: float = Field(
            1.0, ge=0, description="tracklets: pseudo-count of frames added to every tracklet when two candidates claim "
                             "one label (the longer tracklet wins: count / (frames + prior)); version 1.1: 1, "
                             "0 = version 1.0 (the library vote: fractions alone)")
        tracklet_vote_tie_break: Literal["none", "same-side", "any"] = Field(
            "same-side", description="tracklets (with tracklet_vote_prior > 0): a tie of a candidate's vote shares "
                                     "(tracklet_own_weight 0): 'none' = version 1.23, the lower label index wins (the "
                                     "near side's, R, before L; among a foot's: ankle, heel, toe): a two-frame backward "
                                     "tracklet that jumped from a decelerating swing heel to its ankle, one label each, "
                                     "swapped the two; 'any' = version 1.24, the frame's own label wins every tie; "
                                     "'same-side' = version 1.25, it wins unless a label of the other side ties too "
                                     "(with 'any' the far toe's per-frame label on the near heel won at toe off: 4 "
                                     "toe-off frames of a 40-trial hemiparetic cohort, one toe off each lost)")
        tracklet_foot_evidence: float = Field(
            0.0, ge=0, description="tracklets (version 1.18, label_repair.foot_vote_weights; off by default since "
                                   "1.19: 1.0 fixed a development trial, 26 -> 2 errors, but cost the s09 render its "
                                   "near knee, 3.3 -> 14.4 deg): in the tracklet vote a "
                                   "foot label counts 1 + this x the other labels of its foot in that frame (a lone "
                                   "foot marker is labelled by the priors, a foot seen with its other markers by "
                                   "the foot triangle): a far toe seen alone through stance, labelled heel by the "
                                   "far foot's visibility prior, outvoted the frames its triangle was seen whole; "
                                   "0 = version 1.17 (every frame counts one)")
        tracklet_foot_evidence_frames: int = Field(
            5, ge=0, description="tracklets (version 1.18): the foot-evidence weights apply on tracklets of at least "
                                 "this many frames only (a shorter one may have jumped between two markers of a "
                                 "foot, and the weights gave one marker's label to the other)")
        tracklet_reappear_frames: int = Field(
            3, ge=0, le=5, description="tracklets (version 1.12, reappear_cuts): a tracklet is cut where a marker "
                                       "hidden for up to this many frames reappears on it (the candidate at its "
                                       "vanished tracklet's predicted place, labelled that tracklet's label by the "
                                       "per-frame labeller, the tracklet's previous candidate labelled otherwise): "
                                       "where the thighs cross, the far femur's tracklet took the near femur "
                                       "reappearing and the vote gave it the far femur's label; version 1.15: 3 (an arm "
                                       "hid the near femur for 3 frames), 1.12-1.14: 2, 0 = version 1.11")
        tracklet_reappear_label: Literal["last", "majority"] = Field(
            "majority", description="version 1.28 (tracklet_reappear_frames): the vanished tracklet's label is the "
                                    "per-frame label most of its frames carry ('majority'; a tie goes to the last "
                                    "frame's label if it ties, else to the lowest label index) or its last frame's ('last', version 1.27): a one-frame labelling mistake "
                                    "just before the marker was hidden made the cut follow the mistake (a far femur "
                                    "called the near femur cut the reappearing near femur's own tracklet; a toe called "
                                    "the ankle left the tracklet that took the reappearing toe uncut)")
        short_track_check: bool = Field(
            True, description="version 1.13 (step 4e, short_track_check): from the entry anchor to the exit's, the "
                              "labels on one-frame image tracklets (the linker refused an ambiguous link: two markers "
                              "passing within a few pixels) are re-assigned to the candidates their own image tracks "
                              "predict (constant velocity from the two frames before or the two after; 20 simulated "
                              "trials: 54 -> 49 labelling errors, a swing heel and the other foot's toe swapped 4 -> 0); "
                              "False = version 1.12")
        short_track_backward: bool = Field(
            True, description="version 1.20 (step 4e): the check is run again visiting the frames in reverse time "
                              "order, so the predictions from the two frames after are the repaired labels (a far "
                              "knee hidden for a frame, then two frames beside the near femur marker: forward, only "
                              "the second frame got its label); False = version 1.19 (forward only)")
        short_track_gate_px: float = Field(4.0, gt=0, description="step 4e: largest distance of a candidate from a "
                                                              "label's prediction (in px of a still marker, see "
                                                              "short_track_rel); leaving a label out costs this")
        short_track_rel: float = Field(0.3, ge=0, description="step 4e: a prediction's distances are divided by 1 + this "
                                                          "x its predicted step (px): a fast marker's constant-velocity "
                                                          "prediction is the less certain (a swing foot decelerating "
                                                          "before heel strike); backtrack_labels' gate growth")
        short_track_margin_px: float = Field(2.0, ge=0, description="step 4e: a frame's labels change only where their "
                                                                "summed distance drops by more than this (px of a "
                                                                "still marker)")
        tracklet_min_support: float = Field(
            0.3, ge=0, description="tracklets: vote fraction (plus own-label weight) a label needs to be kept; version "
                             "1.1: 0.3 (a tracklet the per-frame labeller often leaves out, e.g. a left shoulder "
                             "seen at the start, keeps its label), version 1.0: 0.5")
        min_valid_markers: int = Field(5, ge=0, le=7, description="right-side markers needed for a valid frame")
        foot_knee_frac: float = Field(
            0.6, ge=0, le=1, description="feet: candidates lower than this fraction of the way from the foot markers' height "
                             "to the knee's are foot markers (version 1.1: 0.6, a swing heel lifts high; "
                             "version 1.0: 0.5)")
        near_fallback_mm: float = Field(
            120.0, ge=0, description="version 1.1 (step 2c): where the near rule's depth lies more than this behind the "
                               "nearest surface of the window (its 10th percentile), the nearest surface is taken, "
                               "mm; 0 = version 1.0 (the near cluster always)")
        float_window_px: int = Field(
            8, ge=0, description="version 1.1 (step 2b): a candidate whose restored depths all lie outside the walkway "
                           "ROI takes the nearest surface of a window this much wider (a wand marker off the "
                           "limb's silhouette), px; 0 = version 1.0 (dropped)")
        float_retry_px: int = Field(
            8, ge=0, description="version 1.21 (step 2b): where the nearest surface of the window float_window_px wider "
                           "still lies outside the walkway ROI (the limb's edge is less than 10 % of that window: a "
                           "wand marker farther off its limb), a window this much wider again is tried, px; 0 = "
                           "version 1.20")
        pixel_offset_px: float = Field(0.5, ge=-1, le=1, description="pixel-centre offset of the projection (libfreenect2: 0.5), px")

        @field_validator("frontal_offsets_m")
        @classmethod
        def _offsets_of_marker_types(cls, v: dict[str, float]) -> dict[str, float]:
            # looked up by a label's marker type (R_HEE -> HEE): another key would be ignored silently
            types = sorted({name[2:] for name in LABELS})
            for key, off in v.items():
                if key not in types:
                    raise ValueError(f"unknown marker type {key!r}; expected one of {', '.join(types)}")
                if not off >= 0:
                    raise ValueError(f"{key}: {off} m is not a depth behind the surface (expected >= 0)")
            return v

        @model_validator(mode="after")
        def _reachable_support(self) -> SubjectModel.Config:
            # a vote fraction is at most 1, plus the frame's own-label weight: a higher bar keeps no label
            if self.tracklet_min_support > 1 + self.tracklet_own_weight:
                raise ValueError(f"tracklet_min_support ({self.tracklet_min_support}) must not exceed 1 + "
                                 f"tracklet_own_weight ({1 + self.tracklet_own_weight})")
            return self

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Artifact]:
        frames: Frames = inputs["frames"]
        blobs: Blobs = inputs["blobs"]
        scene: Scene | None = inputs.get("scene")
        return {"markers": identify(frames, blobs, scene, ctx, self.config, tracker=None)}


def centroid_rays(cen: np.ndarray, ctx: StageContext, offset_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted rays (X/Z, Y/Z), each (T, B), of the centroids (NaN centroids: the ray of pixel 0):
    computed once per trial, as every depth rule places the same centroids."""
    return pixel_rays(np.nan_to_num(cen[..., 0]), np.nan_to_num(cen[..., 1]), ctx.trial.intrinsics, offset_px)


def points_on_rays(rays: tuple[np.ndarray, np.ndarray], z_mm: np.ndarray) -> np.ndarray:
    """Camera points (T, B, 3) m at depth z (mm; NaN -> NaN) on the rays of :func:`centroid_rays`."""
    xu, yu = rays
    z = z_mm / 1000.0
    return np.stack([xu * z, yu * z, z], axis=-1)


def floor_frame(pos: np.ndarray, roi: dict | None) -> np.ndarray:
    """(s, w, h) floor coordinates; without a walkway model: s = X, w = Z, h = height above the lowest point."""
    if roi is not None:
        return to_floor_coords(roi, pos)
    y = pos[..., 1]
    low = np.nanpercentile(y, 99) if np.isfinite(y).any() else 0.0
    return np.stack([pos[..., 0], pos[..., 2], low - y], axis=-1)


def identify(frames: Frames, blobs: Blobs, scene: Scene | None, ctx: StageContext, cfg, tracker=None) -> Markers:
    """The whole identify pipeline (steps 1-5); ``tracker`` replaces steps 4-5 for frames after seeding."""
    cen = np.asarray(blobs.centroid_px, np.float64)
    t_n = cen.shape[0]
    if frames.depth.shape[0] != t_n:
        raise ValueError(f"trial {ctx.trial.trial_id}: blobs have {t_n} frames but the frames have "
                         f"{frames.depth.shape[0]}")
    rad = np.asarray(blobs.radius_px, np.float64)
    score = np.asarray(blobs.score, np.float64)
    if cen.shape[1] == 0:  # no blob slots at all: one empty slot keeps the indexing uniform
        cen = np.full((t_n, 1, 2), np.nan)
        rad = np.full((t_n, 1), np.nan)
        score = np.zeros((t_n, 1))
    ok = np.isfinite(cen[..., 0])
    rate = ctx.trial.frame_rate_hz
    ok &= ~static_candidates(cen, ok, int(cfg.static_max_s * rate), cfg.static_tol_px)
    floor = floor_mask(scene, frames.depth.shape[1:], ctx.trial.intrinsics, cfg.floor_margin_m, cfg.floor_min_pixels,
                       cfg.pixel_offset_px)
    depths = restore_depths(frames.depth, cen, rad, ok, ctx.trial.depth_unit_mm, max_half_px=cfg.max_window_half_px,
                            grow_px=cfg.grow_delta_px, gap_mm=cfg.cluster_gap_mm, min_weight_frac=cfg.min_cluster_weight,
                            body_span_mm=cfg.body_span_mm, window_mm=cfg.hip_window_mm,
                            near_quantile=None if cfg.near_quantile < 0 else cfg.near_quantile, floor=floor)
    near = depths["ring"] if cfg.depth_method == "ring-median" else depths["near"]
    if cfg.near_fallback_mm > 0:
        # step 2c: the near cluster lies well behind the nearest surface around the marker when
        # the marker's own surface holds too little of the window to be a cluster (a heel or toe at
        # the silhouette): the marker is on that nearest surface
        near = np.where(near - depths["nearest"] > cfg.near_fallback_mm, depths["nearest"], near)
    ok &= np.isfinite(near)
    rays = centroid_rays(cen, ctx, cfg.pixel_offset_px)

    def points(z_mm: np.ndarray) -> np.ndarray:
        return points_on_rays(rays, z_mm)

    pos_near = points(near)
    band = cfg.stature_thigh_band_cost_m if cfg.stature_thigh_band_cost_m > 0 else None
    roi = scene_roi_params(scene)
    if roi is not None:
        # a marker at the silhouette has mostly background around it: where the near cluster lies
        # outside the walkway, the nearest surface (10th percentile of the window) stands in
        pos_nearest = points(depths["nearest"])
        swap = ~roi_contains(roi, pos_near) & roi_contains(roi, pos_nearest)
        near = np.where(swap, depths["nearest"], near)
        pos_near = np.where(swap[..., None], pos_nearest, pos_near)
        if cfg.float_window_px > 0:
            # step 2b: a wand marker has only background in its window; its limb's surface, found
            # in a wider window, stands in for every depth rule
            ring0 = np.where(np.isfinite(depths["ring"]), depths["ring"], near)
            lost = ok & ~roi_contains(roi, pos_near) & ~roi_contains(roi, points(ring0))
            if lost.any():
                z_f = wide_nearest_depth(frames.depth, cen, rad, lost, ctx.trial.depth_unit_mm,
                                         max_half_px=cfg.max_window_half_px, grow_px=cfg.grow_delta_px,
                                         widen_px=cfg.float_window_px, floor=floor)
                pos_f = points(z_f)
                take = lost & roi_contains(roi, pos_f)
                again = lost & ~take
                if cfg.float_retry_px > 0 and again.any():
                    # version 1.21: the limb's edge filled less than the nearest surface's 10 % of that
                    # window (a wand marker standing farther off its limb); a wider window reaches more of it
                    z_g = wide_nearest_depth(frames.depth, cen, rad, again, ctx.trial.depth_unit_mm,
                                             max_half_px=cfg.max_window_half_px, grow_px=cfg.grow_delta_px,
                                             widen_px=cfg.float_window_px + cfg.float_retry_px, floor=floor)
                    pos_g = points(z_g)
                    found = again & roi_contains(roi, pos_g)
                    z_f = np.where(found, z_g, z_f)
                    pos_f = np.where(found[..., None], pos_g, pos_f)
                    take |= found
                depths = {key: np.where(take, z_f, v) for key, v in depths.items()}
                near = np.where(take, z_f, near)
                pos_near = np.where(take[..., None], pos_f, pos_near)
    ring = np.where(np.isfinite(depths["ring"]), depths["ring"], near)
    pos_ring = points(ring)
    # the ring median where it is known and, with a scene, inside the walkway (versions 1.5-1.6)
    ring_usable = np.isfinite(depths["ring"])
    if roi is not None:
        ring_in_roi = roi_contains(roi, pos_ring)
        ok &= roi_contains(roi, pos_near) | ring_in_roi
        ring_usable &= ring_in_roi
    fc_ring = floor_frame(pos_ring, roi)

    # walking direction: drift of the candidates along s
    tt = np.broadcast_to(np.arange(t_n)[:, None], ok.shape)
    direction = 1.0
    if ok.sum() > 10:
        slope = np.polyfit(tt[ok], fc_ring[..., 0][ok], 1)[0]
        direction = 1.0 if slope >= 0 else -1.0
    sign = np.array([direction, 1.0, 1.0])
    if cfg.labelling_depth == "rules" and ok.any():
        # pass 1: marker heights hardly depend on the depth estimate, so a first model from the
        # ring median tells which candidates sit at hip / femur height (far-window rule); all
        # others take the near rule (the right side faces the camera: nothing lies in front)
        w0 = body_midline(fc_ring, ok, cfg.near_group_m, cfg.midline_offset_m)
        h0 = estimate_heights(fc_ring, ok, fc_ring[..., 1] < w0, ctx.trial.subject_model, band,
                              cfg.stature_knee_support_frac)
        hexp = np.array([h0[j] for j in range(7)])
        zone = np.abs(fc_ring[..., 2][..., None] - hexp).argmin(axis=-1)
        far_zone = np.isin(zone, (1, 2)) & np.isfinite(depths["far"])
        z_thigh = depths["far"]
        if cfg.thigh_labelling_depth != "far-window":
            # version 1.5: where the thighs overlap in the image the far window reaches the other
            # thigh (the near thigh's marker took the far thigh's depth, and the far thigh's marker
            # the near thigh's): the labeller sees the depth of most of the window instead
            if cfg.thigh_labelling_depth == "ring-median":
                alt, use = depths["ring"], ring_usable
            else:
                alt = depths["dominant"]
                use = np.isfinite(alt)
                if roi is not None:
                    use &= roi_contains(roi, points(alt))
            z_thigh = np.where(use, alt, z_thigh)
        pos_lab = points(np.where(far_zone, z_thigh, near))
    else:
        key = {"rules": "near", "near": "near", "ring-median": "ring", "dominant": "dominant"}[cfg.labelling_depth]
        pos_lab = pos_near if key == "near" else points(depths[key])
    fc = floor_frame(pos_lab, roi)
    fwd = fc * sign
    w_mid: float | np.ndarray = body_midline(fc, ok, cfg.near_group_m, cfg.midline_offset_m) if ok.any() else 0.0
    w_col = w_mid  # the midplane against (T, B) arrays
    if cfg.midline_drift and ok.any():
        # the midplane follows the path's lateral drift, per frame (T,)
        w_drift = body_midline_drift(fc, ok, cfg.near_group_m, cfg.midline_offset_m)
        w_mid, w_col = w_drift, w_drift[:, None]
    right = fc[..., 1] < w_col
    model = (estimate_model(fwd, ok, right, pos_lab, ctx.trial.subject_model, cfg.foot_knee_frac, band,
                            cfg.stature_knee_support_frac) if ok.any() else None)
    lab = np.full((t_n, 14), -1, np.int64)  # blob index per label
    conf = np.zeros((t_n, 14))
    ts = np.asarray(frames.timestamp_us, np.int64)
    time_s = (ts - ts[0]) / 1e6 if t_n else np.zeros(0)
    if model is not None:
        camera = floor_frame(np.zeros((1, 3)), roi)[0] * sign if roi is not None else None
        camera_fc = camera if cfg.foot_label_planes else None
        # version 1.17: the far shoulder label's height up to the far shoulder's plane
        h_far = (far_plane_heights(fwd, camera, w_col + cfg.far_shoulder_plane_m)
                 if camera is not None and cfg.far_shoulder_plane_m > 0 else None)
        feet_of: list[np.ndarray | None] = []
        image_wh = (int(frames.depth.shape[2]), int(frames.depth.shape[1]))  # (width, height) px
        edge_zones = None
        if cfg.border_foot_cost > 0 and model.get("HT"):  # version 1.31
            edge_zones = border_foot_zones(cen[..., 0], pos_lab[..., 2], float(model["HT"]), ctx.trial.intrinsics.fx,
                                           image_wh[0], _camera_direction(roi, direction) == "+X")
        fwd_lab = label_frames(ok, fwd, right, pos_lab, model, w_mid, cfg, lab, conf, score, camera_fc, feet_of,
                               h_far, edge_zones)
        lab_frame = lab.copy()  # the per-frame labels, a hint for the entry back-tracking
        steady = None
        if cfg.tracklet_voting and tracker is None:
            tracks: list[np.ndarray] = []  # forward and backward tracklets: step 4c keeps their labels
            lab, conf, tid = tracklet_vote(lab, conf, cen, ok, score, time_s, cfg, tracks)
            if cfg.fill_feet:
                fill_unlabelled_feet(lab, conf, ok, fwd, model, w_mid, cfg, score, fwd_lab, feet_of, edge_zones)
            if cfg.extend_labels:
                new = extend_labels(lab, cen, ok, time_s, gate_px=cfg.tracklet_gate_px, coast=cfg.extend_coast_frames)
                added = (new >= 0) & (lab < 0)
                conf = np.where(added, 0.5 * np.take_along_axis(score, np.maximum(new, 0), axis=1), conf)
                lab = new
            # step 4e's frames: from the entry anchor up to the exit's, as step 4c finds them
            span_lo = entry_anchor(lab, cfg.entry_anchor_frames)
            if cfg.entry_backtrack:
                lab, conf = backtrack_entry(lab, conf, lab_frame, cen, ok, score, time_s, cfg, tids=tracks)
            span_hi = t_n - entry_anchor(lab[::-1], cfg.entry_anchor_frames)
            if cfg.exit_track:
                lab, conf = backtrack_entry(lab, conf, lab_frame, cen, ok, score, time_s, cfg, exit_=True, tids=tracks,
                                             image_wh=image_wh if cfg.exit_release_outside else None)
            if cfg.short_track_check:  # version 1.13
                new = short_track_check(lab, cen, ok, time_s, tid, (span_lo, span_hi), cfg.short_track_gate_px,
                                        cfg.short_track_margin_px, cfg.short_track_rel,
                                        backward=cfg.short_track_backward)
                moved = (new != lab) & (new >= 0)
                conf = np.where(moved, 0.5 * np.take_along_axis(score, np.maximum(new, 0), axis=1),
                                np.where(new >= 0, conf, 0.0))
                lab = new
            if cfg.relabel_protect_frames > 0:
                steady = tracklet_steady(lab, tid, cfg.relabel_protect_frames)
        if tracker is not None:
            tracker(lab, conf, ok, pos_lab, score)
        elif cfg.relabel:
            relabel_with_bezier(lab, conf, ok, pos_lab, cfg, steady, cen, time_s)
    # final positions with the marker-dependent depth rules
    far = depths["ring"] if cfg.depth_method == "ring-median" else depths["far"]
    if cfg.far_window_max_dev_mm > 0:
        # version 1.5: a far window off the ring median by more than this reached the other thigh;
        # 1.6: not where the ring median lies outside the walkway (a marker on a thigh wand has
        # mostly background around it, 0.6-1 m behind)
        off = (np.abs(far - depths["ring"]) > cfg.far_window_max_dev_mm) & ring_usable
        far = np.where(off, depths["ring"], far)
    pos_far = points(far)
    position = np.full((t_n, 14, 3), np.nan)
    centroid = np.full((t_n, 14, 2), np.nan, np.float32)
    for j in range(14):
        has = lab[:, j] >= 0
        idx = np.maximum(lab[:, j], 0)
        far_rule = j in FAR_RULE or (cfg.shoulder_rule == "far" and j in (0, 7))
        src = pos_far if far_rule else pos_near
        p = src[np.arange(t_n), idx]
        if far_rule:  # fall back to the near rule where the far window found nothing
            p = np.where(np.isfinite(p), p, pos_near[np.arange(t_n), idx])
        position[has, j] = p[has]
        centroid[has, j] = cen[np.arange(t_n), idx][has]
    if cfg.depth_method == "sphere-centre":
        position = along_ray(position, cfg.sphere_direction * cfg.marker_diameter_m / 2)
    # frontal model: markers not on the limb's camera-facing surface sit deeper than the surface
    # around them (posterior heel marker: half a foot width; acromion: medial of the deltoid)
    offsets = frontal_offsets(cfg.frontal_offsets_m, ctx.trial.subject_model)
    for j, name in enumerate(LABELS):
        off = offsets.get(name[2:], 0.0)
        if off:
            position[:, j] = along_ray(position[:, j], off)
    if cfg.far_plane_max_dev_mm > 0 and roi is not None:
        # version 1.8: a far-leg marker restored on the near leg (legs crossing) goes back onto
        # its own lateral plane along its ray (stages.common.side_planes)
        side = far_side(position, list(LABELS))
        if side is not None:
            cols = [j for j, name in enumerate(LABELS) if name.startswith(f"{side}_")]
            position, _moved = snap_to_side_plane(position, roi, cols, cfg.far_plane_max_dev_mm / 1000.0,
                                                  drift=cfg.far_plane_drift)
            # the switch first (0 = version 1.26 for every trial), then the trial's measured separation
            sep = (float(ctx.trial.subject_model.get("shoulder_separation_m") or cfg.far_shoulder_separation_m)
                   if cfg.far_shoulder_separation_m > 0 else 0.0)
            near_side = "L" if side == "R" else "R"
            position, _moved = snap_far_shoulder(position, roi, LABELS.index(f"{side}_SHO"),
                                                 LABELS.index(f"{near_side}_SHO"),
                                                 sep, cfg.far_plane_max_dev_mm / 1000.0, drift=cfg.far_plane_drift)
    found = np.isfinite(position[..., 0])
    conf = np.where(found, conf, 0.0)
    valid = found[:, :7].sum(axis=1) >= cfg.min_valid_markers
    gaps = find_gaps(found, time_s)
    cam_dir = _camera_direction(roi, direction)
    return Markers(labels=list(LABELS), time_s=time_s, position_m=position, centroid_px=centroid,
                   confidence=conf.astype(np.float32), filled=np.zeros((t_n, 14), bool), valid=valid,
                   frame="camera", vertical_axis="-Y", progression_axis=cam_dir, gaps=gaps)


def _camera_direction(roi: dict | None, direction: float) -> str:
    ax = np.asarray(roi["walk_axis"]) if roi is not None else np.array([1.0, 0.0, 0.0])
    return "+X" if ax[0] * direction >= 0 else "-X"


def label_frames(ok, fwd, right, pos, model, w_mid, cfg, lab, conf, score, camera_fc=None,
                 feet_out: list | None = None, h_far: np.ndarray | None = None,
                 edge_zones: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray | None:
    """Subject-model labelling (step 4) of every frame (writes ``lab`` / ``conf``).

    Frames are independent in this step, so it runs in three passes over the trial: the upper
    body (:func:`label_upper_joint_batch` for all frames at once, or :func:`label_upper` per side),
    the D0-D2 validation per frame, then the feet of all frames with the same number of foot
    candidates together (:func:`label_feet_batch`). Each frame gets exactly the labels the
    frame-by-frame functions give it. With ``camera_fc`` (the camera centre in ``fwd``'s coordinates;
    version 1.10) the feet are labelled again on the foot labels' planes
    (:func:`foot_label_planes` of the first labelling, :func:`label_plane_coords`), whose
    coordinates (T, B, 6, 3) are returned (None without ``camera_fc``); with ``cfg.foot_plane_drift``
    the planes follow the path's lateral drift (version 1.11). ``feet_out``, a list, receives each
    frame's foot candidates (:func:`_foot_candidates`, None where there are none). ``h_far`` (T, B):
    the candidates' heights at the far shoulder's plane (:func:`far_plane_heights`, version 1.17) for
    the joint upper-body labelling; None = version 1.16. ``edge_zones`` ((T, B) bool x 2): the
    candidates near the image's side edges (:func:`border_foot_zones`, version 1.31; charged
    ``cfg.border_foot_cost`` by the foot labelling); None = version 1.30.
    """
    t_n = ok.shape[0]
    feet_of: list[np.ndarray | None] = [None] * t_n
    joint: dict[int, list[tuple[int, np.ndarray]]] = {}  # upper candidate count -> (frame, candidates)
    for t in range(t_n):
        sel = np.flatnonzero(ok[t])
        if len(sel) == 0:
            continue
        h = fwd[t, sel, 2]
        upper = sel[h >= model["foot_max_m"]]
        feet_of[t] = _lowest_feet(sel, h, model["foot_max_m"])
        # upper body: both sides jointly (height, side, segment lengths), or each side by height
        if cfg.upper_labelling == "joint" and len(upper) <= 8:
            if len(upper):
                joint.setdefault(len(upper), []).append((t, upper))
            continue
        for side, base in ((True, 0), (False, 7)):
            cand = upper[right[t, upper] == side]
            for b, j in zip(cand, label_upper(fwd[t, cand, 2], model["heights_m"], cfg.upper_gate_m), strict=True):
                if j >= 0 and lab[t, base + j] < 0:
                    lab[t, base + j] = b
                    conf[t, base + j] = score[t, b]
    for batch in joint.values():
        ts = np.array([job[0] for job in batch])[:, None]
        upper = np.stack([job[1] for job in batch])
        labels = label_upper_joint_batch(fwd[ts, upper], model, w_mid if np.ndim(w_mid) == 0 else w_mid[ts[:, 0]],
                                         cfg.upper_gate_m,
                                         h_far=None if h_far is None else h_far[ts, upper])
        r, c = np.nonzero(labels >= 0)
        jl = labels[r, c]
        col = np.where(jl < 4, jl, 7 + (jl - 4))  # joint label -> marker column
        lab[ts[r, 0], col] = upper[r, c]
        conf[ts[r, 0], col] = score[ts[r, 0], upper[r, c]]
    if feet_out is not None:
        feet_out.extend(feet_of)
    _validate_distances(lab, conf, pos, model, cfg.distance_tol)
    jobs = _foot_batches(_foot_jobs(fwd, lab, model, w_mid, cfg, feet_of), fwd)
    _label_feet_jobs(jobs, fwd, model, cfg, lab, conf, score, None, edge_zones)
    if camera_fc is not None:
        planes = foot_label_planes(fwd, lab, drift=cfg.foot_plane_drift)
        fwd_lab = label_plane_coords(fwd, planes, camera_fc)
        lab[:, FOOT_COLUMNS] = -1
        conf[:, FOOT_COLUMNS] = 0.0
        _label_feet_jobs(jobs, fwd, model, cfg, lab, conf, score, fwd_lab, edge_zones)
    return fwd_lab if camera_fc is not None else None


def _foot_batches(jobs, fwd) -> list[dict[str, Any]]:
    """:func:`_foot_jobs` as :func:`label_feet_batch`'s arrays per candidate count (frames ``ts`` (F, 1),
    candidates ``feet`` (F, k), their floor coordinates, ``w_mid``, knees and a ``shared`` cache),
    built once for both labellings of :func:`label_frames`."""
    out = []
    for batch in jobs.values():
        ts = np.array([job[0] for job in batch])[:, None]
        feet = np.stack([job[1] for job in batch])
        out.append({"ts": ts, "feet": feet, "fc": fwd[ts, feet], "w_mid": np.array([job[2] for job in batch], np.float64),
                    "knee_r": np.stack([job[3] for job in batch]), "knee_l": np.stack([job[4] for job in batch]),
                    "shared": {}})
    return out


def _label_feet_jobs(jobs, fwd, model, cfg, lab, conf, score, fwd_lab, edge_zones=None) -> None:
    """Foot labels of :func:`_foot_batches` (in place), on the label planes' coordinates ``fwd_lab``
    (T, B, 6, 3) if given, with the image-edge zones ``edge_zones`` ((T, B) bool x 2) if given."""
    for job in jobs:
        ts, feet = job["ts"], job["feet"]
        labels, _ = label_feet_batch(job["fc"], model, job["w_mid"], job["knee_r"], job["knee_l"],
                                     far_lateral_cost=cfg.far_lateral_cost, toe_behind_cost=cfg.toe_behind_cost,
                                     edge_zones=None if edge_zones is None else (edge_zones[0][ts, feet],
                                                                                 edge_zones[1][ts, feet]),
                                     edge_cost=cfg.border_foot_cost,
                                     fc_labels=None if fwd_lab is None else fwd_lab[ts, feet],
                                     heel_knee_cost=cfg.heel_knee_cost, shared=job["shared"])
        col = np.where(labels < 3, 4 + labels, 11 + (labels - 3))  # foot label -> marker column
        lab[ts, col] = feet
        conf[ts, col] = score[ts, feet]


def _foot_candidates(ok: np.ndarray, fwd: np.ndarray, model: dict[str, Any], t: int) -> np.ndarray | None:
    """Foot candidates of frame t: the (up to) 6 lowest below the model's foot height."""
    sel = np.flatnonzero(ok[t])
    return _lowest_feet(sel, fwd[t, sel, 2], model["foot_max_m"])


def _lowest_feet(sel: np.ndarray, h: np.ndarray, foot_max_m: float) -> np.ndarray | None:
    """Of candidates ``sel`` at heights ``h`` (m), the (up to) 6 lowest below ``foot_max_m``, else None."""
    low = h < foot_max_m
    return sel[low][np.argsort(h[low])][:6] if low.any() else None


def _foot_jobs(fwd: np.ndarray, lab: np.ndarray, model: dict[str, Any], w_mid: float | np.ndarray, cfg,
               feet_of: list[np.ndarray | None]) -> dict[int, list[tuple[int, np.ndarray, float, np.ndarray,
                                                                          np.ndarray]]]:
    """Foot-labelling jobs per candidate count: (frame, candidates, left-foot boundary w, right and
    left sagittal knee positions) from the frame's knee labels in ``lab``; ``w_mid`` (m) one for all
    frames or (T,) one per frame."""
    nan2 = np.full(2, np.nan)
    jobs: dict[int, list[tuple[int, np.ndarray, float, np.ndarray, np.ndarray]]] = {}
    for t, feet in enumerate(feet_of):
        if feet is None:
            continue
        # left foot placement: beyond the right knee (this frame's, else the trial's)
        knee_w = float(fwd[t, lab[t, 3], 1]) if lab[t, 3] >= 0 else model.get("knee_w_m")
        w_t = float(np.asarray(w_mid)[t] if np.ndim(w_mid) else w_mid)  # the frame's midplane (midline_drift: per frame)
        w_feet = w_t if knee_w is None or not np.isfinite(knee_w) else knee_w + cfg.foot_midline_offset_m
        # sagittal knee positions (forward, h) of both sides; NaN = not labelled in this frame
        # (labelled candidates have finite floor coordinates, so NaN means "unknown" only)
        kr, kl = (fwd[t, lab[t, j]][[0, 2]] if lab[t, j] >= 0 else nan2 for j in (3, 10))
        jobs.setdefault(len(feet), []).append((t, feet, w_feet, kr, kl))
    return jobs


def fill_unlabelled_feet(lab: np.ndarray, conf: np.ndarray, ok: np.ndarray, fwd: np.ndarray,
                         model: dict[str, Any], w_mid: float | np.ndarray, cfg, score: np.ndarray,
                         fwd_lab: np.ndarray | None = None, candidates: list[np.ndarray | None] | None = None,
                         edge_zones: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Version 1.2: foot candidates the tracklet vote left without a label (in place).

    The vote drops a one-frame tracklet's label where a longer tracklet claims it (the first
    frames of a trial, a foot marker reappearing), and the candidate stays unlabelled although a
    foot label of that frame is free. The foot model labels the frame's foot candidates again
    with the voted labels fixed (a prior of -100 on each voted label, +100 on giving another
    candidate a taken label) and the unlabelled candidates take their free labels. ``candidates``: the
    frames' :func:`_foot_candidates` when the caller has them (:func:`label_frames`' ``feet_out``).
    ``edge_zones``: as :func:`label_frames` (version 1.33; the labelling charges the image-edge terms
    of ``cfg.border_foot_cost`` here too)."""
    t_n = lab.shape[0]
    col_of = np.array([4, 5, 6, 11, 12, 13])
    feet_of: list[np.ndarray | None] = [None] * t_n
    for t in range(t_n):
        feet = _foot_candidates(ok, fwd, model, t) if candidates is None else candidates[t]
        if feet is None:
            continue
        held = lab[t, col_of]
        # (sets: np.isin costs ~50 us on arrays this small)
        have = set(feet.tolist())
        if have <= set(held.tolist()) or (held >= 0).all() or have <= set(lab[t].tolist()):
            continue
        feet_of[t] = feet
    for batch in _foot_jobs(fwd, lab, model, w_mid, cfg, feet_of).values():
        ts = np.array([job[0] for job in batch])
        feet = np.stack([job[1] for job in batch])
        held = lab[ts][:, col_of]  # (F, 6) candidate per foot label
        mine = feet[:, :, None] == held[:, None, :]  # (F, k, 6)
        taken = (held >= 0)[:, None, :] & ~mine
        elsewhere = np.isin(feet, lab[ts][:, [j for j in range(14) if j not in col_of]].reshape(len(ts), -1))
        prior = np.where(mine, -100.0, np.where(taken, 100.0, 0.0))
        labels, _ = label_feet_batch(fwd[ts[:, None], feet], model, np.array([job[2] for job in batch], np.float64),
                                     np.stack([job[3] for job in batch]), np.stack([job[4] for job in batch]),
                                     far_lateral_cost=cfg.far_lateral_cost, prior=prior,
                                     toe_behind_cost=cfg.toe_behind_cost,
                                     fc_labels=None if fwd_lab is None else fwd_lab[ts[:, None], feet],
                                     heel_knee_cost=cfg.heel_knee_cost,
                                     edge_zones=None if edge_zones is None else (edge_zones[0][ts[:, None], feet],
                                                                                 edge_zones[1][ts[:, None], feet]),
                                     edge_cost=cfg.border_foot_cost)
        for f, t in enumerate(ts):
            for i, b in enumerate(feet[f]):
                col = int(col_of[labels[f, i]])
                if not mine[f, i].any() and not elsewhere[f, i] and lab[t, col] < 0:
                    lab[t, col] = b
                    conf[t, col] = 0.5 * score[t, b]


def _validate_distances(lab: np.ndarray, conf: np.ndarray, pos: np.ndarray, model: dict[str, Any],
                        tol: float) -> None:
    """D0-D2 validation of the upper-body labels of all frames (in place): both labels of a pair
    whose 3-D distance is off the model by more than ``tol`` (relative) get half confidence."""
    rows = np.arange(lab.shape[0])
    for base in (0, 7):
        for (a, b), key in (((0, 1), "D0"), ((1, 2), "D1"), ((2, 3), "D2")):
            ia, ib = lab[:, base + a], lab[:, base + b]
            both = (ia >= 0) & (ib >= 0)
            d = np.linalg.norm(pos[rows, np.maximum(ia, 0)] - pos[rows, np.maximum(ib, 0)], axis=-1)
            bad = both & (np.abs(d - model[key]) > tol * model[key])
            conf[bad, base + a] *= 0.5
            conf[bad, base + b] *= 0.5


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


def find_gaps(found: np.ndarray, time_s: np.ndarray) -> list[dict[str, Any]]:
    """Unfilled gaps (runs of missing samples inside each marker's observed span): marker, start_s, end_s."""
    gaps: list[dict[str, Any]] = []
    for j, name in enumerate(LABELS):
        f = found[:, j]
        idx = np.flatnonzero(f)
        if len(idx) < 2:
            continue
        inner = ~f[idx[0]:idx[-1] + 1]
        if not inner.any():
            continue
        d = np.diff(np.concatenate([[0], inner.astype(np.int8), [0]]))
        for s, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
            gaps.append({"marker": name, "start_s": float(time_s[idx[0] + s]), "end_s": float(time_s[idx[0] + e - 1])})
    return gaps
