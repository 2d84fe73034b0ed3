"""``kinegait demo``: simulate a small cohort, run the paper's pipeline on it, compare with truth.

With the image stages installed, the cohort is rendered to Kinect IR + depth frames (by the
simulator source when it offers ``simulate_cohort``, else by the compact synthetic walker of
stages/common/synthetic_markers.py) and ``pipelines/paper.yaml`` runs end to end; truth values
come from the truth/ group (the truth marker trajectories analysed the same way, and the
generator's stride length). Without the image stages the demo says so and falls back to
``pipelines/mocap.yaml`` on generated marker trajectories (stages/common/walker.py) written in
the shared realgait npz layout.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[2]
PIPELINES = REPO / "pipelines"
IMAGE_STAGES = ("recording", "walkway-roi", "kernel-cluster", "subject-model")
#: written into the demo's output folder: ``--out`` replaces only a folder holding it, since a
#: ``kinegait run`` output folder has a run-report.json too and may hold imported trial stores
DEMO_MARKER = ".kinegait-demo"


def is_demo_folder(out: Path) -> bool:
    """True for a folder ``kinegait demo`` wrote: it holds the demo's marker file. A demo folder
    written before the marker existed is refused like any other (remove it by hand): guessing
    from its run-report.json (stores in a ``sim/`` folder) also matched a user's project folder
    whose trial stores sit in ``sim/`` or ``stores/`` beside their notes, which the demo deleted."""
    return (out / DEMO_MARKER).is_file()


def _registry_has(names: tuple[str, ...]) -> list[str]:
    from kinegait.registry import registry

    missing = []
    for n in names:
        try:
            registry.get(n)
        except Exception:
            missing.append(n)
    return missing


def simulate_image_cohort(out: Path, subjects: int, trials: int, duration_s: float, seed: int) -> list[Any] | None:
    """Rendered trial stores from the simulator source, or None when it is not available."""
    try:
        from kinegait.stages.source import simulated
    except ImportError:
        return None
    make = getattr(simulated, "simulate_cohort", None)
    if make is None:
        return None
    import inspect

    kw: dict[str, Any] = {"subjects": subjects, "trials": trials, "duration_s": duration_s, "seed": seed}
    if "static" in inspect.signature(make).parameters:
        kw["static"] = False  # standing calibration trials are not needed by the demo
    return make(out, **kw)


def write_synthetic_image_cohort(out: Path, subjects: int, trials: int, duration_s: float, seed: int) -> list[Path]:
    """Trial stores of rendered IR + depth frames from the compact synthetic walker
    (stages/common/synthetic_markers.py), with its truth/ group and the floor calibration."""
    from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial

    from kinegait.store import TrialStore
    from kinegait.trial import SceneCalibration, TrialInfo

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in range(subjects):
        speed, cadence = rng.uniform(0.95, 1.25), rng.uniform(0.85, 0.95)
        knee = (rng.uniform(55, 65), rng.uniform(55, 65)) if s % 2 == 0 else (rng.uniform(55, 62), rng.uniform(35, 45))
        for k in range(trials):
            spec = WalkerSpec(n_frames=int(duration_s * 30), speed_m_s=speed, cadence_hz=cadence, knee_peak_deg=knee,
                              direction=1 if k % 2 == 0 else -1, start_x_m=-1.2, seed=int(rng.integers(1 << 30)))
            tr = synth_trial(spec)
            tid = f"S{s + 1:02d}_T{k + 1:02d}"  # as the simulator names them
            # the true body stays in truth/ (as the simulator does): identify estimates it
            info = TrialInfo(trial_id=tid, subject_id=f"S{s + 1:02d}",
                             scene=SceneCalibration(floor_corners_camera_m=tr.floor_corners_m.tolist()),
                             source={"generator": "synthetic_markers", "seed": spec.seed})
            path = out / f"{tid}.zarr"
            with TrialStore.create(path, info, overwrite=True) as st:
                st.frames_writer().append(tr.ir, tr.depth, tr.timestamp_us)
                g = st.group("truth")
                g.attrs.update({**tr.attrs, "stride_length_m": speed / cadence})
                for name, arr in tr.truth.items():
                    a = g.create_array(name, shape=arr.shape, dtype=arr.dtype, overwrite=True)
                    if arr.size:
                        a[...] = arr
            paths.append(path)
    return paths


def truth_trajectory_summary(tg: Any) -> dict[str, Any]:
    """Analyse the truth/ marker trajectories (camera frame) with the same analysis as the pipeline."""
    from kinegait.stages.analyze.gait_analysis import GaitAnalysis

    from kinegait.artifacts import GaitResult, Markers
    from kinegait.stage import StageContext
    from kinegait.trial import TrialInfo

    pos = np.asarray(tg["marker_position_m"][...], dtype=np.float64)
    n, m = pos.shape[:2]
    rate = 30.0
    markers = Markers(labels=list(tg.attrs["labels"]), time_s=np.arange(n) / rate, position_m=pos,
                      centroid_px=np.full((n, m, 2), np.nan, np.float32), confidence=np.ones((n, m), np.float32),
                      filled=np.zeros((n, m), bool), valid=np.ones(n, bool), frame="camera", vertical_axis="-Y",
                      progression_axis=str(tg.attrs.get("walking_direction", "+X")))
    gait = GaitAnalysis().run(StageContext(trial=TrialInfo(trial_id="truth")), markers=markers)["gait"]
    if not isinstance(gait, GaitResult):
        raise TypeError(f"gait-analysis gave a {type(gait).__name__}, expected a GaitResult")
    rep = gait.report
    ps = rep["summary"]["per_side"]["knee_peak_flexion_deg"]
    return {"steps": len(rep["steps"]), "stride_length_m": tg.attrs.get("stride_length_m") or
            rep["summary"]["stride_length_m"]["mean"], "stance_pct": rep["summary"]["stance_pct"]["mean"],
            "knee_peak_L_deg": ps["L"]["mean"], "knee_peak_R_deg": ps["R"]["mean"]}


def hemiparetic_like(subject: int) -> bool:
    """Whether :func:`write_walker_cohort`'s subject ``subject`` (0-based) walks asymmetrically: every other one."""
    return subject % 2 == 1


def write_walker_cohort(out: Path, subjects: int, trials: int, duration_s: float, seed: int) -> list[Path]:
    """Generated trajectories (kinegait model names, lab frame Z up) as realgait-layout npz files."""
    from kinegait.stages.common.sagittal import MODEL_LABELS
    from kinegait.stages.common.walker import WalkerParams, walk

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    ev_dtype = np.dtype([("side", "U1"), ("kind", "U11"), ("time_s", "f8"), ("source", "U8")])
    for s in range(subjects):
        stride_t, stride_l = rng.uniform(1.0, 1.2), rng.uniform(1.2, 1.45)
        hemi = hemiparetic_like(s)
        for k in range(trials):
            p = WalkerParams(stride_time_s=stride_t * rng.uniform(0.97, 1.03), stride_length_m=stride_l * rng.uniform(0.97, 1.03),
                             stance_frac=(0.6, 0.67) if hemi else (0.6, 0.6), step_ratio_l=0.45 if hemi else 0.5,
                             rate_hz=100.0, duration_s=duration_s, noise_m=0.001, seed=int(rng.integers(1 << 30)),
                             start_phase_s=float(rng.uniform(0.1, 0.5)))
            w = walk(p)
            ev = np.array([(e["side"], e["kind"], e["time_s"], "walker") for e in w["events"]], dtype=ev_dtype)
            meta = {"vertical_axis": "+Z", "progression_axis": "+X", "generator": "kinegait walker",
                    "subject": f"S{s + 1:02d}", "strides": w["strides"], "steps": w["steps"]}
            path = out / f"S{s + 1:02d}_T{k + 1:02d}.npz"
            np.savez(path, markers=w["position_m"], marker_names=np.array(MODEL_LABELS), rate_hz=np.float64(100.0),
                     events=ev, meta_json=json.dumps(meta), ref_knee_flexion_deg=w["knee_angle_deg"],
                     ref_knee_time_s=w["time_s"], ref_knee_source="walker geometry")
            paths.append(path)
    return paths


def _truth_summary(store_path: Path) -> dict[str, Any]:
    from kinegait.stages.common.zarr_nodes import group_at, read_array

    from kinegait.store import TrialStore

    st = TrialStore.open(store_path)
    if "truth" not in st.root:
        return {}
    tg = group_at(st.root, "truth")
    attrs: dict[str, Any] = dict(tg.attrs)  # JSON: the simulator's or an importer's truth attributes
    if "marker_position_m" in tg and not attrs.get("strides"):
        return truth_trajectory_summary(tg)
    strides = attrs.get("strides") or attrs.get("meta", {}).get("strides") or []
    steps = attrs.get("steps") or attrs.get("meta", {}).get("steps") or []
    out: dict[str, Any] = {"steps": len(steps) if steps else None}
    if strides:
        out["stride_length_m"] = float(np.mean([s["length_m"] for s in strides if s.get("length_m") is not None]))
        out["stance_pct"] = float(np.mean([s["stance_pct"] for s in strides if s.get("stance_pct") is not None]))
    knee = None
    if "knee_angle_deg" in tg:
        knee = read_array(tg, "knee_angle_deg")
    elif "knee_ref_deg" in tg:
        knee = read_array(tg, "knee_ref_deg")
    if knee is not None:
        for k, side in enumerate("LR"):  # columns L, R (agreed truth layout)
            if np.isfinite(knee[:, k]).any():
                out[f"knee_peak_{side}_deg"] = float(np.nanmax(knee[:, k]))
    return out


def _fmt(est: Any, truth: Any, nd: int) -> str:
    e = "-" if est is None else f"{est:.{nd}f}"
    return e if truth is None else f"{e} ({truth:.{nd}f})"


def results_table(out: Path, trial_ids: list[str], stores: dict[str, str]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for tid in trial_ids:
        gj = out / tid / "gait.json"
        if not gj.is_file():
            rows.append({"trial": tid, "error": "no gait.json (see run-report.json)"})
            continue
        rep = json.loads(gj.read_text())
        s = rep["summary"]
        ps = s.get("per_side", {}).get("knee_peak_flexion_deg", {})
        rows.append({"trial": tid, "steps": len(rep["steps"]), "stride_length_m": s["stride_length_m"]["mean"],
                     "stance_pct": s["stance_pct"]["mean"], "knee_peak_L_deg": ps.get("L", {}).get("mean"),
                     "knee_peak_R_deg": ps.get("R", {}).get("mean"),
                     "truth": _truth_summary(Path(stores[tid])) if tid in stores else {}})
    return rows


def run_demo(out: Path, subjects: int = 2, trials: int = 2, duration_s: float = 4.0, seed: int = 0,
             force_mocap: bool = False, echo: Any = print) -> int:
    from kinegait.cohort import TrialInput
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import load_pipeline

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_MARKER).write_text("written by kinegait demo: its --out replaces this folder\n")
    inputs: list[TrialInput] = []
    pipeline_file = PIPELINES / "paper.yaml"
    missing = _registry_has(IMAGE_STAGES)
    used_images = False
    if not force_mocap and not missing:
        made = simulate_image_cohort(out / "sim", subjects, trials, duration_s, seed)
        if made:
            echo("simulating the cohort with the simulator source (kinegait.stages.source.simulated)")
        else:
            echo("NOTE: the simulator source is not available; rendering the cohort with the compact synthetic "
                 "walker (stages/common/synthetic_markers.py) instead")
            made = write_synthetic_image_cohort(out / "stores", subjects, trials, duration_s, seed)
        inputs = [TrialInput(str(p)) if not isinstance(p, TrialInput) else p for p in made]
        used_images = True
    if not used_images:
        why = "--mocap given" if force_mocap else f"image stages not installed: {', '.join(missing)}"
        echo(f"NOTE: running pipelines/mocap.yaml on generated marker trajectories ({why}); "
             "no images are rendered, so detect/identify are not exercised.")
        # a physiotherapist read the printed knee peaks (77-78 deg on every subject) as the analysis being off
        hemi = [f"S{s + 1:02d}" for s in range(subjects) if hemiparetic_like(s)]
        named = ", ".join(hemi[:4]) + (", ..." if len(hemi) > 4 else "")
        echo("NOTE: the trajectories come from a geometric walker, not a patient model: its swing knee flexion "
             "(about 75-80 deg) is above a healthy adult's (~60 deg)"
             + (f", and its hemiparetic-like subjects ({named}) differ only in stance time and step "
                "length." if hemi else "."))
        pipeline_file = PIPELINES / "mocap.yaml"
        inputs = [TrialInput(str(p)) for p in write_walker_cohort(out / "generated", subjects, trials, duration_s, seed)]
    if not pipeline_file.is_file():
        echo(f"error: {pipeline_file} not found (the demo runs from a source checkout)")
        return 1
    pipe = load_pipeline(pipeline_file)
    echo(f"running {pipeline_file.name} on {len(inputs)} trials -> {out}")
    res = run_pipeline(pipe, inputs, RunOptions(out_dir=out))
    stores = {}
    for tr in json.loads(res.report_path.read_text())["trials"] if res.report_path else []:
        stores[tr["trial"]] = tr["store"]
    rows = results_table(out, list(stores), stores)
    echo("")
    echo(f"{'trial':<12} {'steps':>9} {'stride m':>15} {'stance %':>15} {'knee peak L deg':>15} {'knee peak R deg':>15}")
    for r in rows:
        if "error" in r:
            echo(f"{r['trial']:<12} {r['error']}")
            continue
        t = r["truth"]
        echo(f"{r['trial']:<12} {_fmt(r['steps'], t.get('steps'), 0):>9} {_fmt(r['stride_length_m'], t.get('stride_length_m'), 3):>15} "
             f"{_fmt(r['stance_pct'], t.get('stance_pct'), 1):>15} "
             f"{_fmt(r['knee_peak_L_deg'], t.get('knee_peak_L_deg'), 1):>15} {_fmt(r['knee_peak_R_deg'], t.get('knee_peak_R_deg'), 1):>15}")
    echo("(truth in brackets" + ("; truth steps count the whole trial, also where the subject is outside the camera "
                                   "view)" if pipe.nodes[pipe.source].plugin.name != "mocap" else ")"))
    echo("")
    for f in res.failures:
        echo(f"FAILED {f.get('trial')} {f.get('node')}: {f.get('error')}")
    echo(f"reports: {out}/<trial>/report.html, cohort: {out}/cohort.html ({time.perf_counter() - t0:.1f} s)")
    return 1 if res.failures else 0


def register(app: typer.Typer) -> None:
    """Add ``kinegait demo`` to the main app."""

    @app.command("demo")
    def demo(out: Path = typer.Option(Path("kinegait-demo"), "--out", help="output folder (replaced)"),
             subjects: int = typer.Option(2, min=1, max=10, help="simulated subjects"),
             trials: int = typer.Option(2, min=1, max=10, help="trials per subject"),
             duration_s: float = typer.Option(4.0, min=2.0, max=20.0, help="length of each trial, s"),
             seed: int = typer.Option(0, help="random seed of the simulated cohort"),
             mocap: bool = typer.Option(False, "--mocap", help="skip images: run pipelines/mocap.yaml on generated trajectories")) -> None:
        """Simulate a small cohort, run the paper's pipeline on it and print results against truth."""
        if out.exists():
            if not out.is_dir() or (any(out.iterdir()) and not is_demo_folder(out)):
                typer.echo(f"error: {out} exists and has no {DEMO_MARKER} marker, so it was not written by "
                           "kinegait demo (the demo replaces its --out folder); choose another --out (a folder of "
                           "an older demo, from before the marker, is to be removed by hand)", err=True)
                raise typer.Exit(2)
            shutil.rmtree(out)
        raise typer.Exit(run_demo(out, subjects, trials, duration_s, seed, mocap, typer.echo))
