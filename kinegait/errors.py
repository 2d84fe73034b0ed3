"""Exceptions shared by the store and the frame reader (kept apart to avoid an import cycle), and the
wording of errors several readers give."""

from __future__ import annotations


class StoreError(Exception):
    """A trial store is missing, malformed, or does not hold what was asked for."""


def not_utf8_text(exc: UnicodeDecodeError) -> str:
    """``"not a UTF-8 text file (byte N is 0xXX)"``: why a text file (spec, manifest, subject file) that
    is something else (a C3D, a recording given by mistake) cannot be read."""
    return f"not a UTF-8 text file (byte {exc.start} is 0x{exc.object[exc.start]:02x})"
