"""subject-model 1.22 (step 4c, ``entry_hint_fallback``): an entry label the back-tracking cannot
predict, whose voted candidate it gave another label, falls back to its per-frame candidate."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.tracklets import backtrack_labels
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

L_ANK, L_HEE, L_TOE = LABELS.index("L_ANK"), LABELS.index("L_HEE"), LABELS.index("L_TOE")
T_N, START = 5, 1


def _entry_heel() -> tuple[np.ndarray, ...]:
    """Frame 0 (the entry): the far heel (candidate 1) seen once at the image edge beside the far toe
    (candidate 0, still, seen in every frame). Per frame: heel and toe right in frame 0. The vote put
    L_HEE on the toe's tracklet there (the lone toe of later frames labelled heel), and the free-foot
    fill gave the heel candidate L_ANK; from the anchor (frame 1) on the toe is L_TOE."""
    time_s = np.arange(T_N) / 30.0
    cen = np.full((T_N, 2, 2), np.nan)
    cen[:, 0] = [13.0, 320.5]
    cen[0, 1] = [3.1, 309.4]
    ok = np.isfinite(cen[..., 0])
    lab = np.full((T_N, 14), -1, np.int64)
    lab[START:, L_TOE] = 0
    lab[0, L_HEE] = 0  # voted onto the toe's tracklet
    lab[0, L_ANK] = 1  # filled in
    hint = np.full((T_N, 14), -1, np.int64)
    hint[:, L_TOE] = 0
    hint[0, L_HEE] = 1
    return lab, cen, ok, time_s, hint


def test_unpredicted_label_falls_back_to_its_per_frame_candidate() -> None:
    lab, cen, ok, time_s, hint = _entry_heel()
    old = backtrack_labels(lab, cen, ok, time_s, START, hint=hint)
    assert old[0, L_TOE] == 0 and old[0, L_HEE] == -1 and old[0, L_ANK] == 1  # version 1.21
    new = backtrack_labels(lab, cen, ok, time_s, START, hint=hint, hint_fallback=True)
    assert new[0, L_TOE] == 0 and new[0, L_HEE] == 1 and new[0, L_ANK] == -1
    assert np.array_equal(new[START:], lab[START:])


def test_fallback_only_where_the_voted_candidate_went_to_another_label() -> None:
    lab, cen, ok, time_s, hint = _entry_heel()
    # the heel label's voted candidate still free (the toe's label absent in the anchor, nothing
    # tracked onto candidate 0): it keeps it, as before
    lab[START:, L_TOE] = -1
    hint[START:, L_TOE] = -1
    new = backtrack_labels(lab, cen, ok, time_s, START, hint=hint, hint_fallback=True)
    assert np.array_equal(new, backtrack_labels(lab, cen, ok, time_s, START, hint=hint))
    assert new[0, L_HEE] == 0 and new[0, L_ANK] == 1


def test_version_1_21_is_reachable() -> None:
    assert SubjectModel.Config().entry_hint_fallback
    assert not SubjectModel.Config(entry_hint_fallback=False).entry_hint_fallback
