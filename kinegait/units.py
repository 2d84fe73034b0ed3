"""Units carried in config field names (``max_gap_s``, ``radius_px``, ``beta_deg`` ...).

A config value may be given as a plain number (in the field's unit) or as a quantity string
such as ``"300 ms"``; a quantity of the wrong dimension (``"3 mm"`` for a ``_s`` field) is a
validation error that says which unit was expected.
"""

from __future__ import annotations

import math
import re

# unit -> (dimension, factor to the dimension's base unit)
UNITS: dict[str, tuple[str, float]] = {
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "us": ("time", 1e-6),
    "min": ("time", 60.0),
    "m": ("length", 1.0),
    "cm": ("length", 1e-2),
    "mm": ("length", 1e-3),
    "px": ("pixels", 1.0),
    "deg": ("angle", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "hz": ("frequency", 1.0),
    "pct": ("fraction", 1e-2),
    "%": ("fraction", 1e-2),
    "counts": ("intensity", 1.0),
}

_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([A-Za-z%]+)\s*$")


#: How a unit is written for people (field-name suffixes are lower case).
SYMBOL = {"hz": "Hz", "us": "µs", "pct": "%"}


def unit_symbol(unit: str) -> str:
    """The unit as printed: ``hz`` -> ``Hz``."""
    return SYMBOL.get(unit, unit)


def unit_of_field(name: str) -> str | None:
    """The unit encoded in a field name's suffix, or None."""
    suffix = name.rsplit("_", 1)[-1].lower() if "_" in name else ""
    return suffix if suffix in UNITS else None


def convert_quantity(value: str, target_unit: str) -> float:
    """Convert ``"300 ms"`` to ``target_unit``; raise ValueError with the expected unit."""
    m = _QUANTITY.match(value)
    if not m:
        raise ValueError(f"expected a number in {target_unit} or a quantity like '1.5 {target_unit}', got {value!r}")
    number, unit = float(m.group(1)), m.group(2).lower()
    if unit not in UNITS:
        raise ValueError(unknown_unit(m.group(2), target_unit))
    dim, factor = UNITS[unit]
    tdim, tfactor = UNITS[target_unit]
    if dim != tdim:
        raise ValueError(f"expected a {tdim} in {target_unit}, got a {dim} ({value!r})")
    return number * factor / tfactor


def unknown_unit(given: str, target_unit: str) -> str:
    """The message for a unit that is none of :data:`UNITS`: the units of the field's dimension, as
    they may be written, and a did-you-mean ('200 mss' only said "expected s")."""
    import difflib

    def written(u: str) -> str:
        return "Hz" if u == "hz" else u  # units are read in any case; 'µs' is not read

    dim = UNITS[target_unit][0]
    same = [u for u, (d, _f) in UNITS.items() if d == dim]
    near = difflib.get_close_matches(given.lower(), same, 1, 0.5)  # of its own dimension: 'mmm' for s is no 'mm'
    hint = f"; did you mean {written(near[0])!r}?" if near else ""
    article = "an" if dim[0] in "aeiou" else "a"
    return (f"unknown unit {given!r}; expected {article} {dim} in {written(target_unit)} "
            f"({', '.join(written(u) for u in same)}){hint}")


def looks_like_quantity(value: str) -> bool:
    """True for strings of the form ``<number> <unit>``."""
    return _QUANTITY.match(value) is not None
