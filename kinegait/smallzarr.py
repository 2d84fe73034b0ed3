"""Direct zarr v3 I/O for the small arrays of products (marker trajectories, events, scenes).

zarr-python costs 2-4 ms per array operation (metadata objects, codec pipeline, its asyncio
I/O thread), which made writing a 6-array product take ~45 ms and reading it ~20 ms: more
than the trajectory stages themselves compute (``benchmarks/framework_overhead.py``). Products
of trajectory stages are a few kB, so this module writes and reads them as plain files in
exactly the layout zarr-python itself writes (regular chunk grid, default chunk keys with the
``.`` separator, codecs ``bytes`` + ``zstd``, chunks equal to the fill value not stored).
The ``.`` separator (``c.0.0`` rather than ``c/0/0``) keeps a product's chunks in its arrays'
directories: with ``/`` a Markers product was ~25 directories, and replacing a product
(a rerun after a change) spent ~0.5 ms per ``rmdir`` on this machine's ext4, more than the
trajectory stages compute. Arrays written with ``/`` (earlier versions) are read too. Any zarr v3 reader
opens the result; ``tests/core/test_smallzarr.py`` checks both directions against zarr-python.
Arrays this module cannot decode (other codecs, e.g. the Blosc-compressed frame stacks) are
reported by :func:`read_array` returning ``None``, and callers fall back to zarr-python.
"""

from __future__ import annotations

import json
import math
import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from numcodecs import Zstd

#: zarr v3 data type names of the dtypes products use (``bool`` is a single byte).
_DTYPES = {np.dtype(n): n for n in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
                                    "uint64", "float32", "float64")}
_ZSTD = Zstd(level=0)  # zarr v3's default compressor for numeric arrays (ZstdCodec(level=0))
CHUNK_SEPARATOR = "."  # of the default chunk key encoding; see the module docstring


def _chunk_file(path: Path, ix: tuple[int, ...], sep: str) -> Path:
    """The file of chunk ``ix`` of the array at ``path`` (default chunk key encoding)."""
    if not ix:
        return path / "c"
    if sep == "/":
        return path.joinpath("c", *(str(int(i)) for i in ix))
    return path / sep.join(["c", *(str(int(i)) for i in ix)])


def chunk_files(path: Path, meta: dict[str, Any] | None = None) -> list[Path] | None:
    """Every chunk file of the local zarr v3 array at ``path`` (a regular grid and default chunk
    keys, from its ``zarr.json`` or ``meta``), whether or not it exists; None for other layouts."""
    if meta is None:
        meta = json.loads((path / "zarr.json").read_text())
    keys = meta.get("chunk_key_encoding", {})
    sep = keys.get("configuration", {}).get("separator", "/")
    if (meta.get("chunk_grid", {}).get("name") != "regular" or keys.get("name") != "default"
            or sep not in (".", "/") or meta.get("storage_transformers")):
        return None
    shape = tuple(int(x) for x in meta["shape"])
    chunks = tuple(int(x) for x in meta["chunk_grid"]["configuration"]["chunk_shape"])
    return [_chunk_file(path, ix, sep) for ix in _chunk_indices(shape, chunks)]


def write_json(path: Path, obj: Any, *, atomic: bool = True) -> None:
    """Write JSON; ``atomic``: under a temporary name, then renamed (no reader sees half a file).

    Compact, unlike zarr-python's indented metadata: ``indent`` forces json's pure-Python
    encoder, ~0.2 ms a document, and a product writes a dozen (``kinegait provenance`` and
    ``python -m json.tool`` show them indented).
    """
    text = json.dumps(obj, allow_nan=False, separators=(",", ":"))
    if not atomic:
        path.write_text(text)
        return
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(text)
    os.replace(tmp, path)


def group_metadata(attributes: dict[str, Any]) -> dict[str, Any]:
    """The ``zarr.json`` of a zarr v3 group."""
    return {"attributes": attributes, "zarr_format": 3, "consolidated_metadata": None, "node_type": "group"}


def write_group(path: Path, attributes: dict[str, Any], *, atomic: bool = True) -> None:
    """Create (or rewrite the attributes of) the zarr v3 group at ``path``."""
    path.mkdir(parents=True, exist_ok=True)
    write_json(path / "zarr.json", group_metadata(attributes), atomic=atomic)


def read_group_attrs(path: Path) -> dict[str, Any]:
    meta = json.loads((path / "zarr.json").read_text())
    if meta.get("node_type") != "group":
        raise ValueError(f"{path / 'zarr.json'}: not a zarr group")
    return dict(meta.get("attributes", {}))


def _json_fill(dtype: np.dtype) -> Any:
    if dtype.kind == "f":
        return "NaN"
    if dtype.kind == "b":
        return False
    return 0


def _fill_value(meta_fill: Any, dtype: np.dtype) -> Any:
    if isinstance(meta_fill, str):  # "NaN", "Infinity", "-Infinity" or a hex float
        return float(meta_fill) if not meta_fill.startswith("0x") else np.frombuffer(
            bytes.fromhex(meta_fill[2:]), dtype=dtype.newbyteorder(">"))[0]
    return dtype.type(meta_fill)


def array_metadata(shape: tuple[int, ...], dtype: np.dtype, chunks: tuple[int, ...],
                   dims: tuple[str, ...] | None) -> dict[str, Any]:
    """The ``zarr.json`` zarr-python 3 writes for ``create_array(..., compressors=default)``."""
    dtype = np.dtype(dtype)
    if dtype not in _DTYPES:
        raise TypeError(f"dtype {dtype} is not supported for products")
    bytes_codec: dict[str, Any] = {"name": "bytes"}
    if dtype.itemsize > 1:
        bytes_codec["configuration"] = {"endian": "little"}
    meta: dict[str, Any] = {
        "shape": list(shape), "data_type": _DTYPES[dtype],
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": CHUNK_SEPARATOR}},
        "fill_value": _json_fill(dtype),
        "codecs": [bytes_codec, {"name": "zstd", "configuration": {"level": 0, "checksum": False}}],
        "attributes": {}, "zarr_format": 3, "node_type": "array", "storage_transformers": [],
    }
    if dims is not None:
        meta["dimension_names"] = list(dims)
    return meta


def _chunk_indices(shape: tuple[int, ...], chunks: tuple[int, ...]) -> list[tuple[int, ...]]:
    grid = [max(1, math.ceil(s / c)) if s else 0 for s, c in zip(shape, chunks, strict=True)]
    return [tuple(int(i) for i in ix) for ix in np.ndindex(*grid)] if all(grid) else []


def _is_fill(block: np.ndarray, dtype: np.dtype) -> bool:
    if dtype.kind == "f":
        return bool(np.isnan(block).all())
    return not block.any()


def write_array(path: Path, arr: np.ndarray, chunks: tuple[int, ...], dims: tuple[str, ...] | None,
                *, shape: tuple[int, ...] | None = None, frame_offset: int = 0, atomic: bool = False) -> None:
    """Write ``arr`` as the zarr v3 array at ``path`` (metadata, then its chunks).

    With ``shape`` and ``frame_offset`` the array has ``shape`` and ``arr`` fills frames
    ``frame_offset ..`` of it: chunk tasks of one node write disjoint, chunk-aligned frame
    ranges of one array (the metadata they write is identical, written atomically).
    Chunks that hold only the fill value are not stored (zarr's ``write_empty_chunks=False``);
    a stored copy from an earlier attempt is removed. Files are written in place unless
    ``atomic``: products are written inside a private temporary directory that becomes
    visible only as a whole (see :class:`kinegait.store.ProductWriter`), and concurrent chunk
    tasks write identical metadata.
    """
    arr = np.ascontiguousarray(arr)
    full = tuple(shape) if shape is not None else arr.shape
    if arr.ndim != len(full) or arr.shape[1:] != full[1:]:
        raise ValueError(f"{path}: block shape {arr.shape} does not fit array shape {full}")
    if arr.ndim and frame_offset % chunks[0] and frame_offset + arr.shape[0] != full[0]:
        raise ValueError(f"{path}: frame offset {frame_offset} is not aligned to chunks of {chunks[0]}")
    path.mkdir(parents=True, exist_ok=True)
    write_json(path / "zarr.json", array_metadata(full, arr.dtype, chunks, dims), atomic=atomic)
    fill = np.array(float("nan") if arr.dtype.kind == "f" else 0).astype(arr.dtype)
    first = frame_offset // chunks[0] if arr.ndim else 0
    for ix in _chunk_indices(arr.shape, chunks):
        sel = tuple(slice(i * c, (i + 1) * c) for i, c in zip(ix, chunks, strict=True))
        block = arr[sel] if arr.ndim else arr
        if block.shape != tuple(chunks):  # edge chunks are stored at full size, padded with fill
            padded = np.full(chunks, fill, dtype=arr.dtype)
            padded[tuple(slice(0, s) for s in block.shape)] = block
            block = padded
        gix = (ix[0] + first, *ix[1:]) if arr.ndim else ix
        f = _chunk_file(path, gix, CHUNK_SEPARATOR)
        if _is_fill(block, arr.dtype):
            f.unlink(missing_ok=True)
            continue
        f.parent.mkdir(parents=True, exist_ok=True)
        data = _ZSTD.encode(np.ascontiguousarray(block, dtype=block.dtype.newbyteorder("<")).tobytes())
        if atomic:
            tmp = f.with_name(f".{f.name}.{uuid.uuid4().hex[:8]}")
            tmp.write_bytes(data)
            os.replace(tmp, f)
        else:
            f.write_bytes(data)


def read_array(path: Path, frames: range | None = None) -> np.ndarray | None:
    """Read the zarr v3 array at ``path`` (optionally frames ``frames`` of axis 0).

    Returns ``None`` when the array uses anything but a regular grid, default chunk keys (``.``
    or ``/`` separator) and the ``bytes`` (+ ``zstd``) codecs: the caller reads it with
    zarr-python instead.
    """
    meta = json.loads((path / "zarr.json").read_text())
    codecs = meta.get("codecs", [])
    names = [c.get("name") for c in codecs]
    key_enc = meta.get("chunk_key_encoding", {})
    sep = key_enc.get("configuration", {}).get("separator", "/")
    if (meta.get("node_type") != "array" or meta.get("chunk_grid", {}).get("name") != "regular"
            or names not in (["bytes"], ["bytes", "zstd"]) or meta.get("data_type") not in _DTYPES.values()
            or key_enc.get("name") != "default" or sep not in (".", "/") or meta.get("storage_transformers")):
        return None
    dtype = np.dtype(meta["data_type"])
    endian = codecs[0].get("configuration", {}).get("endian", "little")
    stored = dtype.newbyteorder("<" if endian == "little" else ">")
    shape = tuple(meta["shape"])
    chunks = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
    lo, hi = (0, shape[0]) if not shape or frames is None else (max(0, frames.start), min(shape[0], frames.stop))
    out_shape = (max(0, hi - lo), *shape[1:]) if shape else ()
    out = np.full(out_shape, _fill_value(meta.get("fill_value"), dtype), dtype=dtype)
    if not shape:
        f = path / "c"
        if f.is_file():
            out[...] = _decode(f, names, stored, chunks)
        return out
    if out.size == 0:
        return out
    c0 = chunks[0]
    grid = [math.ceil(s / c) for s, c in zip(shape[1:], chunks[1:], strict=True)]
    for i0 in range(lo // c0, (hi - 1) // c0 + 1):
        for rest in np.ndindex(*grid):
            f = _chunk_file(path, (i0, *rest), sep)
            if not f.is_file():
                continue
            block = _decode(f, names, stored, chunks)
            a, b = i0 * c0, (i0 + 1) * c0
            s0, e0 = max(a, lo), min(b, hi)
            src = [slice(s0 - a, e0 - a)]
            dst = [slice(s0 - lo, e0 - lo)]
            for ax, i in enumerate(rest, start=1):
                c = chunks[ax]
                e = min((i + 1) * c, shape[ax])
                src.append(slice(0, e - i * c))
                dst.append(slice(i * c, e))
            out[tuple(dst)] = block[tuple(src)]
    return out


def _decode(f: Path, names: list[str], stored: np.dtype, chunks: tuple[int, ...]) -> np.ndarray:
    raw = f.read_bytes()
    if "zstd" in names:
        raw = _ZSTD.decode(raw)
    block = np.frombuffer(raw, dtype=stored)
    if block.size != math.prod(chunks):
        raise ValueError(f"{f}: chunk holds {block.size} values, expected {math.prod(chunks)} ({chunks})")
    return block.reshape(chunks).astype(stored.newbyteorder("="), copy=False)
