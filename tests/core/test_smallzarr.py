"""kinegait.smallzarr writes what zarr-python writes and reads what zarr-python writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from kinegait import smallzarr

CASES = [
    ("float32", (37, 14, 2), (16, 14, 2)),
    ("float64", (5, 3), (5, 3)),
    ("bool", (300,), (256,)),
    ("int16", (40, 7), (32, 7)),
    ("int64", (3,), (3,)),
    ("uint8", (0, 4), (1, 4)),
]


def _data(dtype: str, shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dtype == "bool":
        a = rng.random(shape) > 0.7
        if a.size > 260:
            a[:256] = False  # a chunk equal to the fill value: not stored
        return a
    a = (rng.normal(size=shape) * 100).astype(dtype)
    if np.dtype(dtype).kind == "f" and a.ndim and a.shape[0] > 20:
        a[:16] = np.nan  # an all-NaN chunk
        a[20, 0] = np.nan
    return a


@pytest.mark.parametrize(("dtype", "shape", "chunks"), CASES)
def test_written_arrays_equal_zarr_pythons(tmp_path: Path, dtype: str, shape: tuple, chunks: tuple) -> None:
    a = _data(dtype, shape)
    smallzarr.write_array(tmp_path / "ours", a, chunks, ("a", "b", "c")[: a.ndim])
    z = zarr.open_array(str(tmp_path / "ours"), mode="r")
    np.testing.assert_array_equal(z[...], a)
    ref = zarr.create_array(str(tmp_path / "ref"), shape=shape, dtype=dtype, chunks=chunks,
                            dimension_names=("a", "b", "c")[: a.ndim],
                            chunk_key_encoding={"name": "default", "separator": smallzarr.CHUNK_SEPARATOR},
                            fill_value=float("nan") if np.dtype(dtype).kind == "f" else 0)
    if a.size:
        ref[...] = a
    ours = json.loads((tmp_path / "ours" / "zarr.json").read_text())
    theirs = json.loads((tmp_path / "ref" / "zarr.json").read_text())
    assert ours == theirs
    keys = sorted(p.relative_to(tmp_path / "ours").as_posix() for p in (tmp_path / "ours").rglob("*") if p.is_file())
    ref_keys = sorted(p.relative_to(tmp_path / "ref").as_posix() for p in (tmp_path / "ref").rglob("*") if p.is_file())
    assert keys == ref_keys  # same chunk files: empty chunks skipped alike
    # the chunks sit in the array's own directory (no c/0/0 tree to create and to delete)
    assert all("/" not in k for k in keys)


@pytest.mark.parametrize("separator", ["/", "."])  # "/": products written by earlier versions
@pytest.mark.parametrize(("dtype", "shape", "chunks"), CASES)
def test_reads_zarr_pythons_arrays_whole_and_sliced(tmp_path: Path, dtype: str, shape: tuple, chunks: tuple,
                                                   separator: str) -> None:
    a = _data(dtype, shape, seed=1)
    ref = zarr.create_array(str(tmp_path / "ref"), shape=shape, dtype=dtype, chunks=chunks,
                            chunk_key_encoding={"name": "default", "separator": separator},
                            fill_value=float("nan") if np.dtype(dtype).kind == "f" else 0)
    if a.size:
        ref[...] = a
    np.testing.assert_array_equal(smallzarr.read_array(tmp_path / "ref"), a)
    if a.ndim and a.shape[0] > 3:
        np.testing.assert_array_equal(smallzarr.read_array(tmp_path / "ref", range(2, a.shape[0] - 1)), a[2:-1])


def test_chunk_tasks_fill_disjoint_frame_ranges(tmp_path: Path) -> None:
    a = _data("float32", (70, 14, 3), seed=2)
    for lo in (64, 0, 32):  # any order, as chunk tasks finish
        smallzarr.write_array(tmp_path / "x", a[lo:lo + 32], (32, 14, 3), None, shape=a.shape, frame_offset=lo)
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "x"), mode="r")[...], a)
    with pytest.raises(ValueError, match="not aligned"):
        smallzarr.write_array(tmp_path / "x", a[5:10], (32, 14, 3), None, shape=a.shape, frame_offset=5)


def test_other_codecs_are_left_to_zarr(tmp_path: Path) -> None:
    zarr.create_array(str(tmp_path / "b"), shape=(4, 8), dtype="uint16", chunks=(2, 8),
                      compressors=zarr.codecs.BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle"))
    assert smallzarr.read_array(tmp_path / "b") is None


def test_group_metadata_opens_in_zarr(tmp_path: Path) -> None:
    smallzarr.write_group(tmp_path / "g", {"artifact": "x", "n": [1, 2]})
    smallzarr.write_array(tmp_path / "g" / "v", np.arange(3.0), (3,), ("frame",))
    g = zarr.open_group(str(tmp_path / "g"), mode="r", use_consolidated=False)
    assert dict(g.attrs) == {"artifact": "x", "n": [1, 2]}
    np.testing.assert_array_equal(g["v"][...], np.arange(3.0))
