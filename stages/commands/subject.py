"""``kinegait subject measure|apply|show``: a subject's measured dimensions (H0, H1..H7, W4..W8, D0-D2, W).

* ``measure STATIC.zarr --out subject.yaml``: run the image stages of a pipeline on a static
  standing trial and write the measured dimensions as a commented YAML file;
* ``apply subject.yaml TRIAL.zarr...``: validate the file and store it as each trial's
  ``subject_model`` (the next run recomputes identify and everything downstream);
* ``show TRIAL.zarr``: print a trial's subject model with the paper's symbols.

Names and the reading of the symbols: :mod:`kinegait.stages.common.subject_dims`.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Annotated, NoReturn

import typer

subject_app = typer.Typer(help="Measured subject dimensions: from a static trial or YAML, into trial stores.",
                          no_args_is_help=True)


#: Largest body travel along the walkway (5th-95th percentile, m) of a standing trial.
MAX_STATIC_TRAVEL_M = 0.25


def _fail(msg: str, code: int) -> NoReturn:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


@subject_app.command("measure")
def measure(
    static_store: Annotated[Path, typer.Argument(help="static standing trial store (STATIC.zarr)")],
    out: Annotated[Path, typer.Option("--out", help="subject YAML file to write")] = Path("subject.yaml"),
    pipeline: Annotated[Path | None, typer.Option("--pipeline", help="pipeline spec whose clean, detect and "
                                                  "identify stages to run (default pipelines/paper.yaml)")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="override NODE.with.KEY=VALUE (repeatable)")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing --out file")] = False,
    allow_walking: Annotated[bool, typer.Option("--allow-walking", help="measure even when the subject moves "
                                                "along the walkway (a walking trial gives gait-averaged heights)")] = False,
) -> None:
    """Measure the subject's dimensions on a static standing trial; write them as YAML.

    A walking trial is refused (exit 2) before anything runs: the static pipeline would replace
    the trial's clean, detect and identify products with static settings. With --allow-walking
    it is measured on a temporary copy, so its products stay as they are.
    """
    from kinegait.stages.common.subject_dims import (
        MAX_STATIC_MOTION_FRACTION,
        measure_static,
        store_motion_fraction,
        subject_yaml,
    )

    from kinegait.spec import SpecErrors
    from kinegait.store import StoreError, TrialStore

    if out.is_dir():  # checked before the pipeline runs: write_text raised IsADirectoryError at the end
        _fail(f"--out {out}: is a folder, expected the subject YAML file to write (e.g. {out / 'subject.yaml'})", 2)
    if out.exists() and not overwrite:
        _fail(f"{out}: already exists (use --overwrite)", 2)
    if not TrialStore.is_store(static_store):
        _fail(f"{static_store}: not a trial store", 2)
    walking_hint = ("this looks like a walking trial, whose heights and separations change with the gait. "
                    "Measure a static standing trial, or pass --allow-walking")
    if not allow_walking:
        # cheap check on the raw depth frames first: measuring runs the static pipeline, whose
        # products replace the store's own
        try:
            moving = store_motion_fraction(TrialStore.open(static_store))
        except (StoreError, ValueError) as exc:
            _fail(str(exc), 1)
        if moving > MAX_STATIC_MOTION_FRACTION:
            _fail(f"{static_store}: {100 * moving:.1f} % of the depth image moves between frames (a standing "
                  f"subject: under {100 * MAX_STATIC_MOTION_FRACTION:g} %): {walking_hint}", 2)
    try:
        dims, report = measure_static(static_store, pipeline, set_, scratch=allow_walking)
    except SpecErrors as exc:
        _fail(str(exc), 2)
    except (StoreError, ValueError, RuntimeError, FileNotFoundError) as exc:
        _fail(str(exc), 1)
    travel = report.get("travel_m")
    if travel is not None and travel > MAX_STATIC_TRAVEL_M and not allow_walking:
        _fail(f"{static_store}: the subject moves {travel:.2f} m along the walkway during the trial (a standing "
              f"subject sways under {MAX_STATIC_TRAVEL_M} m): {walking_hint}", 2)
    info = TrialStore.open(static_store).info
    missing = [k for k, v in dims.model_dump().items() if v is None]
    header = (f"Subject dimensions measured by `kinegait subject measure` on {static_store}\n"
              f"({report['frames']} frames, pipeline {report['pipeline']}, "
              f"{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}).\n"
              "Metres. H_k: height above the floor standing, W4-W7: left-right marker separations, "
              "W8: foot length,\nD0-D2: sagittal marker distances (see kinegait.stages.common.subject_dims). "
              "Commented-out\nkeys were not measured: the identify stage estimates them from each walking trial.")
    text = subject_yaml(dims, header, {"subject_id": info.subject_id, "measured_from": str(static_store)})
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    typer.echo(f"wrote {out}: {len(dims.to_subject_model())} dimensions"
               + (f" (not measured: {', '.join(missing)})" if missing else ""))


@subject_app.command("apply")
def apply(
    subject_file: Annotated[Path, typer.Argument(help="subject YAML file")],
    trials: Annotated[list[Path], typer.Argument(help="trial stores to update")],
    replace: Annotated[bool, typer.Option("--replace", help="the subject model becomes exactly the file's "
                                          "dimensions (default: they override, every other key is kept)")] = False,
) -> None:
    """Store a subject file's dimensions as the subject model of trial stores (validated first)."""
    from kinegait.stages.common.subject_dims import SubjectFileError, load_subject_file

    from kinegait.store import StoreError, TrialStore

    try:
        dims = load_subject_file(subject_file)
    except SubjectFileError as exc:
        _fail(str(exc), 2)
    stores = []
    for t in trials:  # open them all before changing any
        try:
            stores.append(TrialStore.open(t, mode="r+"))
        except StoreError as exc:
            _fail(str(exc), 2)
    new = dims.to_subject_model()
    for st in stores:
        # merge: a static trial cannot see every dimension (the hip behind the arm), and a value
        # measured another way (a tape, an earlier file) should survive what the file leaves out
        kept = {} if replace else {k: v for k, v in st.info.subject_model.items() if k not in new}
        st.update_info(subject_model={**kept, **new})
        typer.echo(f"{st.path}: subject model set ({len(new)} dimensions"
                   + (f", {len(kept)} other keys kept" if kept else "") + ")")


@subject_app.command("show")
def show(store: Annotated[Path, typer.Argument(help="trial store")]) -> None:
    """Print a trial's subject model with the paper's symbols."""
    from kinegait.stages.common.subject_dims import SYMBOLS, SubjectDimensions

    from kinegait.store import StoreError, TrialStore

    try:
        info = TrialStore.open(store).info
    except StoreError as exc:
        _fail(str(exc), 2)
    model = info.subject_model
    typer.echo(f"{store}: subject {info.subject_id}, trial {info.trial_id}")
    if not model:
        typer.echo("  no measured dimensions: the identify stage estimates all of them from the trial")
        return
    fields = SubjectDimensions.model_fields
    for k in [*(f for f in fields if f in model), *(k for k in model if k not in fields)]:
        v = model[k]
        sym = SYMBOLS.get(k, "")
        val = f"{v:.4f}" if isinstance(v, int | float) else repr(v)
        note = "" if k in fields else "  (not a SubjectDimensions field)"
        typer.echo(f"  {sym:>3} {k:<20} {val}{note}")


def register(app: typer.Typer) -> None:
    """Mount ``kinegait subject``."""
    app.add_typer(subject_app, name="subject")
