"""A durable outbox (transactional-outbox pattern) for uploads to the tele-rehabilitation server.

A small SQLite file next to the results holds one row per upload, keyed by its idempotency key,
with the artifact bytes copied in (so later edits or deletions of the report folder cannot lose
them). Delivery is at-least-once with retries and exponential backoff with jitter
(delay_k = min(cap, base * 2^(k-1)) * U(0.5, 1)); the server's idempotency makes it exactly-once
in effect. A lease stops two workers from sending the same row at the same time.

Row states: ``pending`` (to be sent), ``sent`` (server confirmed; personal data and files wiped),
``rejected`` (the server refused the content with a 4xx: not retried, needs a person). A send that
is refused for a reason every retry would meet too (the server refused the credentials) stays
``pending`` (nothing is lost) but is not retried: ``deliver`` and ``flush`` stop at it.
"""

from __future__ import annotations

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
    response TEXT
);
CREATE TABLE IF NOT EXISTS files (
    key TEXT NOT NULL REFERENCES items(key),
    name TEXT NOT NULL,
    media_type TEXT NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (key, name)
);
"""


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
    personal: dict[str, Any] | None
    personal_sealed: bool
    response: dict[str, Any] | None


@dataclass(frozen=True)
class SendResult:
    """Outcome of one delivery attempt: ``ok``; or ``error`` and whether to retry: ``permanent``
    (the content is refused: the row is rejected) or ``hold`` (e.g. the API key is refused: the row
    stays queued, but retrying with the same settings cannot help, so this delivery stops)."""

    ok: bool
    response: dict[str, Any] | None = None
    error: str = ""
    permanent: bool = False
    hold: bool = False


def backoff_delay_s(attempt: int, base_s: float, cap_s: float, rng: random.Random | None = None) -> float:
    """Exponential backoff with jitter before retry number ``attempt`` (1-based), s."""
    r = (rng or random).uniform(0.5, 1.0)
    return min(cap_s, base_s * 2 ** max(0, attempt - 1)) * r


class Outbox:
    """The queue file. Every method opens its own short transaction (safe across processes)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():
            # Owner-only: until the server's transport key is known, rows may hold personal fields.
            os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o600))
        with self._db() as db:
            db.executescript(SCHEMA)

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
                files: list[tuple[str, str, bytes]]) -> bool:
        """Add an upload; returns False when the key is already queued or sent (nothing changes)."""
        with self._db() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                if db.execute("SELECT 1 FROM items WHERE key = ?", (key,)).fetchone():
                    db.execute("ROLLBACK")
                    return False
                db.execute("INSERT INTO items (key, trial, server_url, created_at, metadata, personal, "
                           "personal_sealed) VALUES (?, ?, ?, ?, ?, ?, ?)",
                           (key, trial, server_url, time.time(), json.dumps(metadata),
                            None if personal is None else json.dumps(personal), int(personal_sealed)))
                db.executemany("INSERT INTO files (key, name, media_type, data) VALUES (?, ?, ?, ?)",
                               [(key, n, m, d) for n, m, d in files])
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
        return True

    def _row(self, r: tuple[Any, ...]) -> Item:
        return Item(key=r[0], trial=r[1], server_url=r[2], state=r[3], attempts=r[4], next_attempt_at=r[5],
                    last_error=r[6], metadata=json.loads(r[7]), personal=None if r[8] is None else json.loads(r[8]),
                    personal_sealed=bool(r[9]), response=None if r[10] is None else json.loads(r[10]))

    _COLS = ("key, trial, server_url, state, attempts, next_attempt_at, last_error, metadata, personal, "
             "personal_sealed, response")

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
                       "lease_until = 0, last_error = '' WHERE key = ?", (time.time(), json.dumps(response), key))
            db.execute("DELETE FROM files WHERE key = ?", (key,))
            db.execute("COMMIT")

    def mark_failed(self, key: str, error: str, next_attempt_at: float, permanent: bool = False) -> None:
        with self._db() as db:
            db.execute("UPDATE items SET attempts = attempts + 1, last_error = ?, next_attempt_at = ?, "
                       "lease_until = 0, state = ? WHERE key = ?",
                       (error[:2000], next_attempt_at, "rejected" if permanent else "pending", key))

    def set_personal(self, key: str, personal: dict[str, Any], sealed: bool) -> None:
        with self._db() as db:
            db.execute("UPDATE items SET personal = ?, personal_sealed = ? WHERE key = ?",
                       (json.dumps(personal), int(sealed), key))

    def requeue_rejected(self) -> int:
        with self._db() as db:
            return db.execute("UPDATE items SET state = 'pending', next_attempt_at = 0 WHERE state = 'rejected'"
                              ).rowcount

    def deliver(self, key: str, send: Callable[[Item], SendResult], *, attempts: int, base_s: float, cap_s: float,
                deadline: float, sleep: Callable[[float], None] = time.sleep,
                rng: random.Random | None = None) -> Item:
        """Try to send one row up to ``attempts`` times (backoff between tries, never past ``deadline``);
        a ``permanent`` or ``hold`` result ends the tries at once."""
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
            delay = 0.0 if res.hold else backoff_delay_s(item.attempts + 1, base_s, cap_s, rng)
            self.mark_failed(key, res.error, time.time() + delay, permanent=res.permanent)
            if res.permanent or res.hold or time.time() + delay > deadline:
                break
            sleep(delay)
        out = self.get(key)
        assert out is not None
        return out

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
            got = self.deliver(item.key, send, attempts=attempts, base_s=base_s, cap_s=cap_s, deadline=deadline,
                               sleep=sleep)
            if got.state == "pending":
                # Still failing after its retries (the server is unreachable or unwell) or held (its
                # credentials were refused; the next row would meet the same), so this pass stops
                # here; the row went to the back of the queue (its next_attempt_at moved on).
                break
        return self.counts()
