"""subject-model 1.26 (step 4c at the exit, ``exit_release_outside``): a label tracked out of the
image does not keep a candidate inside it beyond its gate; the candidate goes to the label whose
track reaches it. The exit is tracked as the entry of the reversed trial, so these tests track back
in time from the anchor (``START``) like :func:`backtrack_labels` does."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.tracklets import backtrack_labels
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

R_KNE, L_KNE = LABELS.index("R_KNE"), LABELS.index("L_KNE")
T_N, START = 4, 2
WH = (512, 424)


def _leaving_knee(far_knee_x: float) -> tuple[np.ndarray, ...]:
    """Near knee (candidate 0) at x 500 then 508 px: one frame on, its track is outside the 512 px wide
    image. Far knee (candidate 1) at 468, 470 px, then at ``far_knee_x``, alone in view, where the
    per-frame labels (``lab`` and the hint) call it the near knee."""
    time_s = np.arange(T_N) / 30.0
    cen = np.full((T_N, 2, 2), np.nan)
    cen[3, 0], cen[2, 0] = [500.0, 277.0], [508.0, 277.0]
    cen[3, 1], cen[2, 1] = [468.0, 276.0], [470.0, 276.0]
    cen[1, 1] = [far_knee_x, 278.0]
    ok = np.isfinite(cen[..., 0])
    lab = np.full((T_N, 14), -1, np.int64)
    lab[START:, R_KNE], lab[START:, L_KNE] = 0, 1
    lab[1, R_KNE] = 1
    return lab, cen, ok, time_s, lab.copy()


def test_far_knee_takes_its_candidate_back_from_the_knee_that_left() -> None:
    lab, cen, ok, time_s, hint = _leaving_knee(481.0)  # 9 px from its prediction, beyond its 8.6 px gate
    old = backtrack_labels(lab, cen, ok, time_s, START, hint=hint)
    assert old[1, R_KNE] == 1 and old[1, L_KNE] == -1  # version 1.25: the near knee's label kept it
    new = backtrack_labels(lab, cen, ok, time_s, START, hint=hint, image_wh=WH)
    assert new[1, L_KNE] == 1 and new[1, R_KNE] == -1
    assert np.array_equal(new[START:], lab[START:])
    assert np.array_equal(lab[1], hint[1])  # the input is not changed


def test_released_candidate_beyond_the_wider_gate_stays_unlabelled() -> None:
    lab, cen, ok, time_s, hint = _leaving_knee(490.0)  # 18 px: beyond 1.5 x the far knee's gate
    new = backtrack_labels(lab, cen, ok, time_s, START, hint=hint, image_wh=WH)
    assert new[1, R_KNE] == -1 and new[1, L_KNE] == -1
    assert np.array_equal(new, backtrack_labels(lab, cen, ok, time_s, START, hint=hint, image_wh=WH,
                                                release_gate_factor=1.5))
    wide = backtrack_labels(lab, cen, ok, time_s, START, hint=hint, image_wh=WH, release_gate_factor=2.5)
    assert wide[1, L_KNE] == 1


def test_label_tracked_out_keeps_a_candidate_within_its_gate() -> None:
    """A marker cut by the image's border has its centroid pulled inside: a candidate within the gate
    of the track's prediction outside the image may be that marker, and keeps its label, also where
    the assignment left the label unassigned (here: no per-frame label for it, 10 px from the
    prediction, inside the 10.4 px gate, so that leaving it costs less than taking it)."""
    lab, cen, ok, time_s, hint = _leaving_knee(481.0)
    cen[1, 0] = [506.0, 277.0]
    ok = np.isfinite(cen[..., 0])
    lab[1, R_KNE], lab[1, L_KNE] = 0, 1
    hint[1, R_KNE], hint[1, L_KNE] = -1, 1
    kw = {"hint": hint, "change_cost": 1.5, "skip_widened": False}
    new = backtrack_labels(lab, cen, ok, time_s, START, image_wh=WH, **kw)
    assert new[1, R_KNE] == 0 and new[1, L_KNE] == 1
    assert np.array_equal(new, backtrack_labels(lab, cen, ok, time_s, START, **kw))


def test_label_gone_out_of_the_image_does_not_come_back_on_the_far_knee() -> None:
    """subject-model 1.32 (``release_gone``): the near knee is tracked out of the image (frame 3), then
    coasts without a candidate (frame 2) and has no prediction left (frame 1), where the per-frame
    labels call the far knee, 7 px from its own prediction, the near one."""
    t_n, start = 6, 4
    time_s = np.arange(t_n) / 30.0
    cen = np.full((t_n, 2, 2), np.nan)
    cen[5, 0], cen[4, 0] = [500.0, 277.0], [508.0, 277.0]
    for t, x in ((5, 468.0), (4, 470.0), (3, 472.0), (2, 474.0)):
        cen[t, 1] = [x, 276.0]
    cen[1, 1] = [483.0, 276.0]  # 7 px beyond its prediction at 476
    ok = np.isfinite(cen[..., 0])
    lab = np.full((t_n, 14), -1, np.int64)
    lab[start:, R_KNE], lab[2:, L_KNE] = 0, 1
    lab[1, R_KNE] = 1
    hint = lab.copy()
    old = backtrack_labels(lab, cen, ok, time_s, start, hint=hint, image_wh=WH)
    assert old[1, R_KNE] == 1 and old[1, L_KNE] == -1  # version 1.31: the label with no prediction kept it
    new = backtrack_labels(lab, cen, ok, time_s, start, hint=hint, image_wh=WH, release_gone=True)
    assert new[1, L_KNE] == 1 and new[1, R_KNE] == -1
    assert np.array_equal(new[2:], old[2:])
    # without the image's size nothing is gone
    assert np.array_equal(backtrack_labels(lab, cen, ok, time_s, start, hint=hint, release_gone=True),
                          backtrack_labels(lab, cen, ok, time_s, start, hint=hint))


def test_released_candidate_is_not_handed_back_to_the_label_that_left() -> None:
    """subject-model 1.33: the far knee 13 px from the near knee's prediction outside the image, beyond
    its 10.4 px gate but within 1.5 x of it, and 31 px from its own: released, it stays unlabelled
    (1.26-1.32 gave it back to the near knee, which had no better claim than before)."""
    lab, cen, ok, time_s, hint = _leaving_knee(503.0)
    new = backtrack_labels(lab, cen, ok, time_s, START, hint=hint, image_wh=WH)
    assert new[1, R_KNE] == -1 and new[1, L_KNE] == -1


def _gone_knee(t_n: int = 6, start: int = 4) -> tuple[np.ndarray, ...]:
    """The near knee (candidate 0) at x 500 then 508 px, tracked out of the image from frame 3 on; a
    shoulder far away (candidate 2) is in every frame; in frame 1 the vote put the near knee on
    candidate 1."""
    time_s = np.arange(t_n) / 30.0
    cen = np.full((t_n, 3, 2), np.nan)
    cen[5, 0], cen[4, 0] = [500.0, 277.0], [508.0, 277.0]
    cen[:, 2] = [300.0, 100.0]
    cen[1, 1] = [470.0, 276.0]
    ok = np.isfinite(cen[..., 0])
    lab = np.full((t_n, 14), -1, np.int64)
    lab[start:, R_KNE] = 0
    lab[1, R_KNE] = 1
    return lab, cen, ok, time_s, start


def test_gone_label_keeps_no_candidate_where_no_label_is_alive() -> None:
    """Frame 1: the near knee has coasted out (no label alive any more): 1.32 skipped the frame and
    kept the vote's label there."""
    lab, cen, ok, time_s, start = _gone_knee()
    new = backtrack_labels(lab, cen, ok, time_s, start, image_wh=WH, release_gone=True)
    assert new[1, R_KNE] == -1
    assert backtrack_labels(lab, cen, ok, time_s, start, image_wh=WH)[1, R_KNE] == 1  # not gone: kept


def test_hint_fallback_does_not_revive_a_gone_label() -> None:
    """Frame 1: the far knee (tracked, candidate 1) takes the candidate the vote gave the gone near
    knee, whose per-frame hint points at candidate 3: 1.32's hint fallback put it there."""
    lab, cen, ok, time_s, start = _gone_knee()
    cen = np.concatenate([cen, np.full((6, 1, 2), np.nan)], axis=1)
    for t, x in ((5, 464.0), (4, 466.0), (3, 468.0), (2, 470.0)):
        cen[t, 1] = [x, 276.0]
    cen[1, 1] = [472.0, 276.0]
    cen[1, 3] = [420.0, 300.0]
    ok = np.isfinite(cen[..., 0])
    lab[2:, L_KNE] = 1
    hint = lab.copy()
    hint[1, R_KNE] = 3
    kw = {"hint": hint, "hint_fallback": True, "image_wh": WH}
    assert backtrack_labels(lab, cen, ok, time_s, start, **kw)[1, R_KNE] == 3  # without release_gone
    new = backtrack_labels(lab, cen, ok, time_s, start, release_gone=True, **kw)
    assert new[1, L_KNE] == 1 and new[1, R_KNE] == -1


def test_switches_restore_earlier_versions() -> None:
    assert SubjectModel.Config().exit_release_outside and SubjectModel.Config().exit_release_gone
    assert not SubjectModel.Config(exit_release_outside=False).exit_release_outside
    assert not SubjectModel.Config(exit_release_gone=False).exit_release_gone
