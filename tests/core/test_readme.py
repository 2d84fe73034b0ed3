"""The README's plugin example runs as written, inside a real pipeline."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from kinegait.cohort import resolve_trials
from kinegait.registry import registry
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import TrialStore

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_shows_the_three_setup_commands() -> None:
    text = README.read_text()
    assert 'pip install -e ".[test]"' in text and "kinegait demo" in text and "\npytest" in text


def test_readme_plugin_example_runs_in_a_pipeline(tmp_path: Path) -> None:
    text = README.read_text()
    m = re.search(r"<!-- plugin-example -->\n```python\n(.*?)```", text, re.S)
    assert m, "the README lost its plugin example"
    ns: dict = {}
    try:
        exec(compile(m.group(1), str(README), "exec"), ns)
        (tmp_path / "a.synth.yaml").write_text("n_frames: 20\n")
        p = pipeline_from_dict({"kinegait": 1, "name": "readme", "stages": {
            "src": {"use": "kg-synth"}, "det": {"use": "kg-bright"}, "ident": {"use": "kg-collect"},
            "fill": {"use": "hold-last", "with": {"max_gap_s": "50 ms"}}}})
        res = run_pipeline(p, resolve_trials([str(tmp_path / "a.synth.yaml")]), RunOptions(out_dir=tmp_path / "o"))
        assert not res.failures, res.failures
        out = TrialStore.open(tmp_path / "o" / "a.zarr").read_product("fill", "markers")
        assert out.position_m.shape == (20, 3, 3) and np.isfinite(out.position_m).all()
        assert p.nodes["fill"].config.max_gap_s == 0.05
    finally:
        registry.unregister("hold-last")


def test_readme_spec_example_validates(tmp_path: Path) -> None:
    from kinegait.spec import load_pipeline

    m = re.search(r"```yaml\n(kinegait: 1 .*?)```", README.read_text(), re.S)
    assert m, "the README lost its annotated spec example"
    (tmp_path / "base.yaml").write_text("kinegait: 1\nname: base\nstages:\n  source: {use: recording}\n")
    (tmp_path / "paper.yaml").write_text(m.group(1))
    p = load_pipeline(tmp_path / "paper.yaml")
    assert p.nodes["fill"].config.max_gap_s == 0.3 and p.nodes["detect"].inputs["frames"] == ("source", "frames")
