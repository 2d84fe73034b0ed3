"""Typed zarr node access (stages/common/zarr_nodes.py): the expected kind, else a StoreError naming the node."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from kinegait.stages.common.zarr_nodes import array_at, group_at, list_attr, read_array

from kinegait.errors import StoreError


@pytest.fixture()
def root(tmp_path: Path) -> zarr.Group:
    g = zarr.open_group(str(tmp_path / "t.zarr"), mode="w", zarr_format=3)
    sub = g.create_group("mocap")
    a = sub.create_array("time_s", shape=(3,), dtype="float32")
    a[...] = np.array([0.0, 0.5, 1.0], np.float32)
    sub.attrs.update({"labels": ["R_HEE", "L_HEE"], "rate": 100})
    return g


def test_expected_kinds_are_returned(root: zarr.Group) -> None:
    mocap = group_at(root, "mocap")
    assert isinstance(mocap, zarr.Group)
    assert array_at(mocap, "time_s").shape == (3,)
    got = read_array(mocap, "time_s", np.float64)
    assert got.dtype == np.float64 and got.tolist() == [0.0, 0.5, 1.0]
    assert list_attr(mocap, "labels") == ["R_HEE", "L_HEE"]
    assert list_attr(mocap, "events", []) == []
    with pytest.raises(KeyError):
        list_attr(mocap, "events")


def test_wrong_kinds_name_the_node(root: zarr.Group) -> None:
    with pytest.raises(StoreError, match=r"t\.zarr/mocap: is a zarr group, expected an array"):
        array_at(root, "mocap")
    with pytest.raises(StoreError, match=r"t\.zarr/mocap/time_s: is a zarr array, expected a group"):
        group_at(group_at(root, "mocap"), "time_s")
    with pytest.raises(StoreError, match=r"attribute 'rate' is 100, expected a list"):
        list_attr(group_at(root, "mocap"), "rate")
    with pytest.raises(KeyError):
        group_at(root, "truth")
