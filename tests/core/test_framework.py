"""Stores, registry and plugin discovery, spec composition, CLI, schemas, cohorts, contracts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from kinegait.artifacts import Markers
from kinegait.cli import get_app
from kinegait.cohort import CohortError, read_manifest, resolve_trials
from kinegait.registry import PluginError, Registry, registry
from kinegait.spec import SpecErrors, load_pipeline
from kinegait.store import StoreError, TrialStore
from kinegait.testing import check_config_contract, check_run_contract
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


# ------------------------------------------------------------------ stores
def test_store_create_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "a.zarr"
    with pytest.raises(RuntimeError), TrialStore.create(path, TrialInfo(trial_id="a")) as s:
        s.frames_writer().append(np.zeros((5, 424, 512)), np.zeros((5, 424, 512)), np.arange(5))
        raise RuntimeError("import failed half-way")
    assert not path.exists()
    assert not (tmp_path / ".kinegait-tmp").exists()  # nothing left, not even the empty folder


def test_no_empty_temporary_folder_is_left(tmp_path: Path) -> None:
    """QA: an empty .kinegait-tmp/ was left beside the stores after every import and run."""
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import pipeline_from_dict

    with TrialStore.create(tmp_path / "b.zarr", TrialInfo(trial_id="b")) as s:
        s.frames_writer().append(np.zeros((3, 424, 512)), np.zeros((3, 424, 512)), np.arange(3))
    assert TrialStore.is_store(tmp_path / "b.zarr") and not (tmp_path / ".kinegait-tmp").exists()
    (tmp_path / "a.synth.yaml").write_text("n_frames: 4\n")
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "kg-synth"}, "d": {"use": "kg-bright"}}})
    res = run_pipeline(p, resolve_trials([str(tmp_path / "a.synth.yaml")]), RunOptions(out_dir=tmp_path / "o"))
    assert not res.failures and TrialStore.open(tmp_path / "o" / "a.zarr").provenance("d") is not None
    assert not (tmp_path / "o" / ".kinegait-tmp").exists()
    # another store's product being written there is left alone, and so is the folder
    busy = tmp_path / "o" / ".kinegait-tmp" / "other.zarr.d.x"
    busy.mkdir(parents=True)
    run_pipeline(p, resolve_trials([str(tmp_path / "a.synth.yaml")]), RunOptions(out_dir=tmp_path / "o", force=True))
    assert busy.is_dir()


def test_frames_writer_streams_blocks_and_hashes_content(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    ir = rng.integers(0, 65535, (70, 424, 512), dtype=np.uint16)
    depth = rng.integers(0, 4500, (70, 424, 512), dtype=np.uint16)
    ts = np.arange(70, dtype=np.int64) * 33333
    keys = []
    for block in (7, 70):
        path = tmp_path / f"b{block}.zarr"
        with TrialStore.create(path, TrialInfo(trial_id="b")) as s:
            w = s.frames_writer()
            for a in range(0, 70, block):
                w.append(ir[a:a + block], depth[a:a + block], ts[a:a + block])
        s = TrialStore.open(path)
        f = s.read_frames(lazy=False)
        assert np.array_equal(f.ir, ir) and np.array_equal(f.depth, depth) and np.array_equal(f.timestamp_us, ts)
        assert s.n_frames == 70
        keys.append(s.frames_key)
    assert keys[0] == keys[1], "the content key must not depend on how frames were blocked"


def test_frames_are_read_only(tmp_path: Path) -> None:
    path = tmp_path / "c.zarr"
    with TrialStore.create(path, TrialInfo(trial_id="c")) as s:
        s.frames_writer().append(np.zeros((2, 424, 512)), np.zeros((2, 424, 512)), np.arange(2))
    f = TrialStore.open(path).read_frames(range(0, 2))
    with pytest.raises(ValueError, match="read-only"):
        f.ir[0, 0, 0] = 1


def test_opening_a_non_store_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match=r"nothing\.zarr: not a trial store"):
        TrialStore.open(tmp_path / "nothing.zarr")
    d = tmp_path / "other.zarr"
    d.mkdir()
    (d / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}))
    with pytest.raises(StoreError, match=r"other\.zarr/zarr\.json: not a kinegait trial store"):
        TrialStore.open(d)


def test_artifact_validation_names_the_problem() -> None:
    with pytest.raises(ValueError, match=r"expected 3 dims \('frame', 'marker', 'xyz'\)"):
        Markers(labels=[], time_s=np.zeros(2), position_m=np.zeros((2, 3)), centroid_px=np.zeros((2, 0, 2)),
                confidence=np.zeros((2, 0)), filled=np.zeros((2, 0), bool), valid=np.zeros(2, bool))


# ------------------------------------------------------------------ registry / discovery
def test_third_party_plugin_package_is_discovered_through_entry_points() -> None:
    names = registry.names()
    assert {"kg-synth", "kg-bright", "trial-store"} <= set(names)
    assert registry.dist_of("kg-bright") == "kgtest"
    assert registry.get("kg-bright").__module__ == "kgtest.plugins"


def test_broken_plugin_fails_only_when_used() -> None:
    reg = Registry()
    assert "kg-broken" in reg.names()
    with pytest.raises(PluginError, match=r"kg-broken.*failed to load.*kgtest_missing_dependency"):
        reg.get("kg-broken")
    assert reg.get("kg-synth").name == "kg-synth"


def test_stages_list_flags_broken_plugins_and_still_works() -> None:
    res = runner.invoke(get_app(), ["stages", "list"])
    assert res.exit_code == 0, res.output
    assert "BROKEN" in res.output and "kg-broken" in res.output
    assert "kg-bright" in res.output and "trial-store" in res.output


def test_stages_show_describes_config_and_ports() -> None:
    res = runner.invoke(get_app(), ["stages", "show", "kg-shift"])
    assert res.exit_code == 0, res.output
    assert "offset_m" in res.output and "offset added to X, m" in res.output and "markers" in res.output
    res = runner.invoke(get_app(), ["stages", "show", "kg-shfit"])
    assert res.exit_code == 2 and "did you mean 'kg-shift'" in res.output


def test_plugin_from_yaml_in_a_fresh_process(tmp_path: Path) -> None:
    """The CLI, as a user runs it, finds the separately installed plugin package."""
    (tmp_path / "t.synth.yaml").write_text("n_frames: 8\n")
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: x\nstages:\n  s: {use: kg-synth}\n  d: {use: kg-bright}\n")
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests" / "plugins")}
    r = subprocess.run([sys.executable, "-m", "kinegait.cli", "run", str(spec), str(tmp_path / "t.synth.yaml"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert TrialStore.open(tmp_path / "o" / "t.zarr").provenance("d")["dist"] == "kgtest"


# ------------------------------------------------------------------ spec composition
def test_extends_deep_merges_and_can_remove_nodes(tmp_path: Path) -> None:
    (tmp_path / "base.yaml").write_text(yaml.safe_dump({"kinegait": 1, "name": "base", "stages": {
        "src": {"use": "kg-synth"}, "det": {"use": "kg-bright", "with": {"threshold_counts": 100, "max_blobs": 4}},
        "ident": {"use": "kg-collect"}, "fill": {"use": "kg-shift"}}}))
    (tmp_path / "child.yaml").write_text("extends: base.yaml\nname: child\nstages:\n"
                                         "  det:\n    with:\n      max_blobs: 6\n  fill: null\n")
    p = load_pipeline(tmp_path / "child.yaml", ["det.with.threshold_counts=200"])
    assert p.name == "child" and "fill" not in p.nodes
    assert p.nodes["det"].config.max_blobs == 6 and p.nodes["det"].config.threshold_counts == 200
    # errors in the child point at the child file, errors in the base at the base file
    (tmp_path / "child.yaml").write_text("extends: base.yaml\nname: child\nstages:\n  det:\n    with:\n      max_blob: 6\n")
    with pytest.raises(SpecErrors) as info:
        load_pipeline(tmp_path / "child.yaml")
    assert f"{tmp_path / 'child.yaml'}:6:7: stages.det.with.max_blob" in str(info.value)


def test_quantity_strings_are_converted_to_the_field_unit(tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("kinegait: 1\nname: u\nstages:\n  s: {use: kg-synth}\n  d: {use: kg-bright}\n  i: {use: kg-collect}\n"
                 "  f: {use: kg-shift, with: {offset_m: 25 mm}}\n")
    assert load_pipeline(f).nodes["f"].config.offset_m == pytest.approx(0.025)


def test_validate_print_shows_the_resolved_spec(tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("kinegait: 1\nname: u\nstages:\n  s: {use: kg-synth}\n  d: {use: kg-bright}\n")
    res = runner.invoke(get_app(), ["validate", str(f), "--print", "--set", "d.with.max_blobs=3"])
    assert res.exit_code == 0, res.output
    resolved = yaml.safe_load(res.output)
    assert resolved["stages"]["d"]["with"] == {"threshold_counts": 60000, "max_blobs": 3, "sleep_s": 0.0}
    assert resolved["stages"]["d"]["inputs"] == {"frames": "s.frames"}


def test_validate_exit_codes(tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("kinegait: 1\nname: u\nstages:\n  s: {use: kg-synth}\n  d: {use: kg-brigt}\n")
    res = runner.invoke(get_app(), ["validate", str(f)])
    assert res.exit_code == 2
    assert "did you mean 'kg-bright'" in res.output and "1 problem in" in res.output


# ------------------------------------------------------------------ cohorts
def test_manifest_columns_reach_the_trial(tmp_path: Path) -> None:
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import pipeline_from_dict

    (tmp_path / "a.synth.yaml").write_text("n_frames: 4\n")
    (tmp_path / "m.csv").write_text("trial,trial_id,subject,condition,visit\na.synth.yaml,p01_v1,p01,post-stroke,1\n")
    trials = resolve_trials([str(tmp_path / "m.csv")])
    assert trials[0].manifest == {"condition": "post-stroke", "visit": "1"}
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "kg-synth"}, "d": {"use": "kg-bright"}}})
    run_pipeline(p, trials, RunOptions(out_dir=tmp_path / "o"))
    info = TrialStore.open(tmp_path / "o" / "p01_v1.zarr").info
    assert info.subject_id == "p01" and info.manifest["condition"] == "post-stroke"
    report = json.loads((tmp_path / "o" / "run-report.json").read_text())
    assert report["trials"][0]["manifest"]["visit"] == "1"


def test_bad_manifest_names_file_and_line(tmp_path: Path) -> None:
    (tmp_path / "m.csv").write_text("trial,subject\nx.zarr,p1\n,p2\n")
    with pytest.raises(CohortError, match=r"m\.csv:3: empty 'trial' value"):
        resolve_trials([str(tmp_path / "m.csv")])
    with pytest.raises(CohortError, match="no such trial store"):
        resolve_trials([str(tmp_path / "missing.zarr")])


def test_misspelt_manifest_columns_get_a_did_you_mean(tmp_path: Path) -> None:
    """A misspelt 'subject' would silently leave every trial's subject 'unknown'; a near miss of
    a known column is refused with its file, line and the column meant. Other columns stay metadata."""
    (tmp_path / "m.csv").write_text("trial,subjct,visit\nx.zarr,p1,1\n")
    with pytest.raises(CohortError, match=r"m\.csv:1: column 'subjct': did you mean 'subject'\?"):
        resolve_trials([str(tmp_path / "m.csv")])
    (tmp_path / "t.csv").write_text("trail,subject\nx.zarr,p1\n")
    with pytest.raises(CohortError, match=r"t\.csv:1: manifest needs a 'trial' column.*did you mean 'trial' for 'trail'"):
        resolve_trials([str(tmp_path / "t.csv")])
    (tmp_path / "m.yaml").write_text("trials:\n  - {trial: x.zarr, subject: p1}\n  - {trial: y.zarr, conditon: pre}\n")
    with pytest.raises(CohortError, match=r"m\.yaml:3: trials\[1\]: column 'conditon': did you mean 'condition'"):
        resolve_trials([str(tmp_path / "m.yaml")])
    (tmp_path / "ok.csv").write_text("trial,subject,walking_aid,side_affected\nx.zarr,p1,cane,L\n")
    (t,) = resolve_trials([str(tmp_path / "ok.csv")])
    assert t.subject_id == "p1" and t.manifest == {"walking_aid": "cane", "side_affected": "L"}


def test_yaml_manifest_errors_name_the_line(tmp_path: Path) -> None:
    """A YAML manifest's problems name file:line as a CSV's do (QA: 'trials[1]' alone had to be counted)."""
    cases = {
        "trials:\n  - trial: a.zarr\n    subject: p1\n  - trial: b.zarr\n    subjct: p2\n":
            r"m\.yaml:5: trials\[1\]: column 'subjct': did you mean 'subject'",
        "- trial: a.zarr\n- tral: b.zarr\n": r"m\.yaml:2: trials\[1\]: expected a mapping with a 'trial' key; "
                                             r"did you mean 'trial' for 'tral'",
        "trials:\n  - trial: a.zarr\n    trial: b.zarr\n": r"m\.yaml:3:5: .*duplicate key",
        "trials:\n  - trial: [a.zarr\n": r"invalid YAML manifest: .*m\.yaml:3:1: invalid YAML",
        "trials:\n  - trial: a.zarr\n  - trial: b.zarr\n    visit_date: 3/4/2026\n":
            r"m\.yaml:3: trials\[1\]: visit_date '3/4/2026': expected a date as YYYY-MM-DD",
    }
    for text, pattern in cases.items():
        (tmp_path / "m.yaml").write_text(text)
        with pytest.raises(CohortError, match=pattern):
            read_manifest(tmp_path / "m.yaml")


def test_manifest_rows_with_extra_cells_and_missing_trials_name_their_line(tmp_path: Path) -> None:
    """QA: a row with more cells than the header lost the extras silently (plan exit 0); a missing
    trial was named without the manifest row that lists it."""
    from kinegait.runner import RunOptions, plan_pipeline
    from kinegait.spec import pipeline_from_dict

    (tmp_path / "m.csv").write_text("trial,subject\na.synth.yaml,p1\nb.synth.yaml,p2,post-stroke\n")
    with pytest.raises(CohortError, match=r"m\.csv:3: 3 cells for the header's 2 columns \(extra 'post-stroke'\)"):
        resolve_trials([str(tmp_path / "m.csv")])
    (tmp_path / "a.synth.yaml").write_text("n_frames: 4\n")
    (tmp_path / "m.csv").write_text("trial,subject\na.synth.yaml,p1\ngone.synth.yaml,p2\n")
    trials = resolve_trials([str(tmp_path / "m.csv")])
    assert [t.where for t in trials] == [f"{tmp_path / 'm.csv'}:2", f"{tmp_path / 'm.csv'}:3"]
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "kg-synth"}, "d": {"use": "kg-bright"}}})
    rows = plan_pipeline(p, trials, RunOptions(out_dir=tmp_path / "o"))
    (err,) = [r for r in rows if r["status"] == "error"]
    assert err["reason"].startswith(f"{tmp_path / 'm.csv'}:3: ") and "no such file or folder" in err["reason"]


# ------------------------------------------------------------------ schemas
def test_committed_schemas_are_up_to_date(tmp_path: Path) -> None:
    from kinegait.schema import export_all

    written = export_all(tmp_path)
    for p in written:
        committed = REPO / "data_schema" / p.name
        assert committed.is_file(), f"{committed} missing: run 'kinegait schema export'"
        assert committed.read_text() == p.read_text(), f"{committed} is stale: run 'kinegait schema export'"


def test_pipeline_schema_checks_plugin_configs() -> None:
    from kinegait.schema import pipeline_schema

    sch = pipeline_schema()
    conds = sch["$defs"]["stage"]["allOf"]
    uses = [c["if"]["properties"]["use"]["const"] for c in conds]
    assert "trial-store" in uses and "kg-bright" not in uses  # only kinegait's own plugins


# ------------------------------------------------------------------ contracts of every registered stage
@pytest.mark.parametrize("name", [n for n in registry.names() if n != "kg-broken"])
def test_every_registered_stage_meets_the_contract(name: str, tmp_path: Path) -> None:
    cls = registry.get(name)
    check_config_contract(cls)
    check_run_contract(cls, tmp_path)


def test_provenance_command_explains_products(tmp_path: Path) -> None:
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import pipeline_from_dict

    (tmp_path / "a.synth.yaml").write_text("n_frames: 4\n")
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "kg-synth"},
                                                                   "d": {"use": "kg-bright", "with": {"max_blobs": 2}}}})
    run_pipeline(p, resolve_trials([str(tmp_path / "a.synth.yaml")]), RunOptions(out_dir=tmp_path / "o"))
    res = runner.invoke(get_app(), ["provenance", str(tmp_path / "o" / "a.zarr"), "d", "--json"])
    assert res.exit_code == 0, res.output
    prov = json.loads(res.output)["d"]
    assert prov["plugin"] == "kg-bright" and prov["config"]["max_blobs"] == 2 and prov["reason"] == "missing"
    assert prov["inputs"] == {"frames": {"node": "s", "port": "frames"}}
    # a typo'd node is an error, not an empty answer
    res = runner.invoke(get_app(), ["provenance", str(tmp_path / "o" / "a.zarr"), "dd"])
    assert res.exit_code == 2 and "no product of node 'dd'" in res.output and "did you mean 'd'" in res.output
    # QA: a store without products printed an empty table, exit 0
    bare = _tiny_store(tmp_path / "bare.zarr", TrialInfo(trial_id="bare"))
    res = runner.invoke(get_app(), ["provenance", bare])
    assert res.exit_code == 1 and "no products yet" in _flat(res.output)
    # QA: 'plan --from' with a typo said "no such node." and nothing else
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: m\nstages:\n  s: {use: kg-synth}\n  detect: {use: kg-bright}\n")
    res = runner.invoke(get_app(), ["plan", str(spec), str(tmp_path / "a.synth.yaml"), "--from", "detct"])
    assert res.exit_code == 2 and "did you mean 'detect'" in _flat(res.output) and "nodes: s, detect" in _flat(res.output)


def test_stages_list_refuses_an_unknown_kind() -> None:
    res = runner.invoke(get_app(), ["stages", "list", "--kind", "detct"])
    assert res.exit_code == 2 and "no such stage kind" in res.output and "did you mean 'detect'" in res.output
    res = runner.invoke(get_app(), ["stages", "list", "--kind", "detect"])
    assert res.exit_code == 0 and "kg-bright" in res.output and "trial-store" not in res.output


def test_run_refuses_zero_workers(tmp_path: Path) -> None:
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: m\nstages:\n  s: {use: kg-synth}\n  d: {use: kg-bright}\n")
    (tmp_path / "a.synth.yaml").write_text("n_frames: 4\n")
    res = runner.invoke(get_app(), ["run", str(spec), str(tmp_path / "a.synth.yaml"), "--workers", "0",
                                    "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--workers 0: must be >= 1" in res.output
    assert not (tmp_path / "o").exists()


def test_stages_check_flags_the_broken_plugin() -> None:
    res = runner.invoke(get_app(), ["stages", "check"])
    assert res.exit_code == 1
    assert "BROKEN plugin 'kg-broken'" in res.output and "1 broken" in res.output


def test_editor_schema_accepts_the_shipped_pipelines_and_rejects_a_typo() -> None:
    import jsonschema

    schema = json.loads((REPO / "data_schema" / "pipeline.schema.json").read_text())
    for spec_file in sorted((REPO / "pipelines").glob("*.yaml")):
        jsonschema.validate(yaml.safe_load(spec_file.read_text()), schema)
    bad = yaml.safe_load((REPO / "pipelines" / "paper.yaml").read_text())
    node = next(n for n, b in bad["stages"].items() if b["use"] == "bezier")
    bad["stages"][node]["with"] = {"max_gap_ms": 300}
    with pytest.raises(jsonschema.ValidationError, match="max_gap_ms"):
        jsonschema.validate(bad, schema)


def test_editor_schema_accepts_quantities_of_the_fields_unit() -> None:
    """``max_gap_s: 300 ms`` (the README's example) is a valid spec, so the editor schema takes it;
    a quantity of another dimension is refused there too."""
    import jsonschema

    schema = json.loads((REPO / "data_schema" / "pipeline.schema.json").read_text())
    spec = yaml.safe_load((REPO / "pipelines" / "paper.yaml").read_text())
    spec["stages"]["fill"]["with"] = {"max_gap_s": "300 ms"}
    spec["stages"]["detect"]["with"] = {"marker_diameter_m": "25 MM", "max_window_half_px": "8 px"}
    jsonschema.validate(spec, schema)
    from kinegait.spec import pipeline_from_dict

    assert pipeline_from_dict(spec).nodes["fill"].config.max_gap_s == pytest.approx(0.3)  # kinegait takes it too
    spec["stages"]["fill"]["with"] = {"max_gap_s": "3 mm"}
    with pytest.raises(jsonschema.ValidationError, match="3 mm"):
        jsonschema.validate(spec, schema)
    # a field that must not be negative refuses a negative quantity, as its config does (the review)
    spec["stages"]["fill"]["with"] = {"max_gap_s": "-5 ms"}
    with pytest.raises(jsonschema.ValidationError, match="-5 ms"):
        jsonschema.validate(spec, schema)
    with pytest.raises(SpecErrors):
        pipeline_from_dict(spec)
    # a union whose branches differ keeps the sign (every branch must refuse negatives)
    from kinegait.schema import _accept_quantities

    sch = {"properties": {"a_s": {"anyOf": [{"type": "number", "minimum": 0}, {"type": "number", "maximum": -1}]},
                          "b_s": {"anyOf": [{"type": "number", "exclusiveMinimum": 0}, {"type": "null"}]}}}
    _accept_quantities(sch)
    pats = {k: v["anyOf"][-1]["pattern"] for k, v in sch["properties"].items()}
    assert pats["a_s"].startswith(r"^\s*[-+]?") and pats["b_s"].startswith(r"^\s*[+]?"), pats


def _tiny_store(path: Path, info: TrialInfo) -> str:
    ir = np.zeros((2, 424, 512), np.uint16)
    ir[:, 100:105, 100:105] = 65535
    with TrialStore.create(path, info) as s:
        s.frames_writer().append(ir, np.full((2, 424, 512), 2000, np.uint16), np.arange(2, dtype=np.int64) * 33333)
    return str(path)


def test_manifest_columns_reach_a_given_trial_store(tmp_path: Path) -> None:
    """A manifest listing existing trial stores: its columns and subject reach the store's facts (so
    the reports and cache keys), and `plan` says so before the run."""
    from kinegait.runner import RunOptions, plan_pipeline, run_pipeline
    from kinegait.spec import pipeline_from_dict

    _tiny_store(tmp_path / "t1.zarr", TrialInfo(trial_id="t1", subject_id="old", manifest={"condition": "pre"}))
    (tmp_path / "m.csv").write_text("trial,subject,condition,visit\nt1.zarr,p07,stroke,7\n")
    trials = resolve_trials([str(tmp_path / "m.csv")])
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "trial-store"}, "d": {"use": "kg-bright"}}})
    opts = RunOptions(out_dir=tmp_path / "o")
    run_pipeline(p, resolve_trials([str(tmp_path / "t1.zarr")]), opts)  # products under the old facts
    rows = {r["node"]: r for r in plan_pipeline(p, trials, opts)}
    assert rows["s"]["status"] == "update" and "manifest" in rows["s"]["reason"]
    changed = "(manifest.condition, manifest.visit, subject_id)"
    assert rows["d"]["status"] == "run" and rows["d"]["reason"] == f"trial facts changed {changed}", rows["d"]
    res = run_pipeline(p, trials, opts)
    info = TrialStore.open(tmp_path / "t1.zarr").info
    assert info.manifest == {"condition": "stroke", "visit": "7"} and info.subject_id == "p07"
    assert {r["node"]: r["status"] for r in res.results}["d"] == "ran"
    assert all(r["status"] == "cached" for r in plan_pipeline(p, trials, opts))  # applied once


def _flat(text: str) -> str:
    return " ".join(text.split())  # the console wraps long lines


def test_cli_two_inputs_for_one_store_and_bad_schedulers_exit_2_without_traceback(tmp_path: Path,
                                                                                monkeypatch) -> None:
    import socket

    from kinegait import runner as rn

    store = _tiny_store(tmp_path / "t1.zarr", TrialInfo(trial_id="t1"))
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: p\nstages:\n  s: {use: trial-store}\n  d: {use: kg-bright}\n")
    app = get_app()
    res = runner.invoke(app, ["run", str(spec), store, store, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "the same trial is given twice" in _flat(res.output) and "Traceback" not in _flat(res.output)
    res = runner.invoke(app, ["plan", str(spec), store, store])
    assert res.exit_code == 2 and "same store" in _flat(res.output)
    # a copy of a store keeps its trial id: the two reports would share <out>/t1/
    import shutil

    shutil.copytree(store, tmp_path / "copy.zarr")
    res = runner.invoke(app, ["run", str(spec), store, str(tmp_path / "copy.zarr"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "the same trial id 't1'" in _flat(res.output), res.output
    assert "trial_id column" in _flat(res.output) and not (tmp_path / "o").exists()
    (tmp_path / "notes.txt").write_text("x")
    res = runner.invoke(app, ["run", str(spec), store, "--out", str(tmp_path / "notes.txt")])
    assert res.exit_code == 2 and "exists and is not a folder" in _flat(res.output) and "Traceback" not in res.output
    # an --out that cannot be created (a file on its way; a read-only or missing mount): named, no traceback
    res = runner.invoke(app, ["run", str(spec), store, "--out", str(tmp_path / "notes.txt" / "sub")])
    assert res.exit_code == 2 and "cannot create the folder" in _flat(res.output), res.output
    assert "Traceback" not in res.output
    # QA: run-report.json, logs and report folders were written into the zarr group of a store
    for inside in (Path(store), Path(store) / "reports"):
        before = sorted(p.name for p in Path(store).iterdir())
        res = runner.invoke(app, ["run", str(spec), store, "--out", str(inside)])
        assert res.exit_code == 2 and f"inside the trial store {Path(store).resolve()}" in _flat(res.output), res.output
        assert sorted(p.name for p in Path(store).iterdir()) == before
    res = runner.invoke(app, ["run", str(spec), store, "--scheduler", "tcp://"])
    assert res.exit_code == 2 and "tcp://HOST:PORT" in _flat(res.output)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(rn, "SCHEDULER_CONNECT_TIMEOUT_S", 1.0)
    res = runner.invoke(app, ["run", str(spec), store, "--scheduler", f"tcp://127.0.0.1:{port}", "--out",
                              str(tmp_path / "o")])
    assert res.exit_code == 2 and "cannot reach the dask scheduler" in _flat(res.output) and "Traceback" not in _flat(res.output)


def test_manifests_as_spreadsheets_and_editors_write_them(tmp_path: Path) -> None:
    """Excel's "CSV UTF-8" (a byte-order mark), ';' as delimiter, a space after the delimiters,
    a YAML list without 'trials:'; a visit date not as YYYY-MM-DD is refused with its line."""
    variants = {"bom.csv": "\ufefftrial,subject\nx.zarr,p1\n", "semi.csv": "trial;subject;visit\nx.zarr;p1;2\n",
                "space.csv": "trial, subject, visit\nx.zarr, p1, 2\n", "list.yaml": "- {trial: x.zarr, subject: p1}\n"}
    for name, text in variants.items():
        (tmp_path / name).write_text(text, encoding="utf-8")
        (t,) = resolve_trials([str(tmp_path / name)])
        assert t.src == str(tmp_path / "x.zarr") and t.subject_id == "p1", (name, t)
        assert t.manifest == ({"visit": "2"} if "visit" in text else {}), (name, t.manifest)
    (tmp_path / "d.csv").write_text("trial,visit_date\nx.zarr,2026-12-17\ny.zarr,17/12/2026\n")
    with pytest.raises(CohortError, match=r"d\.csv:3: visit_date '17/12/2026': expected a date as YYYY-MM-DD"):
        resolve_trials([str(tmp_path / "d.csv")])


def test_plan_flags_trial_inputs_that_cannot_be_read(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "m.csv").write_text("trial,subject\nmissing.zarr,p1\nempty,p2\n")
    res = runner.invoke(get_app(), ["plan", str(REPO / "pipelines" / "paper.yaml"), str(tmp_path / "m.csv"),
                                    "--out", str(tmp_path / "o")])
    text = _flat(res.output)
    assert res.exit_code == 1, res.output
    assert "2 trial input(s) cannot be read" in text and "missing.zarr: no such file or folder" in text
    assert "cannot read it" in text and "the input cannot be read" in text


def test_the_contract_catches_a_mutating_and_an_always_failing_plugin() -> None:
    from kinegait.stage import FillStage, StageContext

    class Mutates(FillStage):
        name = "kg-test-mutates"
        version = "1"

        def fill(self, ctx: StageContext, markers: Markers) -> Markers:
            markers.position_m[...] = 0  # read-only: numpy raises ValueError
            return markers

    class AlwaysFails(FillStage):
        name = "kg-test-fails"
        version = "1"

        def fill(self, ctx: StageContext, markers: Markers) -> Markers:
            raise ValueError("nope")

    with pytest.raises(AssertionError, match="tried to write into its inputs"):
        check_run_contract(Mutates)
    with pytest.raises(AssertionError, match="raised on the 3-frame example input: ValueError: nope"):
        check_run_contract(AlwaysFails)


def test_version_option_and_typed_run_report_options(tmp_path: Path) -> None:
    from kinegait import __version__
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import pipeline_from_dict

    res = runner.invoke(get_app(), ["--version"])
    assert res.exit_code == 0 and res.output.strip() == __version__
    (tmp_path / "a.synth.yaml").write_text("n_frames: 4\n")
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "kg-synth"}, "d": {"use": "kg-bright"}}})
    res = run_pipeline(p, resolve_trials([str(tmp_path / "a.synth.yaml")]), RunOptions(out_dir=tmp_path / "o"))
    opts = json.loads(res.report_path.read_text())["options"]
    assert opts["force"] is False and opts["from_node"] is None and opts["workers"] is None
    assert opts["chunk_frames"] == 256 and opts["out_dir"] == str(tmp_path / "o")


def test_cli_plan_and_run_note_another_store_under_a_trial_id_in_out(tmp_path: Path) -> None:
    """A copy of a store keeps its trial id: run after the original into the same --out, plan and
    run print a note naming the store whose outputs it replaces."""
    import shutil

    store = _tiny_store(tmp_path / "t1.zarr", TrialInfo(trial_id="t1"))
    shutil.copytree(store, tmp_path / "copy.zarr")
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: p\nstages:\n  s: {use: trial-store}\n  d: {use: kg-bright}\n")
    app = get_app()
    out = str(tmp_path / "o")
    res = runner.invoke(app, ["run", str(spec), store, "--out", out])
    assert res.exit_code == 0 and "note:" not in res.output, res.output
    want = f"note: t1: the last run into {out} took this trial id from another store, {Path(store).resolve()}"
    for cmd in ("plan", "run"):
        res = runner.invoke(app, [cmd, str(spec), str(tmp_path / "copy.zarr"), "--out", out])
        assert res.exit_code == 0 and want in _flat(res.output), (cmd, res.output)


def test_cli_run_notes_a_store_replaced_by_another_file(tmp_path) -> None:
    """kinegait run prints a note when a trial id already imported into --out now comes from another file."""
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: p\nstages:\n  s: {use: kg-synth}\n  d: {use: kg-bright}\n")
    files = []
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        f = tmp_path / folder / "walk.synth.yaml"
        f.write_text("n_frames: 12\nseed: 1\n")
        files.append(f)
    app = get_app()
    out = str(tmp_path / "o")
    assert runner.invoke(app, ["run", str(spec), str(files[0]), "--out", out]).exit_code == 0
    res = runner.invoke(app, ["run", str(spec), str(files[1]), "--out", out])
    assert res.exit_code == 0, res.output
    assert f"note: walk: replaces the store imported from {files[0]} (the same trial id)" in _flat(res.output)
