"""Measured subject dimensions: named fields, the paper's symbols, YAML files and static trials.

The identify stage (:mod:`kinegait.stages.identify.subject_model`) reads a trial's measured
dimensions from ``TrialInfo.subject_model`` (a dict, metres) and estimates whatever is missing
from the walking trial itself. This module gives those dimensions published names
(:class:`SubjectDimensions`), reads them from YAML (:func:`load_subject_file`) and measures them
on a static standing trial (:func:`measure_static`).

The paper names the dimensions H0, H7, W4 to W8, D0, D1, D2 and W but our sources do not define
H_k and W_k. **Our documented reading** (levels numbered top to bottom, as the markers):

=======  ===========================  =====================================================
symbol   field                        meaning (metres)
=======  ===========================  =====================================================
H0       ``height_m``                 stature: floor to the top of the head, standing
H1       ``shoulder_height_m``        shoulder (acromion) marker above the floor, standing
H2       ``hip_height_m``             hip (greater trochanter) marker above the floor
H3       ``femur_height_m``           femur (thigh wand) marker above the floor
H4       ``knee_height_m``            knee (lateral epicondyle) marker above the floor
H5       ``ankle_height_m``           ankle (lateral malleolus) marker above the floor
H6       ``heel_height_m``            heel marker above the floor
H7       ``toe_height_m``             toe (metatarsal head) marker above the floor
W4       ``knee_separation_m``        left-right (frontal-plane) distance of the knee markers
W5       ``ankle_separation_m``       left-right distance of the ankle markers
W6       ``heel_separation_m``        left-right distance of the heel markers
W7       ``toe_separation_m``         left-right distance of the toe markers
W8       ``heel_toe_m``               foot length: heel marker to toe marker, sagittal plane
D0       ``D0``                       shoulder-hip marker distance, sagittal plane
D1       ``D1``                       hip-femur marker distance, sagittal plane
D2       ``D2``                       femur-knee marker distance, sagittal plane
W        ``depth_window_m``           width W of the depth window T0 = T1 - W (hip, femur)
=======  ===========================  =====================================================

Canonical names are the keys the identify stage already reads (``height_m``,
``shoulder_height_m``, ``hip_height_m``, ``ankle_height_m``, ``D0``-``D2``, ``*_offset_m``);
:meth:`SubjectDimensions.to_subject_model` gives the dict to store in ``TrialInfo.subject_model``.
W8 is ``heel_toe_m``, not ``foot_length_m``: the simulator's ``subject_model`` uses that name for
the anatomical foot length (longer than the heel-to-toe marker distance).
"""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError, field_validator

from kinegait.errors import not_utf8_text
from kinegait.spec import did_you_mean

__all__ = [
    "MAX_DIMENSION_M",
    "SYMBOLS",
    "SubjectDimensions",
    "SubjectFileError",
    "load_subject_file",
    "subject_yaml",
]

#: Largest accepted dimension: nobody is taller than this, m.
MAX_DIMENSION_M = 2.5

#: Paper symbol of each field (the fields without a symbol are ours).
SYMBOLS: dict[str, str] = {
    "height_m": "H0", "shoulder_height_m": "H1", "hip_height_m": "H2", "femur_height_m": "H3",
    "knee_height_m": "H4", "ankle_height_m": "H5", "heel_height_m": "H6", "toe_height_m": "H7",
    "knee_separation_m": "W4", "ankle_separation_m": "W5", "heel_separation_m": "W6", "toe_separation_m": "W7",
    "heel_toe_m": "W8", "D0": "D0", "D1": "D1", "D2": "D2", "depth_window_m": "W",
}


def _dim(symbol: str | None, description: str, *extra_aliases: str) -> Any:
    aliases = [a for a in (symbol, *extra_aliases) if a]
    return Field(None, description=f"{symbol + ': ' if symbol else ''}{description}, m",
                 validation_alias=AliasChoices(*aliases) if aliases else None)


class SubjectDimensions(BaseModel):
    """A subject's measured dimensions (metres; None = not measured, identify estimates it).

    Field names are canonical; the paper's symbols (``H2``, ``D0``, ``W``...) are accepted as
    aliases. Values must be finite, >= 0 and at most :data:`MAX_DIMENSION_M`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    height_m: float | None = _dim("H0", "stature, floor to the top of the head, standing", "stature_m")
    shoulder_height_m: float | None = _dim("H1", "shoulder (acromion) marker height above the floor, standing")
    hip_height_m: float | None = _dim("H2", "hip (greater trochanter) marker height above the floor, standing")
    femur_height_m: float | None = _dim("H3", "femur (thigh) marker height above the floor, standing")
    knee_height_m: float | None = _dim("H4", "knee (lateral epicondyle) marker height above the floor, standing")
    ankle_height_m: float | None = _dim("H5", "ankle (lateral malleolus) marker height above the floor, standing")
    heel_height_m: float | None = _dim("H6", "heel marker height above the floor, standing")
    toe_height_m: float | None = _dim("H7", "toe (metatarsal head) marker height above the floor, standing")
    knee_separation_m: float | None = _dim("W4", "left-right (frontal-plane) separation of the knee markers")
    ankle_separation_m: float | None = _dim("W5", "left-right separation of the ankle markers")
    heel_separation_m: float | None = _dim("W6", "left-right separation of the heel markers")
    toe_separation_m: float | None = _dim("W7", "left-right separation of the toe markers")
    heel_toe_m: float | None = _dim("W8", "foot length: heel marker to toe marker in the sagittal plane")
    D0: float | None = _dim(None, "D0: shoulder-hip marker distance in the sagittal plane", "shoulder_hip_m")
    D1: float | None = _dim(None, "D1: hip-femur marker distance in the sagittal plane", "hip_femur_m")
    D2: float | None = _dim(None, "D2: femur-knee marker distance in the sagittal plane", "femur_knee_m")
    depth_window_m: float | None = _dim("W", "width W of the far-window depth rule T0 = T1 - W (hip, femur)")
    shoulder_separation_m: float | None = _dim(None, "left-right separation of the shoulder (acromion) markers (the "
                                                  "far shoulder's depth plane in identify)")
    heel_offset_m: float | None = _dim(None, "frontal model: heel marker depth behind the surface seen around it")
    shoulder_offset_m: float | None = _dim(None, "frontal model: shoulder marker depth behind the surface around it")

    @field_validator("*")
    @classmethod
    def _plausible(cls, v: float | None) -> float | None:
        if v is None:
            return v
        if not np.isfinite(v):
            raise ValueError("must be a finite length in metres")
        if v < 0:
            raise ValueError(f"{v} m is negative")
        if v > MAX_DIMENSION_M:
            raise ValueError(f"{v} m is absurd (> {MAX_DIMENSION_M} m; millimetres given for metres?)")
        return float(v)

    def to_subject_model(self) -> dict[str, float]:
        """The measured values keyed as ``TrialInfo.subject_model`` (canonical names, None left out)."""
        return {k: v for k, v in self.model_dump().items() if v is not None}

    @classmethod
    def from_subject_model(cls, model: dict[str, Any]) -> SubjectDimensions:
        """The known dimensions of a ``TrialInfo.subject_model`` dict (other keys are ignored)."""
        return cls(**{k: v for k, v in model.items() if k in cls.model_fields and isinstance(v, int | float)})

    @classmethod
    def accepted_names(cls) -> list[str]:
        """Canonical names and aliases a YAML file may use."""
        names = list(cls.model_fields)
        for f in cls.model_fields.values():
            if isinstance(f.validation_alias, AliasChoices):
                names += [a for a in f.validation_alias.choices if isinstance(a, str)]
        return list(dict.fromkeys(names))


class SubjectFileError(ValueError):
    """A subject YAML file that cannot be used; the message names the file, line and key."""


def _canonical(name: str) -> str | None:
    if name in SubjectDimensions.model_fields:
        return name
    for field, info in SubjectDimensions.model_fields.items():
        if isinstance(info.validation_alias, AliasChoices) and name in info.validation_alias.choices:
            return field
    return None


def load_subject_file(path: str | Path) -> SubjectDimensions:
    """Read a subject YAML file: a mapping of dimension names (or paper symbols) to metres.

    The dimensions may sit at the top level or under a ``subject_model:`` key (other top-level
    keys, e.g. ``subject_id``, are then allowed). Errors name ``file:line``, the key and, for an
    unknown key, the closest accepted name.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SubjectFileError(f"{p}: cannot read subject file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:  # a trial or capture file given by mistake: was a traceback
        raise SubjectFileError(f"{p}: cannot read subject file: {not_utf8_text(exc)}; expected YAML of dimensions "
                               "in metres") from None
    if not text.strip():
        # an interrupted copy or save: `subject apply --replace` cleared the trials' subject models with it
        raise SubjectFileError(f"{p}: the file is empty (expected YAML of dimensions in metres; a file of only "
                               "'{}' gives none on purpose)")
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{p}:{mark.line + 1}" if mark else str(p)
        raise SubjectFileError(f"{where}: invalid YAML: {getattr(exc, 'problem', exc)}") from None
    if root is None:
        return SubjectDimensions()
    if not isinstance(root, yaml.MappingNode):
        raise SubjectFileError(f"{p}:{root.start_mark.line + 1}: a subject file must be a mapping of dimension "
                               "names to metres")
    node = root
    for k, v in root.value:
        if k.value == "subject_model":
            if not isinstance(v, yaml.MappingNode):
                raise SubjectFileError(f"{p}:{v.start_mark.line + 1}: subject_model: expected a mapping")
            node = v
    problems: list[str] = []
    values: dict[str, float] = {}
    lines: dict[str, int] = {}
    accepted = SubjectDimensions.accepted_names()
    for k, v in node.value:
        line = k.start_mark.line + 1
        key = k.value
        if node is root and key == "subject_model":
            continue
        field = _canonical(key)
        if field is None:
            if node is not root or key not in ("subject_id", "trial_id", "source", "measured_from"):
                hint = did_you_mean(key, accepted)
                problems.append(f"{p}:{line}: {key}: unknown dimension" + (f"; {hint}" if hint else ""))
            continue
        if field in values:
            problems.append(f"{p}:{line}: {key}: {field} given twice (also line {lines[field]})")
            continue
        lines[field] = v.start_mark.line + 1
        raw = yaml.safe_load(yaml.serialize(v)) if isinstance(v, yaml.ScalarNode) else None
        if raw is None and isinstance(v, yaml.ScalarNode) and v.value in ("", "~", "null", "None"):
            continue  # explicitly not measured
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            problems.append(f"{p}:{lines[field]}: {key}: expected a number of metres, got {v.value!r}")
            continue
        try:
            SubjectDimensions(**{field: raw})
        except ValidationError as exc:
            msg = exc.errors()[0]["msg"].removeprefix("Value error, ")
            problems.append(f"{p}:{lines[field]}: {key}: {msg}")
            continue
        values[field] = float(raw)
    problems += [f"{p}:{lines[f]}: {f}: {msg}" for f, msg in implausible(values, lines)]
    if problems:
        raise SubjectFileError("\n".join(problems))
    return SubjectDimensions(**values)


#: Standing marker heights from the top down: each given one must lie below the ones above it.
HEIGHT_ORDER = ("height_m", "shoulder_height_m", "hip_height_m", "femur_height_m", "knee_height_m",
                "ankle_height_m")
#: Plausible adult stature, m (a value outside is a unit or typing slip, not a patient).
STATURE_RANGE_M = (0.9, 2.5)
#: Largest plausible left-right marker separation and foot length, m.
MAX_SEPARATION_M = 0.6
FOOT_LENGTH_RANGE_M = (0.05, 0.4)


def implausible(values: dict[str, float], lines: dict[str, int] | None = None) -> list[tuple[str, str]]:
    """(field, why) for given dimensions that cannot belong to one standing adult: a stature out of
    :data:`STATURE_RANGE_M`, a marker height not below the marker above it (:data:`HEIGHT_ORDER`;
    heel and toe below the knee), a separation over :data:`MAX_SEPARATION_M`, a foot length out of
    :data:`FOOT_LENGTH_RANGE_M`. Only given values are compared; ``lines`` (field -> line) names the
    other value's line."""
    def at(f: str) -> str:
        return f" (line {lines[f]})" if lines and f in lines else ""

    out: list[tuple[str, str]] = []
    h = values.get("height_m")
    if h is not None and not STATURE_RANGE_M[0] <= h <= STATURE_RANGE_M[1]:
        out.append(("height_m", f"{h} m is not an adult's stature ({STATURE_RANGE_M[0]}-{STATURE_RANGE_M[1]} m)"))
    chain = [(f, values[f]) for f in HEIGHT_ORDER if f in values]
    for (upper, hu), (lower, hl) in itertools.pairwise(chain):
        if hl >= hu:
            out.append((lower, f"{hl} m is not below {upper} {hu} m{at(upper)}: standing marker heights "
                               "decrease from the head to the ankle"))
    for f in ("heel_height_m", "toe_height_m"):
        if f in values and "knee_height_m" in values and values[f] >= values["knee_height_m"]:
            out.append((f, f"{values[f]} m is not below knee_height_m {values['knee_height_m']} m{at('knee_height_m')}"))
    for f in ("knee_separation_m", "ankle_separation_m", "heel_separation_m", "toe_separation_m"):
        if values.get(f, 0.0) > MAX_SEPARATION_M:
            out.append((f, f"{values[f]} m is wider than a standing person ({MAX_SEPARATION_M} m at most)"))
    w8 = values.get("heel_toe_m")
    if w8 is not None and not FOOT_LENGTH_RANGE_M[0] <= w8 <= FOOT_LENGTH_RANGE_M[1]:
        out.append(("heel_toe_m", f"{w8} m is not a heel-to-toe marker distance "
                                  f"({FOOT_LENGTH_RANGE_M[0]}-{FOOT_LENGTH_RANGE_M[1]} m)"))
    return out


def subject_yaml(dims: SubjectDimensions, header: str = "", extra: dict[str, Any] | None = None) -> str:
    """A commented YAML text of ``dims`` (canonical names; the paper symbol and meaning as comments)."""
    out = [f"# {line}" if line else "#" for line in header.splitlines()]
    for k, v in (extra or {}).items():
        out.append(f"{k}: {yaml.safe_dump(v, default_flow_style=True).strip().removesuffix('...').strip()}")
    for name, info in SubjectDimensions.model_fields.items():
        v = getattr(dims, name)
        desc = (info.description or "").removeprefix(f"{SYMBOLS.get(name, '')}: ")
        sym = SYMBOLS.get(name)
        comment = f"  # {sym + ': ' if sym else ''}{desc}"
        if v is None:
            out.append(f"# {name}:{comment}  (not measured)")
        else:
            out.append(f"{name}: {v:.4f}{comment}")
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------------
# static standing trial

#: Config values switched for a standing subject where a stage has the field: the markers of a
#: standing subject stay on their pixels, which the walking defaults take for scene reflectors.
STATIC_OVERRIDES: dict[str, Any] = {"static_reflectors": False, "static_max_s": 1e6, "lane_from_motion": False}

#: Smallest credible left-right marker separation (feet together, shoes on), m.
MIN_SEPARATION_M = 0.08

#: Largest height difference of a left and a right marker of one level, standing, m.
LEVEL_TOL_M = 0.02

#: Half size of the box around the body's median position (along the walk and laterally) where
#: a labelled marker of a standing subject can be, m.
BODY_BOX_M = 0.4

#: Marker labels of one side, in level order (H1-H7).
_LEVELS = ("SHO", "HIP", "FEM", "KNE", "ANK", "HEE", "TOE")
_HEIGHT_FIELDS = dict(zip(_LEVELS, ("shoulder_height_m", "hip_height_m", "femur_height_m", "knee_height_m",
                                    "ankle_height_m", "heel_height_m", "toe_height_m"), strict=True))
_SEPARATION_FIELDS = {"KNE": "knee_separation_m", "ANK": "ankle_separation_m", "HEE": "heel_separation_m",
                      "TOE": "toe_separation_m"}


def static_pipeline(spec: str | Path, sets: list[str] | None = None) -> tuple[Any, str]:
    """The image stages of a pipeline spec (its identify node and everything upstream), with
    :data:`STATIC_OVERRIDES` applied where a kept node's Config has the field and ``sets`` does
    not set it. Returns the validated :class:`kinegait.spec.Pipeline` and the identify node's id."""
    from kinegait.spec import apply_sets, load_pipeline, load_spec_dict, validate

    full = load_pipeline(spec, sets)
    ident = [nid for nid in full.order if full.nodes[nid].plugin.kind == "identify"]
    if not ident:
        raise ValueError(f"{spec}: no identify node; a static trial needs the image stages up to identify")
    keep = {ident[0]}
    for nid in reversed(full.order):  # upstream closure (order is topological)
        if nid in keep:
            keep |= {src for src, _ in full.nodes[nid].inputs.values()}
    keep.add(full.source)
    data, locs, errors = load_spec_dict(spec)
    errors += apply_sets(data, locs, sets or [])
    data["stages"] = {k: v for k, v in data["stages"].items() if k in keep}
    user_set = {tuple(s.split("=", 1)[0].strip().split(".")) for s in sets or []}
    for nid in keep:
        fields = full.nodes[nid].plugin.Config.model_fields
        for key, value in STATIC_OVERRIDES.items():
            if key in fields and (nid, "with", key) not in user_set:
                node = data["stages"][nid]
                if not isinstance(node.get("with"), dict):
                    node["with"] = {}
                node["with"][key] = value
    data["name"] = f"{data.get('name', full.name)}-static"
    return validate(data, locs, str(spec), None, errors), ident[0]


def _median(x: np.ndarray, min_n: int) -> float | None:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size >= min_n else None


#: Pixels of the body's box an image row needs to count as the top of the head (fewer: flying pixels).
TOP_ROW_MIN_PX = 3


def stature_from_depth(depth_mm: np.ndarray, intrinsics: Any, roi: dict[str, Any], s_body_m: float,
                       w_near_m: float, min_h_m: float, pixel_offset_px: float = 0.5,
                       depth_unit_mm: float = 1.0, rule: str = "top-row") -> float | None:
    """Top of the head (m above the floor) from the surface points in a box around the body
    (``s_body_m`` +- 0.35 m along the walk, ``w_near_m`` - 0.05 to + 0.35 m laterally, above
    ``min_h_m``); median over frames. Per frame:

    * ``"top-row"`` (default): the highest point of the highest image row holding at least
      :data:`TOP_ROW_MIN_PX` of the box's pixels, raised by half that point's vertical pixel
      footprint (depth / fy): the silhouette's top lies between that row's pixel centres and the
      next row's, half a pixel above on average. On 5 simulated static trials (1.66-1.82 m)
      -6.5 to -0.5 mm (mean -3.3) against the true stature; what is left is the crown the camera
      (below the head) cannot see.
    * ``"third-highest"`` (until 2026-12-17): the 3rd highest point, so that a single flying pixel
      does not count: -16.3 to -13.6 mm (mean -14.7) on the same trials, half a pixel row lower.
    """
    from kinegait.stages.common.camera import depth_to_points

    if rule not in ("top-row", "third-highest"):
        raise ValueError(f"stature_from_depth: rule {rule!r}: expected 'top-row' or 'third-highest'")
    tops = []
    for d in depth_mm:
        d = np.asarray(d)
        pts = depth_to_points(d, intrinsics, depth_unit_mm, pixel_offset_px)
        fc = to_floor(roi, pts.reshape(-1, 3))
        with np.errstate(invalid="ignore"):
            box = ((np.abs(fc[:, 0] - s_body_m) < 0.35) & (fc[:, 1] > w_near_m - 0.05) & (fc[:, 1] < w_near_m + 0.35)
                   & (fc[:, 2] > min_h_m) & (fc[:, 2] < MAX_DIMENSION_M))
        if box.sum() < 10:
            continue
        if rule == "third-highest":
            tops.append(np.sort(fc[box, 2])[-3])
            continue
        box2 = box.reshape(d.shape)
        rows = np.nonzero(box2.sum(axis=1) >= TOP_ROW_MIN_PX)[0]
        if rows.size == 0:
            continue
        cols = np.nonzero(box2[rows[0]])[0]  # image rows count down: rows[0] is the highest
        flat = rows[0] * d.shape[1] + cols
        k = flat[int(np.argmax(fc[flat, 2]))]
        footprint_m = float(pts.reshape(-1, 3)[k, 2]) / float(intrinsics.fy)  # one pixel at that depth
        tops.append(fc[k, 2] + 0.5 * footprint_m)
    return _median(np.array(tops), 1)


def dimensions_from_markers(markers: Any, roi: dict[str, Any], min_frames: int = 3) -> dict[str, float | None]:
    """Robust medians over frames of a standing subject's labelled markers (camera frame) in floor
    coordinates: marker heights (H1-H7), D0-D2 and the foot length (sagittal plane (s, h)), and the
    left-right separations (W4-W7, lateral coordinate).

    Seen from the side, the far leg's markers show just past the near leg, and the near depth rule
    can put them on the near leg's surface, which also confuses identify's left and right. Such a
    marker lies nearer the camera than it is, hence (the ray being straight) lower than it is above
    the camera's height and higher below it. Per level, the side whose height is least affected
    (below the camera: the lower of the two medians, above: the higher) gives the height, and the
    sagittal distances join those levels (the stance is symmetric). Labels farther than
    :data:`BODY_BOX_M` from the body's median position (a scene object) are ignored. A separation
    below :data:`MIN_SEPARATION_M`, or of markers more than :data:`LEVEL_TOL_M` apart in height, is
    no measurement (None).
    """
    fc = to_floor(roi, markers.position_m)  # (T, M, 3): s along the walk, w lateral, h up
    idx = {name: i for i, name in enumerate(markers.labels)}
    cam_h = float(to_floor(roi, np.zeros(3))[2])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(fc.reshape(-1, 3), axis=0)  # the body, roughly

    def side_pos(side: str, level: str) -> np.ndarray | None:
        i = idx.get(f"{side}_{level}")
        if i is None or _median(fc[:, i, 2], min_frames) is None:
            return None
        # a label on a scene object (a distractor off the body) is no measurement of the body
        s_m, w_m = _median(fc[:, i, 0], 1), _median(fc[:, i, 1], 1)
        return fc[:, i] if abs(s_m - centre[0]) < BODY_BOX_M and abs(w_m - centre[1]) < BODY_BOX_M else None

    # heel and toe: the heel is the foot marker nearer the ankle (identify's heel-behind-toe test
    # needs a walking direction, which a standing subject does not give)
    for side in "RL":
        a, he, to = (side_pos(side, lv) for lv in ("ANK", "HEE", "TOE"))
        if a is not None and he is not None and to is not None:
            d_he = _median(np.linalg.norm((he - a)[:, [0, 2]], axis=1), min_frames)
            d_to = _median(np.linalg.norm((to - a)[:, [0, 2]], axis=1), min_frames)
            if d_he is not None and d_to is not None and d_he > d_to:
                ih, it = idx[f"{side}_HEE"], idx[f"{side}_TOE"]
                fc[:, [ih, it]] = fc[:, [it, ih]]
    level_pos: dict[str, np.ndarray] = {}
    out: dict[str, float | None] = {}
    for level, name in _HEIGHT_FIELDS.items():
        cands: list[tuple[np.ndarray, float]] = []
        for p in (side_pos(s, level) for s in "RL"):
            hp = None if p is None else _median(p[:, 2], min_frames)
            if p is not None and hp is not None:  # side_pos gives only markers with that median
                cands.append((p, hp))
        if not cands:
            out[name] = None
            continue
        below = np.mean([h for _, h in cands]) < cam_h
        pos, h = (min if below else max)(cands, key=lambda c: c[1])
        level_pos[level], out[name] = pos, h
    for key, (lv_a, lv_b) in (("D0", ("SHO", "HIP")), ("D1", ("HIP", "FEM")), ("D2", ("FEM", "KNE")),
                              ("heel_toe_m", ("HEE", "TOE"))):
        pa, pb = level_pos.get(lv_a), level_pos.get(lv_b)
        out[key] = None if pa is None or pb is None else _median(np.linalg.norm((pa - pb)[:, [0, 2]], axis=1),
                                                                 min_frames)
    for level, name in _SEPARATION_FIELDS.items():
        r, left = side_pos("R", level), side_pos("L", level)
        if r is None or left is None:
            out[name] = None
            continue
        sep = _median(left[:, 1] - r[:, 1], min_frames)
        dh = _median(left[:, 2] - r[:, 2], min_frames)
        # the far marker restored onto the near limb is also at the wrong height: standing, the
        # two sides' markers are level
        ok = sep is not None and sep >= MIN_SEPARATION_M and dh is not None and abs(dh) < LEVEL_TOL_M
        out[name] = sep if ok else None
    return out


def measure_static(store_path: str | Path, spec: str | Path | None = None, sets: list[str] | None = None,
                   out_dir: str | Path | None = None, min_frames: int = 3,
                   scratch: bool = False) -> tuple[SubjectDimensions, dict[str, Any]]:
    """Subject dimensions measured on a static standing trial store.

    Runs the image stages of ``spec`` (default ``pipelines/paper.yaml``; see :func:`static_pipeline`)
    on the store with the framework's runner (products cached in the store as for any run; the run
    report goes to ``out_dir``, a temporary folder by default), reads identify's Markers and the
    clean stage's Scene, and takes robust medians over frames in floor coordinates
    (:func:`dimensions_from_markers`); the stature is the top of the body's depth surface
    (:func:`stature_from_depth`). Returns the dimensions and a report (frames, markers seen per
    label, the pipeline used). ``scratch=True``: run on a temporary copy of the store's frames
    and facts, so the store's own products (e.g. a walking trial's, made with walking settings)
    are left as they are.
    """
    import shutil
    import tempfile

    from kinegait.cohort import TrialInput
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.store import TrialStore

    store_path = Path(store_path)
    spec = Path(spec) if spec is not None else default_pipeline()
    pipe, ident = static_pipeline(spec, sets)
    with tempfile.TemporaryDirectory(prefix="kinegait-static-") as tmp:
        run_path = store_path
        if scratch:  # the frames and facts only: products/ stays behind
            run_path = Path(tmp) / "scratch" / store_path.name
            shutil.copytree(store_path, run_path, ignore=lambda d, names: ["products"] if Path(d) == store_path else [])
        res = run_pipeline(pipe, [TrialInput(src=str(run_path))], RunOptions(out_dir=Path(out_dir or tmp) / "run"))
        if res.failures:
            f = res.failures[0]
            raise RuntimeError(f"{store_path}: the static trial's {f.get('node')} failed: {f.get('error') or f}")
        dims, report = _measure_products(TrialStore.open(run_path), pipe, ident, spec, min_frames)
    report["store"] = str(store_path)
    return dims, report


def _measure_products(store: Any, pipe: Any, ident: str, spec: Path, min_frames: int
                      ) -> tuple[SubjectDimensions, dict[str, Any]]:
    """:func:`measure_static`'s measurement on the static pipeline's products in ``store``."""
    from kinegait.stages.common.blobs import scene_roi_params

    from kinegait.artifacts import Markers, Scene

    store_path = store.path
    markers = store.read_product(ident, "markers", Markers)
    scene_in = pipe.nodes[ident].inputs.get("scene")
    scene = store.read_product(scene_in[0], scene_in[1], Scene) if scene_in else None
    roi = scene_roi_params(scene)
    if roi is None:
        raise ValueError(f"{store_path}: the clean stage of {spec} gives no walkway model (floor coordinates "
                         "are needed to measure heights)")
    if markers.frame != "camera":
        raise ValueError(f"{store_path}: identify gave {markers.frame}-frame markers; expected camera frame")
    dims = dimensions_from_markers(markers, roi, min_frames)
    fc = to_floor(roi, markers.position_m)
    right = [i for i, n in enumerate(markers.labels) if n.startswith("R_")]
    s_body = _median(fc[:, right, 0], 1)
    w_near = _median(fc[:, [markers.labels.index("R_SHO"), markers.labels.index("R_HIP")], 1], 1) \
        if "R_SHO" in markers.labels and "R_HIP" in markers.labels else None
    sho_h = dims.get("shoulder_height_m")
    if s_body is not None and w_near is not None and sho_h is not None:
        n = store.n_frames
        idx = np.unique(np.linspace(0, n - 1, min(n, 15)).round().astype(int))
        depth = np.asarray(store.read_frames(lazy=True).depth.get_orthogonal_selection((idx,)))
        dims["height_m"] = stature_from_depth(depth, store.info.intrinsics, roi, s_body, w_near,
                                              sho_h, float(roi.get("pixel_offset_px", 0.5)),
                                              store.info.depth_unit_mm)
    seen = np.isfinite(np.asarray(markers.position_m)[..., 0]).sum(axis=0)
    report = {"store": str(store_path), "pipeline": str(spec), "identify_node": ident,
              "travel_m": body_travel_m(fc[:, right, 0]) if right else None,
              "frames": int(np.asarray(markers.position_m).shape[0]),
              "frames_seen": {lab: int(c) for lab, c in zip(markers.labels, seen, strict=True)}}
    return SubjectDimensions(**{k: v for k, v in dims.items() if v is not None}), report


#: Depth change that counts a pixel as moved, mm: well above the sensor's axial noise (a few mm
#: at 1-4 m) and a standing subject's sway, below a body part's thickness.
MOTION_TOL_MM = 50.0

#: Largest :func:`depth_motion_fraction` of a standing trial. Calibrated on simulated trials
#: (2026-12-17, 15 sampled frames): standing 0.0000 (7 trials, 1.66-1.82 m, sensor noise and
#: flying pixels on or off; 0.010-0.011 before the erosion), walking 0.024-0.034 (15 trials:
#: healthy, hemiparetic, stiff-knee, slow; 2-4 strides). The threshold leaves a standing subject
#: who moves an arm room. No multi-frame real recording was available to check it against.
MAX_STATIC_MOTION_FRACTION = 0.01


def depth_motion_fraction(depth: np.ndarray, tol_mm: float = MOTION_TOL_MM, depth_unit_mm: float = 1.0) -> float:
    """How much of the scene moves over a trial: per frame, the fraction of pixels whose depth
    differs by more than ``tol_mm`` from that pixel's temporal median over ``depth`` (frames x rows
    x columns, a sample of the trial's frames), among pixels valid in the frame and the median;
    the median over frames. A walking subject crosses the view, so each frame differs from the
    median (the background) wherever the body is, a few % of the image; a standing one differs
    only by sway, noise and flying pixels at depth edges, which the erosion removes (0 on
    simulated standing trials). Reads frames only (nothing is run)."""
    d = np.asarray(depth, np.float32) * float(depth_unit_mm)
    if d.ndim != 3 or d.shape[0] < 3:
        raise ValueError(f"depth_motion_fraction: need >= 3 frames (frames x rows x columns), got shape {d.shape}")
    d[d <= 0] = np.nan  # 0 = no depth measured
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels never measured: all-NaN median
        med = np.nanmedian(d, axis=0)
    import cv2

    kernel = np.ones((3, 3), np.uint8)
    fracs = []
    for f in d:
        ok = np.isfinite(f) & np.isfinite(med)
        n = int(ok.sum())
        with np.errstate(invalid="ignore"):
            moved = (ok & (np.abs(f - med) > tol_mm)).astype(np.uint8)
        # a 3x3 erosion keeps areas that moved (a body part) and drops single pixels and thin
        # lines (flying pixels at depth edges, the sensor's noise), which a standing trial has too
        moved = cv2.erode(moved, kernel)
        fracs.append(float(moved.sum()) / n if n else 0.0)
    return float(np.median(fracs))


def store_motion_fraction(store: Any, n_sample: int = 15) -> float:
    """:func:`depth_motion_fraction` of ``n_sample`` frames spread evenly over a trial store."""
    n = store.n_frames
    if n < 3:
        raise ValueError(f"{store.path}: {n} frames; a trial needs at least 3")
    idx = np.unique(np.linspace(0, n - 1, min(n, n_sample)).round().astype(int))
    depth = np.asarray(store.read_frames(lazy=True).depth.get_orthogonal_selection((idx,)))
    return depth_motion_fraction(depth, depth_unit_mm=store.info.depth_unit_mm)


def body_travel_m(along_m: np.ndarray) -> float | None:
    """How far the body moves along the walkway over a trial, m: the 5th-95th percentile range of
    the per-frame median of ``along_m`` (frames x markers, the walkway coordinate s). A standing
    subject sways a few centimetres; a walking one crosses the view (metres). None without data."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames with no marker: NaN, dropped below
        per_frame = np.nanmedian(np.asarray(along_m, dtype=np.float64), axis=1)
    per_frame = per_frame[np.isfinite(per_frame)]
    if per_frame.size < 2:
        return None
    lo, hi = np.percentile(per_frame, [5, 95])
    return float(hi - lo)


def to_floor(roi: dict[str, Any], points_m: Any) -> np.ndarray:
    """(s, w, h) floor coordinates of camera-space points (..., 3), m."""
    from kinegait.stages.common.walkway import to_floor_coords

    return to_floor_coords(roi, np.asarray(points_m, np.float64))


def default_pipeline() -> Path:
    """``pipelines/paper.yaml`` of the source tree (or of the working directory)."""
    for base in (Path(__file__).resolve().parents[2], Path.cwd()):
        p = base / "pipelines" / "paper.yaml"
        if p.is_file():
            return p
    raise FileNotFoundError("pipelines/paper.yaml not found; give the pipeline spec (--pipeline)")
