"""Reading a trial store's frame arrays fast: whole chunks once per process, single frames by block.

The store keeps IR and depth as zarr v3 arrays of Blosc-compressed chunks of whole frames
(:data:`kinegait.store.FRAME_CODEC`, :data:`~kinegait.store.FRAME_CHUNK` frames a chunk).

* :class:`FrameStack` is the lazy frame array the store hands to stages. It decodes a chunk by
  reading its file and calling Blosc directly (zarr's asynchronous machinery costs about a third
  on top of decompression for these chunks) and keeps decoded chunks in a per-process LRU cache
  bounded in bytes (``KINEGAIT_FRAME_CACHE_MB``, default 128; 0 turns it off). The stages of one
  trial that run one after the other in a process (clean, detect's chunks, identify) then decode
  each chunk once instead of once per stage. A cached chunk is keyed by its file's path, size
  and modification time, so an appended or rewritten chunk is never served stale.
  :meth:`FrameStack.at` describes a store's array from its ``zarr.json`` alone (opening it
  through zarr cost ~4 ms an array); :meth:`FrameStack.window` is a frame range of a stack, as
  lazy as the stack (a frame-wise node's chunk of frames: nothing copied).
* :func:`read_frames_at` samples a handful of frames spread over a trial (the walkway estimate
  reads 9). When the trial's IR and depth fit the cache together, it decodes the frames' whole
  chunks into it: the stages after it read every chunk anyway. Otherwise (long trials), it would
  pay a whole 32-frame chunk decode (~10 ms per 424 x 512 uint16 chunk) for each frame; it
  decompresses only the Blosc blocks (32 KiB) holding the wanted frames, with c-blosc's
  ``blosc_getitem``, which numcodecs' Blosc extension exports (called through ctypes:
  numcodecs has no Python API for it since 0.16).

Anything laid out differently (other codecs, sharding, remote stores), or a numcodecs build
without the symbols, falls back to zarr's own decoding; the frames are the same bit for bit
either way (tests/test_framereader.py, tests/image/test_walkway_roi_fast.py).
"""

from __future__ import annotations

import copy
import ctypes
import functools
import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from kinegait.errors import StoreError

__all__ = ["FrameStack", "frame_cache_clear", "frame_cache_stats", "read_frames_at"]


def read_frames_at(arr: Any, indices: Sequence[int] | np.ndarray) -> np.ndarray:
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
    if isinstance(arr, FrameStack):
        return arr.frames_at(uniq)[inv]
    got = _read_frames_blosc(arr, uniq)
    if got is None and hasattr(arr, "get_orthogonal_selection"):
        got = np.asarray(arr.get_orthogonal_selection((uniq,)))
    elif got is None:
        got = np.stack([np.asarray(arr[int(i)]) for i in uniq])
    return got[inv]


def _blosc_frame_chunk(arr: Any) -> int | None:
    """Frames per chunk of a zarr v3 array stored as plain Blosc chunks of whole frames, else None."""
    aa = getattr(arr, "_async_array", None)
    meta = getattr(aa, "metadata", None)
    if aa is None or meta is None or getattr(meta, "zarr_format", None) != 3:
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
    return int(chunk[0])


def _json_frame_layout(meta: dict[str, Any]) -> tuple[tuple[int, ...], np.dtype, int, str] | None:
    """(shape, dtype, frames per chunk, chunk key separator) of a zarr v3 array's metadata when
    it is what :func:`_blosc_frame_chunk` accepts (plain Blosc chunks of whole frames, default
    chunk keys, little-endian), else None."""
    try:
        codecs = meta["codecs"]
        keys = meta["chunk_key_encoding"]
        shape = tuple(int(x) for x in meta["shape"])
        chunk = tuple(int(x) for x in meta["chunk_grid"]["configuration"]["chunk_shape"])
        dtype = np.dtype(meta["data_type"])
    except (KeyError, TypeError, ValueError):
        return None
    sep = (keys.get("configuration") or {}).get("separator", "/")
    plain = (meta.get("zarr_format") == 3 and meta.get("node_type") == "array"
             and meta["chunk_grid"].get("name") == "regular" and not meta.get("storage_transformers")
             and keys.get("name") == "default" and sep in ("/", ".") and len(codecs) == 2
             and codecs[0].get("name") == "bytes" and codecs[1].get("name") == "blosc"
             and (codecs[0].get("configuration") or {}).get("endian", "little") == "little"
             and len(chunk) == len(shape) >= 1 and chunk[1:] == shape[1:] and chunk[0] > 0)
    return (shape, dtype, chunk[0], sep) if plain else None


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

    Returns None when the array is not laid out that way (other codecs, filters, sharding, chunks
    split within a frame), so the caller decodes normally.
    """
    c = _blosc_frame_chunk(arr)
    if _blosc_getitem() is None or c is None:
        return None
    aa = arr._async_array
    tail = (0,) * (len(arr.shape) - 1)

    def chunk(ci: int) -> tuple[Callable[[int, int | None], bytes | None], object]:
        key = aa.metadata.encode_chunk_key((ci, *tail))
        return _range_reader(aa.store_path, key), aa.store_path / key

    return _frames_by_block(frames, c, tuple(int(x) for x in arr.shape), np.dtype(arr.dtype), chunk)


def _frames_by_block(frames: np.ndarray, c: int, shape: tuple[int, ...], dtype: np.dtype,
                     chunk: Callable[[int], tuple[Callable[[int, int | None], bytes | None], object]]
                     ) -> np.ndarray | None:
    """Frames (sorted unique indices) of an array of Blosc chunks of ``c`` whole frames, decoding
    only the Blosc blocks that hold them. ``chunk(ci)`` gives chunk ``ci``'s byte-range reader and
    its name for errors. Of each chunk holding some of the frames, reads the Blosc header, the
    block offsets and the frames' compressed blocks (byte-range reads), and decompresses those
    blocks. None when a chunk was never written (the caller decodes normally: zarr's fill value).
    """
    getitem = _blosc_getitem()
    if getitem is None:
        return None
    frame_items = int(np.prod(shape[1:], dtype=np.int64))
    frame_bytes = frame_items * dtype.itemsize
    by_chunk: dict[int, list[int]] = {}
    for f in frames:
        by_chunk.setdefault(int(f) // c, []).append(int(f) % c)
    srcs, names = {}, {}
    for ci, pos in by_chunk.items():
        read, name = chunk(ci)
        names[ci] = name
        try:
            src = _blosc_chunk_blocks(read, pos, c * frame_bytes, frame_bytes, dtype.itemsize)
        except DamagedChunk as exc:
            raise chunk_error(name, ci * c, min(ci * c + c, shape[0]) - 1, str(exc)) from None
        if src is None:
            return None
        srcs[ci] = src
    out = np.empty((len(frames), *shape[1:]), dtype)
    for j, f in enumerate(frames):
        src = srcs[int(f) // c]
        got = getitem(src.ctypes.data, (int(f) % c) * frame_items, frame_items, out[j].ctypes.data)
        if got != frame_bytes:
            raise OSError(f"blosc_getitem failed ({got}) on frame {int(f)} of {names[int(f) // c]}")
    return out


def _range_reader(store_path: Any, key: str) -> Callable[[int, int | None], bytes | None]:
    """``read(start, stop)`` of a stored chunk's bytes (``stop`` None: to the end; None if no chunk).

    A local store's chunk file is read directly (a few ``pread`` calls: zarr's asynchronous
    range reads cost ~1 ms each here); other stores go through zarr's byte-range requests.
    """
    from zarr.storage import LocalStore

    if isinstance(store_path.store, LocalStore):
        return _file_reader(Path(store_path.store.root) / store_path.path / key)
    from zarr.abc.store import OffsetByteRequest, RangeByteRequest
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    def read_zarr(start: int, stop: int | None) -> bytes | None:
        req = OffsetByteRequest(start) if stop is None else RangeByteRequest(start, stop)
        buf = sync((store_path / key).get(prototype=default_buffer_prototype(), byte_range=req))
        return None if buf is None else buf.to_bytes()

    return read_zarr


def _file_reader(file: Path) -> Callable[[int, int | None], bytes | None]:
    """``read(start, stop)`` of a local file's bytes (``pread``; None if there is no such file)."""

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


def _blosc_chunk_blocks(read: Callable[[int, int | None], bytes | None], positions: list[int], chunk_bytes: int,
                        frame_bytes: int, itemsize: int) -> np.ndarray | None:
    """A Blosc chunk's bytes as ``blosc_getitem`` reads them for the frames at ``positions`` in the chunk.

    The header, the block offsets and the frames' compressed blocks are read; the rest of the
    buffer stays zero and is never read. None when the chunk was never written. A chunk that
    is shorter than its header says or whose header does not fit the array raises
    :class:`DamagedChunk`: it must not reach c-blosc, which trusts the header and reads past
    the buffer (a truncated chunk crashed the process with SIGSEGV).
    """
    head_b = read(0, 16)
    if head_b is None:
        return None
    head = blosc_header(head_b, chunk_bytes, itemsize)
    nbytes, blocksize, cbytes = (int(x) for x in head[4:16].view("<u4"))
    nblocks = -(-nbytes // blocksize)  # blocksize > 0: checked by blosc_header
    if head[2] & 0x02:  # stored uncompressed (memcpyed): the whole chunk
        whole = read(0, None)
        if whole is None:
            return None
        if len(whole) != cbytes:
            raise DamagedChunk(f"the file holds {len(whole)} bytes, its Blosc header says {cbytes}")
        return np.frombuffer(whole, np.uint8).copy()
    off_end = 16 + 4 * nblocks
    bst_b = read(16, off_end)
    if bst_b is None or len(bst_b) != 4 * nblocks:
        raise DamagedChunk(f"the file ends inside its block offsets ({off_end} bytes expected)")
    bst = np.frombuffer(bst_b, "<i4").astype(np.int64)
    if bst[0] < off_end or (np.diff(bst) <= 0).any() or bst[-1] >= cbytes:
        raise DamagedChunk("its Blosc block offsets are not increasing within the chunk")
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
            got = 0 if data is None else len(data)
            raise DamagedChunk(f"the file ends at byte {lo + got}, its Blosc header says {cbytes}")
        src[lo:hi] = np.frombuffer(data, np.uint8)
    return src


class DamagedChunk(ValueError):
    """A Blosc chunk file that does not hold what its header or the array's metadata say."""


def blosc_header(head: bytes, chunk_bytes: int, itemsize: int) -> np.ndarray:
    """A Blosc-1 chunk's 16-byte header (uint8), checked against the array's chunk: raises
    :class:`DamagedChunk` if it is short or does not describe ``chunk_bytes`` of ``itemsize`` items."""
    if len(head) < 16:
        raise DamagedChunk(f"the file is {len(head)} bytes, shorter than a Blosc header (16)")
    h = np.frombuffer(head[:16], np.uint8)
    nbytes, blocksize, cbytes = (int(x) for x in h[4:16].view("<u4"))
    if h[3] != itemsize or nbytes != chunk_bytes or cbytes < 16 or blocksize <= 0:
        raise DamagedChunk(f"its Blosc header (item size {h[3]}, {nbytes} bytes, block {blocksize}, "
                           f"{cbytes} compressed) does not describe this array's chunk ({chunk_bytes} bytes "
                           f"of {itemsize}-byte items)")
    return h


# ------------------------------------------------------------------------------ chunk cache
class _ChunkCache:
    """Decoded frame chunks, least recently used first out, bounded in bytes (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._bytes = 0
        self.hits = 0
        self.misses = 0

    @staticmethod
    def limit_bytes() -> int:
        raw = os.environ.get("KINEGAIT_FRAME_CACHE_MB", "128")
        try:
            mb = float(raw)
        except ValueError:
            raise ValueError(f"KINEGAIT_FRAME_CACHE_MB={raw!r}: expected a number of MiB (0 = no cache)") from None
        return max(int(mb * 2**20), 0)

    def get(self, key: tuple) -> np.ndarray | None:
        with self._lock:
            got = self._items.get(key)
            if got is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return got

    def put(self, key: tuple, value: np.ndarray) -> None:
        limit = self.limit_bytes()
        if value.nbytes > limit:
            return
        value.flags.writeable = False  # shared by every later reader of the chunk
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old.nbytes
            self._items[key] = value
            self._bytes += value.nbytes
            while self._bytes > limit and self._items:
                _k, v = self._items.popitem(last=False)
                self._bytes -= v.nbytes

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
            self.hits = self.misses = 0

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"chunks": len(self._items), "bytes": self._bytes, "hits": self.hits, "misses": self.misses}


_CACHE = _ChunkCache()


def frame_cache_clear() -> None:
    """Empty this process's decoded-chunk cache (and zero its counters)."""
    _CACHE.clear()


def frame_cache_stats() -> dict[str, int]:
    """This process's decoded-chunk cache: chunks and bytes held, hits and misses so far."""
    return _CACHE.stats()


class FrameChunkError(StoreError):
    """A stored frame chunk that cannot be decoded (truncated or overwritten file)."""


def chunk_error(file: object, first: int, last: int, why: str) -> FrameChunkError:
    """The error for frame chunk ``file`` (frames ``first``-``last``) that cannot be decoded."""
    return FrameChunkError(f"{file}: cannot decode frames {first}-{last} ({why}); the trial store is damaged "
                           "(re-import the trial from its recording)")


class FrameStack:
    """A read-only lazy view of a stored frame array (frame, y, x) that reads whole chunks fast.

    Indexing works as on the zarr array (``stack[a:b]``, ``stack[t]``, ``stack[a:b, v0:v1, u0:u1]``,
    ``np.asarray(stack)``) and returns **read-only** numpy arrays, like every array a stage gets:
    they may share memory with the cache (a window inside one chunk is a view of it; frames
    decoded for a request are the cached chunks). Frames come from decoded chunks: the cache
    when a chunk was decoded before in this process, else a direct Blosc decode of the chunk
    file (plain whole-frame Blosc chunks on a local store) or zarr.
    """

    def __init__(self, arr: Any) -> None:
        self._zarr: Any = arr
        self._path: Path | None = None
        self.shape: tuple[int, ...] = tuple(int(x) for x in arr.shape)
        self.dtype = np.dtype(arr.dtype)
        self.ndim = len(self.shape)
        chunks = getattr(arr, "chunks", None)
        self._chunk = int(chunks[0]) if chunks else max(self.shape[0], 1)
        self._start, self._total = 0, self.shape[0]  # a window (:meth:`window`) of the stored frames
        root = local_chunk_dir(arr) if _blosc_frame_chunk(arr) is not None else None
        self._chunk_file: Callable[[int], Path] | None = None
        if root is not None:  # (partials, not lambdas: a stack pickles, e.g. to a dask worker)
            self._chunk_file = functools.partial(_zarr_chunk_file, root, arr)

    @classmethod
    def at(cls, path: Path) -> FrameStack:
        """The frame array stored at ``path`` (a local zarr v3 array directory).

        A plain Blosc array of whole-frame chunks is described from its ``zarr.json`` alone: opening
        it through zarr costs ~4 ms (metadata objects, its asyncio thread), a third of a short
        trial's clean stage. The zarr array is opened only when something needs it (another layout,
        a never-written chunk, an attribute such as ``compressors``).
        """
        path = Path(path)
        try:
            meta = json.loads((path / "zarr.json").read_text())
        except FileNotFoundError:
            raise StoreError(f"{path}: no zarr array here (zarr.json is missing)") from None
        except (OSError, ValueError) as exc:
            raise StoreError(f"{path / 'zarr.json'}: unreadable zarr metadata: {exc}") from exc
        layout = _json_frame_layout(meta)
        if layout is None:
            import zarr

            return cls(zarr.open_array(str(path), mode="r"))
        self = cls.__new__(cls)
        self._zarr, self._path = None, path
        self.shape, self.dtype, self._chunk, sep = layout
        self.ndim = len(self.shape)
        self._start, self._total = 0, self.shape[0]
        self._chunk_file = functools.partial(_key_chunk_file, path, sep, self.ndim)
        return self

    @property
    def zarr_array(self) -> Any:
        """The zarr array itself (opened on first use when the stack was made by :meth:`at`)."""
        if self._zarr is None:
            import zarr

            self._zarr = zarr.open_array(str(self._path), mode="r")
        return self._zarr

    def window(self, a: int, b: int) -> FrameStack:
        """Frames ``a:b`` as a lazy stack of their own (a frame chunk of a node): nothing is decoded
        or copied now, and a later whole-chunk read of it is a view of the cached chunk."""
        a, b, _ = slice(a, b).indices(self.shape[0])
        out = copy.copy(self)
        out._start, out.shape = self._start + a, (max(b - a, 0), *self.shape[1:])
        return out

    def chunk_bounds(self, a: int, b: int) -> list[int]:
        """``a``, the stack's frames in ``a:b`` where a stored chunk begins, and ``b``: a read of
        frames between two consecutive bounds is a view of one decoded chunk (across chunks, a copy)."""
        c, s = self._chunk, self._start
        first = ((a + s) // c + 1) * c - s
        return [a, *range(first, b, c), b] if b > a else [a, b]

    @property
    def _direct(self) -> bool:
        return self._chunk_file is not None

    def __len__(self) -> int:
        return self.shape[0]

    def __getattr__(self, name: str) -> Any:
        # everything else (chunks, compressors, metadata, store_path ...) is the zarr array's
        if name.startswith("_") or name == "zarr_array":
            raise AttributeError(name)
        return getattr(self.zarr_array, name)

    def __repr__(self) -> str:
        where = self._path if self._path is not None else self.zarr_array.store_path
        return f"FrameStack({where}, shape={self.shape}, dtype={self.dtype})"

    def frames_at(self, frames: np.ndarray) -> np.ndarray:
        """Frames at sorted unique indices (:func:`read_frames_at`), the cheapest way: from the cache
        when it holds their chunks; whole chunks decoded into the cache when the array is small
        enough that the stages after this one will read every chunk from it (a short trial's IR
        and depth both fit the cache: sampling 9 frames from their Blosc blocks cost ~20 ms, and
        the detector decoded every chunk again); else only the frames' Blosc blocks."""
        got = self.cached_frames(frames)
        if got is not None:
            return got
        nbytes = int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize
        if self._chunk_file is not None and 2 * nbytes <= _CACHE.limit_bytes():
            return self.get_orthogonal_selection((frames,))
        return self.blocks_at(frames)

    def blocks_at(self, frames: np.ndarray) -> np.ndarray:
        """Frames at sorted unique indices, decoding only the Blosc blocks (32 KiB) that hold them
        (zarr decodes whole chunks when the array is laid out otherwise). Bypasses the cache."""
        got, frames = None, np.asarray(frames, np.int64) + self._start
        if self._chunk_file is not None:
            chunk_file = self._chunk_file
            got = _frames_by_block(frames, self._chunk, (self._total, *self.shape[1:]), self.dtype,
                                   lambda ci: (_file_reader(chunk_file(ci)), chunk_file(ci)))
        else:  # None unless a plain Blosc array (another store)
            got = _read_frames_blosc(self.zarr_array, frames)
        return got if got is not None else np.asarray(self.zarr_array.get_orthogonal_selection((frames,)))

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self._frames(0, self.shape[0], ())
        if dtype is not None and np.dtype(dtype) != out.dtype:
            return out.astype(dtype)
        return out.copy() if copy else out  # np.array(stack) asks for a (writable) copy

    def get_orthogonal_selection(self, selection: tuple) -> np.ndarray:
        """zarr's orthogonal selection; a first-axis index list is served from decoded chunks."""
        first, rest = selection[0], tuple(selection[1:])
        if isinstance(first, slice):
            return self[(first, *rest)]
        idx = np.asarray(first, np.int64).reshape(-1)
        idx = np.where(idx < 0, idx + self.shape[0], idx)
        if idx.size and (idx.min() < 0 or idx.max() >= self.shape[0]):
            raise IndexError(f"frame indices outside 0..{self.shape[0] - 1}")
        parts = [self._frames(int(i), int(i) + 1, ()) for i in idx]
        out = np.concatenate(parts) if parts else np.zeros((0, *self.shape[1:]), self.dtype)
        return _read_only(out[(slice(None), *rest)] if rest else out)

    def __getitem__(self, key: Any) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        if key and key[0] is Ellipsis and len(key) == 1:
            key = (slice(None),)
        first, rest = (key[0], tuple(key[1:])) if key else (slice(None), ())
        if isinstance(first, (int, np.integer)):
            t = int(first) + (self.shape[0] if first < 0 else 0)
            if not 0 <= t < self.shape[0]:
                raise IndexError(f"frame {int(first)} outside 0..{self.shape[0] - 1}")
            return self._frames(t, t + 1, rest)[0]
        if isinstance(first, slice) and first.step in (None, 1):
            a, b, _ = first.indices(self.shape[0])
            return self._frames(a, max(a, b), rest)
        if self._start or self.shape[0] != self._total:  # a window: numpy's semantics on its frames
            return _read_only(np.asarray(self)[key])
        return _read_only(np.asarray(self.zarr_array[key]))  # fancy or strided first-axis keys: zarr's semantics

    def cached_frames(self, frames: np.ndarray) -> np.ndarray | None:
        """The given frames when every chunk holding them is in the cache already, else None."""
        c = self._chunk
        have = {}
        frames = np.asarray(frames, np.int64) + self._start
        for ci in {int(f) // c for f in frames}:
            got = _CACHE.get(self._key(ci)) if self._direct else None
            if got is None:
                return None
            have[ci] = got
        return np.stack([have[int(f) // c][int(f) % c] for f in frames])

    # ---------------------------------------------------------------- internals
    def _frames(self, a: int, b: int, rest: tuple) -> np.ndarray:
        a, b = a + self._start, b + self._start
        if b <= a or not self._direct:
            return _read_only(np.asarray(self.zarr_array[(slice(a, b), *rest)]))
        c = self._chunk
        chunks = range(a // c, (b - 1) // c + 1)
        if rest or len(chunks) == 1:  # inside one chunk: a view of it, no copy; windows: cut out
            parts = []
            for ci in chunks:
                lo, hi = max(a - ci * c, 0), min(b - ci * c, c)
                parts.append(self._decoded(ci)[(slice(lo, hi), *rest)])
            return _read_only(np.concatenate(parts)) if len(parts) > 1 else parts[0]
        out = np.empty((b - a, *self.shape[1:]), self.dtype)
        for ci in chunks:
            lo, hi = max(a - ci * c, 0), min(b - ci * c, c)
            dst = out[ci * c + lo - a:ci * c + hi - a]
            if lo == 0 and hi == c and self._decoded(ci, into=dst) is dst:
                continue  # decoded straight into the result, which the cache shares (read-only)
            dst[...] = self._decoded(ci)[lo:hi]
        return _read_only(out)

    def _key(self, ci: int) -> tuple:
        assert self._chunk_file is not None
        path = self._chunk_file(ci)
        try:
            st = os.stat(path)
        except FileNotFoundError:
            return (str(path), None)
        # inode and change time too: a rewrite within a coarse mtime tick is still a new chunk
        return (str(path), st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns)

    def _decoded(self, ci: int, into: np.ndarray | None = None) -> np.ndarray:
        """Chunk ``ci`` decoded (its frames only), from the cache or decoded now and cached. ``into``,
        an array of the chunk's full shape, receives the decoded chunk (returned as is) when the
        chunk is not cached yet: the caller's result and the cache then share one buffer."""
        c = self._chunk
        key = self._key(ci)
        got = _CACHE.get(key)
        if got is not None:
            return got
        n = min(c, self._total - ci * c)
        chunk = None
        try:
            if key[1] is not None:
                full = into is not None and n == c and into.shape == (c, *self.shape[1:]) and into.flags.c_contiguous
                chunk = _decode_blosc_chunk(Path(key[0]), (c, *self.shape[1:]), self.dtype, into if full else None)
                if chunk is not None and chunk is not into:  # (decoded into ``into``: a full chunk, n == c)
                    chunk = chunk[:n]
            if chunk is None:  # never written (zarr's fill value) or not a plain Blosc chunk
                chunk = np.asarray(self.zarr_array[ci * c:ci * c + n])
        except Exception as exc:  # Blosc / zarr say "decompression error: -1" and name no file
            raise chunk_error(key[0], ci * c, ci * c + n - 1, f"{type(exc).__name__}: {exc}") from exc
        _CACHE.put(key, chunk)
        return chunk


def _zarr_chunk_file(root: Path, arr: Any, ci: int) -> Path:
    """The file of frame chunk ``ci`` of zarr array ``arr`` whose chunks are in ``root``."""
    return root / arr.metadata.encode_chunk_key((ci, *(0,) * (len(arr.shape) - 1)))


def _key_chunk_file(path: Path, sep: str, ndim: int, ci: int) -> Path:
    """The file of frame chunk ``ci`` of the array at ``path`` (default chunk keys, separator ``sep``)."""
    return path / sep.join(["c", str(ci), *["0"] * (ndim - 1)])


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def local_chunk_dir(arr: Any) -> Path | None:
    """The directory of a zarr array's chunk files on a local store, else None."""
    from zarr.storage import LocalStore

    sp = getattr(arr, "store_path", None)
    if sp is None or not isinstance(sp.store, LocalStore):
        return None
    return Path(sp.store.root) / sp.path


def _decode_blosc_chunk(file: Path, shape: tuple[int, ...], dtype: np.dtype,
                        out: np.ndarray | None = None) -> np.ndarray:
    """A whole Blosc-compressed chunk file decoded into ``out`` (C-contiguous, ``shape``) or a new
    array; :class:`DamagedChunk` if the file is not such a chunk (short, or a header that does not fit)."""
    import numcodecs.blosc as nb

    buf = file.read_bytes()
    out = np.empty(shape, dtype) if out is None else out
    # checked before c-blosc sees it: it trusts the header and reads past a truncated buffer
    head = blosc_header(buf, out.nbytes, np.dtype(dtype).itemsize)
    cbytes = int(head[12:16].view("<u4")[0])
    if cbytes != len(buf):
        raise DamagedChunk(f"the file holds {len(buf)} bytes, its Blosc header says {cbytes}")
    nb.decompress(buf, out)
    return out
