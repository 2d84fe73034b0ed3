"""``kinegait dispatch flush|status``: send what the tele-rehabilitation outbox still holds."""

from __future__ import annotations

import time
from pathlib import Path

import typer

dispatch_app = typer.Typer(help="Deliver results queued by dispatchers (tele-rehabilitation outbox).",
                           no_args_is_help=True)


def _outbox_file(target: Path) -> Path:
    from kinegait.stages.dispatch.telerehab import OUTBOX_NAME

    path = target / OUTBOX_NAME if target.is_dir() else target
    if not path.is_file():
        typer.echo(f"error: {path}: no outbox here (expected a run's output folder or an outbox .sqlite file)",
                   err=True)
        raise typer.Exit(2)
    return path


@dispatch_app.command("flush")
def flush(target: Path = typer.Argument(Path("kinegait-out"), help="run output folder or outbox file"),
          url: str = typer.Option("", help="server URL (default: each row's URL, then $KINEGAIT_TELEREHAB_URL)"),
          ca_file: str = typer.Option("", help="CA bundle / self-signed certificate of the server"),
          max_time_s: float = typer.Option(120.0, min=1.0, help="give up after this long, s"),
          attempts: int = typer.Option(4, min=1, help="attempts per row"),
          retry_rejected: bool = typer.Option(False, help="also resend rows the server rejected before")) -> None:
    """Send every queued upload (retries with backoff); exit 1 when something is still queued."""
    from kinegait.stages.common.outbox import Outbox
    from kinegait.stages.dispatch.telerehab import Sender, settings_from_env, write_status

    outbox = Outbox(_outbox_file(target))
    if retry_rejected:
        typer.echo(f"re-queued {outbox.requeue_rejected()} rejected rows")
    env_url, api_key, ca, pub = settings_from_env(url, ca_file)
    before = outbox.counts()
    urls = {url or i.server_url or env_url for i in outbox.items("pending")}
    if "" in urls:
        typer.echo("error: some rows have no server URL; give --url or set KINEGAIT_TELEREHAB_URL", err=True)
        raise typer.Exit(2)
    deadline = time.time() + max_time_s
    senders = {u: Sender(u, api_key, ca_file=ca, public_key=pub, outbox=outbox) for u in urls}
    try:
        # Each row goes to the server it was queued for (unless --url overrides it).
        outbox.flush(lambda item: senders[url or item.server_url or env_url](item), attempts=attempts, base_s=0.5,
                     cap_s=30.0, deadline=deadline)
    finally:
        for sender in senders.values():
            sender.close()
    after = outbox.counts()
    status = write_status(outbox)
    typer.echo(f"sent {after['sent'] - before['sent']}, still queued {after['pending']}, "
               f"rejected {after['rejected']} (details in {status})")
    for item in outbox.items("pending") + outbox.items("rejected"):
        typer.echo(f"  {item.state:8s} {item.trial}: {item.last_error}")
    if after["pending"] or after["rejected"]:
        raise typer.Exit(1)


@dispatch_app.command("status")
def status(target: Path = typer.Argument(Path("kinegait-out"), help="run output folder or outbox file")) -> None:
    """Show how many uploads are queued, sent and rejected."""
    from kinegait.stages.common.outbox import Outbox

    outbox = Outbox(_outbox_file(target))
    c = outbox.counts()
    typer.echo(f"queued {c['pending']}, sent {c['sent']}, rejected {c['rejected']}")
    for item in outbox.items("pending") + outbox.items("rejected"):
        typer.echo(f"  {item.state:8s} {item.trial} attempts={item.attempts}: {item.last_error}")


def register(app: typer.Typer) -> None:
    """Entry point of the ``kinegait.commands`` group."""
    app.add_typer(dispatch_app, name="dispatch")
