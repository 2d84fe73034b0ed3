"""A durable outbox (transactional-outbox pattern) for uploads to the tele-rehabilitation server.

A small SQLite file next to the results holds one row per upload, keyed by its idempotency key,
with the artifact bytes copied in (so later edits or deletions of the report folder cannot lose
them). Delivery is at-least-once with retries and exponential backoff with jitter
(delay_k = min(cap, base * 2^(k-1)) * U(0.5, 1)); the server's idempotency makes it exactly-once
in effect. A lease stops two workers from sending the same row at the same time.

Row states: ``pending`` (to be sent), ``sent`` (server confirmed; personal data and files wiped),
``rejected`` (the server refused the content with a 4xx: not retried, needs a person). A send that
is refused for a reason every retry would meet too (the server refused the credentials) stays
``pending`` (nothing is lost) but is not retried: ``deliver`` and ``flush`` stop at it. A row
held for a reason of its own (``SendResult.row_hold``: its box is for a transport key the server
replaced and it has no copy at rest) stays ``pending`` too, and ``flush`` goes on with the rows
behind it (it stopped there: every later row stayed queued).

Personal fields are never written in clear: a row holds them sealed for the server (when its
transport key was known at the time) or sealed at rest with this machine's outbox key
(AES-256-GCM, the row's key as associated data; :class:`AtRestKey`), which a delivery opens to
seal them for the server. A row sealed for the server keeps a copy sealed at rest
(``personal_rest``) until it is sent: the server refuses a box sealed for a transport key it
replaced once the grace is over, and the copy is sealed again for its new key (before, only the
server's box was kept, and such a row was rejected with its personal fields lost). The outbox key lives outside the results folder (``$KINEGAIT_OUTBOX_KEY_FILE``,
else ``$XDG_CONFIG_HOME/kinegait/outbox.key`` or ``~/.config/kinegait/outbox.key``, 0600), so a
copy of the results does not carry it. Rows of an outbox written before held them in clear: they
are sealed at rest when the outbox is opened.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS items (
    key TEXT PRIMARY KEY,
    trial TEXT NOT NULL,
    server_url TEXT NOT NULL DEFAULT '',
    created_at REAL NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending',
    attempts INTEGER NOT NULL DEFAULT 0,
    next_attempt_at REAL NOT NULL DEFAULT 0,
    lease_until REAL NOT NULL DEFAULT 0,
    last_error TEXT NOT NULL DEFAULT '',
    metadata TEXT NOT NULL,
    personal TEXT,
    personal_sealed INTEGER NOT NULL DEFAULT 0,
    sent_at REAL,
    response TEXT,
    personal_rest TEXT
);
CREATE TABLE IF NOT EXISTS files (
    key TEXT NOT NULL REFERENCES items(key),
    name TEXT NOT NULL,
    media_type TEXT NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (key, name)
);
"""


KEY_FILE_ENV = "KINEGAIT_OUTBOX_KEY_FILE"
AT_REST_ALG = "A256GCM-outbox-at-rest"
#: ``items.personal_sealed``: 0 in clear (an outbox written before the fields were sealed at rest),
#: 1 sealed for the server, 2 sealed at rest with the outbox key
CLEAR, FOR_SERVER, AT_REST = 0, 1, 2


class OutboxKeyError(RuntimeError):
    """The outbox key that sealed a row's personal fields at rest is missing or another one."""


def default_key_file() -> Path:
    """Where this machine's outbox key is: ``$KINEGAIT_OUTBOX_KEY_FILE``, else the user's config folder."""
    env = os.environ.get(KEY_FILE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "kinegait" / "outbox.key"


class AtRestKey:
    """The 256-bit key that seals queued personal fields at rest (created 0600 on first use)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._key: bytes | None = None

    def _read(self) -> bytes | None:
        try:
            text = self.path.read_text().strip()
        except FileNotFoundError:
            return None
        try:
            key = base64.b64decode(text, validate=True)
        except ValueError:
            key = b""
        if len(key) != 32:
            raise OutboxKeyError(f"{self.path}: not an outbox key (expected one base64 line of 32 bytes)")
        return key

    def key(self, create: bool) -> bytes:
        if self._key is None:
            key = self._read()
            if key is None and create:
                key = self._create()
            if key is None:
                raise OutboxKeyError(f"{self.path}: outbox key not found (it sealed the queued personal fields "
                                     f"on the machine and account that ran the dispatch: flush there, or set "
                                     f"${KEY_FILE_ENV} to that key file)")
            self._key = key
        return self._key

    def _create(self) -> bytes:
        import tempfile

        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=self.path.name + ".", suffix=".tmp")  # 0600
        try:
            with os.fdopen(fd, "w") as f:
                f.write(base64.b64encode(os.urandom(32)).decode() + "\n")
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, self.path)  # never replaces a key another process made meanwhile
            except FileExistsError:
                pass
        finally:
            Path(tmp).unlink(missing_ok=True)
        key = self._read()
        assert key is not None
        return key

    def kid(self, key: bytes) -> str:
        return hashlib.sha256(key).hexdigest()[:16]

    def seal(self, row_key: str, fields: dict[str, Any]) -> dict[str, str]:
        from cryptography.hazmat.primitives.ciphers.aead import AESGCM

        key = self.key(create=True)
        nonce = os.urandom(12)
        ct = AESGCM(key).encrypt(nonce, json.dumps(fields, sort_keys=True).encode(), _aad(row_key))
        return {"alg": AT_REST_ALG, "kid": self.kid(key), "ct": base64.b64encode(nonce + ct).decode()}

    def open(self, row_key: str, box: dict[str, Any]) -> dict[str, Any]:
        from cryptography.exceptions import InvalidTag
        from cryptography.hazmat.primitives.ciphers.aead import AESGCM

        key = self.key(create=False)
        if box.get("kid") != self.kid(key):
            raise OutboxKeyError(f"outbox row {row_key}: its personal fields were sealed with outbox key "
                                 f"{box.get('kid')}, {self.path} is key {self.kid(key)} (set ${KEY_FILE_ENV} "
                                 "to the key file of the machine and account that ran the dispatch)")
        blob = base64.b64decode(str(box.get("ct", "")))
        try:
            return dict(json.loads(AESGCM(key).decrypt(blob[:12], blob[12:], _aad(row_key))))
        except InvalidTag:
            raise OutboxKeyError(f"outbox row {row_key}: its sealed personal fields do not authenticate "
                                 "(copied from another row, or altered)") from None


def _aad(row_key: str) -> bytes:
    return b"kinegait-outbox-personal|" + row_key.encode()


@dataclass(frozen=True)
class Item:
    key: str
    trial: str
    server_url: str
    state: str
    attempts: int
    next_attempt_at: float
    last_error: str
    metadata: dict[str, Any]
    #: as stored: sealed for the server (``personal_sealed``) or at rest (``personal_at_rest``:
    #: :meth:`Outbox.personal_fields` opens it)
    personal: dict[str, Any] | None
    personal_sealed: bool
    response: dict[str, Any] | None
    personal_at_rest: bool = False
    #: beside fields sealed for the server, the copy sealed at rest (:meth:`Outbox.rest_fields` opens it)
    personal_rest: dict[str, Any] | None = None


@dataclass(frozen=True)
class SendResult:
    """Outcome of one delivery attempt: ``ok``; or ``error`` and whether to retry: ``permanent``
    (the content is refused: the row is rejected) or ``hold`` (e.g. the API key is refused: the row
    stays queued, but retrying with the same settings cannot help, so this delivery stops).
    ``row_hold`` with ``hold``: only this row is held (e.g. its box is for a replaced key and it has
    no copy at rest); the other rows are not affected, so :meth:`Outbox.flush` goes on with them."""

    ok: bool
    response: dict[str, Any] | None = None
    error: str = ""
    permanent: bool = False
    hold: bool = False
    row_hold: bool = False


def backoff_delay_s(attempt: int, base_s: float, cap_s: float, rng: random.Random | None = None) -> float:
    """Exponential backoff with jitter before retry number ``attempt`` (1-based), s."""
    r = (rng or random).uniform(0.5, 1.0)
    return min(cap_s, base_s * 2 ** max(0, attempt - 1)) * r


class Outbox:
    """The queue file. Every method opens its own short transaction (safe across processes)."""

    def __init__(self, path: Path, key_file: Path | None = None) -> None:
        self.path = Path(path)
        self.at_rest = AtRestKey(key_file or default_key_file())
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():
            # Owner-only: the rows name trials and hold the reports and files to upload.
            os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o600))
        with self._db() as db:
            db.executescript(SCHEMA)
            if "personal_rest" not in {r[1] for r in db.execute("PRAGMA table_info(items)")}:
                try:
                    db.execute("ALTER TABLE items ADD COLUMN personal_rest TEXT")  # an outbox of before
                except sqlite3.OperationalError as exc:
                    # another process opening the same old outbox added it between the check and here
                    if "duplicate column name" not in str(exc):
                        raise
            clear = db.execute("SELECT key, personal FROM items WHERE personal IS NOT NULL AND personal_sealed = ?",
                               (CLEAR,)).fetchall()
        for key, personal in clear:  # an outbox of a version that kept them in clear
            self.set_personal(key, json.loads(personal), sealed=False)

    @contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
        try:
            # A rollback journal (not WAL) plus secure_delete: once a row is sent, the personal fields and
            # file copies wiped from it do not linger in free pages or old WAL frames.
            db.execute("PRAGMA journal_mode=DELETE")
            db.execute("PRAGMA secure_delete=ON")
            db.execute("PRAGMA busy_timeout=30000")
            yield db
        finally:
            db.close()

    def enqueue(self, key: str, trial: str, server_url: str, metadata: dict[str, Any],
                personal: dict[str, Any] | None, personal_sealed: bool,
                files: list[tuple[str, str, bytes]], clear_fields: dict[str, Any] | None = None) -> bool:
        """Add an upload; returns False when the key is already queued or sent (nothing changes).
        ``clear_fields``: with ``personal`` sealed for the server, the fields themselves, kept sealed
        at rest until the row is sent (sealed again when the server replaced its transport key)."""
        with self._db() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                if db.execute("SELECT 1 FROM items WHERE key = ?", (key,)).fetchone():
                    db.execute("ROLLBACK")
                    return False
                stored, state = self._stored(key, personal, personal_sealed)
                rest = (json.dumps(self.at_rest.seal(key, clear_fields))
                        if clear_fields is not None and state == FOR_SERVER else None)
                db.execute("INSERT INTO items (key, trial, server_url, created_at, metadata, personal, "
                           "personal_sealed, personal_rest) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                           (key, trial, server_url, time.time(), json.dumps(metadata), stored, state, rest))
                db.executemany("INSERT INTO files (key, name, media_type, data) VALUES (?, ?, ?, ?)",
                               [(key, n, m, d) for n, m, d in files])
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
        return True

    def _stored(self, key: str, personal: dict[str, Any] | None, sealed: bool) -> tuple[str | None, int]:
        """(the personal column's text, its personal_sealed state): fields not sealed for the server are sealed at rest."""
        if personal is None:
            return None, CLEAR
        if sealed:
            return json.dumps(personal), FOR_SERVER
        return json.dumps(self.at_rest.seal(key, personal)), AT_REST

    def personal_fields(self, item: Item) -> dict[str, Any] | None:
        """The personal fields of ``item`` in clear (in memory only), None when it has none or they are sealed
        for the server; raises :class:`OutboxKeyError` when the outbox key cannot open them."""
        if item.personal is None or item.personal_sealed:
            return None
        return self.at_rest.open(item.key, item.personal) if item.personal_at_rest else item.personal

    def rest_fields(self, item: Item) -> dict[str, Any] | None:
        """The personal fields of ``item`` in clear (in memory only) from the copy sealed at rest (the
        row's fields sealed at rest, or the copy kept beside the server's box); None when it has none
        (no personal fields, or a row queued sealed for the server by a dispatcher before the copy);
        raises :class:`OutboxKeyError` when the outbox key cannot open them."""
        if item.personal is not None and not item.personal_sealed:
            return self.personal_fields(item)
        return None if item.personal_rest is None else self.at_rest.open(item.key, item.personal_rest)

    def _row(self, r: tuple[Any, ...]) -> Item:
        return Item(key=r[0], trial=r[1], server_url=r[2], state=r[3], attempts=r[4], next_attempt_at=r[5],
                    last_error=r[6], metadata=json.loads(r[7]), personal=None if r[8] is None else json.loads(r[8]),
                    personal_sealed=r[9] == FOR_SERVER, response=None if r[10] is None else json.loads(r[10]),
                    personal_at_rest=r[9] == AT_REST, personal_rest=None if r[11] is None else json.loads(r[11]))

    _COLS = ("key, trial, server_url, state, attempts, next_attempt_at, last_error, metadata, personal, "
             "personal_sealed, response, personal_rest")

    def get(self, key: str) -> Item | None:
        with self._db() as db:
            r = db.execute(f"SELECT {self._COLS} FROM items WHERE key = ?", (key,)).fetchone()
        return self._row(r) if r else None

    def files(self, key: str) -> list[tuple[str, str, bytes]]:
        with self._db() as db:
            return [(n, m, bytes(d)) for n, m, d in db.execute(
                "SELECT name, media_type, data FROM files WHERE key = ? ORDER BY name", (key,))]

    def items(self, state: str | None = None) -> list[Item]:
        q = (f"SELECT {self._COLS} FROM items" + (" WHERE state = ?" if state else "")
             + " ORDER BY next_attempt_at, created_at, key")
        with self._db() as db:
            return [self._row(r) for r in db.execute(q, (state,) if state else ())]

    def counts(self) -> dict[str, int]:
        with self._db() as db:
            got = dict(db.execute("SELECT state, COUNT(*) FROM items GROUP BY state").fetchall())
        return {s: int(got.get(s, 0)) for s in ("pending", "sent", "rejected")}

    def claim(self, key: str, lease_s: float = 120.0) -> bool:
        """Take the lease of a pending row (False when sent, rejected or leased by someone else)."""
        now = time.time()
        with self._db() as db:
            cur = db.execute("UPDATE items SET lease_until = ? WHERE key = ? AND state = 'pending' AND "
                             "lease_until < ?", (now + lease_s, key, now))
            return cur.rowcount == 1

    def mark_sent(self, key: str, response: dict[str, Any]) -> None:
        with self._db() as db:
            db.execute("BEGIN IMMEDIATE")
            # Personal data and file copies are no longer needed once the server holds them.
            db.execute("UPDATE items SET state = 'sent', sent_at = ?, response = ?, personal = NULL, "
                       "personal_rest = NULL, lease_until = 0, last_error = '' WHERE key = ?",
                       (time.time(), json.dumps(response), key))
            db.execute("DELETE FROM files WHERE key = ?", (key,))
            db.execute("COMMIT")

    def mark_failed(self, key: str, error: str, next_attempt_at: float, permanent: bool = False) -> None:
        with self._db() as db:
            db.execute("UPDATE items SET attempts = attempts + 1, last_error = ?, next_attempt_at = ?, "
                       "lease_until = 0, state = ? WHERE key = ?",
                       (error[:2000], next_attempt_at, "rejected" if permanent else "pending", key))

    def set_personal(self, key: str, personal: dict[str, Any], sealed: bool) -> None:
        """Replace a row's personal fields: ``sealed`` for the server, else (clear fields) sealed at rest.
        Fields sealed at rest that are replaced by a box for the server are kept as the row's copy at
        rest (``personal_rest``) until it is sent."""
        stored, state = self._stored(key, personal, sealed)
        with self._db() as db:
            # the right-hand sides read the row as it was: its fields at rest become the copy
            db.execute("UPDATE items SET personal_rest = CASE WHEN personal_sealed = ? AND ? = ? THEN personal "
                       "WHEN ? = ? THEN NULL ELSE personal_rest END, personal = ?, personal_sealed = ? WHERE key = ?",
                       (AT_REST, state, FOR_SERVER, state, AT_REST, stored, state, key))

    def requeue_rejected(self) -> int:
        with self._db() as db:
            return db.execute("UPDATE items SET state = 'pending', next_attempt_at = 0 WHERE state = 'rejected'"
                              ).rowcount

    def deliver(self, key: str, send: Callable[[Item], SendResult], *, attempts: int, base_s: float, cap_s: float,
                deadline: float, sleep: Callable[[float], None] = time.sleep,
                rng: random.Random | None = None) -> Item:
        """Try to send one row up to ``attempts`` times (backoff between tries, never past ``deadline``);
        a ``permanent`` or ``hold`` result ends the tries at once."""
        return self._deliver(key, send, attempts=attempts, base_s=base_s, cap_s=cap_s, deadline=deadline,
                             sleep=sleep, rng=rng)[0]

    def _deliver(self, key: str, send: Callable[[Item], SendResult], *, attempts: int, base_s: float, cap_s: float,
                 deadline: float, sleep: Callable[[float], None] = time.sleep,
                 rng: random.Random | None = None) -> tuple[Item, SendResult | None]:
        """:meth:`deliver`, and the last attempt's result (None when none was made)."""
        res: SendResult | None = None
        for _ in range(max(1, attempts)):
            item = self.get(key)
            if item is None or item.state != "pending" or not self.claim(key):
                break
            try:
                res = send(item)
            except Exception as exc:  # a failed attempt is recorded and retried, never lost
                res = SendResult(ok=False, error=f"{type(exc).__name__}: {exc}")
            if res.ok:
                self.mark_sent(key, res.response or {})
                break
            held = res.hold or res.row_hold
            delay = 0.0 if held else backoff_delay_s(item.attempts + 1, base_s, cap_s, rng)
            self.mark_failed(key, res.error, time.time() + delay, permanent=res.permanent)
            if res.permanent or held or time.time() + delay > deadline:
                break
            sleep(delay)
        out = self.get(key)
        assert out is not None
        return out, res

    def flush(self, send: Callable[[Item], SendResult], *, attempts: int, base_s: float, cap_s: float,
              deadline: float, respect_schedule: bool = False, sleep: Callable[[float], None] = time.sleep
              ) -> dict[str, int]:
        """Deliver every pending row (each up to ``attempts`` tries); returns the counts afterwards."""
        now = time.time()
        for item in self.items("pending"):
            if time.time() > deadline:
                break
            if respect_schedule and item.next_attempt_at > now:
                continue
            got, res = self._deliver(item.key, send, attempts=attempts, base_s=base_s, cap_s=cap_s,
                                     deadline=deadline, sleep=sleep)
            if got.state == "pending" and res is not None and res.row_hold:
                continue  # held for a reason of its own (SendResult.row_hold): the rows behind it are tried
            if got.state == "pending":
                # Still failing after its retries (the server is unreachable or unwell) or held (its
                # credentials were refused; the next row would meet the same), so this pass stops
                # here; the row went to the back of the queue (its next_attempt_at moved on).
                break
        return self.counts()
