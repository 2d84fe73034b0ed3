"""The stage contract: one base class per stage kind, a frozen Config, typed ports.

A plugin is a thin class over plain numpy functions::

    class Bezier(FillStage):
        '''Cubic Bezier gap filling (paper, Section II-C).'''
        name = "bezier"
        version = "1.0"

        class Config(StageConfig):
            max_gap_s: float = Field(0.3, description="longest gap that is filled, s")

        def fill(self, ctx, markers):
            return markers.model_copy(update=...)

Rules (checked by :mod:`kinegait.testing`): parameters live only in the frozen ``Config``;
per-trial facts arrive in ``ctx.trial``; inputs are never mutated (their arrays are read-only);
``run`` returns new artifacts for every declared output port.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, ValidationError, model_validator
from pydantic_core import InitErrorDetails

from kinegait.artifacts import (
    Artifact,
    Blobs,
    DispatchReceipt,
    Frames,
    GaitEvents,
    GaitResult,
    Markers,
    Scene,
)
from kinegait.trial import TrialInfo, source_identity
from kinegait.units import convert_quantity, looks_like_quantity, unit_of_field

if TYPE_CHECKING:
    from kinegait.store import TrialStore

StageKind = Literal["source", "clean", "detect", "identify", "fill", "analyze", "dispatch"]
STAGE_KINDS: tuple[str, ...] = ("source", "clean", "detect", "identify", "fill", "analyze", "dispatch")


class StageConfig(BaseModel):
    """Base of every plugin Config: frozen, unknown keys forbidden, unit strings converted."""

    # allow_inf_nan=False: no parameter means anything at inf or nan (a YAML .inf passed gt=0 bounds)
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _convert_units(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        out = dict(data)
        problems: list[InitErrorDetails] = []
        for key, value in data.items():
            unit = unit_of_field(key) if key in cls.model_fields else None
            if unit and isinstance(value, str) and looks_like_quantity(value):
                try:
                    out[key] = convert_quantity(value, unit)
                except ValueError as exc:
                    problems.append({"type": "value_error", "loc": (key,), "input": value, "ctx": {"error": exc}})
        if problems:
            raise ValidationError.from_exception_data(cls.__name__, problems)
        return out


class EmptyConfig(StageConfig):
    """A stage without parameters."""


@dataclass(frozen=True)
class Port:
    """A typed input or output of a stage."""

    type: type[Artifact]
    description: str = ""
    optional: bool = False


@dataclass
class StageContext:
    """What a stage may know when it runs: the trial's facts and where it runs.

    ``frames`` is the frame range of the chunk for frame-wise stages (``None`` for trial-wise
    stages). ``out_dir`` is the run's output folder (dispatchers write there). ``pipeline`` is
    the resolved pipeline spec (given to dispatchers only, so that they can record or upload it).
    """

    trial: TrialInfo
    node: str = ""
    frames: range | None = None
    out_dir: Path | None = None
    store_path: Path | None = None
    pipeline: dict[str, Any] | None = None
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("kinegait.stage"))


class Stage:
    """Base of all stages. Subclass one of the kind bases, not this class."""

    kind: ClassVar[str] = ""
    name: ClassVar[str] = ""
    version: ClassVar[str] = "0"
    Config: ClassVar[type[StageConfig]] = EmptyConfig
    inputs: ClassVar[dict[str, Port]] = {}
    outputs: ClassVar[dict[str, Port]] = {}
    #: Frame-wise stages are run over frame chunks; trial-wise stages see whole trials.
    framewise: ClassVar[bool] = False

    def __init__(self, config: StageConfig | dict[str, Any] | None = None) -> None:
        if config is None:
            config = self.Config()
        elif isinstance(config, dict):
            config = self.Config(**config)
        elif not isinstance(config, self.Config):
            raise TypeError(f"{self.name}: expected {self.Config.__name__}, got {type(config).__name__}")
        self.config = config

    @classmethod
    def summary(cls) -> str:
        doc = inspect.getdoc(cls) or ""
        return doc.strip().splitlines()[0] if doc.strip() else ""

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        raise NotImplementedError

    def preflight(self) -> str | None:
        """What in this machine's environment keeps the node from doing its job (a dispatcher
        without a server address, say), as a sentence saying what to set, or None. ``kinegait run``
        asks every node before anything runs and refuses to start (exit 2); ``plan`` prints it.
        Not part of spec validation: a spec is valid on a machine without the environment."""
        return None

    def __repr__(self) -> str:
        return f"<{self.kind} {self.name}@{self.version} {self.config!r}>"


class SourceStage(Stage):
    """Brings raw data into a trial store.

    ``materialize`` turns one trial input (a path or identifier the source understands) into
    the store's raw groups (``frames/``, ``truth/``, ``mocap/`` ...) and root attributes;
    ``load`` reads the output ports back from a store. The runner calls ``materialize`` only
    when the store does not already hold the same raw data (see ``fingerprint``).
    """

    kind: ClassVar[str] = "source"
    outputs: ClassVar[dict[str, Port]] = {"frames": Port(Frames, "IR + depth frames")}

    @classmethod
    def accepts(cls, src: str) -> bool:
        """Whether this source can read the trial input ``src``; where it cannot even tell (permissions, a
        damaged file), an ``OSError`` or a ``ValueError`` whose message names ``src`` and says why (the runner
        reports it for that trial and goes on with the others)."""
        return False

    def fingerprint(self, src: str) -> str:
        """A cheap identity of the input ``src`` (file sizes and mtimes by default)."""
        from kinegait.hashing import path_fingerprint

        return path_fingerprint(src)

    def trial_id(self, src: str) -> str:
        """The trial id to use for ``src`` when no manifest gives one."""
        p = Path(src)
        return p.name.split(".")[0] if p.name else "trial"

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        raise NotImplementedError

    def load(self, store: TrialStore) -> dict[str, Artifact]:
        return {"frames": store.read_frames()}

    def frame_count(self, store: TrialStore) -> int:
        """Frames of the raw data (frame-wise nodes are chunked over them)."""
        return store.n_frames

    def content_key(self, store: TrialStore) -> str:
        """Identity of the raw data in ``store``: the root of every downstream cache key."""
        from kinegait.hashing import hash_json

        return store.frames_key or hash_json(source_identity(store.info.source))


class CleanStage(Stage):
    """Removes what is not the subject walking: builds the walkway region of interest."""

    kind: ClassVar[str] = "clean"
    inputs: ClassVar[dict[str, Port]] = {"frames": Port(Frames)}
    outputs: ClassVar[dict[str, Port]] = {"scene": Port(Scene)}


class DetectStage(Stage):
    """Finds marker candidates in IR/depth frames (frame-wise)."""

    kind: ClassVar[str] = "detect"
    framewise: ClassVar[bool] = True
    inputs: ClassVar[dict[str, Port]] = {"frames": Port(Frames), "scene": Port(Scene, optional=True)}
    outputs: ClassVar[dict[str, Port]] = {"blobs": Port(Blobs)}


class IdentifyStage(Stage):
    """Restores marker depth and labels candidates with a subject model."""

    kind: ClassVar[str] = "identify"
    inputs: ClassVar[dict[str, Port]] = {
        "frames": Port(Frames),
        "blobs": Port(Blobs),
        "scene": Port(Scene, optional=True),
    }
    outputs: ClassVar[dict[str, Port]] = {"markers": Port(Markers)}


class FillStage(Stage):
    """Fills gaps in labelled marker trajectories; flags every filled sample."""

    kind: ClassVar[str] = "fill"
    inputs: ClassVar[dict[str, Port]] = {"markers": Port(Markers)}
    outputs: ClassVar[dict[str, Port]] = {"markers": Port(Markers)}

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        raise NotImplementedError

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        return {"markers": self.fill(ctx, inputs["markers"])}  # type: ignore[arg-type]


class AnalyzeStage(Stage):
    """Turns trajectories into gait measures (events, spatio-temporal, kinematics)."""

    kind: ClassVar[str] = "analyze"
    inputs: ClassVar[dict[str, Port]] = {"markers": Port(Markers)}
    outputs: ClassVar[dict[str, Port]] = {"gait": Port(GaitResult)}


class DispatchStage(Stage):
    """Delivers results (report folder, tele-rehabilitation server).

    ``finalize_cohort`` runs once after all trials, with every trial's receipt and, when it accepts a
    ``failures`` argument, the trials the run could not deliver.
    """

    kind: ClassVar[str] = "dispatch"
    inputs: ClassVar[dict[str, Port]] = {"gait": Port(GaitResult)}
    outputs: ClassVar[dict[str, Port]] = {"receipt": Port(DispatchReceipt)}

    def finalize_cohort(self, out_dir: Path, receipts: list[tuple[TrialInfo, DispatchReceipt]],
                        failures: list[dict[str, str]] | None = None) -> list[str] | None:
        """Cohort-level work (summaries); default: nothing. ``failures``: the run's trials without a
        receipt from this node, as ``{"trial", "subject", "node", "error"}`` (the node that failed, or the
        dispatch node itself with why it did not run); a plugin whose method has no ``failures``
        parameter is called without it. May return notes for the user (a trial delivered with nothing
        in it, say): the run prints each as ``note: ...`` and keeps them in ``run-report.json``."""
        return None

    @classmethod
    def undelivered(cls, receipt: DispatchReceipt, out_dir: Path | None) -> str | None:
        """Why a delivery whose product is up to date must still be redone, or None.

        A dispatcher's product lives in the trial store, its files in the run's output folder: a
        run into another ``--out`` (or after the files were deleted) must write them again.
        Default: every receipt item with a ``path`` must exist inside ``out_dir``.
        """
        if out_dir is None:
            return None
        root = Path(out_dir).resolve()
        for item in receipt.items:
            if "path" not in item:
                continue
            p = Path(item["path"]).resolve()
            if not p.is_relative_to(root):
                return f"its files are in {p.parent}, not in {out_dir}"
            if not p.is_file():
                return f"{p} is missing"
        return None


KIND_BASES: dict[str, type[Stage]] = {
    "source": SourceStage,
    "clean": CleanStage,
    "detect": DetectStage,
    "identify": IdentifyStage,
    "fill": FillStage,
    "analyze": AnalyzeStage,
    "dispatch": DispatchStage,
}

__all__ = [
    "STAGE_KINDS",
    "AnalyzeStage",
    "CleanStage",
    "DetectStage",
    "DispatchStage",
    "EmptyConfig",
    "FillStage",
    "GaitEvents",
    "IdentifyStage",
    "Port",
    "SourceStage",
    "Stage",
    "StageConfig",
    "StageContext",
]
