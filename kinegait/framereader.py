"""Reading a few frames of a trial store's frame arrays without decoding whole chunks.

The store keeps IR and depth as zarr v3 arrays of Blosc-compressed chunks of whole frames
(:data:`kinegait.store.FRAME_CODEC`, :data:`~kinegait.store.FRAME_CHUNK` frames a chunk). A
stage that samples a handful of frames spread over a trial (the walkway estimate reads 9)
would pay a whole 32-frame chunk decode (~10 ms per 424 x 512 uint16 chunk) for each through
zarr. :func:`read_frames_at` decompresses only the Blosc blocks (32 KiB) that hold the wanted
frames, with c-blosc's ``blosc_getitem``, which numcodecs' Blosc extension exports (called
through ctypes: numcodecs has no Python API for it since 0.16). Anything laid out differently,
or a numcodecs build without the symbol, falls back to zarr's own decoding; the frames are the
same bit for bit either way (tests/image/test_walkway_roi_fast.py).
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["read_frames_at"]


def read_frames_at(arr: Any, indices: Sequence[int]) -> np.ndarray:
    """Frames ``arr[i]`` for the given indices, stacked (K, ...), as plain indexing would give them.

    Through zarr each index costs a whole chunk (32 frames, ~10 ms per 424 x 512 uint16 chunk)
    to decode. For the trial store's frame arrays (one Blosc codec, chunks of whole frames) only
    the Blosc blocks (32 KiB) holding the wanted frames are decompressed (c-blosc's
    ``blosc_getitem``, :func:`_read_frames_blosc`); any other array goes through an orthogonal
    selection, which decodes each chunk once however many of the frames it holds.
    """
    idx = [int(i) for i in indices]
    n = arr.shape[0]
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise IndexError(f"frame indices {bad} outside 0..{n - 1}")
    if not idx:
        return np.zeros((0, *arr.shape[1:]), np.dtype(arr.dtype))
    if isinstance(arr, np.ndarray):
        return arr[idx]
    uniq, inv = np.unique(idx, return_inverse=True)
    got = _read_frames_blosc(arr, uniq)
    if got is None and hasattr(arr, "get_orthogonal_selection"):
        got = np.asarray(arr.get_orthogonal_selection((uniq,)))
    elif got is None:
        got = np.stack([np.asarray(arr[int(i)]) for i in uniq])
    return got[inv]


@lru_cache(maxsize=1)
def _blosc_getitem() -> Callable[..., int] | None:
    """c-blosc's ``int blosc_getitem(src, start, nitems, dest)`` from numcodecs' extension, or None."""
    try:
        import numcodecs.blosc as nb

        fn = ctypes.CDLL(nb.__file__).blosc_getitem
    except (ImportError, OSError, AttributeError):  # no numcodecs Blosc, or the symbol is not exported
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


def _read_frames_blosc(arr: Any, frames: np.ndarray) -> np.ndarray | None:
    """Frames (sorted unique indices) of a zarr v3 array of Blosc-compressed whole-frame chunks.

    Of each chunk holding some of the frames, reads the Blosc header, the block offsets and the
    compressed bytes of the frames' blocks only (byte-range reads), and decompresses those blocks.
    Returns None when the array is not laid out that way (other codecs, filters, sharding, chunks
    split within a frame, a chunk not written), so the caller decodes normally.
    """
    getitem = _blosc_getitem()
    aa = getattr(arr, "_async_array", None)
    meta = getattr(aa, "metadata", None)
    if getitem is None or aa is None or getattr(meta, "zarr_format", None) != 3:
        return None
    import zarr
    from zarr.codecs import BloscCodec, BytesCodec

    dtype = np.dtype(arr.dtype)
    if len(meta.codecs) != 2 or not isinstance(meta.codecs[0], BytesCodec) or not isinstance(
            meta.codecs[1], BloscCodec) or dtype.byteorder == ">" or not isinstance(
            meta.chunk_grid, zarr.core.chunk_grids.RegularChunkGrid):
        return None
    chunk = tuple(meta.chunk_grid.chunk_shape)
    if tuple(chunk[1:]) != tuple(arr.shape[1:]):
        return None
    c = chunk[0]
    frame_items = int(np.prod(chunk[1:], dtype=np.int64))
    frame_bytes = frame_items * dtype.itemsize
    by_chunk: dict[int, list[int]] = {}
    for f in frames:
        by_chunk.setdefault(int(f) // c, []).append(int(f) % c)
    tail = (0,) * (len(chunk) - 1)
    srcs = {}
    for ci, pos in by_chunk.items():
        src = _blosc_chunk_blocks(_range_reader(aa.store_path, meta.encode_chunk_key((ci, *tail))), pos,
                                  c * frame_bytes, frame_bytes, dtype.itemsize)
        if src is None:
            return None
        srcs[ci] = src
    out = np.empty((len(frames), *arr.shape[1:]), dtype)
    for j, f in enumerate(frames):
        src = srcs[int(f) // c]
        got = getitem(src.ctypes.data, (int(f) % c) * frame_items, frame_items, out[j].ctypes.data)
        if got != frame_bytes:
            raise OSError(f"blosc_getitem failed ({got}) on frame {int(f)} of {aa.store_path}")
    return out


def _range_reader(store_path: Any, key: str) -> Callable[[int, int | None], bytes | None]:
    """``read(start, stop)`` of a stored chunk's bytes (``stop`` None: to the end; None if no chunk).

    A local store's chunk file is read directly (a few ``pread`` calls: zarr's asynchronous
    range reads cost ~1 ms each here); other stores go through zarr's byte-range requests.
    """
    from zarr.storage import LocalStore

    if isinstance(store_path.store, LocalStore):
        file = Path(store_path.store.root) / store_path.path / key

        def read_local(start: int, stop: int | None) -> bytes | None:
            try:
                fd = os.open(file, os.O_RDONLY)
            except FileNotFoundError:
                return None
            try:
                size = os.fstat(fd).st_size if stop is None else stop
                return os.pread(fd, max(size - start, 0), start)
            finally:
                os.close(fd)

        return read_local
    from zarr.abc.store import OffsetByteRequest, RangeByteRequest
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    def read_zarr(start: int, stop: int | None) -> bytes | None:
        req = OffsetByteRequest(start) if stop is None else RangeByteRequest(start, stop)
        buf = sync((store_path / key).get(prototype=default_buffer_prototype(), byte_range=req))
        return None if buf is None else buf.to_bytes()

    return read_zarr


def _blosc_chunk_blocks(read: Callable[[int, int | None], bytes | None], positions: list[int], chunk_bytes: int,
                        frame_bytes: int, itemsize: int) -> np.ndarray | None:
    """A Blosc chunk's bytes as ``blosc_getitem`` reads them for the frames at ``positions`` in the chunk.

    The header, the block offsets and the frames' compressed blocks are read; the rest of the
    buffer stays zero and is never read. None when the chunk is missing or not a plain Blosc-1
    chunk of ``chunk_bytes``.
    """
    head_b = read(0, 16)
    if head_b is None or len(head_b) < 16:
        return None
    head = np.frombuffer(head_b, np.uint8)
    nbytes, blocksize, cbytes = (int(x) for x in head[4:16].view("<u4"))
    if head[3] != itemsize or nbytes != chunk_bytes:
        return None
    nblocks = -(-nbytes // blocksize) if blocksize > 0 else 0
    if head[2] & 0x02 or nblocks == 0:  # stored uncompressed (memcpyed) or odd: the whole chunk
        whole = read(0, None)
        return None if whole is None else np.frombuffer(whole, np.uint8).copy()
    off_end = 16 + 4 * nblocks
    bst_b = read(16, off_end)
    if bst_b is None or len(bst_b) != 4 * nblocks:
        return None
    bst = np.frombuffer(bst_b, "<i4").astype(np.int64)
    if bst[0] < off_end or (np.diff(bst) <= 0).any() or bst[-1] >= cbytes:
        return None
    src = np.zeros(cbytes, np.uint8)  # calloc: pages never written are never touched
    src[:16] = head
    src[16:off_end] = np.frombuffer(bst_b, np.uint8)
    ranges: list[tuple[int, int]] = []
    for p in sorted(positions):
        b0, b1 = p * frame_bytes // blocksize, ((p + 1) * frame_bytes - 1) // blocksize
        lo, hi = int(bst[b0]), int(bst[b1 + 1]) if b1 + 1 < nblocks else cbytes
        if ranges and lo <= ranges[-1][1]:
            ranges[-1] = (ranges[-1][0], max(hi, ranges[-1][1]))
        else:
            ranges.append((lo, hi))
    for lo, hi in ranges:
        data = read(lo, hi)
        if data is None or len(data) != hi - lo:
            return None
        src[lo:hi] = np.frombuffer(data, np.uint8)
    return src
