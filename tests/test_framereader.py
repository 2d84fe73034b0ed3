"""FrameStack: the store's lazy frame arrays, decoded chunk by chunk once per process (kinegait.framereader)."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from kinegait.framereader import FrameStack, frame_cache_clear, frame_cache_stats, read_frames_at
from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

H, W = 24, 40


def _frames(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ir = rng.integers(0, 65535, (n, H, W), dtype=np.uint16)
    depth = (rng.integers(500, 4500, (n, H, W)) * (rng.random((n, H, W)) > 0.1)).astype(np.uint16)
    return ir, depth, np.arange(n, dtype=np.int64) * 33_333


def _store(path, n: int, seed: int = 0) -> tuple[TrialStore, tuple[np.ndarray, ...]]:
    data = _frames(n, seed)
    with TrialStore.create(path, TrialInfo(trial_id=path.stem), overwrite=True) as st:
        st.frames_writer(H, W).append(*data)
    return TrialStore.open(path), data


@pytest.fixture(autouse=True)
def _fresh_cache(monkeypatch):
    monkeypatch.delenv("KINEGAIT_FRAME_CACHE_MB", raising=False)
    frame_cache_clear()
    yield
    frame_cache_clear()


KEYS = [np.s_[:], np.s_[...], np.s_[5:70], np.s_[31:33], np.s_[3], np.s_[-1], np.s_[-5:], np.s_[60:200],
        np.s_[7:7], np.s_[10:80, 2:20, 5:30], np.s_[40, 3], np.s_[0:70:3], np.s_[[1, 50, 7]]]


def test_indexing_equals_zarr_and_returns_read_only_arrays(tmp_path) -> None:
    store, (ir, depth, _ts) = _store(tmp_path / "t.zarr", 70)  # 32 + 32 + a partial chunk of 6
    frames = store.read_frames()
    assert isinstance(frames.depth, FrameStack) and frames.depth.shape == (70, H, W)
    assert frames.depth.chunks == (32, H, W)  # the zarr array's attributes pass through
    for key in KEYS:
        for lazy, mem in ((frames.depth, depth), (frames.ir, ir)):
            got = lazy[key]
            assert got.dtype == mem.dtype and got.shape == mem[key].shape and np.array_equal(got, mem[key]), key
    assert np.array_equal(np.asarray(frames.depth), depth)
    assert np.array_equal(frames.ir.get_orthogonal_selection(([4, 2, 69],)), ir[[4, 2, 69]])
    assert np.array_equal(read_frames_at(frames.depth, [69, 0, 33]), depth[[69, 0, 33]])
    with pytest.raises(IndexError, match=r"outside 0\.\.69"):
        frames.depth[70]
    # what a reader gets is read-only (it may be the cached chunk itself); np.array makes a copy
    for got in (frames.depth[0:10], frames.depth[40:70], frames.depth[3, 2:5], np.asarray(frames.ir)):
        with pytest.raises(ValueError, match="read-only"):
            got[...] = 0
    mine = np.array(frames.depth)
    mine[...] = 0
    assert np.array_equal(frames.depth[0:10], depth[0:10])
    # eager and frame-range reads go the same way
    assert np.array_equal(store.read_frames(range(30, 40)).ir, ir[30:40])
    assert np.array_equal(store.read_frames(lazy=False).depth, depth)


def test_each_chunk_is_decoded_once_per_process(tmp_path) -> None:
    store, (_ir, depth, _ts) = _store(tmp_path / "t.zarr", 70)
    frames = store.read_frames()
    np.asarray(frames.depth)
    assert frame_cache_stats()["misses"] == 3 and frame_cache_stats()["chunks"] == 3
    # a later stage of the same trial, through a new store handle, reads the decoded chunks
    again = TrialStore.open(store.path).read_frames().depth
    assert np.array_equal(again[10:50, 3:9], depth[10:50, 3:9])
    assert np.array_equal(read_frames_at(again, [1, 40, 65]), depth[[1, 40, 65]])
    st = frame_cache_stats()
    assert st["misses"] == 3 and st["hits"] >= 5


def test_rewritten_chunks_are_not_served_stale(tmp_path) -> None:
    path = tmp_path / "t.zarr"
    store, (_ir, depth, _ts) = _store(path, 40, seed=1)
    assert np.array_equal(np.asarray(store.read_frames().depth), depth)
    # the same store written again with other frames (an import over an old one)
    store2, (_ir2, depth2, _ts2) = _store(path, 40, seed=2)
    assert not np.array_equal(depth, depth2)
    assert np.array_equal(np.asarray(store2.read_frames().depth), depth2)


def test_cache_bound_and_switch(tmp_path, monkeypatch) -> None:
    store, (_ir, depth, _ts) = _store(tmp_path / "t.zarr", 100)
    chunk_bytes = 32 * H * W * 2
    monkeypatch.setenv("KINEGAIT_FRAME_CACHE_MB", str(2.5 * chunk_bytes / 2**20))
    frames = store.read_frames()
    assert np.array_equal(np.asarray(frames.depth), depth)
    st = frame_cache_stats()
    # 4 chunks (the last of 4 frames) do not fit: the least recently used went out
    assert st["chunks"] == 3 and st["bytes"] <= 2.5 * chunk_bytes
    frames.depth[99]
    assert frame_cache_stats()["misses"] == 4  # chunk 3 was still there
    frames.depth[0]
    assert frame_cache_stats()["misses"] == 5  # chunk 0 was not
    monkeypatch.setenv("KINEGAIT_FRAME_CACHE_MB", "0")
    frame_cache_clear()
    assert np.array_equal(frames.ir[0:64], _ir[0:64])
    assert frame_cache_stats()["chunks"] == 0
    monkeypatch.setenv("KINEGAIT_FRAME_CACHE_MB", "lots")
    with pytest.raises(ValueError, match="KINEGAIT_FRAME_CACHE_MB='lots': expected a number of MiB"):
        frames.ir[0:3]


def test_other_layouts_fall_back_to_zarr() -> None:
    data = np.arange(70 * 8 * 8, dtype=np.uint16).reshape(70, 8, 8)
    for kw in ({"chunks": (32, 4, 8)}, {"chunks": (16, 8, 8), "compressors": None}):
        arr = zarr.create_array(store={}, shape=data.shape, dtype="uint16", **kw)
        arr[...] = data
        fs = FrameStack(arr)
        for key in KEYS:
            assert np.array_equal(fs[key], data[key]), (kw, key)
    assert frame_cache_stats()["chunks"] == 0


def test_frames_decoded_for_a_request_are_the_cached_chunks(tmp_path) -> None:
    """A whole-frame read decodes each full chunk straight into the result, which the cache then
    shares: a later read of those frames costs no decode and no second copy in memory."""
    store, (_ir, depth, _ts) = _store(tmp_path / "t.zarr", 70)
    frames = store.read_frames()
    got = frames.depth[0:70]
    assert np.array_equal(got, depth)
    again = frames.depth[32:64]  # chunk 1, served from the cache
    assert np.shares_memory(again, got)
    assert frame_cache_stats() == {"chunks": 3, "bytes": 70 * H * W * 2, "hits": 1, "misses": 3}


def test_windows_read_like_slices_without_copying(tmp_path) -> None:
    """A node's frame chunk is a window of the stack (runner.slice_artifact): it reads like the
    slice of the array, and a whole-chunk read of it is a view of the cached chunk, not a copy."""
    store, (_ir, depth, _ts) = _store(tmp_path / "t.zarr", 100)
    frames = store.read_frames()
    win = frames.depth.window(32, 90)
    assert win.shape == (58, H, W) and len(win) == 58
    part = depth[32:90]
    for key in KEYS:
        got = win[key] if key != np.s_[60:200] else win[40:200]
        want = part[key] if key != np.s_[60:200] else part[40:200]
        assert np.array_equal(got, want), key
    assert np.array_equal(read_frames_at(win, [57, 0, 31]), part[[57, 0, 31]])
    assert np.array_equal(win.blocks_at(np.array([0, 40])), part[[0, 40]])
    assert np.array_equal(win.window(10, 20)[...], part[10:20])
    first = win[0:32]  # frames 32..63: stored chunk 1
    assert np.shares_memory(first, frames.depth[32:64])
    with pytest.raises(IndexError, match=r"outside 0\.\.57"):
        win[58]


def test_sampled_frames_of_a_short_trial_fill_the_cache(tmp_path, monkeypatch) -> None:
    """read_frames_at decodes whole chunks into the cache when the stack is small enough that later
    stages read every chunk (a short trial), and only the frames' Blosc blocks otherwise."""
    store, (_ir, depth, _ts) = _store(tmp_path / "t.zarr", 100)
    frames = store.read_frames()
    assert np.array_equal(read_frames_at(frames.depth, [0, 40, 99]), depth[[0, 40, 99]])
    assert frame_cache_stats()["chunks"] == 3  # chunks 0, 1 and 3 decoded whole
    frame_cache_clear()
    chunk_bytes = 32 * H * W * 2
    monkeypatch.setenv("KINEGAIT_FRAME_CACHE_MB", str(4 * chunk_bytes / 2**20))  # < twice the array
    assert np.array_equal(read_frames_at(frames.depth, [0, 40, 99]), depth[[0, 40, 99]])
    assert frame_cache_stats()["chunks"] == 0


def test_stacks_and_windows_pickle(tmp_path) -> None:
    """A Frames artifact may travel to a dask worker process: its stacks pickle and read the same."""
    import pickle

    store, (ir, depth, _ts) = _store(tmp_path / "t.zarr", 70)
    frames = store.read_frames()
    for stack, mem in ((frames.ir, ir), (frames.depth.window(5, 60), depth[5:60])):
        back = pickle.loads(pickle.dumps(stack))
        assert np.array_equal(np.asarray(back), mem)


def test_chunk_bounds_of_stacks_and_windows(tmp_path) -> None:
    store, _data = _store(tmp_path / "t.zarr", 100)
    depth = store.read_frames().depth
    assert depth.chunk_bounds(0, 100) == [0, 32, 64, 96, 100]
    assert depth.chunk_bounds(10, 40) == [10, 32, 40]
    assert depth.chunk_bounds(40, 50) == [40, 50]
    win = depth.window(20, 90)  # stored chunks begin at window frames 12, 44, 76
    assert win.chunk_bounds(0, 70) == [0, 12, 44, 70]
    for lo, hi in zip(win.chunk_bounds(0, 70)[:-1], win.chunk_bounds(0, 70)[1:], strict=True):
        assert np.shares_memory(win[lo:hi], depth[20 + lo:20 + hi]) or hi - lo == 0
