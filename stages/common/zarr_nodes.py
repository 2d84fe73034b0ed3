"""Typed access to the nodes of a trial store's zarr groups.

``group[name]`` may be an array or a group; these helpers return the kind the caller expects
and raise a :class:`~kinegait.errors.StoreError` naming the node otherwise (a missing name is
still zarr's ``KeyError``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import zarr

from kinegait.errors import StoreError


def _path(node: zarr.Group | zarr.Array) -> str:
    """Where ``node`` is (a local store's folder, else zarr's store URL)."""
    return str(node.store_path).removeprefix("file://")


def _where(parent: zarr.Group, name: str) -> str:
    return f"{_path(parent).rstrip('/')}/{name}"


def array_at(parent: zarr.Group, name: str) -> zarr.Array:
    """The array ``parent[name]``."""
    node = parent[name]
    if not isinstance(node, zarr.Array):
        raise StoreError(f"{_where(parent, name)}: is a zarr group, expected an array")
    return node


def group_at(parent: zarr.Group, name: str) -> zarr.Group:
    """The group ``parent[name]``."""
    node = parent[name]
    if not isinstance(node, zarr.Group):
        raise StoreError(f"{_where(parent, name)}: is a zarr array, expected a group")
    return node


def read_array(parent: zarr.Group, name: str, dtype: Any = None) -> np.ndarray:
    """All of the array ``parent[name]`` in memory (as ``np.asarray(parent[name][...], dtype)``)."""
    return np.asarray(array_at(parent, name)[...], dtype=dtype)


def list_attr(node: zarr.Group | zarr.Array, key: str, default: list[Any] | None = None) -> list[Any]:
    """The list attribute ``node.attrs[key]`` (``default`` when given and the key is absent)."""
    if default is not None and key not in node.attrs:
        return default
    value = node.attrs[key]
    if not isinstance(value, list):
        raise StoreError(f"{_path(node)}: attribute {key!r} is {value!r}, expected a list")
    return value


__all__ = ["array_at", "group_at", "list_attr", "read_array"]
