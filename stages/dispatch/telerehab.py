"""Dispatch to the kinegait tele-rehabilitation server, through a durable outbox.

Per trial: the gait report, the knee cycle summary, the artifacts written by the ``report-folder``
dispatcher (its receipt on the optional ``files`` input) and the patient record go into one
upload. The patient's personal fields (name, date of birth, medical record number, notes; taken
from the cohort manifest columns) are removed from the report's manifest and sealed for the
server (X25519 + HKDF-SHA256 + AES-256-GCM, :func:`kinegait.server.crypto.seal_for`) before
they leave the machine. They are also taken out of the uploaded artifacts
(:func:`deidentify_artifact`): report.html's manifest element is replaced by the manifest
without them, a JSON report's ``manifest`` likewise; then every artifact is searched for the
personal values (as text, HTML- or JSON-escaped, any case; a C3D's header and parameters) and
one still holding any is not uploaded (a ``skipped-file`` receipt item says which field).
Version 1.1 uploaded report-folder's report.html as it was, with the patient's name, date of
birth and record number in its header, stored unencrypted on the server. The upload is written to an SQLite outbox next to the results
(:mod:`kinegait.stages.common.outbox`) and sent with retries and exponential backoff; the
idempotency key (SHA-256 of the report and the files) makes repeated sends harmless.

The server URL and API key come from the environment (``KINEGAIT_TELEREHAB_URL``,
``KINEGAIT_TELEREHAB_API_KEY``), never from the pipeline spec; ``kinegait dispatch flush``
sends what is still queued. The URL must be https (plain http to this machine only,
:func:`insecure_url`): the node fails, its upload queued, for any other.

Failures that retrying cannot cure fail the node with a :class:`TelerehabError` naming the
server, the HTTP status and the server's detail, and keep the upload in the outbox: a refused
API key or role (401 / 403; the row stays queued and is not retried in this run, neither by the
trial nor by the cohort's last delivery pass, and is sent by ``kinegait dispatch flush`` once
the key is fixed) and a refused upload (other 4xx: the row is kept as rejected). A box refused
because the server replaced the transport key it was sealed for (after the rotation's grace) is
not a refused visit: the outbox's copy at rest is sealed for the current key and sent again (a
row without that copy, queued by a version before, stays queued and says why; it was rejected,
its personal fields kept only in the box no key opened any more). Version 1.0
retried a 401 like an unreachable server and exited 0 with the row "still queued"; a 4xx
rejection only showed in the receipt. An unreachable or failing (5xx) server is transient: the
row stays queued and the run succeeds, as before.

An artifact of the ``files`` receipt that was not there when the node ran (``skipped-file``
"not found: ...") makes the next run upload again (:meth:`Telerehab.undelivered`; the plan says
'delivery to redo'): the node's product is otherwise up to date once the files exist, and a run
that uploaded none of them stayed cached.
"""

from __future__ import annotations

import hashlib
import html
import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar

from kinegait.server.media import artifact_media_type
from kinegait.stages.common.outbox import Item, Outbox, OutboxKeyError, SendResult
from pydantic import Field

from kinegait.artifacts import Artifact, DispatchReceipt, GaitResult
from kinegait.stage import DispatchStage, Port, StageConfig, StageContext
from kinegait.trial import TrialInfo

URL_ENV = "KINEGAIT_TELEREHAB_URL"
API_KEY_ENV = "KINEGAIT_TELEREHAB_API_KEY"
CA_ENV = "KINEGAIT_TELEREHAB_CA"
PUBKEY_ENV = "KINEGAIT_TELEREHAB_PUBLIC_KEY"
OUTBOX_NAME = "telerehab-outbox.sqlite"
PERSONAL_FIELDS = ("name", "date_of_birth", "mrn", "notes")
#: the start of a ``skipped-file`` reason for an artifact that was not there (see ``undelivered``)
NOT_FOUND = "not found"
#: the server's error code (answer ``code`` / header ``X-Kinegait-Error``) refusing a sealed box made
#: for a transport key it replaced or never had (kinegait.server.service.TRANSPORT_KEY_REPLACED);
#: matched instead of the message's words, which the server may reword
TRANSPORT_KEY_REFUSED = "transport_key_replaced"
ERROR_CODE_HEADER = "X-Kinegait-Error"
#: the server's code of a 409 for a patient whose stored record does not authenticate: not transient
#: (a person must restore the record), the row is rejected (kinegait.server.service.PATIENT_INTEGRITY)
PATIENT_INTEGRITY = "patient_integrity"


class TelerehabError(RuntimeError):
    """The dispatcher cannot be used as configured, or the server refused an upload for good."""


def key_id(api_key: str) -> str:
    """A short fingerprint of an API key for messages and the outbox (not the key itself)."""
    return "sha256:" + hashlib.sha256(api_key.encode()).hexdigest()[:12]


def refused_credentials(error: str, api_key: str | None = None) -> bool:
    """Whether ``error`` (a row's last error) is the server refusing the API key (``api_key``: that key)."""
    if not (error.startswith("HTTP 401:") or error.startswith("HTTP 403:") or error.startswith("no API key")):
        return False
    return api_key is None or f"(API key {key_id(api_key)})" in error or (not api_key and error.startswith("no API key"))


# ------------------------------------------------------------------------------ upload documents
def idempotency_key(report: dict[str, Any], files: list[tuple[str, str, bytes]]) -> str:
    """``kg-`` + the first 40 hex digits of SHA-256 over the canonical report and the files."""
    h = hashlib.sha256(json.dumps(report, sort_keys=True, separators=(",", ":")).encode())
    for name, _media, data in sorted(files):
        h.update(b"\0" + name.encode() + b"\0" + hashlib.sha256(data).digest())
    return "kg-" + h.hexdigest()[:40]


def split_personal(manifest: dict[str, str], columns: dict[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """(personal fields by name, the manifest without the personal columns)."""
    personal, rest = {}, dict(manifest)
    for fieldname, col in columns.items():
        if col in rest:
            value = rest.pop(col)
            if value:
                personal[fieldname] = value
    return personal, rest


def store_provenance(store_path: Path | None) -> tuple[dict[str, Any], str]:
    """The provenance of every complete product in the trial store, and the pipeline they imply
    (as spec-like YAML: node -> use, version, with, inputs)."""
    if store_path is None or not (Path(store_path) / "products").is_dir():
        return {}, ""
    import yaml

    from kinegait.store import TrialStore

    store = TrialStore.open(store_path)
    prov: dict[str, Any] = {}
    for d in sorted((Path(store_path) / "products").iterdir()):
        p = store.provenance(d.name) if d.is_dir() else None
        if p is not None:
            prov[d.name] = {k: p.get(k) for k in ("plugin", "version", "dist", "config", "inputs",
                                                  "kinegait_version", "run_id", "finished") if k in p}
    spec = {"stages": {n: {"use": p.get("plugin"), "version": p.get("version"), "with": p.get("config") or {},
                           "inputs": {k: f"{v.get('node')}.{v.get('port')}" for k, v in (p.get("inputs") or {}).items()
                                      if isinstance(v, dict)}} for n, p in prov.items()}}
    return prov, yaml.safe_dump(spec, sort_keys=False) if prov else ""


def build_upload(report: dict[str, Any], trial: TrialInfo, cycle_knee: dict[str, Any] | None,
                 columns: dict[str, str], code_column: str) -> tuple[dict[str, Any], dict[str, str]]:
    """The upload document without personal data, and the personal fields to seal."""
    manifest = {**trial.manifest, **(report.get("manifest") or {})}
    personal, clean_manifest = split_personal(manifest, columns)
    code = (manifest.get(code_column) if code_column else None) or report.get("subject") or trial.subject_id
    rep = {**report, "manifest": clean_manifest}
    if rep.get("subject") != code:
        rep["subject"] = code
    meta: dict[str, Any] = {
        "schema": "kinegait-visit-upload/1",
        "patient": {"code": str(code)},
        "visit": {k: v for k, v in (("label", clean_manifest.get("visit")), ("date", clean_manifest.get("visit_date")),
                                    ("condition", clean_manifest.get("condition"))) if v},
        "report": rep,
        "provenance": report.get("provenance") or {},
    }
    if cycle_knee is not None:
        meta["cycle_knee"] = cycle_knee
    return meta, personal


# ------------------------------------------------------------------------------ de-identified artifacts
#: the report page's manifest element (report-folder's ``manifest_html``)
_MANIFEST_RE = re.compile(r'<span class="manifest">.*?</span>', re.S)
#: embedded images: base64 text, not searched (short values would match by chance)
_BASE64_RE = re.compile(rb"base64,[A-Za-z0-9+/=\s]+")
#: personal values shorter than this are not searched for: they occur in any report by chance
MIN_SEARCHED_CHARS = 4

def _searched_text(name: str, data: bytes) -> str:
    """The part of an artifact where text can be: a C3D's header and parameter blocks (the
    points are binary numbers), a page without its base64 images; UTF-8 and Latin-1 readings."""
    if name.lower().endswith(".c3d") and len(data) >= 512:
        data_start = int.from_bytes(data[16:18], "little")  # header word 9: first 512-byte block of data
        if 2 <= data_start <= len(data) // 512 + 1:
            data = data[: (data_start - 1) * 512]
    data = _BASE64_RE.sub(b"base64,", data)
    return data.decode("utf-8", "replace") + "\0" + data.decode("latin-1")


def personal_fields_in(name: str, data: bytes, personal: dict[str, str]) -> list[str]:
    """The personal fields whose values occur in the artifact ``name`` (``data`` its bytes).

    A value matches as plain, HTML-escaped or JSON-escaped text, in any case, with any run of
    white space for its spaces, not inside a longer word or number (``0.4711`` does not hold the
    MRN ``4711``; ``MRN 4711.`` does). Values shorter than
    :data:`MIN_SEARCHED_CHARS` are not searched for.
    """
    text = _searched_text(name, data)
    hits = []
    for fieldname, value in personal.items():
        v = " ".join(str(value).split())
        if len(v) < MIN_SEARCHED_CHARS:
            continue
        forms = {v, html.escape(v), html.escape(v, quote=False), json.dumps(v)[1:-1],
                 json.dumps(v, ensure_ascii=False)[1:-1]}
        for form in forms:
            pat = r"\s+".join(re.escape(w) for w in form.split(" "))
            # not inside a word or a number: letters and digits around it, or a decimal point
            # between digits (an MRN 4711 is not the 0.4711 of a coordinate)
            if re.search(rf"(?<![^\W_])(?<!\d\.){pat}(?![^\W_])(?!\.\d)", text, re.IGNORECASE):
                hits.append(fieldname)
                break
    return hits


def deidentify_artifact(name: str, data: bytes, clean_manifest: dict[str, str], columns: dict[str, str]) -> bytes:
    """The artifact without the manifest's personal columns: report.html's manifest element
    rendered from ``clean_manifest``; a JSON report's ``manifest`` without ``columns``' columns."""
    from kinegait.stages.dispatch.report_folder import manifest_html

    suffix = Path(name).suffix.lower()
    if suffix in (".html", ".htm"):
        text = data.decode("utf-8", "surrogateescape")
        return _MANIFEST_RE.sub(lambda _m: manifest_html(clean_manifest), text).encode("utf-8", "surrogateescape")
    if suffix == ".json":
        from kinegait.stages.common.exporters import json_text

        try:
            doc = json.loads(data)
        except ValueError:
            return data  # not JSON after all: the search decides whether it may go
        if isinstance(doc, dict) and isinstance(doc.get("manifest"), dict):
            doc["manifest"] = split_personal(doc["manifest"], columns)[1]
            return json_text(doc).encode()
    return data


# ------------------------------------------------------------------------------ HTTP delivery
class Sender:
    """Sends outbox rows to the server (httpx); also fetches and caches its transport key."""

    def __init__(self, url: str, api_key: str, *, ca_file: str | None = None, timeout_s: float = 30.0,
                 public_key: str | None = None, outbox: Outbox | None = None) -> None:
        import httpx

        self.url = url.rstrip("/")
        self.api_key = api_key
        self.public_key = public_key
        #: a key given (``$KINEGAIT_TELEREHAB_PUBLIC_KEY``) is not replaced by the server's answer
        self.pinned = public_key is not None
        #: the clinic of the API key, from /api/v1/transport-key (None: not asked, a pinned key, or an older server)
        self.clinic_id: int | None = None
        self.outbox = outbox
        # A short connect timeout: an unreachable server is detected quickly and the row stays queued.
        self.client = httpx.Client(timeout=httpx.Timeout(timeout_s, connect=min(5.0, timeout_s)),
                                   verify=ca_file if ca_file else True)

    def close(self) -> None:
        self.client.close()

    def transport_key(self) -> str:
        """The server's transport public key (base64); asked with the API key, the answer also gives
        its clinic's id (:attr:`clinic_id`), which the boxes are bound to with the patient code."""
        if self.public_key is None:
            auth = {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}
            r = self.client.get(self.url + "/api/v1/transport-key", headers=auth)
            if r.status_code in (401, 403) and auth:
                # a refused key: the public key still (the upload says why it is refused, and holds the row)
                r = self.client.get(self.url + "/api/v1/transport-key")
            r.raise_for_status()
            got = r.json()
            self.public_key = str(got["public_key"])
            clinic = got.get("clinic_id")  # None from a server before the clinic binding
            self.clinic_id = clinic if isinstance(clinic, int) and not isinstance(clinic, bool) else None
        return self.public_key

    def __call__(self, item: Item) -> SendResult:
        import httpx

        if not self.url:
            return SendResult(ok=False, error=f"no server URL (set ${URL_ENV} or server_url)")
        if not self.api_key:
            return SendResult(ok=False, error=f"no API key (set ${API_KEY_ENV})", hold=True)
        refused = insecure_url(self.url)
        if refused:  # every row for this URL would meet the same: it stays queued
            return SendResult(ok=False, error=refused, hold=True)
        resealed = False
        while True:
            meta = dict(item.metadata)
            try:
                if item.personal is not None:
                    sealed = item.personal if item.personal_sealed else self._seal(item, meta)
                    if isinstance(sealed, SendResult):
                        return sealed
                    meta["patient"] = {**meta["patient"], "sealed": sealed}
                files = [("files", (n, d, m)) for n, m, d in (self.outbox.files(item.key) if self.outbox else [])]
                r = self.client.post(self.url + "/api/v1/visits", data={"metadata": json.dumps(meta)},
                                     files=files or None, headers={"Authorization": f"Bearer {self.api_key}",
                                                                   "Idempotency-Key": item.key})
            except httpx.HTTPError as exc:
                return SendResult(ok=False, error=f"{type(exc).__name__}: {exc}")
            if r.status_code in (200, 201):
                return SendResult(ok=True, response=r.json())
            detail = _detail(r)
            if r.status_code in (401, 403):
                # The key (or its role) is refused: every retry, and every other row, would be refused
                # too. The row stays queued for when the key is fixed.
                return SendResult(ok=False, error=f"HTTP {r.status_code}: {detail} (API key {key_id(self.api_key)})",
                                  hold=True)
            if r.status_code == 400 and _error_code(r) == TRANSPORT_KEY_REFUSED and item.personal is not None:
                # Sealed for a transport key the server replaced (its grace is over): not the
                # visit's fault; sealed again for the current key from the copy kept at rest.
                again = self._reseal(item, detail, resealed)
                if isinstance(again, SendResult):
                    return again
                item, resealed = again, True
                continue
            # 4xx other than rate / timing problems: the content itself is refused; retrying cannot help.
            permanent = ((400 <= r.status_code < 500 and r.status_code not in (408, 409, 425, 429))
                         or _error_code(r) == PATIENT_INTEGRITY)
            return SendResult(ok=False, error=f"HTTP {r.status_code}: {detail}", permanent=permanent)

    def _seal(self, item: Item, meta: dict[str, Any]) -> dict[str, Any] | SendResult:
        """The row's fields sealed at rest, sealed for the server (the row keeps them at rest too,
        :meth:`Outbox.set_personal`); a held :class:`SendResult` when they cannot be opened."""
        from kinegait.server.crypto import seal_for

        try:
            fields = self.outbox.personal_fields(item) if self.outbox is not None else None
        except OutboxKeyError as exc:  # the same for every row it sealed: held, stays queued
            return SendResult(ok=False, error=str(exc), hold=True)
        if fields is None:
            return SendResult(ok=False, error=f"outbox row {item.key}: its personal fields are sealed "
                                              "at rest and this sender has no outbox to open them", hold=True)
        sealed = seal_for(self.transport_key(), fields, code=str(meta["patient"]["code"]), clinic=self.clinic_id)
        if self.outbox is not None:
            self.outbox.set_personal(item.key, sealed, sealed=True)
        return sealed

    def _reseal(self, item: Item, detail: str, resealed: bool) -> Item | SendResult:
        """After the server refused the transport key ``item``'s box was sealed for: the row with its
        copy at rest sealed for the server's current key; else a held result (the row stays queued,
        nothing is lost) saying what to do."""
        from kinegait.server.crypto import seal_for

        where = f"outbox row {item.key} (trial {item.trial})"
        if resealed:  # this row's box only: the rows behind it are tried
            return SendResult(ok=False, hold=True, row_hold=True, error=f"HTTP 400: {detail}; {where} was sealed again for the key "
                                                         "the server gave and refused again: it stays queued")
        if self.pinned:
            return SendResult(ok=False, hold=True, error=f"HTTP 400: {detail}; ${PUBKEY_ENV} (the pinned transport "
                                                         f"key) is no longer the server's: set it to the key "
                                                         "the server's admin gives, then run `kinegait dispatch "
                                                         f"flush`; {where} stays queued")
        try:
            fresh = self.outbox.get(item.key) if self.outbox is not None else None
            fields = self.outbox.rest_fields(fresh) if self.outbox is not None and fresh is not None else None
        except OutboxKeyError as exc:
            return SendResult(ok=False, hold=True, error=f"HTTP 400: {detail}; {exc}; {where} stays queued")
        if self.outbox is None:  # every row this sender seals again would meet the same
            return SendResult(ok=False, hold=True, error=(
                f"HTTP 400: {detail}; this sender has no outbox to read {where}'s copy at rest from, so its "
                "personal fields cannot be sealed again for the server's current key: it stays queued "
                "(run `kinegait dispatch flush` on the outbox)"))
        if fresh is None or fields is None:  # this row's own lack (no copy at rest): the others go on
            return SendResult(ok=False, hold=True, row_hold=True, error=(
                f"HTTP 400: {detail}; {where} holds its personal fields sealed for that key only (queued by a "
                "dispatcher before the copy at rest was kept), so they cannot be sealed again: it stays queued, "
                "not rejected; the server's admin can accept the replaced key again from a database backup "
                "that holds it (then run `kinegait dispatch flush`)"))
        import httpx

        self.public_key = None  # the server's current key, fetched again
        try:
            pub = self.transport_key()
        except httpx.HTTPError as exc:  # as an unreachable server: stays queued, retried
            return SendResult(ok=False, error=f"HTTP 400: {detail}; the server's transport key could not be "
                                              f"fetched again ({type(exc).__name__}: {exc})")
        sealed = seal_for(pub, fields, code=str(fresh.metadata["patient"]["code"]), clinic=self.clinic_id)
        if self.outbox is not None:
            self.outbox.set_personal(item.key, sealed, sealed=True)
            again = self.outbox.get(item.key)
            if again is not None:
                return again
        return fresh


def _error_code(r: Any) -> str | None:
    """The server's machine-readable error code of answer ``r`` (header, else the body's ``code``)."""
    code = r.headers.get(ERROR_CODE_HEADER)
    if code:
        return str(code)
    try:
        got = r.json()
    except ValueError:
        return None
    return str(got["code"]) if isinstance(got, dict) and isinstance(got.get("code"), str) else None


def _detail(r: Any) -> str:
    try:
        return str(r.json().get("detail"))[:500]
    except ValueError:
        return r.text[:500]


def settings_from_env(url: str = "", ca_file: str = "") -> tuple[str, str, str | None, str | None]:
    """(server URL, API key, CA file, pinned transport key) from arguments and the environment."""
    return (url or os.environ.get(URL_ENV, ""), os.environ.get(API_KEY_ENV, ""),
            ca_file or os.environ.get(CA_ENV) or None, os.environ.get(PUBKEY_ENV) or None)


def insecure_url(url: str) -> str | None:
    """Why ``url`` may not be sent to (None when it may): anything but https, except plain http to
    this machine (localhost, 127.0.0.0/8, ::1).

    Over plain http the API key and the gait reports travel readable, and the server's transport
    key (:meth:`Sender.transport_key`) is not authenticated: a machine in between can answer with
    its own key and open the sealed personal fields."""
    from urllib.parse import urlsplit

    from kinegait.stages.common.hosts import is_loopback_host

    try:
        parts = urlsplit(url)
        host = parts.hostname or ""
    except ValueError as exc:
        return f"{url!r} is not a valid server URL ({exc}); expected https://host[:port]"
    if parts.scheme == "https" and host:
        return None
    if parts.scheme == "http" and host:
        if is_loopback_host(host):
            return None
        return (f"{url}: plain http would send the API key and the gait reports readable, and a machine in between "
                f"could replace the server's transport key and open the sealed personal data; use https:// "
                f"(`kinegait serve --tls-cert ... --tls-key ...`; ${CA_ENV} for a self-signed certificate). "
                "Plain http is accepted for this machine only (localhost, 127.0.0.1, ::1)")
    return f"{url!r} is not a server URL: expected https://host[:port]"


# ------------------------------------------------------------------------------ the stage
class Telerehab(DispatchStage):
    """Upload each trial's report, artifacts and sealed patient record to the tele-rehabilitation server."""

    name = "telerehab"
    version = "1.3"  # 1.1: a refused API key (401 / 403) is not retried and fails the node; so does a
    # rejected upload (4xx); both stay in the outbox (module docstring); 1.2: the personal fields
    # are taken out of the uploaded artifacts, an artifact still holding one is not uploaded;
    # media types from kinegait.server.media (.c3d was chemical/x-chem3d). Refusing a plain-http
    # server URL other than this machine's (insecure_url) changes no output: not a new version;
    # neither does sealing the queued personal fields (for the server, else at rest in the outbox).
    # 1.3: a box refused for a transport key the server replaced is sealed again from the outbox's
    # copy at rest and sent (receipt state 'sent'), or held 'pending' without that copy; 1.2 gave
    # 'rejected' and failed the node with TelerehabError.
    inputs: ClassVar = {"gait": Port(GaitResult),
                        "files": Port(DispatchReceipt, "receipt of report-folder: artifacts to upload", optional=True)}

    class Config(StageConfig):
        server_url: str = Field("", description=f"server base URL, e.g. https://host:8765; empty = ${URL_ENV}")
        outbox_file: str = Field(OUTBOX_NAME, description="outbox SQLite file, relative to the run's output folder")
        personal_columns: dict[str, str] = Field(
            default_factory=lambda: {f: f for f in PERSONAL_FIELDS},
            description="personal field (name, date_of_birth, mrn, notes) -> manifest column; sealed, never sent in clear")
        code_column: str = Field("subject", description="manifest column with the clinic's patient code "
                                                        "(falls back to the trial's subject id)")
        skip_kinds: list[str] = Field(default_factory=lambda: ["gait.json"],
                                      description="receipt item kinds not uploaded as files")
        max_file_mb: float = Field(20.0, description="largest artifact uploaded, MB (larger ones are listed, not sent)")
        attempts: int = Field(3, description="delivery attempts per trial during the run (then it stays queued)")
        backoff_base_s: float = Field(0.5, description="first retry delay, s (doubles per attempt, with jitter)")
        backoff_max_s: float = Field(30.0, description="longest retry delay, s")
        max_wait_s: float = Field(20.0, description="longest time a trial waits for the server during a run, s")
        timeout_s: float = Field(30.0, description="HTTP timeout per request, s")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    def preflight(self) -> str | None:
        """No server URL, or no API key for it: ``kinegait run`` refuses to start (it ran every trial,
        queued the uploads for no server and exited 0, a warning among the progress lines)."""
        url, api_key, _ca, _pub = settings_from_env(self.config.server_url)
        if not url:
            return (f"no server URL to upload to: set ${URL_ENV} and ${API_KEY_ENV} (or with.server_url), "
                    "or remove this node to keep the results local")
        if not api_key:
            return (f"no API key for {url}: set ${API_KEY_ENV} to the clinic's dispatcher key "
                    "(`kinegait server create-api-key` prints one)")
        return insecure_url(url)

    @classmethod
    def undelivered(cls, receipt: DispatchReceipt, out_dir: Path | None) -> str | None:
        """Why a cached upload must be made again: artifacts of the ``files`` receipt that were
        skipped as not found (not written yet, or deleted) never reached the server, and the
        product's key does not change once they exist. Files withheld on purpose (personal data,
        too large, a duplicate name) are no reason: they would be withheld again."""
        missing = [str(it.get("name")) for it in receipt.items
                   if it.get("kind") == "skipped-file" and str(it.get("reason", "")).startswith(NOT_FOUND)]
        if not missing:
            return None
        return (f"{len(missing)} file(s) to upload were not found at the last upload "
                f"({', '.join(missing)})")

    @classmethod
    def outbox_path(cls, out_dir: Path, config: StageConfig | None = None) -> Path:
        name = getattr(config, "outbox_file", OUTBOX_NAME) if config is not None else OUTBOX_NAME
        return (Path(out_dir) / name).resolve()

    def run(self, ctx: StageContext, **inputs: Artifact) -> dict[str, Artifact]:
        from kinegait.server.metrics import cycle_knee_from_array

        cfg = self.config
        gait: GaitResult = inputs["gait"]  # type: ignore[assignment]
        receipt: DispatchReceipt | None = inputs.get("files")  # type: ignore[assignment]
        if ctx.out_dir is None:
            raise ValueError("telerehab: the run has no output folder for the outbox")
        cycle = cycle_knee_from_array(gait.cycle_knee_deg) if gait.cycle_knee_deg.size else None
        meta, personal = build_upload(dict(gait.report), ctx.trial, cycle, dict(cfg.personal_columns),
                                      cfg.code_column)
        files, skipped = self._collect_files(receipt, personal, split_personal(
            dict(gait.report.get("manifest") or {}), dict(cfg.personal_columns))[1])
        for n, reason in skipped:
            if reason.startswith("contains personal data"):
                ctx.log.warning("telerehab: %s of trial %s is not uploaded: it %s", n, ctx.trial.trial_id, reason)
        products, spec = store_provenance(ctx.store_path)
        if ctx.pipeline is not None:
            import yaml

            spec = yaml.safe_dump(ctx.pipeline, sort_keys=False)  # the spec as run, not one rebuilt from products
        if products:
            meta["provenance"] = {**meta["provenance"], "products": products}
        if spec:
            meta["spec"] = spec
        # The key covers the report and files only: re-running the same analysis is the same visit.
        key = idempotency_key(meta["report"], files)
        meta["idempotency_key"] = key
        url, api_key, ca, pub = settings_from_env(cfg.server_url)
        outbox = Outbox(self.outbox_path(ctx.out_dir, cfg))
        sender = None
        sealed = False
        stored: dict[str, Any] | None = personal or None
        refused = insecure_url(url) if url else None
        if personal and not pub and url and not refused and outbox.get(key) is None:
            # Sealed for the server before they are written when it answers; else the outbox
            # seals them at rest and the delivery seals them for the server later.
            import httpx

            sender = Sender(url, api_key, ca_file=ca, timeout_s=cfg.timeout_s, outbox=outbox)
            try:
                pub = sender.transport_key()
            except (httpx.HTTPError, ValueError, KeyError) as exc:
                ctx.log.info("telerehab: no transport key from %s (%s: %s); the personal fields of trial %s "
                             "are sealed at rest in the outbox until it answers", url, type(exc).__name__, exc,
                             ctx.trial.trial_id)
        if personal and pub:
            from kinegait.server.crypto import seal_for

            clinic = sender.clinic_id if sender is not None else None  # None with a pinned key: bound to the code only
            stored, sealed = seal_for(pub, personal, code=str(meta["patient"]["code"]), clinic=clinic), True
        try:
            outbox.enqueue(key, ctx.trial.trial_id, url, meta, stored, sealed, files,
                           clear_fields=personal if sealed else None)
        except BaseException:
            if sender is not None:
                sender.close()
            raise
        if refused:
            raise TelerehabError(f"{refused}; the upload of trial {ctx.trial.trial_id} stays queued in {outbox.path}: "
                                 f"set ${URL_ENV} to the server's https address, then run "
                                 f"`kinegait dispatch flush --url https://... {Path(ctx.out_dir)}`")
        try:
            if url:
                if sender is None:
                    sender = Sender(url, api_key, ca_file=ca, timeout_s=cfg.timeout_s, public_key=pub, outbox=outbox)
                item = outbox.deliver(key, sender, attempts=cfg.attempts, base_s=cfg.backoff_base_s,
                                      cap_s=cfg.backoff_max_s, deadline=time.time() + cfg.max_wait_s)
            else:
                queued = outbox.get(key)
                if queued is None:  # enqueued just above
                    raise RuntimeError(f"telerehab: item {key} missing from the outbox {outbox.path}")
                item = queued
                ctx.log.warning("telerehab: no server URL (set $%s); %s stays queued in %s", URL_ENV, key,
                                outbox.path)
        finally:
            if sender is not None:
                sender.close()
        counts = outbox.counts()
        if url and (item.state == "rejected" or (item.state == "pending"
                                                 and refused_credentials(item.last_error, api_key))):
            raise TelerehabError(failure_message(url, item, outbox, ctx.out_dir))
        record = {"kind": "upload", "key": key, "state": item.state, "attempts": item.attempts,
                  "error": item.last_error, "outbox": str(outbox.path), "files": [f[0] for f in files],
                  "outbox_pending": counts["pending"], "outbox_rejected": counts["rejected"]}
        if item.response:
            record.update({k: item.response.get(k) for k in ("visit_id", "patient_id", "created")})
        items = [record] + [{"kind": "skipped-file", "name": n, "reason": r} for n, r in skipped]
        return {"receipt": DispatchReceipt(destination=url or "(no server URL: queued)", items=items,
                                           queued=int(item.state == "pending"))}

    def _collect_files(self, receipt: DispatchReceipt | None, personal: dict[str, str] | None = None,
                       clean_manifest: dict[str, str] | None = None
                       ) -> tuple[list[tuple[str, str, bytes]], list[tuple[str, str]]]:
        """(name, media type, de-identified bytes) of the receipt's artifacts to upload, and
        (name, reason) of those not uploaded (missing, too large, holding personal data)."""
        files: list[tuple[str, str, bytes]] = []
        skipped: list[tuple[str, str]] = []
        if receipt is None:
            return files, skipped
        limit = self.config.max_file_mb * 1024 * 1024
        seen = set()
        for it in receipt.items:
            path = it.get("path")
            if not path or it.get("kind") in self.config.skip_kinds:
                continue
            p = Path(str(path))
            if not p.is_file():
                skipped.append((p.name, f"{NOT_FOUND}: {p}"))
                continue
            if p.stat().st_size > limit:
                skipped.append((p.name, f"{p.stat().st_size} bytes > max_file_mb"))
                continue
            if p.name in seen:
                skipped.append((p.name, "another file has the same name"))
                continue
            seen.add(p.name)
            data = deidentify_artifact(p.name, p.read_bytes(), clean_manifest or {}, dict(self.config.personal_columns))
            leaked = personal_fields_in(p.name, data, personal or {})
            if leaked:
                skipped.append((p.name, f"contains personal data ({', '.join(leaked)})"))
                continue
            files.append((p.name, artifact_media_type(p.name), data))
        return files, skipped

    def finalize_cohort(self, out_dir: Path, receipts: list[tuple[TrialInfo, DispatchReceipt]],
                        failures: list[dict[str, str]] | None = None) -> None:
        """One more delivery pass over everything queued, then ``telerehab-status.json`` next to the outbox.
        ``failures`` is not used: a trial that produced no report has nothing to send (the run report
        and the local report folder name it)."""
        cfg = self.config
        path = self.outbox_path(out_dir, cfg)
        if not path.exists():
            return
        outbox = Outbox(path)
        url, api_key, ca, pub = settings_from_env(cfg.server_url)
        pending = outbox.items("pending")
        # Rows this server already refused the current key for are not sent again with it in this
        # run (a trial's delivery failed on it); unless an upload of this run got through with it.
        refused = [i for i in pending if i.server_url == url and refused_credentials(i.last_error, api_key)]
        worked = any(it.get("kind") == "upload" and it.get("state") == "sent" for _t, rc in receipts for it in rc.items)
        insecure = insecure_url(url) if url else None
        if url and pending and (worked or not refused) and not insecure:
            sender = Sender(url, api_key, ca_file=ca, timeout_s=cfg.timeout_s, public_key=pub, outbox=outbox)
            try:
                outbox.flush(sender, attempts=cfg.attempts, base_s=cfg.backoff_base_s, cap_s=cfg.backoff_max_s,
                             deadline=time.time() + cfg.max_wait_s)
            finally:
                sender.close()
            refused = [i for i in outbox.items("pending") if i.server_url == url
                       and refused_credentials(i.last_error, api_key)]
        status = write_status(outbox)
        if insecure and pending:
            raise TelerehabError(f"{insecure}: {len(pending)} upload(s) stay queued in {outbox.path} (see {status})")
        if url and refused:
            raise TelerehabError(f"{_refused(url, refused[0].last_error)}: "
                                 f"{outbox.counts()['pending']} upload(s) stay queued in {outbox.path} (see {status}); "
                                 f"set ${API_KEY_ENV} to a valid dispatcher key, then run "
                                 f"`kinegait dispatch flush {Path(out_dir)}`")


def _refused(url: str, error: str) -> str:
    """'<url> refused the API key (HTTP 401: ...)' from a row's error (without the key fingerprint)."""
    if error.startswith("no API key"):
        return f"no API key for {url} (set ${API_KEY_ENV})"
    return f"{url} refused the API key ({error.split(' (API key ')[0]})"


def failure_message(url: str, item: Item, outbox: Outbox, out_dir: Path | None) -> str:
    """Why the upload of ``item`` failed for good in this run, and what to do (for TelerehabError)."""
    where = Path(out_dir) if out_dir is not None else outbox.path
    if item.state == "rejected":
        return (f"{url} rejected the upload of trial {item.trial} ({item.last_error}); it is kept in {outbox.path} "
                f"as rejected and not retried: fix the cause, then run "
                f"`kinegait dispatch flush --retry-rejected {where}`")
    return (f"{_refused(url, item.last_error)}; the upload of trial {item.trial} stays queued in {outbox.path} and "
            f"is not retried in this run: set ${API_KEY_ENV} to a valid dispatcher key, then run "
            f"`kinegait dispatch flush {where}`")


def write_status(outbox: Outbox) -> Path:
    """``telerehab-status.json``: counts and the rows still queued or rejected (with their errors)."""
    status = {"outbox": str(outbox.path), "counts": outbox.counts(),
              "queued": [{"key": i.key, "trial": i.trial, "attempts": i.attempts, "error": i.last_error}
                         for i in outbox.items("pending")],
              "rejected": [{"key": i.key, "trial": i.trial, "error": i.last_error} for i in outbox.items("rejected")]}
    out = outbox.path.with_name("telerehab-status.json")
    # owner-only, as the outbox (the rows name trials and carry the server's answers): a new file of
    # our own (mkstemp: O_EXCL, 0600), never a leftover or a symlink at a fixed temporary name
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=out.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(status, indent=2))
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out
