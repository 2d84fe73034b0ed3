"""A damaged trial store is refused with the file that is wrong, never read as zeros."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinegait.cohort import resolve_trials
from kinegait.framereader import FrameChunkError, read_frames_at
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


@pytest.mark.parametrize("keep", [0, 10, 1000, "half"])
def test_sampled_frames_of_a_truncated_chunk_name_its_file(tmp_path: Path, keep: int | str) -> None:
    """QA: read_frames_at (the clean stage's sampled frames) fell back to zarr on a short chunk, and
    c-blosc, trusting the chunk's header, read past the buffer: SIGSEGV (exit 139), or 'error during
    blosc decompression: -1' naming no file. The check runs in a child process, so a crash fails it."""
    st = _store(tmp_path / "t.zarr", ir_value=1234)
    f = _chunk(st, "ir", 1)
    data = f.read_bytes()
    f.write_bytes(data[:len(data) // 2] if keep == "half" else data[:keep])
    code = (f"from kinegait.store import TrialStore\nfrom kinegait.framereader import read_frames_at\n"
            f"fr = TrialStore.open({str(st)!r}).read_frames()\n"
            f"print(read_frames_at(fr.ir, [3, {2 * FRAME_CHUNK - 1}]).sum())\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, (res.returncode, res.stderr[-2000:])
    assert "FrameChunkError" in res.stderr and f"{f}: cannot decode frames {FRAME_CHUNK}-{2 * FRAME_CHUNK - 1}" in \
        res.stderr, res.stderr[-2000:]
    # the whole-chunk path (FrameStack) says the same, and an undamaged chunk still reads
    frames = TrialStore.open(st).read_frames()
    with pytest.raises(FrameChunkError, match=rf"{f}: cannot decode frames {FRAME_CHUNK}-"):
        np.asarray(frames.ir[FRAME_CHUNK:FRAME_CHUNK + 2])
    assert int(read_frames_at(frames.ir, [2])[0, 0, 0]) == 1234


def test_an_overwritten_chunk_header_is_refused(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr", ir_value=77)
    f = _chunk(st, "depth", 0)
    data = bytearray(f.read_bytes())
    data[4:8] = (12345).to_bytes(4, "little")  # the uncompressed size: not this array's chunk
    f.write_bytes(bytes(data))
    frames = TrialStore.open(st).read_frames()
    for read in (lambda: read_frames_at(frames.depth, [1]), lambda: np.asarray(frames.depth[0:3])):
        with pytest.raises(FrameChunkError, match=r"does not describe this array's chunk"):
            read()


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


def test_overwrite_replaces_only_a_trial_store(tmp_path: Path) -> None:
    """QA: TrialStore.create(overwrite=True) replaced whatever the path was (a user's folder)."""
    folder = tmp_path / "notes.zarr"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    with pytest.raises(StoreError, match=r"notes\.zarr: exists and is not a trial store; not replaced"):
        with TrialStore.create(folder, TrialInfo(trial_id="x"), overwrite=True):
            pass
    assert (folder / "notes.txt").read_text() == "keep me"
    st = _store(tmp_path / "t.zarr", ir_value=5)
    with TrialStore.create(st, TrialInfo(trial_id="t2"), overwrite=True) as s:
        s.frames_writer().append(np.zeros((2, 424, 512), np.uint16), np.zeros((2, 424, 512), np.uint16),
                                 np.arange(2, dtype=np.int64) * 33333)
    assert TrialStore.open(st).info.trial_id == "t2"
