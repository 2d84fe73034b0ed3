"""Image-stage quality against simulator truth (issue 4): detection, depth, labelling, speed.

Runs each variant of the clean / detect / identify stages on simulated trials and prints and
saves (``benchmarks/results/image_quality.json``):

* detection precision and per-marker recall (a blob within 2 px of a visible truth marker);
  distractors that survive clean + detect, and distractors that end up labelled;
* 2-D centroid error (px) of matched detections;
* 3-D error (mm; median and 95th percentile; in-plane XY and depth Z) of correctly labelled markers;
* labelling accuracy (visible marker-frames whose label sits within 2 px of that marker's truth)
  and label swaps per trial (onsets of a label sitting on another marker's truth);
* recall and labelling accuracy also restricted to the markers inside the walkway ROI (between the
  start and end points of the beta model: the subject entering or leaving the image is outside);
* frames per second of each stage on one core (frames held in memory; threadpoolctl limits BLAS;
  best of three runs, since the development machine is shared);
* summaries over all trials and per group: ``summary_simulator`` (generated gait),
  ``summary_real_motion`` (renders of the real walks), ``summary_cohort`` (``--extra-cohort``).

Trials: the project's simulator (``kinegait.stages.source.simulated``): healthy and hemiparetic
gait at two camera distances with the simulator's distractors, and, unless ``--quick``, trials
driven by real motion from ../shared/data/realgait (the first two files at 2.75 m, ``real_*``, and
the accuracy benchmark's eight renders, ``render_*``). When the simulator is not installed, the
self-contained generator ``kinegait.stages.common.synthetic_markers`` is used instead
(``--synthetic`` forces it). The worst frame of every trial (most labelling errors) of the
default pipeline is drawn to ``image_quality_worst_<trial>.png`` beside the JSON (``--out``'s folder,
by default ``benchmarks/results/``).

``--extra-cohort MANIFEST`` adds the trials of a simulated cohort (``kinegait simulate cohort``;
trial stores with ``truth/``) to the simulator trials, e.g. held-out subjects to check that a
change tuned on the benchmark trials generalises (the summary then averages over them too);
``--variants method`` runs only the listed variants.

Usage: ``python benchmarks/image_quality.py [--quick] [--synthetic] [--extra-cohort MANIFEST]
[--variants NAME,...] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.common.walkway import roi_contains
from kinegait.stages.detect.fixed_threshold import FixedThreshold
from kinegait.stages.detect.kernel_cluster import KernelCluster
from kinegait.stages.detect.simple_blob import SimpleBlob
from kinegait.stages.identify.subject_model import LABELS, SubjectModel
from kinegait.stages.identify.tracking import Tracking
from threadpoolctl import threadpool_limits

from kinegait.artifacts import Blobs, Frames, Markers, Scene
from kinegait.stage import StageContext
from kinegait.trial import SceneCalibration, TrialInfo

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SHARED = REPO.parent / "shared" / "data" / "realgait"
MATCH_PX = 2.0


@dataclass
class Trial:
    name: str
    frames: Frames
    info: TrialInfo
    truth: dict[str, np.ndarray]
    kind: str


# ------------------------------------------------------------------------------------------ trials
def simulator_trials(tmp: Path, quick: bool) -> list[Trial]:
    from kinegait.stages.source.simulated import simulate_trial

    from kinegait.store import TrialStore

    specs: list[tuple[str, dict[str, Any]]] = []
    for pattern in ("healthy", "hemiparetic"):
        for dist in (2.5, 3.0):
            specs.append((f"{pattern}_{dist:.1f}m", {"pattern": pattern, "seed": 11, "n_strides": 2,
                                                     "camera": {"distance_m": dist}}))
    if not quick and SHARED.is_dir():
        for f in sorted(SHARED.rglob("*.npz"))[:2]:
            specs.append((f"real_{f.stem}", {"motion": str(f), "camera": {"distance_m": 2.75}}))
        # the accuracy benchmark's renders of real walks (its spec: seed 3, the default camera), so
        # that their labelling here and their gait errors end to end there are of the same frames
        from accuracy import REAL_FOR_SIMULATION

        for name in REAL_FOR_SIMULATION:
            f = SHARED / f"{name}.npz"
            if f.is_file():
                specs.append((f"render_{f.stem}", {"motion": str(f), "seed": 3}))
    out = []
    for name, spec in specs:
        path = tmp / f"{name}.kgtrial"
        try:
            simulate_trial(path, spec, overwrite=True)
        except Exception as exc:  # a real motion file the simulator cannot map: report, continue
            print(f"  skipped {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
            continue
        st = TrialStore.open(path)
        fr = st.read_frames()
        frames = Frames(ir=np.asarray(fr.ir), depth=np.asarray(fr.depth), timestamp_us=fr.timestamp_us)
        g = st.group("truth")
        truth = {k: np.asarray(g[k]) for k in ("marker_position_m", "marker_px", "visibility", "distractor_px",
                                               "distractor_position_m")}
        out.append(Trial(name, frames, st.info, truth, "simulator" if "motion" not in spec else "real_motion"))
    return out


def cohort_trials(manifest: Path) -> list[Trial]:
    """The trial stores of a cohort manifest that hold the simulator's truth, named ``cohort_<id>``."""
    from kinegait.cohort import read_manifest
    from kinegait.store import TrialStore

    out = []
    for item in read_manifest(Path(manifest)):
        st = TrialStore.open(item.src)
        if "truth" not in st.root:
            print(f"  skipped {item.src}: no truth", file=sys.stderr)
            continue
        fr = st.read_frames()
        frames = Frames(ir=np.asarray(fr.ir), depth=np.asarray(fr.depth), timestamp_us=fr.timestamp_us)
        g = st.group("truth")
        truth = {k: np.asarray(g[k]) for k in ("marker_position_m", "marker_px", "visibility", "distractor_px",
                                               "distractor_position_m")}
        name = f"cohort_{item.trial_id or Path(item.src).name.split('.')[0]}"
        out.append(Trial(name, frames, st.info, truth, "cohort"))
    return out


def synthetic_trials(quick: bool) -> list[Trial]:
    from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial

    specs = [("synth_healthy_2.5m", WalkerSpec(distance_m=2.5, n_frames=75, seed=1)),
             ("synth_hemiparetic_3.0m", WalkerSpec(distance_m=3.0, n_frames=75, seed=2, knee_peak_deg=(60.0, 30.0),
                                                   hip_range_deg=(35.0, 25.0), speed_m_s=0.8))]
    if not quick:
        specs.append(("synth_healthy_3.0m", WalkerSpec(distance_m=3.0, n_frames=75, seed=3)))
    out = []
    for name, spec in specs:
        tr = synth_trial(spec)
        info = TrialInfo(trial_id=name, scene=SceneCalibration(floor_corners_camera_m=tr.floor_corners_m.tolist()))
        out.append(Trial(name, Frames(ir=tr.ir, depth=tr.depth, timestamp_us=tr.timestamp_us), info, tr.truth,
                         "synthetic"))
    return out


# ------------------------------------------------------------------------------------------ metrics
def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame, distance (T, A) from each point of a (T, A, 2) to the nearest of b (T, B, 2) (inf if none)."""
    if b.shape[1] == 0:
        return np.full(a.shape[:2], np.inf)
    d = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)
    return np.where(np.isnan(d), np.inf, d).min(axis=2)


def detection_metrics(blobs: Blobs, truth: dict[str, np.ndarray], in_roi: np.ndarray) -> dict[str, Any]:
    cen = np.asarray(blobs.centroid_px, np.float64)
    tp = truth["marker_px"].astype(np.float64)
    vis = truth["visibility"] == 0
    d_truth = _nearest(tp, cen)  # (T, 14)
    found = ~np.isnan(cen[..., 0])
    d_blob = _nearest(cen, np.where(vis[..., None], tp, np.nan))  # blob -> nearest visible truth
    matched_blob = found & (d_blob < MATCH_PX)
    dist = truth["distractor_px"].astype(np.float64)
    if len(dist):
        dd = np.linalg.norm(cen[:, :, None, :] - dist[None, None, :, :], axis=-1)
        surv = (np.nan_to_num(dd, nan=np.inf) < 3.0) & ~matched_blob[..., None]
        survivors = int(surv.any(axis=1).sum())
    else:
        survivors = 0
    per_marker = {lab: (float((d_truth[:, j][vis[:, j]] < MATCH_PX).mean()) if vis[:, j].any() else None)
                  for j, lab in enumerate(LABELS)}
    err = d_truth[vis & (d_truth < MATCH_PX)]
    vr = vis & in_roi
    return {"recall": float((d_truth[vis] < MATCH_PX).mean()) if vis.any() else None,
            "recall_in_roi": float((d_truth[vr] < MATCH_PX).mean()) if vr.any() else None,
            "precision": float(matched_blob.sum() / max(found.sum(), 1)),
            "recall_per_marker": per_marker,
            "centroid_err_px_median": float(np.median(err)) if err.size else None,
            "centroid_err_px_p95": float(np.percentile(err, 95)) if err.size else None,
            "distractor_instances_surviving_detect": survivors,
            "n_blobs": int(found.sum()), "n_visible": int(vis.sum())}


def labelling_metrics(m: Markers, truth: dict[str, np.ndarray], in_roi: np.ndarray) -> dict[str, Any]:
    tp = truth["marker_px"].astype(np.float64)
    vis = truth["visibility"] == 0
    c = np.asarray(m.centroid_px, np.float64)
    err = np.linalg.norm(c - tp, axis=-1)
    correct = vis & (err < MATCH_PX)
    labelled = np.isfinite(c[..., 0])
    # which visible truth marker does each label sit on? (a hidden marker's projection lies on
    # whatever hides it: a label there is on that, not a swap)
    d = np.linalg.norm(c[:, :, None, :] - tp[:, None, :, :], axis=-1)
    d = np.where(np.isnan(d) | ~vis[:, None, :], np.inf, d)
    on = np.where(d.min(axis=2) < MATCH_PX, d.argmin(axis=2), -1)  # (T, 14)
    wrong = labelled & (on >= 0) & (on != np.arange(14)[None, :])
    swaps = int((wrong[1:] & ~wrong[:-1]).sum() + wrong[0].sum())
    dist = truth["distractor_px"].astype(np.float64)
    lab_dist = 0
    if len(dist):
        # a label near a distractor's pixel but on a visible marker (a marker passing in front of a
        # reflector it hides) is that marker, as in detection_metrics
        on_visible = d.min(axis=2) < MATCH_PX
        dd = np.linalg.norm(c[:, :, None, :] - dist[None, None, :, :], axis=-1)
        lab_dist = int(((np.nan_to_num(dd, nan=np.inf) < 3.0).any(axis=2) & ~on_visible).sum())
    e_all = (np.asarray(m.position_m) - truth["marker_position_m"]) * 1000.0  # (T, 14, 3) mm, camera frame
    e = e_all[correct]
    e = e[np.isfinite(e).all(axis=1)]
    # signed depth error per marker (restored - true Z, mm): where the restoration rules miss
    depth_per_marker: dict[str, float | None] = {}
    for j, lab in enumerate(LABELS):
        z = e_all[:, j, 2][correct[:, j]]
        z = z[np.isfinite(z)]
        depth_per_marker[lab] = float(np.median(z)) if z.size else None
    out: dict[str, Any] = {
        "labelling_accuracy": float(correct.sum() / max(vis.sum(), 1)),
        "labelling_accuracy_in_roi": float((correct & in_roi).sum() / max((vis & in_roi).sum(), 1)),
        "labelled_precision": float(correct.sum() / max(labelled.sum(), 1)),
        "label_swaps": swaps, "labelled_distractor_instances": lab_dist,
        "accuracy_per_marker": {lab: (float(correct[:, j].sum() / vis[:, j].sum()) if vis[:, j].any() else None)
                                for j, lab in enumerate(LABELS)},
        "valid_frames": float(np.mean(m.valid)) if len(m.valid) else None,
        "depth_err_mm_median_per_marker": depth_per_marker,
    }
    if len(e):
        e3 = np.linalg.norm(e, axis=1)
        inplane = np.linalg.norm(e[:, :2], axis=1)
        depth = np.abs(e[:, 2])
        out.update({"err3d_mm_median": float(np.median(e3)), "err3d_mm_p95": float(np.percentile(e3, 95)),
                    "inplane_mm_median": float(np.median(inplane)), "inplane_mm_p95": float(np.percentile(inplane, 95)),
                    "depth_mm_median": float(np.median(depth)), "depth_mm_p95": float(np.percentile(depth, 95)),
                    "depth_bias_mm": float(np.median(e[:, 2]))})
    out["_correct"] = correct
    return out


#: classes of :func:`label_error_classes`, in the order they are tested
ERROR_CLASSES = ("swap", "off_marker", "merged_blob", "taken", "unlabelled_candidate", "missed_merged", "missed")


def label_error_classes(m: Markers, blobs: Blobs, truth: dict[str, np.ndarray], in_roi: np.ndarray,
                        correct: np.ndarray, near_px: float = 8.0) -> dict[str, Any]:
    """Why each visible marker-frame that is not labelled correctly is wrong, counted by class and
    by where the subject was (``entry`` / ``exit``: the marker outside the walkway ROI in the first /
    second half of the trial, ``walkway`` inside), so a change can be aimed at the largest class.

    Classes (pixel distances against ``MATCH_PX``): ``swap`` the label sits on another visible
    marker; ``off_marker`` it sits on none; unlabelled markers: ``merged_blob`` a detection covers it
    and another visible marker (two markers in one blob), ``taken`` its detection carries another
    label, ``unlabelled_candidate`` its detection carries none, ``missed_merged`` no detection and
    another visible marker within ``near_px`` (merged out of the detector's reach), ``missed`` no
    detection.
    """
    tp = truth["marker_px"].astype(np.float64)
    vis = truth["visibility"] == 0
    c = np.asarray(m.centroid_px, np.float64)
    cen = np.asarray(blobs.centroid_px, np.float64)
    t_n = tp.shape[0]
    classes = dict.fromkeys(ERROR_CLASSES, 0)
    phases = {"entry": 0, "walkway": 0, "exit": 0}
    for t, j in zip(*np.nonzero(vis & ~correct), strict=True):
        if np.isfinite(c[t, j, 0]):
            d_on = np.linalg.norm(tp[t][vis[t]] - c[t, j], axis=1)
            cls = "swap" if (d_on < MATCH_PX).any() else "off_marker"
        else:
            d_b = np.linalg.norm(cen[t] - tp[t, j], axis=1)
            d_b = np.where(np.isnan(d_b), np.inf, d_b)
            others = vis[t].copy()
            others[j] = False
            d_tt = np.linalg.norm(tp[t][others] - tp[t, j], axis=1)
            if d_b.size and d_b.min() < MATCH_PX:
                b = cen[t, int(d_b.argmin())]
                if (np.linalg.norm(tp[t][others] - b, axis=1) < MATCH_PX).any():
                    cls = "merged_blob"
                elif (np.linalg.norm(c[t] - b, axis=1) < 1e-3).any():
                    cls = "taken"
                else:
                    cls = "unlabelled_candidate"
            else:
                cls = "missed_merged" if (d_tt < near_px).any() else "missed"
        classes[cls] += 1
        phases["walkway" if in_roi[t, j] else ("entry" if t < t_n / 2 else "exit")] += 1
    return {"label_error_classes": classes, "label_error_phases": phases}


# ------------------------------------------------------------------------------------------ variants
VARIANTS: dict[str, dict[str, Any]] = {
    "method": {},
    "clean:ransac-floor": {"clean": {"auto": True}},
    "detect:kernel-cluster+intensity": {"detect": (KernelCluster, {"centroid_refine": "intensity"})},
    "detect:fixed-threshold": {"detect": (FixedThreshold, {})},
    "detect:simple-blob": {"detect": (SimpleBlob, {})},
    "depth:histogram": {"identify": (SubjectModel, {"depth_method": "histogram"})},
    "depth:ring-median": {"identify": (SubjectModel, {"depth_method": "ring-median"})},
    "identify:no-relabel": {"identify": (SubjectModel, {"relabel": False})},
    "identify:tracking": {"identify": (Tracking, {})},
}


REPEATS = 3


def _timed(fn, *a, **kw):
    """Result and the best of ``REPEATS`` wall times: the machine is shared, the minimum is the
    least disturbed run (stages are pure, so repeating them changes nothing else)."""
    best = np.inf
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        best = min(best, time.perf_counter() - t0)
    return out, best


def run_variant(trial: Trial, spec: dict[str, Any], cache: dict) -> tuple[dict[str, Any], Markers, Blobs]:
    n = trial.frames.ir.shape[0]
    info = trial.info
    if spec.get("clean", {}).get("auto"):
        info = info.model_copy(update={"scene": SceneCalibration()})
    ctx = StageContext(trial=info, node="bench")
    key = ("clean", bool(spec.get("clean")))
    if key not in cache:
        cache[key] = _timed(WalkwayRoi().run, ctx, frames=trial.frames)
    (scene_out, t_clean) = cache[key]
    scene: Scene = scene_out["scene"]
    det_cls, det_cfg = spec.get("detect", (KernelCluster, {}))
    dkey = ("detect", key, det_cls.name, json.dumps(det_cfg, sort_keys=True))
    if dkey not in cache:
        dctx = StageContext(trial=info, node="bench", frames=range(n))
        cache[dkey] = _timed(det_cls(det_cfg).run, dctx, frames=trial.frames, scene=scene)
    (det_out, t_det) = cache[dkey]
    blobs: Blobs = det_out["blobs"]
    id_cls, id_cfg = spec.get("identify", (SubjectModel, {}))
    id_out, t_id = _timed(id_cls(id_cfg).run, ctx, frames=trial.frames, blobs=blobs, scene=scene)
    markers: Markers = id_out["markers"]
    # visible markers inside the walkway ROI (between the start and end points of the beta model)
    in_roi = roi_contains(scene.params, trial.truth["marker_position_m"])
    labelling = labelling_metrics(markers, trial.truth, in_roi)
    labelling.update(label_error_classes(markers, blobs, trial.truth, in_roi, labelling["_correct"]))
    res = {"detection": detection_metrics(blobs, trial.truth, in_roi),
           "labelling": labelling,
           "fps": {"clean": n / t_clean, "detect": n / t_det, "identify": n / t_id,
                   "detect+identify": n / (t_det + t_id)},
           "scene_source": scene.params.get("corners_source"), "n_frames": n}
    return res, markers, blobs


# ------------------------------------------------------------------------------------------ images
def save_worst_frame(trial: Trial, markers: Markers, blobs: Blobs, correct: np.ndarray, path: Path) -> int | None:
    import cv2

    vis = trial.truth["visibility"] == 0
    errors = (vis & ~correct).sum(axis=1)
    if errors.max() == 0:
        path.unlink(missing_ok=True)  # no worst frame: an earlier run's image would mislead
        return None
    t = int(errors.argmax())
    ir = np.asarray(trial.frames.ir[t]).astype(np.float64)
    img = np.clip(ir / 6000.0 * 255, 0, 255).astype(np.uint8)
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    img = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    for j in range(14):
        u, v = trial.truth["marker_px"][t, j]
        if np.isfinite(u):
            col = (0, 200, 0) if vis[t, j] else (0, 90, 0)
            cv2.circle(img, (int(2 * u), int(2 * v)), 9, col, 1)
    for (u, v) in np.asarray(blobs.centroid_px[t]):
        if np.isfinite(u):
            cv2.drawMarker(img, (int(2 * u), int(2 * v)), (0, 220, 255), cv2.MARKER_CROSS, 8, 1)
    for j, lab in enumerate(LABELS):
        u, v = markers.centroid_px[t, j]
        if np.isfinite(u):
            col = (255, 255, 255) if correct[t, j] else (60, 60, 255)
            cv2.putText(img, lab, (int(2 * u) + 6, int(2 * v) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1)
    missed = [LABELS[j] for j in range(14) if vis[t, j] and not correct[t, j]]
    cv2.putText(img, f"{trial.name} frame {t}: wrong/missing {', '.join(missed)}", (6, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 255), 1)
    cv2.imwrite(str(path), img)
    return t


# ------------------------------------------------------------------------------------------ main
def _mean(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


def summarise(per_trial: dict[str, dict[str, Any]]) -> dict[str, Any]:
    keys_det = ("recall", "recall_in_roi", "precision", "centroid_err_px_median", "centroid_err_px_p95")
    keys_lab = ("labelling_accuracy", "labelling_accuracy_in_roi", "labelled_precision", "err3d_mm_median", "err3d_mm_p95", "inplane_mm_median",
                "inplane_mm_p95", "depth_mm_median", "depth_mm_p95", "depth_bias_mm")
    out: dict[str, Any] = {}
    for k in keys_det:
        out[k] = _mean([r["detection"][k] for r in per_trial.values()])
    for k in keys_lab:
        out[k] = _mean([r["labelling"].get(k) for r in per_trial.values()])
    out["label_swaps_per_trial"] = _mean([r["labelling"]["label_swaps"] for r in per_trial.values()])
    out["distractor_instances_surviving_detect"] = int(sum(r["detection"]["distractor_instances_surviving_detect"]
                                                           for r in per_trial.values()))
    out["labelled_distractor_instances"] = int(sum(r["labelling"]["labelled_distractor_instances"]
                                                   for r in per_trial.values()))
    for stage in ("clean", "detect", "identify", "detect+identify"):
        out[f"fps_{stage}"] = _mean([r["fps"][stage] for r in per_trial.values()])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials (no real-motion trials)")
    ap.add_argument("--synthetic", action="store_true", help="use the self-contained synthetic generator")
    ap.add_argument("--extra-cohort", type=Path, default=None, metavar="MANIFEST",
                    help="also run the trials of this simulated cohort (manifest.csv of stores with truth/)")
    ap.add_argument("--variants", default=None, help="comma-separated variants to run (default: all)")
    ap.add_argument("--out", type=Path, default=RESULTS / "image_quality.json")
    args = ap.parse_args(argv)
    variants = VARIANTS if args.variants is None else {k: VARIANTS[k] for k in args.variants.split(",")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with threadpool_limits(1), tempfile.TemporaryDirectory(prefix="kg-imgq-") as tmp:
        t0 = time.time()
        source = "synthetic_markers"
        trials: list[Trial] = []
        if not args.synthetic:
            try:
                trials = simulator_trials(Path(tmp), args.quick)
                source = "simulator"
            except ImportError as exc:
                print(f"simulator not available ({exc}); using the synthetic generator", file=sys.stderr)
        if not trials:
            trials = synthetic_trials(args.quick)
            source = "synthetic_markers"
        if args.extra_cohort is not None:
            trials += cohort_trials(args.extra_cohort)
            source += f" + cohort {args.extra_cohort}"
        print(f"{len(trials)} trials from {source} in {time.time() - t0:.0f} s")
        results: dict[str, Any] = {"source": source, "match_px": MATCH_PX, "trials": [t.name for t in trials],
                                   "variants": {}}
        for vname, spec in variants.items():
            per: dict[str, Any] = {}
            for trial in trials:
                cache = _CACHE.setdefault(trial.name, {})
                res, markers, blobs = run_variant(trial, spec, cache)
                correct = res["labelling"].pop("_correct")
                if vname == "method" and trial.kind != "cohort":  # no image per cohort trial
                    res["worst_frame"] = save_worst_frame(trial, markers, blobs, correct,
                                                          args.out.parent / f"image_quality_worst_{trial.name}.png")
                per[trial.name] = res
            groups = {kind: {t.name: per[t.name] for t in trials if t.kind == kind} for kind in ("simulator", "real_motion", "cohort")}
            results["variants"][vname] = {"summary": summarise(per), "trials": per,
                                          **{f"summary_{k}": summarise(g) for k, g in groups.items() if g}}
        _print(results)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")
    return 0


_CACHE: dict[str, dict] = {}


def _fmt(x: Any, f: str = ".3f") -> str:
    return "-" if x is None else format(x, f)


def _print(results: dict[str, Any]) -> None:
    hdr = (f"{'variant':34s} {'recall':>7s} {'prec':>6s} {'c2d px':>7s} {'3D med':>7s} {'3D p95':>7s} {'XY med':>7s} "
           f"{'Z med':>6s} {'label':>7s} {'swaps':>6s} {'distr':>5s} {'det fps':>8s} {'id fps':>7s} {'d+i fps':>8s}")
    print(hdr)
    for name, v in results["variants"].items():
        s = v["summary"]
        print(f"{name:34s} {_fmt(s['recall'], '.4f'):>7s} {_fmt(s['precision']):>6s} "
              f"{_fmt(s['centroid_err_px_median']):>7s} {_fmt(s['err3d_mm_median'], '.2f'):>7s} "
              f"{_fmt(s['err3d_mm_p95'], '.1f'):>7s} {_fmt(s['inplane_mm_median'], '.2f'):>7s} "
              f"{_fmt(s['depth_mm_median'], '.2f'):>6s} {_fmt(s['labelling_accuracy'], '.4f'):>7s} "
              f"{_fmt(s['label_swaps_per_trial'], '.1f'):>6s} {s['distractor_instances_surviving_detect']:>5d} "
              f"{_fmt(s['fps_detect'], '.0f'):>8s} {_fmt(s['fps_identify'], '.0f'):>7s} "
              f"{_fmt(s['fps_detect+identify'], '.0f'):>8s}")
    m = results["variants"]["method"]["trials"]
    print("\nmethod, per trial:")
    for tname, r in m.items():
        d, lab = r["detection"], r["labelling"]
        print(f"  {tname:40s} recall {_fmt(d['recall'], '.4f')} (in ROI {_fmt(d['recall_in_roi'], '.4f')})  "
              f"label {_fmt(lab['labelling_accuracy'], '.4f')} (in ROI {_fmt(lab['labelling_accuracy_in_roi'], '.4f')})  "
              f"3D med {_fmt(lab.get('err3d_mm_median'), '.2f')} mm  swaps {lab['label_swaps']}  "
              f"distractors kept {d['distractor_instances_surviving_detect']}")
        errs = {k: v for k, v in lab.get("label_error_classes", {}).items() if v}
        if errs:
            print(f"    labelling errors by class: {errs}; by place: {lab['label_error_phases']}")
        low = {k: round(v, 3) for k, v in lab["accuracy_per_marker"].items() if v is not None and v < 0.99}
        if low:
            print(f"    markers below 99 %: {low}")
    for key, s in results["variants"]["method"].items():
        if key.startswith("summary_"):
            print(f"  method, {key[8:]}: labelling {_fmt(s['labelling_accuracy'], '.4f')}, recall "
                  f"{_fmt(s['recall'], '.4f')}, 3D median {_fmt(s['err3d_mm_median'], '.2f')} mm, swaps/trial "
                  f"{_fmt(s['label_swaps_per_trial'], '.1f')}")


if __name__ == "__main__":
    raise SystemExit(main())
