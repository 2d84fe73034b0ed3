"""Ablation QA: variants labelled by what they change in the report, and pruning the variant
products that no current level produces (``kinegait ablate --prune``, ``kinegait prune``)."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from kinegait import ablate_report, prune
from kinegait.ablate import load_ablation, run_ablation, stale_products
from kinegait.runner import RunOptions
from kinegait.store import TrialStore

HEAD = "kinegait: 1\nablation: shifts\nbase: base.yaml\ntrials: ['t*.synth.yaml']\n"


def _spec(d: Path, name: str, body: str) -> Path:
    p = d / name
    p.write_text(body)
    return p


# ------------------------------------------------------------------------------ labels
def test_report_labels_variants_with_what_they_change(synth_dir: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    abl = load_ablation(_spec(synth_dir, "abl.yaml", HEAD + "factors:\n  fill.with.offset_m: [0.1, 0.25]\n"
                              "  fill: [kg-shift]\nmetrics: markers\n"))
    figures: list = []
    real_png = ablate_report._png
    monkeypatch.setattr(ablate_report, "_png", lambda fig: figures.append(fig) or real_png(fig))
    res = run_ablation(abl, RunOptions(out_dir=tmp_path / "out"))
    assert res.failures == [] and abl.variant("v1").label == "fill.with.offset_m=0.25"
    page = res.files["report.html"].read_text()
    assert "changes vs base" in page and "<td>v1</td><td>fill.with.offset_m=0.25</td>" in page
    # every figure names the variants by id and change: box plots on their axis, Bland-Altman in each panel
    assert figures
    for fig in figures:
        texts = [t.get_text() for ax in fig.axes for t in (*ax.get_yticklabels(), *ax.texts)]
        assert any(t.startswith("v1: fill.with.offset_m=0.25") for t in texts), texts
        assert not any(t == "v1" for t in texts)
    names = ablate_report.variant_names(res.rows, ["base", "v1"], {"base": "base", "v1": "fill=linear"})
    assert names == {"base": "base", "v1": "v1: fill=linear"}
    assert "v7:\nfill=linear," in ablate_report._wrap("v7: fill=linear, events.with.min_stance_s=0.3, "
                                                      "fill.with.max_gap_s=0.2, detect=fixed-threshold")


# ------------------------------------------------------------------------------ pruning
def test_prune_removes_what_no_current_level_produces(synth_dir: Path, tmp_path: Path,
                                                      ablate_app: typer.Typer) -> None:
    out = tmp_path / "out"
    opts = RunOptions(out_dir=out)
    three = _spec(synth_dir, "abl.yaml", HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1, 0.25]\nmetrics: markers\n")
    abl3 = load_ablation(three)
    run_ablation(abl3, opts)
    stores = sorted(str(p) for p in out.glob("t*.zarr"))
    assert len(stores) == 3
    # another ablation over the same stores, with its own output folder
    other = _spec(synth_dir, "other.yaml", "kinegait: 1\nablation: other\nbase: base.yaml\ntrials: ['t*.synth.yaml']\n"
                  "factors:\n  fill.with.offset_m: [0.4]\nmetrics: markers\n")
    abl_o = load_ablation(other, trials=stores)
    run_ablation(abl_o, RunOptions(out_dir=tmp_path / "out-other"))
    before = {s: set(TrialStore.open(s).nodes()) for s in stores}
    base_nodes = {n for n in before[stores[0]] if "~" not in n}
    assert base_nodes == {"det", "ident", "fill", "an"}

    # 0.25 dropped: its own nodes are stale, nothing else (not the base's, not the other ablation's)
    two = _spec(synth_dir, "abl.yaml", HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1]\nmetrics: markers\n")
    abl2 = load_ablation(two)
    gone = set(abl3.variant("v2").own_nodes())
    assert gone and not gone & set(abl2.union.nodes)
    stale = stale_products(abl2, opts)
    assert {(str(p.store), p.node) for p in stale} == {(s, n) for s in stores for n in gone}
    assert all(p.bytes > 0 and p.plugin for p in stale)

    runner = CliRunner()
    r = runner.invoke(ablate_app, ["ablate", str(two), "--out", str(out), "--plan"])
    assert r.exit_code == 0 and f"{len(stale)} variant product(s) of earlier levels" in r.output, r.output
    r = runner.invoke(ablate_app, ["ablate", str(two), "--out", str(out), "--prune"])
    assert r.exit_code == 0, r.output
    assert "dry run" in r.output and f"{len(stale)} product(s) in 3 store(s)" in r.output
    assert {s: set(TrialStore.open(s).nodes()) for s in stores} == before  # a dry run removes nothing
    r = runner.invoke(ablate_app, ["ablate", str(two), "--out", str(out), "--prune", "--yes"])
    assert r.exit_code == 0, r.output
    assert f"removed {len(stale)} product(s)" in r.output
    for s in stores:
        assert set(TrialStore.open(s).nodes()) == before[s] - gone
        assert TrialStore.open(s).provenance("fill") is not None
    assert stale_products(abl2, opts) == []
    # what stays is complete: the current levels rerun from cache, the other ablation too
    assert {r["status"] for r in run_ablation(abl2, opts).run.results} == {"cached"}
    assert {r["status"] for r in run_ablation(abl_o, RunOptions(out_dir=tmp_path / "out-other")).run.results} == {
        "cached"}
    # --yes alone is refused
    assert runner.invoke(ablate_app, ["ablate", str(two), "--out", str(out), "--yes"]).exit_code == 2


def test_prune_command_keeps_what_the_given_specs_produce(synth_dir: Path, tmp_path: Path,
                                                          ablate_app: typer.Typer) -> None:
    out = tmp_path / "out"
    spec = _spec(synth_dir, "abl.yaml", HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1, 0.25]\nmetrics: markers\n")
    abl = load_ablation(spec)
    run_ablation(abl, RunOptions(out_dir=out))
    stores = sorted(str(p) for p in out.glob("t*.zarr"))
    variant_nodes = {n for n in TrialStore.open(stores[0]).nodes() if "~" in n}
    runner = CliRunner()
    # keeping the ablation itself: nothing to remove
    r = runner.invoke(ablate_app, ["prune", *stores, "--keep", str(spec)])
    assert r.exit_code == 0, r.output
    assert "0 product(s)" in r.output
    # keeping only the base pipeline: every variant product would go (a dry run)
    r = runner.invoke(ablate_app, ["prune", str(out), "--keep", str(synth_dir / "base.yaml")])
    assert r.exit_code == 0, r.output
    assert f"{3 * len(variant_nodes)} product(s) in 3 store(s)" in r.output and "dry run" in r.output
    r = runner.invoke(ablate_app, ["prune", str(out), "--yes"])
    assert r.exit_code == 0, r.output
    for s in stores:  # the base pipeline's products and the source stay
        st = TrialStore.open(s)
        assert set(st.nodes()) == {"det", "ident", "fill", "an"}
        assert all(st.provenance(n) is not None for n in st.nodes())
    # the contract holds below the CLI too
    with pytest.raises(ValueError, match="not a variant product"):
        prune.remove_products([prune.Product(Path(stores[0]), "fill", 1, "kg-shift", None)])
    assert TrialStore.open(stores[0]).provenance("fill") is not None


def test_interrupted_removal_leaves_no_product_in_the_store(synth_dir: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The product is moved out of the store before it is deleted: killed midway, the store
    holds it whole or not at all (the leftover is in the temporary folder runs clean)."""
    out = tmp_path / "out"
    abl = load_ablation(_spec(synth_dir, "abl.yaml", HEAD + "factors:\n  fill.with.offset_m: [0.3]\nmetrics: markers\n"))
    run_ablation(abl, RunOptions(out_dir=out))
    (p, *_rest) = prune.stale_products([out / "t0.zarr"], keep=set())

    def killed(path: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(prune.shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        prune.remove_products([p])
    assert p.node not in TrialStore.open(out / "t0.zarr").nodes()
    monkeypatch.undo()
    from kinegait.store import clean_tmp

    assert clean_tmp(out / "t0.zarr") == 1


def test_prune_table_shows_each_store_by_its_plain_path(tmp_path: Path) -> None:
    """The walk-through: a spec's relative trials were listed as 'pipelines/ablations/../../sim/S01.zarr'."""
    from io import StringIO

    from rich.console import Console

    buf = StringIO()
    p = prune.Product(store=Path("pipelines/ablations/../../sim/S01.zarr"), node="fill~ab12", bytes=2048,
                      plugin="kg-shift@1", finished=None)
    prune.print_products([p], Console(file=buf, width=200), "stale")
    assert "sim/S01.zarr" in buf.getvalue() and ".." not in buf.getvalue(), buf.getvalue()
