"""Source: a simulated Kinect v2 recording (IR + depth + exact truth) of generated or real gait.

Trial inputs:

* a motion file (``.c3d``, ``.trc`` or the realgait ``.npz``): rendered with its own motion, marker
  map chosen automatically (or ``marker_map`` in the Config);
* a small YAML trial description ``*.sim.yaml``::

      pattern: hemiparetic        # healthy | hemiparetic | stiff-knee | slow | static
      seed: 3
      subject: S01
      anthropometry: {height_m: 1.68}
      speed_m_s: 0.6              # optional; pattern default otherwise
      cadence_steps_min: 84       # optional
      n_strides: 4
      affected_side: R
      duration_s: 3.0             # static trials only
      motion: ../walk.c3d         # optional: render this motion file instead (relative to the YAML)
      camera: {distance_m: 2.6, height_m: 0.95}   # optional overrides of the Config

Writes ``frames/`` (through ``store.frames_writer()``, in blocks), ``truth/`` (the agreed layout) and
the store attributes intrinsics, frame rate, scene floor corners and subject model.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml
from kinegait.stages.common.mocap_io import load_motion, map_to_model
from kinegait.stages.source.simulator.engine import PreparedTrial, SimParams, prepare, render_frames
from kinegait.stages.source.simulator.gaitgen import (
    PATTERNS,
    Anthropometry,
    GaitParams,
    GeneratedGait,
    generate_gait,
    generate_static,
)
from kinegait.stages.source.simulator.sensor import SensorParams
from pydantic import Field

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import TrialStore
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, SceneCalibration

MOTION_SUFFIXES = (".c3d", ".trc", ".npz")
SIM_SUFFIX = ".sim.yaml"
_SPEC_KEYS = {"pattern", "seed", "subject", "anthropometry", "speed_m_s", "cadence_steps_min", "n_strides",
              "affected_side", "duration_s", "motion", "marker_map", "camera", "stride_time_cv", "knee_swing_deg",
              "condition", "visit"}


class SimSpecError(ValueError):
    """A ``*.sim.yaml`` trial description is invalid (the message names the file and key)."""


#: Accepted ranges of the simulator's settings (inclusive; shared by the Config and the CLI options).
#: Camera distance: the Kinect v2's reliable depth range is 0.5-4.5 m. Camera height: above the
#: floor, under a ceiling. Marker diameter: 3 mm (facial markers) to 10 cm. Dropped frames: a
#: recording that loses more than half its frames is no gait recording (and 1 leaves none).
DISTANCE_RANGE_M = (0.5, 4.5)
CAMERA_HEIGHT_RANGE_M = (0.05, 2.5)
MARKER_DIAMETER_RANGE_M = (0.003, 0.1)
DROP_PROB_RANGE = (0.0, 0.5)
#: Subject stature the body model is built for, m (the range a subject file accepts; 175 is centimetres).
SUBJECT_HEIGHT_RANGE_M = (0.9, 2.5)
#: Generated walk length, full strides; static trial length, s.
N_STRIDES_RANGE = (1, 50)
DURATION_RANGE_S = (0.2, 120.0)


class SimulatedConfig(StageConfig):
    distance_m: float = Field(2.75, ge=DISTANCE_RANGE_M[0], le=DISTANCE_RANGE_M[1],
                              description="camera distance from the line of progression, m (2.5-3 m)")
    height_m: float = Field(0.90, ge=CAMERA_HEIGHT_RANGE_M[0], le=CAMERA_HEIGHT_RANGE_M[1],
                            description="camera height above the floor (about hip height), m")
    marker_diameter_m: float = Field(0.025, ge=MARKER_DIAMETER_RANGE_M[0], le=MARKER_DIAMETER_RANGE_M[1],
                                     description="retro-reflective marker diameter, m")
    frame_rate_hz: float = Field(30.0, gt=0.0, le=1000.0, description="nominal frame rate, Hz")
    jitter_us: float = Field(500.0, ge=0.0, description="timestamp jitter (Gaussian SD), us")
    drop_prob: float = Field(0.01, ge=DROP_PROB_RANGE[0], le=DROP_PROB_RANGE[1],
                             description="probability that a frame is dropped, 0..0.5")
    axial_noise: bool = Field(True, description="Fankhauser 2015 axial depth noise on/off")
    lateral_noise: bool = Field(True, description="lateral edge jitter on/off")
    flying_pixels: bool = Field(True, description="mixed depth at depth edges on/off")
    edge_filter: bool = Field(False, description="zero flying pixels like libfreenect2's edge-aware filter")
    ir_noise: bool = Field(True, description="IR shot and read noise on/off")
    hollow_markers: bool = Field(False, description="dark-centre markers when their radius >= 3 px")
    seed_offset: int = Field(0, ge=0, description="added to every trial's seed (independent replicates), count")
    marker_map: str | None = Field(None, description="marker map for motion files (name or YAML path); None = auto")
    block_frames: int = Field(32, ge=1, description="frames rendered and written per block, frames")


def sim_params(cfg: SimulatedConfig, camera: dict[str, Any] | None = None) -> SimParams:
    cam = camera or {}
    sensor = SensorParams(axial_noise=cfg.axial_noise, lateral_noise=cfg.lateral_noise,
                          flying_pixels=cfg.flying_pixels, edge_filter=cfg.edge_filter, ir_noise=cfg.ir_noise,
                          hollow_markers=cfg.hollow_markers)
    return SimParams(distance_m=float(cam.get("distance_m", cfg.distance_m)), height_m=float(cam.get("height_m", cfg.height_m)),
                     marker_diameter_m=cfg.marker_diameter_m, rate_hz=cfg.frame_rate_hz, jitter_us=cfg.jitter_us,
                     drop_prob=cfg.drop_prob, intrinsics=KINECT_V2_DEFAULT_INTRINSICS, sensor=sensor,
                     block_frames=cfg.block_frames)


def read_sim_spec(path: str | Path) -> dict[str, Any]:
    """Parse and check a ``*.sim.yaml`` trial description."""
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:  # not text: was a bare UnicodeDecodeError
        raise SimSpecError(f"{p}: cannot read trial description: {exc}") from exc
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise SimSpecError(f"{p}: expected a mapping (pattern, seed, ...), got {type(doc).__name__}")
    unknown = sorted(set(doc) - _SPEC_KEYS)
    if unknown:
        raise SimSpecError(f"{p}: unknown key(s) {', '.join(unknown)}; expected some of {', '.join(sorted(_SPEC_KEYS))}")
    pat = doc.get("pattern", "healthy")
    if pat not in (*PATTERNS, "static"):
        raise SimSpecError(f"{p}: pattern: {pat!r} is not one of {', '.join((*PATTERNS, 'static'))}")
    problems = _spec_value_problems(doc)
    if problems:
        raise SimSpecError("\n".join(f"{p}: {msg}" for msg in problems))
    if "motion" in doc:
        m = Path(str(doc["motion"]))
        doc["motion"] = str(m if m.is_absolute() else (p.parent / m))
    return doc


#: Accepted ranges of a trial description's optional gait settings (inclusive).
SPEED_RANGE_M_S = (0.05, 3.0)
CADENCE_RANGE_STEPS_MIN = (10.0, 250.0)
STRIDE_TIME_CV_RANGE = (0.0, 0.5)
KNEE_SWING_RANGE_DEG = (0.0, 120.0)
_CAMERA_KEYS = {"distance_m": (DISTANCE_RANGE_M, "m"), "height_m": (CAMERA_HEIGHT_RANGE_M, "m")}


def _number(v: Any) -> bool:
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int beyond a float's range
        return False


def _spec_value_problems(doc: dict[str, Any]) -> list[str]:
    """What is wrong with the values of a trial description (each ``key: what``). They went to the
    generator unchecked: a negative speed or a misspelt camera key rendered a trial without a word, a
    cadence of 0 or a seed 'abc' ended in a bare ZeroDivisionError / ValueError naming no file."""
    out: list[str] = []
    seed = doc.get("seed", 0)
    if not (_number(seed) and float(seed).is_integer() and 0 <= seed < 2**63):
        # numpy's SeedSequence takes non-negative whole numbers; -1 ended in its bare ValueError
        out.append(f"seed: {seed!r}, expected a whole number from 0 to 2**63 - 1")
    for key in ("subject", "condition", "visit", "motion", "marker_map"):
        v = doc.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, str | int | float)):
            out.append(f"{key}: {v!r}, expected a single value (text)")
    for key, (lo, hi), unit in (("speed_m_s", SPEED_RANGE_M_S, "m/s"),
                                ("cadence_steps_min", CADENCE_RANGE_STEPS_MIN, "steps/min"),
                                ("stride_time_cv", STRIDE_TIME_CV_RANGE, ""),
                                ("knee_swing_deg", KNEE_SWING_RANGE_DEG, "deg")):
        v = doc.get(key)
        if v is not None and not (_number(v) and lo <= v <= hi):
            out.append(f"{key}: {v!r} is outside the accepted range {lo:g}-{hi:g} {unit}".rstrip())
    side = doc.get("affected_side", "R")
    if side not in ("L", "R"):
        out.append(f"affected_side: {side!r}, expected 'L' or 'R'")
    anthro = doc.get("anthropometry")
    if anthro is not None:
        fields = [f.name for f in dataclasses.fields(Anthropometry)]
        if not isinstance(anthro, dict):
            out.append(f"anthropometry: {anthro!r}, expected a mapping of body dimensions in m ({', '.join(fields)})")
        else:
            for k, v in anthro.items():
                if k not in fields:
                    near = difflib.get_close_matches(str(k), fields, n=1)
                    out.append(f"anthropometry.{k}: unknown dimension" + (f"; did you mean {near[0]!r}?" if near
                                                                        else f" (expected some of {', '.join(fields)})"))
                elif not (_number(v) and v > 0):
                    out.append(f"anthropometry.{k}: {v!r}, expected a positive length in m")
    cam = doc.get("camera")
    if cam is not None:
        if not isinstance(cam, dict):
            out.append(f"camera: {cam!r}, expected a mapping with distance_m and/or height_m")
        else:
            for k, v in cam.items():
                if k not in _CAMERA_KEYS:
                    near = difflib.get_close_matches(str(k), list(_CAMERA_KEYS), n=1)
                    out.append(f"camera.{k}: unknown key" + (f"; did you mean {near[0]!r}?" if near
                                                             else " (expected distance_m, height_m)"))
                    continue
                (lo, hi), unit = _CAMERA_KEYS[k]
                if not (_number(v) and lo <= v <= hi):
                    out.append(f"camera.{k}: {v!r} is outside the accepted range {lo:g}-{hi:g} {unit}")
    return out


def _in_range(name: str, value: Any, lo: float, hi: float, unit: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) \
            or not lo <= value <= hi:
        raise SimSpecError(f"{name}: {value!r} is outside the accepted range {lo:g}-{hi:g} {unit}".rstrip())


def check_spec_ranges(spec: dict[str, Any]) -> None:
    """Refuse generated-trial settings no body or walk can have (:class:`SimSpecError` naming the
    key and the accepted range): the stature (:data:`SUBJECT_HEIGHT_RANGE_M`; 175 is centimetres,
    which before left the ankle's inverse kinematics all NaN), ``n_strides``, ``duration_s``."""
    h = (spec.get("anthropometry") or {}).get("height_m", 1.75)
    _in_range("anthropometry.height_m (subject height)", h, *SUBJECT_HEIGHT_RANGE_M, "m")
    if "n_strides" in spec:
        n = spec["n_strides"]
        if isinstance(n, float) and n.is_integer():
            n = int(n)
        if not isinstance(n, int) or isinstance(n, bool):
            raise SimSpecError(f"n_strides: {n!r} is not a whole number of strides")
        _in_range("n_strides", n, *N_STRIDES_RANGE, "strides")
    if "duration_s" in spec:
        _in_range("duration_s", spec["duration_s"], *DURATION_RANGE_S, "s")


def build_motion(spec: dict[str, Any], seed: int, marker_radius_m: float, marker_map: str | None = None
                 ) -> GeneratedGait | Any:
    """The motion of a trial description: a generated gait, a static trial, or a mapped motion file."""
    if spec.get("motion"):
        return map_to_model(load_motion(spec["motion"]), spec.get("marker_map", marker_map))
    anthro_d = dict(spec.get("anthropometry") or {})
    try:
        anthro = Anthropometry(**anthro_d)
    except TypeError as exc:
        raise SimSpecError(f"anthropometry: {exc}") from exc
    check_spec_ranges(spec)
    if spec.get("pattern", "healthy") == "static":
        return generate_static(anthro, float(spec.get("duration_s", 3.0)), seed, marker_radius_m)
    gp = GaitParams(pattern=spec.get("pattern", "healthy"), speed_m_s=spec.get("speed_m_s"),
                    cadence_steps_min=spec.get("cadence_steps_min"), stride_time_cv=spec.get("stride_time_cv"),
                    affected_side=spec.get("affected_side", "R"), n_strides=int(spec.get("n_strides", 4)),
                    knee_swing_deg=spec.get("knee_swing_deg"))
    return generate_gait(gp, anthro, seed, marker_radius_m)


def write_simulation(store: TrialStore, prep: PreparedTrial, params: SimParams, seed: int,
                     subject_id: str | None = None, extra_attrs: dict[str, Any] | None = None) -> None:
    """Render ``prep`` into ``store``: frames in blocks, then ``truth/`` and the trial attributes."""
    w = store.frames_writer(params.height, params.width)
    for ir, depth, ts in render_frames(prep, params, seed):
        w.append(ir, depth, ts)
    tr = prep.truth
    g = store.group("truth")
    arrays: dict[str, tuple[np.ndarray, tuple[str, ...]]] = {
        "marker_position_m": (tr.marker_position_m.astype(np.float64), ("frame", "marker", "xyz")),
        "marker_px": (tr.marker_px.astype(np.float32), ("frame", "marker", "uv")),
        "visibility": (tr.visibility.astype(np.int8), ("frame", "marker")),
        "knee_angle_deg": (tr.knee_angle_deg.astype(np.float64), ("frame", "side")),
        "distractor_px": (tr.distractor_px.astype(np.float32), ("distractor", "uv")),
        "distractor_position_m": (tr.distractor_position_m.astype(np.float64), ("distractor", "xyz")),
        "time_s": (prep.time_s.astype(np.float64), ("frame",))}
    if tr.visible_fraction is not None:
        arrays["visible_fraction"] = (tr.visible_fraction.astype(np.float32), ("frame", "marker"))
    for name, (arr, dims) in arrays.items():
        a = g.create_array(name, shape=arr.shape, dtype=arr.dtype, dimension_names=dims, overwrite=True,
                           chunks=tuple(max(1, s) for s in arr.shape),
                           fill_value=np.nan if arr.dtype.kind == "f" else 0)
        if arr.size:
            a[...] = arr
    attrs = {**tr.attrs, "seed": seed, "knee_angle_columns": ["L", "R"], **(extra_attrs or {})}
    g.attrs.update(_jsonable(attrs))
    # The body's true dimensions stay in truth/ (attrs "subject_model"), not in the trial's facts:
    # identify takes facts as measured dimensions, and a recording comes without them unless the
    # clinic measured them (`kinegait subject apply`); before, every simulated trial handed
    # identify its true stature and joint heights, which flattered the end-to-end figures.
    changes: dict[str, Any] = {"intrinsics": params.intrinsics, "frame_rate_hz": params.rate_hz,
                               "width": params.width, "height": params.height, "mirrored": False,
                               "scene": SceneCalibration(floor_corners_camera_m=prep.scene.floor_corners_camera_m())}
    if subject_id:
        changes["subject_id"] = subject_id
    store.update_info(**changes)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


class SimulatedSource(SourceStage):
    """Simulated Kinect v2 IR + depth of generated or motion-captured gait, with exact truth."""

    name = "simulated"
    # 2: the rendered head top at height_m (was 0.975 H). 3: toe rocker at the end of stance (heel
    # higher and faster at toe off, as in real gait) and no vertical ankle-velocity jump at toe off / heel strike.
    # 4: the foot leaves the floor moving forward (toe roll-off over the last 7 % of stance, foot pitch rate
    # peaking at toe off): heel / toe forward speed at toe off 1.36 / 0.56 -> ~2.3 / ~1.2 m/s (real 2.45 / 1.19)
    # 5: real captures only (generated trials bit-identical): the leg markers (FEM, ANK, HEE, TOE) are moved
    # along Y onto the body's surface facing the camera (body.place_markers_on_body: thigh wands, midline toe
    # markers -> the method's skin-mounted lateral protocol); marker truth Y and the 3-point knee truth change.
    # 6: real captures whose hip markers are virtual joint centres (OpenCap's R_HJC / L_HJC; generated
    # trials and other captures bit-identical): the HIP markers move laterally onto the greater trochanter
    # (body.trochanter_markers); inside the pelvis they were hidden in every frame, no knee angle could be measured.
    # 7: truth only (frames bit-identical): a marker whose disc is cut by the image's border is visible when at
    # least half of the disc is seen in the image (SphereFootprint.seen_fraction), else code 2 (outside view);
    # the unoccluded part beyond the border counted as visible, so an in-image part hidden behind the other
    # leg (or a disc mostly beyond the border) was truth the camera could not see.
    # 8: real-motion renders only (generated gait bit-identical): the far leg's mirrored markers follow a pelvis
    # midline that bridges a missing hip marker by the other one shifted by half their median separation
    # (body.pelvis_midline_y); the mean of the markers present jumped half a pelvis width where one was missing
    # (the s09 render's far leg moved 0.12 m in depth between two frames, twice).
    version = "8"
    Config: ClassVar[type[StageConfig]] = SimulatedConfig

    @classmethod
    def accepts(cls, src: str) -> bool:
        s = str(src).lower()
        return s.endswith(SIM_SUFFIX) or s.endswith(MOTION_SUFFIXES)

    def trial_id(self, src: str) -> str:
        name = Path(src).name
        return name[: -len(SIM_SUFFIX)] if name.lower().endswith(SIM_SUFFIX) else name.split(".")[0]

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        cfg: SimulatedConfig = self.config  # type: ignore[assignment]
        if str(src).lower().endswith(SIM_SUFFIX):
            spec = read_sim_spec(src)
        elif str(src).lower().endswith(MOTION_SUFFIXES):
            spec = {"motion": str(src)}
        else:
            raise SimSpecError(f"{src}: expected a {SIM_SUFFIX} trial description or a motion file ({', '.join(MOTION_SUFFIXES)})")
        seed = int(spec.get("seed", 0)) + cfg.seed_offset
        params = sim_params(cfg, spec.get("camera"))
        try:
            motion = build_motion(spec, seed, cfg.marker_diameter_m / 2, cfg.marker_map)
        except SimSpecError as exc:
            raise SimSpecError(f"{src}: {exc}") from exc
        prep = prepare(motion, params, seed)
        write_simulation(store, prep, params, seed, subject_id=spec.get("subject"),
                         extra_attrs={"trial_description": _jsonable(spec)})


# ------------------------------------------------------------------------------------ trials and cohorts
COHORT_PATTERNS: tuple[str, ...] = ("healthy", "hemiparetic", "stiff-knee", "slow", "healthy")


def simulate_trial(out: str | Path, spec: dict[str, Any], *, config: SimulatedConfig | None = None,
                   trial_id: str | None = None, subject_id: str | None = None, overwrite: bool = False,
                   manifest: dict[str, str] | None = None) -> Path:
    """Render one trial description (see the module docstring) into a new trial store ``out``.

    Written under a temporary name and published when complete (``TrialStore.create``).
    """
    from kinegait.hashing import hash_json
    from kinegait.trial import TrialInfo

    cfg = config or SimulatedConfig()
    outp = Path(out)
    seed = int(spec.get("seed", 0)) + cfg.seed_offset
    params = sim_params(cfg, spec.get("camera"))
    motion = build_motion(spec, seed, cfg.marker_diameter_m / 2, cfg.marker_map)
    prep = prepare(motion, params, seed)
    source = {"plugin": SimulatedSource.name, "version": SimulatedSource.version, "config": cfg.model_dump(mode="json"),
              "input": _jsonable(spec), "fingerprint": hash_json(_jsonable(spec))}
    info = TrialInfo(trial_id=trial_id or outp.name.split(".")[0], subject_id=subject_id or spec.get("subject") or "unknown",
                     manifest=dict(manifest or {}), source=source)
    with TrialStore.create(outp, info, overwrite=overwrite) as store:
        write_simulation(store, prep, params, seed, subject_id=subject_id or spec.get("subject"),
                         extra_attrs={"trial_description": _jsonable(spec)})
    return outp


def cohort_outputs(out: str | Path, subjects: int, trials: int, static: bool = True) -> list[Path]:
    """The paths :func:`simulate_cohort` writes: the static stores, the walking stores, manifest.csv."""
    outd = Path(out)
    sids = [f"S{s + 1:02d}" for s in range(subjects)]
    paths = [outd / "static" / f"{sid}_static.zarr" for sid in sids] if static else []
    paths += [outd / f"{sid}_T{k + 1:02d}.zarr" for sid in sids for k in range(trials)]
    return [*paths, outd / "manifest.csv"]


def simulate_cohort(out: str | Path, subjects: int = 5, trials: int = 8, *, pattern: str | None = None,
                    seed: int = 0, n_strides: int | None = None, duration_s: float | None = None,
                    static: bool = True, config: SimulatedConfig | None = None, overwrite: bool = True,
                    echo: Any = None) -> list[Any]:
    """A cohort like the method's validation study: ``subjects`` x ``trials`` walking trials
    (visits 1 and 2 split the trials in halves), a static standing trial per subject under
    ``static/``, and ``manifest.csv`` (columns trial, subject, condition, visit).

    Without ``pattern`` the subjects cycle through :data:`COHORT_PATTERNS`. Subject heights are
    drawn from N(1.72, 0.08) m (adult stature spread) deterministically from ``seed``.
    Returns the walking trials as :class:`kinegait.cohort.TrialInput`. With ``overwrite=False``
    a :class:`FileExistsError` naming the existing outputs (:func:`cohort_outputs`) is raised
    before anything is written.
    """
    import csv

    from kinegait.cohort import TrialInput

    outd = Path(out)
    if not overwrite:
        existing = [p for p in cohort_outputs(outd, subjects, trials, static) if p.exists()]
        if existing:  # checked before anything is written: a half-replaced cohort is worse than none
            raise FileExistsError(f"{outd}: already holds {len(existing)} of the cohort's outputs "
                                  f"({', '.join(str(p.relative_to(outd)) for p in existing[:8])}"
                                  f"{', ...' if len(existing) > 8 else ''}) (use --overwrite)")
    outd.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows: list[dict[str, str]] = []
    made: list[Any] = []
    for s in range(subjects):
        sid = f"S{s + 1:02d}"
        pat = pattern or COHORT_PATTERNS[s % len(COHORT_PATTERNS)]
        height = float(np.clip(rng.normal(1.72, 0.08), 1.5, 1.95))
        side = "R" if rng.random() < 0.5 else "L"
        if static:
            spec_s = {"pattern": "static", "seed": seed * 1000 + s * 100 + 99, "subject": sid,
                      "anthropometry": {"height_m": height}, "duration_s": 2.0}
            simulate_trial(outd / "static" / f"{sid}_static.zarr", spec_s, config=config, subject_id=sid,
                           overwrite=overwrite, manifest={"condition": "static", "visit": "1"})
        for k in range(trials):
            visit = "1" if k < (trials + 1) // 2 else "2"
            spec: dict[str, Any] = {"pattern": pat, "seed": seed * 1000 + s * 100 + k, "subject": sid,
                                    "anthropometry": {"height_m": height}, "affected_side": side}
            if n_strides is not None:
                spec["n_strides"] = n_strides
            elif duration_s is not None:
                from kinegait.stages.source.simulator.gaitgen import PATTERN_DEFAULTS

                stride_t = 120.0 / PATTERN_DEFAULTS[pat]["cadence"]
                spec["n_strides"] = max(2, round(duration_s / stride_t))
            tid = f"{sid}_T{k + 1:02d}"
            path = outd / f"{tid}.zarr"
            simulate_trial(path, spec, config=config, trial_id=tid, subject_id=sid, overwrite=overwrite,
                           manifest={"condition": pat, "visit": visit})
            rows.append({"trial": path.name, "subject": sid, "condition": pat, "visit": visit})
            made.append(TrialInput(str(path), tid, sid, {"condition": pat, "visit": visit}))
            if echo:
                echo(f"wrote {path}")
    tmp = outd / "manifest.csv.tmp"
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["trial", "subject", "condition", "visit"])
        w.writeheader()
        w.writerows(rows)
    tmp.replace(outd / "manifest.csv")
    return made
