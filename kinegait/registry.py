"""Plugin registry: stages found through the ``kinegait.stages`` entry-point group.

Entry points are read once (names only, no import); a plugin is imported when it is first
used, so one broken third-party plugin fails only where it is named, and ``stages list``
reports it instead of crashing (npe2's lazy-loading lesson). Every process (dask workers
included) rebuilds the same registry from installed metadata: nothing is registered only at
run time (tpcp's multiprocessing lesson). ``register`` exists for tests and notebooks.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import threading
from dataclasses import dataclass, field

from kinegait.stage import KIND_BASES, Stage

GROUP = "kinegait.stages"
COMMANDS_GROUP = "kinegait.commands"


class PluginError(Exception):
    """A plugin cannot be found or loaded."""


@dataclass
class PluginEntry:
    name: str
    target: str
    dist: str = ""
    cls: type[Stage] | None = None
    error: str | None = None
    #: the ``name`` of the class it loads when that differs from the entry point's name (a broken plugin)
    class_name: str | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


class Registry:
    def __init__(self) -> None:
        self._entries: dict[str, PluginEntry] | None = None
        self._extra: dict[str, type[Stage]] = {}

    def _scan(self) -> dict[str, PluginEntry]:
        if self._entries is None:
            entries: dict[str, PluginEntry] = {}
            for ep in md.entry_points(group=GROUP):
                dist = ep.dist.name if ep.dist is not None else ""
                if ep.name in entries and entries[ep.name].target != ep.value:
                    entries[ep.name].error = (
                        f"plugin name {ep.name!r} is declared twice: {entries[ep.name].target} and {ep.value}"
                    )
                    continue
                entries[ep.name] = PluginEntry(ep.name, ep.value, dist)
            self._entries = entries
        return self._entries

    def names(self) -> list[str]:
        return sorted(set(self._scan()) | set(self._extra))

    def register(self, cls: type[Stage]) -> type[Stage]:
        """Register a stage class in this process (tests, notebooks)."""
        _check_class(cls, cls.name)
        self._extra[cls.name] = cls
        return cls

    def unregister(self, name: str) -> None:
        self._extra.pop(name, None)

    def get(self, name: str) -> type[Stage]:
        if name in self._extra:
            return self._extra[name]
        entry = self._scan().get(name)
        if entry is None:
            raise PluginError(f"unknown plugin {name!r}")
        with entry._lock:
            if entry.cls is None and entry.error is None:
                try:
                    module, _, attr = entry.target.partition(":")
                    obj = importlib.import_module(module)
                    for part in attr.split("."):
                        obj = getattr(obj, part)
                    declared = getattr(obj, "name", None)
                    if isinstance(declared, str) and declared != name:
                        entry.class_name = declared
                    _check_class(obj, name)
                    entry.cls = obj  # type: ignore[assignment]
                except Exception as exc:  # any import-time failure of a plugin is reported, not raised here
                    entry.error = f"{type(exc).__name__}: {exc}"
            if entry.error is not None:
                where = f" (from {entry.dist})" if entry.dist else ""
                raise PluginError(f"plugin {name!r}{where} failed to load: {entry.target}: {entry.error}")
        assert entry.cls is not None
        return entry.cls

    def try_get(self, name: str) -> tuple[type[Stage] | None, str | None]:
        try:
            return self.get(name), None
        except PluginError as exc:
            return None, str(exc)

    def misnamed_as(self, name: str) -> PluginEntry | None:
        """The third-party entry point whose class is named ``name`` under another entry-point name
        (``zoh = "pkg.mod:HoldLast"`` with ``HoldLast.name = "hold-last"``), for the spec error of an
        unknown ``use: hold-last``. Loads the third-party entry points not loaded yet (an error path)."""
        for entry in self._scan().values():
            if entry.dist == "kinegait":
                continue  # the built-in plugins' names are tested
            self.try_get(entry.name)
            if entry.class_name == name:
                return entry
        return None

    def dist_of(self, name: str) -> str:
        e = self._scan().get(name)
        return e.dist if e else ""


def _check_class(obj: object, name: str) -> None:
    if not (isinstance(obj, type) and issubclass(obj, Stage)):
        raise PluginError(f"{obj!r} is not a kinegait Stage class")
    if obj.kind not in KIND_BASES:
        raise PluginError(f"{obj.__name__}: kind {obj.kind!r} is not a stage kind; subclass one of the kind bases")
    if obj.name != name:
        raise PluginError(f"{obj.__name__}.name is {obj.name!r} but it is registered as {name!r}")


registry = Registry()
