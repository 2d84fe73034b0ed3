"""Pipeline specs: YAML -> validated DAG of configured stages.

Validation is complete before anything runs and collects *every* problem (Kedro-style eager
validation), each with file, line and column, the key path, what was expected and a
did-you-mean. Format (``kinegait: 1``)::

    kinegait: 1
    name: paper
    extends: base.yaml            # optional, deep-merged; a stage set to null is removed
    stages:
      src:    {use: trial-store}
      detect: {use: kernel-cluster, with: {min_radius_px: 1.5}}
      ident:  {use: subject-model, inputs: {blobs: detect.blobs}}   # others auto-wired

Wiring: an input port that is not listed is connected to the one node whose output has the
required type; several candidates are an error (name one). Optional ports are auto-wired the
same way unless the node lists ``inputs:`` explicitly.
"""

from __future__ import annotations

import copy
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml
from pydantic import ValidationError

from kinegait.errors import not_utf8_text
from kinegait.registry import PluginError, Registry, registry
from kinegait.stage import Port, SourceStage, Stage, StageConfig
from kinegait.units import UNITS, unit_of_field

SPEC_VERSION = 1
TOP_KEYS = ("kinegait", "name", "description", "extends", "stages")
STAGE_KEYS = ("use", "with", "inputs", "description")

Path_ = tuple[Any, ...]


@dataclass(frozen=True)
class Loc:
    file: str
    line: int  # 1-based
    col: int  # 1-based

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}"


@dataclass
class SpecError:
    loc: Loc | None
    path: str
    message: str
    hint: str = ""

    def __str__(self) -> str:
        where = f"{self.loc}: " if self.loc else ""
        key = f"{self.path}: " if self.path else ""
        hint = f"; {self.hint}" if self.hint else ""
        return f"{where}{key}{self.message}{hint}"


class SpecErrors(Exception):
    """All problems found in a pipeline spec."""

    def __init__(self, errors: list[SpecError]) -> None:
        self.errors = errors
        super().__init__("\n".join(str(e) for e in errors))


def did_you_mean(word: str, choices: list[str] | tuple[str, ...]) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.6)
    if not close:
        # Same stem with another unit suffix (max_gap_ms -> max_gap_s).
        stem = str(word).rsplit("_", 1)[0]
        close = [c for c in choices if "_" in c and c.rsplit("_", 1)[0] == stem]
    return f"did you mean {close[0]!r}?" if close else ""


def _config_key_hint(reg: Registry, node: Any, use: Any, key: Any) -> str:
    """For a stage key that is its plugin's config key (``max_gap_s: 0.3`` beside ``use:``, or
    ``--set fill.max_gap_s=0.2``): where it belongs."""
    if not isinstance(use, str):
        return ""
    cls, _ = reg.try_get(use)
    if cls is not None and key in cls.Config.model_fields:
        return f"{key!r} is a config key of {use}: put it under 'with:' ({node}.with.{key})"
    return ""


def _misnamed_hint(reg: Registry, use: str) -> str:
    """For an unknown plugin that a third-party class calls itself under another entry-point name."""
    entry = reg.misnamed_as(use)
    if entry is None:
        return ""
    where = f" (from {entry.dist})" if entry.dist else ""
    return (f"the entry point {entry.name!r}{where} loads {entry.target}, whose name is {use!r}: give the entry "
            f"point and the class the same name")


def _choice_hint(got: Any, choices: tuple[Any, ...]) -> str:
    """A did-you-mean for a value outside a field's fixed choices: a choice written as a number
    ("gradient_version: 2" for '2') is to be quoted; case is ignored (PNG for 'png')."""
    names = [str(c) for c in choices]
    if not isinstance(got, str) and str(got) in names and any(isinstance(c, str) for c in choices):
        return f"quote it: '{got}' (the choices are text)"
    same_case = [c for c in names if c.lower() == str(got).lower()]
    return f"did you mean {same_case[0]!r}?" if same_case else did_you_mean(str(got), names)


def _fmt_path(path: Path_) -> str:
    return ".".join(str(p) for p in path)


# ------------------------------------------------------------------------------ YAML loading
class _Loader(yaml.SafeLoader):
    pass


def _scalar(n: yaml.Node) -> Any:
    """Construct a node's Python value with the safe constructor (tags resolved as usual)."""
    loader = _Loader("")
    try:
        return loader.construct_object(n, deep=True)
    finally:
        loader.dispose()


def compose_with_locations(text: str, filename: str) -> tuple[Any, dict[Path_, Loc], list[SpecError]]:
    """Parse YAML, returning the data, a map from key path to location, and duplicate-key errors."""
    errors: list[SpecError] = []
    try:
        node = yaml.compose(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        loc = Loc(filename, mark.line + 1, mark.column + 1) if mark else Loc(filename, 1, 1)
        raise SpecErrors([SpecError(loc, "", f"invalid YAML: {getattr(exc, 'problem', exc)}")]) from None
    locs: dict[Path_, Loc] = {}

    def build(n: yaml.Node | None, path: Path_) -> Any:
        if n is None:
            return None
        locs.setdefault(path, Loc(filename, n.start_mark.line + 1, n.start_mark.column + 1))
        if isinstance(n, yaml.MappingNode):
            out: dict[Any, Any] = {}
            for k, v in n.value:
                key = _scalar(k)
                kp = (*path, key)
                if key in out:
                    errors.append(SpecError(Loc(filename, k.start_mark.line + 1, k.start_mark.column + 1),
                                            _fmt_path(kp), "duplicate key (YAML keeps only the last one)"))
                locs[kp] = Loc(filename, k.start_mark.line + 1, k.start_mark.column + 1)
                out[key] = build(v, kp)
                locs[(*kp, "__value__")] = Loc(filename, v.start_mark.line + 1, v.start_mark.column + 1)
            return out
        if isinstance(n, yaml.SequenceNode):
            return [build(v, (*path, i)) for i, v in enumerate(n.value)]
        return _scalar(n)

    data = build(node, ())
    return data, locs, errors


def _deep_merge(base: Any, over: Any, base_locs: dict[Path_, Loc], over_locs: dict[Path_, Loc],
                path: Path_ = ()) -> tuple[Any, dict[Path_, Loc]]:
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        locs = {k: v for k, v in base_locs.items() if k[: len(path)] == path}
        for k, v in over.items():
            kp = (*path, k)
            if v is None and k in out and path == ("stages",):
                out.pop(k)  # `node: null` removes an inherited stage
                locs = {p: lv for p, lv in locs.items() if p[: len(kp)] != kp}
                continue
            if k in out:
                merged, sub = _deep_merge(out[k], v, {p: lv for p, lv in locs.items() if p[: len(kp)] == kp},
                                          over_locs, kp)
                out[k] = merged
                locs = {p: lv for p, lv in locs.items() if p[: len(kp)] != kp}
                locs.update(sub)
            else:
                out[k] = v
                locs.update({p: lv for p, lv in over_locs.items() if p[: len(kp)] == kp})
            if kp in over_locs:
                locs[kp] = over_locs[kp]
        return out, locs
    return copy.deepcopy(over), {p: lv for p, lv in over_locs.items() if p[: len(path)] == path}


def load_spec_dict(path: str | Path, _seen: tuple[Path, ...] = ()) -> tuple[dict[str, Any], dict[Path_, Loc], list[SpecError]]:
    """Read a spec file and its ``extends`` chain; return merged data, locations, early errors."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecErrors([SpecError(None, "", f"cannot read pipeline spec {p}: {exc.strerror}")]) from None
    except UnicodeDecodeError as exc:  # a binary file given as the spec: was a traceback
        raise SpecErrors([SpecError(None, "", f"cannot read pipeline spec {p}: {not_utf8_text(exc)}; expected a "
                                              "YAML spec")]) from None
    data, locs, errors = compose_with_locations(text, str(p))
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SpecErrors([SpecError(locs.get((), Loc(str(p), 1, 1)), "", "a pipeline spec must be a mapping")])
    ext = data.get("extends")
    if ext is not None:
        if not isinstance(ext, str):
            errors.append(SpecError(locs.get(("extends",)), "extends", "expected a file name (string)"))
        else:
            base_path = (p.parent / ext).resolve()
            if base_path in _seen or base_path == p.resolve():
                errors.append(SpecError(locs.get(("extends",)), "extends", f"circular extends of {ext}"))
            elif not base_path.is_file():
                errors.append(SpecError(locs.get(("extends",)), "extends", f"base spec {ext} not found",
                                        f"looked for {base_path}"))
            else:
                base, base_locs, base_errors = load_spec_dict(base_path, (*_seen, p.resolve()))
                errors.extend(base_errors)
                child = {k: v for k, v in data.items() if k != "extends"}
                merged, mlocs = _deep_merge(base, child, base_locs, locs)
                return merged, mlocs, errors
    return data, locs, errors


def apply_sets(data: dict[str, Any], locs: dict[Path_, Loc], sets: list[str]) -> list[SpecError]:
    """Apply ``--set node.with.key=value`` overrides (values parsed as YAML scalars)."""
    errors: list[SpecError] = []
    for i, item in enumerate(sets or []):
        loc = Loc("<command line>", 1, i + 1)
        key, eq, raw = item.partition("=")
        parts = key.strip().split(".")
        if not eq or len(parts) < 2 or not all(parts):
            errors.append(SpecError(loc, item, "expected --set NODE.with.KEY=VALUE (or NODE.use=PLUGIN)"))
            continue
        stages = data.setdefault("stages", {})
        if not isinstance(stages, dict) or parts[0] not in stages:
            names = list(stages) if isinstance(stages, dict) else []
            errors.append(SpecError(loc, key, f"no stage {parts[0]!r} to set", did_you_mean(parts[0], names)))
            continue
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        target = stages[parts[0]]
        path: Path_ = ("stages", parts[0])
        for part in parts[1:-1]:
            if not isinstance(target, dict):
                break
            if target.get(part) is None:  # 'with: null' (an inherited config dropped): a new mapping
                target[part] = {}
            target = target[part]
            path = (*path, part)
        if not isinstance(target, dict):
            errors.append(SpecError(loc, key, "cannot set a key inside a non-mapping"))
            continue
        target[parts[-1]] = value
        locs[(*path, parts[-1])] = loc
        locs[(*path, parts[-1], "__value__")] = loc
    return errors


# ------------------------------------------------------------------------------ resolved pipeline
@dataclass
class Node:
    id: str
    plugin: type[Stage]
    config: StageConfig
    inputs: dict[str, tuple[str, str]] = field(default_factory=dict)
    loc: Loc | None = None

    @property
    def stage(self) -> Stage:
        return self.plugin(self.config)

    def config_dict(self) -> dict[str, Any]:
        return self.config.model_dump(mode="json")


@dataclass
class Pipeline:
    name: str
    file: str
    nodes: dict[str, Node]
    order: list[str]
    source: str
    resolved: dict[str, Any]

    @property
    def source_plugin(self) -> type[SourceStage]:
        """The source node's plugin class (validation makes sure it is a source stage)."""
        cls = self.nodes[self.source].plugin
        if not issubclass(cls, SourceStage):
            raise TypeError(f"{self.file}: node {self.source!r} ({cls.name}) is not a source stage")
        return cls

    def downstream(self, node_id: str) -> set[str]:
        """``node_id`` and every node that depends on it."""
        out = {node_id}
        for nid in self.order:
            if any(src in out for src, _ in self.nodes[nid].inputs.values()):
                out.add(nid)
        return out

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.resolved, sort_keys=False)


def _type_name(t: type) -> str:
    return getattr(t, "type_name", t.__name__)


def type_label(annotation: Any) -> str:
    """A config field's type as people read it: ``int``, ``str | None``, ``'png' | 'svg'`` (a
    Literal's choices, not the word Literal)."""
    if get_origin(annotation) is Literal:
        return " | ".join(repr(a) for a in get_args(annotation))
    return getattr(annotation, "__name__", str(annotation)).replace("typing.", "")


def _expected_for(err: dict[str, Any], cfg: type[StageConfig], key: str | None) -> str:
    if key and key in cfg.model_fields:
        f = cfg.model_fields[key]
        if get_origin(f.annotation) is Literal:
            return ""  # pydantic's message lists the choices already
        ann = type_label(f.annotation)
        unit = unit_of_field(key)
        return f"expected {ann}" + (f" in {unit}" if unit else "")
    return ""


def _all_config_errors(cfg: type[StageConfig], raw: dict[str, Any], exc: ValidationError) -> list[dict[str, Any]]:
    """Every problem of a config, not only the first validator's: a "before" validator (unit
    strings) that fails stops pydantic before the keys are checked, so the config is validated
    again without the keys already found wrong until nothing new turns up."""
    errs: list[dict[str, Any]] = [dict(e) for e in exc.errors()]
    for _ in range(len(raw)):
        bad = {e["loc"][0] for e in errs if e["loc"]}
        rest = {k: v for k, v in raw.items() if k not in bad}
        if len(rest) == len(raw) or not rest:
            break
        try:
            cfg(**rest)
            break
        except ValidationError as again:
            new = [e for e in again.errors() if e["loc"] and e["loc"][0] not in bad]
            if not new:
                break
            errs += [dict(e) for e in new]
    return errs


def _validate_config(node_id: str, cls: type[Stage], raw: Any, locs: dict[Path_, Loc],
                     errors: list[SpecError], file: str = "") -> StageConfig | None:
    base: Path_ = ("stages", node_id, "with")
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        errors.append(SpecError(locs.get(base), _fmt_path(base), "expected a mapping of config keys"))
        return None
    try:
        return cls.Config(**raw)
    except ValidationError as exc:
        fields = list(cls.Config.model_fields)
        for e in _all_config_errors(cls.Config, raw, exc):
            loc = tuple(e["loc"])
            key = str(loc[0]) if loc else None
            path = (*base, *loc)
            where = locs.get(path) or locs.get(base) or locs.get(("stages", node_id))
            if e["type"] == "extra_forbidden":
                known = ", ".join(fields) if fields else "none"
                hint = did_you_mean(str(key), fields) or f"known keys: {known}"
                use_loc = locs.get(("stages", node_id, "use"))
                if where and use_loc and use_loc.file == file and where.file not in (file, "<command line>"):
                    # this spec swapped the plugin; the base's config for the old one is merged in
                    own = locs.get(("stages", node_id, "with"))
                    if own is not None and own.file == file:  # and this spec gives keys of its own
                        hint += (f"; the key is inherited from {where.file} and merged with this spec's 'with:'; "
                                 f"'with: null' beside 'use: {cls.name}' in {use_loc.file} drops the inherited "
                                 f"config (then give {cls.name}'s keys with --set {node_id}.with.KEY=VALUE)")
                    else:
                        hint += (f"; the key is inherited from {where.file}: 'with: null' beside 'use: {cls.name}' "
                                 f"in {use_loc.file} drops the inherited config")
                elif where and use_loc and use_loc.file == "<command line>" and where.file != "<command line>":
                    # --set NODE.use=... swapped the plugin; the spec's config is for the old one
                    hint += (f"; the key is {where.file}'s config for the plugin that --set {node_id}.use replaced: "
                             f"add --set {node_id}.with=null to drop it")
                errors.append(SpecError(where, _fmt_path(path), f"unknown config key for {cls.name}", hint))
            elif e["type"] == "missing":
                errors.append(SpecError(where, _fmt_path(path), f"required config key missing for {cls.name}"))
            else:
                vloc = locs.get((*path, "__value__")) or where
                got = e.get("input")
                msg = str(e["msg"]).removeprefix("Value error, ")
                exp = _expected_for(e, cls.Config, key)
                if "expected" in msg:
                    detail = msg
                else:
                    detail = f"{msg} ({exp}, got {got!r})" if exp else f"{msg} (got {got!r})"
                hint = ""
                if e["type"] == "literal_error" and key in cls.Config.model_fields:  # 'spher-centre'
                    hint = _choice_hint(got, get_args(cls.Config.model_fields[key].annotation))
                errors.append(SpecError(vloc, _fmt_path(path), detail, hint))
        return None


def validate(data: dict[str, Any], locs: dict[Path_, Loc], file: str,
             reg: Registry | None = None, errors: list[SpecError] | None = None) -> Pipeline:
    """Validate a merged spec dict; raise :class:`SpecErrors` with every problem found."""
    reg = reg or registry
    errors = list(errors or [])

    def at(*path: Any) -> Loc | None:
        return locs.get(tuple(path)) or locs.get(tuple(path[:-1])) or Loc(file, 1, 1)

    if "ablation" in data and "stages" not in data:  # eight "unknown top-level key" lines said nothing
        errors.append(SpecError(at("ablation"), "ablation", "this is an ablation spec, not a pipeline",
                                f"run it with 'kinegait ablate {file}' (--plan to check it without running)"))
        raise SpecErrors(errors)
    for key in data:
        if key not in TOP_KEYS:
            errors.append(SpecError(at(key), str(key), "unknown top-level key", did_you_mean(key, TOP_KEYS)))
    ver = data.get("kinegait")
    if ver is None:
        errors.append(SpecError(Loc(file, 1, 1), "kinegait", f"missing format version (add 'kinegait: {SPEC_VERSION}')"))
    elif ver != SPEC_VERSION:
        errors.append(SpecError(locs.get(("kinegait", "__value__"), at("kinegait")), "kinegait",
                                f"unsupported format version {ver!r}; expected {SPEC_VERSION}"))
    name = data.get("name")
    if not isinstance(name, str) or not name:
        errors.append(SpecError(at("name"), "name", "expected a non-empty pipeline name"))
    stages_raw = data.get("stages")
    if not isinstance(stages_raw, dict) or not stages_raw:
        errors.append(SpecError(at("stages"), "stages", "expected a mapping of node id -> {use, with, inputs}"))
        raise SpecErrors(errors)

    plugins: dict[str, type[Stage]] = {}
    configs: dict[str, StageConfig] = {}
    raw_inputs: dict[str, dict[str, Any]] = {}
    all_names = reg.names()
    for nid, body in stages_raw.items():
        npath = ("stages", nid)
        if not isinstance(nid, str) or not nid.replace("-", "_").replace("@", "_").replace("~", "_").isidentifier():
            errors.append(SpecError(at(*npath), _fmt_path(npath), "node ids must be identifiers (letters, digits, _ -)"))
        if not isinstance(body, dict):
            errors.append(SpecError(at(*npath), _fmt_path(npath), "expected a mapping with 'use'"))
            continue
        for k in body:
            if k not in STAGE_KEYS:
                errors.append(SpecError(at(*npath, k), _fmt_path((*npath, k)), "unknown stage key",
                                        did_you_mean(k, STAGE_KEYS) or _config_key_hint(reg, nid, body.get("use"), k)))
        use = body.get("use")
        if not isinstance(use, str):
            errors.append(SpecError(at(*npath), _fmt_path((*npath, "use")), "missing 'use: <plugin name>'"))
            continue
        uloc = locs.get((*npath, "use", "__value__"), at(*npath, "use"))
        try:
            cls = reg.get(use)
        except PluginError as exc:
            if use not in all_names:
                errors.append(SpecError(uloc, _fmt_path((*npath, "use")), f"unknown plugin {use!r}",
                                        did_you_mean(use, all_names) or _misnamed_hint(reg, use)
                                        or "see 'kinegait stages list'"))
            else:
                errors.append(SpecError(uloc, _fmt_path((*npath, "use")), str(exc)))
            continue
        plugins[nid] = cls
        cfg = _validate_config(nid, cls, body.get("with"), locs, errors, file)
        if cfg is not None:
            configs[nid] = cfg
        ins = body.get("inputs") or {}
        if not isinstance(ins, dict):
            errors.append(SpecError(at(*npath, "inputs"), _fmt_path((*npath, "inputs")),
                                    "expected a mapping port -> node.port"))
            ins = {}
        raw_inputs[nid] = ins

    # ---- wiring
    wiring: dict[str, dict[str, tuple[str, str]]] = {}
    node_ids = list(stages_raw)
    bad_wiring: set[str] = set()
    for nid, cls in plugins.items():
        wiring[nid] = {}
        ins = raw_inputs[nid]
        ipath = ("stages", nid, "inputs")
        for port, ref in ins.items():
            ppath = (*ipath, port)
            if port not in cls.inputs:
                errors.append(SpecError(at(*ppath), _fmt_path(ppath), f"{cls.name} has no input port {port!r}",
                                        did_you_mean(port, list(cls.inputs)) or
                                        f"its inputs: {', '.join(cls.inputs) or 'none'}"))
                continue
            vloc = locs.get((*ppath, "__value__"), at(*ppath))
            if not isinstance(ref, str) or "." not in ref:
                errors.append(SpecError(vloc, _fmt_path(ppath), f"expected NODE.PORT, got {ref!r}"))
                continue
            src, _, sport = ref.partition(".")
            if src not in stages_raw:
                errors.append(SpecError(vloc, _fmt_path(ppath), f"no node {src!r}", did_you_mean(src, node_ids)))
                continue
            if src not in plugins:
                continue  # its own error is reported already
            if sport not in plugins[src].outputs:
                outs = list(plugins[src].outputs)
                errors.append(SpecError(vloc, _fmt_path(ppath), f"node {src!r} ({plugins[src].name}) has no output {sport!r}",
                                        did_you_mean(sport, outs) or f"its outputs: {', '.join(outs)}"))
                continue
            want, have = cls.inputs[port].type, plugins[src].outputs[sport].type
            if not issubclass(have, want):
                errors.append(SpecError(vloc, _fmt_path(ppath),
                                        f"type mismatch: {src}.{sport} is {_type_name(have)}, "
                                        f"{cls.name}.{port} expects {_type_name(want)}"))
                continue
            if src == nid:
                errors.append(SpecError(vloc, _fmt_path(ppath), "a node cannot consume its own output"))
                continue
            wiring[nid][port] = (src, sport)
        for port, pdef in cls.inputs.items():
            if port in wiring[nid] or port in ins:
                if port in ins and port not in wiring[nid]:
                    bad_wiring.add(nid)
                continue
            if pdef.optional and "inputs" in stages_raw[nid]:
                continue  # an explicit inputs mapping leaves unlisted optional ports unconnected
            cands = [(o, op) for o, ocls in plugins.items() if o != nid
                     for op, odef in ocls.outputs.items() if issubclass(odef.type, pdef.type)]
            if len(cands) == 1:
                wiring[nid][port] = cands[0]
            elif not cands and not pdef.optional:
                bad_wiring.add(nid)
                errors.append(SpecError(at("stages", nid), _fmt_path(("stages", nid, "inputs", port)),
                                        f"missing input {port!r} ({_type_name(pdef.type)}): no node provides it"))
            elif len(cands) > 1:
                bad_wiring.add(nid)
                listed = ", ".join(f"{a}.{b}" for a, b in cands)
                errors.append(SpecError(at("stages", nid), _fmt_path(("stages", nid, "inputs", port)),
                                        f"ambiguous input {port!r} ({_type_name(pdef.type)}): provided by {listed}",
                                        f"add 'inputs: {{{port}: {cands[0][0]}.{cands[0][1]}}}'"))

    # ---- graph checks
    sources = [n for n, c in plugins.items() if issubclass(c, SourceStage)]
    if not sources and plugins:
        errors.append(SpecError(at("stages"), "stages", "the pipeline has no source stage",
                                "add e.g. 'source: {use: trial-store}'"))
    elif len(sources) > 1:
        errors.append(SpecError(at("stages", sources[1]), _fmt_path(("stages", sources[1])),
                                f"more than one source ({', '.join(sources)}); a pipeline reads one trial input"))
    for s in sources:
        if raw_inputs.get(s):
            errors.append(SpecError(at("stages", s, "inputs"), _fmt_path(("stages", s, "inputs")),
                                    "a source takes no inputs"))
    order, cycle = _toposort({n: [src for src, _ in w.values()] for n, w in wiring.items()})
    if cycle:
        errors.append(SpecError(at("stages", cycle[0]), _fmt_path(("stages", cycle[0])),
                                "cycle: " + " -> ".join([*cycle, cycle[0]])))
    if sources and not cycle:
        reach = {sources[0]}
        for n in order:
            if any(src in reach for src, _ in wiring[n].values()):
                reach.add(n)
        for n in plugins:
            if n not in reach and n not in bad_wiring and not _upstream_of(n, bad_wiring, wiring):
                errors.append(SpecError(at("stages", n), _fmt_path(("stages", n)),
                                        f"node {n!r} is not reachable from the source {sources[0]!r}"))
    if errors:
        raise SpecErrors(errors)

    nodes = {n: Node(n, plugins[n], configs[n], wiring[n], at("stages", n)) for n in order}
    resolved = {
        "kinegait": SPEC_VERSION,
        "name": name,
        **({"description": data["description"]} if "description" in data else {}),
        "stages": {
            n: {"use": nodes[n].plugin.name, "with": nodes[n].config_dict(),
                **({"inputs": {p: f"{a}.{b}" for p, (a, b) in nodes[n].inputs.items()}} if nodes[n].inputs else {})}
            for n in order
        },
    }
    return Pipeline(str(name), file, nodes, order, sources[0], resolved)


def _upstream_of(n: str, bad: set[str], wiring: dict[str, dict[str, tuple[str, str]]]) -> bool:
    """True when ``n`` depends (transitively) on a node whose wiring is already reported broken."""
    seen: set[str] = set()
    stack = [s for s, _ in wiring.get(n, {}).values()]
    while stack:
        m = stack.pop()
        if m in bad:
            return True
        if m not in seen:
            seen.add(m)
            stack.extend(s for s, _ in wiring.get(m, {}).values())
    return False


def _toposort(deps: dict[str, list[str]]) -> tuple[list[str], list[str]]:
    """Kahn's order (stable by declaration), or a cycle when there is one."""
    order: list[str] = []
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(n: str, stack: list[str]) -> None:
        nonlocal cycle
        if cycle:
            return
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cycle = stack[stack.index(n):-1]  # the stack ends with n again
            return
        state[n] = 1
        for d in deps.get(n, []):
            if d in deps:
                visit(d, [*stack, d])
        state[n] = 2
        order.append(n)

    for n in deps:
        visit(n, [n])
    return order, cycle


def load_pipeline(path: str | Path, sets: list[str] | None = None, reg: Registry | None = None) -> Pipeline:
    """Load, merge, override and validate a pipeline spec file."""
    data, locs, errors = load_spec_dict(path)
    errors += apply_sets(data, locs, sets or [])
    return validate(data, locs, str(path), reg, errors)


def pipeline_from_dict(data: dict[str, Any], reg: Registry | None = None, file: str = "<dict>") -> Pipeline:
    text = yaml.safe_dump(data, sort_keys=False)
    d, locs, errors = compose_with_locations(text, file)
    return validate(d, locs, file, reg, errors)


__all__ = ["UNITS", "Loc", "Node", "Pipeline", "Port", "SpecError", "SpecErrors", "load_pipeline", "validate"]
