"""Storage benchmark: codecs and chunk sizes of the zarr frame arrays vs raw .npy and 16-bit PNGs.

Frames: the project's Kinect v2 simulator (``kinegait.stages.source.simulated``: a generated
walk with sensor noise, flying pixels, saturated markers) when it is importable, else
:func:`kinegait.stages.common.recording.kinect_like_frames`. For each candidate the IR and
depth stacks are written to a zarr v3 array pair exactly like the store's FramesWriter
(chunks of C frames x 424 x 512) and read back; reported:

* compression ratio = raw bytes / bytes on disk (IR + depth together),
* write and read speed in frame pairs per second, best of ``--repeat`` runs, both per wall
  second and per CPU second of the process (Blosc limited to one thread; CPU time is what
  the choice uses, since wall time on a shared machine mostly measures the other jobs),
* the same for raw ``.npy`` files and for the PNG frame directory (``write_frame_dir`` /
  ``FrameDirReader``, OpenCV PNG level 3), the formats a store competes with.

Choice rule: among candidates that read and write at >= 10x the live rate (300 frame pairs
per CPU second each), those within 10 % of the best compression ratio; of these the one whose
slower direction (min of write and read speed) is fastest, so that neither live recording
nor analysis runs is held up. Why 10x both ways: the whole pipeline is to run at 10x the live
rate on one core (issue 5), and every stage that reads frames pays the decoding, so the store
must be far faster than that; recording writes while detection runs beside it. (The rule was
read >= 300, write >= 60 until the pipeline's per-stage budget was measured: it chose
Blosc zstd-1, whose decoding then took ~1.5 ms of the 3.3 ms a frame may cost end to end. Then
within 2 % of the best ratio: zstd-1 bit-shuffle again, whose decoding was still ~1.2 ms of a
short trial's ~5 ms a frame; 10 % admits LZ4 bit-shuffle, 8 % more disk for decoding ~1.5 x faster
and writing ~1.5 x faster, which the pipeline and live recording pay on every frame.)

    python benchmarks/store_codec.py [--frames 96] [--repeat 2]

Writes benchmarks/results/store_codec.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zarr
import zarr.codecs
from kinegait.stages.source.frame_dir import FrameDirReader, write_frame_dir

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "store_codec.json"
LIVE_HZ = 30.0
MIN_READ = 10 * LIVE_HZ
MIN_WRITE = 10 * LIVE_HZ
#: Compression ratio a faster codec may give up (fraction of the best ratio).
RATIO_SLACK = 0.10


def realistic_frames(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, str]:
    """``n`` IR/depth frame pairs from the project's Kinect v2 simulator (looped when the walk is shorter)."""
    try:
        from kinegait.stages.source.simulated import simulate_trial

        from kinegait.store import TrialStore

        with tempfile.TemporaryDirectory(prefix="kg-sim-") as tmp:
            out = simulate_trial(Path(tmp) / "sim.zarr", {"pattern": "healthy", "seed": seed, "n_strides": 4})
            f = TrialStore.open(out).read_frames(lazy=False)
            ir, depth = np.array(f.ir), np.array(f.depth)
        origin = f"kinegait simulator (simulated source, healthy walk, seed {seed}, {ir.shape[0]} frames"
        if ir.shape[0] < n:  # a walk is a few seconds: loop it for long benchmarks
            reps = -(-n // ir.shape[0])
            ir, depth = np.concatenate([ir] * reps), np.concatenate([depth] * reps)
            origin += ", looped"
        return ir[:n], depth[:n], origin + ")"
    except Exception as exc:  # the simulator is optional here; say why it was not used
        print(f"simulator not used ({type(exc).__name__}: {exc}); using kinect_like_frames")
    from kinegait.stages.common.recording import kinect_like_frames

    ir, depth, _ = kinect_like_frames(n, seed=seed)
    return ir, depth, "kinect_like_frames (synthetic)"


class Timer:
    """Wall and process CPU time of a block (CPU time is robust to other jobs on a shared machine)."""

    def __enter__(self) -> Timer:
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w0
        self.cpu = max(time.process_time() - self.c0, 1e-9)


def speeds(n: int, w: list[Timer], r: list[Timer]) -> dict[str, float]:
    """Frame pairs per second: wall (best run) and per CPU second (best run)."""
    return {"write_fps": n / min(t.wall for t in w), "read_fps": n / min(t.wall for t in r),
            "write_fps_cpu": n / min(t.cpu for t in w), "read_fps_cpu": n / min(t.cpu for t in r)}


def dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def codec_candidates() -> dict[str, Any]:
    out: dict[str, Any] = {"none": None, "zarr-default-zstd": "default"}
    for cname, levels in (("zstd", (1, 3, 5)), ("lz4", (1, 5)), ("lz4hc", (3,))):
        for shuffle in ("bitshuffle", "shuffle"):
            for lv in levels:
                out[f"blosc-{cname}{lv}-{shuffle}"] = {"cname": cname, "clevel": lv, "shuffle": shuffle}
    return out


def compressors(spec: Any) -> Any:
    if spec is None:
        return None
    if spec == "default":
        return "auto"
    return zarr.codecs.BloscCodec(**spec)


def bench_zarr(ir: np.ndarray, depth: np.ndarray, spec: Any, chunk: int, root: Path, repeat: int) -> dict[str, Any]:
    n, h, w = ir.shape
    tw: list[Timer] = []
    tr: list[Timer] = []
    size = 0
    for _ in range(repeat):
        d = root / "z"
        shutil.rmtree(d, ignore_errors=True)
        with Timer() as t:
            g = zarr.open_group(str(d), mode="w", zarr_format=3)
            for name, data in (("ir", ir), ("depth", depth)):
                a = g.create_array(name, shape=(n, h, w), dtype="uint16", chunks=(chunk, h, w),
                                   compressors=compressors(spec))
                for s in range(0, n, chunk):  # chunk-aligned appends, like FramesWriter
                    a[s:s + chunk] = data[s:s + chunk]
        tw.append(t)
        size = dir_bytes(d)
        with Timer() as t:
            g = zarr.open_group(str(d), mode="r")
            back_ir, back_d = g["ir"][...], g["depth"][...]
        tr.append(t)
        if not (np.array_equal(back_ir, ir) and np.array_equal(back_d, depth)):
            raise AssertionError(f"{spec} chunk {chunk}: not lossless")
    raw = ir.nbytes + depth.nbytes
    return {"bytes": size, "ratio": raw / size, **speeds(n, tw, tr)}


def bench_npy(ir: np.ndarray, depth: np.ndarray, root: Path, repeat: int) -> dict[str, Any]:
    n = ir.shape[0]
    tw: list[Timer] = []
    tr: list[Timer] = []
    for _ in range(repeat):
        d = root / "npy"
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir()
        with Timer() as t:
            np.save(d / "ir.npy", ir)
            np.save(d / "depth.npy", depth)
        tw.append(t)
        with Timer() as t:
            a, b = np.load(d / "ir.npy"), np.load(d / "depth.npy")
        tr.append(t)
        assert np.array_equal(a, ir) and np.array_equal(b, depth)
    size = dir_bytes(root / "npy")
    return {"bytes": size, "ratio": (ir.nbytes + depth.nbytes) / size, **speeds(n, tw, tr)}


def bench_png(ir: np.ndarray, depth: np.ndarray, root: Path, repeat: int, level: int) -> dict[str, Any]:
    n = ir.shape[0]
    tw: list[Timer] = []
    tr: list[Timer] = []
    ts = np.arange(n, dtype=np.int64) * 33_333
    for _ in range(repeat):
        d = root / "png"
        shutil.rmtree(d, ignore_errors=True)
        with Timer() as t:
            write_frame_dir(d, ir, depth, ts, png_compression=level)
        tw.append(t)
        with Timer() as t:
            frames = list(FrameDirReader(d).frames())
        tr.append(t)
        assert np.array_equal(frames[-1].depth, depth[-1])
    size = sum(p.stat().st_size for p in (root / "png").glob("*.png"))
    return {"bytes": size, "ratio": (ir.nbytes + depth.nbytes) / size, **speeds(n, tw, tr)}


def ranked(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows within 10 % of the best ratio, fastest slower direction first (the choice rule)."""
    top = max(r["ratio"] for r in rows)
    near = [r for r in rows if r["ratio"] >= (1 - RATIO_SLACK) * top]
    return sorted(near, key=lambda r: -min(r["write_fps_cpu"], r["read_fps_cpu"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    import numcodecs.blosc

    numcodecs.blosc.set_nthreads(1)  # one core: figures that do not depend on what else runs
    ir, depth, origin = realistic_frames(args.frames)
    print(f"{ir.shape[0]} frame pairs of {ir.shape[2]}x{ir.shape[1]} from {origin}; "
          f"raw {(ir.nbytes + depth.nbytes) / 1e6:.1f} MB")
    rows: list[dict[str, Any]] = []
    root = Path(tempfile.mkdtemp(prefix="kg-codec-", dir=os.environ.get("TMPDIR")))
    try:
        rows.append({"name": "raw .npy", "chunk": None, **bench_npy(ir, depth, root, args.repeat)})
        for level in (1, 3):
            rows.append({"name": f"PNG frame dir (level {level})", "chunk": None,
                         **bench_png(ir, depth, root, args.repeat, level)})
        cands = codec_candidates()
        for name, spec in cands.items():
            rows.append({"name": name, "chunk": 32, "codec": spec, **bench_zarr(ir, depth, spec, 32, root,
                                                                               args.repeat)})
        zarr_rows = [r for r in rows if r["chunk"] == 32 and r["name"] != "none"]
        ok = [r for r in zarr_rows if r["read_fps_cpu"] >= MIN_READ and r["write_fps_cpu"] >= MIN_WRITE]
        top = ranked(ok or zarr_rows)[:3]
        for r in top:
            for chunk in (8, 16, 64):
                rows.append({"name": r["name"], "chunk": chunk, "codec": r["codec"],
                             **bench_zarr(ir, depth, r["codec"], chunk, root, args.repeat)})
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"\n{'storage':32s} {'chunk':>5s} {'ratio':>6s} {'MB':>6s} {'write/s':>8s} {'read/s':>7s} "
          f"{'write/cpu-s':>11s} {'read/cpu-s':>10s}")
    for r in rows:
        print(f"{r['name']:32s} {r['chunk'] or '-':>5} {r['ratio']:6.2f} {r['bytes'] / 1e6:6.1f} "
              f"{r['write_fps']:8.0f} {r['read_fps']:7.0f} {r['write_fps_cpu']:11.0f} {r['read_fps_cpu']:10.0f}")
    zr = [r for r in rows if r["chunk"] is not None and r["name"] != "none"]
    good = [r for r in zr if r["read_fps_cpu"] >= MIN_READ and r["write_fps_cpu"] >= MIN_WRITE]
    pool = good or zr
    top_ratio = max(r["ratio"] for r in pool)
    best = ranked(pool)[0]
    print(f"\nbest (read >= {MIN_READ:.0f}/s, write >= {MIN_WRITE:.0f}/s, ratio within {100 * RATIO_SLACK:.0f} % of {top_ratio:.2f}, "
          f"fastest slower direction): {best['name']} "
          f"chunk {best['chunk']}: ratio {best['ratio']:.2f}, write {best['write_fps_cpu']:.0f}, "
          f"read {best['read_fps_cpu']:.0f} frame pairs per CPU second (wall {best['write_fps']:.0f} / "
          f"{best['read_fps']:.0f})")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "benchmark": "store_codec", "frames": int(ir.shape[0]), "frame_source": origin,
        "raw_bytes": int(ir.nbytes + depth.nbytes), "repeat": args.repeat,
        "rule": {"min_read_fps": MIN_READ, "min_write_fps": MIN_WRITE},
        "best": {k: best[k] for k in ("name", "chunk", "codec", "ratio", "write_fps", "read_fps", "write_fps_cpu",
                                      "read_fps_cpu")},
        "blosc_threads": 1,
        "rows": rows,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform(),
                    "zarr": zarr.__version__},
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
