"""Trial inputs: stores, folders, globs and cohort manifests (YAML or CSV)."""

from __future__ import annotations

import csv
import datetime as _dt
import difflib
import glob
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from kinegait.errors import not_utf8_text
from kinegait.store import TMP_DIRNAME, TrialStore

MANIFEST_SUFFIXES = (".csv", ".yaml", ".yml")

#: Manifest columns with a meaning: ``trial`` (path), ``trial_id`` and ``subject`` set the ids; the
#: others are the conventional metadata columns. Any other column is kept as trial metadata.
KNOWN_COLUMNS = ("trial", "trial_id", "subject", "condition", "visit", "visit_date")


def _misspelt_column(name: str) -> str | None:
    """The known column ``name`` is a near miss of (``subjct`` -> ``subject``), or None."""
    if name in KNOWN_COLUMNS:
        return None
    close = difflib.get_close_matches(name.strip().lower(), KNOWN_COLUMNS, n=1, cutoff=0.8)
    return close[0] if close else None


def _column_error(where: str, name: str, known: str) -> CohortError:
    return CohortError(f"{where}: column {name!r}: did you mean {known!r}? (columns other than "
                       f"{', '.join(KNOWN_COLUMNS)} are kept as trial metadata: give such a column a distinct name)")


class CohortError(Exception):
    """A trial input or manifest is unusable."""


@dataclass(frozen=True)
class TrialInput:
    """One trial to process: where its data are and what the manifest says about it."""

    src: str
    trial_id: str | None = None
    subject_id: str | None = None
    manifest: dict[str, str] = field(default_factory=dict)
    where: str = ""  # the manifest row it came from ("cohort.csv:3"), for messages

    @property
    def is_store(self) -> bool:
        return TrialStore.is_store(self.src)


def safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._") or "trial"


def read_manifest(path: Path) -> list[TrialInput]:
    """Read a cohort manifest: columns ``trial`` (path), ``subject``, ``condition``, ``visit``, any others."""
    rows: list[dict[str, str]]
    wheres: list[str] = []  # file:line (CSV) or file: trials[i] (YAML) of each row
    if path.suffix.lower() == ".csv":
        try:
            rows, wheres = _csv_rows(path)
        except UnicodeDecodeError as exc:
            raise CohortError(f"{path}: cannot read the manifest: {not_utf8_text(exc)}; expected CSV text (Excel: save "
                              "as 'CSV UTF-8')") from None
        except OSError as exc:
            raise CohortError(f"{path}: cannot read the manifest: {exc.strerror}") from None
    else:
        data, locs = _yaml_manifest(path)
        in_trials = isinstance(data, dict)
        items = data.get("trials") if in_trials else data
        if not isinstance(items, list):
            got = "an empty file" if data is None else f"{'trials: ' if in_trials else ''}{type(items).__name__}"
            raise CohortError(f"{path}:1: expected a list of trials (or a mapping with 'trials:'), got {got}")
        if not items:
            raise CohortError(f"{path}:1: the manifest lists no trials")
        rows = []
        for i, item in enumerate(items):
            ipath: tuple[object, ...] = ("trials", i) if in_trials else (i,)
            where = f"{path}:{locs[ipath].line}: trials[{i}]" if ipath in locs else f"{path}: trials[{i}]"
            if not isinstance(item, dict) or "trial" not in item:
                hint = next((f"; did you mean 'trial' for {str(c)!r}?" for c in (item if isinstance(item, dict) else [])
                             if _misspelt_column(str(c)) == "trial"), "")
                raise CohortError(f"{where}: expected a mapping with a 'trial' key{hint}")
            for c in item:
                if (known := _misspelt_column(str(c))) is not None:
                    kloc = locs.get((*ipath, c))
                    raise _column_error(f"{path}:{kloc.line}: trials[{i}]" if kloc else where, str(c), known)
            for c, v in item.items():
                if isinstance(v, (dict, list)):
                    # str() made a path of "['a.trc']", reported later as "no such motion file"
                    kloc = locs.get((*ipath, c))
                    at = f"{path}:{kloc.line}: trials[{i}].{c}" if kloc else f"{where}.{c}"
                    raise CohortError(f"{at}: expected a single value (a path or text), got a "
                                      f"{'mapping' if isinstance(v, dict) else 'list'} {v!r}")
            # an empty YAML value is an empty cell, as in a CSV manifest (str() made it "None")
            row = {str(k): "" if v is None else str(v) for k, v in item.items()}
            if not row["trial"].strip():
                raise CohortError(f"{where}: empty 'trial' value")
            rows.append(row)
            wheres.append(where)
    out: list[TrialInput] = []
    for row, where in zip(rows, wheres, strict=True):
        date = row.get("visit_date", "")
        if date and not _iso_date(date):
            raise CohortError(f"{where}: visit_date {date!r}: expected a date as YYYY-MM-DD")
        src = row.pop("trial")
        p = Path(src)
        if not p.is_absolute() and "://" not in src:
            p = path.parent / p
        tid = row.pop("trial_id", None) or None
        subject = row.pop("subject", None) or None
        out.append(TrialInput(str(p), tid, subject, row, where))
    return out


def _csv_rows(path: Path) -> tuple[list[dict[str, str]], list[str]]:
    """The rows of a CSV manifest and the ``file:line`` of each (see :func:`read_manifest`)."""
    wheres: list[str] = []
    # utf-8-sig: Excel's "CSV UTF-8" starts with a byte-order mark; the delimiter is sniffed
    # (spreadsheets in many locales write ';')
    with path.open(newline="", encoding="utf-8-sig") as f:
        delimiter = _delimiter(f.readline())
        f.seek(0)
        reader = csv.DictReader(f, delimiter=delimiter)
        if reader.fieldnames:
            reader.fieldnames = [h.strip() for h in reader.fieldnames]
        if not reader.fieldnames:
            raise CohortError(f"{path}:1: the manifest is empty (expected a header line with a 'trial' column)")
        if dup := next((c for i, c in enumerate(reader.fieldnames) if c and c in reader.fieldnames[:i]), None):
            # csv.DictReader keeps the last column of a name: the other's values were dropped unsaid
            raise CohortError(f"{path}:1: column {dup!r} given twice (expected each column once)")
        if "trial" not in reader.fieldnames:
            hint = next((f"; did you mean 'trial' for {c!r}?" for c in reader.fieldnames or []
                         if _misspelt_column(c) == "trial"), "")
            raise CohortError(f"{path}:1: manifest needs a 'trial' column (got {reader.fieldnames}){hint}")
        for c in reader.fieldnames:
            if (known := _misspelt_column(c)) is not None:
                raise _column_error(f"{path}:1", c, known)
        rows: list[dict[str, str]] = []
        for i, row in enumerate(reader, start=2):
            if row.get(None):  # csv puts the cells beyond the header's columns under None
                extra = row[None]
                raise CohortError(f"{path}:{i}: {len(reader.fieldnames) + len(extra)} cells for the header's "
                                  f"{len(reader.fieldnames)} columns (extra {', '.join(map(repr, extra))}); "
                                  "a value holding the delimiter must be quoted")
            if not (row.get("trial") or "").strip():
                raise CohortError(f"{path}:{i}: empty 'trial' value")
            rows.append({k: (v or "").strip() for k, v in row.items() if k is not None})
            wheres.append(f"{path}:{i}")
    if not rows:  # the CLI said only "no trials given", naming no file
        raise CohortError(f"{path}: the manifest lists no trials (a header line and no rows)")
    return rows, wheres


def _yaml_manifest(path: Path) -> tuple[Any, dict]:
    """A YAML manifest's data and the location of each key path (``file:line`` in errors)."""
    # the spec loader's line-keeping composer; imported here as spec imports the registry
    from kinegait.spec import SpecErrors, compose_with_locations

    try:
        data, locs, dups = compose_with_locations(path.read_text(encoding="utf-8-sig"), str(path))
    except SpecErrors as exc:
        raise CohortError(f"invalid YAML manifest: {exc}") from None
    except UnicodeDecodeError as exc:
        raise CohortError(f"{path}: cannot read the manifest: {not_utf8_text(exc)}; expected YAML text") from None
    except OSError as exc:
        raise CohortError(f"{path}: cannot read the manifest: {exc.strerror}") from None
    if dups:
        raise CohortError("; ".join(str(e) for e in dups))
    return data, locs


def _iso_date(text: str) -> bool:
    try:
        _dt.date.fromisoformat(text)
    except ValueError:
        return False
    return bool(re.fullmatch(r"\d{4}-\d{2}-\d{2}", text))


def _delimiter(header: str) -> str:
    """The manifest's column delimiter: ',' unless the header line holds more ';' or tabs."""
    counts = {d: header.count(d) for d in (",", ";", "\t")}
    return max(counts, key=lambda d: (counts[d], d == ","))


#: YAML files that are recordings' or trials' own descriptions, never manifests.
NOT_MANIFEST_NAMES = ("metadata.yaml",)  # a ROS 2 bag's
NOT_MANIFEST_ENDINGS = (".sim.yaml", ".sim.yml")  # the simulator's trial descriptions


def is_manifest(p: Path) -> bool:
    """CSV files, YAML files with a ``trials:`` list or a top-level list of mappings, and YAML files
    that do not parse (other than a ROS 2 bag's metadata.yaml and ``*.sim.yaml``).

    No source reads a CSV or an unparsable YAML file: read as a manifest, its error names the file
    and line (a CSV without a 'trial' column, a YAML syntax error, an item without 'trial'),
    where the source said only "unknown motion format".
    """
    suffix = p.suffix.lower()  # spreadsheet tools on Windows may write COHORT.CSV
    if not p.is_file() or suffix not in MANIFEST_SUFFIXES:
        return False
    if suffix == ".csv":
        return True
    if p.name.lower() in NOT_MANIFEST_NAMES or p.name.lower().endswith(NOT_MANIFEST_ENDINGS):
        return False
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8-sig"))
    except (yaml.YAMLError, UnicodeDecodeError):
        return True
    if data is None:  # an empty file: read as a recording it was "not a recognised recording"
        return True
    # the reader also takes a top-level list of trial mappings
    if isinstance(data, list):
        return bool(data) and all(isinstance(i, dict) for i in data)
    # 'trials:' of any value (a mapping, nothing): the reader says what it expected there
    return isinstance(data, dict) and "trials" in data


def resolve_trials(args: list[str]) -> list[TrialInput]:
    """Expand CLI trial arguments: stores, manifests, globs, and folders of stores."""
    out: list[TrialInput] = []
    for arg in args:
        matches = sorted(glob.glob(arg)) if any(c in arg for c in "*?[") else [arg]
        if not matches:
            raise CohortError(f"{arg}: no files match")
        for m in matches:
            try:
                out.extend(_trial_inputs(m))
            except OSError as exc:  # a folder of another user: Path.is_file on its entries raises, unnamed
                where = f" ({exc.filename})" if exc.filename and str(exc.filename) != m else ""
                raise CohortError(f"{m}: cannot read it: {exc.strerror or exc}{where}; check its permissions") from exc
    return out


def _trial_inputs(m: str) -> list[TrialInput]:
    """The trials of one expanded CLI argument ``m`` (see :func:`resolve_trials`)."""
    p = Path(m)
    if is_manifest(p):
        return read_manifest(p)
    if TrialStore.is_store(p):
        return [TrialInput(str(p))]
    if p.is_dir() and (children := sorted(c for c in p.iterdir() if c.name != TMP_DIRNAME and TrialStore.is_store(c))):
        return [TrialInput(str(c)) for c in children]
    if p.exists() or "://" in m or m.startswith("sim:"):
        return [TrialInput(str(p) if p.exists() else m)]
    raise CohortError(f"{m}: no such trial store, recording or manifest")
