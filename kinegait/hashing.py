"""Canonical hashes for cache keys and provenance (Hamilton-style keys: code version + config + inputs)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal values give equal strings."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_default)


def _default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot hash a {type(value).__name__} in a config")


def hash_json(value: Any, n: int = 16) -> str:
    return hashlib.blake2b(canonical_json(value).encode(), digest_size=n).hexdigest()


def node_key(plugin: str, version: str, config: dict[str, Any], inputs: dict[str, str]) -> str:
    """Cache key of a node's product: plugin, plugin version, config and the inputs' keys."""
    return hash_json({"plugin": plugin, "version": version, "config": config, "inputs": inputs})


class ArrayHasher:
    """Incremental content hash of named arrays appended block by block along axis 0.

    The digest depends only on the concatenated contents (dtype, trailing shape, bytes), not on
    how they were split into blocks.
    """

    def __init__(self) -> None:
        self._h: dict[str, hashlib.blake2b] = {}
        self._meta: dict[str, tuple[str, tuple[int, ...], int]] = {}

    def update(self, name: str, arr: np.ndarray) -> None:
        a = np.ascontiguousarray(arr)
        h = self._h.setdefault(name, hashlib.blake2b(digest_size=16))
        h.update(a.tobytes())
        _dt, _shape, n = self._meta.get(name, (a.dtype.str, a.shape[1:], 0))
        self._meta[name] = (a.dtype.str, a.shape[1:], n + (a.shape[0] if a.ndim else 1))

    def hexdigest(self) -> str:
        parts = {name: [h.hexdigest(), *map(str, self._meta[name])] for name, h in sorted(self._h.items())}
        return hash_json(parts)


def path_fingerprint(src: str | os.PathLike[str]) -> str:
    """Identity of a file or folder from names, sizes and modification times (cheap, no reads)."""
    p = Path(src)
    if not p.exists():
        return hash_json({"id": str(src)})
    items: list[tuple[str, int, int]] = []
    if p.is_file():
        st = p.stat()
        items.append((p.name, st.st_size, st.st_mtime_ns))
    else:
        for root, dirs, files in os.walk(p):
            dirs.sort()
            for f in sorted(files):
                fp = Path(root, f)
                st = fp.stat()
                items.append((str(fp.relative_to(p)), st.st_size, st.st_mtime_ns))
    return hash_json(items)
