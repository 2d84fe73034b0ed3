"""Removing ablation products that no current spec produces.

Every ablation variant writes its own nodes' products into the trial stores (``products/fill~1a2b3c4d``:
a node id with a variant suffix, see :mod:`kinegait.ablate`). They stay there when a factor's
levels change or an ablation is dropped, and a trial store can grow by a full set of products
per old level. This module finds and removes them:

* Only **variant products** are ever candidates: product nodes whose id carries the ``~`` suffix
  only ablations give. The base pipeline's products (plain node ids), the source's frames,
  ``truth/`` and the store's attributes are never touched.
* A variant product is **stale** when no spec given to keep produces it (``--keep`` pipeline or
  ablation specs; an ablation keeps every node of its union pipeline).
* ``kinegait ablate SPEC --prune`` removes only what *that* ablation produced earlier (its output
  folder keeps a record of the union nodes it has run, ``produced-nodes.json``) and its current
  union no longer has: other ablations' products in the same stores stay. (Node ids are hashes
  of their definitions: a node another ablation defines identically is the same product;
  removed, that ablation's next run recomputes it.)

Removal is a dry run unless confirmed (``--yes``): it lists each product, its size and the total.
A product is first moved out of the store (into the store's temporary folder, which runs clean
up) and then deleted, so an interrupted removal never leaves a half-deleted product that a
later run would take for complete.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from kinegait.store import TMP_DIRNAME, TrialStore

#: Separator of a variant node id (``fill~1a2b3c4d``), as :mod:`kinegait.ablate` makes them.
VARIANT_SEP = "~"
#: The record of an ablation's union nodes, in its output folder.
LEDGER_NAME = "produced-nodes.json"


@dataclass(frozen=True)
class Product:
    """One node's product directory in a trial store."""

    store: Path
    node: str
    bytes: int
    plugin: str | None  # from the provenance; None when the product is incomplete
    finished: str | None

    @property
    def path(self) -> Path:
        return self.store / "products" / self.node


def is_variant_node(node: str) -> bool:
    """True for node ids only ablations make (``fill~1a2b3c4d``)."""
    return VARIANT_SEP in node


def dir_bytes(path: Path) -> int:
    """Bytes of the regular files under ``path`` (symlinks not followed)."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            st = os.lstat(os.path.join(root, f))
            total += st.st_size
    return total


def variant_products(store_path: str | os.PathLike[str]) -> list[Product]:
    """The variant products of one trial store (complete or not)."""
    store = TrialStore.open(store_path)
    out = []
    for node in store.nodes():
        if not is_variant_node(node):
            continue
        prov = store.provenance(node) or {}
        out.append(Product(Path(store.path), node, dir_bytes(Path(store.path) / "products" / node),
                           prov.get("plugin"), prov.get("finished")))
    return out


def stale_products(stores: Iterable[str | os.PathLike[str]], keep: set[str],
                   only: set[str] | None = None) -> list[Product]:
    """Variant products of ``stores`` whose node id is not in ``keep`` (and, given ``only``, is in
    ``only``: the nodes one ablation is known to have produced)."""
    out: list[Product] = []
    for s in stores:
        for p in variant_products(s):
            if p.node in keep or (only is not None and p.node not in only):
                continue
            out.append(p)
    return out


def remove_products(products: Iterable[Product]) -> int:
    """Delete ``products`` (variant products only); returns the bytes freed."""
    freed = 0
    for p in products:
        if not is_variant_node(p.node):  # the contract: base pipeline products are never removed
            raise ValueError(f"{p.path}: not a variant product; refusing to remove it")
        src = p.path
        if not src.is_dir():
            continue  # already gone (removed by a concurrent prune)
        # out of the store first: a half-deleted product left in place could read as complete
        tmp_root = p.store.parent / TMP_DIRNAME
        tmp_root.mkdir(exist_ok=True)
        trash = tmp_root / f"{p.store.name}.prune-{p.node}-{uuid.uuid4().hex[:8]}"
        os.replace(src, trash)
        shutil.rmtree(trash)
        freed += p.bytes
    return freed


# ------------------------------------------------------------------------------ an ablation's record
def read_ledger(out_dir: Path) -> set[str]:
    """Union node ids an ablation run into ``out_dir`` has produced (its record, seeded from an
    ``ablation.json`` written before the record existed)."""
    nodes: set[str] = set()
    f = out_dir / LEDGER_NAME
    if f.is_file():
        nodes |= set(json.loads(f.read_text()).get("nodes", []))
    old = out_dir / "ablation.json"
    if old.is_file():
        rec = json.loads(old.read_text())
        for v in rec.get("variants", []):
            nodes |= set(v.get("nodes", {}).values())
    return nodes


def record_nodes(out_dir: Path, ablation: str, nodes: Iterable[str]) -> Path:
    """Add ``nodes`` (union node ids about to run) to the ablation's record in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    f = out_dir / LEDGER_NAME
    have = read_ledger(out_dir)
    rec = {"ablation": ablation, "nodes": sorted(have | set(nodes))}
    tmp = f.with_name(f".{f.name}.tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    os.replace(tmp, f)
    return f


# ------------------------------------------------------------------------------ output
def fmt_bytes(n: int) -> str:
    """``n`` bytes as B, kB, MB or GB (powers of 1000)."""
    x = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if x < 1000 or unit == "GB":
            return f"{x:.0f} {unit}" if unit == "B" else f"{x:.1f} {unit}"
        x /= 1000
    return f"{x:.1f} GB"


def print_products(products: list[Product], console: Any, title: str) -> None:
    """A table of ``products`` (store, node, plugin, size, finished) and the total."""
    from rich.table import Table

    t = Table("store", "node", "plugin", "size", "finished", title=title)
    for p in products:
        # a spec's relative trials read 'pipelines/ablations/../../sim/S01.zarr'; the folder is what is meant
        t.add_row(os.path.normpath(p.store), p.node, p.plugin or "(incomplete)", fmt_bytes(p.bytes), p.finished or "-")
    if products:
        console.print(t)
    total = sum(p.bytes for p in products)
    stores = len({p.store for p in products})
    console.print(f"{len(products)} product(s) in {stores} store(s), {fmt_bytes(total)}", markup=False,
                  highlight=False)


def confirm_and_remove(products: list[Product], yes: bool, console: Any, title: str) -> None:
    """List ``products``; remove them when ``yes`` (else say how to)."""
    print_products(products, console, title)
    if not products:
        return
    if not yes:
        console.print("dry run: nothing removed; add --yes to remove them", markup=False, highlight=False)
        return
    freed = remove_products(products)
    console.print(f"removed {len(products)} product(s), {fmt_bytes(freed)} freed", markup=False, highlight=False)


# ------------------------------------------------------------------------------ keep sets
def nodes_of_spec(path: Path, stores: list[str]) -> set[str]:
    """Node ids a pipeline spec or an ablation spec (its union pipeline) produces."""
    from kinegait.ablate import load_ablation
    from kinegait.spec import load_pipeline, load_spec_dict

    data, _locs, _errors = load_spec_dict(path)
    if isinstance(data, dict) and "ablation" in data:
        # the stores being pruned stand in for the spec's trials (which may not exist here)
        return set(load_ablation(path, stores or None).union.nodes)
    return set(load_pipeline(path).nodes)


def store_paths(trials: list[str]) -> tuple[list[str], list[str]]:
    """(trial stores, arguments that are not stores) of CLI trial arguments."""
    from kinegait.cohort import resolve_trials

    stores: list[str] = []
    other: list[str] = []
    for t in resolve_trials(trials):
        (stores if t.is_store else other).append(t.src)
    return stores, other


def register(app: typer.Typer) -> None:
    """Add ``kinegait prune`` to the main typer app."""
    def prune(
        trials: Annotated[list[str], typer.Argument(help="trial stores, folders of stores or manifests")],
        keep: Annotated[list[Path] | None, typer.Option(
            "--keep", help="a pipeline or ablation spec whose products stay (repeatable)")] = None,
        yes: Annotated[bool, typer.Option("--yes", help="remove them (default: list what would go)")] = False,
    ) -> None:
        """Remove ablation variant products (node~hash) that no --keep spec produces.

        Base pipeline products, the frames and truth are never removed. A dry run unless --yes.
        """
        from kinegait.cli import cohort_errors, err, exit_spec_errors, out
        from kinegait.spec import SpecErrors

        with cohort_errors():
            stores, other = store_paths(trials)
        for o in other:
            err.print(f"{o}: not a trial store; skipped", markup=False, highlight=False)
        kept: set[str] = set()
        for spec in keep or []:
            try:
                kept |= nodes_of_spec(spec, stores)
            except SpecErrors as exc:
                exit_spec_errors(exc, spec)
        stale = stale_products(stores, kept)
        confirm_and_remove(stale, yes, out, "variant products no --keep spec produces")

    app.command("prune")(prune)


__all__ = ["LEDGER_NAME", "Product", "confirm_and_remove", "dir_bytes", "is_variant_node", "nodes_of_spec",
           "read_ledger", "record_nodes", "register", "remove_products", "stale_products", "variant_products"]
