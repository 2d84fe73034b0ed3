"""`kinegait ablate`: spec validation, union pipelines with shared prefixes, plans, results and statistics."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.common.gait_metrics import event_scores, match_events, strides_from_events
from scipy import stats
from typer.testing import CliRunner

from kinegait.ablate import load_ablation, plan_ablation, run_ablation
from kinegait.ablate_stats import compare_to_base, holm, mean_ci, wilcoxon_signed_rank
from kinegait.runner import RunOptions
from kinegait.spec import SpecErrors
from kinegait.store import TrialStore

HEAD = "kinegait: 1\nablation: shifts\nbase: base.yaml\ntrials: ['t*.synth.yaml']\n"


def write(d: Path, body: str) -> Path:
    p = d / "abl.yaml"
    p.write_text(body)
    return p


def errors_of(path: Path) -> list[str]:
    with pytest.raises(SpecErrors) as exc:
        load_ablation(path)
    return [str(e) for e in exc.value.errors]


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(("body", "line", "pattern"), [
    (HEAD + "factors:\n  fil: [kg-shift]\nmetrics: markers\n", 6, r"factors\.fil: no node 'fil' in the base pipeline; did you mean 'fill'\?"),
    (HEAD + "factors:\n  fill: [kg-shfit]\nmetrics: markers\n", 6, r"factors\.fill\.0: unknown plugin 'kg-shfit'; did you mean 'kg-shift'\?"),
    (HEAD + "factors:\n  fill: [kg-bright]\nmetrics: markers\n", 6, r"kg-bright is a detect plugin; node 'fill' is a fill node"),
    (HEAD + "factors:\n  fill.with.ofset_m: [0.1]\nmetrics: markers\n", 6, r"no config key 'ofset_m' in kg-shift; did you mean 'offset_m'\?"),
    (HEAD + "factors:\n  fill.with.offset_m: {from: 0.1, to: 0.0, step: 0.1}\nmetrics: markers\n", 6, r"expected from <= to"),
    (HEAD + "factors:\n  fill.with.offset_m: {from: 0.1, til: 0.2, step: 0.1}\nmetrics: markers\n", 6, r"unknown range key"),
    (HEAD + "factors:\n  fill.with.offset_m: [0.1, 0.1]\nmetrics: markers\n", 6, r"duplicate level 0.1"),
    (HEAD + "factors:\n  fill.with.offset_m: [0.1, abc]\nmetrics: markers\n", 6,
     r"factors\.fill\.with\.offset_m: variant v1 \(fill\.with\.offset_m=abc\): stages\.fill\.with\.offset_m"),
    (HEAD + "factors:\n  src: [kg-synth]\nmetrics: markers\n", 6, r"the source cannot be varied"),
    (HEAD + "design: gird\nfactors:\n  fill.with.offset_m: [0.0]\nmetrics: markers\n", 5,
     r"unknown design 'gird'.*did you mean 'grid'\?"),
    (HEAD + "factors:\n  fill.with.offset_m: [0.0]\nmetrics: marker\n", 7, r"unknown metric set 'marker'; did you mean 'markers'\?"),
    (HEAD + "factors:\n  fill.with.offset_m: [0.0]\nmetrics: markers\nbase_variant: {fil.with.offset_m: 0}\n", 8,
     r"base_variant\.fil\.with\.offset_m: not a factor of this ablation; did you mean 'fill\.with\.offset_m'\?"),
    (HEAD + "factors:\n  fill.with.offset_m: [0.0]\nmetrics: markers\nfactor: {}\n", 8,
     r"factor: unknown top-level key; did you mean 'factors'\?"),
    (HEAD + "factors:\n  fill.with.offset_m: [0.0]\nmetrics: {set: markers, nodes: {markers: fil}}\n", 7,
     r"metrics\.nodes\.markers: no node 'fil'"),
])
def test_spec_errors_name_file_line_and_suggest(synth_dir: Path, body: str, line: int, pattern: str) -> None:
    p = write(synth_dir, body)
    errs = errors_of(p)
    hit = [e for e in errs if re.search(pattern, e)]
    assert hit, errs
    assert hit[0].startswith(f"{p}:{line}:"), hit[0]


def test_missing_base_and_trials_are_reported_together(synth_dir: Path) -> None:
    p = write(synth_dir, "kinegait: 1\nablation: x\nbase: nope.yaml\ntrials: ['zz*.yaml']\nfactors: {}\nmetrics: markers\n")
    errs = errors_of(p)
    assert any(e.startswith(f"{p}:3:") and "base pipeline nope.yaml not found" in e for e in errs), errs
    assert any(e.startswith(f"{p}:4:") and "no files match" in e for e in errs), errs
    assert any("factors: expected a mapping" in e for e in errs), errs


def test_invalid_base_pipeline_errors_point_into_the_base_file(synth_dir: Path) -> None:
    (synth_dir / "base.yaml").write_text((synth_dir / "base.yaml").read_text().replace("kg-collect", "kg-colect"))
    errs = errors_of(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0]\nmetrics: markers\n"))
    assert any(e.startswith(f"{synth_dir / 'base.yaml'}:6:") and "did you mean 'kg-collect'" in e for e in errs), errs


# ------------------------------------------------------------------------------ union pipeline
def test_only_the_varied_node_and_its_downstream_get_suffixes(synth_dir: Path) -> None:
    abl = load_ablation(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1, 0.2]\nmetrics: markers\n"))
    assert [v.id for v in abl.variants] == ["base", "v1", "v2"]
    assert abl.base_variant.choices == {"fill.with.offset_m": 0.1}  # the base pipeline's own choice
    v1, v2 = abl.variant("v1"), abl.variant("v2")
    assert {k: v for k, v in v1.nodes.items() if k not in ("fill", "an")} == {"src": "src", "det": "det", "ident": "ident"}
    assert re.fullmatch(r"fill~[0-9a-f]{8}", v1.nodes["fill"]) and re.fullmatch(r"an~[0-9a-f]{8}", v1.nodes["an"])
    assert v1.label == "fill.with.offset_m=0.0"
    u = abl.union
    assert set(u.order) == {"src", "det", "ident", "fill", "an", *v1.own_nodes(), *v2.own_nodes()}
    assert len(u.order) == 9
    assert u.nodes[v2.nodes["an"]].inputs == {"markers": (v2.nodes["fill"], "markers")}
    assert u.nodes[v2.nodes["fill"]].inputs == {"markers": ("ident", "markers")}
    assert u.nodes[v2.nodes["fill"]].config.offset_m == 0.2
    # ids depend on the definition only: adding and reordering levels renames nothing
    again = load_ablation(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.2, 0.3, 0.1, 0.0]\n"
                                "metrics: markers\n"))
    ids = {v.choices["fill.with.offset_m"]: v.nodes["an"] for v in again.variants}
    assert ids[0.0] == v1.nodes["an"] and ids[0.2] == v2.nodes["an"] and ids[0.1] == "an"


def test_identical_nodes_of_different_variants_are_created_once(synth_dir: Path) -> None:
    abl = load_ablation(write(synth_dir, HEAD + "factors:\n  ident.with.n_markers: [2, 3]\n"
                              "  fill.with.offset_m: [0.0, 0.1]\nmetrics: markers\n"))
    assert len(abl.variants) == 4
    idents = {v.id: v.nodes["ident"] for v in abl.variants}
    two = [v for v in abl.variants if v.choices["ident.with.n_markers"] == 2]
    assert len({v.nodes["ident"] for v in two}) == 1 and idents["base"] == "ident"
    assert len([n for n in abl.union.order if n.startswith("ident")]) == 2


def test_one_at_a_time_varies_each_factor_alone(synth_dir: Path) -> None:
    abl = load_ablation(write(synth_dir, HEAD + "design: one-at-a-time\nfactors:\n  ident.with.n_markers: [1, 2, 3]\n"
                              "  fill.with.offset_m: {from: 0.0, to: 0.3, step: 0.1}\nmetrics: markers\n"))
    # base (3 markers, 0.1) + 2 other n_markers + 3 other offsets
    assert len(abl.variants) == 6
    assert all(len(v.changed) == 1 for v in abl.variants[1:])
    assert sorted(v.choices["fill.with.offset_m"] for v in abl.variants if "fill.with.offset_m" in v.changed) == \
        [0.0, 0.2, 0.3]


def test_plugin_swap_keeps_only_settings_the_new_plugin_knows(walker_dir: Path) -> None:
    p = walker_dir / "abl.yaml"
    p.write_text("kinegait: 1\nablation: f\nbase: mocap.yaml\ntrials: ['w*.npz']\nfactors:\n"
                 "  fill: [bezier, linear]\nmetrics: gait\n")
    abl = load_ablation(p)
    assert abl.dropped == ["report"]
    lin = abl.variant("v1")
    node = abl.union.nodes[lin.nodes["fill"]]
    assert node.plugin.name == "linear" and node.config.max_gap_s == 0.3  # carried from the base's with:
    assert lin.own_nodes() == [lin.nodes["fill"], lin.nodes["events"], lin.nodes["analyze"]]
    assert abl.union.nodes[lin.nodes["analyze"]].inputs == {"markers": (lin.nodes["fill"], "markers"),
                                                            "events": (lin.nodes["events"], "events")}


# ------------------------------------------------------------------------------ running
def test_run_shares_prefix_measures_against_base_and_reruns_cached(synth_dir: Path, tmp_path: Path) -> None:
    abl = load_ablation(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1, 0.25]\nmetrics: markers\n"))
    opts = RunOptions(out_dir=tmp_path / "out", chunk_frames=8)
    pl = plan_ablation(abl, opts)
    tot = pl["total"]
    assert tot["union_tasks"] == 3 * 8 and tot["tasks_without_sharing"] == 3 * 3 * 4
    v1 = next(r for r in pl["variants"] if r["variant"] == "v1")
    assert v1["shared_nodes"] == ["det", "ident"] and v1["new_nodes"] == abl.variant("v1").own_nodes()
    assert v1["tasks_shared"] == 6 and v1["tasks_new"] == 6

    res = run_ablation(abl, opts)
    assert res.run.failures == [] and res.failures == []
    ran = [(r["trial"], r["node"]) for r in res.run.results if r["status"] == "ran"]
    assert sorted(n for t, n in ran if t == "t0") == sorted(abl.union.order)
    rows = {(r["trial"], r["variant"], r["metric"]): r for r in res.rows}
    assert len(res.rows) == 3 * 2 * 2  # trials x non-base variants x metrics
    for t in ("t0", "t1", "t2"):
        assert rows[(t, "v1", "marker_rms_diff_m")]["value"] == pytest.approx(0.1, abs=1e-9)
        assert rows[(t, "v2", "marker_rms_diff_m")]["value"] == pytest.approx(0.15, abs=1e-9)
        assert rows[(t, "v1", "marker_rms_diff_m")]["reference"] == "base"
        assert rows[(t, "v1", "found_fraction_diff")]["value"] == 0.0
    assert rows[("t1", "v1", "marker_rms_diff_m")]["subject"] == "S1"
    # the files: parquet equals csv, html self-contained with plots
    import pyarrow.parquet as pq

    tab = pq.read_table(res.files["results.parquet"]).to_pylist()
    with res.files["results.csv"].open() as f:
        rows_csv = list(csv.DictReader(f))
    assert len(tab) == len(rows_csv) == len(res.rows)
    assert [r["metric"] for r in tab] == [r["metric"] for r in rows_csv]
    assert float(rows_csv[0]["value"]) == pytest.approx(tab[0]["value"])
    page = res.files["report.html"].read_text()
    assert "data:image/png;base64," in page and "<script" not in page and "http" not in page.replace(
        "http-equiv", "")
    summ = {(s["variant"], s["metric"]): s for s in res.summary}
    assert summ[("v2", "marker_rms_diff_m")]["n"] == 3
    assert summ[("v2", "marker_rms_diff_m")]["mean"] == pytest.approx(0.15)

    again = run_ablation(abl, opts)
    assert {r["status"] for r in again.run.results} == {"cached"}
    assert plan_ablation(abl, opts)["total"]["to_run"] == 0
    # a new level adds only its own nodes
    abl2 = load_ablation(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1, 0.25, 0.3]\n"
                               "metrics: markers\n"))
    assert plan_ablation(abl2, opts)["total"]["to_run"] == 3 * 2


def test_gait_metrics_against_truth_on_walker_trials(walker_dir: Path, tmp_path: Path) -> None:
    p = walker_dir / "abl.yaml"
    p.write_text("kinegait: 1\nablation: f\nbase: mocap.yaml\ntrials: ['w*.npz']\nfactors:\n"
                 "  fill: [bezier, linear]\n  events: [events-gradient, events-zeni]\nmetrics: gait\n")
    abl = load_ablation(p)
    res = run_ablation(abl, RunOptions(out_dir=tmp_path / "out"))
    assert res.run.failures == [] and res.failures == []
    by = {(r["trial"], r["variant"], r["metric"]): r for r in res.rows}
    metrics = {r["metric"] for r in res.rows}
    assert {"event_f1", "hs_timing_abs_error_s", "to_timing_abs_error_s", "stride_time_abs_error_s",
            "stance_abs_error_pct", "knee_rmse_deg"} <= metrics
    assert all(r["reference"] == "truth" for r in res.rows)
    # the walker's events are exact: the paper's detector finds nearly all within 50 ms
    for t in ("w0", "w1", "w2", "w3"):
        assert by[(t, "base", "event_f1")]["value"] > 0.8
        assert by[(t, "base", "hs_timing_abs_error_s")]["value"] < 0.05
        st = by[(t, "base", "stride_time_abs_error_s")]
        assert st["measured"] == pytest.approx(st["expected"], abs=0.03) and st["value"] == pytest.approx(
            abs(st["measured"] - st["expected"]))
        assert by[(t, "base", "knee_rmse_deg")]["value"] < 5.0
    comp = [c for c in res.comparisons if c["metric"] == "event_f1"]
    assert {c["variant"] for c in comp} == {"v1", "v2", "v3"} and all(c["n_pairs"] == 4 for c in comp)
    assert "Bland-Altman" in res.files["report.html"].read_text()


# ------------------------------------------------------------------------------ statistics and metric functions
def test_mean_ci_matches_scipy() -> None:
    x = [1.0, 2.0, 4.0, 7.0]
    m, sd, lo, hi = mean_ci(x)
    ref = stats.t.interval(0.95, 3, loc=np.mean(x), scale=stats.sem(x))
    assert m == pytest.approx(3.5) and sd == pytest.approx(np.std(x, ddof=1))
    assert (lo, hi) == pytest.approx(ref)
    assert mean_ci([2.0])[1:] == (None, None, None)


def test_holm_and_wilcoxon() -> None:
    assert holm([0.01, 0.04, 0.03, None]) == pytest.approx([0.03, 0.06, 0.06, None])
    w, p, r = wilcoxon_signed_rank(np.array([1.0, 2.0, 3.0, -0.5, 4.0, 5.0]))
    ref = stats.wilcoxon([1.0, 2.0, 3.0, -0.5, 4.0, 5.0])
    assert p == pytest.approx(ref.pvalue) and w == ref.statistic
    assert r == pytest.approx((20 - 1) / 21)  # ranks: |-0.5| is rank 1 of 21
    assert wilcoxon_signed_rank(np.zeros(4)) == (None, 1.0, 0.0)


def test_compare_to_base_pairs_trials_and_corrects() -> None:
    rows = []
    for i in range(8):
        rows.append({"trial": f"t{i}", "variant": "base", "metric": "err", "value": 1.0 + 0.01 * i, "reference": "truth"})
        rows.append({"trial": f"t{i}", "variant": "v1", "metric": "err", "value": 2.0 + 0.02 * i, "reference": "truth"})
        rows.append({"trial": f"t{i}", "variant": "v2", "metric": "err", "value": 1.0 + 0.01 * i, "reference": "truth"})
    rows.append({"trial": "t9", "variant": "v1", "metric": "err", "value": 9.0, "reference": "truth"})  # unpaired
    c = {x["variant"]: x for x in compare_to_base(rows, "base")}
    assert c["v1"]["n_pairs"] == 8 and c["v1"]["mean_diff"] == pytest.approx(1.035)
    assert c["v1"]["rank_biserial"] == 1.0 and c["v1"]["p"] == pytest.approx(stats.wilcoxon(
        [1.0 + 0.01 * i for i in range(8)]).pvalue)
    assert c["v1"]["p_holm"] == pytest.approx(2 * c["v1"]["p"]) and c["v1"]["significant"]
    assert c["v2"]["mean_diff"] == 0 and c["v2"]["p"] == 1.0 and not c["v2"]["significant"]


def test_event_matching_scores() -> None:
    truth = [{"side": "R", "kind": "heel_strike", "time_s": 1.0}, {"side": "R", "kind": "toe_off", "time_s": 1.6},
             {"side": "L", "kind": "heel_strike", "time_s": 1.5}]
    det = [{"side": "R", "kind": "heel_strike", "time_s": 1.02}, {"side": "R", "kind": "heel_strike", "time_s": 1.05},
           {"side": "L", "kind": "heel_strike", "time_s": 1.9}, {"side": "R", "kind": "toe_off", "time_s": 1.58}]
    pairs = match_events(det, truth)
    assert [d["time_s"] if d else None for _, d in pairs] == [1.02, None, 1.58]
    sc = event_scores(det, truth)
    assert sc["precision"] == pytest.approx(2 / 4) and sc["recall"] == pytest.approx(2 / 3)
    assert sc["f1"] == pytest.approx(2 * 2 / 7)
    assert sc["heel_strike_abs_error_s"] == pytest.approx(0.02) and sc["toe_off_abs_error_s"] == pytest.approx(0.02)
    ev = [{"side": "R", "kind": k, "time_s": t} for k, t in (("heel_strike", 0.0), ("toe_off", 0.66), ("heel_strike", 1.1))]
    (s,) = strides_from_events(ev)
    assert s["duration_s"] == pytest.approx(1.1) and s["stance_pct"] == pytest.approx(60.0)


# ------------------------------------------------------------------------------ CLI
def test_cli_plan_run_and_spec_errors(synth_dir: Path, tmp_path: Path, ablate_app: typer.Typer) -> None:
    p = write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1]\nmetrics: markers\n")
    runner = CliRunner()
    out = tmp_path / "o"
    r = runner.invoke(ablate_app, ["ablate", str(p), "--plan", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert ", ".join(load_ablation(p).variant("v1").own_nodes()) in r.output
    assert "without sharing: 24 tasks" in r.output
    r = runner.invoke(ablate_app, ["ablate", str(p), "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert (out / "results.parquet").is_file() and (out / "report.html").is_file()
    bad = write(synth_dir, HEAD + "factors:\n  fil.with.offset_m: [0.0]\nmetrics: markers\n")
    r = runner.invoke(ablate_app, ["ablate", str(bad), "--plan"])
    assert r.exit_code == 2 and f"{bad}:6:" in r.output and "did you mean 'fill'" in r.output
    r = runner.invoke(ablate_app, ["ablate", str(p), "--scheduler", "mpi"])
    assert r.exit_code == 2
    # QA: --out naming a file ended in a FileExistsError traceback (the ledger was written first)
    (tmp_path / "notes.txt").write_text("x")
    p = write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1]\nmetrics: markers\n")  # (bad replaced it)
    r = runner.invoke(ablate_app, ["ablate", str(p), "--out", str(tmp_path / "notes.txt"), "-q"])
    assert r.exit_code == 2 and "exists and is not a folder" in r.output, r.output
    assert not isinstance(r.exception, FileExistsError)
    assert (tmp_path / "notes.txt").read_text() == "x"


def test_trial_failure_is_reported_and_the_rest_measured(synth_dir: Path, tmp_path: Path) -> None:
    (synth_dir / "t9bad.synth.yaml").write_text("n_frames: [oops]\n")
    abl = load_ablation(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0]\nmetrics: markers\n"))
    res = run_ablation(abl, RunOptions(out_dir=tmp_path / "out"))
    assert {f["trial"] for f in res.run.failures} == {"t9bad"}
    assert {f["trial"] for f in res.failures} == {"t9bad"}
    assert {r["trial"] for r in res.rows} == {"t0", "t1", "t2"}
    assert TrialStore.is_store(tmp_path / "out" / "t0.zarr")


def test_provided_paper_vs_alternatives_spec_validates(tmp_path: Path) -> None:
    from kinegait.registry import registry
    from kinegait.trial import TrialInfo

    needed = ["kernel-cluster", "fixed-threshold", "simple-blob", "subject-model", "tracking", "linear",
              "cubic-spline", "rigid-segment", "events-zeni", "events-desailly", "events-oconnor", "walkway-roi"]
    missing = [n for n in needed if registry.try_get(n)[0] is None]
    if missing:
        pytest.skip(f"plugins not installed: {missing}")
    store = tmp_path / "s.zarr"
    with TrialStore.create(store, TrialInfo(trial_id="s")):
        pass
    spec = Path(__file__).resolve().parents[2] / "pipelines" / "ablations" / "paper-vs-alternatives.yaml"
    abl = load_ablation(spec, trials=[str(store)])
    assert abl.design == "one-at-a-time" and len(abl.variants) == 13 and abl.metrics.set == "gait"
    assert abl.base_variant.choices == {"detect": "kernel-cluster", "identify.with.depth_method": "sphere-centre",
                                        "identify.with.lateral_median_s": 0.15, "identify": "subject-model",
                                        "fill": "bezier", "events": "events-gradient"}
    ev = next(v for v in abl.variants if v.changed == {"events": "events-zeni"})
    assert [n.split("~")[0] for n in ev.own_nodes()] == ["events", "analyze"]
    assert abl.dropped == ["report"]


def test_markers_against_truth_when_the_trial_has_it(synth_dir: Path, tmp_path: Path) -> None:
    import numpy as np

    abl = load_ablation(write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.1, 0.4]\nmetrics: markers\n"))
    opts = RunOptions(out_dir=tmp_path / "out")
    run_ablation(abl, opts)
    for t in ("t0", "t1", "t2"):  # truth = the base variant's markers shifted by 0.1 m in X
        s = TrialStore.open(tmp_path / "out" / f"{t}.zarr", mode="r+")
        m = s.read_product("fill", "markers")
        pos = np.array(m.position_m)
        pos[..., 0] += 0.1
        g = s.group("truth")
        g.create_array("marker_position_m", data=pos, overwrite=True)
        g.attrs["labels"] = list(m.labels)
    res = run_ablation(abl, opts)
    assert {r["status"] for r in res.run.results} == {"cached"}
    rmse = {(r["trial"], r["variant"]): r["value"] for r in res.rows if r["metric"] == "marker_rmse_m"}
    assert all(r["reference"] == "truth" for r in res.rows)
    for t in ("t0", "t1", "t2"):
        assert rmse[(t, "base")] == pytest.approx(0.1) and rmse[(t, "v1")] == pytest.approx(0.2)
    (c,) = [c for c in res.comparisons if c["metric"] == "marker_rmse_m"]
    assert c["compared_to"] == "base" and c["mean_diff"] == pytest.approx(0.1) and c["n_pairs"] == 3


def test_gait_reports_compared_with_the_base_variant() -> None:
    from kinegait.stages.common.gait_metrics import compare_reports

    ev = [{"side": s, "kind": k, "time_s": t + (0.55 if s == "L" else 0.0)}
          for s in "LR" for k, t in (("heel_strike", 0.2), ("toe_off", 0.86), ("heel_strike", 1.3))]
    base = {"events": ev, "steps": [{"side": "L", "start_s": 0.2, "end_s": 0.75, "length_m": 0.6}],
            "strides": [{"side": "R", "start_s": 0.2, "end_s": 1.3, "length_m": 1.2, "duration_s": 1.1,
                         "stance_pct": 60.0}]}
    mine = {**base, "events": [{**e, "time_s": e["time_s"] + 0.02} for e in ev],
            "steps": [{"side": "L", "start_s": 0.2, "end_s": 0.75, "length_m": 0.65}]}
    rows = {r["metric"]: r for r in compare_reports(mine, base["events"], base["steps"], base["strides"], None, "base")}
    assert all(r["reference"] == "base" for r in rows.values())
    assert rows["event_agreement_f1"]["value"] == 1.0
    assert rows["hs_timing_abs_diff_s"]["value"] == pytest.approx(0.02)
    assert rows["step_length_abs_diff_m"]["value"] == pytest.approx(0.05)
    assert rows["stride_length_abs_diff_m"]["value"] == 0.0 and "knee_rms_diff_deg" not in rows


def test_cli_plan_verbose_says_why_each_task_runs(synth_dir: Path, tmp_path: Path, ablate_app: typer.Typer) -> None:
    """The walk-through: --plan only counted the tasks to run per variant; nothing said why."""
    p = write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1]\nmetrics: markers\n")
    runner = CliRunner()
    out = tmp_path / "o"
    assert runner.invoke(ablate_app, ["ablate", str(p), "--out", str(out), "-q"]).exit_code == 0
    r = runner.invoke(ablate_app, ["ablate", str(p), "--plan", "--out", str(out), "-v"])
    assert r.exit_code == 0 and "tasks to run: none (every task is cached)" in r.output, r.output
    # the run's progress counts the sources too: the plan names them beside its task count
    assert "besides 3 source task(s) (0 to import)" in r.output, r.output
    p = write(synth_dir, HEAD + "factors:\n  fill.with.offset_m: [0.0, 0.1, 0.2]\nmetrics: markers\n")
    new = load_ablation(p).variant("v2").own_nodes()
    r = runner.invoke(ablate_app, ["ablate", str(p), "--plan", "--out", str(out), "-v"], terminal_width=200)
    assert r.exit_code == 0, r.output
    rows = [ln for ln in r.output.splitlines() if ln.startswith("│ t")]
    assert rows and {ln.split("│")[2].strip() for ln in rows} == set(new), r.output
    assert all(ln.split("│")[3].strip() == "v2" and ln.split("│")[4].strip() == "missing" for ln in rows), r.output
