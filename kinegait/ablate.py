"""Ablation studies: many variants of one pipeline over a cohort, sharing what they have in common.

An ablation spec (YAML, ``kinegait: 1``) names a base pipeline, the trials and the factors to
vary::

    kinegait: 1
    ablation: fill-and-events
    base: ../mocap.yaml                 # relative to this file
    trials: cohort.csv                  # a manifest, store, folder or glob (or a list of them)
    design: grid                        # or one-at-a-time (each factor alone around the base)
    factors:
      fill: [bezier, linear, cubic-spline]        # alternative plugins for a node
      fill.with.max_gap_s: [0.1, 0.3]             # parameter values ...
      events.with.min_stance_s: {from: 0.2, to: 0.4, step: 0.1}   # ... or a range
    metrics: gait                       # a metric set (entry-point group kinegait.metrics)
    base_variant: {fill: bezier}        # optional; defaults to the base pipeline's own choices

**Shared prefixes.** All variants run as ONE union pipeline: for each variant, the nodes whose
plugin or config differ from the base pipeline -- and every node downstream of them -- get a
suffix (``fill~1a2b3c4d``, a hash of the node's definition and its inputs); unchanged upstream
nodes keep their ids. Equal definitions get equal ids, so a node that two variants define
identically runs once, adding or reordering levels renames nothing, and two ablations over the
same trial stores never overwrite each other's products. ``run_pipeline`` then runs shared
nodes once per trial and the Merkle cache keys make reruns incremental.

**Results.** A metric set (``name = "module:function"`` in the ``kinegait.metrics`` group)
turns one trial's products into rows ``{metric, value, reference, unit, measured, expected}``
(reference ``truth`` or ``base``); this module only collects them into a tidy table (one row
per trial x variant x metric), summaries, paired comparisons and an HTML report
(:mod:`kinegait.ablate_stats`, :mod:`kinegait.ablate_report`). Dispatch nodes of the base
pipeline are left out: an ablation measures, it does not deliver reports.

**Pruning.** Variant products stay in the trial stores when levels change. Each run records
its union nodes in its output folder (``produced-nodes.json``); ``kinegait ablate SPEC --prune``
lists the variant products this ablation produced earlier and its current levels no longer
produce (size, total; a dry run), ``--prune --yes`` removes them (:mod:`kinegait.prune`). Base
pipeline products, other ablations' products and the source are never removed.
"""

from __future__ import annotations

import copy
import importlib
import importlib.metadata as md
import itertools
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from kinegait.cohort import CohortError, TrialInput, resolve_trials
from kinegait.hashing import canonical_json, hash_json
from kinegait.registry import PluginError, Registry, registry
from kinegait.runner import (
    ProgressFn,
    RunOptions,
    RunResult,
    check_out_dir,
    plan_pipeline,
    plan_trials,
    run_pipeline,
)
from kinegait.spec import (
    SPEC_VERSION,
    Loc,
    Pipeline,
    SpecError,
    SpecErrors,
    compose_with_locations,
    did_you_mean,
    load_spec_dict,
    pipeline_from_dict,
    validate,
)
from kinegait.store import TrialStore

METRICS_GROUP = "kinegait.metrics"
DESIGNS = ("grid", "one-at-a-time")
TOP_KEYS = ("kinegait", "ablation", "description", "base", "trials", "design", "factors", "metrics", "base_variant")
METRIC_KEYS = ("set", "nodes", "with")
RANGE_KEYS = ("from", "to", "step")
BASE_ID = "base"
MAX_VARIANTS = 512


# ------------------------------------------------------------------------------ data model
@dataclass(frozen=True)
class Factor:
    """One varied aspect of a node: its plugin (``param is None``) or one config key."""

    key: str
    node: str
    param: str | None
    levels: tuple[Any, ...]
    loc: Loc | None = None

    @property
    def is_plugin(self) -> bool:
        return self.param is None


@dataclass
class Variant:
    """One combination of factor levels and where its nodes live in the union pipeline."""

    id: str
    choices: dict[str, Any]
    changed: dict[str, Any] = field(default_factory=dict)  # factor key -> level where it differs from the base
    nodes: dict[str, str] = field(default_factory=dict)  # base node id -> union node id
    pipeline: Pipeline | None = None  # the variant as a standalone pipeline

    @property
    def label(self) -> str:
        if not self.changed:
            return "base" if self.id == BASE_ID else "(same as base)"
        return ", ".join(f"{k}={_fmt_level(v)}" for k, v in self.changed.items())

    def own_nodes(self) -> list[str]:
        """Union ids of this variant's nodes that do not belong to the base variant."""
        return [u for b, u in self.nodes.items() if u != b]


@dataclass(frozen=True)
class MetricSpec:
    set: str
    nodes: dict[str, str]  # role -> base node id (explicit); others found by artifact type
    params: dict[str, Any]


@dataclass
class Ablation:
    name: str
    file: str
    description: str
    base_file: str
    base: Pipeline
    design: str
    factors: list[Factor]
    variants: list[Variant]
    union: Pipeline
    trials: list[TrialInput]
    metrics: MetricSpec
    dropped: list[str] = field(default_factory=list)

    @property
    def base_variant(self) -> Variant:
        return self.variants[0]

    def variant(self, vid: str) -> Variant:
        for v in self.variants:
            if v.id == vid:
                return v
        raise KeyError(vid)

    def roles(self, variant: Variant) -> dict[str, str]:
        """Role -> union node id for ``variant``: explicit ``metrics.nodes`` first, then by artifact type
        (the last node in order whose output is of that type: ``markers``, ``events``, ``gait`` ...)."""
        out: dict[str, str] = {}
        assert variant.pipeline is not None
        for nid in variant.pipeline.order:  # later nodes win: the source's markers (mocap) until a fill
            for port in variant.pipeline.nodes[nid].plugin.outputs.values():
                out[port.type.type_name] = variant.nodes[nid]
        for role, nid in self.metrics.nodes.items():
            out[role] = variant.nodes[nid]
        return out


def _fmt_level(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


# ------------------------------------------------------------------------------ metric sets
def metric_sets() -> dict[str, str]:
    """Installed metric sets: name -> ``module:function`` (nothing is imported)."""
    return {ep.name: ep.value for ep in md.entry_points(group=METRICS_GROUP)}


_metric_cache: dict[str, Callable[..., list[dict[str, Any]]]] = {}


def load_metric_set(name: str) -> Callable[..., list[dict[str, Any]]]:
    """Import a metric set function lazily (a broken one fails only when used)."""
    if name in _metric_cache:
        return _metric_cache[name]
    target = metric_sets().get(name)
    if target is None:
        raise PluginError(f"unknown metric set {name!r}; installed: {', '.join(sorted(metric_sets())) or 'none'}")
    module, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as exc:  # reported with the entry point that failed
        raise PluginError(f"metric set {name!r} failed to load: {target}: {type(exc).__name__}: {exc}") from exc
    if not callable(obj):
        raise PluginError(f"metric set {name!r}: {target} is not callable")
    _metric_cache[name] = obj
    return obj


# ------------------------------------------------------------------------------ spec loading
def _expand_range(raw: dict[str, Any], path: str, loc: Loc | None, errors: list[SpecError]) -> list[Any] | None:
    unknown = [k for k in raw if k not in RANGE_KEYS]
    for k in unknown:
        errors.append(SpecError(loc, f"{path}.{k}", "unknown range key", did_you_mean(str(k), RANGE_KEYS)
                                or "a range is {from, to, step}"))
    missing = [k for k in RANGE_KEYS if k not in raw]
    if missing:
        errors.append(SpecError(loc, path, f"range is missing {', '.join(missing)}", "a range is {from, to, step}"))
    if unknown or missing:
        return None
    a, b, s = raw["from"], raw["to"], raw["step"]
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in (a, b, s)):
        errors.append(SpecError(loc, path, f"range bounds must be numbers (got from={a!r}, to={b!r}, step={s!r})"))
        return None
    if s <= 0 or b < a:
        errors.append(SpecError(loc, path, f"expected from <= to and step > 0 (got from={a}, to={b}, step={s})"))
        return None
    n = math.floor((b - a) / s + 1e-9) + 1
    if n > MAX_VARIANTS:
        errors.append(SpecError(loc, path, f"range gives {n} values; at most {MAX_VARIANTS}"))
        return None
    ints = all(isinstance(x, int) for x in (a, b, s))
    # rounding keeps 0.1 + 0.2 style sums from becoming distinct config values (0.30000000000000004)
    return [a + i * s if ints else round(a + i * s, 10) for i in range(n)]


def _resolve_trial_args(items: list[str], base_dir: Path) -> list[TrialInput]:
    args = []
    for it in items:
        p = Path(it)
        args.append(it if p.is_absolute() or "://" in it or it.startswith("sim:") else str(base_dir / p))
    return resolve_trials(args)


def load_ablation(path: str | Path, trials: list[str] | None = None, reg: Registry | None = None) -> Ablation:
    """Read and validate an ablation spec completely; raise :class:`SpecErrors` with every problem.

    ``trials`` (command-line trial arguments) replace the spec's ``trials:``.
    """
    reg = reg or registry
    p = Path(path)
    file = str(p)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SpecErrors([SpecError(None, "", f"cannot read ablation spec {p}: {exc.strerror}")]) from None
    data, locs, errors = compose_with_locations(text, file)

    def at(*kp: Any) -> Loc:
        return locs.get(tuple(kp)) or locs.get(tuple(kp[:-1])) or Loc(file, 1, 1)

    def vat(*kp: Any) -> Loc:
        return locs.get((*kp, "__value__")) or at(*kp)

    if not isinstance(data, dict):
        raise SpecErrors([SpecError(Loc(file, 1, 1), "", "an ablation spec must be a mapping")])
    for k in data:
        if k not in TOP_KEYS:
            hint = did_you_mean(str(k), TOP_KEYS)
            if k == "stages":
                hint = "an ablation spec names its pipeline with 'base:'; put stages there"
            errors.append(SpecError(at(k), str(k), "unknown top-level key", hint))
    ver = data.get("kinegait")
    if ver is None:
        errors.append(SpecError(Loc(file, 1, 1), "kinegait", f"missing format version (add 'kinegait: {SPEC_VERSION}')"))
    elif ver != SPEC_VERSION:
        errors.append(SpecError(vat("kinegait"), "kinegait", f"unsupported format version {ver!r}; expected {SPEC_VERSION}"))
    name = data.get("ablation")
    if not isinstance(name, str) or not name.strip():
        errors.append(SpecError(at("ablation"), "ablation", "expected a non-empty ablation name"))
        name = p.stem
    description = data.get("description") or ""

    # ---- base pipeline
    base: Pipeline | None = None
    base_raw: dict[str, Any] = {}
    base_file = ""
    braw = data.get("base")
    if not isinstance(braw, str) or not braw:
        errors.append(SpecError(at("base"), "base", "expected the base pipeline's file name (relative to this file)"))
    else:
        bpath = (p.parent / braw).resolve()
        base_file = str(bpath)
        if not bpath.is_file():
            errors.append(SpecError(vat("base"), "base", f"base pipeline {braw} not found", f"looked for {bpath}"))
        else:
            try:
                bdata, blocs, berrors = load_spec_dict(bpath)
                base_raw = copy.deepcopy(bdata)
                base = validate(bdata, blocs, str(bpath), reg, berrors)
            except SpecErrors as exc:
                errors.append(SpecError(vat("base"), "base", f"base pipeline {braw} is invalid ({len(exc.errors)} "
                                        "problem(s) listed below)"))
                errors.extend(exc.errors)

    # ---- trials
    trial_inputs: list[TrialInput] = []
    if trials:
        try:
            trial_inputs = resolve_trials(list(trials))
        except CohortError as exc:
            errors.append(SpecError(Loc("<command line>", 1, 1), "trials", str(exc)))
    else:
        traw = data.get("trials")
        if traw is None:
            errors.append(SpecError(at("trials"), "trials", "no trials: give 'trials: MANIFEST' (or a list) "
                                    "or trial arguments on the command line"))
        else:
            items = [traw] if isinstance(traw, str) else traw
            if not isinstance(items, list) or not all(isinstance(x, str) for x in items) or not items:
                errors.append(SpecError(vat("trials"), "trials", "expected a manifest / store / glob, or a list of them"))
            else:
                try:
                    trial_inputs = _resolve_trial_args(items, p.parent)
                except CohortError as exc:
                    errors.append(SpecError(vat("trials"), "trials", str(exc)))
                if not trial_inputs and not errors:
                    errors.append(SpecError(vat("trials"), "trials", "no trials found"))

    # ---- design
    design = data.get("design", "grid")
    if design not in DESIGNS:
        errors.append(SpecError(vat("design"), "design", f"unknown design {design!r}; expected grid or one-at-a-time",
                                did_you_mean(str(design), DESIGNS)))
        design = "grid"

    # ---- dispatch nodes are left out of ablations
    dropped: list[str] = []
    if base is not None:
        dropped = [n for n in base.order if base.nodes[n].plugin.kind == "dispatch"]

    # ---- factors
    factors: list[Factor] = []
    fraw = data.get("factors")
    if not isinstance(fraw, dict) or not fraw:
        errors.append(SpecError(at("factors"), "factors", "expected a mapping NODE: [plugins] or NODE.with.KEY: [values]"))
        fraw = {}
    for key, raw in fraw.items():
        kp = ("factors", key)
        fpath = f"factors.{key}"
        floc = at(*kp)
        parts = str(key).split(".")
        if len(parts) == 1:
            node, param = parts[0], None
        elif len(parts) == 3 and parts[1] == "with" and parts[2]:
            node, param = parts[0], parts[2]
        else:
            errors.append(SpecError(floc, fpath, "expected NODE (alternative plugins) or NODE.with.KEY (values)"))
            continue
        if base is None:
            continue
        if node not in base.nodes:
            errors.append(SpecError(floc, fpath, f"no node {node!r} in the base pipeline",
                                    did_you_mean(node, list(base.nodes)) or f"its nodes: {', '.join(base.order)}"))
            continue
        if node == base.source:
            errors.append(SpecError(floc, fpath, "the source cannot be varied (all variants read the same trials)"))
            continue
        if node in dropped:
            errors.append(SpecError(floc, fpath, f"{node!r} is a dispatch node; ablations leave dispatch out"))
            continue
        if isinstance(raw, dict):
            levels = _expand_range(raw, fpath, vat(*kp), errors)
            if levels is None:
                continue
            if param is None:
                errors.append(SpecError(vat(*kp), fpath, "a range needs a parameter factor (NODE.with.KEY)"))
                continue
        elif isinstance(raw, list) and raw:
            levels = list(raw)
        else:
            errors.append(SpecError(vat(*kp), fpath, f"expected a non-empty list of {'plugins' if param is None else 'values'}"
                                    + ("" if param is None else " or a range {from, to, step}")))
            continue
        seen: list[str] = []
        dup = False
        for i, lv in enumerate(levels):
            cj = canonical_json(lv)
            if cj in seen:
                errors.append(SpecError(locs.get((*kp, i)) or vat(*kp), f"{fpath}.{i}", f"duplicate level {lv!r}"))
                dup = True
            seen.append(cj)
        if dup:
            continue
        if param is None:
            kind = base.nodes[node].plugin.kind
            ok = True
            for i, lv in enumerate(levels):
                lloc = locs.get((*kp, i)) or vat(*kp)
                if not isinstance(lv, str):
                    errors.append(SpecError(lloc, f"{fpath}.{i}", f"expected a plugin name, got {lv!r}"))
                    ok = False
                    continue
                cls, problem = reg.try_get(lv)
                if cls is None:
                    if lv not in reg.names():
                        errors.append(SpecError(lloc, f"{fpath}.{i}", f"unknown plugin {lv!r}",
                                                did_you_mean(lv, reg.names()) or "see 'kinegait stages list'"))
                    else:
                        errors.append(SpecError(lloc, f"{fpath}.{i}", str(problem)))
                    ok = False
                elif cls.kind != kind:
                    errors.append(SpecError(lloc, f"{fpath}.{i}", f"{lv} is a {cls.kind} plugin; node {node!r} "
                                            f"is a {kind} node"))
                    ok = False
            if not ok:
                continue
        factors.append(Factor(str(key), node, param, tuple(levels), floc))

    # parameter factors must name a config key of the node's plugin(s)
    if base is not None:
        for f in factors:
            if f.param is None:
                continue
            plugins = {base.nodes[f.node].plugin.name}
            for g in factors:
                if g.is_plugin and g.node == f.node:
                    plugins |= set(g.levels)
            fields: set[str] = set()
            for pl in plugins:
                cls, _ = reg.try_get(pl)
                if cls is not None:
                    fields |= set(cls.Config.model_fields)
            if f.param not in fields:
                errors.append(SpecError(f.loc, f"factors.{f.key}", f"no config key {f.param!r} in "
                                        f"{', '.join(sorted(plugins))}",
                                        did_you_mean(f.param, sorted(fields)) or f"known keys: {', '.join(sorted(fields))}"))
        factors = [f for f in factors if f.param is None or not any(e.path == f"factors.{f.key}" for e in errors)]

    # ---- base_variant
    overrides: dict[str, Any] = {}
    bv = data.get("base_variant")
    if bv is not None:
        if not isinstance(bv, dict):
            errors.append(SpecError(vat("base_variant"), "base_variant", "expected a mapping FACTOR: LEVEL"))
        else:
            fkeys = [str(k) for k in fraw]
            for k, v in bv.items():
                if str(k) not in fkeys:
                    errors.append(SpecError(at("base_variant", k), f"base_variant.{k}", "not a factor of this ablation",
                                            did_you_mean(str(k), fkeys) or f"factors: {', '.join(fkeys)}"))
                else:
                    overrides[str(k)] = v

    # ---- metrics
    mraw = data.get("metrics")
    metrics = MetricSpec("", {}, {})
    sets = metric_sets()
    if mraw is None:
        errors.append(SpecError(at("metrics"), "metrics", "expected a metric set name (e.g. 'gait')",
                                f"installed: {', '.join(sorted(sets)) or 'none'}"))
    else:
        mdict: dict[str, Any] = {"set": mraw} if isinstance(mraw, str) else mraw if isinstance(mraw, dict) else {}
        if not mdict:
            errors.append(SpecError(vat("metrics"), "metrics", "expected a metric set name or {set, nodes, with}"))
        mbase = () if isinstance(mraw, str) else ("metrics",)
        for k in mdict if isinstance(mraw, dict) else ():
            if k not in METRIC_KEYS:
                errors.append(SpecError(at("metrics", k), f"metrics.{k}", "unknown key", did_you_mean(str(k), METRIC_KEYS)))
        mset = mdict.get("set")
        sloc = vat("metrics") if isinstance(mraw, str) else vat(*mbase, "set")
        if mdict and not isinstance(mset, str):
            errors.append(SpecError(sloc, "metrics.set", "expected a metric set name"))
        elif mdict and mset not in sets:
            errors.append(SpecError(sloc, "metrics.set" if mbase else "metrics", f"unknown metric set {mset!r}",
                                    did_you_mean(str(mset), sorted(sets)) or f"installed: {', '.join(sorted(sets)) or 'none'}"))
        roles = mdict.get("nodes") or {}
        if not isinstance(roles, dict):
            errors.append(SpecError(vat("metrics", "nodes"), "metrics.nodes", "expected a mapping ROLE: NODE"))
            roles = {}
        if base is not None:
            for role, nid in roles.items():
                if nid not in base.nodes or nid in dropped:
                    errors.append(SpecError(vat("metrics", "nodes", role), f"metrics.nodes.{role}",
                                            f"no node {nid!r} in the base pipeline",
                                            did_you_mean(str(nid), [n for n in base.order if n not in dropped])))
        params = mdict.get("with") or {}
        if not isinstance(params, dict):
            errors.append(SpecError(vat("metrics", "with"), "metrics.with", "expected a mapping of metric-set parameters"))
            params = {}
        metrics = MetricSpec(str(mset), {str(k): str(v) for k, v in roles.items()}, dict(params))

    if errors or base is None:
        raise SpecErrors(errors)

    variants = _build_variants(base, base_raw, factors, design, overrides, dropped, reg, locs, file, errors)
    if errors:
        raise SpecErrors(errors)
    union = _union(name, base, variants, dropped, reg, file)
    return Ablation(name, file, str(description), base_file, base, design, factors, variants, union, trial_inputs,
                    metrics, dropped)


def _base_level(base: Pipeline, f: Factor) -> Any:
    n = base.nodes[f.node]
    if f.param is None:  # a plugin factor
        return n.plugin.name
    return n.config_dict().get(f.param)  # None when the base plugin has no such key


def _combos(factors: list[Factor], base_choice: dict[str, Any], design: str) -> list[dict[str, Any]]:
    if design == "grid":
        out = [dict(zip([f.key for f in factors], combo, strict=True))
               for combo in itertools.product(*[f.levels for f in factors])]
    else:
        out = []
        for f in factors:
            for lv in f.levels:
                out.append({**base_choice, f.key: lv})
    return out


def _variant_stages(base: Pipeline, base_raw: dict[str, Any], factors: list[Factor], choice: dict[str, Any],
                    dropped: list[str], reg: Registry) -> dict[str, Any]:
    """The resolved ``stages:`` of one variant as a standalone pipeline."""
    stages = copy.deepcopy(base.resolved["stages"])
    for nid in dropped:
        stages.pop(nid, None)
    for nid, body in stages.items():
        if nid != base.source:
            body.setdefault("inputs", {})  # explicit: the union must not auto-wire across variants
    for f in factors:
        if not f.is_plugin:
            continue
        lv = choice[f.key]
        if lv == base.nodes[f.node].plugin.name:
            continue
        cls = reg.get(lv)
        raw_with = ((base_raw.get("stages") or {}).get(f.node) or {}).get("with") or {}
        body = stages[f.node]
        # A swapped plugin keeps only the settings the user wrote that it understands (e.g. max_gap_s),
        # not the old plugin's defaults, and the input ports it has.
        body["use"] = lv
        body["with"] = {k: v for k, v in raw_with.items() if k in cls.Config.model_fields}
        body["inputs"] = {pn: ref for pn, ref in body.get("inputs", {}).items() if pn in cls.inputs}
    for f in factors:
        if f.is_plugin:
            continue
        stages[f.node].setdefault("with", {})[f.param] = choice[f.key]
    return stages


def _build_variants(base: Pipeline, base_raw: dict[str, Any], factors: list[Factor], design: str,
                    overrides: dict[str, Any], dropped: list[str], reg: Registry, locs: dict[Any, Loc], file: str,
                    errors: list[SpecError]) -> list[Variant]:
    base_choice = {f.key: overrides.get(f.key, _base_level(base, f)) for f in factors}
    combos = _combos(factors, base_choice, design)
    if len(combos) + 1 > MAX_VARIANTS:
        errors.append(SpecError(locs.get(("factors",)), "factors", f"{len(combos)} variants; at most {MAX_VARIANTS}"))
        return []
    # the base variant first; combos equal to it are the base variant itself
    ordered: list[dict[str, Any]] = [base_choice]
    seen = {canonical_json(base_choice)}
    for c in combos:
        cj = canonical_json(c)
        if cj not in seen:
            seen.add(cj)
            ordered.append(c)
    variants: list[Variant] = []
    for i, choice in enumerate(ordered):
        vid = BASE_ID if i == 0 else f"v{i}"
        stages = _variant_stages(base, base_raw, factors, choice, dropped, reg)
        spec = {"kinegait": SPEC_VERSION, "name": f"{base.name}~{vid}", "stages": stages}
        try:
            pl = pipeline_from_dict(spec, reg, file=f"{file} (variant {vid})")
        except SpecErrors as exc:
            label = ", ".join(f"{k}={_fmt_level(v)}" for k, v in choice.items())
            for e in exc.errors:
                parts = e.path.split(".")
                # point at the factor responsible: stages.NODE.with.KEY -> factors.NODE.with.KEY or factors.NODE
                fkey = next((f.key for f in factors if len(parts) > 3 and f.node == parts[1] and f.param == parts[3]),
                            None) or next((f.key for f in factors if len(parts) > 1 and f.node == parts[1]), None)
                floc = locs.get(("factors", fkey)) if fkey else locs.get(("factors",))
                fac = next((f for f in factors if f.key == fkey), None)
                if fac is not None and fkey is not None:
                    levels = [canonical_json(x) for x in fac.levels]
                    if canonical_json(choice[fkey]) in levels:  # point at the offending level itself
                        floc = locs.get(("factors", fkey, levels.index(canonical_json(choice[fkey])))) or floc
                if i == 0 and fkey in overrides:
                    floc = locs.get(("base_variant", fkey)) or floc
                errors.append(SpecError(floc, f"factors.{fkey}" if fkey else "factors",
                                        f"variant {vid} ({label}): {e.path}: {e.message}", e.hint))
            continue
        v = Variant(vid, dict(choice), pipeline=pl)
        v.changed = {k: lv for k, lv in choice.items() if canonical_json(lv) != canonical_json(base_choice[k])}
        variants.append(v)
    if errors:
        return variants
    # ---- union ids: a node defined exactly as in the base pipeline keeps its id; any other gets its
    # definition's hash as suffix (fill~1a2b3c4d), so equal definitions share one node, ids do not
    # change when levels are added or reordered, and two ablations on the same stores never collide
    def signature(plugin: str, config: dict[str, Any], ins: dict[str, str]) -> str:
        return canonical_json({"plugin": plugin, "config": config, "inputs": ins})

    base_sig = {nid: signature(n.plugin.name, n.config_dict(),
                               {port: f"{src}.{sp}" for port, (src, sp) in sorted(n.inputs.items())})
                for nid, n in base.nodes.items() if nid not in dropped}
    for v in variants:
        vpl = v.pipeline
        assert vpl is not None
        for nid in vpl.order:
            n = vpl.nodes[nid]
            sig = signature(n.plugin.name, n.config_dict(),
                            {port: f"{v.nodes[src]}.{sp}" for port, (src, sp) in sorted(n.inputs.items())})
            v.nodes[nid] = nid if base_sig.get(nid) == sig else f"{nid}~{hash_json(sig, 4)}"
    return variants


def _union(name: str, base: Pipeline, variants: list[Variant], dropped: list[str], reg: Registry,
           file: str) -> Pipeline:
    stages: dict[str, Any] = {}
    for v in variants:
        pl = v.pipeline
        assert pl is not None
        for nid in pl.order:
            uid = v.nodes[nid]
            if uid in stages:
                continue
            n = pl.nodes[nid]
            body: dict[str, Any] = {"use": n.plugin.name, "with": n.config_dict()}
            if nid != pl.source:
                body["inputs"] = {port: f"{v.nodes[src]}.{sp}" for port, (src, sp) in n.inputs.items()}
            stages[uid] = body
    spec = {"kinegait": SPEC_VERSION, "name": name, "stages": stages}
    return pipeline_from_dict(spec, reg, file=f"{file} (union of {len(variants)} variants)")


# ------------------------------------------------------------------------------ planning
def plan_ablation(abl: Ablation, opts: RunOptions) -> dict[str, Any]:
    """Per variant: which nodes it shares and which are its own, (trial, node) tasks shared vs new,
    and how many of its tasks a run would compute now (the rest are cached)."""
    rows = plan_pipeline(abl.union, abl.trials, opts)
    status = {(r["trial"], r["node"]): r["status"] for r in rows}
    n_trials = len({r["trial"] for r in rows})
    src = abl.union.source
    users: dict[str, int] = {}
    for v in abl.variants:
        for u in set(v.nodes.values()):
            users[u] = users.get(u, 0) + 1
    out: list[dict[str, Any]] = []
    for v in abl.variants:
        nodes = [u for u in dict.fromkeys(v.nodes.values()) if u != src]
        shared = [u for u in nodes if users[u] > 1]
        new = [u for u in nodes if users[u] == 1]
        to_run = sum(1 for (_t, n), s in status.items() if n in nodes and s == "run")
        out.append({"variant": v.id, "label": v.label, "shared_nodes": shared, "new_nodes": new,
                    "tasks": len(nodes) * n_trials, "tasks_shared": len(shared) * n_trials,
                    "tasks_new": len(new) * n_trials, "to_run": to_run})
    union_nodes = [n for n in abl.union.order if n != src]
    total = {"variants": len(abl.variants), "trials": n_trials, "union_nodes": len(union_nodes),
             "union_tasks": len(union_nodes) * n_trials,
             "tasks_without_sharing": sum(r["tasks"] for r in out),
             "to_run": sum(1 for (_t, n), s in status.items() if n != src and s == "run"),
             "sources_to_import": sum(1 for (_t, n), s in status.items() if n == src and s == "run")}
    return {"variants": out, "total": total, "rows": rows}


# ------------------------------------------------------------------------------ running
@dataclass
class AblationResult:
    ablation: str
    out_dir: Path
    run: RunResult
    rows: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    comparisons: list[dict[str, Any]]
    failures: list[dict[str, Any]]
    files: dict[str, Path]
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)  # run_s, metrics_s, report_s


def stale_products(abl: Ablation, opts: RunOptions) -> list[Any]:
    """Variant products in the ablation's trial stores that an earlier run of this ablation (into
    ``opts.out_dir``) produced and its current union pipeline no longer has (levels removed or
    changed). Base pipeline products, other ablations' products and the source are never listed."""
    from kinegait import prune

    stores = [p.store for p in plan_trials(abl.union, abl.trials, opts.out_dir) if TrialStore.is_store(p.store)]
    return prune.stale_products(stores, keep=set(abl.union.nodes), only=prune.read_ledger(Path(opts.out_dir)))


def _trial_meta(store: TrialStore, manifest: dict[str, str]) -> dict[str, str]:
    info = store.info
    meta = {"trial": info.trial_id, "subject": info.subject_id}
    meta.update({k: str(v) for k, v in {**info.manifest, **manifest}.items() if k not in meta})
    return meta


def collect_metrics(abl: Ablation, run: RunResult, opts: RunOptions,
                    threads: int = 4) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Metric rows of every (trial, variant) whose role nodes finished, and the (trial, variant) pairs
    that could not be measured (with the reason). Reads run in ``threads`` threads (they wait on
    zarr I/O and decompression); the rows keep trial x variant order."""
    from concurrent.futures import ThreadPoolExecutor

    fn = load_metric_set(abl.metrics.set)
    by_trial = run.by_trial()
    base_roles = abl.roles(abl.base_variant)
    jobs: list[tuple[Any, dict[str, str], Variant]] = []
    failures: list[dict[str, Any]] = []
    for plan in plan_trials(abl.union, abl.trials, opts.out_dir):
        res = by_trial.get(plan.trial_id, {})
        if not TrialStore.is_store(plan.store):
            failures.append({"trial": plan.trial_id, "variant": "*", "reason": "trial store missing (source failed)"})
            continue
        for v in abl.variants:
            roles = abl.roles(v)
            need = set(roles.values()) | (set(base_roles.values()) if v.id != BASE_ID else set())
            bad = [n for n in need if res.get(n, {}).get("status") not in ("ran", "cached")]
            if bad:
                failures.append({"trial": plan.trial_id, "variant": v.id,
                                 "reason": "; ".join(f"{n}: {res.get(n, {}).get('status', 'missing')} "
                                                     f"{res.get(n, {}).get('error') or res.get(n, {}).get('reason') or ''}".strip()
                                                     for n in sorted(bad))})
                continue
            jobs.append((plan, roles, v))

    def measure(job: tuple[Any, dict[str, str], Variant]) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
        plan, roles, v = job
        store = TrialStore.open(plan.store)
        meta = _trial_meta(store, dict(plan.trial.manifest))
        try:
            got = fn(store, roles, reference_nodes=None if v.id == BASE_ID else base_roles, **abl.metrics.params)
        except Exception as exc:  # one trial's metric failure is reported, the table goes on
            return [], {"trial": plan.trial_id, "variant": v.id,
                        "reason": f"metric set {abl.metrics.set}: {type(exc).__name__}: {exc}"}
        return [{**meta, "variant": v.id, "variant_label": v.label, "metric": str(r["metric"]),
                 "value": _f(r.get("value")), "reference": str(r.get("reference", "truth")),
                 "unit": str(r.get("unit", "")), "measured": _f(r.get("measured")),
                 "expected": _f(r.get("expected"))} for r in got], None

    rows: list[dict[str, Any]] = []
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        for got, failure in pool.map(measure, jobs):
            rows.extend(got)
            if failure is not None:
                failures.append(failure)
    return rows, failures


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def run_ablation(abl: Ablation, opts: RunOptions, progress: ProgressFn | None = None) -> AblationResult:
    """Run the union pipeline, measure every variant, write the tables and the HTML report."""
    from kinegait.ablate_report import write_outputs
    from kinegait.ablate_stats import compare_to_base, summarize_rows
    from kinegait.prune import record_nodes

    t0 = time.perf_counter()
    # before running: a run killed midway still leaves a record of what it wrote (for --prune)
    check_out_dir(Path(opts.out_dir))  # before the ledger is written into it
    record_nodes(Path(opts.out_dir), abl.name, (n for n in abl.union.order if n != abl.union.source))
    run = run_pipeline(abl.union, abl.trials, opts, progress)
    t1 = time.perf_counter()
    rows, failures = ([], []) if run.interrupted else collect_metrics(abl, run, opts)
    summary = summarize_rows(rows)
    comparisons = compare_to_base(rows, BASE_ID)
    t2 = time.perf_counter()
    result = AblationResult(abl.name, opts.out_dir, run, rows, summary, comparisons, failures, {}, t2 - t0,
                            {"run_s": t1 - t0, "metrics_s": t2 - t1})
    if not run.interrupted:
        result.files = write_outputs(abl, result)
        result.timings["report_s"] = time.perf_counter() - t2
        result.seconds = time.perf_counter() - t0
    return result


# ------------------------------------------------------------------------------ CLI
def register(app: typer.Typer) -> None:
    """Add ``kinegait ablate`` to the main typer app."""
    def ablate(
        spec: Annotated[Path, typer.Argument(help="ablation spec (YAML)")],
        trials: Annotated[list[str] | None, typer.Argument(help="trials (replace the spec's trials:)")] = None,
        plan: Annotated[bool, typer.Option("--plan", help="show shared / new tasks per variant; run nothing")] = False,
        out_dir: Annotated[Path | None, typer.Option("--out", help="output folder (default kinegait-ablate/NAME)")] = None,
        scheduler: Annotated[str, typer.Option(help="sync | threads | processes | local | tcp://HOST:PORT")] = "sync",
        workers: Annotated[int | None, typer.Option(help="worker threads/processes (local: LocalCluster workers)")] = None,
        chunk_frames: Annotated[int, typer.Option(help="frames per chunk of frame-wise stages")] = 256,
        force: Annotated[bool, typer.Option(help="recompute every node")] = False,
        print_union: Annotated[bool, typer.Option("--print", help="print the union pipeline")] = False,
        prune_: Annotated[bool, typer.Option(
            "--prune", help="list this ablation's variant products in the trial stores that its current levels no "
                            "longer produce (run nothing); with --yes remove them")] = False,
        yes: Annotated[bool, typer.Option("--yes", help="with --prune: remove them")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="print failures only: no progress, no summary")] = False,
        verbose: Annotated[bool, typer.Option(
            "--verbose", "-v", help="one line per (trial, node), cached ones too, with why it ran or was reused; "
                                    "with --plan: every (trial, node) a run would compute, and why")] = False,
    ) -> None:
        """Run an ablation study: variants of a pipeline over a cohort, sharing common nodes."""
        out = Console(width=None if os.isatty(1) else 160)
        err = Console(stderr=True, width=None if os.isatty(2) else 160)
        from kinegait.cli import check_run_options, exit_spec_errors

        try:
            abl = load_ablation(spec, trials or None)
        except SpecErrors as exc:
            exit_spec_errors(exc, spec)

        check_run_options(scheduler, chunk_frames, workers)
        odir = out_dir or Path("kinegait-ablate") / abl.name
        opts = RunOptions(out_dir=odir, force=force, scheduler=scheduler, workers=workers, chunk_frames=chunk_frames)
        if print_union:
            out.print(abl.union.to_yaml(), markup=False, highlight=False, end="")
            return
        from kinegait.cli import cohort_errors

        if yes and not prune_:
            err.print("--yes only goes with --prune", markup=False)
            raise typer.Exit(2)
        if prune_:
            from kinegait.prune import LEDGER_NAME, confirm_and_remove

            with cohort_errors():
                stale = stale_products(abl, opts)
            if not (odir / LEDGER_NAME).is_file() and not (odir / "ablation.json").is_file():
                err.print(f"no record of earlier runs of this ablation in {odir} (--out): nothing attributable to it; "
                          "'kinegait prune STORES --keep SPEC' removes any variant product no given spec produces",
                          markup=False, highlight=False)
            confirm_and_remove(stale, yes, out, f"ablation {abl.name}: variant products its current levels do not "
                                                "produce")
            return
        if plan:
            with cohort_errors():
                pl = plan_ablation(abl, opts)
            t = Table("variant", "factors", "shared nodes", "own nodes", "tasks shared", "tasks new", "to run",
                      title=f"ablation {abl.name}: {len(abl.variants)} variants x {pl['total']['trials']} trials "
                            f"({abl.design})")
            for r in pl["variants"]:
                t.add_row(r["variant"], r["label"], ", ".join(r["shared_nodes"]) or "-", ", ".join(r["new_nodes"]) or "-",
                          str(r["tasks_shared"]), str(r["tasks_new"]), str(r["to_run"]))
            out.print(t)
            tot = pl["total"]
            # the run's progress counts the source tasks too ([36/36] where this said 32 tasks)
            out.print(f"union pipeline: {tot['union_nodes']} nodes, {tot['union_tasks']} (trial, node) tasks "
                      f"({tot['to_run']} to run, {tot['union_tasks'] - tot['to_run']} cached), besides "
                      f"{tot['trials']} source task(s) ({tot['sources_to_import']} to import); "
                      f"without sharing: {tot['tasks_without_sharing']} tasks", markup=False)
            if abl.dropped:
                out.print(f"left out (dispatch): {', '.join(abl.dropped)}", markup=False)
            if verbose:  # why each task runs (the table only counts them)
                why = Table("trial", "node", "variants", "why it runs", title="tasks to run")
                using: dict[str, list[str]] = {}
                for v in abl.variants:
                    for u in dict.fromkeys(v.nodes.values()):
                        using.setdefault(u, []).append(v.id)
                for r in pl["rows"]:
                    if r["status"] != "cached":
                        why.add_row(r["trial"], r["node"], ", ".join(using.get(r["node"], [])) or "-", r["reason"])
                out.print(why if why.row_count else "tasks to run: none (every task is cached)")
            stale = stale_products(abl, opts)
            if stale:
                from kinegait.prune import fmt_bytes

                out.print(f"{len(stale)} variant product(s) of earlier levels in the trial stores "
                          f"({fmt_bytes(sum(p.bytes for p in stale))}): --prune lists them", markup=False)
            return
        from kinegait.progress import Progress

        with cohort_errors(), Progress(total=len(abl.trials) * len(abl.union.order), quiet=quiet, verbose=verbose,
                                        console=err) as prog:
            res = run_ablation(abl, opts, progress=prog.update)
        if res.run.interrupted:
            err.print("interrupted: finished products are kept; rerun to resume", markup=False)
            raise typer.Exit(130)
        if not quiet:
            t = Table("variant", "changes vs base", "metric", "n", "mean", "sd", "95 % CI", title=f"ablation {abl.name}")
            for s in res.summary:
                ci = "-" if s["ci_low"] is None else f"[{s['ci_low']:.4g}, {s['ci_high']:.4g}]"
                t.add_row(s["variant"], s.get("variant_label") or "", s["metric"], str(s["n"]), _g(s["mean"]),
                          _g(s["sd"]), ci)
            out.print(t)
            for name, f in res.files.items():
                out.print(f"{name}: {f}", markup=False, highlight=False)
        n_failed = len(res.run.failures) + len(res.failures)
        if n_failed:
            for fail in res.run.failures:
                err.print(f"  {fail['trial']} / {fail['node']}: {fail.get('error')}", markup=False, highlight=False,
                          soft_wrap=True)
            for fail in res.failures:
                err.print(f"  {fail['trial']} / variant {fail['variant']}: {fail['reason']}", markup=False,
                          highlight=False, soft_wrap=True)
            err.print(f"{n_failed} failure(s); see {res.run.report_path}", markup=False)
            raise typer.Exit(1)

    app.command("ablate")(ablate)


def _g(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


__all__ = ["Ablation", "AblationResult", "Factor", "MetricSpec", "Variant", "collect_metrics", "load_ablation",
           "load_metric_set", "metric_sets", "plan_ablation", "register", "run_ablation", "stale_products"]
