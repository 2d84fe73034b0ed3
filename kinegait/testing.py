"""Reusable stage contract tests (tpcp's TestAlgorithmMixin idea), for built-in and third-party plugins.

Use as a mixin::

    class TestMyStage(StageContractTests):
        stage_class = MyStage

or call :func:`check_stage_contract` directly. A stage may provide
``contract_inputs(n_frames) -> dict[str, Artifact]`` (classmethod) with realistic inputs;
otherwise degenerate inputs are generated from the port types (zero frames, no markers).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import ClassVar

import numpy as np
import yaml

from kinegait.artifacts import Artifact, Blobs, Frames, GaitEvents, GaitResult, Markers, Scene
from kinegait.stage import SourceStage, Stage, StageContext
from kinegait.trial import TrialInfo


def empty_artifact(cls: type[Artifact], n_frames: int = 0) -> Artifact:
    """A valid artifact of type ``cls`` with ``n_frames`` frames and nothing found in them."""
    if cls is Frames or issubclass(cls, Frames):
        return cls(ir=np.zeros((n_frames, 424, 512), np.uint16), depth=np.zeros((n_frames, 424, 512), np.uint16),
                   timestamp_us=np.arange(n_frames, dtype=np.int64) * 33333)
    if issubclass(cls, Blobs):
        return cls(centroid_px=np.full((n_frames, 0, 2), np.nan, np.float32), radius_px=np.zeros((n_frames, 0), np.float32),
                   score=np.zeros((n_frames, 0), np.float32), n_contours=np.zeros((n_frames, 0), np.int16),
                   threshold=np.zeros(n_frames, np.float32))
    if issubclass(cls, Markers):
        labels: list[str] = []
        return cls(labels=labels, time_s=np.arange(n_frames) / 30.0, position_m=np.zeros((n_frames, 0, 3)),
                   centroid_px=np.zeros((n_frames, 0, 2), np.float32), confidence=np.zeros((n_frames, 0), np.float32),
                   filled=np.zeros((n_frames, 0), bool), valid=np.zeros(n_frames, bool))
    if issubclass(cls, Scene):
        return cls(floor_corners_m=np.array([[-1.0, 0.9, 2.0], [1.0, 0.9, 2.0], [1.0, 0.9, 4.0], [-1.0, 0.9, 4.0]]),
                   floor_normal=[0.0, -1.0, 0.0], floor_offset_m=0.9)
    if issubclass(cls, GaitEvents):
        return cls(events=[])
    if issubclass(cls, GaitResult):
        return cls(report={"trial": "t", "subject": "s"}, cycle_knee_deg=np.zeros((2, 0, 101)))
    raise NotImplementedError(f"no degenerate example for {cls.__name__}; give the stage contract_inputs()")


def gappy_markers(n_frames: int = 30) -> Markers:
    """Two markers walking 1 m/s along +X at 30 Hz, the first missing in frames 10-12, arrays read-only
    as a run's inputs are: ordinary data on which a marker stage's code runs (the empty examples have
    no marker, so a fill that wrote into its input passed the contract and failed in every run)."""
    t = np.arange(n_frames) / 30.0
    pos = np.stack([np.stack([t, np.full_like(t, 0.8 + 0.1 * k), np.full_like(t, 2.5)], -1) for k in range(2)], 1)
    px = np.stack([np.stack([256 + 100 * t, np.full_like(t, 300.0 + 10 * k)], -1) for k in range(2)], 1).astype(np.float32)
    conf = np.ones((n_frames, 2), np.float32)
    gap = slice(10, 13)
    pos[gap, 0], px[gap, 0], conf[gap, 0] = np.nan, np.nan, 0.0
    m = Markers(labels=["M1", "M2"], time_s=t, position_m=pos, centroid_px=px, confidence=conf,
                filled=np.zeros((n_frames, 2), bool), valid=np.ones(n_frames, bool))
    for a in (m.time_s, m.position_m, m.centroid_px, m.confidence, m.filled, m.valid):
        a.setflags(write=False)
    return m


def artifact_digest(art: Artifact) -> str:
    h = hashlib.sha256()
    for name in type(art).model_fields:
        v = getattr(art, name)
        if hasattr(v, "shape") and hasattr(v, "dtype"):
            a = np.ascontiguousarray(np.asarray(v))
            h.update(name.encode() + a.tobytes() + str(a.shape).encode())
        else:
            h.update(name.encode() + repr(v).encode())
    return h.hexdigest()


def _inputs_for(cls: type[Stage], n_frames: int) -> dict[str, Artifact] | None:
    provider = getattr(cls, "contract_inputs", None)
    if provider is not None:
        got = provider(n_frames)
        if got is not None:
            return got
    try:
        return {p: empty_artifact(port.type, n_frames) for p, port in cls.inputs.items() if not port.optional}
    except NotImplementedError:
        return None


def check_config_contract(cls: type[Stage]) -> None:
    """Config is frozen, forbids unknown keys, documents every field and round-trips through YAML."""
    cfg_cls = cls.Config
    assert cfg_cls.model_config.get("frozen"), f"{cls.name}: Config must be frozen"
    assert cfg_cls.model_config.get("extra") == "forbid", f"{cls.name}: Config must forbid unknown keys"
    for fname, f in cfg_cls.model_fields.items():
        assert f.description, f"{cls.name}: Config field {fname!r} has no description (unit, meaning)"
    cfg = cfg_cls()
    text = yaml.safe_dump(cfg.model_dump(mode="json"))
    again = cfg_cls(**(yaml.safe_load(text) or {}))
    assert again == cfg, f"{cls.name}: Config does not round-trip through YAML"
    assert cls.name and cls.version, f"{cls.__name__}: name and version are required"
    assert cls.summary(), f"{cls.name}: the class needs a docstring (its first line is the summary)"
    for port in (*cls.inputs.values(), *cls.outputs.values()):
        assert isinstance(port.type, type) and issubclass(port.type, Artifact)


def check_run_contract(cls: type[Stage], tmp_path: Path | None = None) -> list[str]:
    """Run the stage on degenerate inputs; check it returns its outputs and mutates nothing.

    Returns notes (e.g. that a clear error was raised for empty input).
    """
    notes: list[str] = []
    if issubclass(cls, SourceStage):
        return ["source: covered by its own tests"]
    stage = cls()
    for n in (0, 3):
        inputs = _inputs_for(cls, n)
        if inputs is None:
            notes.append(f"no example inputs for {n} frames")
            continue
        before = {k: artifact_digest(v) for k, v in inputs.items()}
        ctx = StageContext(trial=TrialInfo(trial_id="contract"), node="n", out_dir=tmp_path,
                           frames=range(n) if cls.framewise else None,
                           pipeline={"kinegait": 1, "name": "contract", "stages": {}} if cls.kind == "dispatch" else None)
        try:
            out = stage.run(ctx, **inputs)
        except (ValueError, RuntimeError) as exc:
            # numpy's refusal to write into a read-only input is a mutation caught, not an error
            assert "read-only" not in str(exc), f"{cls.name}: run tried to write into its inputs ({exc})"
            # A clear error is a defined result for empty input, provided it says something; the
            # 3-frame example is ordinary data, which a stage must process.
            assert n == 0, f"{cls.name}: raised on the {n}-frame example input: {type(exc).__name__}: {exc}"
            assert str(exc).strip(), f"{cls.name}: empty error message for {n}-frame input"
            notes.append(f"{n} frames: {type(exc).__name__}: {exc}")
            continue
        after = {k: artifact_digest(v) for k, v in inputs.items()}
        assert before == after, f"{cls.name}: run mutated its inputs"
        assert isinstance(out, dict) and set(out) == set(cls.outputs), (
            f"{cls.name}: returned ports {sorted(out) if isinstance(out, dict) else out!r}, declared {sorted(cls.outputs)}")
        for port, art in out.items():
            assert isinstance(art, cls.outputs[port].type), f"{cls.name}: output {port} has the wrong type"
            if cls.framewise and art.is_framewise():
                assert art.n_frames() == n, f"{cls.name}: output {port} has {art.n_frames()} frames for {n}"
    notes.extend(_check_markers_untouched(cls, stage, tmp_path))
    return notes


def _check_markers_untouched(cls: type[Stage], stage: Stage, tmp_path: Path | None) -> list[str]:
    """A stage with a required markers input and no ``contract_inputs`` of its own, run on
    :func:`gappy_markers`: it must not write into them (it may refuse them with a clear error)."""
    ports = {p: port for p, port in cls.inputs.items() if not port.optional}
    if not any(issubclass(port.type, Markers) for port in ports.values()):
        return []
    provider = getattr(cls, "contract_inputs", None)
    if provider is not None and provider(30) is not None:
        return []  # its own realistic inputs were checked above
    n = 30
    try:
        inputs = {p: gappy_markers(n) if issubclass(port.type, Markers) else empty_artifact(port.type, n)
                  for p, port in ports.items()}
    except NotImplementedError:
        return []
    before = {k: artifact_digest(v) for k, v in inputs.items()}
    ctx = StageContext(trial=TrialInfo(trial_id="contract"), node="n", out_dir=tmp_path,
                       frames=range(n) if cls.framewise else None,
                       pipeline={"kinegait": 1, "name": "contract", "stages": {}} if cls.kind == "dispatch" else None)
    try:
        stage.run(ctx, **inputs)
    except Exception as exc:
        assert "read-only" not in str(exc), f"{cls.name}: run tried to write into its inputs ({exc})"
        # a refusal: ValueError / RuntimeError or an error class of the plugin's (or kinegait's) own;
        # a bare IndexError, ZeroDivisionError or numpy error is a crash on a gap, not a clear error
        module = type(exc).__module__.split(".")[0]
        assert isinstance(exc, ValueError | RuntimeError) or module not in ("builtins", "numpy", "scipy"), (
            f"{cls.name}: run crashed on markers with a gap: {type(exc).__name__}: {exc}")
        return [f"markers with a gap: {type(exc).__name__}: {exc}"]
    assert before == {k: artifact_digest(v) for k, v in inputs.items()}, f"{cls.name}: run mutated its inputs"
    return []


class StageContractTests:
    """pytest mixin: set ``stage_class``."""

    stage_class: ClassVar[type[Stage]]

    def test_config_contract(self) -> None:
        check_config_contract(self.stage_class)

    def test_run_contract(self, tmp_path: Path) -> None:
        check_run_contract(self.stage_class, tmp_path)


__all__ = ["StageContractTests", "check_config_contract", "check_run_contract", "empty_artifact", "gappy_markers"]

