"""subject-model 1.12: image tracklets are cut where a hidden marker reappears on another marker's
tracklet (reappear_cuts), so the vote no longer gives it the other marker's label (thighs crossing)."""

from __future__ import annotations

import numpy as np
from kinegait.stages.common.label_repair import cut_tracklets, label_velocity_hint, reappear_cuts, tracklet_vote
from kinegait.stages.common.tracklets import link_tracklets
from kinegait.stages.identify.subject_model import LABELS, SubjectModel

R_FEM, L_FEM = LABELS.index("R_FEM"), LABELS.index("L_FEM")


def _crossing_thighs() -> tuple[np.ndarray, ...]:
    """Two femur markers moving right in the image (candidate 0: R_FEM at 6 px/frame, candidate 1:
    L_FEM at 11 px/frame, overtaking it): R_FEM is hidden in frame 6, L_FEM from frame 7 to 9. L_FEM's
    tracklet, predicted 1 px from R_FEM's reappearing candidate in frame 7, takes it (one candidate,
    one tracklet: unambiguous for the frame-to-frame linker) and follows R_FEM on. The per-frame
    labels are all right."""
    t_n = 14
    time_s = np.arange(t_n) / 30.0
    t = np.arange(t_n, dtype=np.float64)
    cen = np.full((t_n, 2, 2), np.nan)
    cen[:, 0] = np.column_stack([100.0 + 6.0 * t, np.full(t_n, 236.0)])
    cen[:, 1] = np.column_stack([64.0 + 11.0 * t, np.full(t_n, 238.0)])
    cen[6, 0] = np.nan
    cen[7:10, 1] = np.nan
    ok = np.isfinite(cen[..., 0])
    lab = np.full((t_n, 14), -1, np.int64)
    lab[ok[:, 0], R_FEM] = 0
    lab[ok[:, 1], L_FEM] = 1
    conf, score = np.where(lab >= 0, 1.0, 0.0), np.ones((t_n, 2))
    return lab, conf, cen, ok, score, time_s


def test_reappearing_femur_keeps_its_label() -> None:
    lab, conf, cen, ok, score, time_s = _crossing_thighs()
    old, _, _ = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config(tracklet_reappear_frames=0))
    # version 1.11: one tracklet holds L_FEM up to frame 6 and R_FEM from frame 7: the vote gives one
    # part the other's label
    assert (old[:, R_FEM] == 1).any() or (old[:, L_FEM] == 0).any()
    new, _, tid = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config())
    assert (new[ok[:, 0], R_FEM] == 0).all()
    assert (new[ok[:, 1], L_FEM] == 1).all()
    assert tid[7, 0] != tid[5, 1]  # the reappeared R_FEM starts a tracklet of its own
    cuts = reappear_cuts(_linked_ids(cen, ok, time_s, lab), cen, lab, time_s, 8.0, 2)
    assert cuts.tolist() == [[7, 0, 1]]  # frame 7's R_FEM candidate, cut from L_FEM's candidate in 6


def _linked_ids(cen: np.ndarray, ok: np.ndarray, time_s: np.ndarray, lab: np.ndarray) -> np.ndarray:
    """The forward linking of :func:`tracklet_vote` (velocity guesses from the labels)."""
    return link_tracklets(cen, ok, time_s, hint_vel=label_velocity_hint(lab, cen, time_s))


def test_a_longer_gap_than_allowed_is_not_cut() -> None:
    """R_FEM hidden 3 frames (5 to 7) before it reappears on L_FEM's tracklet: beyond
    ``tracklet_reappear_frames`` = 2 no cut is made."""
    lab, _, cen, ok, _, time_s = _crossing_thighs()
    cen[4:7, 0] = np.nan
    ok = np.isfinite(cen[..., 0])
    lab[~ok[:, 0], R_FEM] = -1
    tid = _linked_ids(cen, ok, time_s, lab)
    assert len(reappear_cuts(tid, cen, lab, time_s, 8.0, 2)) == 0
    assert len(reappear_cuts(tid, cen, lab, time_s, 8.0, 3)) == 1


def test_a_labelling_mistake_where_markers_pass_in_view_is_still_outvoted() -> None:
    """A swing toe passing a stance heel, both in view: the per-frame labeller swaps them in one frame.
    Both labels are in the frame, so nothing is cut and the vote corrects the swap as in 1.11."""
    t_n = 16
    time_s = np.arange(t_n) / 30.0
    t = np.arange(t_n, dtype=np.float64)
    cen = np.zeros((t_n, 2, 2))
    cen[:, 0] = [150.0, 330.0]  # R_HEE, still
    cen[:, 1] = np.column_stack([60.0 + 12.0 * t, np.full(t_n, 318.0)])  # L_TOE, 12 px above the heel's row
    ok = np.ones((t_n, 2), bool)
    r_hee, l_toe = LABELS.index("R_HEE"), LABELS.index("L_TOE")
    lab = np.full((t_n, 14), -1, np.int64)
    lab[:, r_hee], lab[:, l_toe] = 0, 1
    lab[8, r_hee], lab[8, l_toe] = 1, 0  # the swap, the toe 6 px ahead of the heel
    conf, score = np.where(lab >= 0, 1.0, 0.0), np.ones((t_n, 2))
    tid = _linked_ids(cen, ok, time_s, lab)
    assert len(reappear_cuts(tid, cen, lab, time_s, 8.0, 2)) == 0
    new, _, _ = tracklet_vote(lab, conf, cen, ok, score, time_s, SubjectModel.Config())
    assert (new[:, r_hee] == 0).all() and (new[:, l_toe] == 1).all()


def test_cut_tracklets_cuts_only_shared_links() -> None:
    tid = np.array([[0, 1], [0, 1], [0, 1], [0, 1]])
    out = cut_tracklets(tid, np.array([[2, 0, 0], [2, 1, 0]]))  # second row: candidates of two tracklets
    assert out[:2, 0].tolist() == [0, 0] and out[2, 0] == out[3, 0] != 0
    assert (out[:, 1] == 1).all()
    assert cut_tracklets(tid, np.zeros((0, 3), np.int64)) is tid


def test_generated_walk_femur_labels_stay_on_their_thighs(simulated_walk) -> None:
    """The image_quality benchmark's healthy walk at 2.5 m (simulator 4): version 1.11 put L_FEM on the
    R_FEM marker in the frame it reappeared from behind the far thigh; 1.12 labels it R_FEM, and the
    walk is labelled no worse."""
    tr = simulated_walk(pattern="healthy", seed=11, n_strides=2, camera={"distance_m": 2.5})

    def run(**cfg: object) -> tuple[int, int]:
        m = SubjectModel(cfg).run(tr["ctx"], frames=tr["frames"], blobs=tr["blobs"], scene=tr["scene"])["markers"]
        c = np.asarray(m.centroid_px, np.float64)
        correct = tr["vis"] & (np.linalg.norm(c - tr["px"], axis=-1) < 2.0)
        femur_swap = tr["vis"][:, R_FEM] & (np.linalg.norm(c[:, L_FEM] - tr["px"][:, R_FEM], axis=-1) < 2.0)
        femur_swap |= tr["vis"][:, L_FEM] & (np.linalg.norm(c[:, R_FEM] - tr["px"][:, L_FEM], axis=-1) < 2.0)
        return int(correct.sum()), int(femur_swap.sum())

    ok_old, swap_old = run(tracklet_reappear_frames=0)
    ok_new, swap_new = run()
    assert swap_old >= 1 and swap_new == 0
    assert ok_new > ok_old
