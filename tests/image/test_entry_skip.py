"""Step 4c (subject-model 1.15): a label left unassigned costs the plain gate, not the speed-widened one."""

import numpy as np
from kinegait.stages.common.tracklets import backtrack_labels
from kinegait.stages.identify.subject_model import SubjectModel


def _toe_over_stance_marker() -> tuple[np.ndarray, ...]:
    """A stance marker (label 0) standing at u = 20 px and a swing toe (label 1) moving 20 px a frame
    towards it, hidden in frame 1 where its backward prediction lands on the stance marker; the
    per-frame labeller (the hint) gave the stance marker's candidate the toe's label there."""
    t_n = 4
    cen = np.full((t_n, 2, 2), np.nan)
    cen[:, 0] = [20.0, 300.0]
    cen[1, 0] = [20.5, 300.0]  # merged with the hidden toe: a little off
    cen[2, 1] = [40.0, 300.0]
    cen[3, 1] = [60.0, 300.0]
    ok = np.isfinite(cen[..., 0])
    lab = np.array([[0, -1], [0, -1], [0, 1], [0, 1]])  # the vote's labels: right
    hint = lab.copy()
    hint[1] = [-1, 0]
    time_s = np.arange(t_n) / 30.0
    return lab, cen, ok, time_s, hint


def test_a_hidden_fast_label_does_not_take_the_stance_markers_candidate() -> None:
    lab, cen, ok, time_s, hint = _toe_over_stance_marker()
    kw = {"hint": hint, "change_cost": 1.5, "hint_cost": 1.0, "sigma_px": 2.0}
    new = backtrack_labels(lab, cen, ok, time_s, 2, skip_widened=False, **kw)
    assert (new[1] == [0, -1]).all()  # the stance marker keeps its label, the toe stays hidden
    # the widened gate made skipping the toe (7 + 1.5) dearer than skipping the stance marker (4 + 1.5)
    old = backtrack_labels(lab, cen, ok, time_s, 2, skip_widened=True, **kw)
    assert (old[1] == [-1, 0]).all()


def test_the_version_1_14_costs_are_reachable() -> None:
    cfg = SubjectModel.Config()
    assert (cfg.entry_skip_widened, cfg.entry_change_cost, cfg.tracklet_reappear_frames) == (False, 1.5, 3)
    old = SubjectModel.Config(entry_skip_widened=True, entry_change_cost=0.5, tracklet_reappear_frames=2)
    assert (old.entry_skip_widened, old.entry_change_cost, old.tracklet_reappear_frames) == (True, 0.5, 2)
