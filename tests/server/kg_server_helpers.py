"""Helpers of the server tests: a real uvicorn subprocess and a self-signed certificate."""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer
from fastapi.testclient import TestClient
from kinegait.server.app import create_app
from kinegait.server.crypto import seal_for
from kinegait.server.demo import synthetic_report
from kinegait.server.service import Service, Settings

PASSWORD = "correct horse battery"


def commands_app(register: Any) -> typer.Typer:
    """A CLI app with one command plugin's commands (``register`` of kinegait.stages.commands.serve or
    .dispatch), as kinegait's CLI mounts them (the no-op callback keeps the command group's name)."""
    app = typer.Typer()
    register(app)

    @app.callback()
    def _cb() -> None: ...

    return app


def report_meta(code: str, seed: int) -> dict[str, Any]:
    """An outbox row's metadata: patient ``code`` and a synthetic report."""
    return {"patient": {"code": code}, "report": synthetic_report(code, code, seed=seed)}


@dataclass
class World:
    """A populated server. ``tokens[user]`` are bearer credentials; ``patients``/``visits`` ids by name."""

    svc: Service
    client: TestClient
    tmp: Path
    tokens: dict[str, str] = field(default_factory=dict)
    patients: dict[str, int] = field(default_factory=dict)
    visits: dict[str, int] = field(default_factory=dict)

    def h(self, who: str | None) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[who]}"} if who else {}

    def upload(self, key_user: str, code: str, report: dict[str, Any], personal: dict[str, str] | None = None,
               files: list[tuple[str, bytes]] | None = None, visit: dict[str, str] | None = None,
               sealed: bool = True, **extra: Any):  # type: ignore[no-untyped-def]
        patient: dict[str, Any] = {"code": code}
        if personal is not None:
            if sealed:
                patient["sealed"] = seal_for(self.svc.transport_public, personal)
            else:
                patient["personal"] = personal
        meta = {"patient": patient, "report": report, "visit": visit or {}, **extra}
        mp = [("files", (n, d, "application/octet-stream")) for n, d in files or []]
        return self.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, files=mp or None,
                                headers=self.h(key_user))


def make_world(tmp: Path, db_url: str | None = None) -> World:
    settings = Settings(db_url=db_url or f"sqlite:///{tmp / 'server.db'}", key_file=tmp / "master.key",
                        max_upload_bytes=2_000_000, max_artifact_bytes=1_000_000, research_min_group=1,
                        argon2_time_cost=1, argon2_memory_kib=1024, key_retire_grace_s=0.0)
    svc = Service(settings)
    w = World(svc=svc, client=TestClient(create_app(service=svc)), tmp=tmp)
    svc.create_clinic("Clinic A")
    svc.create_clinic("Clinic B")
    for name, role, clinic in (("admin", "admin", None), ("docA", "clinician", "Clinic A"),
                               ("docB", "clinician", "Clinic B"), ("docB2", "clinician", "Clinic B"),
                               ("research", "researcher", None)):
        svc.create_user(name, PASSWORD, role, clinic=clinic)
    w.tokens["dispA"] = svc.create_api_key("Clinic A")[1]
    w.tokens["dispB"] = svc.create_api_key("Clinic B")[1]
    for i, (who, code, name) in enumerate((("dispA", "A001", "Alice Ardent"), ("dispA", "A002", "Arthur Amberly"),
                                           ("dispB", "B001", "Bertha Bramble"))):
        r = w.upload(who, code, synthetic_report(f"{code}-v1", code, seed=i, manifest={"visit": "week0"}),
                     personal={"name": name, "date_of_birth": "1950-01-0" + str(i + 1), "mrn": f"MRN-{code}",
                               "notes": f"notes about {name}"},
                     files=[("report.html", f"<html>{code}</html>".encode())],
                     visit={"label": "week0", "date": "2026-01-05", "condition": "post-stroke"})
        assert r.status_code == 201, r.text
        w.patients[code] = r.json()["patient_id"]
        w.visits[code] = r.json()["visit_id"]
    svc.create_user("patA1", PASSWORD, "patient", patient_id=w.patients["A001"])
    # docB2 also follows patient A002 of clinic A.
    svc.assign("docB2", w.patients["A002"])
    for name in ("admin", "docA", "docB", "docB2", "research", "patA1"):
        r = w.client.post("/api/v1/auth/token", json={"username": name, "password": PASSWORD})
        assert r.status_code == 200, r.text
        w.tokens[name] = r.json()["access_token"]
    return w


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """A real ``python -m kinegait.server`` (uvicorn) on 127.0.0.1, stoppable and restartable."""

    def __init__(self, db: str, key_file: Path, port: int | None = None, extra: list[str] | None = None) -> None:
        self.db, self.key_file, self.port = db, key_file, port or free_port()
        self.extra = extra or []
        self.proc: subprocess.Popen[bytes] | None = None
        self.scheme = "https" if "--tls-cert" in self.extra else "http"

    @property
    def url(self) -> str:
        return f"{self.scheme}://127.0.0.1:{self.port}"

    def start(self, verify: Any = True, timeout_s: float = 90.0) -> None:
        import httpx

        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("KINEGAIT_MASTER_KEY", None)
        self.log = open(self.key_file.parent / f"server-{self.port}.log", "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "kinegait.server", "--db", self.db, "--key-file",
                                      str(self.key_file), "--host", "127.0.0.1", "--port", str(self.port),
                                      *self.extra], stdout=self.log, stderr=subprocess.STDOUT, env=env)
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}; see {self.log.name}")
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=1.0, verify=verify).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not start in {timeout_s} s; see {self.log.name}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.proc = None


def clinic_server(tmp: Path, clinic: str, monkeypatch: Any, key_env: str) -> tuple[str, Path, ServerProcess]:
    """A fresh SQLite server database with ``clinic``, its clinician ``alice`` (:data:`PASSWORD`) and a
    dispatcher API key in the environment variable ``key_env``: (db url, key file, server, not started)."""
    db, key = f"sqlite:///{tmp / 'srv.db'}", tmp / "srv.key"
    svc = Service(Settings(db_url=db, key_file=key))
    svc.create_clinic(clinic)
    svc.create_user("alice", PASSWORD, "clinician", clinic=clinic)
    monkeypatch.setenv(key_env, svc.create_api_key(clinic)[1])
    svc.engine.dispose()
    return db, key, ServerProcess(db, key)


def self_signed(folder: Path, host: str = "127.0.0.1") -> tuple[Path, Path]:
    """A self-signed certificate for ``host`` (made with cryptography); returns (cert, key) PEM paths."""
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, host)])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=2))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(host))]), critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return cert_path, key_path
