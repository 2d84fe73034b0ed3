"""Source: a trial store that already holds its raw frames (``frames/``)."""

from __future__ import annotations

from kinegait.stage import SourceStage, StageContext
from kinegait.store import StoreError, TrialStore


class TrialStoreSource(SourceStage):
    """Read IR + depth frames from an existing kinegait trial store (no import)."""

    name = "trial-store"
    version = "1"

    @classmethod
    def accepts(cls, src: str) -> bool:
        return TrialStore.is_store(src)

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        raise StoreError(f"{src}: not a kinegait trial store; use a source that reads this format "
                         "(see 'kinegait stages list') or 'kinegait import'")
