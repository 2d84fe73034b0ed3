"""Planning and running pipelines over cohorts with dask.

Two phases per run:

1. **materialise**: each trial input becomes a trial store (the pipeline's source imports,
   simulates or just opens it); skipped when the store already holds the same input.
2. **nodes**: one dask task per (trial, trial-wise node), and per (trial, frame chunk) for
   frame-wise nodes, plus a publish task. Tasks receive store paths and small configs, never
   frame arrays, and return small status dicts. Each task checks the cache itself: the key of
   a node is a hash of plugin, version, config and the keys of its inputs (Hamilton-style
   Merkle keys), so a change anywhere invalidates exactly the nodes downstream of it, and a
   forced recomputation of an upstream node (same key) leaves its dependants cached.

One trial's failure never stops the cohort: the failing task returns a ``failed`` status,
downstream tasks of that trial are ``skipped``, and the run report lists the failure.
"""

from __future__ import annotations

import datetime as _dt
import inspect
import json
import os
import socket
import time
import traceback
import uuid
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from kinegait import __version__
from kinegait.artifacts import Artifact, DispatchReceipt
from kinegait.cohort import CohortError, TrialInput, safe_id
from kinegait.framereader import FrameStack
from kinegait.hashing import hash_json, node_key
from kinegait.registry import registry
from kinegait.spec import Pipeline
from kinegait.stage import DispatchStage, SourceStage, Stage, StageContext
from kinegait.store import StoreError, TrialStore, clean_tmp, remove_empty_tmp_dir
from kinegait.trial import OWN_SUBJECT, TrialInfo, source_identity

DEFAULT_CHUNK_FRAMES = 256


# ------------------------------------------------------------------------------ task specs
@dataclass(frozen=True)
class NodeTask:
    """Everything a worker needs for one node of one trial (small, picklable)."""

    store: str
    trial_id: str
    node: str
    plugin: str
    config: dict[str, Any]
    inputs: dict[str, tuple[str, str]]
    source_node: str
    source_plugin: str
    source_config: dict[str, Any]
    framewise: bool
    out_dir: str
    run_id: str
    force: bool = False
    chunk_frames: int = DEFAULT_CHUNK_FRAMES
    #: The resolved spec, for dispatch nodes only (they record or upload it); not part of the key.
    pipeline_spec: dict[str, Any] | None = None


@dataclass(frozen=True)
class SourceTask:
    src: str
    store: str
    trial_id: str
    subject_id: str | None
    manifest: dict[str, str]
    node: str
    plugin: str
    config: dict[str, Any]
    out_dir: str
    force: bool = False
    where: str = ""  # the manifest row of the trial, for messages


_setup_done = False


def _worker_setup() -> None:
    """Per-process thread limits: one BLAS / OpenCV thread per task (no oversubscription)."""
    global _setup_done
    if _setup_done:
        return
    _setup_done = True
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # OpenCV is a core dependency; tolerate its absence in minimal envs
        pass
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


def worker_plugin(name: str) -> type[Stage]:
    """The plugin ``name`` in this (worker) process. The spec was validated where the run started;
    a plugin package missing here, on a cluster worker, gave only "unknown plugin 'hold-last'"."""
    import sys

    from kinegait.registry import PluginError

    if name not in registry.names():
        raise PluginError(f"unknown plugin {name!r} in the worker process on {socket.gethostname()} "
                          f"({sys.executable}): the pipeline was checked where the run started, so the plugin's "
                          "package is not installed in this worker's environment; install the same packages "
                          "on every worker machine")
    return registry.get(name)


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _save_traceback(out_dir: str, trial_id: str, node: str) -> str:
    d = Path(out_dir) / "logs" / safe_id(trial_id)
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"{node}.txt"
    f.write_text(traceback.format_exc())
    return str(f)


def _failed(task: NodeTask | SourceTask, exc: BaseException, where: str = "") -> dict[str, Any]:
    tb = _save_traceback(task.out_dir, task.trial_id, task.node)
    msg = f"{type(exc).__name__}: {exc}"
    if where:
        msg = f"{where}: {msg}"
    return {"trial": task.trial_id, "node": task.node, "status": "failed", "error": msg,
            "traceback": tb, "seconds": 0.0, "store": task.store}


# ------------------------------------------------------------------------------ source phase
def source_key(store: TrialStore, stage: SourceStage | None = None) -> str:
    return stage.content_key(store) if stage is not None else (store.frames_key or hash_json(store.info.source))


def manifest_changes(info: TrialInfo, manifest: dict[str, str], subject_id: str | None,
                     from_manifest: bool | None = None) -> dict[str, Any]:
    """The facts a manifest row changes in a given trial store: its columns and its subject id;
    empty when the store already says so.

    ``from_manifest`` True (the trial comes from a manifest row): the row's columns replace the
    store's, so that a column left out of the manifest leaves the trial's facts and with them the
    local reports (a name or date of birth run once stayed in every later report of that store: a
    new-user walk-through found 'Jane Doe' in the cohort summary of a run whose manifest had no
    name column). False (no manifest): the given columns are merged over the store's. None (callers
    from before the argument): the earlier rule, replaced when the subject changes, else merged.
    """
    changes: dict[str, Any] = {}
    if from_manifest is None:
        from_manifest = bool(subject_id) and subject_id != info.subject_id
    merged = dict(manifest) if from_manifest else {**info.manifest, **manifest}
    if merged != info.manifest:
        changes["manifest"] = merged
    if subject_id and subject_id != info.subject_id:
        changes["subject_id"] = subject_id
    return changes


def row_subject(info: TrialInfo, subject_id: str | None, from_manifest: bool) -> str | None:
    """The subject a manifest row gives an imported store: its subject cell, else (an empty cell)
    the recording's own subject recorded at import, as a fresh import would give it; None (keep
    the store's) without a manifest or for stores imported before that was recorded."""
    if subject_id or not from_manifest:
        return subject_id
    own = (info.source or {}).get(OWN_SUBJECT)
    return str(own) if own else None


def execute_source(task: SourceTask) -> dict[str, Any]:
    """Materialise one trial input into its store (or reuse the store), return its key."""
    _worker_setup()
    t0 = time.perf_counter()
    try:
        cls = worker_plugin(task.plugin)
        stage: SourceStage = cls(cls.Config(**task.config))  # type: ignore[assignment]
        if TrialStore.is_store(task.src) and Path(task.src).resolve() == Path(task.store).resolve():
            store = TrialStore.open(task.store, mode="r+")
            reason = "trial store given"
            changes = manifest_changes(store.info, task.manifest, task.subject_id, from_manifest=bool(task.where))
            if changes:
                # a manifest's columns describe the trial: they reach its facts, hence the
                # cache keys and the reports, as they do for an imported recording
                store.update_info(**changes)
                reason += f"; manifest applied ({', '.join(sorted(changes))})"
            return {"trial": task.trial_id, "node": task.node, "status": "cached", "key": source_key(store, stage),
                    "seconds": time.perf_counter() - t0, "store": task.store, "n_frames": stage.frame_count(store),
                    "reason": reason}
        fp = stage.fingerprint(task.src)
        want = {"plugin": cls.name, "version": cls.version, "config": task.config, "input": task.src,
                "fingerprint": fp}
        old: TrialStore | None = None
        if TrialStore.is_store(task.store):
            old = TrialStore.open(task.store, mode="r")
            if not task.force and source_identity(old.info.source) == want:
                reason = "same input already imported"
                changes = manifest_changes(old.info, task.manifest, row_subject(old.info, task.subject_id, bool(task.where)),
                                           from_manifest=bool(task.where))
                if changes:  # a new manifest row for the same recording: as for a given store (above)
                    old = TrialStore.open(task.store, mode="r+")
                    old.update_info(**changes)
                    reason += f"; manifest applied ({', '.join(sorted(changes))})"
                return {"trial": task.trial_id, "node": task.node, "status": "cached", "key": source_key(old, stage),
                        "seconds": time.perf_counter() - t0, "store": task.store, "n_frames": stage.frame_count(old),
                        "reason": reason}
        manifest = dict(task.manifest)
        # the recording's own subject first (the source may read it from the file), the row's after
        info = TrialInfo(trial_id=task.trial_id, subject_id="unknown", manifest=manifest, source=want)
        ctx = StageContext(trial=info, node=task.node, out_dir=Path(task.out_dir), store_path=Path(task.store))
        with TrialStore.create(task.store, info, overwrite=True, keep_products_of=old) as store:
            stage.materialize(ctx, task.src, store)
            # The source may have learned facts (intrinsics, rate); keep ids from the manifest.
            fixed: dict[str, Any] = {"trial_id": task.trial_id,
                                     "source": {**want, OWN_SUBJECT: store.info.subject_id}}
            if task.subject_id:
                fixed["subject_id"] = task.subject_id
            if manifest:
                fixed["manifest"] = {**store.info.manifest, **manifest}
            store.update_info(**fixed)
        store = TrialStore.open(task.store, mode="r")
        out = {"trial": task.trial_id, "node": task.node, "status": "ran", "key": source_key(store, stage),
               "seconds": time.perf_counter() - t0, "store": task.store, "n_frames": stage.frame_count(store),
               "reason": "missing" if old is None else _changed_input(old.info, task.src)}
        if old is not None and _replaced_input(old.info, task.src):
            out["replaced_input"] = True  # the run's notes name it (run_pipeline)
        return out
    except Exception as exc:  # reported per trial; the cohort goes on
        return _failed(task, exc, f"reading {task.src}" + (f" ({task.where})" if task.where else ""))


# ------------------------------------------------------------------------------ node phase
def _load_inputs(task: NodeTask, stage_cls: type[Stage], store: TrialStore,
                 frames: range | None) -> dict[str, Artifact]:
    loaded: dict[str, Artifact] = {}
    source_outputs: dict[str, Artifact] | None = None
    for port, (src, sport) in task.inputs.items():
        want = stage_cls.inputs[port].type
        if src == task.source_node:
            if source_outputs is None:
                scls = worker_plugin(task.source_plugin)
                source_outputs = scls(scls.Config(**task.source_config)).load(store)  # type: ignore[attr-defined]
            art = source_outputs[sport]
            loaded[port] = slice_artifact(art, frames) if frames is not None else art
        else:
            loaded[port] = store.read_product(src, sport, want, frames=frames, lazy=True)
    return loaded


def slice_artifact(art: Artifact, frames: range) -> Artifact:
    """The frame range ``frames`` of a frame-wise artifact: arrays read into memory, except the
    store's lazy frame stacks, which become windows (copying a chunk of frames out of the decoded
    chunks cost ~0.3 ms a frame pair; the stage reads them chunk by chunk, views of the cache)."""
    import numpy as np

    values: dict[str, Any] = {}
    for name in type(art).model_fields:
        values[name] = getattr(art, name)
    for name, spec in art.array_specs().items():
        if spec.framewise:
            v = values[name]
            values[name] = (v.window(frames.start, frames.stop) if isinstance(v, FrameStack)
                            else np.asarray(v[frames.start:frames.stop]))
    return type(art)(**values)


#: The pseudo-input of every node's key that stands for the trial's facts (:func:`trial_facts_key`).
TRIAL_FACTS = "@trial"


def trial_facts_key(info: TrialInfo) -> str:
    """Hash of the per-trial facts every stage may read through ``ctx.trial``: intrinsics, frame
    rate, scene calibration, subject model, manifest columns, ids. Editing one of them (a new
    floor calibration, a measured subject) must recompute the products that could depend on it,
    though the frames are the same. ``source`` (how the frames were obtained) is left out: the
    frames' content key stands for it."""
    return hash_json(info.model_dump(mode="json", exclude={"source"}))


def trial_facts_parts(info: TrialInfo) -> dict[str, str]:
    """Short hashes of each trial fact (dict-valued facts per key: ``subject_model.height_m``), kept
    in the provenance so that a rerun can name the facts that changed without storing their
    values (manifest columns may be personal)."""
    parts: dict[str, str] = {}
    for k, v in info.model_dump(mode="json", exclude={"source"}).items():
        if isinstance(v, dict):
            parts.update({f"{k}.{sk}": hash_json(sv, 8) for sk, sv in v.items()})
        else:
            parts[k] = hash_json(v, 8)
    return parts


def _changed_facts(old: dict[str, str] | None, new: dict[str, str] | None) -> str:
    if not old or not new:  # products made before the parts were recorded
        return "intrinsics, scene, subject model, manifest or ids"
    return ", ".join(k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)) or "their hash"


def expected_key(task: NodeTask, stage_cls: type[Stage], upstream: dict[str, str],
                 facts: str | None = None) -> tuple[str, dict[str, Any]]:
    inputs = {port: upstream[src] for port, (src, _sp) in sorted(task.inputs.items())}
    if facts is not None:
        inputs[TRIAL_FACTS] = facts
    key = node_key(stage_cls.name, stage_cls.version, task.config, inputs)
    return key, inputs


def explain(prov: dict[str, Any] | None, plugin: str, version: str, config: dict[str, Any],
            inputs: dict[str, str], force: bool, facts_parts: dict[str, str] | None = None) -> str | None:
    """Why a node must run, or None when its stored product is up to date (``facts_parts``:
    :func:`trial_facts_parts` of the trial now, to name the facts that changed)."""
    if force:
        return "forced"
    if prov is None:
        return "missing"
    if prov.get("plugin") != plugin:
        return f"plugin changed ({prov.get('plugin')} -> {plugin})"
    if prov.get("version") != version:
        return f"plugin version changed ({prov.get('version')} -> {version})"
    old = prov.get("config", {})
    if old != config:
        diffs = [f"{k}: {old.get(k)!r} -> {config.get(k)!r}" for k in sorted(set(old) | set(config))
                 if old.get(k) != config.get(k)]
        return "config changed (" + ", ".join(diffs) + ")"
    old_in = prov.get("input_keys", {})
    changed = [p for p in sorted(set(old_in) | set(inputs)) if old_in.get(p) != inputs.get(p)]
    facts = TRIAL_FACTS in changed
    changed = [p for p in changed if p != TRIAL_FACTS]
    what = _changed_facts(prov.get("facts_keys"), facts_parts) if facts else ""
    if changed:
        return "input changed (" + ", ".join(changed) + ")" + (f" and trial facts changed ({what})" if facts else "")
    if facts:
        return f"trial facts changed ({what})"
    return None


def decide_trial(pipeline: Pipeline, plan: TrialPlan, source_key_: str, n_frames: int, opts: RunOptions,
                 run_id: str) -> dict[str, dict[str, Any]]:
    """Decide in the coordinator, for one trial, which nodes run and why (Merkle keys, no computation).

    Returns per node a small dict with ``status`` ``todo`` or ``cached``, its ``key`` and ``reason``.
    """
    store = TrialStore.open(plan.store, mode="r")
    facts = trial_facts_key(store.info)
    parts = trial_facts_parts(store.info)
    keys = {pipeline.source: source_key_}
    out: dict[str, dict[str, Any]] = {}
    for task in _node_tasks(pipeline, plan, opts, run_id):
        cls = pipeline.nodes[task.node].plugin
        key, inputs = expected_key(task, cls, keys, facts)
        keys[task.node] = key
        prov = store.provenance(task.node)
        reason = explain(prov, cls.name, cls.version, task.config, inputs, task.force, parts)
        base = {"trial": task.trial_id, "node": task.node, "store": task.store, "seconds": 0.0, "key": key,
                "n_frames": n_frames}
        up_to_date = reason is None and prov is not None and prov.get("key") == key
        if up_to_date:
            reason = _undelivered(cls, store, task.node, opts.out_dir)
        if up_to_date and reason is None:
            out[task.node] = {**base, "status": "cached", "reason": "up to date"}
        else:
            out[task.node] = {**base, "status": "todo", "reason": reason or "key changed", "input_keys": inputs,
                             "facts_keys": parts}
    return out


def _undelivered(cls: type[Stage], store: TrialStore, node: str, out_dir: Path | None) -> str | None:
    """A dispatcher's reason to deliver again (:meth:`DispatchStage.undelivered`), else None."""
    if not issubclass(cls, DispatchStage):
        return None
    why = cls.undelivered(store.read_product(node, "receipt", DispatchReceipt), out_dir)
    return f"delivery to redo: {why}" if why else None


def gate(prep: dict[str, Any], deps: list[dict[str, Any]]) -> dict[str, Any]:
    """Pass a node's decision on once its upstream nodes are done; skip it when one of them failed."""
    for d in deps:
        if d.get("status") in ("failed", "skipped"):
            return {k: prep[k] for k in ("trial", "node", "store", "seconds")} | {
                "status": "skipped", "reason": f"upstream {d['node']} {d['status']}"}
    _worker_setup()
    return {**prep, "started": _now()}


def _check_outputs(stage_cls: type[Stage], out: Any, n: int | None) -> dict[str, Artifact]:
    if not isinstance(out, dict):
        raise TypeError(f"{stage_cls.name}.run returned {type(out).__name__}, expected a dict of outputs")
    missing = set(stage_cls.outputs) - set(out)
    extra = set(out) - set(stage_cls.outputs)
    if missing or extra:
        raise TypeError(f"{stage_cls.name}.run returned ports {sorted(out)}, declared {sorted(stage_cls.outputs)}")
    for port, art in out.items():
        want = stage_cls.outputs[port].type
        if not isinstance(art, want):
            raise TypeError(f"{stage_cls.name}.run: output {port!r} is {type(art).__name__}, expected {want.__name__}")
        if n is not None and art.is_framewise() and art.n_frames() != n:
            raise ValueError(f"{stage_cls.name}.run: output {port!r} has {art.n_frames()} frames for a {n}-frame chunk")
    return out


def _already_published(task: NodeTask, key: str) -> dict[str, Any] | None:
    """The provenance of this node's product when *this run* already published it with ``key``.

    A task may run twice: dask recomputes a finished task whose (small) result was held by a
    worker that died. The product on disk is then complete and must not be written again. A
    product of an earlier run with the same key is not matched, so ``--force`` still recomputes.
    """
    try:
        prov = TrialStore.open(task.store, mode="r").provenance(task.node)
    except StoreError:
        return None
    if prov is not None and prov.get("key") == key and prov.get("run_id") == task.run_id:
        return prov
    return None


def run_chunk(task: NodeTask, prep: dict[str, Any], frames: tuple[int, int],
              first: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run a frame-wise node on one frame chunk, writing into the node's temporary product."""
    _worker_setup()
    if prep.get("status") != "todo":
        return prep
    if first is not None and first.get("status") == "failed":
        return {**first, "status": "skipped", "reason": "first chunk failed"}
    if _already_published(task, prep["key"]) is not None:
        return {**prep, "status": "chunk", "seconds": 0.0}
    t0 = time.perf_counter()
    rng = range(*frames)
    try:
        cls = worker_plugin(task.plugin)
        stage = cls(cls.Config(**task.config))
        store = TrialStore.open(task.store, mode="r")
        ctx = StageContext(trial=store.info, node=task.node, frames=rng, out_dir=Path(task.out_dir),
                           store_path=Path(task.store))
        inputs = _load_inputs(task, cls, store, rng)
        out = _check_outputs(cls, stage.run(ctx, **inputs), len(rng))
        writer = store.product_writer(task.node, f"{task.run_id}-{prep['key'][:12]}")
        writer.write(out, region=rng, n_frames=prep["n_frames"], frame_chunk=task.chunk_frames)
        return {**prep, "status": "chunk", "seconds": time.perf_counter() - t0}
    except Exception as exc:  # reported per trial
        return _failed(task, exc, f"frames {frames[0]}-{frames[1]}")


def finish_node(task: NodeTask, prep: dict[str, Any], chunks: list[dict[str, Any]]) -> dict[str, Any]:
    """Run a trial-wise node (no chunks) or publish a frame-wise node's chunks."""
    if prep.get("status") != "todo":
        return prep
    for c in chunks:
        if c.get("status") in ("failed", "skipped"):
            return c if c.get("status") == "failed" else {**prep, "status": "skipped", "reason": c.get("reason")}
    done = _already_published(task, prep["key"])
    if done is not None:
        return {**prep, "status": "ran", "seconds": float(done.get("seconds", 0.0)), "republished": False}
    t0 = time.perf_counter()
    try:
        cls = worker_plugin(task.plugin)
        store = TrialStore.open(task.store, mode="r")
        writer = store.product_writer(task.node, f"{task.run_id}-{prep['key'][:12]}")
        if not task.framewise:
            stage = cls(cls.Config(**task.config))
            ctx = StageContext(trial=store.info, node=task.node, out_dir=Path(task.out_dir),
                               store_path=Path(task.store), pipeline=task.pipeline_spec)
            inputs = _load_inputs(task, cls, store, None)
            out = _check_outputs(cls, stage.run(ctx, **inputs), None)
            writer.write(out, frame_chunk=task.chunk_frames)
        else:
            if not chunks:
                raise RuntimeError("frame-wise node without chunks")
        seconds = time.perf_counter() - t0 + sum(c.get("seconds", 0.0) for c in chunks)
        prov = {
            "plugin": cls.name, "version": cls.version, "dist": registry.dist_of(cls.name),
            "config": task.config, "config_hash": hash_json(task.config), "key": prep["key"],
            "input_keys": prep["input_keys"], "facts_keys": prep.get("facts_keys", {}),
            "inputs": {p: {"node": s, "port": sp} for p, (s, sp) in task.inputs.items()},
            "kinegait_version": __version__, "trial_id": task.trial_id, "started": prep["started"],
            "finished": _now(), "seconds": seconds, "host": socket.gethostname(), "run_id": task.run_id,
            "reason": prep.get("reason"),
        }
        writer.publish(prov)
        return {**prep, "status": "ran", "seconds": seconds}
    except Exception as exc:  # reported per trial
        return _failed(task, exc)


# ------------------------------------------------------------------------------ graph building
@dataclass
class RunOptions:
    out_dir: Path = Path("kinegait-out")
    force: bool = False
    from_node: str | None = None
    scheduler: str = "sync"
    workers: int | None = None
    chunk_frames: int = DEFAULT_CHUNK_FRAMES
    retries: int = 2


@dataclass
class TrialPlan:
    trial: TrialInput
    trial_id: str
    store: str


def plan_trials(pipeline: Pipeline, trials: list[TrialInput], out_dir: Path) -> list[TrialPlan]:
    src_cls = pipeline.source_plugin
    src_stage = src_cls(pipeline.nodes[pipeline.source].config)
    plans: list[TrialPlan] = []
    seen: dict[str, str] = {}
    ids: dict[str, str] = {}
    for t in trials:
        if t.is_store:
            store = t.src
            try:
                tid = t.trial_id or TrialStore.open(t.src).info.trial_id
            except StoreError as exc:  # its id is needed before anything runs: said here, not as a traceback
                raise CohortError(f"{t.where}: {exc}" if t.where else str(exc)) from exc
        else:
            tid = safe_id(t.trial_id or src_stage.trial_id(t.src))
            store = str(out_dir / f"{tid}.zarr")
        if store in seen:
            why = ("the same trial is given twice" if os.path.realpath(seen[store]) == os.path.realpath(t.src)
                   else "their trial ids are the same; give distinct ids in a manifest's trial_id column")
            raise CohortError(f"two trial inputs map to the same store {store}: {seen[store]} and {t.src} ({why})")
        seen[store] = t.src
        if tid in ids:
            # reports, logs and run-report rows are keyed by trial id: one would overwrite the other
            raise CohortError(f"two trial inputs have the same trial id {tid!r}: {ids[tid]} and {t.src} (their "
                              f"outputs, e.g. {out_dir / tid}/, would overwrite each other); give distinct ids in "
                              "a manifest's trial_id column")
        ids[tid] = t.src
        plans.append(TrialPlan(t, tid, store))
    return plans


def _node_tasks(pipeline: Pipeline, plan: TrialPlan, opts: RunOptions, run_id: str) -> list[NodeTask]:
    forced: set[str] = set()
    if opts.force:
        forced = set(pipeline.order)
    elif opts.from_node:
        forced = pipeline.downstream(opts.from_node)
    out = []
    for nid in pipeline.order:
        if nid == pipeline.source:
            continue
        n = pipeline.nodes[nid]
        out.append(NodeTask(store=plan.store, trial_id=plan.trial_id, node=nid, plugin=n.plugin.name,
                            config=n.config_dict(), inputs=dict(n.inputs), source_node=pipeline.source,
                            source_plugin=pipeline.nodes[pipeline.source].plugin.name,
                            source_config=pipeline.nodes[pipeline.source].config_dict(),
                            framewise=n.plugin.framewise, out_dir=str(opts.out_dir), run_id=run_id,
                            force=nid in forced, chunk_frames=opts.chunk_frames,
                            pipeline_spec={**pipeline.resolved, "file": pipeline.file}
                            if n.plugin.kind == "dispatch" else None))
    return out


def _chunks(n_frames: int, size: int) -> list[tuple[int, int]]:
    if n_frames <= 0:
        return [(0, 0)]
    return [(a, min(a + size, n_frames)) for a in range(0, n_frames, size)]


@dataclass
class RunResult:
    run_id: str
    pipeline: str
    results: list[dict[str, Any]] = field(default_factory=list)
    report_path: Path | None = None
    interrupted: bool = False
    receipts: list[dict[str, Any]] = field(default_factory=list)
    #: things the user should know that are not failures (a trial id's outputs replaced)
    notes: list[str] = field(default_factory=list)

    @property
    def failures(self) -> list[dict[str, Any]]:
        return [r for r in self.results if r.get("status") == "failed"]

    def by_trial(self) -> dict[str, dict[str, dict[str, Any]]]:
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for r in self.results:
            out.setdefault(r["trial"], {})[r["node"]] = r
        return out


# ------------------------------------------------------------------------------ executing
ProgressFn = Callable[[dict[str, Any]], None]
SCHEDULERS = ("sync", "threads", "processes", "local")
SCHEDULER_CONNECT_TIMEOUT_S = 10.0


class SchedulerUnreachable(RuntimeError):
    """``--scheduler tcp://...`` names no reachable dask scheduler."""


def local_cluster(workers: int | None) -> Any:
    """A dask.distributed LocalCluster of ``workers`` single-threaded worker processes (default: one per CPU)."""
    import logging

    from distributed import LocalCluster

    logging.getLogger("distributed").setLevel(logging.WARNING)  # start-up chatter of the in-process scheduler
    return LocalCluster(n_workers=workers or max(1, (os.cpu_count() or 2)), threads_per_worker=1, processes=True,
                        dashboard_address=None, silence_logs=logging.WARNING)


class Executor:
    """Runs a dask graph of small tasks on the chosen scheduler, reporting each finished key."""

    def __init__(self, scheduler: str, workers: int | None, retries: int = 2) -> None:
        self.scheduler = scheduler
        self.workers = workers
        self.retries = retries
        self._client: Any = None
        self._cluster: Any = None

    def __enter__(self) -> Executor:
        if self.scheduler == "local":
            self._cluster = local_cluster(self.workers)
            from distributed import Client

            self._client = Client(self._cluster)
        elif self.scheduler.startswith("tcp://"):
            from distributed import Client

            try:
                self._client = Client(self.scheduler, timeout=SCHEDULER_CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as exc:
                raise SchedulerUnreachable(f"cannot reach the dask scheduler at {self.scheduler} within "
                                           f"{SCHEDULER_CONNECT_TIMEOUT_S:.0f} s ({type(exc).__name__}: {exc}); "
                                           "is it running (dask scheduler / dask-scheduler) and is the address "
                                           "tcp://HOST:PORT?") from exc
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()

    def compute(self, dsk: dict[str, Any], keys: list[str], on_done: Callable[[str, Any], None]) -> dict[str, Any]:
        if not keys:
            return {}
        if self._client is not None:
            from distributed import as_completed

            futures = self._client.get(dsk, keys, sync=False, retries=self.retries)
            fut_by_key = dict(zip(keys, futures, strict=True))
            results: dict[str, Any] = {}
            key_of = {f.key: k for k, f in fut_by_key.items()}
            for fut in as_completed(list(fut_by_key.values())):
                k = key_of[fut.key]
                results[k] = fut.result()
                on_done(k, results[k])
            return results
        import dask
        from dask.callbacks import Callback

        class _CB(Callback):
            def _posttask(self, key: Any, result: Any, dsk: Any, state: Any, worker_id: Any) -> None:
                on_done(key, result)

        get: Callable[..., Any]
        kwargs: dict[str, Any] = {}
        if self.scheduler == "sync":
            from dask.local import get_sync as get
        elif self.scheduler == "threads":
            from dask.threaded import get

            kwargs["num_workers"] = self.workers or os.cpu_count()
        elif self.scheduler == "processes":
            from dask.multiprocessing import get

            kwargs["num_workers"] = self.workers or os.cpu_count()
        else:
            raise ValueError(f"unknown scheduler {self.scheduler!r}; use sync, threads, processes, local or tcp://HOST:PORT")
        with dask.config.set({"multiprocessing.context": "spawn"}), _CB():
            values = get(dsk, keys, **kwargs)
        return dict(zip(keys, values, strict=True))


def check_out_dir(out_dir: Path) -> None:
    """Refuse an output folder that cannot hold a run's reports: a file, or a folder inside a trial
    store (run-report.json, logs and report folders would become foreign children of its zarr group)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise CohortError(f"--out {out_dir}: exists and is not a folder")
    for parent in (out_dir, *out_dir.resolve().parents):
        if TrialStore.is_store(parent):
            raise CohortError(f"--out {out_dir}: inside the trial store {parent}; give a folder outside it")


class PreflightError(CohortError):
    """A node cannot do its job in this environment (:meth:`kinegait.stage.Stage.preflight`)."""


def preflight_problems(pipeline: Pipeline) -> list[str]:
    """Every node's :meth:`~kinegait.stage.Stage.preflight` problem, with the node's place in the spec."""
    problems: list[str] = []
    for n in pipeline.nodes.values():
        why = n.stage.preflight()
        if why:
            where = f"{n.loc.file}:{n.loc.line}: " if n.loc else ""
            problems.append(f"{where}stages.{n.id} ({n.plugin.name}): {why}")
    return problems


def run_pipeline(pipeline: Pipeline, trials: list[TrialInput], opts: RunOptions,
                 progress: ProgressFn | None = None) -> RunResult:
    """Run ``pipeline`` over ``trials``; write the run report; never raise for a trial's failure.

    Raises :class:`PreflightError` before anything runs when a node cannot work here (a dispatcher
    without its server's address ran every trial and exited 0 with its uploads queued for nowhere).
    """
    problems = preflight_problems(pipeline)
    if problems:
        raise PreflightError("\n".join(problems))
    plans = plan_trials(pipeline, trials, opts.out_dir)  # before any write: a bad cohort leaves no folder
    check_out_dir(opts.out_dir)
    try:
        opts.out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a read-only or missing mount, a file on the way: before any trial runs
        raise CohortError(f"--out {opts.out_dir}: cannot create the folder: {exc.strerror or exc}") from exc
    run_id = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
    result = RunResult(run_id, pipeline.name)
    result.notes.extend(replaced_outputs(plans, opts.out_dir))
    started = _now()
    note = progress or (lambda r: None)
    src_node = pipeline.nodes[pipeline.source]
    try:
        with Executor(opts.scheduler, opts.workers, opts.retries) as ex:
            # phase 1: materialise
            for p in plans:
                clean_tmp(Path(p.store))
            dsk: dict[str, Any] = {}
            keys = []
            for i, p in enumerate(plans):
                st = SourceTask(src=p.trial.src, store=p.store, trial_id=p.trial_id, subject_id=p.trial.subject_id,
                                manifest=dict(p.trial.manifest), node=src_node.id, plugin=src_node.plugin.name,
                                config=src_node.config_dict(), out_dir=str(opts.out_dir),
                                force=opts.force or opts.from_node == src_node.id, where=p.trial.where)
                k = f"source-{i}"
                dsk[k] = (execute_source, st)
                keys.append(k)
            src_results = ex.compute(dsk, keys, lambda k, r: note(r))
            result.results.extend(src_results[k] for k in keys)
            # another file under a trial id already imported into --out
            result.notes.extend(f"{r['trial']}: {r['reason']}" for r in (src_results[k] for k in keys) if r.get("replaced_input"))
            # phase 2: nodes (decided here, in the coordinator; workers only execute)
            dsk = {}
            final_keys: list[str] = []
            for i, p in enumerate(plans):
                sres = src_results[f"source-{i}"]
                tasks = _node_tasks(pipeline, p, opts, run_id)
                if sres.get("status") == "failed":
                    for task in tasks:
                        r = {"trial": p.trial_id, "node": task.node, "store": p.store, "seconds": 0.0,
                             "status": "skipped", "reason": f"source {src_node.id} failed"}
                        result.results.append(r)
                        note(r)
                    continue
                n_frames = int(sres.get("n_frames") or 0)
                decisions = decide_trial(pipeline, p, sres["key"], n_frames, opts, run_id)
                dsk[f"t{i}/{src_node.id}"] = sres  # a literal: already computed
                for task in tasks:
                    dec = decisions[task.node]
                    final = f"t{i}/{task.node}"
                    final_keys.append(final)
                    if dec["status"] == "cached":
                        dsk[final] = dec
                        note(dec)
                        continue
                    deps = [f"t{i}/{s}" for s in sorted({s for s, _ in task.inputs.values()})]
                    prep = f"t{i}/{task.node}/prep"
                    dsk[prep] = (gate, dec, deps)
                    chunk_keys: list[str] = []
                    if task.framewise:
                        for j, (a, b) in enumerate(_chunks(n_frames, opts.chunk_frames)):
                            ck = f"t{i}/{task.node}/c{j}"
                            first = chunk_keys[0] if chunk_keys else None
                            dsk[ck] = (run_chunk, task, prep, (a, b), first)
                            chunk_keys.append(ck)
                    dsk[final] = (finish_node, task, prep, chunk_keys)

            def on_done(k: str, r: Any) -> None:
                if isinstance(r, dict) and k in dsk and k.count("/") == 1 and r.get("status") in (
                        "ran", "failed", "skipped"):
                    note(r)

            node_results = ex.compute(dsk, final_keys, on_done)
            result.results.extend(node_results[k] for k in final_keys)
            _finalize_dispatch(pipeline, plans, result, opts)
    except KeyboardInterrupt:
        result.interrupted = True
    for folder in sorted({Path(p.store).parent for p in plans}):
        remove_empty_tmp_dir(folder)
    result.report_path = write_run_report(pipeline, plans, result, opts, started)
    return result


def _finalize_dispatch(pipeline: Pipeline, plans: list[TrialPlan], result: RunResult, opts: RunOptions) -> None:
    by_trial = result.by_trial()
    for nid in pipeline.order:
        node = pipeline.nodes[nid]
        if node.plugin.kind != "dispatch":
            continue
        receipts: list[tuple[TrialInfo, DispatchReceipt]] = []
        for p in plans:
            r = by_trial.get(p.trial_id, {}).get(nid)
            if not r or r.get("status") not in ("ran", "cached"):
                continue
            store = TrialStore.open(p.store)
            port = next(iter(node.plugin.outputs))
            rec = store.read_product(nid, port)
            if isinstance(rec, DispatchReceipt):
                receipts.append((store.info, rec))
                result.receipts.append({"trial": p.trial_id, "node": nid, "destination": rec.destination,
                                        "items": len(rec.items), "queued": rec.queued})
        delivered = {info.trial_id for info, _ in receipts}
        failures = [{**_not_delivered(pipeline, by_trial.get(p.trial_id, {}), p.trial_id, nid),
                     "subject": _subject_of(p)} for p in plans if p.trial_id not in delivered]
        finalize = node.stage.finalize_cohort  # type: ignore[attr-defined]
        # plugins written before the failures argument existed are called as before
        kwargs = {"failures": failures} if "failures" in inspect.signature(finalize).parameters else {}
        try:
            notes = finalize(opts.out_dir, receipts, **kwargs)
        except Exception as exc:  # reported like a trial failure, under the pseudo-trial "cohort"
            tb = opts.out_dir / "logs" / f"cohort-{nid}.txt"
            tb.parent.mkdir(parents=True, exist_ok=True)
            tb.write_text(traceback.format_exc())
            result.results.append({"trial": "(cohort)", "node": nid, "status": "failed",
                                   "error": f"{type(exc).__name__}: {exc}", "traceback": str(tb), "seconds": 0.0})
        else:
            if isinstance(notes, list):  # plugins from before return None
                result.notes.extend(str(n) for n in notes)


def earlier_stores(out_dir: Path) -> dict[str, Path]:
    """Trial id -> the store (absolute path) each trial of the last run into ``out_dir`` came from,
    from its ``run-report.json``; empty without one or with one written before stores were
    recorded absolutely (the check below is a courtesy note, and the run rewrites the report)."""
    try:
        report = json.loads((out_dir / "run-report.json").read_text())
    except (OSError, ValueError):
        return {}
    trials = report.get("trials") if isinstance(report, dict) else None
    if not isinstance(trials, list):  # not a run report of this kind: nothing to compare with
        return {}
    return {str(t["trial"]): Path(t["store_path"]) for t in trials
            if isinstance(t, dict) and t.get("trial") and isinstance(t.get("store_path"), str)
            and Path(t["store_path"]).is_absolute()}


def replaced_outputs(plans: list[TrialPlan], out_dir: Path) -> list[str]:
    """Notes for the trials whose id the last run into ``out_dir`` processed from another trial
    store (a replayed copy keeps its source's id): this run's outputs replace that store's under
    the same trial id. An imported recording's store is ``out_dir``'s own; another input under its
    id is named by :func:`_changed_input` instead."""
    before = earlier_stores(out_dir)
    notes = []
    for p in plans:
        old = before.get(p.trial_id)
        if old is not None and old != Path(p.store).resolve():
            notes.append(f"{p.trial_id}: the last run into {out_dir} took this trial id from another store, {old}; "
                         f"this run writes the outputs of {p.store} in their place")
    return notes


def _replaced_input(old: TrialInfo, src: str) -> str | None:
    """The earlier input of an imported store when ``src`` is another file (a trial of the same id
    from elsewhere), else None."""
    before = str((old.source or {}).get("input") or "")
    return before if before and Path(before).resolve() != Path(src).resolve() else None


def _changed_input(old: TrialInfo, src: str) -> str:
    """Why an imported store is imported again: its input file changed, or another file replaces it,
    which the run names (the earlier import is replaced)."""
    before = _replaced_input(old, src)
    return f"replaces the store imported from {before} (the same trial id)" if before else "input changed"


def _subject_of(plan: TrialPlan) -> str:
    """The subject of a trial the run could not report: its manifest row's, else its store's (if
    the store was made and can be read), else empty."""
    if plan.trial.subject_id:
        return plan.trial.subject_id
    if TrialStore.is_store(plan.store):
        try:
            return TrialStore.open(plan.store).info.subject_id or ""
        except StoreError:  # often why the trial failed; that failure is reported with the trial
            return ""
    return ""


def _not_delivered(pipeline: Pipeline, results: dict[str, dict[str, Any]], trial_id: str, nid: str) -> dict[str, str]:
    """Why dispatch node ``nid`` has no receipt for a trial: its first failed node (pipeline order)
    and that node's error, else ``nid`` and its status ("not run" when it has none)."""
    for n in pipeline.order:
        r = results.get(n)
        if r and r.get("status") == "failed":
            return {"trial": trial_id, "node": n, "error": str(r.get("error") or "failed")}
    r = results.get(nid) or {}
    return {"trial": trial_id, "node": nid, "error": str(r.get("error") or r.get("status") or "not run")}


def write_run_report(pipeline: Pipeline, plans: list[TrialPlan], result: RunResult, opts: RunOptions,
                     started: str) -> Path:
    by_trial = result.by_trial()
    trials = []
    for p in plans:
        nodes = {n: {k: v for k, v in r.items() if k not in ("trial", "node", "t0", "input_keys", "facts_keys")}
                 for n, r in by_trial.get(p.trial_id, {}).items()}
        trials.append({"trial": p.trial_id, "input": p.trial.src, "store": p.store,
                       "store_path": str(Path(p.store).resolve()), "manifest": p.trial.manifest, "nodes": nodes})
    report = {
        "run_id": result.run_id, "pipeline": pipeline.name, "spec": pipeline.file, "started": started,
        "finished": _now(), "kinegait_version": __version__, "options": {
            k: v if v is None or isinstance(v, bool | int | float) else str(v) for k, v in asdict(opts).items()},
        "interrupted": result.interrupted,
        "notes": result.notes,
        "summary": summarize(result.results),
        "failures": [{k: r.get(k) for k in ("trial", "node", "error", "traceback")} for r in result.failures],
        "dispatch": {"receipts": result.receipts, "queued": sum(r["queued"] for r in result.receipts)},
        "trials": trials,
    }
    out = opts.out_dir / "run-report.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2, default=str))
    os.replace(tmp, out)
    return out


def summarize(results: Iterable[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per node: how many trials ran, were cached, failed or skipped, and the time spent (s)."""
    table: dict[str, dict[str, float]] = {}
    for r in results:
        row = table.setdefault(r["node"], {"ran": 0, "cached": 0, "failed": 0, "skipped": 0, "seconds": 0.0})
        st = r.get("status", "failed")
        if st in row:
            row[st] += 1
        row["seconds"] += float(r.get("seconds") or 0.0)
    return table


# ------------------------------------------------------------------------------ dry planning
def plan_pipeline(pipeline: Pipeline, trials: list[TrialInput], opts: RunOptions) -> list[dict[str, Any]]:
    """What a run would do, per trial and node, with the reason (no computation, no writes).

    Uses the same decision as the run (:func:`decide_trial`); only a source that must import
    its input first leaves the downstream keys unknown ("upstream will run").
    """
    rows: list[dict[str, Any]] = []
    src_node = pipeline.nodes[pipeline.source]
    src_cls = pipeline.source_plugin
    for p in plan_trials(pipeline, trials, opts.out_dir):
        store = TrialStore.open(p.store) if TrialStore.is_store(p.store) else None
        changes: dict[str, Any] = {}  # what the manifest row changes in a store the run would reuse
        if p.trial.is_store:
            status, reason = "cached", "trial store given"
            assert store is not None
            changes = manifest_changes(store.info, dict(p.trial.manifest), p.trial.subject_id,
                                       from_manifest=bool(p.trial.where))
        elif (unreadable := _unreadable(src_cls, p.trial.src)) is not None:
            status, reason = "error", f"{p.trial.where}: {unreadable}" if p.trial.where else unreadable
        elif store is None:
            status, reason = "run", "missing"
        else:
            want = {"plugin": src_cls.name, "version": src_cls.version, "config": src_node.config_dict(),
                    "input": p.trial.src, "fingerprint": src_cls(src_node.config).fingerprint(p.trial.src)}
            if opts.force or opts.from_node == src_node.id:
                status, reason = "run", "forced"
            elif source_identity(store.info.source) != want:
                status, reason = "run", _changed_input(store.info, p.trial.src)
            else:
                status, reason = "cached", "same input already imported"
                changes = manifest_changes(store.info, dict(p.trial.manifest),
                                           row_subject(store.info, p.trial.subject_id, bool(p.trial.where)),
                                           from_manifest=bool(p.trial.where))
        if changes and store is not None:
            what = _changed_facts(trial_facts_parts(store.info), trial_facts_parts(store.info.model_copy(update=changes)))
            rows.append({"trial": p.trial_id, "node": src_node.id, "status": "update",
                         "reason": f"manifest changes the trial's facts ({what})"})
            for task in _node_tasks(pipeline, p, opts, "plan"):
                rows.append({"trial": p.trial_id, "node": task.node, "status": "run",
                             "reason": f"trial facts changed ({what})"})
            continue
        rows.append({"trial": p.trial_id, "node": src_node.id, "status": status, "reason": reason})
        if status == "cached" and store is not None:
            sstage = src_cls(src_node.config)
            for nid, d in decide_trial(pipeline, p, source_key(store, sstage), sstage.frame_count(store), opts,
                                       "plan").items():
                rows.append({"trial": p.trial_id, "node": nid, "status": "cached" if d["status"] == "cached" else "run",
                             "reason": d["reason"]})
        else:
            for task in _node_tasks(pipeline, p, opts, "plan"):
                rows.append({"trial": p.trial_id, "node": task.node, "status": "skip" if status == "error" else "run",
                             "reason": "the input cannot be read" if status == "error"
                             else "forced" if task.force else "upstream will run"})
    return rows


def _unreadable(src_cls: type[SourceStage], src: str) -> str | None:
    """Why the source cannot read a trial input (a path that does not exist, or a source that says
    it cannot read it: False, or an OSError / ValueError with its reason), else None. Sources that do not
    implement ``accepts`` are trusted."""
    if "://" not in src and not src.startswith("sim:") and not Path(src).exists():
        return f"{src}: no such file or folder"
    if getattr(src_cls.accepts, "__func__", None) is not getattr(SourceStage.accepts, "__func__", None):
        try:
            if not src_cls.accepts(src):
                return f"{src}: the source {src_cls.name} cannot read it"
        except OSError as exc:
            return f"{src}: {exc.strerror or exc}"
        except ValueError as exc:  # a source's own refusal with its reason (e.g. a folder it cannot examine)
            return str(exc) if str(exc).startswith(src) else f"{src}: {exc}"
    return None


__all__ = ["RunOptions", "RunResult", "StoreError", "check_out_dir", "plan_pipeline", "run_pipeline"]
