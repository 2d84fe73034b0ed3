"""``python -m kinegait.server`` = ``kinegait serve`` (used by tests to run a real uvicorn)."""

from __future__ import annotations

from kinegait.stages.commands.serve import main

if __name__ == "__main__":
    main()
