"""Encryption of personal information: envelope keys at rest, sealed boxes in transit.

At rest (NIST SP 800-38D AES-GCM, envelope encryption as in NIST SP 800-57 key wrapping):

* every patient record gets its own random 256-bit **data key** (DEK); the record's personal
  fields (name, date of birth, medical record number, notes) are serialised to JSON and encrypted
  with AES-256-GCM under the DEK, with the record's pseudonymous id as associated data (a blob
  copied onto another record fails authentication);
* the DEK is **wrapped** (AES-256-GCM again) by a versioned **master key** from a key file or the
  ``KINEGAIT_MASTER_KEY`` environment variable; the record stores the key version;
* **rotation** adds a new master key version and re-wraps every DEK (the records' ciphertexts stay
  as they are), after which the old master key can be deleted.

In transit (dispatcher -> server) the personal fields are sealed before they leave the clinic
machine: an ephemeral X25519 key agreement with the server's transport public key, HKDF-SHA256
(RFC 5869) and AES-256-GCM (an ECIES-style sealed box); only the server can open it.

This module has no web or database dependency so that the dispatcher can use it.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import os
import re
import secrets
import stat
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

MASTER_KEY_ENV = "KINEGAIT_MASTER_KEY"
NONCE_BYTES = 12
KEY_BYTES = 32
SEAL_ALG = "X25519-HKDF-SHA256-A256GCM"
_SEAL_INFO = b"kinegait-transport-v1"


class CryptoError(Exception):
    """A key is missing or a ciphertext does not authenticate."""


def b64e(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def b64d(text: str, what: str = "value") -> bytes:
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except (ValueError, UnicodeEncodeError) as exc:
        raise CryptoError(f"{what} is not valid base64: {exc}") from None


def _gcm_encrypt(key: bytes, plaintext: bytes, aad: bytes) -> bytes:
    nonce = os.urandom(NONCE_BYTES)
    return nonce + AESGCM(key).encrypt(nonce, plaintext, aad)


def _gcm_decrypt(key: bytes, blob: bytes, aad: bytes, what: str) -> bytes:
    if len(blob) < NONCE_BYTES + 16:
        raise CryptoError(f"{what}: ciphertext too short ({len(blob)} bytes)")
    try:
        return AESGCM(key).decrypt(blob[:NONCE_BYTES], blob[NONCE_BYTES:], aad)
    except InvalidTag:
        raise CryptoError(f"{what}: authentication failed (wrong key or tampered data)") from None


# ------------------------------------------------------------------------------ master keys
@dataclass
class Keyring:
    """Versioned 256-bit master keys; ``active`` wraps new data keys."""

    keys: dict[int, bytes]
    active: int
    path: Path | None = None

    @classmethod
    def generate(cls, path: Path | None = None) -> Keyring:
        return cls(keys={1: AESGCM.generate_key(bit_length=256)}, active=1, path=path)

    @classmethod
    def parse(cls, text: str, origin: str) -> Keyring:
        """Parse a key file: JSON ``{"active": N, "keys": {"N": base64}}`` or one base64 key."""
        text = text.strip()
        if not text:
            raise CryptoError(f"{origin}: empty master key")
        if text.startswith("{"):
            try:
                data = json.loads(text)
                keys = {int(k): b64d(v, f"{origin}: key {k}") for k, v in data["keys"].items()}
                active = int(data["active"])
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise CryptoError(f"{origin}: expected {{'active': N, 'keys': {{'N': base64}}}}: {exc}") from None
        else:
            keys, active = {1: b64d(text, f"{origin}: master key")}, 1
        for v, k in keys.items():
            if len(k) != KEY_BYTES:
                raise CryptoError(f"{origin}: master key version {v} has {len(k)} bytes, expected {KEY_BYTES}")
        if active not in keys:
            raise CryptoError(f"{origin}: active key version {active} is not in the file")
        return cls(keys=keys, active=active)

    @classmethod
    def load(cls, path: Path | None = None, *, create: bool = False) -> Keyring:
        """From ``KINEGAIT_MASTER_KEY`` when set, else from ``path`` (created 0600 when ``create``); loading
        from ``path`` removes the temporaries a crashed save left beside it (:func:`remove_stale_temporaries`)."""
        env = os.environ.get(MASTER_KEY_ENV)
        if env:
            return cls.parse(env, f"${MASTER_KEY_ENV}")
        if path is None:
            raise CryptoError(f"no master key: set {MASTER_KEY_ENV} or give a key file")
        path = Path(path)
        if not path.exists():
            if not create:
                raise CryptoError(f"{path}: master key file not found (run `kinegait server init`)")
            ring = cls.generate(path)
            ring.save()
            return ring
        ring = cls.parse(path.read_text(), str(path))
        ring.path = path
        # every start, not only the next save: a crash during a retirement left a copy of the retired keys.
        # A key folder that can be traversed but not listed must not stop the server: said, not raised
        try:
            remove_stale_temporaries(path)
        except OSError as exc:
            logging.getLogger(__name__).warning("%s: cannot look for temporaries a crashed save left beside the key "
                                                "file (%s); remove any %s.XXXXXXXX.tmp by hand", path, exc, path.name)
        return ring

    def save(self, path: Path | None = None) -> None:
        """Write the key file atomically with owner-only permissions (through ``<name>.XXXXXXXX.tmp``);
        then remove such temporaries a hard crash left behind (:func:`remove_stale_temporaries`)."""
        path = Path(path or self.path or "")
        if not str(path):
            raise CryptoError("the keyring came from the environment; give a key file to save it")
        path.parent.mkdir(parents=True, exist_ok=True)
        # a new file of our own (O_EXCL, mode 0600): a leftover or planted .tmp, or a symlink there,
        # is never written through or reused with its permissions
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump({"active": self.active, "keys": {str(k): b64e(v) for k, v in sorted(self.keys.items())}}, f)
                f.flush()
                os.fsync(f.fileno())  # on disk before it replaces the old key file (a crash keeps one whole file)
            os.replace(name, path)
        except BaseException:
            Path(name).unlink(missing_ok=True)
            raise
        self.path = path
        remove_stale_temporaries(path)

    def add_version(self) -> int:
        """Add a fresh master key and make it active; returns its version."""
        v = max(self.keys) + 1
        self.keys[v] = AESGCM.generate_key(bit_length=256)
        self.active = v
        return v

    def key(self, version: int) -> bytes:
        try:
            return self.keys[version]
        except KeyError:
            raise CryptoError(f"master key version {version} is not in the keyring (versions {sorted(self.keys)})") from None

    # -- envelope operations
    def wrap(self, dek: bytes, context: str) -> tuple[bytes, int]:
        """Wrap a data key with the active master key; returns (wrapped, version)."""
        aad = f"kinegait-dek|{context}|v{self.active}".encode()
        return _gcm_encrypt(self.key(self.active), dek, aad), self.active

    def unwrap(self, wrapped: bytes, version: int, context: str) -> bytes:
        aad = f"kinegait-dek|{context}|v{version}".encode()
        return _gcm_decrypt(self.key(version), wrapped, aad, f"data key of {context}")


#: A key-file temporary older than this is a crash's leftover, not another save in progress (a save
#: takes milliseconds), s.
STALE_TEMPORARY_S = 60.0


def remove_stale_temporaries(path: Path, *, older_than_s: float = STALE_TEMPORARY_S) -> list[Path]:
    """Remove the temporaries :meth:`Keyring.save` left beside key file ``path`` in a hard crash
    (``<name>.XXXXXXXX.tmp``, mkstemp's 8 random characters; each holds a copy of the keys); returns them.

    Only regular files of this user older than ``older_than_s`` seconds are removed: a concurrent save's
    temporary, a symlink or someone else's file of that shape are left alone.
    """
    pattern = re.compile(re.escape(path.name) + r"\.[a-z0-9_]{8}\.tmp")
    now = time.time()
    removed = []
    for entry in os.scandir(path.parent):
        if not pattern.fullmatch(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid() and now - st.st_mtime > older_than_s:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except FileNotFoundError:  # removed meanwhile by another save
            continue
    return removed


@dataclass(frozen=True)
class Envelope:
    """An encrypted record: ciphertext under its DEK plus the wrapped DEK and master version."""

    ciphertext: bytes
    wrapped_key: bytes
    key_version: int


def seal_record(ring: Keyring, fields: dict[str, Any], context: str) -> Envelope:
    """Encrypt ``fields`` (JSON-able) under a fresh data key bound to ``context`` (record id)."""
    dek = AESGCM.generate_key(bit_length=256)
    ct = _gcm_encrypt(dek, json.dumps(fields, sort_keys=True).encode(), f"kinegait-record|{context}".encode())
    wrapped, version = ring.wrap(dek, context)
    return Envelope(ct, wrapped, version)


def open_record(ring: Keyring, env: Envelope, context: str) -> dict[str, Any]:
    dek = ring.unwrap(env.wrapped_key, env.key_version, context)
    return json.loads(_gcm_decrypt(dek, env.ciphertext, f"kinegait-record|{context}".encode(), f"record {context}"))


def rewrap(ring: Keyring, env: Envelope, context: str) -> Envelope:
    """The same record with its data key re-wrapped by the active master key (rotation)."""
    dek = ring.unwrap(env.wrapped_key, env.key_version, context)
    wrapped, version = ring.wrap(dek, context)
    return Envelope(env.ciphertext, wrapped, version)


def new_secret_bytes(n: int = KEY_BYTES) -> bytes:
    return secrets.token_bytes(n)


# ------------------------------------------------------------------------------ transport sealing
def transport_keypair() -> tuple[bytes, bytes]:
    """A new X25519 key pair as (private raw 32 bytes, public raw 32 bytes)."""
    priv = X25519PrivateKey.generate()
    raw_priv = priv.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                                  serialization.NoEncryption())
    return raw_priv, public_from_private(raw_priv)


def public_from_private(raw_priv: bytes) -> bytes:
    return X25519PrivateKey.from_private_bytes(raw_priv).public_key().public_bytes(
        serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id(raw_pub: bytes) -> str:
    """Short fingerprint of a transport public key (first 16 hex digits of its SHA-256)."""
    return hashlib.sha256(raw_pub).hexdigest()[:16]


def _transport_key(shared: bytes, epk: bytes, rpk: bytes) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=epk + rpk, info=_SEAL_INFO).derive(shared)


def _seal_aad(bind: dict[str, Any] | None) -> bytes:
    """The sealed box's associated data: the record it is for (``bind``), when it names one."""
    if bind is None:  # a box of a dispatcher before the binding
        return _SEAL_INFO
    return _SEAL_INFO + b"|" + json.dumps(bind, sort_keys=True, separators=(",", ":")).encode()


def seal_for(server_public_b64: str, fields: dict[str, Any], code: str | None = None,
             clinic: int | None = None) -> dict[str, Any]:
    """Seal ``fields`` for the holder of the X25519 private key (ECIES-style sealed box); with
    ``code`` (the patient's code in the upload) bound to that patient: the server refuses the box
    in an upload of another patient (a box moved between uploads gave one patient another's name).
    ``clinic`` (the clinic id of the dispatcher's API key, from an authenticated
    /api/v1/transport-key) binds it to that clinic too: codes are per clinic, and a box of clinic
    A's A001 was accepted in clinic B's upload for its own A001."""
    rpk = b64d(server_public_b64, "server transport public key")
    if len(rpk) != 32:
        raise CryptoError(f"server transport public key has {len(rpk)} bytes, expected 32")
    if clinic is not None and code is None:
        raise CryptoError("seal_for: a clinic binding needs the patient code too")
    eph = X25519PrivateKey.generate()
    epk = eph.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    key = _transport_key(eph.exchange(X25519PublicKey.from_public_bytes(rpk)), epk, rpk)
    bind: dict[str, Any] | None = None if code is None else {"patient.code": code}
    if bind is not None and clinic is not None:
        bind["clinic"] = int(clinic)
    blob = _gcm_encrypt(key, json.dumps(fields, sort_keys=True).encode(), _seal_aad(bind))
    box: dict[str, Any] = {"alg": SEAL_ALG, "kid": key_id(rpk), "epk": b64e(epk), "ct": b64e(blob)}
    if bind is not None:
        box["bind"] = bind
    return box


def open_sealed(raw_priv: bytes, sealed: dict[str, Any], code: str | None = None,
                clinic: int | None = None) -> dict[str, Any]:
    """Open a sealed box made by :func:`seal_for`; raises :class:`CryptoError` with the reason.

    A box bound to a patient code opens only for that ``code``, one bound to a clinic too only for
    that ``clinic`` (the uploading API key's); one without a binding (made by a dispatcher before
    the binding), or without the clinic in it, opens as before."""
    if not isinstance(sealed, dict) or sealed.get("alg") != SEAL_ALG:
        raise CryptoError(f"sealed personal data: expected alg {SEAL_ALG!r}, got {sealed!r:.80}")
    rpk = public_from_private(raw_priv)
    if sealed.get("kid") not in (None, key_id(rpk)):
        raise CryptoError(f"sealed personal data: made for transport key {sealed.get('kid')}, "
                          f"this server's key is {key_id(rpk)} (fetch /api/v1/transport-key again)")
    bind = sealed.get("bind")
    if bind is not None:
        if (not isinstance(bind, dict) or set(bind) not in ({"patient.code"}, {"patient.code", "clinic"})
                or not isinstance(bind["patient.code"], str)
                or ("clinic" in bind and (not isinstance(bind["clinic"], int) or isinstance(bind["clinic"], bool)))):
            raise CryptoError("sealed personal data: 'bind' must be {'patient.code': CODE} or "
                              "{'patient.code': CODE, 'clinic': CLINIC_ID}")
        if code is not None and bind["patient.code"] != code:
            raise CryptoError(f"sealed personal data: sealed for patient code {bind['patient.code']!r}, not for "
                              f"{code!r} of this upload (a box of another upload?)")
        if clinic is not None and "clinic" in bind and bind["clinic"] != clinic:
            raise CryptoError(f"sealed personal data: sealed for patient {bind['patient.code']!r} of clinic "
                              f"{bind['clinic']}, not of clinic {clinic} of this upload's API key (a box of "
                              "another clinic's upload?)")
    epk = b64d(str(sealed.get("epk", "")), "sealed epk")
    if len(epk) != 32:
        raise CryptoError("sealed personal data: epk must be 32 bytes")
    key = _transport_key(X25519PrivateKey.from_private_bytes(raw_priv).exchange(X25519PublicKey.from_public_bytes(epk)),
                         epk, rpk)
    plain = _gcm_decrypt(key, b64d(str(sealed.get("ct", "")), "sealed ct"), _seal_aad(bind), "sealed personal data")
    try:
        out = json.loads(plain)
    except ValueError as exc:
        raise CryptoError(f"sealed personal data is not JSON: {exc}") from None
    if not isinstance(out, dict):
        raise CryptoError("sealed personal data must be a JSON object")
    return out
