"""Exceptions shared by the store and the frame reader (kept apart to avoid an import cycle)."""

from __future__ import annotations


class StoreError(Exception):
    """A trial store is missing, malformed, or does not hold what was asked for."""
