"""Run progress: a bar on a terminal, plain log lines otherwise."""

from __future__ import annotations

from types import TracebackType
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as _RichProgress


class Progress:
    """Counts finished (trial, node) tasks; ``update`` is the runner's progress callback.

    Plain lines show cached tasks only with ``verbose``; otherwise a run of them is summed up in one
    line (``[4/32] 4 cached``) before the next line and at the end, so the counter is seen to count
    every task from the first (a run over trial stores began at ``[5/32]``: their sources were cached).
    """

    def __init__(self, total: int, *, quiet: bool = False, verbose: bool = False, console: Console | None = None) -> None:
        self.total = total
        self.quiet = quiet
        self.verbose = verbose
        self.console = console or Console(stderr=True)
        self.done = 0
        self._cached = 0  # cached tasks not yet printed (plain lines, not verbose)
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
        self._print_cached(self.done)

    def _print_cached(self, at: int) -> None:
        """The run of unprinted cached tasks, with the count ``at`` the last of them reached."""
        if self._cached:
            self.console.print(f"[{at}/{self.total}] {self._cached} cached (up to date, reused; "
                               "--verbose lists them)", markup=False, highlight=False)
            self._cached = 0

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
            self._cached += 1
            return
        self._print_cached(self.done - 1)
        why = f" ({r['reason']})" if self.verbose and r.get("reason") else ""
        err = f": {r.get('error')}" if status == "failed" else ""
        self.console.print(f"[{self.done}/{self.total}] {r.get('trial')} {r.get('node')}: {status}"
                           f" {float(r.get('seconds') or 0):.2f}s{why}{err}", markup=False, highlight=False)
