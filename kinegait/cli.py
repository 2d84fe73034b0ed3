"""The ``kinegait`` command line. Exit codes: 0 success, 1 run failures, 2 spec or usage errors."""

from __future__ import annotations

import contextlib
import importlib.metadata as md
import logging
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table

from kinegait import __version__
from kinegait.cohort import CohortError, resolve_trials
from kinegait.registry import COMMANDS_GROUP, registry
from kinegait.spec import Pipeline, SpecErrors, load_pipeline
from kinegait.stage import STAGE_KINDS

app = typer.Typer(help="kinegait: marker-based Kinect gait analysis pipelines.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)
stages_app = typer.Typer(help="List and describe stage plugins.", no_args_is_help=True)
schema_app = typer.Typer(help="JSON Schemas of specs, stores and reports.", no_args_is_help=True)
app.add_typer(stages_app, name="stages")
app.add_typer(schema_app, name="schema")

# Wide tables when piped: a narrow default would wrap every row of the summary.
out = Console(width=None if sys.stdout.isatty() else 160)
err = Console(stderr=True, width=None if sys.stderr.isatty() else 160)

SetOpt = Annotated[list[str] | None, typer.Option("--set", help="override NODE.with.KEY=VALUE (repeatable)")]
PipelineArg = Annotated[Path, typer.Argument(help="pipeline spec (YAML), e.g. pipelines/paper.yaml")]
TrialsArg = Annotated[list[str], typer.Argument(
    help="trial stores (*.zarr), recordings the source reads, folders of them, globs or a cohort manifest "
         "(CSV / YAML)")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="print failures only: no progress, no summary table")]


def exit_spec_errors(exc: SpecErrors, spec: Path | str) -> NoReturn:
    """Print every problem of a spec (pipeline or ablation) and exit 2."""
    n = len(exc.errors)
    for e in exc.errors:
        err.print(str(e), markup=False, highlight=False, soft_wrap=True)
    err.print(f"{n} problem{'s' if n != 1 else ''} in {spec}", markup=False)
    raise typer.Exit(2)


def exit_unknown(what: str, word: str, choices: list[str], listing: str) -> NoReturn:
    """Exit 2 for a name that is not one of ``choices``: ``error: WHAT; did you mean ...? (LISTING: a, b)``."""
    from kinegait.spec import did_you_mean

    hint = did_you_mean(word, choices)
    err.print(f"error: {what}" + (f"; {hint}" if hint else "") + f" ({listing}: {', '.join(choices) or 'none yet'})",
              markup=False)
    raise typer.Exit(2)


def _load(pipeline: Path, sets: list[str] | None) -> Pipeline:
    try:
        return load_pipeline(pipeline, sets or [])
    except SpecErrors as exc:
        exit_spec_errors(exc, pipeline)


@app.command()
def version() -> None:
    """Print the kinegait version."""
    out.print(__version__)


def _print_version(value: bool) -> None:
    if value:
        out.print(__version__)
        raise typer.Exit()


@app.callback()
def _main(version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                                help="print the kinegait version and exit")] = False) -> None:
    """kinegait: marker-based Kinect gait analysis pipelines."""


@app.command()
def validate(pipeline: PipelineArg, set_: SetOpt = None,
             print_: Annotated[bool, typer.Option("--print", help="print the resolved spec")] = False) -> None:
    """Validate a pipeline spec completely (exit 2 with every problem listed)."""
    p = _load(pipeline, set_)
    if print_:
        out.print(p.to_yaml(), markup=False, highlight=False, end="")
    else:
        out.print(f"{pipeline}: ok ({len(p.order)} nodes: {' -> '.join(p.order)})", markup=False)


@contextlib.contextmanager
def cohort_errors() -> Iterator[None]:
    """Exit 2 with the message for trials that cannot be planned (two inputs, one store) or an
    unreachable ``--scheduler tcp://`` address, instead of a traceback."""
    from kinegait.runner import SchedulerUnreachable

    try:
        yield
    except (CohortError, SchedulerUnreachable) as exc:
        err.print(f"error: {exc}", markup=False, highlight=False)
        raise typer.Exit(2) from None


def _trials(trials: list[str]) -> list[Any]:
    try:
        got = resolve_trials(trials)
    except CohortError as exc:
        err.print(f"error: {exc}", markup=False)
        raise typer.Exit(2) from None
    if not got:
        err.print("error: no trials given", markup=False)
        raise typer.Exit(2)
    return got


@app.command()
def plan(pipeline: PipelineArg, trials: TrialsArg,
         out_dir: Annotated[Path, typer.Option(
             "--out", help="output folder the run would use (stores of imported trials, reports)")] = Path("kinegait-out"),
         set_: SetOpt = None,
         force: Annotated[bool, typer.Option(help="plan to recompute every node")] = False,
         from_node: Annotated[str | None, typer.Option("--from", help="rerun this node and downstream")] = None,
         ) -> None:
    """Print, per trial and node, whether a run would compute it or reuse it, and why."""
    from kinegait.runner import RunOptions, plan_pipeline, plan_trials, preflight_problems, replaced_outputs

    p = _load(pipeline, set_)
    _check_from(p, from_node)
    with cohort_errors():
        resolved = _trials(trials)
        rows = plan_pipeline(p, resolved, RunOptions(out_dir=out_dir, force=force, from_node=from_node))
    t = Table("trial", "node", "action", "why")
    for r in rows:
        t.add_row(r["trial"], r["node"], r["status"], r["reason"])
    out.print(t)
    for text in preflight_problems(p):
        err.print(f"warning: {text} (`kinegait run` will refuse to start)", markup=False, highlight=False,
                  soft_wrap=True)
    bad = [r for r in rows if r["status"] == "error"]
    if not bad:  # another store's outputs under a trial id in --out (as the run would say)
        for text in replaced_outputs(plan_trials(p, resolved, out_dir), out_dir):
            out.print(f"note: {text}", markup=False, highlight=False, soft_wrap=True)
    if bad:
        err.print(f"error: {len(bad)} trial input(s) cannot be read: " + "; ".join(r["reason"] for r in bad),
                  markup=False, highlight=False)
        raise typer.Exit(1)


def _check_from(p: Pipeline, from_node: str | None) -> None:
    if from_node and from_node not in p.nodes:
        exit_unknown(f"--from {from_node}: no such node in {p.name}", from_node, list(p.nodes), "nodes")


@app.command()
def run(
    pipeline: PipelineArg,
    trials: TrialsArg,
    out_dir: Annotated[Path, typer.Option("--out", help="output folder (stores of imported trials, reports)")] = Path(
        "kinegait-out"),
    set_: SetOpt = None,
    force: Annotated[bool, typer.Option(help="recompute every node")] = False,
    from_node: Annotated[str | None, typer.Option("--from", help="recompute this node and downstream")] = None,
    scheduler: Annotated[str, typer.Option(
        help="sync | threads | processes | local (a LocalCluster for this run) | tcp://HOST:PORT")] = "sync",
    workers: Annotated[int | None, typer.Option(help="worker threads/processes (default: one per CPU)")] = None,
    chunk_frames: Annotated[int, typer.Option(help="frames per chunk of frame-wise stages")] = 256,
    quiet: QuietOpt = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="one line per (trial, node), cached ones too, "
                                                                   "with why it ran or was reused")] = False,
) -> None:
    """Run a pipeline over trials (stores, recordings, folders, globs or a cohort manifest)."""
    from kinegait.progress import Progress
    from kinegait.runner import RunOptions, run_pipeline

    p = _load(pipeline, set_)
    _check_from(p, from_node)
    check_run_options(scheduler, chunk_frames, workers)
    tr = _trials(trials)
    opts = RunOptions(out_dir=out_dir, force=force, from_node=from_node, scheduler=scheduler, workers=workers,
                      chunk_frames=chunk_frames)
    with cohort_errors(), Progress(total=len(tr) * len(p.order), quiet=quiet, verbose=verbose, console=err) as prog:
        result = run_pipeline(p, tr, opts, progress=prog.update)
    if not quiet:
        print_summary(result)
    if result.interrupted:
        err.print("interrupted: finished products are kept; rerun to resume", markup=False)
        raise typer.Exit(130)
    if result.failures:
        err.print(f"{len(result.failures)} task(s) failed; see {result.report_path}", markup=False)
        for f in result.failures:
            err.print(f"  {f['trial']} / {f['node']}: {f.get('error')} (traceback: {f.get('traceback')})",
                      markup=False, highlight=False)
        raise typer.Exit(1)


def check_run_options(scheduler: str, chunk_frames: int, workers: int | None = None) -> None:
    """Exit 2 with a clear message for a bad --scheduler, --chunk-frames or --workers (shared by run and ablate)."""
    from kinegait.runner import SCHEDULERS

    if not (scheduler in SCHEDULERS or re.fullmatch(r"tcp://[^\s:/]+:\d{1,5}", scheduler)):
        err.print(f"error: --scheduler {scheduler}: expected {', '.join(SCHEDULERS)} or tcp://HOST:PORT", markup=False)
        raise typer.Exit(2)
    if chunk_frames < 1:
        err.print("error: --chunk-frames must be >= 1", markup=False)
        raise typer.Exit(2)
    if workers is not None and workers < 1:
        err.print(f"error: --workers {workers}: must be >= 1 (leave it out for one per core)", markup=False)
        raise typer.Exit(2)


def print_summary(result: Any) -> None:
    from kinegait.runner import summarize

    t = Table("node", "ran", "cached", "failed", "skipped", "time s", title=f"{result.pipeline} ({result.run_id})")
    for node, row in summarize(result.results).items():
        t.add_row(node, *(str(int(row[k])) for k in ("ran", "cached", "failed", "skipped")), f"{row['seconds']:.2f}")
    out.print(t)
    for text in result.notes:
        out.print(f"note: {text}", markup=False, highlight=False, soft_wrap=True)
    queued = sum(r["queued"] for r in result.receipts)
    if queued:
        out.print(f"dispatch: {queued} item(s) still queued for delivery (see the run report)", markup=False)
    out.print(f"run report: {result.report_path}", markup=False, highlight=False)


@app.command()
def provenance(store: Annotated[Path, typer.Argument(help="trial store (TRIAL.zarr)")],
               node: Annotated[str | None, typer.Argument(help="one node (default: all)")] = None,
               as_json: Annotated[bool, typer.Option("--json", help="print the raw provenance")] = False) -> None:
    """Show which plugin, version, config and inputs made each product of a trial store."""
    import json

    from kinegait.store import StoreError, TrialStore

    try:
        s = TrialStore.open(store)
    except StoreError as exc:
        err.print(f"error: {exc}", markup=False)
        raise typer.Exit(2) from None
    nodes = s.nodes()
    if node is not None and node not in nodes:
        exit_unknown(f"{store}: no product of node {node!r}", node, nodes, "products")
    if not nodes:
        err.print(f"{store}: no products yet (run a pipeline on it: kinegait run SPEC {store})", markup=False)
        raise typer.Exit(1)
    nodes = [node] if node else nodes
    provs = {n: s.provenance(n) for n in nodes}
    if as_json:
        out.print(json.dumps(provs, indent=2), markup=False, highlight=False)
        return
    t = Table("node", "plugin", "version", "config", "inputs", "finished", "why it ran",
              title=f"{s.info.trial_id} ({store})")
    for n, p in provs.items():
        if p is None:
            t.add_row(n, "-", "-", "-", "-", "-", "incomplete or missing")
            continue
        cfg = ", ".join(f"{k}={v}" for k, v in p.get("config", {}).items())
        ins = ", ".join(f"{k}<-{v['node']}.{v['port']}" for k, v in p.get("inputs", {}).items())
        t.add_row(n, p["plugin"], p["version"], cfg, ins, p.get("finished", ""), p.get("reason") or "")
    out.print(t)


# ------------------------------------------------------------------------------ stages
@stages_app.command("list")
def stages_list(kind: Annotated[str | None, typer.Option(help="only this stage kind")] = None) -> None:
    """List plugins: kind, name, version, summary (broken plugins are flagged, not fatal)."""
    if kind is not None and kind not in STAGE_KINDS:
        exit_unknown(f"--kind {kind}: no such stage kind", kind, list(STAGE_KINDS), "kinds")
    t = Table("kind", "name", "version", "summary", "from")
    rows = []
    for name in registry.names():
        cls, problem = registry.try_get(name)
        if cls is None:
            rows.append(("?", name, "-", f"BROKEN: {problem}", registry.dist_of(name)))
        else:
            rows.append((cls.kind, name, cls.version, cls.summary(), registry.dist_of(name) or "(registered)"))
    order = {k: i for i, k in enumerate(STAGE_KINDS)}
    for r in sorted(rows, key=lambda r: (order.get(r[0], 99), r[1])):
        if kind and r[0] != kind:
            continue
        t.add_row(*r)
    out.print(t)


@stages_app.command("check")
def stages_check() -> None:
    """Load every plugin and check its config contract (exit 1 when one is broken)."""
    from kinegait.testing import check_config_contract

    problems = []
    for name in registry.names():
        cls, problem = registry.try_get(name)
        if cls is None:
            problems.append(problem)
            continue
        try:
            check_config_contract(cls)
        except AssertionError as exc:
            problems.append(f"{name}: {exc}")
    for p in problems:
        err.print(f"BROKEN {p}", markup=False, highlight=False)
    out.print(f"{len(registry.names()) - len(problems)} plugins ok, {len(problems)} broken", markup=False)
    if problems:
        raise typer.Exit(1)


@stages_app.command("show")
def stages_show(name: Annotated[str, typer.Argument(help="plugin name (kinegait stages list)")]) -> None:
    """Describe a plugin: config fields (type, unit, default, doc) and ports."""
    from kinegait.spec import did_you_mean, type_label
    from kinegait.units import unit_of_field, unit_symbol

    if name not in registry.names():
        err.print(f"error: unknown plugin {name!r}. {did_you_mean(name, registry.names())}", markup=False)
        raise typer.Exit(2)
    cls, problem = registry.try_get(name)
    if cls is None:
        err.print(f"error: {problem}", markup=False)
        raise typer.Exit(1)
    import inspect

    out.print(f"[bold]{cls.name}[/bold] {cls.version} ({cls.kind}{', frame-wise' if cls.framewise else ''})")
    out.print(inspect.getdoc(cls) or "", markup=False)
    t = Table("config key", "type", "unit", "default", "description", title="config (with:)")
    for fname, f in cls.Config.model_fields.items():
        t.add_row(fname, type_label(f.annotation), unit_symbol(unit_of_field(fname) or ""), repr(f.default), f.description or "")
    out.print(t)
    pt = Table("direction", "port", "type", "optional", "description", title="ports")
    for direction, ports in (("in", cls.inputs), ("out", cls.outputs)):
        for pn, port in ports.items():
            pt.add_row(direction, pn, port.type.type_name, "yes" if port.optional else "", port.description)
    out.print(pt)


# ------------------------------------------------------------------------------ schema
@schema_app.command("export")
def schema_export(out_dir: Annotated[Path, typer.Option("--out", help="folder to write the schemas into")] = Path(
        "data_schema")) -> None:
    """Write the JSON Schemas and the store layout to data_schema/."""
    from kinegait.schema import export_all

    for p in export_all(out_dir):
        out.print(f"wrote {p}", markup=False, highlight=False)


# ------------------------------------------------------------------------------ plugin commands
_commands_loaded = False


def _load_command_plugins() -> None:
    global _commands_loaded
    if _commands_loaded:
        return
    _commands_loaded = True
    for ep in md.entry_points(group=COMMANDS_GROUP):
        try:
            ep.load()(app)
        except Exception as exc:  # a broken command plugin must not take the CLI down
            logging.getLogger("kinegait").warning("command plugin %s (%s) failed to load: %s", ep.name, ep.value, exc)


def get_app() -> typer.Typer:
    """The CLI app with the command plugins mounted (for tests: typer.testing.CliRunner)."""
    _load_command_plugins()
    return app


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _load_command_plugins()
    try:
        app()
    except KeyboardInterrupt:
        err.print("interrupted", markup=False)
        sys.exit(130)


if __name__ == "__main__":
    main()
