"""``kinegait demo`` (work in progress)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add ``kinegait demo`` to the main app."""
