"""JSON Schemas and the store layout document, generated from the pydantic models.

``kinegait schema export`` writes them to ``data_schema/``; a test regenerates them and fails
when the committed files differ. Only plugins of the ``kinegait`` distribution itself are
included, so the files do not depend on what else is installed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from kinegait.artifacts import Artifact, artifact_types
from kinegait.gait_report import GaitReport
from kinegait.registry import Registry, registry
from kinegait.spec import SPEC_VERSION, STAGE_KEYS
from kinegait.store import FRAME_CHUNK, FRAME_CODEC
from kinegait.trial import STORE_VERSION, TrialInfo
from kinegait.units import UNITS, unit_of_field

SCHEMA_BASE = "https://kinegait.org/schema/"


class Provenance(BaseModel):
    """Attributes ``provenance`` of ``products/<node>/zarr.json``, written last."""

    model_config = ConfigDict(extra="allow")
    complete: bool = Field(description="True once the product is fully written")
    plugin: str
    version: str = Field(description="plugin version")
    dist: str = Field("", description="distribution that provides the plugin")
    config: dict[str, Any] = Field(description="the plugin's resolved config")
    config_hash: str
    key: str = Field(description="cache key: hash(plugin, version, config, input keys)")
    input_keys: dict[str, str] = Field(description="per input port, the key of the product read; \"@trial\": the hash of the trial facts (TrialInfo without source)")
    facts_keys: dict[str, str] = Field(default_factory=dict, description="short hash of each trial fact (dict facts per key, e.g. \"subject_model.height_m\"), to name the facts that changed")
    inputs: dict[str, dict[str, str]] = Field(description="per input port: {node, port}")
    kinegait_version: str
    trial_id: str
    started: str
    finished: str
    seconds: float
    host: str
    run_id: str
    reason: str | None = Field(None, description="why the node ran (missing, config changed ...)")


def _quantity_pattern(unit: str, signed: bool = True) -> str:
    """A JSON Schema pattern for the quantity strings a ``_<unit>`` field accepts ("300 ms" for a
    ``_s`` field): a number and any unit of the same dimension, case-insensitive as the config is;
    without ``signed`` no minus sign (a field that must not be negative refuses "-5 ms")."""
    dim = UNITS[unit][0]
    names = sorted((u for u, (d, _) in UNITS.items() if d == dim), key=len, reverse=True)
    alts = "|".join("".join(f"[{c.lower()}{c.upper()}]" if c.isalpha() else c for c in u) for u in names)
    sign = "[-+]?" if signed else "[+]?"
    return rf"^\s*{sign}(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*({alts})\s*$"


def _accept_quantities(config_schema: dict[str, Any]) -> None:
    """Let each numeric field with a unit suffix take a quantity string too, as StageConfig does
    (``max_gap_s: 300 ms``): the editor schema refused what the specs and README write."""
    for name, prop in config_schema.get("properties", {}).items():
        unit = unit_of_field(name)
        members = prop.get("anyOf", [prop])
        if unit is None or not any(m.get("type") in ("number", "integer") for m in members):
            continue
        keep = {k: prop.pop(k) for k in ("default", "description", "title") if k in prop}
        number = [m for m in members if m is not prop] or [dict(prop)]
        # unsigned only where every numeric branch refuses negatives (a union may allow them)
        signed = not all(any(m.get(k, -1) >= 0 for k in ("minimum", "exclusiveMinimum"))
                         for m in number if m.get("type") in ("number", "integer"))
        prop.clear()
        prop.update(keep, anyOf=[*number, {"type": "string", "pattern": _quantity_pattern(unit, signed)}])


def builtin_plugins(reg: Registry | None = None) -> list[str]:
    reg = reg or registry
    return [n for n in reg.names() if reg.dist_of(n) == "kinegait"]


def pipeline_schema(reg: Registry | None = None) -> dict[str, Any]:
    reg = reg or registry
    defs: dict[str, Any] = {}
    conditions: list[dict[str, Any]] = []
    names = builtin_plugins(reg)
    for name in names:
        cls = reg.get(name)
        prefix = "".join(c if c.isalnum() else "_" for c in name) + "__"
        sch = cls.Config.model_json_schema(ref_template="#/$defs/" + prefix + "{model}")
        for k, v in sch.pop("$defs", {}).items():
            defs[prefix + k] = v
        _accept_quantities(sch)
        sch["title"] = f"{name} config"
        sch["description"] = cls.summary()
        defs[prefix + "config"] = sch
        ports = sorted(cls.inputs)
        conditions.append({
            "if": {"properties": {"use": {"const": name}}, "required": ["use"]},
            "then": {"properties": {
                "with": {"$ref": f"#/$defs/{prefix}config"},
                "inputs": {"type": "object", "propertyNames": {"enum": ports} if ports else {"not": {}},
                           "additionalProperties": {"type": "string", "pattern": r"^[^.]+\.[^.]+$"}},
            }},
        })
    stage: dict[str, Any] = {
        "type": "object",
        "additionalProperties": False,
        "required": ["use"],
        "properties": {
            "use": {"type": "string", "description": "plugin name (kinegait stages list)",
                    "anyOf": [{"enum": names}, {"type": "string"}]},
            "with": {"type": "object", "description": "the plugin's config"},
            "inputs": {"type": "object", "description": "port: NODE.PORT",
                       "additionalProperties": {"type": "string"}},
            "description": {"type": "string"},
        },
        "allOf": conditions,
    }
    assert set(stage["properties"]) == set(STAGE_KEYS)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": SCHEMA_BASE + "pipeline.schema.json",
        "title": "kinegait pipeline spec",
        "type": "object",
        "additionalProperties": False,
        "required": ["kinegait", "name", "stages"],
        "properties": {
            "kinegait": {"const": SPEC_VERSION, "description": "spec format version"},
            "name": {"type": "string", "minLength": 1},
            "description": {"type": "string"},
            "extends": {"type": "string", "description": "base spec file, deep-merged"},
            "stages": {"type": "object", "minProperties": 1, "additionalProperties": {"$ref": "#/$defs/stage"}},
        },
        "$defs": {"stage": stage, **defs},
    }


def _model_schema(model: type[BaseModel], name: str) -> dict[str, Any]:
    sch = model.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_BASE + name, **sch}


def artifact_schema(cls: type[Artifact]) -> dict[str, Any]:
    arrays = {n: {"dtype": s.dtype, "dims": list(s.dims), "unit": s.unit,
                  "description": cls.model_fields[n].description or ""} for n, s in cls.array_specs().items()}
    attrs = cls.model_json_schema(mode="serialization")
    props = {k: v for k, v in attrs.get("properties", {}).items() if k not in arrays}
    return {"type_name": cls.type_name, "description": (cls.__doc__ or "").strip().splitlines()[0],
            "arrays": arrays, "fields": {"type": "object", "properties": props, "$defs": attrs.get("$defs", {})}}


def store_layout_md() -> str:
    lines = [
        "# Trial store layout (generated by `kinegait schema export`; do not edit)",
        "",
        f"Store format `kinegait-trial`, version {STORE_VERSION}. One trial = one zarr v3 group (a directory).",
        "",
        "| path | what |",
        "|---|---|",
        "| `zarr.json` attributes `kinegait` | trial facts, `trial.schema.json` (intrinsics, frame rate, mirrored, ids, scene, subject model, manifest, source) |",
        f"| `frames/ir` | T x 424 x 512 uint16, active IR counts; chunks of {FRAME_CHUNK} frames, Blosc {FRAME_CODEC} |",
        "| `frames/depth` | T x 424 x 512 uint16, depth in mm, 0 = invalid; same chunks and codec |",
        "| `frames/timestamp_us` | T int64, device clock, microseconds |",
        "| `frames/zarr.json` attributes | `content_key` (hash of the frame data), `n_frames` |",
        "| `truth/...` | simulated ground truth (simulator only): `marker_position_m` (frame x marker x 3, camera frame, m), "
        "`marker_px` (frame x marker x 2), `visibility` (frame x marker int8: 0 visible, 1 occluded, 2 outside view, "
        "3 missing in the capture), `visible_fraction`, `knee_angle_deg` (frame x 2, L R), `time_s`, `distractor_px`, "
        "`distractor_position_m`; attributes `labels`, `events`, `steps`, `strides`, `marker_diameter_m`, "
        "`motion_source`, `walking_direction`, `subject_model` |",
        "| `recording/...` | what a recording reader learned: `frame_number` (device sequence), optional "
        "`host_time_us`; attributes format, dropped frame ranges, capture statistics |",
        "| `mocap/...` | marker trajectories imported from motion capture (mocap source only) |",
        "| `products/<node>/` | one group per pipeline node; attribute `provenance` (`provenance.schema.json`) is written last |",
        "| `products/<node>/<port>/` | one artifact: attributes `artifact` (type name) and `fields`; one zarr array per array field |",
        "",
        "Crash safety: stores and products are written under `../.kinegait-tmp/` and moved into place when",
        "complete; a product without `provenance.complete == true` is never read as complete.",
        "",
        "Coordinate frames: pixel (u, v) = (column, row); camera = metres, X right, Y down, Z forward.",
        "",
        "## Artifact types",
    ]
    for name, cls in sorted(artifact_types().items()):
        sch = artifact_schema(cls)
        lines += ["", f"### `{name}` ({cls.__name__})", "", sch["description"], "", "| array | dtype | dims | unit | meaning |",
                  "|---|---|---|---|---|"]
        for a, s in sch["arrays"].items():
            lines.append(f"| `{a}` | {s['dtype']} | {' x '.join(s['dims'])} | {s['unit']} | {s['description']} |")
        fields = [k for k in sch["fields"]["properties"]]
        if fields:
            lines += ["", "Fields (in `fields`): " + ", ".join(f"`{f}`" for f in fields)]
    return "\n".join(lines) + "\n"


def export_all(out_dir: Path, reg: Registry | None = None) -> list[Path]:
    """Write every schema file; return the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {
        "pipeline.schema.json": json.dumps(pipeline_schema(reg), indent=2, sort_keys=False),
        "trial.schema.json": json.dumps(_model_schema(TrialInfo, "trial.schema.json"), indent=2),
        "provenance.schema.json": json.dumps(_model_schema(Provenance, "provenance.schema.json"), indent=2),
        "gait_report.schema.json": json.dumps(_model_schema(GaitReport, "gait_report.schema.json"), indent=2),
        "artifacts.schema.json": json.dumps({n: artifact_schema(c) for n, c in sorted(artifact_types().items())},
                                            indent=2),
        "trial_store.md": store_layout_md(),
    }
    written = []
    for name, text in files.items():
        p = out_dir / name
        p.write_text(text if text.endswith("\n") else text + "\n")
        written.append(p)
    return written
