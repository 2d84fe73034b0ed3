"""Identify stage of the method: depth restoration and subject-model labelling (paper, Section II-C).

Steps (plain numpy functions: the upper-body model in
:mod:`kinegait.stages.common.upper_body_model`, the foot triangle model in
:mod:`kinegait.stages.common.foot_model`, the Bezier relabelling in
:mod:`kinegait.stages.common.bezier_relabel`, the other steps' modules named below; this module
holds the plugin, its Config and the orchestration, :func:`identify`):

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
2e. **Lateral outliers** (ours, version 1.36, ``lateral_median_s``, ``lateral_median_min_dev_mm``;
   after 2d): a labelled point whose lateral floor coordinate w lies more than
   ``lateral_median_min_dev_mm`` from the running median of its marker's w over +-
   ``lateral_median_s`` moves along its ray onto that median
   (:func:`~kinegait.stages.common.side_planes.running_lateral_median`,
   :func:`~kinegait.stages.common.side_planes.onto_lateral_planes`; a Hampel-type filter with a
   fixed threshold). A marker's w changes by centimetres over a stance or a swing; the restored
   depth jumps by 8-15 mm for a frame or two as the surface around the marker changes (a heel
   landing on the floor). Off the image centre a depth error moves the point along the walk too
   (by (u - cx) / fx of it: x 0.7 at the image edge), so a landing heel near the exit looked
   8-15 mm behind its place and its heel strike came ~20 ms early. The centroid, i.e. the ray, is
   kept. Smaller deviations stay: in the renders of real walks a foot's or thigh's real lateral
   motion within the window is a few millimetres off the median (every point moved: 3-D medians
   0.3-1.5 mm larger).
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
   Version 1.17 (ours, ``far_shoulder_plane_m``,
   :func:`~kinegait.stages.common.upper_body_model.far_plane_heights`): the far-side shoulder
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
   the lateral plane of the label it would get
   (:func:`~kinegait.stages.common.foot_model.foot_label_planes`: medians of the first
   labelling): near the image edge the rays are oblique, and a far-foot marker restored on the near
   foot's surface looked centimetres behind its own foot. Version 1.11: the planes follow the path's
   lateral drift (a robust line in time, ``foot_plane_drift``; a real walk drifted 0.12 m across the
   walkway, and its feet moved onto the trial-median plane misfitted the triangle), and a heel label
   whose foot has no ankle label pays its knee-heel distance misfit where the knee is known
   (``heel_knee_cost``), as the ankle label pays the shank's: calling a present ankle the heel, with
   the ankle label left empty, escaped the shank term when the heel was out of view.
   Version 1.31 (``border_foot_cost``, :func:`~kinegait.stages.common.foot_model.border_foot_zones`): a
   foot crossing the image's side
   edge shows its front first (entering) and its back last (leaving); within one foot length of the
   edge the subject comes from a heel label whose foot has no toe label costs ``border_foot_cost``
   (its toe would lie in view), and within one foot length of the edge it walks to a toe label whose
   foot has no heel label (a lone far toe at the entry was labelled heel by the far-foot visibility
   prior for 12 frames, and the vote then kept that label over its whole stance).
   Version 1.34 (``foot_plane_boundary``,
   :func:`~kinegait.stages.common.foot_model.near_foot_boundary_offset`): in the second foot
   labelling the near foot's lateral labels are charged only beyond the midpoint between the first
   labelling's near and far lateral foot planes (the trial's median offset from the near knee,
   clipped to ``foot_midline_offset_m`` .. ``foot_plane_boundary_max_m``); the far foot's keep the
   knee + ``foot_midline_offset_m`` boundary, and between the two the lateral position does not
   decide. Real feet sit farther inside the knee than the generated ones (the captures' ankle and
   toe markers lie 0-6.6 cm medial of the knee marker; the s09 render's entering foot 10-11 cm beyond
   it): that foot's ankle and toe were labelled the far foot's.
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
   candidates left unlabelled take their frame's free foot labels
   (:func:`~kinegait.stages.common.foot_model.fill_unlabelled_feet`,
   ``fill_feet``; since version 1.37 first, where the far heel marker is missing, the far heel labels are
   cleared and labelled again with the far foot's visibility prior turned round:
   :func:`~kinegait.stages.common.foot_model.absent_far_heel_prior`, ``absent_heel_min_frames``) and a
   label missing in a frame is carried across an image tracklet break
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
   Version 1.35 (``tracklet_label_run_frames``,
   :func:`~kinegait.stages.common.label_repair.label_run_cuts`): a link is also cut where the per-frame
   labeller gave the tracklet's candidates one label for ``tracklet_label_run_frames`` frames and
   another for as many from the next frame on, and the candidate lies farther than
   ``tracklet_label_run_weak`` x the gate from the tracklet's prediction (a hemiparetic trial's far
   femur, hidden for 8 frames while the near one reappeared 8 px from its path, was labelled the near
   femur over those frames).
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
   track is not). Version 1.23 (``relabel_image_gate_px``,
   :func:`~kinegait.stages.common.bezier_relabel.on_image_track`): nor does a label
   whose candidate lies at its constant-velocity image prediction (within the gate, and no other
   label's prediction as near that candidate). Where the feet touch or pass, their image tracklets
   break (so 1.1 does not protect them) and a foot marker restored on the other foot's surface
   jumps in 3-D: step 5 moved correct labels onto the neighbouring marker or dropped them.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from kinegait.stages.common.bezier_relabel import relabel_with_bezier
from kinegait.stages.common.blobs import scene_roi_params
from kinegait.stages.common.camera import pixel_rays
from kinegait.stages.common.depth_restore import along_ray, floor_mask, restore_depths, wide_nearest_depth
from kinegait.stages.common.foot_model import (
    absent_far_heel_prior,
    border_foot_zones,
    fill_unlabelled_feet,
    label_all_feet,
    lowest_feet,
)
from kinegait.stages.common.label_repair import (
    backtrack_entry,
    entry_anchor,
    short_track_check,
    tracklet_steady,
    tracklet_vote,
)
from kinegait.stages.common.sagittal import MODEL_LABELS
from kinegait.stages.common.side_planes import (
    far_side,
    onto_lateral_planes,
    running_lateral_median,
    snap_far_shoulder,
    snap_to_side_plane,
)
from kinegait.stages.common.subject_estimate import (
    body_midline,
    body_midline_drift,
    estimate_heights,
    estimate_model,
)
from kinegait.stages.common.tracklets import extend_labels
from kinegait.stages.common.upper_body_model import (
    far_plane_heights,
    label_upper,
    label_upper_joint_batch,
    validate_distances,
)
from kinegait.stages.common.walkway import roi_contains, to_floor_coords
from pydantic import Field, field_validator, model_validator

from kinegait.artifacts import Artifact, Blobs, Frames, Markers, Scene
from kinegait.stage import IdentifyStage, StageConfig, StageContext

__all__ = [
    "LABELS",
    "SubjectModel",
    "find_gaps",
    "frontal_offsets",
    "identify",
    "label_frames",
    "static_candidates",
]

LABELS: list[str] = list(MODEL_LABELS)  # the method's markers, in the Markers' array order
FAR_RULE = {1, 2, 8, 9}  # hip and femur: T1 = Max(D1), T0 = T1 - W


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
    version = "1.37"  # 1.37: where the far heel marker is missing (a run between whole far-foot triangles with
    # >= 5 frames of the far ankle and toe without the heel: absent_far_heel_prior), its heel labels are labelled again
    # with the far foot's visibility prior turned round (absent_heel_min_frames): the s09 render's far ankle and toe, each
    # seen alone after its capture lost the heel marker, were called the heel at the exit (s09 11 -> 4 errors; the
    # other 129 trials of the sweep identical per trial; a generated walk losing its far heel marker 25 -> 0 heel labels);
    # 1.36: step 2e, a point over 8 mm off its marker's running lateral median (+-0.15 s)
    # moves along its ray onto it (labels unchanged): end to end on the 5 x 8 simulated cohorts heel-strike MAE
    # 6.1 -> 2.8 ms (healthy) and 6.9 -> 4.4 ms (hemiparetic), swing -2.06 (1.79) -> -0.82 (1.16) %;
    # 1.35: a tracklet is cut between two runs of per-frame labels joined by a weak link
    # (tracklet_label_run_frames, label_run_cuts): a hemiparetic trial's far femur took the near one's label for 8
    # frames; hemiparetic 172 -> 165 (S04_T08 17 -> 10), every other trial of 150 unchanged (min_run 3-5, weak
    # 0.3-0.6 give the same; 3 and 0.3 cost one development trial 12);
    # 1.34: the second foot labelling charges the near foot's lateral labels beyond the midpoint
    # of the first labelling's near and far lateral foot planes (foot_plane_boundary): the s09 render's entering foot,
    # 10-11 cm beyond the near knee, was labelled the far foot's; r8 211 -> 198 (s09 26 -> 11, BTS
    # 182 -> 184), hemiparetic 174 -> 172, development cohorts 77 -> 78 (one merged toe blob), held-out unchanged;
    # 1.33 (review fixes of 1.26-1.32; outputs of the 130 development trials unchanged): a candidate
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
        lateral_median_s: float = Field(
            0.15, ge=0.0, le=2.0,
            description="lateral smoothing (version 1.36, step 2e): after the far-side planes, a labelled point "
                        "farther than lateral_median_min_dev_mm from the median of its marker's lateral floor "
                        "coordinate over +- this time (whole frames) moves along its ray onto it, s; 0 = off (version "
                        "1.35). The restored depth jumps by 8-15 mm for a frame or two (a heel landing), which off the "
                        "image centre moves the point along the walk (x 0.7 at the image edge): a landing heel at "
                        "the exit looked 8-15 mm behind its true place")
        lateral_median_min_dev_mm: float = Field(
            8.0, ge=0.0, le=100.0,
            description="lateral smoothing (step 2e): only points whose lateral coordinate lies farther than this from "
                        "their running median move, mm; 0 = every point. A marker's real lateral motion within the "
                        "window (a foot's or thigh's rotation in a real walk) is a few mm off the median: with 0 the "
                        "renders of real walks had 3-D medians 0.3-1.5 mm larger; the restoration's jumps are 8-15 mm")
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
        absent_heel_min_frames: int = Field(
            5, ge=0, description="feet (version 1.37): a run of frames without the far foot's whole triangle (cut "
                                 "by the frames with it; also before the first and after the last) that holds at "
                                 "least this many frames of the far foot seen whole without its heel has lost its "
                                 "heel marker: its heel labels are labelled again with the far foot's visibility "
                                 "prior turned round (absent_far_heel_prior), frames; 0 = version 1.36")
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
        foot_plane_boundary: bool = Field(
            True, description="feet (version 1.34): in the second foot labelling (foot_label_planes) the near foot's "
                              "lateral labels are charged only beyond the midpoint of the first labelling's near and "
                              "far lateral foot planes (the trial's median offset from the near knee, at least "
                              "foot_midline_offset_m); the far foot's keep the knee + foot_midline_offset_m boundary. "
                              "False = version 1.33")
        foot_plane_boundary_max_m: float = Field(
            0.12, ge=0, description="feet (version 1.34): largest offset of the near foot's boundary from the near "
                                    "knee, m (the generated trials' midpoints lie at 0.07-0.09 m, real renders' at "
                                    "0.07-0.10 m); never below foot_midline_offset_m, whichever is set")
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
        tracklet_label_run_frames: int = Field(
            4, ge=0, le=20, description="tracklets (version 1.35, label_run_cuts): a tracklet is cut where the "
                                        "per-frame labeller gave its candidates one label for this many frames and "
                                        "another for as many from the next frame on, and the link between them is "
                                        "weak (tracklet_label_run_weak): two markers joined by one link (a far "
                                        "femur hidden, the near femur reappearing near its path: the vote called "
                                        "the far femur near for 8 frames); 0 = version 1.34")
        tracklet_label_run_weak: float = Field(
            0.5, gt=0, le=1, description="tracklets (version 1.35): a link is weak where its candidate lies farther "
                                         "than this x tracklet_gate_px from the tracklet's constant-velocity "
                                         "prediction")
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
        near_of: list[float] = []  # version 1.34: the near foot's boundary offset, if found
        fwd_lab = label_frames(ok, fwd, right, pos_lab, model, w_mid, cfg, lab, conf, score, camera_fc, feet_of,
                               h_far, edge_zones, near_of)
        lab_frame = lab.copy()  # the per-frame labels, a hint for the entry back-tracking
        steady = None
        if cfg.tracklet_voting and tracker is None:
            tracks: list[np.ndarray] = []  # forward and backward tracklets: step 4c keeps their labels
            lab, conf, tid = tracklet_vote(lab, conf, cen, ok, score, time_s, cfg, tracks)
            if cfg.fill_feet:
                # version 1.37: a lone far heel label where the heel marker is missing is labelled again
                heel_prior = (absent_far_heel_prior(lab, cfg.far_lateral_cost, cfg.absent_heel_min_frames)
                              if cfg.absent_heel_min_frames else None)
                if heel_prior is not None:
                    gone = heel_prior[:, 4] > 0
                    lab[gone, 12] = -1
                    conf[gone, 12] = 0.0
                fill_unlabelled_feet(lab, conf, ok, fwd, model, w_mid, cfg, score, fwd_lab, feet_of, edge_zones,
                                     near_of[0] if near_of else None, heel_prior)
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
    if cfg.lateral_median_s > 0 and roi is not None:
        # version 1.36 (step 2e): a point over lateral_median_min_dev_mm off its marker's running lateral
        # median moves along its ray onto it
        position = onto_lateral_planes(position, roi, running_lateral_median(position, roi, time_s,
                                                                             cfg.lateral_median_s),
                                       cfg.lateral_median_min_dev_mm / 1000.0)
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
                 edge_zones: tuple[np.ndarray, np.ndarray] | None = None,
                 near_out: list[float] | None = None) -> np.ndarray | None:
    """Subject-model labelling (step 4) of every frame (writes ``lab`` / ``conf``).

    Frames are independent in this step, so it runs in three passes over the trial: the upper
    body (:func:`~kinegait.stages.common.upper_body_model.label_upper_joint_batch` for all frames
    at once, or :func:`~kinegait.stages.common.upper_body_model.label_upper` per side), the D0-D2
    validation (:func:`~kinegait.stages.common.upper_body_model.validate_distances`), then the feet
    of all frames with the same number of foot candidates together
    (:func:`~kinegait.stages.common.foot_model.label_all_feet`). Each frame gets exactly the labels
    the frame-by-frame functions give it. With ``camera_fc`` (the camera centre in ``fwd``'s
    coordinates; version 1.10) the feet are labelled again on the foot labels' planes
    (:func:`~kinegait.stages.common.foot_model.foot_label_planes` of the first labelling,
    :func:`~kinegait.stages.common.foot_model.label_plane_coords`), whose coordinates (T, B, 6, 3)
    are returned (None without ``camera_fc``); with ``cfg.foot_plane_drift`` the planes follow the
    path's lateral drift (version 1.11). ``feet_out``, a list, receives each frame's foot candidates
    (:func:`~kinegait.stages.common.foot_model.lowest_feet`, None where there are none). ``h_far``
    (T, B): the candidates' heights at the far shoulder's plane
    (:func:`~kinegait.stages.common.upper_body_model.far_plane_heights`, version 1.17) for the joint
    upper-body labelling; None = version 1.16. ``edge_zones`` ((T, B) bool x 2): the candidates near
    the image's side edges (:func:`~kinegait.stages.common.foot_model.border_foot_zones`, version
    1.31; charged ``cfg.border_foot_cost`` by the foot labelling); None = version 1.30.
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
        feet_of[t] = lowest_feet(sel, h, model["foot_max_m"])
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
    validate_distances(lab, conf, pos, model, cfg.distance_tol)
    return label_all_feet(fwd, lab, conf, score, model, w_mid, cfg, feet_of, camera_fc, edge_zones, near_out)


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
