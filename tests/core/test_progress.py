"""Plain progress lines count every task from the first, cached ones included."""

from __future__ import annotations

import io

from rich.console import Console

from kinegait.progress import Progress


def _lines(statuses: list[str], **kw: bool) -> list[str]:
    buf = io.StringIO()
    with Progress(len(statuses), console=Console(file=buf, width=200), **kw) as prog:
        for i, st in enumerate(statuses):
            prog.update({"trial": f"t{i}", "node": "n", "status": st, "seconds": 0.0})
    return buf.getvalue().splitlines()


def test_cached_sources_are_counted_in_a_line() -> None:
    """The walk-through: a run over trial stores began at [5/32], its 4 cached sources unseen."""
    lines = _lines(["cached"] * 4 + ["ran", "ran"])
    assert lines[0].startswith("[4/6] 4 cached"), lines
    assert lines[1].startswith("[5/6] t4 n: ran") and lines[2].startswith("[6/6] t5 n: ran"), lines
    assert len(lines) == 3


def test_trailing_and_interleaved_cached_runs() -> None:
    lines = _lines(["ran", "cached", "cached", "ran", "cached"])
    assert [ln.split(" ")[0] for ln in lines] == ["[1/5]", "[3/5]", "[4/5]", "[5/5]"], lines
    assert "2 cached" in lines[1] and "1 cached" in lines[3], lines


def test_verbose_lists_each_cached_task_and_quiet_prints_none() -> None:
    assert [ln.split(" ")[0] for ln in _lines(["cached", "ran"], verbose=True)] == ["[1/2]", "[2/2]"]
    assert _lines(["cached", "ran"], quiet=True) == []
