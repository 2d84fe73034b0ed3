"""The bad-spec corpus: each kind of mistake is reported with its exact location and message."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from kinegait.spec import SpecErrors, load_pipeline

GOOD = """\
kinegait: 1
name: corpus
stages:
  src: {use: kg-synth}
  det:
    use: kg-bright
    with:
      threshold_counts: 60000
  ident: {use: kg-collect}
  fill: {use: kg-shift}
  an:
    use: kg-summary
    inputs: {markers: fill.markers}
"""

# (case id, spec text, --set list, expected "line:col: path: message" fragments)
CASES = [
    ("unknown-plugin", GOOD.replace("use: kg-bright", "use: kg-brigth"), [],
     ["6:10: stages.det.use: unknown plugin 'kg-brigth'; did you mean 'kg-bright'?"]),
    ("unknown-config-key", GOOD.replace("threshold_counts: 60000", "threshold_count: 60000"), [],
     ["8:7: stages.det.with.threshold_count: unknown config key for kg-bright; did you mean 'threshold_counts'?"]),
    ("wrong-type", GOOD.replace("threshold_counts: 60000", "threshold_counts: lots"), [],
     ["8:25: stages.det.with.threshold_counts: Input should be a valid integer", "got 'lots'"]),
    ("wrong-unit", GOOD.replace("fill: {use: kg-shift}", "fill: {use: kg-shift, with: {offset_m: 3 s}}"), [],
     ["10:42: stages.fill.with.offset_m: expected a length in m, got a time ('3 s')"]),
    ("unknown-unit", GOOD.replace("fill: {use: kg-shift}", "fill: {use: kg-shift, with: {offset_m: 3 cms}}"), [],
     ["10:42: stages.fill.with.offset_m: unknown unit 'cms'; expected a length in m (m, cm, mm); did you mean 'cm'?"]),
    ("unit-suffix-key", GOOD.replace("fill: {use: kg-shift}", "fill: {use: kg-shift, with: {offset_mm: 3}}"), [],
     ["10:32: stages.fill.with.offset_mm: unknown config key for kg-shift; did you mean 'offset_m'?"]),
    ("unknown-top-key", GOOD.replace("stages:", "stages:", 1) + "stage: {}\n", [],
     ["14:1: stage: unknown top-level key; did you mean 'stages'?"]),
    ("unknown-stage-key", GOOD.replace("    inputs: {markers", "    inptus: {markers"), [],
     ["13:5: stages.an.inptus: unknown stage key; did you mean 'inputs'?"]),
    ("config-key-beside-use", GOOD.replace("    with:\n      threshold_counts: 60000\n", "    threshold_counts: 60000\n"), [],
     ["7:5: stages.det.threshold_counts: unknown stage key; 'threshold_counts' is a config key of kg-bright: put it "
      "under 'with:' (det.with.threshold_counts)"]),
    ("set-config-key-without-with", GOOD, ["det.threshold_counts=5"],
     ["<command line>:1:1: stages.det.threshold_counts: unknown stage key; 'threshold_counts' is a config key of "
      "kg-bright: put it under 'with:' (det.with.threshold_counts)"]),
    ("ablation-spec", "kinegait: 1\nablation: fill-study\nbase: corpus.yaml\nfactors: {fill: [kg-shift, kg-noop]}\n", [],
     ["2:1: ablation: this is an ablation spec, not a pipeline; run it with 'kinegait ablate "]),
    ("unknown-input-port", GOOD.replace("inputs: {markers: fill.markers}", "inputs: {marker: fill.markers}"), [],
     ["13:14: stages.an.inputs.marker: kg-summary has no input port 'marker'; did you mean 'markers'?"]),
    ("unknown-node-ref", GOOD.replace("inputs: {markers: fill.markers}", "inputs: {markers: fil.markers}"), [],
     ["13:23: stages.an.inputs.markers: no node 'fil'; did you mean 'fill'?"]),
    ("unknown-output-port", GOOD.replace("inputs: {markers: fill.markers}", "inputs: {markers: fill.marker}"), [],
     ["13:23: stages.an.inputs.markers: node 'fill' (kg-shift) has no output 'marker'; did you mean 'markers'?"]),
    ("type-mismatch", GOOD.replace("inputs: {markers: fill.markers}", "inputs: {markers: det.blobs}"), [],
     ["13:23: stages.an.inputs.markers: type mismatch: det.blobs is blobs, kg-summary.markers expects markers"]),
    ("missing-input", GOOD.replace("  det:\n    use: kg-bright\n    with:\n      threshold_counts: 60000\n", ""), [],
     ["5:3: stages.ident.inputs.blobs: missing input 'blobs' (blobs): no node provides it"]),
    ("ambiguous-input", GOOD.replace("    inputs: {markers: fill.markers}\n", ""), [],
     ["11:3: stages.an.inputs.markers: ambiguous input 'markers' (markers): provided by ident.markers, fill.markers",
      "add 'inputs: {markers: ident.markers}'"]),
    ("cycle", GOOD.replace("fill: {use: kg-shift}",
                           "fill: {use: kg-shift, inputs: {markers: fill2.markers}}\n"
                           "  fill2: {use: kg-noop, inputs: {markers: fill.markers}}"), [],
     ["10:3: stages.fill: cycle: fill -> fill2 -> fill"]),
    ("unreachable", GOOD + "  lonely: {use: kg-orphan, inputs: {}}\n", [],
     ["14:3: stages.lonely: node 'lonely' is not reachable from the source 'src'"]),
    ("no-source", GOOD.replace("  src: {use: kg-synth}\n", ""), [],
     ["3:1: stages: the pipeline has no source stage"]),
    ("two-sources", GOOD.replace("  src: {use: kg-synth}\n", "  src: {use: kg-synth}\n  src2: {use: trial-store}\n"), [],
     ["5:3: stages.src2: more than one source (src, src2)"]),
    ("bad-version", GOOD.replace("kinegait: 1", "kinegait: 2"), [],
     ["1:11: kinegait: unsupported format version 2; expected 1"]),
    ("missing-use", GOOD.replace("ident: {use: kg-collect}", "ident: {with: {n_markers: 3}}"), [],
     ["9:3: stages.ident.use: missing 'use: <plugin name>'"]),
    ("duplicate-key", GOOD.replace("  ident: {use: kg-collect}", "  ident: {use: kg-collect}\n  ident: {use: kg-collect}"), [],
     ["10:3: stages.ident: duplicate key (YAML keeps only the last one)"]),
    ("invalid-yaml", GOOD.replace("  ident: {use: kg-collect}", "  ident: {use: kg-collect"), [],
     ["invalid YAML"]),
    ("set-unknown-node", GOOD, ["dett.with.threshold_counts=5"],
     ["<command line>:1:1: dett.with.threshold_counts: no stage 'dett' to set; did you mean 'det'?"]),
    ("set-wrong-type", GOOD, ["det.with.threshold_counts=abc"],
     ["<command line>:1:1: stages.det.with.threshold_counts: Input should be a valid integer"]),
    ("broken-plugin", GOOD.replace("fill: {use: kg-shift}", "fill: {use: kg-broken}"), [],
     ["10:15: stages.fill.use: plugin 'kg-broken' (from kgtest) failed to load",
      "No module named 'kgtest_missing_dependency'"]),
    ("extends-missing", "extends: nowhere.yaml\n" + GOOD, [],
     ["1:1: extends: base spec nowhere.yaml not found"]),
    ("bad-node-id", GOOD.replace("  fill: {use: kg-shift}", "  fill node: {use: kg-shift}").replace(
        "fill.markers", "ident.markers"), [],
     ["10:3: stages.fill node: node ids must be identifiers"]),
]


@pytest.mark.parametrize(("case", "text", "sets", "expected"), CASES, ids=[c[0] for c in CASES])
def test_bad_spec_reports_location_and_message(tmp_path: Path, case: str, text: str, sets: list[str],
                                               expected: list[str]) -> None:
    f = tmp_path / "spec.yaml"
    f.write_text(text)
    with pytest.raises(SpecErrors) as info:
        load_pipeline(f, sets)
    report = str(info.value)
    for frag in expected:
        if frag[0].isdigit():
            frag = f"{f}:{frag}"
        assert frag in report, f"{case}: expected\n  {frag}\nin\n{textwrap.indent(report, '  ')}"


def test_corpus_has_at_least_15_distinct_kinds() -> None:
    assert len({c[0] for c in CASES}) >= 15


def test_good_spec_is_valid(tmp_path: Path) -> None:
    f = tmp_path / "spec.yaml"
    f.write_text(GOOD)
    p = load_pipeline(f)
    assert p.order == ["src", "det", "ident", "fill", "an"]
    assert p.nodes["ident"].inputs == {"blobs": ("det", "blobs")}
    assert p.nodes["det"].inputs == {"frames": ("src", "frames")}


def test_all_problems_are_reported_at_once(tmp_path: Path) -> None:
    text = (GOOD.replace("use: kg-bright", "use: kg-brigth")
            .replace("ident: {use: kg-collect}", "ident: {use: kg-collect, with: {n_marker: 2}}")
            .replace("kinegait: 1", "kinegait: 3"))
    f = tmp_path / "spec.yaml"
    f.write_text(text)
    with pytest.raises(SpecErrors) as info:
        load_pipeline(f)
    msgs = [e.message for e in info.value.errors]
    assert any("unknown plugin" in m for m in msgs)
    assert any("unknown config key" in m for m in msgs)
    assert any("unsupported format version" in m for m in msgs)


def test_a_unit_error_does_not_hide_the_other_keys_of_its_node(tmp_path: Path) -> None:
    """The unit conversion runs before pydantic checks the keys; its failure hid a misspelt key
    of the same node (the QA's `max_gap_s: 3 m, bogus: 1` reported one problem)."""
    f = tmp_path / "spec.yaml"
    f.write_text(GOOD.replace("fill: {use: kg-shift}", "fill: {use: kg-shift, with: {offset_m: 3 s, ofset: 1}}"))
    with pytest.raises(SpecErrors) as info:
        load_pipeline(f)
    got = {(e.path, e.message.split(" (")[0]) for e in info.value.errors}
    assert len(info.value.errors) == 2, info.value.errors
    assert ("stages.fill.with.ofset", "unknown config key for kg-shift") in got
    assert any(p == "stages.fill.with.offset_m" for p, _m in got)
    assert "did you mean 'offset_m'" in str(info.value)


def test_a_cycle_is_named_once_round() -> None:
    from kinegait.spec import _toposort

    _order, cycle = _toposort({"a": [], "fill": ["a", "fill2"], "fill2": ["fill"]})
    assert cycle == ["fill", "fill2"]
    assert _toposort({"a": [], "b": ["a"]}) == (["a", "b"], [])


def test_a_swapped_plugin_names_the_inherited_config(tmp_path: Path) -> None:
    """A child spec that swaps a node's plugin inherits the base's config for the old one; the
    error named only the base file's line, not why the key is there or how to drop it."""
    (tmp_path / "base.yaml").write_text(GOOD.replace("fill: {use: kg-shift}", "fill: {use: kg-shift, with: {offset_m: 0.1}}"))
    child = tmp_path / "child.yaml"
    child.write_text("kinegait: 1\nname: child\nextends: base.yaml\nstages:\n  fill: {use: kg-noop}\n")
    with pytest.raises(SpecErrors) as info:
        load_pipeline(child)
    (err,) = info.value.errors
    assert err.path == "stages.fill.with.offset_m" and err.loc is not None and err.loc.file.endswith("base.yaml")
    assert "unknown config key for kg-noop" in err.message
    assert "inherited from" in err.hint and f"'with: null' beside 'use: kg-noop' in {child}" in err.hint
    child.write_text("kinegait: 1\nname: child\nextends: base.yaml\nstages:\n  fill: {use: kg-noop, with: null}\n")
    assert load_pipeline(child).nodes["fill"].plugin.name == "kg-noop"  # the advice works
    # a misspelt key in the child for the base's plugin is an ordinary typo: no such note
    child.write_text("kinegait: 1\nname: child\nextends: base.yaml\nstages:\n  fill: {with: {ofset_m: 1}}\n")
    with pytest.raises(SpecErrors) as info:
        load_pipeline(child)
    (err,) = info.value.errors
    assert "did you mean 'offset_m'?" == err.hint
    # the child swaps and gives keys of its own: they are merged with the inherited ones, so
    # 'with: null' would drop both; the hint says how to give them then (the review)
    child.write_text("kinegait: 1\nname: child\nextends: base.yaml\nstages:\n"
                     "  fill: {use: kg-fail, with: {trial_pattern: 'x*'}}\n")
    with pytest.raises(SpecErrors) as info:
        load_pipeline(child)
    (err,) = info.value.errors
    assert err.path == "stages.fill.with.offset_m" and "merged with this spec's 'with:'" in err.hint, err.hint
    assert "--set fill.with.KEY=VALUE" in err.hint
    child.write_text("kinegait: 1\nname: child\nextends: base.yaml\nstages:\n  fill: {use: kg-fail, with: null}\n")
    p = load_pipeline(child, sets=["fill.with.trial_pattern=x*"])  # was 'cannot set a key inside a non-mapping'
    assert p.nodes["fill"].config_dict()["trial_pattern"] == "x*"
    # a swap on the command line: the hint says how to drop the spec's config from there too
    with pytest.raises(SpecErrors) as info:
        load_pipeline(tmp_path / "base.yaml", sets=["fill.use=kg-fail"])
    (err,) = info.value.errors
    assert "add --set fill.with=null to drop it" in err.hint, err.hint
    p = load_pipeline(tmp_path / "base.yaml", sets=["fill.use=kg-fail", "fill.with=null"])
    assert p.nodes["fill"].plugin.name == "kg-fail"
    # a typo given on the command line is not "inherited from <command line>"
    with pytest.raises(SpecErrors) as info:
        load_pipeline(child, sets=["fill.with.trial_patern=x*"])
    (err,) = info.value.errors
    assert err.hint == "did you mean 'trial_pattern'?", err.hint


def test_unknown_unit_suggests_units_of_the_fields_dimension_only() -> None:
    """The review: '0.2 mmm' for a time was offered 'mm' (a length) when no time unit was close."""
    from kinegait.units import unknown_unit

    assert unknown_unit("mmm", "s") == "unknown unit 'mmm'; expected a time in s (s, ms, us, min)"
    assert unknown_unit("mss", "s").endswith("did you mean 'ms'?")
