"""An unknown plugin name that a third-party class calls itself under another entry-point name."""

from __future__ import annotations

from pathlib import Path

import pytest

from kinegait.registry import PluginEntry, Registry, registry
from kinegait.spec import SpecErrors, load_pipeline

MODULE = '''
from kinegait.stage import FillStage


class HoldLast(FillStage):
    """Holds the last position."""

    name = "hold-last"
    version = "1"
'''


def test_unknown_plugin_names_the_entry_point_of_that_class(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The walk-through: entry point 'zoh' for a class named 'hold-last', and 'use: hold-last' got only
    "unknown plugin 'hold-last'; see 'kinegait stages list'"."""
    (tmp_path / "my_zoh_pkg.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = Registry()
    entries = dict(registry._scan())
    entries["zoh"] = PluginEntry("zoh", "my_zoh_pkg:HoldLast", "my-package")
    reg._entries = entries
    spec = tmp_path / "p.yaml"
    spec.write_text("kinegait: 1\nname: p\nstages:\n  src: {use: kg-synth}\n  det: {use: kg-bright}\n"
                    "  ident: {use: kg-collect}\n  fill: {use: hold-last}\n")
    with pytest.raises(SpecErrors) as exc:
        load_pipeline(spec, reg=reg)
    msg = str(exc.value)
    assert f"{spec}:7:15: stages.fill.use: unknown plugin 'hold-last'; the entry point 'zoh' (from my-package) " \
           "loads my_zoh_pkg:HoldLast, whose name is 'hold-last'" in msg, msg
