"""Run progress: a bar on a terminal, plain log lines otherwise."""

from __future__ import annotations

from types import TracebackType
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as _RichProgress


class Progress:
    """Counts finished (trial, node) tasks; ``update`` is the runner's progress callback."""

    def __init__(self, total: int, *, quiet: bool = False, verbose: bool = False, console: Console | None = None) -> None:
        self.total = total
        self.quiet = quiet
        self.verbose = verbose
        self.console = console or Console(stderr=True)
        self.done = 0
        self._bar: _RichProgress | None = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        if not self.quiet and self.console.is_terminal:
            self._bar = _RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), console=self.console, transient=True)
            self._bar.__enter__()
            self._task = self._bar.add_task("trials x nodes", total=self.total)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if self._bar is not None:
            self._bar.__exit__(et, ev, tb)

    def update(self, r: dict[str, Any]) -> None:
        self.done += 1
        status = r.get("status", "?")
        if self._bar is not None:
            self._bar.update(self._task, advance=1, description=f"{r.get('trial')}/{r.get('node')}")
            if status == "failed":
                self._bar.console.print(f"FAILED {r.get('trial')} / {r.get('node')}: {r.get('error')}", markup=False)
            return
        if self.quiet and status != "failed":
            return
        if status == "cached" and not self.verbose:
            return
        why = f" ({r['reason']})" if self.verbose and r.get("reason") else ""
        err = f": {r.get('error')}" if status == "failed" else ""
        self.console.print(f"[{self.done}/{self.total}] {r.get('trial')} {r.get('node')}: {status}"
                           f" {float(r.get('seconds') or 0):.2f}s{why}{err}", markup=False, highlight=False)
