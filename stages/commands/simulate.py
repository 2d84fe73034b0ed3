"""``kinegait simulate trial|cohort``: simulated Kinect v2 trial stores with exact ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, NoReturn

import typer

PATTERN_HELP = "healthy | hemiparetic | stiff-knee | slow"

sim_app = typer.Typer(help="Simulate Kinect v2 recordings of walking (or standing) subjects with exact truth.",
                      no_args_is_help=True)


def _fail(msg: str, code: int) -> NoReturn:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _check_range(option: str, value: float, bounds: tuple[float, float], unit: str) -> None:
    """Exit 2 naming ``option`` and its accepted range when ``value`` is outside ``bounds`` (inclusive)."""
    lo, hi = bounds
    if not lo <= value <= hi:  # NaN fails too
        _fail(f"{option} {value:g}: outside the accepted range {lo:g}-{hi:g}{' ' + unit if unit else ''}", 2)


def _check_sensor(distance_m: float, height_m: float, marker_diameter_m: float, drop_prob: float) -> None:
    from kinegait.stages.source import simulated as sim

    _check_range("--distance", distance_m, sim.DISTANCE_RANGE_M, "m (the Kinect v2's reliable depth range)")
    _check_range("--camera-height", height_m, sim.CAMERA_HEIGHT_RANGE_M, "m above the floor")
    _check_range("--marker-diameter", marker_diameter_m, sim.MARKER_DIAMETER_RANGE_M, "m")
    _check_range("--drop-prob", drop_prob, sim.DROP_PROB_RANGE, "(probability of a dropped frame)")


def _config(distance_m: float, height_m: float, marker_diameter_m: float, hollow: bool, no_noise: bool, drop_prob: float):
    from kinegait.stages.source.simulated import SimulatedConfig

    return SimulatedConfig(distance_m=distance_m, height_m=height_m, marker_diameter_m=marker_diameter_m,
                           hollow_markers=hollow, drop_prob=drop_prob,
                           **({"axial_noise": False, "lateral_noise": False, "flying_pixels": False, "ir_noise": False,
                               "jitter_us": 0.0} if no_noise else {}))


#: Full strides of a generated walk when ``--n-strides`` is not given, the same for ``simulate trial``
#: and ``simulate cohort`` (``trial`` made 4 and ``cohort`` 3). 3, not the simulator's own 4: the cohorts
#: the README's figures were measured on (held-out cohort, ablation and scale runs) were simulated with
#: ``simulate cohort``'s default, so its trials stay as they were.
N_STRIDES = 3


@sim_app.command("trial")
def trial(
    out: Annotated[Path, typer.Argument(help="trial store to write (OUT.zarr)")],
    pattern: Annotated[str, typer.Option(help=PATTERN_HELP)] = "healthy",
    seed: Annotated[int, typer.Option(help="random seed (gait variability, noise, dropped frames)")] = 0,
    motion: Annotated[Path | None, typer.Option(help="render this motion file (.c3d/.trc/.npz) instead")] = None,
    static: Annotated[bool, typer.Option("--static", help="a standing trial for subject modelling")] = False,
    n_strides: Annotated[int, typer.Option(help="full strides of the generated walk")] = N_STRIDES,
    duration: Annotated[float, typer.Option(help="length of a --static trial, s")] = 3.0,
    height: Annotated[float, typer.Option("--subject-height", help="subject height, m")] = 1.75,
    subject: Annotated[str, typer.Option(help="subject id")] = "S01",
    marker_map: Annotated[str | None, typer.Option(help="marker map for --motion (name or YAML); default auto")] = None,
    distance_m: Annotated[float, typer.Option("--distance", help="camera distance from the walkway, m")] = 2.75,
    height_m: Annotated[float, typer.Option("--camera-height", help="camera height, m")] = 0.9,
    marker_diameter_m: Annotated[float, typer.Option("--marker-diameter", help="marker diameter, m")] = 0.025,
    hollow: Annotated[bool, typer.Option("--hollow", help="dark-centre markers at close range")] = False,
    no_noise: Annotated[bool, typer.Option("--no-noise", help="switch the sensor noise off")] = False,
    drop_prob: Annotated[float, typer.Option(help="probability of a dropped frame")] = 0.01,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing store")] = False,
) -> None:
    """Simulate one trial into OUT.zarr."""
    from kinegait.stages.common.mocap_io import MotionFileError
    from kinegait.stages.source.simulated import SimSpecError, simulate_trial
    from kinegait.stages.source.simulator.gaitgen import PATTERNS

    from kinegait.store import TrialStore

    if out.suffix != ".zarr":
        _fail(f"{out}: a trial store path must end in .zarr", 2)
    if out.exists() and not overwrite:
        _fail(f"{out}: already exists (use --overwrite)", 2)
    if out.exists() and not TrialStore.is_store(out):  # --overwrite replaced any folder or file
        _fail(f"{out}: exists and is not a trial store; --overwrite replaces trial stores only", 2)
    if pattern not in PATTERNS:
        _fail(f"--pattern {pattern!r}: expected one of {', '.join(PATTERNS)}", 2)
    if motion is not None and motion.is_dir():
        _fail(f"--motion {motion}: is a folder, expected a motion file (.c3d, .trc or .npz)", 2)
    if motion is not None and not motion.is_file():
        _fail(f"--motion {motion}: no such file", 2)
    from kinegait.stages.source import simulated as sim

    _check_sensor(distance_m, height_m, marker_diameter_m, drop_prob)
    _check_range("--subject-height", height, sim.SUBJECT_HEIGHT_RANGE_M, "m (metres, not centimetres)")
    _check_range("--n-strides", n_strides, sim.N_STRIDES_RANGE, "strides")
    if static:
        _check_range("--duration", duration, sim.DURATION_RANGE_S, "s")
    spec: dict = {"pattern": "static" if static else pattern, "seed": seed, "subject": subject,
                  "anthropometry": {"height_m": height}, "n_strides": n_strides}
    if static:
        spec["duration_s"] = duration
    if motion is not None:
        spec = {"motion": str(motion), "seed": seed, "subject": subject}
        if marker_map:
            spec["marker_map"] = marker_map
    try:
        cfg = _config(distance_m, height_m, marker_diameter_m, hollow, no_noise, drop_prob)
        path = simulate_trial(out, spec, config=cfg, subject_id=subject, overwrite=overwrite)
    except (SimSpecError, MotionFileError, ValueError) as exc:
        _fail(str(exc), 2)
    except Exception as exc:
        _fail(f"simulation failed: {type(exc).__name__}: {exc}", 1)
    st = TrialStore.open(path)
    g = st.root["truth"]

    def count(key: str) -> int:
        items = g.attrs.get(key, [])
        if not isinstance(items, list):
            raise TypeError(f"{path}: truth attribute {key!r} is {items!r}, expected a list")
        return len(items)

    typer.echo(f"wrote {path}: {st.n_frames} frames, {count('events')} events, "
               f"{count('strides')} strides, {g.attrs.get('n_dropped_frames', 0)} dropped frames")


@sim_app.command("cohort")
def cohort(
    out_dir: Annotated[Path, typer.Argument(help="output folder (stores + manifest.csv)")],
    subjects: Annotated[int, typer.Option(min=1, help="number of subjects")] = 5,
    trials: Annotated[int, typer.Option(min=1, help="walking trials per subject")] = 8,
    pattern: Annotated[str | None, typer.Option(help=f"{PATTERN_HELP}; default: subjects cycle through them")] = None,
    seed: Annotated[int, typer.Option(help="cohort seed")] = 0,
    n_strides: Annotated[int, typer.Option(help="full strides per trial")] = N_STRIDES,
    static: Annotated[bool, typer.Option("--static/--no-static", help="a static trial per subject (static/)")] = True,
    distance_m: Annotated[float, typer.Option("--distance", help="camera distance from the walkway, m")] = 2.75,
    marker_diameter_m: Annotated[float, typer.Option("--marker-diameter", help="marker diameter, m")] = 0.025,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace the cohort's stores and manifest.csv "
                                            "where they exist")] = False,
) -> None:
    """Simulate a cohort (default 5 subjects x 8 trials, like the method's validation study)."""
    from kinegait.stages.source import simulated as sim
    from kinegait.stages.source.simulated import cohort_outputs, simulate_cohort
    from kinegait.stages.source.simulator.gaitgen import PATTERNS

    if pattern is not None and pattern not in PATTERNS:
        _fail(f"--pattern {pattern!r}: expected one of {', '.join(PATTERNS)}", 2)
    if out_dir.exists() and not out_dir.is_dir():
        _fail(f"{out_dir}: exists and is not a folder", 2)
    _check_sensor(distance_m, 0.9, marker_diameter_m, 0.01)
    _check_range("--n-strides", n_strides, sim.N_STRIDES_RANGE, "strides")
    existing = [p for p in cohort_outputs(out_dir, subjects, trials, static) if p.exists()]
    if existing and not overwrite:  # as `simulate trial`: never replace processed stores unasked
        listed = "\n".join(f"  {p}" for p in existing[:20]) + (f"\n  ... ({len(existing) - 20} more)"
                                                             if len(existing) > 20 else "")
        _fail(f"{out_dir}: {len(existing)} of the cohort's outputs already exist (use --overwrite):\n{listed}", 2)
    try:
        cfg = _config(distance_m, 0.9, marker_diameter_m, False, False, 0.01)
        made = simulate_cohort(out_dir, subjects, trials, pattern=pattern, seed=seed, n_strides=n_strides,
                               static=static, config=cfg, overwrite=overwrite, echo=typer.echo)
    except Exception as exc:
        _fail(f"simulation failed: {type(exc).__name__}: {exc}", 1)
    typer.echo(f"wrote {len(made)} trials and {out_dir / 'manifest.csv'}")


def register(app: typer.Typer) -> None:
    """Mount ``kinegait simulate``."""
    app.add_typer(sim_app, name="simulate")
