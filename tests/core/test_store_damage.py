"""A damaged trial store is refused with the file that is wrong, never read as zeros."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinegait.cohort import resolve_trials
from kinegait.framereader import FrameChunkError
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.store import FRAME_CHUNK, StoreError, TrialStore
from kinegait.trial import TrialInfo

N = 2 * FRAME_CHUNK + 5  # three frame chunks


def _store(path: Path, ir_value: int = 0) -> Path:
    ir = np.full((N, 424, 512), ir_value, np.uint16)
    ir[:, 100:105, 100:105] = 65535 if ir_value == 0 else ir_value
    with TrialStore.create(path, TrialInfo(trial_id=path.stem)) as s:
        s.frames_writer().append(ir, np.zeros((N, 424, 512), np.uint16), np.arange(N, dtype=np.int64) * 33333)
    return path


def _chunk(path: Path, array: str, i: int) -> Path:
    (f,) = [p for p in (path / "frames" / array).rglob("*") if p.is_file() and p.name != "zarr.json"
            and p.relative_to(path / "frames" / array).parts[1] == str(i)]
    return f


def test_all_zero_chunks_are_written_so_a_missing_one_means_damage(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")  # depth all zero: zarr would skip such chunks by default
    depth = np.asarray(TrialStore.open(st).read_frames(lazy=False).depth)
    assert depth.shape == (N, 424, 512) and not depth.any()
    gone = _chunk(st, "depth", 1)
    gone.unlink()
    with pytest.raises(StoreError, match=r"t\.zarr: the store is damaged: 1 frame chunk file\(s\) missing"):
        TrialStore.open(st).read_frames()


def test_a_truncated_chunk_names_its_file_and_frames(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")
    f = _chunk(st, "ir", 1)
    f.write_bytes(f.read_bytes()[:1000])
    frames = TrialStore.open(st).read_frames()
    with pytest.raises(FrameChunkError, match=rf"{f}: cannot decode frames {FRAME_CHUNK}-{2 * FRAME_CHUNK - 1}"):
        np.asarray(frames.ir[FRAME_CHUNK + 3])


def test_a_run_on_a_damaged_store_fails_the_trial_with_the_reason(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")
    _chunk(st, "depth", 2).unlink()
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "trial-store"}, "d": {"use": "kg-bright"}}})
    res = run_pipeline(p, resolve_trials([str(st)]), RunOptions(out_dir=tmp_path / "o"))
    assert res.failures and "frame chunk file(s) missing" in str(res.failures[0].get("error")), res.failures


def test_a_damaged_product_chunk_names_the_array(tmp_path: Path) -> None:
    from kinegait.artifacts import Blobs

    st = _store(tmp_path / "t.zarr")
    p = pipeline_from_dict({"kinegait": 1, "name": "m", "stages": {"s": {"use": "trial-store"}, "d": {"use": "kg-bright"}}})
    assert not run_pipeline(p, resolve_trials([str(st)]), RunOptions(out_dir=tmp_path / "o")).failures
    (chunk,) = (st / "products" / "d" / "blobs" / "centroid_px").glob("c.*")
    chunk.write_bytes(b"\x00" * chunk.stat().st_size)  # overwritten: no longer a compressed chunk
    with pytest.raises(StoreError, match=r"cannot read array .* the product is damaged: rerun its node with --from"):
        TrialStore.open(st).read_product("d", "blobs", Blobs)
