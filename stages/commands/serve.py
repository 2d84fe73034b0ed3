"""``kinegait serve`` (the tele-rehabilitation server) and ``kinegait server ...`` administration."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TypeVar

import typer
from kinegait.stages.common.hosts import is_loopback_host

if TYPE_CHECKING:
    from kinegait.server.service import Service

T = TypeVar("T")

DEFAULT_DB = "sqlite:///kinegait-server.db"
DEFAULT_KEY = Path("kinegait-server.key")

server_app = typer.Typer(help="Administer the tele-rehabilitation server's database (clinics, users, keys).",
                         no_args_is_help=True)

DbOpt = typer.Option(DEFAULT_DB, "--db", envvar="KINEGAIT_SERVER_DB",
                     help="SQLAlchemy URL: sqlite:///file.db (default) or postgresql://user:pw@host/db")
KeyOpt = typer.Option(DEFAULT_KEY, "--key-file", envvar="KINEGAIT_SERVER_KEY_FILE",
                      help="master key file (created 0600 when missing); KINEGAIT_MASTER_KEY overrides it")


def _fail(msg: str, code: int = 1) -> NoReturn:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _service(db: str, key_file: Path, create_key: bool = False, **settings: Any) -> Service:
    try:
        from kinegait.server.crypto import CryptoError
        from kinegait.server.service import Service, Settings
    except ImportError as exc:  # pragma: no cover - depends on the install
        _fail(f"the server needs the 'server' extra (pip install 'kinegait[server]'): {exc}", 2)
    try:
        return Service(Settings(db_url=db, key_file=key_file, create_key=create_key, **settings))
    except CryptoError as exc:
        _fail(str(exc), 2)
    except Exception as exc:  # database URL errors come in many types; report them plainly
        _fail(f"cannot open the database {db!r}: {type(exc).__name__}: {exc}", 2)


#: ServiceError statuses that mean a bad command-line value (exit 2, like typer's own usage
#: errors): invalid (400, 422) or naming nothing that exists (404: clinic, clinician, patient
#: id, API key; the message names the closest names). Others (409 already exists ...) exit 1.
BAD_VALUE_STATUSES = (400, 404, 422)


def _run(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    from kinegait.server.service import ServiceError

    try:
        return fn(*args, **kwargs)
    except ServiceError as exc:
        _fail(exc.message, 2 if exc.status in BAD_VALUE_STATUSES else 1)


def serve(db: str = DbOpt, host: str = typer.Option("127.0.0.1", help="interface to listen on"),
          port: int = typer.Option(8765, min=1, max=65535, help="TCP port"),
          tls_cert: Path | None = typer.Option(None, "--tls-cert", help="PEM certificate (serve HTTPS)"),
          tls_key: Path | None = typer.Option(None, "--tls-key", help="PEM private key of the certificate"),
          tls_proxy: bool = typer.Option(False, "--tls-proxy",
                                         help="a reverse proxy in front terminates TLS: session cookies get the "
                                              "Secure flag, and a --host other than this machine's is allowed "
                                              "without --tls-cert"),
          key_file: Path = KeyOpt,
          max_upload_mb: float = typer.Option(25.0, min=0.01, help="largest accepted request body, MB"),
          token_ttl_h: float = typer.Option(8.0, min=0.01, help="lifetime of login tokens, hours"),
          idle_timeout_min: float = typer.Option(30.0, min=0.0, help="a login unused this long is signed out, "
                                                                    "minutes (0 = only the lifetime)"),
          research_min_group: int = typer.Option(5, min=1, help="k of the research outputs: a (condition, visit) "
                                                                   "group of fewer than k patients is suppressed "
                                                                   "(1 = none)"),
          api_docs: bool = typer.Option(False, "--api-docs",
                                        help="serve FastAPI's /docs and /redoc pages (they load their script "
                                             "from a CDN: off by default; /openapi.json is always served)"),
          log_level: str = typer.Option("info", help="uvicorn log level")) -> None:
    """Run the tele-rehabilitation server (API under /api/v1, its OpenAPI spec at /openapi.json, viewer at /app)."""
    if (tls_cert is None) != (tls_key is None):
        _fail("give both --tls-cert and --tls-key (or neither)", 2)
    for p in (tls_cert, tls_key):
        if p is not None and not p.is_file():
            _fail(f"{p}: file not found", 2)
    if tls_cert is None and not tls_proxy and not is_loopback_host(host):
        # over plain http on a network the passwords, session cookies and patients' reports travel readable
        _fail(f"--host {host}: serving on a network without TLS; give --tls-cert and --tls-key, or --tls-proxy "
              "when a reverse proxy in front of the server terminates TLS (plain http is for this machine "
              "only: 127.0.0.1, localhost, ::1)", 2)
    import uvicorn
    from kinegait.server.app import create_app

    if not os.environ.get("KINEGAIT_MASTER_KEY") and not key_file.exists():
        typer.echo(f"creating master key file {key_file} (keep it safe and backed up; without it the personal "
                   "data cannot be decrypted)", err=True)
    svc = _service(db, key_file, create_key=True, max_upload_bytes=int(max_upload_mb * 1024 * 1024),
                   max_artifact_bytes=int(max_upload_mb * 1024 * 1024), token_ttl_s=token_ttl_h * 3600,
                   token_idle_s=idle_timeout_min * 60,
                   secure_cookies=tls_cert is not None or tls_proxy, api_docs=api_docs,
                   research_min_group=research_min_group)
    app = create_app(service=svc)
    scheme = "https" if tls_cert else "http"
    docs = ", docs /docs" if api_docs else ""
    typer.echo(f"kinegait server on {scheme}://{host}:{port} (viewer {scheme}://{host}:{port}/app, "
               f"API spec /openapi.json{docs}), database {svc.engine.url.render_as_string(hide_password=True)}",
               err=True)
    uvicorn.run(app, host=host, port=port, ssl_certfile=str(tls_cert) if tls_cert else None,
                ssl_keyfile=str(tls_key) if tls_key else None, log_level=log_level)


@server_app.command("init")
def init(db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Create (or migrate) the database and the master key file."""
    svc = _service(db, key_file, create_key=True)
    typer.echo(f"database ready: {svc.engine.url.render_as_string(hide_password=True)}")
    typer.echo(f"master key: {'$KINEGAIT_MASTER_KEY' if os.environ.get('KINEGAIT_MASTER_KEY') else key_file} "
               f"(active version {svc.keyring.active})")


@server_app.command("create-clinic")
def create_clinic(name: str = typer.Argument(..., help="clinic name"), db: str = DbOpt,
                  key_file: Path = KeyOpt) -> None:
    """Add a clinic."""
    c = _run(_service(db, key_file).create_clinic, name)
    typer.echo(f"clinic {c.name!r} created (id {c.id})")


@server_app.command("create-user")
def create_user(username: str = typer.Argument(..., help="login name of the account"),
                role: str = typer.Option(..., help="admin, clinician, patient or researcher"),
                clinic: str | None = typer.Option(None, help="clinic name (clinicians)"),
                patient_id: int | None = typer.Option(None, help="patient record id (patient accounts)"),
                password_env: str | None = typer.Option(None, help="read the password from this environment variable"),
                db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Add a person's account (the password is prompted for unless --password-env is given)."""
    try:
        from kinegait.server.models import ROLES
        from kinegait.server.service import did_you_mean
    except ImportError as exc:  # pragma: no cover - depends on the install
        _fail(f"the server needs the 'server' extra (pip install 'kinegait[server]'): {exc}", 2)
    if role not in ROLES:  # before the password prompt
        _fail(f"--role {role!r}: role must be one of {', '.join(ROLES)} (dispatchers use API keys)"
              + did_you_mean(role, ROLES), 2)
    if password_env:
        password = os.environ.get(password_env)
        if not password:
            _fail(f"environment variable {password_env} is empty or not set", 2)
    elif sys.stdin.isatty():
        password = typer.prompt("password", hide_input=True, confirmation_prompt=True)
    else:
        password = sys.stdin.readline().rstrip("\n")
    u = _run(_service(db, key_file).create_user, username, password, role, clinic=clinic, patient_id=patient_id)
    typer.echo(f"{u.role} {u.username!r} created (id {u.id})")


@server_app.command("create-api-key")
def create_api_key(clinic: str = typer.Option(..., help="clinic whose dispatcher uploads with this key"),
                   name: str = typer.Option("dispatcher", help="a label for the key"),
                   db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Create an upload-only API key for a clinic's dispatcher; it is printed once."""
    row, key = _run(_service(db, key_file).create_api_key, clinic, name)
    typer.echo(f"API key {row.key_id} for {clinic!r} (scope: upload). Store it now; it is not shown again:",
               err=True)
    typer.echo(key)


@server_app.command("revoke-api-key")
def revoke_api_key(key_id: str = typer.Argument(..., help="the key id (the part after kgk_, before the next _)"),
                   db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Revoke a dispatcher's API key (its uploads are refused from now on)."""
    _run(_service(db, key_file).revoke_api_key, key_id)
    typer.echo(f"API key {key_id} revoked")


@server_app.command("assign")
def assign(username: str = typer.Argument(..., help="clinician"), patient_id: int = typer.Argument(..., help="patient record id (viewer: /app/patients)"),
           db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Let a clinician of another clinic follow a patient."""
    _run(_service(db, key_file).assign, username, patient_id)
    typer.echo(f"patient {patient_id} assigned to {username}")


@server_app.command("rotate-key")
def rotate_key(retire: bool = typer.Option(False, help="also drop master key versions no longer used"),
               db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Add a new master key version and re-wrap every record's data key with it."""
    if os.environ.get("KINEGAIT_MASTER_KEY"):
        _fail("the master key comes from $KINEGAIT_MASTER_KEY; rotate with a key file", 2)
    svc = _service(db, key_file)
    out = svc.rotate_master_key()
    typer.echo(f"master key version {out['active']} active; {out['records']} records re-wrapped")
    if out["skipped"]:
        typer.echo(f"warning: patients {', '.join(map(str, out['skipped']))} left as they were: their personal "
                   "fields do not authenticate (the database was changed outside the server; restore them from "
                   "a backup); see the audit log (patient.integrity)", err=True)
    if retire:
        typer.echo(f"retired versions: {svc.retire_old_keys() or 'none'}")


@server_app.command("rotate-transport-key")
def rotate_transport_key(grace_days: float = typer.Option(30.0, min=0.0, help="days uploads sealed for the "
                                                                             "replaced key are still accepted"),
                         db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Replace the transport key that dispatchers seal personal fields for (they fetch the new one
    at their next upload; rows they queued sealed for the old one are accepted for --grace-days)."""
    import math

    if not math.isfinite(grace_days * 86400):  # click's FloatRange(min=0) lets nan and inf through
        raise typer.BadParameter(f"must be a finite number of days >= 0, got {grace_days} (an infinite grace "
                                 "accepts the replaced key for ever)", param_hint="--grace-days")
    if grace_days > 365:  # 1e300 is finite, and kept the replaced key for ever as well
        raise typer.BadParameter(f"must be at most 365 days, got {grace_days:g} (the replaced transport key "
                                 "is kept, able to open the boxes sealed for it, until the grace ends)",
                                 param_hint="--grace-days")
    svc = _service(db, key_file)
    out = _run(svc.rotate_transport_key, grace_days * 86400)
    typer.echo(f"transport key {out['kid']} active; {out['previous']} accepted for {grace_days:g} more days"
               + (f"; dropped {', '.join(out['dropped'])} (grace over)" if out["dropped"] else ""))


@server_app.command("demo")
def demo(clinic: str = typer.Option("Demo Clinic", help="clinic of the synthetic patients (created when missing)"),
         patients: int = typer.Option(3, min=1, max=100, help="synthetic patients to add"),
         visits: int = typer.Option(4, min=1, max=50, help="visits per patient"),
         db: str = DbOpt, key_file: Path = KeyOpt) -> None:
    """Fill the database with synthetic patients and visits (to try the viewer)."""
    from kinegait.server.demo import load_demo

    n = _run(load_demo, _service(db, key_file, create_key=True), clinic, patients, visits)
    typer.echo(f"{n} synthetic visits stored for clinic {clinic!r}")


def register(app: typer.Typer) -> None:
    """Entry point of the ``kinegait.commands`` group."""
    app.command("serve")(serve)
    app.add_typer(server_app, name="server")


def main() -> None:
    """``python -m kinegait.server``: the serve command alone."""
    typer.run(serve)
