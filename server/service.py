"""Server logic independent of HTTP: settings, identities, permissions, records and uploads.

Permission model (who may see a patient's records):

* ``admin``: every patient;
* ``clinician``: patients of their own clinic and patients assigned to them;
* ``patient``: only the patient record linked to their account;
* ``researcher``: no patient record; only de-identified aggregates and pseudonymous exports;
* ``dispatcher`` (an API key with the ``upload`` scope, bound to a clinic): uploads only.
"""

from __future__ import annotations

import datetime as dt
import difflib
import hashlib
import hmac
import json
import logging
import math
import re
import secrets
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from kinegait.server import crypto, metrics
from kinegait.server.db import DEFAULT_DB_URL, make_engine, migrate, session_factory
from kinegait.server.models import (
    ROLES,
    ApiKey,
    ArtifactFile,
    Assignment,
    AuditLog,
    Clinic,
    Patient,
    ServerSecret,
    Token,
    User,
    Visit,
    utcnow,
)
from sqlalchemy import Engine, Select, delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from kinegait.gait_report import GaitReport

log = logging.getLogger("kinegait.server")

PERSONAL_FIELDS = ("name", "date_of_birth", "mrn", "notes")
_PERSONAL_LIMITS = {"name": 200, "date_of_birth": 10, "mrn": 64, "notes": 5000}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")
_DATE_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")
API_KEY_PREFIX = "kgk_"
#: usernames with recent failed log-ins kept before the expired ones are dropped
_FAILURES_PRUNE_AT = 10_000
TRANSPORT_SECRET = "transport-x25519"
#: a transport key replaced by a rotation: ``transport-x25519:<kid>``, accepted until its grace ends
PREVIOUS_TRANSPORT_PREFIX = TRANSPORT_SECRET + ":"
#: the longest grace a replaced transport key is accepted for after a rotation, s (365 days)
MAX_TRANSPORT_GRACE_S = 365 * 86400.0


class ServiceError(Exception):
    """A request that cannot be honoured; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, message: str, code: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        #: a machine-readable error code a client may act on (answered as ``code`` and the
        #: ``X-Kinegait-Error`` header), None for most errors: clients must not match the message
        self.code = code


#: the error code of a sealed box made for a transport key this server replaced or never had: the
#: dispatcher seals the fields again for the current key (it matched a substring of the message)
TRANSPORT_KEY_REPLACED = "transport_key_replaced"
ERROR_CODE_HEADER = "X-Kinegait-Error"
#: the error code of an upload with personal fields for a patient whose stored record does not
#: authenticate: permanent (the dispatcher rejects the row), unlike other 409s
PATIENT_INTEGRITY = "patient_integrity"


class UnknownTransportKey(crypto.CryptoError):
    """A sealed box names a transport key this server replaced (its grace over) or never had."""


class IntegrityFailure(ServiceError):
    """A patient's sealed personal fields do not authenticate or are bound to another record (the
    database was changed outside the server). The answer names the record only: the details name
    pseudonymous ids (research linkage keys) and go to the server's log."""

    def __init__(self, patient_id: int) -> None:
        super().__init__(500, f"patient {patient_id}: personal fields cannot be shown (integrity check failed)")
        self.patient_id = patient_id


def bad(message: str) -> ServiceError:
    return ServiceError(400, message)


def did_you_mean(value: str, options: Iterable[str], what: str = "") -> str:
    """``"; did you mean 'X' or 'Y'?"`` for the options closest to ``value`` (any case); when none
    is close, ``"; <what>: A, B, ..."`` (the first 10) if ``what`` is given, else ``""``."""
    opts = sorted({str(o) for o in options})
    by_lower = {o.lower(): o for o in opts}
    close = difflib.get_close_matches(str(value).lower(), list(by_lower), n=3, cutoff=0.6)
    if close:
        return "; did you mean " + " or ".join(repr(by_lower[c]) for c in close) + "?"
    if what and opts:
        return f"; {what}: " + ", ".join(repr(o) for o in opts[:10]) + (" ..." if len(opts) > 10 else "")
    return ""


@dataclass
class Settings:
    """Server settings (command-line options of ``kinegait serve``)."""

    db_url: str = DEFAULT_DB_URL
    key_file: Path | None = Path("kinegait-server.key")
    token_ttl_s: float = 8 * 3600.0
    #: A login token unused for this long is refused (a clinician's phone left signed in), s; 0 = off.
    token_idle_s: float = 30 * 60.0
    max_upload_bytes: int = 25 * 1024 * 1024
    max_artifact_bytes: int = 20 * 1024 * 1024
    #: k of the research outputs' small-group suppression (k-anonymity over condition and visit
    #: label): a group of fewer than k patients is left out of the cohort aggregates and the export.
    research_min_group: int = 5
    secure_cookies: bool = False
    #: FastAPI's /docs (Swagger UI) and /redoc pages: they load their script and styles from a CDN
    #: (a blank page on a clinic network without internet; a compromised CDN runs script in a page
    #: that holds an API token), so they are off unless asked for; /openapi.json is always served.
    api_docs: bool = False
    create_key: bool = True
    #: argon2id cost (RFC 9106); the defaults are argon2-cffi's. Tests lower them for speed.
    argon2_time_cost: int = 3
    argon2_memory_kib: int = 65536
    #: Log-in throttling: this many failures of one username within the window lock it for the window.
    login_max_failures: int = 5
    login_window_s: float = 300.0
    #: Time a retirement of master keys waits for uploads that wrapped with the old key to commit, s.
    key_retire_grace_s: float = 2.0
    #: After a transport key rotation, uploads sealed for the previous key are accepted this long, s
    #: (rows a dispatcher queued while the server was down, sealed with the key it had then).
    transport_grace_s: float = 30 * 86400.0


@dataclass(frozen=True)
class Principal:
    """Who is calling: a person (bearer token / cookie) or a dispatcher (API key)."""

    kind: str
    role: str
    name: str
    user_id: int | None = None
    clinic_id: int | None = None
    patient_id: int | None = None
    scopes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def actor(self) -> str:
        return f"{self.kind}:{self.name}"


# ------------------------------------------------------------------------------ passwords & tokens
def hash_password(hasher: PasswordHasher, password: str) -> str:
    if len(password) < 8:
        raise bad("password must have at least 8 characters")
    return hasher.hash(password)


def verify_password(hasher: PasswordHasher, stored: str, password: str) -> bool:
    try:
        return hasher.verify(stored, password)
    except (VerificationError, InvalidHashError):
        return False


def _file_stamp(path: Path | None) -> tuple[int, int, int] | None:
    """(mtime ns, size, inode) of ``path``, None when it is not there (a changed file changes it)."""
    if path is None:
        return None
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size, st.st_ino


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def record_binding(patient_id: int, clinic_id: int, code: str, pseudo_id: str) -> str:
    """The record a patient's sealed personal fields belong to: the associated data of their
    encryption (and of their data key's wrap). Bound to the pseudonymous id alone (before), the
    sealed fields of two patients could be swapped, pseudonymous ids included, by anyone able to
    write the database: each patient's visits then showed the other's name."""
    return json.dumps({"patient": patient_id, "clinic": clinic_id, "code": code, "pseudo": pseudo_id},
                      sort_keys=True, separators=(",", ":"))


def _open_secret(ring: crypto.Keyring, row: ServerSecret) -> dict[str, Any]:
    """The fields of a ``server_secrets`` row, sealed under its own name (raises crypto.CryptoError)."""
    return crypto.open_record(ring, crypto.Envelope(row.ciphertext, row.wrapped_key, row.key_version), row.name)


def _binding_text(bound: str) -> str:
    """'patient 7 (clinic 1, code 'A002')' from a stored binding, for messages."""
    try:
        b = json.loads(bound)
        return f"patient {b['patient']} (clinic {b['clinic']}, code {b['code']!r}, pseudonymous id {b['pseudo']})"
    except (ValueError, KeyError, TypeError):
        return f"an unreadable binding {bound[:60]!r}"


class Service:
    """The server's state: database sessions, the master keyring and the transport key."""

    def __init__(self, settings: Settings, engine: Engine | None = None) -> None:
        self.settings = settings
        self.hasher = PasswordHasher(time_cost=settings.argon2_time_cost, memory_cost=settings.argon2_memory_kib)
        self.engine = engine or make_engine(settings.db_url)
        migrate(self.engine)
        self.sessions: sessionmaker[Session] = session_factory(self.engine)
        self.keyring = crypto.Keyring.load(settings.key_file, create=settings.create_key)
        self._keyring_lock = threading.Lock()
        self._keyring_stamp = _file_stamp(self.keyring.path)
        #: transport private keys opened so far, by key id, with the time they are accepted until (None: current)
        self._transport_privs: dict[str, tuple[bytes, float | None]] = {}
        #: the current transport secret as last opened: ((wrapped key, ciphertext), private, public)
        self._current_transport_cache: tuple[tuple[bytes, bytes], bytes, bytes] | None = None
        #: (public column, derived public key) pairs of a mismatch already logged
        self._public_mismatch_logged: set[tuple[str, bytes]] = set()
        self._load_transport_key()
        self.drop_expired_transport_keys()
        self.rebind_legacy_records()
        self._failures: dict[str, list[float]] = {}
        self._dummy: str | None = None
        self._failures_lock = threading.Lock()

    # -- keys
    def _load_transport_key(self) -> tuple[bytes, str]:
        with self.sessions() as s:
            row = s.get(ServerSecret, TRANSPORT_SECRET)
            if row is None:
                priv, pub = crypto.transport_keypair()
                env = crypto.seal_record(self.keyring, {"key": crypto.b64e(priv)}, TRANSPORT_SECRET)
                row = ServerSecret(name=TRANSPORT_SECRET, ciphertext=env.ciphertext, wrapped_key=env.wrapped_key,
                                   key_version=env.key_version, public=crypto.b64e(pub))
                s.add(row)
                try:
                    s.commit()
                except IntegrityError:  # another worker created it first
                    s.rollback()
                    row = s.get(ServerSecret, TRANSPORT_SECRET)
                    assert row is not None
            fields = _open_secret(self.keyring, row)
            priv = crypto.b64d(fields["key"])
            return priv, crypto.b64e(crypto.public_from_private(priv))

    @property
    def transport_public(self) -> str:
        """The current transport public key (base64), read from the database: a rotation by another
        process (``kinegait server rotate-transport-key``) is published at once. It is derived from
        the private key (opened with the master key), never served as the row's ``public`` column
        says: anyone able to write the database could put their own key there, and the dispatchers
        sealed the personal fields for them."""
        with self.sessions() as s:
            row = s.get(ServerSecret, TRANSPORT_SECRET)
            if row is None:
                return self._load_transport_key()[1]
            return crypto.b64e(self._current_transport(row)[1])

    def _current_transport(self, row: ServerSecret) -> tuple[bytes, bytes]:
        """(private, public) raw keys of the current transport secret ``row``: the public key derived
        from the private one; a ``public`` column naming another key is logged (the database was
        changed outside the server) and not used. Opened once per stored secret."""
        cache_key = (bytes(row.wrapped_key), bytes(row.ciphertext))
        got = self._current_transport_cache
        if got is None or got[0] != cache_key:
            fields = _open_secret(self.current_keyring(), row)
            priv = crypto.b64d(fields["key"])
            got = (cache_key, priv, crypto.public_from_private(priv))
            self._current_transport_cache = got
        _, priv, pub = got
        if row.public != crypto.b64e(pub) and (row.public, pub) not in self._public_mismatch_logged:
            # once per stored value: every (unauthenticated) GET of the transport key logged it
            self._public_mismatch_logged.add((row.public, pub))
            stored = crypto.key_id(crypto.b64d(row.public)) if row.public else "(none)"
            log.error("server_secrets %s: its public column is key %s, not the public key of its private key "
                      "(%s): the database was changed outside the server; %s is published and used", TRANSPORT_SECRET,
                      stored, crypto.key_id(pub), crypto.key_id(pub))
        return priv, pub

    def _transport_priv(self, kid: str | None) -> bytes:
        """The private key a sealed box names (``kid``; None: the current one); a key retired by a
        rotation is accepted until its grace period ends (``Settings.transport_grace_s``)."""
        with self.sessions() as s:
            rows = {r.name: r for r in s.scalars(select(ServerSecret).where(
                (ServerSecret.name == TRANSPORT_SECRET) | ServerSecret.name.startswith(PREVIOUS_TRANSPORT_PREFIX)))}
            current = rows.get(TRANSPORT_SECRET)
            if current is None:
                raise crypto.CryptoError("this server has no transport key yet (restart it)")
            current_kid = crypto.key_id(self._current_transport(current)[1])
            kid = kid or current_kid
            name = TRANSPORT_SECRET if kid == current_kid else PREVIOUS_TRANSPORT_PREFIX + kid
            row = rows.get(name)
            if row is None:
                raise UnknownTransportKey(f"made for transport key {kid}, which this server does not have (its key is "
                                          f"{current_kid}: fetch /api/v1/transport-key again)")
            if kid not in self._transport_privs or (name == TRANSPORT_SECRET) != (self._transport_privs[kid][1] is None):
                ring = self.current_keyring()
                try:
                    fields = _open_secret(ring, row)
                except crypto.CryptoError as exc:
                    if name == TRANSPORT_SECRET:
                        raise
                    # a replaced key's row changed outside the server: unusable, as if replaced and gone;
                    # a plain 400 made the dispatcher reject the row where it can seal it again (review 3)
                    log.error("server_secrets %s: the replaced transport key does not open (%s); a box sealed for "
                              "it is refused as for a replaced key", name, exc)
                    raise UnknownTransportKey(f"made for transport key {kid}, replaced by {current_kid}, and its "
                                              "stored copy cannot be used (fetch /api/v1/transport-key again and "
                                              "seal them anew)") from None
                until = fields.get("accept_until")
                priv = crypto.b64d(fields["key"])
                if crypto.key_id(crypto.public_from_private(priv)) != kid:  # a row renamed outside the server
                    raise UnknownTransportKey(f"made for transport key {kid}, which this server does not have "
                                                  f"(its key is {current_kid}: fetch /api/v1/transport-key again)")
                self._transport_privs[kid] = (priv, None if until is None else float(until))
        priv, until = self._transport_privs[kid]
        if until is not None and not time.time() <= until:  # a NaN (stored before the check) is over too
            when = (dt.datetime.fromtimestamp(until, dt.UTC).strftime("%Y-%m-%d %H:%M UTC") if math.isfinite(until)
                    else f"{until} (not a time)")
            # deleted now, not at the next rotation: a replaced private key is kept no longer than needed
            with self.sessions() as s:
                s.execute(delete(ServerSecret).where(ServerSecret.name == name))
                s.commit()
            self._transport_privs.pop(kid, None)
            raise UnknownTransportKey(f"made for transport key {kid}, replaced by {current_kid} and accepted until "
                                      f"{when} only (fetch /api/v1/transport-key again and seal them anew)")
        return priv

    @staticmethod
    def _accept_until_over(fields: dict[str, Any], now: float) -> bool:
        """Whether a replaced transport key's grace (``accept_until``, s since the epoch) is over; a
        missing or non-finite one (a NaN grace before it was refused) counts as over."""
        try:
            until = float(fields.get("accept_until") or 0)
        except (TypeError, ValueError):
            return True
        return not (math.isfinite(until) and now <= until)

    def _drop_expired_transport_keys(self, s: Session, ring: crypto.Keyring, now: float) -> list[str]:
        """Delete the replaced transport keys whose grace is over (in ``s``, not committed); their key ids."""
        dropped = []
        for prev in s.scalars(select(ServerSecret).where(ServerSecret.name.startswith(PREVIOUS_TRANSPORT_PREFIX))):
            try:
                f = _open_secret(ring, prev)
            except crypto.CryptoError as exc:
                # changed outside the server: no box can be opened with it anyway; one such row
                # stopped the server's start (and every rotation): left as it is, logged, audited
                log.error("server_secrets %s: the replaced transport key does not open (%s); left as it is, "
                          "not used", prev.name, exc)
                self.audit(s, None, "transport_key.integrity",
                           detail=f"server_secrets {prev.name}: does not open, not used")
                continue
            if self._accept_until_over(f, now):
                kid = prev.name[len(PREVIOUS_TRANSPORT_PREFIX):]
                dropped.append(kid)
                self._transport_privs.pop(kid, None)
                s.delete(prev)
        return dropped

    def drop_expired_transport_keys(self) -> list[str]:
        """Delete the replaced transport keys whose grace is over (at every start); their key ids."""
        with self.sessions() as s:
            dropped = self._drop_expired_transport_keys(s, self.current_keyring(), time.time())
            s.commit()
        if dropped:
            log.info("transport keys %s deleted: their grace after a rotation is over", ", ".join(dropped))
        return dropped

    def rotate_transport_key(self, grace_s: float | None = None) -> dict[str, Any]:
        """A new transport key pair; uploads sealed for the one it replaces are accepted for ``grace_s``
        (default ``settings.transport_grace_s``). Previous keys whose grace ended are deleted."""
        grace = self.settings.transport_grace_s if grace_s is None else grace_s
        if not isinstance(grace, int | float) or not math.isfinite(grace) or not 0 <= grace <= MAX_TRANSPORT_GRACE_S:
            # NaN made 'now + grace' NaN: no time is after it, the replaced key was accepted for ever;
            # so did 1e300 s (finite)
            raise bad(f"transport key grace must be a finite number of seconds >= 0 and at most "
                      f"{MAX_TRANSPORT_GRACE_S:g} (365 days), got {grace!r}")
        ring = self.current_keyring()
        now = time.time()
        with self.sessions() as s:
            row = s.get(ServerSecret, TRANSPORT_SECRET)
            if row is None:
                raise ServiceError(409, "this server has no transport key yet (start it once)")
            old = _open_secret(ring, row)
            old_pub = crypto.public_from_private(crypto.b64d(old["key"]))
            old_kid = crypto.key_id(old_pub)
            dropped = self._drop_expired_transport_keys(s, ring, now)
            prev_name = PREVIOUS_TRANSPORT_PREFIX + old_kid
            env = crypto.seal_record(ring, {"key": old["key"], "accept_until": now + grace}, prev_name)
            s.merge(ServerSecret(name=prev_name, ciphertext=env.ciphertext, wrapped_key=env.wrapped_key,
                                 key_version=env.key_version,
                                 public=crypto.b64e(old_pub)))
            priv, pub = crypto.transport_keypair()
            env = crypto.seal_record(ring, {"key": crypto.b64e(priv)}, TRANSPORT_SECRET)
            # compare and set: two rotations at once would otherwise both retire the same key
            done = s.execute(update(ServerSecret).where(ServerSecret.name == TRANSPORT_SECRET,
                                                        ServerSecret.wrapped_key == row.wrapped_key)
                             .values(ciphertext=env.ciphertext, wrapped_key=env.wrapped_key,
                                     key_version=env.key_version, public=crypto.b64e(pub)))
            if not done.rowcount:  # type: ignore[attr-defined]
                s.rollback()
                raise ServiceError(409, "the transport key was changed meanwhile (another rotation?); run it again")
            s.commit()
        return {"kid": crypto.key_id(pub), "previous": old_kid, "previous_accepted_until": now + grace,
                "dropped": dropped}

    def current_keyring(self) -> crypto.Keyring:
        """The keyring, reloaded when its key file changed since it was read.

        ``kinegait server rotate-key`` runs in another process while the server runs: without the
        reload the server could not open the records re-wrapped with the new version, and kept
        wrapping new records with the old one, which ``--retire`` then deletes (those records were
        lost at the next start)."""
        path = self.keyring.path
        if path is None:  # from $KINEGAIT_MASTER_KEY: rotation is refused
            return self.keyring
        stamp = _file_stamp(path)
        if stamp is not None and stamp != self._keyring_stamp:
            with self._keyring_lock:
                if stamp != self._keyring_stamp:
                    ring = crypto.Keyring.parse(path.read_text(), str(path))
                    ring.path = path
                    self.keyring, self._keyring_stamp = ring, stamp
        return self.keyring

    def rotate_master_key(self, *, save: bool = True) -> dict[str, Any]:
        """Add a master key version and re-wrap every data key with it (then save the key file);
        ``skipped``: the ids of patient records left as they were (they do not authenticate)."""
        ring = self.current_keyring()
        if save and ring.path is None:
            # The new version would exist in this process only: every record re-wrapped with it
            # would be lost when it ends.
            raise crypto.CryptoError(f"the master key comes from ${crypto.MASTER_KEY_ENV}; rotate with a key file")
        old_versions = set(ring.keys)
        new = ring.add_version()
        skipped: list[int] = []
        with self.sessions() as s:
            n = self._rewrap_rows(s, ring, None, skipped=skipped)
            if save and ring.path is not None:
                # The key file gains the new version before the rewrapped rows are committed, so a
                # crash in between leaves rows that the (still listed) old version opens.
                ring.save()
                self._keyring_stamp = _file_stamp(ring.path)
            s.commit()
        return {"active": new, "records": n, "previous_versions": len(old_versions), "skipped": skipped}

    def rebind_legacy_records(self) -> int:
        """Bind the records stored before the binding (``personal_bound`` NULL) to their rows
        (:func:`record_binding`): their fields are opened and sealed again; returns how many. One
        that does not open is left as it is (logged and audited by patient id): it stopped the start."""
        with self.sessions() as s:
            if s.scalar(select(func.count(Patient.id)).where(Patient.personal_bound.is_(None))) == 0:
                return 0
            skipped: list[int] = []
            n = self._rewrap_rows(s, self.current_keyring(), None, legacy_only=True, skipped=skipped)
            s.commit()
        if skipped:
            log.error("patients %s: stored before the binding, their personal fields do not open; left unbound "
                      "(the server starts without them)", ", ".join(map(str, skipped)))
        return n

    @staticmethod
    def _patient_context(row: Any) -> str:
        """The context a patient row's fields are sealed under: its binding, or (a record stored
        before the binding) its pseudonymous id; a binding naming another record is refused
        (:class:`IntegrityFailure`; the details, pseudonymous ids included, go to the server's log only)."""
        if row.personal_bound is None:
            return str(row.pseudo_id)
        expected = record_binding(row.id, row.clinic_id, row.code, row.pseudo_id)
        if row.personal_bound != expected:
            log.error("patient %s: its personal fields were sealed for %s, not for this record (%s): the database "
                      "was changed outside the server; restore the record from a backup", row.id,
                      _binding_text(row.personal_bound), _binding_text(expected))
            raise IntegrityFailure(row.id)
        return expected

    @classmethod
    def _rewrap_rows(cls, s: Session, ring: crypto.Keyring, versions: set[int] | None,
                     legacy_only: bool = False, skipped: list[int] | None = None) -> int:
        """Re-wrap the data key of every patient record and server secret (those wrapped with one of
        ``versions``, when given) with the ring's active version; returns the number of patients.
        A patient record stored before the binding is sealed again, bound to its row
        (:func:`record_binding`); ``legacy_only``: only those.

        Each row is written only where its wrapped key is still the one read (compare and set): a
        running server that stores a record's personal fields meanwhile gives it a fresh data key,
        which the re-wrap of the old one would overwrite, leaving ciphertext no key opens. Such a
        row is read again and its new key re-wrapped. A patient record that does not authenticate
        is left as it is, logged and audited, its id added to ``skipped``."""
        n = 0
        cols = (Patient.id, Patient.clinic_id, Patient.code, Patient.pseudo_id, Patient.personal, Patient.wrapped_key,
                Patient.key_version, Patient.personal_bound)
        q = select(*cols)
        if versions is not None:
            q = q.where(Patient.key_version.in_(versions))
        if legacy_only:
            q = q.where(Patient.personal_bound.is_(None))
        for row in s.execute(q).all():
            try:
                for _attempt in range(10):
                    env = crypto.Envelope(row.personal, row.wrapped_key, row.key_version)
                    if row.personal_bound is None:
                        bound = record_binding(row.id, row.clinic_id, row.code, row.pseudo_id)
                        new = crypto.seal_record(ring, crypto.open_record(ring, env, row.pseudo_id), bound)
                        values: dict[str, Any] = {"personal": new.ciphertext, "wrapped_key": new.wrapped_key,
                                                  "key_version": new.key_version, "personal_bound": bound}
                    elif legacy_only:
                        break  # bound meanwhile by another process
                    else:
                        new = crypto.rewrap(ring, env, cls._patient_context(row))
                        values = {"wrapped_key": new.wrapped_key, "key_version": new.key_version}
                    done = s.execute(update(Patient).where(Patient.id == row.id,
                                                           Patient.wrapped_key == row.wrapped_key).values(**values))
                    if done.rowcount:  # type: ignore[attr-defined]
                        break
                    now = s.execute(select(*cols).where(Patient.id == row.id)).first()
                    if now is None or (versions is not None and now.key_version not in versions):
                        break  # deleted, or written meanwhile with a version that stays
                    row = now
                else:
                    raise ServiceError(409, f"patients {row.id}: changed 10 times while its key was re-wrapped; "
                                            "run the rotation again")
            except (crypto.CryptoError, IntegrityFailure) as exc:
                # One record that does not authenticate (changed outside the server) stopped the
                # server's start, or a whole rotation with a 500: it is left as it is, named, and the
                # others go on. Its key version stays in use (a retirement keeps it).
                if not isinstance(exc, IntegrityFailure):
                    log.error("patient %s: its personal fields cannot be opened: %s", row.id, exc)
                log.error("patient %s: left as it is by the key rotation / re-binding (its personal fields do not "
                          "authenticate: the database was changed outside the server; restore it from a backup)",
                          row.id)
                cls.audit(s, None, "patient.integrity", patient_id=row.id,
                          detail="personal fields do not authenticate: left as they are by the key rotation / "
                                 "re-binding")
                if skipped is not None:
                    skipped.append(row.id)
                continue
            n += 1
        if legacy_only:
            return n
        q2 = select(ServerSecret.name, ServerSecret.ciphertext, ServerSecret.wrapped_key, ServerSecret.key_version)
        if versions is not None:
            q2 = q2.where(ServerSecret.key_version.in_(versions))
        for key, data, wrapped, version in s.execute(q2).all():
            for _attempt in range(10):
                env = crypto.rewrap(ring, crypto.Envelope(data, wrapped, version), key)
                done = s.execute(update(ServerSecret).where(ServerSecret.name == key, ServerSecret.wrapped_key == wrapped)
                                 .values(wrapped_key=env.wrapped_key, key_version=env.key_version))
                if done.rowcount:  # type: ignore[attr-defined]
                    break
                got = s.execute(select(ServerSecret.ciphertext, ServerSecret.wrapped_key, ServerSecret.key_version)
                                .where(ServerSecret.name == key)).first()
                if got is None or (versions is not None and got[2] not in versions):
                    break
                data, wrapped, version = got
            else:
                raise ServiceError(409, f"server_secrets {key}: changed 10 times while its key was re-wrapped; "
                                        "run the rotation again")
        return n

    def retire_old_keys(self, grace_s: float | None = None) -> list[int]:
        """Drop master key versions no record uses any more; returns the dropped versions.

        A running server reloads the key file before it wraps a data key
        (:meth:`current_keyring`), but one that read it just before the rotation may still commit
        a record wrapped with the old version: after ``grace_s`` (default
        ``settings.key_retire_grace_s``) such records are re-wrapped with the active version
        before the old versions are deleted."""
        ring = self.current_keyring()
        with self.sessions() as s:
            used = set(s.scalars(select(Patient.key_version).distinct())) | set(
                s.scalars(select(ServerSecret.key_version).distinct()))
        drop = [v for v in ring.keys if v not in used and v != ring.active]
        if not drop:
            return []
        time.sleep(self.settings.key_retire_grace_s if grace_s is None else grace_s)
        skipped: list[int] = []
        with self.sessions() as s:
            self._rewrap_rows(s, ring, set(drop), skipped=skipped)
            s.commit()
        if skipped:
            # a record left as it was still needs its version: deleting it would lose the record for good
            with self.sessions() as s:
                still = set(s.scalars(select(Patient.key_version).where(Patient.id.in_(skipped))))
            if still & set(drop):
                log.error("master key versions %s kept: patients %s that do not authenticate use them",
                          sorted(still & set(drop)), ", ".join(map(str, skipped)))
            drop = [v for v in drop if v not in still]
            if not drop:
                return []
        for v in drop:
            del ring.keys[v]
        if ring.path is not None:
            ring.save()
            self._keyring_stamp = _file_stamp(ring.path)
        return drop

    # -- audit
    @staticmethod
    def audit(s: Session, who: Principal | None, action: str, *, patient_id: int | None = None,
              visit_id: int | None = None, detail: str = "", client: str = "") -> None:
        s.add(AuditLog(actor=who.actor if who else "system", role=who.role if who else "system", action=action,
                       patient_id=patient_id, visit_id=visit_id, detail=detail[:500], client=client[:100]))

    # -- identities
    def create_clinic(self, name: str) -> Clinic:
        name = name.strip()
        if not name or len(name) > 200:
            raise bad("clinic name must have 1..200 characters")
        with self.sessions() as s:
            if s.scalar(select(Clinic).where(Clinic.name == name)):
                raise ServiceError(409, f"clinic {name!r} already exists")
            c = Clinic(name=name)
            s.add(c)
            s.commit()
            return c

    def clinic_by_name(self, s: Session, name: str) -> Clinic:
        c = s.scalar(select(Clinic).where(Clinic.name == name))
        if c is None:
            names = s.scalars(select(Clinic.name)).all()
            raise ServiceError(404, f"no clinic named {name!r}" + (did_you_mean(name, names, "clinics")
                                                                    or "; there is no clinic yet"))
        return c

    def create_user(self, username: str, password: str, role: str, *, clinic: str | None = None,
                    patient_id: int | None = None, who: Principal | None = None) -> User:
        if not _NAME_RE.match(username or ""):
            raise bad("username: 1..200 characters of letters, digits, '.', '_' or '-'")
        if role not in ROLES:
            raise bad(f"role must be one of {', '.join(ROLES)} (dispatchers use API keys)"
                      + did_you_mean(role or "", ROLES))
        if role == "clinician" and not clinic:
            raise bad("a clinician needs a clinic")
        if role == "patient" and patient_id is None:
            raise bad("a patient account needs the patient id it may see")
        pw = hash_password(self.hasher, password)
        with self.sessions() as s:
            if s.scalar(select(User).where(User.username == username)):
                raise ServiceError(409, f"user {username!r} already exists")
            clinic_id = self.clinic_by_name(s, clinic).id if clinic else None
            if patient_id is not None and s.get(Patient, patient_id) is None:
                raise ServiceError(404, f"no patient with id {patient_id}")
            u = User(username=username, password_hash=pw, role=role, clinic_id=clinic_id, patient_id=patient_id)
            s.add(u)
            # Accounts, keys and assignments grant access to personal data: recorded like its reads
            # (by 'system' when made with the `kinegait server` commands).
            self.audit(s, who, "admin.user.create", patient_id=patient_id,
                       detail=f"{role} {username}" + (f", clinic {clinic}" if clinic else ""))
            s.commit()
            return u

    def create_api_key(self, clinic: str, name: str = "dispatcher", who: Principal | None = None
                       ) -> tuple[ApiKey, str]:
        """A new upload-scoped key for ``clinic``; returns (row, the key text shown once)."""
        key_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
        with self.sessions() as s:
            c = self.clinic_by_name(s, clinic)
            # The secret has 256 bits of entropy, so a fast hash suffices (unlike passwords).
            row = ApiKey(key_id=key_id, secret_hash=_sha256(secret), name=name[:200], clinic_id=c.id,
                         scopes=["upload"])
            s.add(row)
            self.audit(s, who, "admin.apikey.create", detail=f"key {key_id} ({name[:100]}) for clinic {clinic}")
            s.commit()
            return row, f"{API_KEY_PREFIX}{key_id}_{secret}"

    def revoke_api_key(self, key_id: str, who: Principal | None = None) -> None:
        with self.sessions() as s:
            k = s.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
            if k is None:
                raise ServiceError(404, f"no API key {key_id!r}")
            k.revoked = True
            self.audit(s, who, "admin.apikey.revoke", detail=f"key {key_id}")
            s.commit()

    def assign(self, username: str, patient_id: int, who: Principal | None = None) -> None:
        with self.sessions() as s:
            u = s.scalar(select(User).where(User.username == username))
            if u is None or u.role != "clinician":
                names = s.scalars(select(User.username).where(User.role == "clinician")).all()
                raise ServiceError(404, f"no clinician named {username!r}" + did_you_mean(username, names))
            if s.get(Patient, patient_id) is None:
                raise ServiceError(404, f"no patient with id {patient_id}")
            if s.get(Assignment, (u.id, patient_id)) is None:
                s.add(Assignment(user_id=u.id, patient_id=patient_id))
                self.audit(s, who, "admin.assign", patient_id=patient_id, detail=f"to clinician {username}")
                s.commit()

    def _throttled(self, username: str, failed: bool = False) -> bool:
        """Record a failure (when ``failed``) and say whether the username is locked (in-process)."""
        now = time.monotonic()
        with self._failures_lock:
            recent = [t for t in self._failures.get(username, []) if now - t < self.settings.login_window_s]
            if failed:
                recent.append(now)
            if recent:
                self._failures[username] = recent
            else:
                self._failures.pop(username, None)
            if failed and len(self._failures) > _FAILURES_PRUNE_AT:
                # A username's failures were dropped only when it was tried again: failed log-ins
                # under ever new names grew this table (the server's memory) without end.
                window = self.settings.login_window_s
                self._failures = {u: ts for u, ts in self._failures.items() if now - ts[-1] < window}
            return len(recent) >= self.settings.login_max_failures

    def _dummy_hash(self) -> str:
        """A hash of a random password with this server's argon2 parameters (made once)."""
        if self._dummy is None:
            self._dummy = self.hasher.hash(secrets.token_urlsafe(16))
        return self._dummy

    def _failed_login(self, action: str, username: str, client: str) -> None:
        """An audit entry for a refused log-in (guessing shows as a run of them), by 'anonymous'."""
        with self.sessions() as s:
            s.add(AuditLog(actor="anonymous", role="none", action=action, detail=f"username {username[:100]!r}",
                           client=client[:100]))
            s.commit()

    def login(self, username: str, password: str, client: str = "") -> tuple[str, dt.datetime, User]:
        """A new login token for a correct password; ``client`` (the caller's address) goes into the
        audit entry of a refusal. A username locked by its failures is refused without an entry per
        try (cheap requests, no argon2: one each would let a client fill the log at request rate);
        the failure that locks it is recorded as ``auth.login_locked``."""
        if self._throttled(username):
            raise ServiceError(429, f"too many failed log-ins for {username!r}; try again in "
                                    f"{self.settings.login_window_s / 60:.0f} minutes")
        with self.sessions() as s:
            u = s.scalar(select(User).where(User.username == username))
            # An unknown or disabled account costs the same argon2 work as a wrong password: a fast
            # 'no' (0.5 ms against 0.4 s with the default cost, development machine) told which usernames exist.
            stored = u.password_hash if u is not None and u.active else self._dummy_hash()
            ok = verify_password(self.hasher, stored, password) and u is not None and u.active
            if not ok or u is None:
                locked = self._throttled(username, failed=True)
                self._failed_login("auth.login_locked" if locked else "auth.login_failed", username, client)
                raise ServiceError(401, "wrong username or password")
            token = secrets.token_urlsafe(32)
            now = utcnow()
            expires = now + dt.timedelta(seconds=self.settings.token_ttl_s)
            # expired tokens were never removed: their hashes piled up with every log-in
            s.execute(delete(Token).where(Token.expires_at < now))
            s.add(Token(token_hash=_sha256(token), user_id=u.id, expires_at=expires))
            s.commit()
            return token, expires, u

    def logout(self, token: str) -> None:
        with self.sessions() as s:
            t = s.scalar(select(Token).where(Token.token_hash == _sha256(token)))
            if t is not None:
                s.delete(t)
                s.commit()

    def authenticate(self, credential: str) -> Principal:
        """A principal from a bearer token or an API key; raises 401 with the reason."""
        if credential.startswith(API_KEY_PREFIX):
            parts = credential[len(API_KEY_PREFIX):].split("_", 1)
            if len(parts) != 2:
                raise ServiceError(401, "malformed API key")
            with self.sessions() as s:
                k = s.scalar(select(ApiKey).where(ApiKey.key_id == parts[0]))
                if k is None or k.revoked or not hmac.compare_digest(k.secret_hash, _sha256(parts[1])):
                    raise ServiceError(401, "unknown or revoked API key")
                return Principal(kind="apikey", role="dispatcher", name=f"{k.key_id}:{k.name}",
                                 clinic_id=k.clinic_id, scopes=tuple(k.scopes or ()))
        with self.sessions() as s:
            t = s.scalar(select(Token).where(Token.token_hash == _sha256(credential)))
            if t is None:
                raise ServiceError(401, "invalid token (log in again)")
            now = utcnow()
            if t.expires_at <= now:
                raise ServiceError(401, "token expired (log in again)")
            idle = self.settings.token_idle_s
            last = t.last_used_at or t.created_at
            # Core statements, not the loaded row: a log-out (or another request's idle delete) in
            # between made the ORM's row-count check fail, a 500 for this request
            if idle > 0 and last is not None and (now - last).total_seconds() > idle:
                s.execute(delete(Token).where(Token.id == t.id))
                s.commit()
                span = f"{idle / 60:.0f} minutes" if idle >= 60 else f"{idle:.0f} s"
                raise ServiceError(401, f"signed out after {span} without use (log in again)")
            # the time of use is kept to a minute (not a write for every request), finer for a short timeout
            refresh_s = min(60.0, idle / 2) if idle > 0 else 60.0
            if t.last_used_at is None or (now - t.last_used_at).total_seconds() >= refresh_s:
                s.execute(update(Token).where(Token.id == t.id).values(last_used_at=now))
                s.commit()
            u = s.get(User, t.user_id)
            if u is None or not u.active:
                raise ServiceError(401, "account disabled")
            return Principal(kind="user", role=u.role, name=u.username, user_id=u.id, clinic_id=u.clinic_id,
                             patient_id=u.patient_id)

    # -- visibility
    def visible_patients_query(self, who: Principal) -> Select[Patient]:
        q = select(Patient)
        if who.role == "admin":
            return q
        if who.role == "clinician":
            assigned = select(Assignment.patient_id).where(Assignment.user_id == who.user_id)
            return q.where((Patient.clinic_id == who.clinic_id) | Patient.id.in_(assigned))
        if who.role == "patient":
            return q.where(Patient.id == (who.patient_id if who.patient_id is not None else -1))
        raise ServiceError(403, f"role {who.role} may not read patient records")

    def get_patient(self, s: Session, who: Principal, patient_id: int) -> Patient:
        p = s.scalar(self.visible_patients_query(who).where(Patient.id == patient_id))
        if p is None:
            # The same answer whether the record exists or not: ids of other clinics are not revealed.
            raise ServiceError(404, f"patient {patient_id} not found")
        return p

    def get_visit(self, s: Session, who: Principal, visit_id: int) -> Visit:
        v = s.get(Visit, visit_id)
        if who.role not in ("admin", "clinician", "patient"):
            raise ServiceError(403, f"role {who.role} may not read visits")
        if v is None or s.scalar(self.visible_patients_query(who).where(Patient.id == v.patient_id)) is None:
            raise ServiceError(404, f"visit {visit_id} not found")
        return v

    def personal(self, p: Patient) -> dict[str, Any]:
        """The record's personal fields; ServiceError(500) naming the record when they are bound to
        another record or do not authenticate (both: the database was changed outside the server)."""
        # A version the keyring holds opens the record without looking at the key file (a stat,
        # 8 us, per record of a patient list); a new one (a rotation meanwhile) reloads it.
        ring = self.keyring if p.key_version in self.keyring.keys else self.current_keyring()
        context = self._patient_context(p)
        try:
            return crypto.open_record(ring, crypto.Envelope(p.personal, p.wrapped_key, p.key_version), context)
        except crypto.CryptoError as exc:
            # the crypto message names the record's binding (pseudonymous id): logged, not answered
            log.error("patient %s: its personal fields cannot be opened: %s", p.id, exc)
            raise IntegrityFailure(p.id) from None

    def personal_or_none(self, s: Session, who: Principal | None, p: Patient, client: str = "") -> dict[str, Any] | None:
        """:meth:`personal`, or None (recorded in the audit log, in ``s``) when they cannot be shown: a
        list shows such a patient without personal fields rather than failing whole."""
        try:
            return self.personal(p)
        except IntegrityFailure as exc:
            self.audit(s, who, "patient.integrity", patient_id=p.id, detail=exc.message, client=client)
            return None

    def set_personal(self, p: Patient, fields: dict[str, Any]) -> None:
        """Seal ``fields`` into ``p``, bound to its row (``p`` must have its id: flushed)."""
        if p.id is None:
            raise ValueError("set_personal: flush the new patient row first (its id is in the binding)")
        bound = record_binding(p.id, p.clinic_id, p.code, p.pseudo_id)
        env = crypto.seal_record(self.current_keyring(), fields, bound)
        p.personal, p.wrapped_key, p.key_version, p.personal_bound = (env.ciphertext, env.wrapped_key,
                                                                      env.key_version, bound)

    # -- uploads
    def open_personal(self, patient: dict[str, Any], clinic_id: int | None = None) -> dict[str, str] | None:
        """The upload's personal fields (``patient``: its metadata.patient), a sealed box opened; one
        bound to a clinic must be bound to ``clinic_id`` (the uploading API key's), when given."""
        sealed, plain = patient.get("sealed"), patient.get("personal")
        if sealed is not None and plain is not None:
            raise bad("patient: give either 'sealed' or 'personal', not both")
        if sealed is not None:
            try:
                kid = sealed.get("kid") if isinstance(sealed, dict) else None
                fields = crypto.open_sealed(self._transport_priv(kid if isinstance(kid, str) else None), sealed,
                                            code=str(patient.get("code")), clinic=clinic_id)
            except UnknownTransportKey as exc:
                raise ServiceError(400, f"patient.sealed: {exc}", code=TRANSPORT_KEY_REPLACED) from None
            except crypto.CryptoError as exc:
                raise bad(f"patient.sealed: {exc}") from None
        elif plain is not None:
            fields = plain
        else:
            return None
        return check_personal(fields)

    def upload_visit(self, who: Principal, meta: dict[str, Any], files: list[tuple[str, str, bytes]],
                     idempotency_key: str | None = None, client: str = "") -> tuple[dict[str, Any], bool]:
        """Store a visit; returns (summary, created). The same report twice is stored once."""
        if who.role != "dispatcher" or "upload" not in who.scopes or who.clinic_id is None:
            raise ServiceError(403, "only a dispatcher API key with the 'upload' scope may upload visits")
        upload = parse_upload(meta)
        key = idempotency_key or upload["idempotency_key"]
        if key is not None and (not isinstance(key, str) or not 1 <= len(key) <= 100):
            raise bad("idempotency key must be a string of 1..100 characters")
        personal = self.open_personal(upload["patient"], who.clinic_id)
        code = upload["patient"]["code"]
        report = upload["report"]
        content_hash = hashlib.sha256(json.dumps(report, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
        arts = check_files(files, self.settings.max_artifact_bytes)
        for attempt in range(3):
            try:
                return self._store_visit(who, upload, personal, code, content_hash, key, arts, client)
            except IntegrityError:
                # A concurrent identical upload won the race; the retry finds its rows.
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _store_visit(self, who: Principal, upload: dict[str, Any], personal: dict[str, str] | None, code: str,
                     content_hash: str, key: str | None, arts: list[tuple[str, str, bytes]],
                     client: str) -> tuple[dict[str, Any], bool]:
        with self.sessions() as s:
            p = s.scalar(select(Patient).where(Patient.clinic_id == who.clinic_id, Patient.code == code))
            if p is None:
                # the row's id is part of what its personal fields are bound to: flushed first
                p = Patient(clinic_id=who.clinic_id, code=code, pseudo_id=secrets.token_hex(8), personal=b"",
                            wrapped_key=b"", key_version=0)
                s.add(p)
                s.flush()
                self.set_personal(p, personal or {})
                self.audit(s, who, "patient.create", patient_id=p.id, client=client)
            elif personal is not None:
                # The upload's fields replace those it gives; the others stay (a manifest without
                # a notes or mrn column, or with an empty cell, must not erase what a clinician
                # entered: the record was replaced whole before).
                try:
                    current = self.personal(p)
                except IntegrityFailure:
                    # not transient (a 500 was retried by the dispatcher on every run): refused for good,
                    # naming the patient id (never the pseudonymous one), audited in its own session
                    # (this one is rolled back)
                    message = (f"patient {p.id}: the stored personal fields do not authenticate (integrity check "
                               "failed), so this upload's cannot be merged into them; an admin must restore the "
                               "patient's record (from a backup) before it is uploaded again")
                    with self.sessions() as audit_s:
                        self.audit(audit_s, who, "patient.integrity", patient_id=p.id, detail=message, client=client)
                        audit_s.commit()
                    raise ServiceError(409, message, code=PATIENT_INTEGRITY) from None
                changed = sorted(k for k, v in personal.items() if current.get(k) != v)
                if changed:
                    self.set_personal(p, {**current, **personal})
                    self.audit(s, who, "patient.update", patient_id=p.id,
                               detail="personal fields: " + ",".join(changed), client=client)
            v = None
            if key is not None:
                v = s.scalar(select(Visit).join(Patient).where(Visit.idempotency_key == key,
                                                               Patient.clinic_id == who.clinic_id))
                if v is not None and v.patient_id != p.id:
                    # The key's visit is another patient's: this upload's files went into it (and
                    # were shown to that patient's account) while the answer named this patient.
                    raise ServiceError(422, f"idempotency key {key!r} was used for an upload of another patient; "
                                            "give every upload its own key")
            if v is None:
                v = s.scalar(select(Visit).where(Visit.patient_id == p.id, Visit.content_hash == content_hash))
            created = v is None
            if v is None:
                report = upload["report"]
                cycle = upload["cycle_knee"] or metrics.cycle_knee_from_report(report)
                vis = upload["visit"]
                manifest = report.get("manifest") or {}
                v = Visit(patient_id=p.id, content_hash=content_hash, idempotency_key=key,
                          trial=str(report.get("trial", ""))[:200],
                          label=str(vis.get("label") or manifest.get("visit") or "")[:100],
                          condition=str(vis.get("condition") or manifest.get("condition") or "")[:100],
                          visit_date=str(vis.get("date") or manifest.get("visit_date") or utcnow().date().isoformat()),
                          report=report, cycle_knee=cycle, spec=upload["spec"], provenance=upload["provenance"],
                          **metrics.visit_measures(report, cycle))
                s.add(v)
                s.flush()
            have = {a.name: a for a in s.scalars(select(ArtifactFile).where(ArtifactFile.visit_id == v.id))}
            added, kept = 0, []
            for name, media, data in arts:
                digest = hashlib.sha256(data).hexdigest()
                old = have.get(name)
                if old is not None:
                    if old.sha256 != digest:
                        # The same report re-rendered (e.g. a new time stamp in report.html): the
                        # visit's first copy stays; the answer names the files that were not replaced.
                        kept.append(name)
                    continue
                s.add(ArtifactFile(visit_id=v.id, name=name, media_type=media, size=len(data), sha256=digest,
                                   data=data))
                added += 1
            self.audit(s, who, "visit.upload" if created else "visit.upload-duplicate", patient_id=p.id,
                       visit_id=v.id, detail=f"artifacts added: {added}, kept: {len(kept)}", client=client)
            s.commit()
            return {"visit_id": v.id, "patient_id": p.id, "created": created, "artifacts_added": added,
                    "artifacts_kept": kept, "content_hash": content_hash}, created

    # -- research
    def _research_rows(self, s: Any) -> tuple[list[Any], dict[str, Any]]:
        """The visit rows research may see, and what was suppressed (for both research outputs).

        Columns: pseudonymous id, visit date, condition, visit label, speed, step-length SI, peak swing
        knee L / R. Condition and visit label are the quasi-identifiers (a rare condition, or a label given
        to one visit, can name its patient to someone who knows who was seen there). Two rules, k =
        ``settings.research_min_group``: the rows of a (condition, visit) group of fewer than k distinct
        patients are suppressed; then, since a patient's rows are linked by the pseudonymous id, a patient
        whose remaining set of (condition, visit) pairs fewer than k patients share is suppressed whole (two
        groups of 5 with one patient in both single that patient out). Every patient kept thus shares their
        whole profile with at least k - 1 others, and every group kept has at least k patients. Both outputs
        are computed from these rows only: an aggregate over more rows than the export gives would tell a
        suppressed patient's values by subtraction (the second review)."""
        k = self.settings.research_min_group
        rows = s.execute(select(Patient.pseudo_id, Visit.visit_date, Visit.condition, Visit.label,
                                Visit.speed_m_per_s, Visit.step_length_si_pct, Visit.peak_swing_knee_L_deg,
                                Visit.peak_swing_knee_R_deg).join(Patient).order_by(Patient.pseudo_id,
                                                                                     Visit.visit_date)).all()
        patients: dict[tuple[str, str], set[str]] = {}
        for r in rows:
            patients.setdefault((r[2], r[3]), set()).add(r[0])
        small = {g for g, ps in patients.items() if len(ps) < k}
        profile: dict[str, frozenset[tuple[str, str]]] = {}
        for r in rows:
            if (r[2], r[3]) not in small:
                profile[r[0]] = profile.get(r[0], frozenset()) | {(r[2], r[3])}
        sharing: dict[frozenset[tuple[str, str]], int] = {}
        for prof in profile.values():
            sharing[prof] = sharing.get(prof, 0) + 1
        rare = {pid for pid, prof in profile.items() if sharing[prof] < k}
        kept = [r for r in rows if (r[2], r[3]) not in small and r[0] not in rare]
        left_out = set(patients) - {(r[2], r[3]) for r in kept}
        return kept, {"k": k, "quasi_identifiers": ["condition", "visit"], "groups": len(patients),
                      "small_groups": sorted(small),
                      "suppressed_groups": len(small), "suppressed_patients": len(rare),
                      "suppressed_rows": len(rows) - len(kept), "left_out_groups": sorted(left_out),
                      "rule": f"the rows of a (condition, visit) group of fewer than {k} patients are left out, "
                              f"then the patients whose set of (condition, visit) pairs fewer than {k} patients "
                              "share"}

    def cohort_aggregates(self, who: Principal) -> list[dict[str, Any]]:
        """Mean/SD/n of the visit measures by condition and visit label, over the rows
        :meth:`_research_rows` keeps; a group it leaves out is named, without its counts."""
        require_research(who)
        import numpy as np

        with self.sessions() as s:
            kept, info = self._research_rows(s)
            self.audit(s, who, "research.cohort", detail=f"{len(kept)} visits, {info['suppressed_rows']} suppressed")
            s.commit()
        groups: dict[tuple[str, str], list[Any]] = {}
        for r in kept:
            groups.setdefault((r[2], r[3]), []).append(r)
        k = info["k"]
        small = set(info["small_groups"])
        out: list[dict[str, Any]] = [
            # without its counts: "1 patient with condition X at visit Y" is what suppression hides
            {"condition": cond, "visit": label,
             "suppressed": f"fewer than {k} patients" if (cond, label) in small
             else f"its patients' sets of visits are shared by fewer than {k} patients"}
            for cond, label in info["left_out_groups"]]
        names = ("speed_m_per_s", "step_length_si_pct", "peak_swing_knee_L_deg", "peak_swing_knee_R_deg")
        for (cond, label), rs in groups.items():
            item: dict[str, Any] = {"condition": cond, "visit": label, "patients": len({r[0] for r in rs}),
                                    "visits": len(rs)}
            for i, name in enumerate(names, start=4):
                vals = np.array([r[i] for r in rs if r[i] is not None], float)
                item[name] = {"mean": float(vals.mean()) if vals.size else None,
                              "sd": float(vals.std(ddof=1)) if vals.size > 1 else None, "n": int(vals.size)}
            out.append(item)
        return sorted(out, key=lambda g: (g["condition"], g["visit"]))

    def research_export(self, who: Principal) -> dict[str, Any]:
        """One row per visit with the patient's pseudonymous id, days since their first exported visit
        and measures, under ``rows`` (the rows :meth:`_research_rows` keeps); and under ``suppression``
        what was left out. Days count from the patient's first exported visit (a day 55 counted from a
        suppressed visit told of that visit). Exact day offsets are not generalised: the export is
        pseudonymous, not anonymous."""
        require_research(who)
        with self.sessions() as s:
            kept, info = self._research_rows(s)
            # Pseudonymous rows are personal data still (GDPR recital 26): their reads are recorded.
            self.audit(s, who, "research.export", detail=f"{len(kept)} visits, {info['suppressed_rows']} suppressed "
                                                         f"({info['suppressed_groups']} groups and "
                                                         f"{info['suppressed_patients']} patient profiles of fewer "
                                                         f"than {info['k']} patients)")
            s.commit()
        first: dict[str, dt.date] = {}
        out = []
        for r in kept:
            d = _parse_date(r[1])
            if d is not None:
                first.setdefault(r[0], d)
            out.append({"pseudo_id": r[0], "day": (d - first[r[0]]).days if d is not None else None,
                        "condition": r[2], "visit": r[3], "speed_m_per_s": r[4], "step_length_si_pct": r[5],
                        "peak_swing_knee_L_deg": r[6], "peak_swing_knee_R_deg": r[7]})
        return {"rows": out, "suppression": {key: v for key, v in info.items()
                                             if key not in ("left_out_groups", "small_groups")}}

    def counts(self) -> dict[str, int]:
        with self.sessions() as s:
            return {"patients": s.scalar(select(func.count(Patient.id))) or 0,
                    "visits": s.scalar(select(func.count(Visit.id))) or 0}


def require_research(who: Principal) -> None:
    if who.role not in ("researcher", "admin"):
        raise ServiceError(403, f"role {who.role} may not use research endpoints")


def _iso_date_text(text: Any) -> bool:
    """Whether ``text`` is an ISO date (YYYY-MM-DD) or date and time, of at most 32 characters."""
    if not isinstance(text, str) or len(text) > 32 or not _DATE_RE.match(text[:10]):
        return False
    try:
        dt.datetime.fromisoformat(text)  # a date alone too (midnight); refuses 2026-02-30
    except ValueError:
        return False
    return True


def _parse_date(text: str) -> dt.date | None:
    try:
        return dt.date.fromisoformat(text[:10])
    except (ValueError, TypeError):
        return None


def check_personal(fields: Any) -> dict[str, str]:
    if not isinstance(fields, dict):
        raise bad("patient personal fields must be an object")
    unknown = set(fields) - set(PERSONAL_FIELDS)
    if unknown:
        raise bad(f"patient personal fields: unknown {sorted(unknown)} (allowed: {', '.join(PERSONAL_FIELDS)})")
    out: dict[str, str] = {}
    for k, v in fields.items():
        if v is None:
            continue
        if not isinstance(v, str) or len(v) > _PERSONAL_LIMITS[k]:
            raise bad(f"patient.{k} must be a string of at most {_PERSONAL_LIMITS[k]} characters")
        if k == "date_of_birth" and v and (not _DATE_RE.match(v) or _parse_date(v) is None):
            # Not echoed: the answer goes to the dispatcher's outbox, status file and run report.
            raise bad(f"patient.date_of_birth must be an ISO date YYYY-MM-DD, got {len(v)} characters "
                      "of another form (the value is personal data and not repeated here)")
        out[k] = v
    return out


def parse_upload(meta: Any) -> dict[str, Any]:
    """Validate an upload's metadata document; raise ServiceError(400/422) naming the field."""
    if not isinstance(meta, dict):
        raise bad("metadata must be a JSON object")
    allowed = {"schema", "idempotency_key", "patient", "visit", "report", "cycle_knee", "spec", "provenance",
               "artifacts"}
    unknown = set(meta) - allowed
    if unknown:
        raise bad(f"metadata: unknown keys {sorted(unknown)}")
    patient = meta.get("patient")
    if not isinstance(patient, dict) or not isinstance(patient.get("code"), str) or not patient["code"].strip():
        raise bad("metadata.patient.code (the clinic's subject code) is required")
    if len(patient["code"]) > 100 or set(patient) - {"code", "sealed", "personal"}:
        raise bad("metadata.patient: 'code' (<= 100 characters) plus 'sealed' or 'personal' only")
    if "report" not in meta:
        raise bad("metadata.report (the gait report) is required")
    try:
        report = GaitReport.model_validate(meta["report"]).model_dump(mode="json")
    except ValueError as exc:
        errs: list[dict[str, Any]] = getattr(exc, "errors", lambda: [])()
        where = "; ".join(f"{'.'.join(str(x) for x in e.get('loc', ()))}: {e.get('msg')}" for e in errs[:5])
        raise ServiceError(422, f"metadata.report does not match the gait report schema: {where or exc}") from None
    visit = meta.get("visit") or {}
    if not isinstance(visit, dict) or set(visit) - {"label", "date", "condition"}:
        raise bad("metadata.visit must be an object with label, date, condition")
    for k, v in visit.items():
        if v is not None and (not isinstance(v, str) or len(v) > 100):
            raise bad(f"metadata.visit.{k} must be a string of at most 100 characters")
    # The visit's date, else the manifest's (used when the upload gives none): a date the column
    # (32 characters) holds and every reader (progress order, research days) understands. Text
    # after a date was taken as it was, and the manifest's was not checked at all (on
    # PostgreSQL a longer one failed the insert: 500, which the dispatcher retries for ever).
    manifest_date = (report.get("manifest") or {}).get("visit_date")
    for where, value in (("metadata.visit.date", visit.get("date")),
                         ("metadata.report.manifest.visit_date", None if visit.get("date") else manifest_date)):
        if value and not _iso_date_text(value):
            raise bad(f"{where} must be an ISO date YYYY-MM-DD (or date and time, at most 32 characters), "
                      f"got {str(value)[:40]!r}")
    try:
        cycle = metrics.validate_cycle(meta.get("cycle_knee"))
    except ValueError as exc:
        raise bad(f"metadata.{exc}") from None
    spec = meta.get("spec", "")
    if spec is None:
        spec = ""
    if not isinstance(spec, str) or len(spec) > 200_000:
        raise bad("metadata.spec must be the pipeline spec text (at most 200000 characters)")
    prov = meta.get("provenance") or {}
    if not isinstance(prov, dict):
        raise bad("metadata.provenance must be an object")
    key = meta.get("idempotency_key")
    return {"patient": patient, "report": report, "visit": {k: v for k, v in visit.items() if v},
            "cycle_knee": cycle, "spec": spec, "provenance": prov, "idempotency_key": key}


_ART_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")


def check_files(files: list[tuple[str, str, bytes]], limit: int) -> list[tuple[str, str, bytes]]:
    """The uploaded artifacts checked (names, sizes) with their media types by suffix
    (:func:`kinegait.server.media.artifact_media_type`; the client's claim is not used)."""
    from kinegait.server.media import artifact_media_type

    out, seen = [], set()
    for name, _media, data in files:
        base = Path(name or "").name
        if not _ART_RE.match(base):
            raise bad(f"artifact file name {name!r}: use letters, digits, '.', '_' or '-' (no folders)")
        if base in seen:
            raise bad(f"artifact {base!r} given twice")
        if len(data) > limit:
            raise ServiceError(413, f"artifact {base!r} has {len(data)} bytes; the limit is {limit}")
        seen.add(base)
        out.append((base, artifact_media_type(base), data))
    return out
