"""Live-path benchmark: does capture + storage (+ per-frame detection) keep up with 30 frames/s?

A simulated walk (the kinegait simulator if importable, else synthetic Kinect-like frames) is
stored as a trial store and replayed through the live capture interface
(:class:`ReplayDevice` -> device thread -> bounded queue -> chunked store writes), exactly the
path a Kinect v2 takes, in three runs:

1. ``speed 0``: as fast as possible, storage only (lossless: the replay waits for the writer):
   the capture path's capacity (frames/s);
2. ``speed 1`` (30 frames/s), storage only: frames lost in the queue (should be 0);
3. ``speed 1`` with a detector called on every frame in the writer thread (the registered
   ``--detect`` plugin, default ``kernel-cluster``; falls back to a threshold +
   connected-components stand-in when it cannot load): frames lost, processing time per frame.

    python benchmarks/replay_live.py [--frames 300] [--detect kernel-cluster]

Writes benchmarks/results/replay_live.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from kinegait.stages.common.capture import capture_to_store
from kinegait.stages.common.recording import RawFrame, RecordingMeta, RecordingSink
from kinegait.stages.source.recording import TrialStoreReader
from kinegait.stages.source.replay import ReplayDevice

from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "replay_live.json"


def make_recording(path: Path, n: int) -> str:
    import sys

    sys.path.insert(0, str(REPO / "benchmarks"))
    from store_codec import realistic_frames

    ir, depth, origin = realistic_frames(n)
    ts = np.arange(ir.shape[0], dtype=np.int64) * 33_333
    with TrialStore.create(path, TrialInfo(trial_id="bench")) as store:
        sink = RecordingSink(store, RecordingMeta(format="bench", path=str(path)))
        for i in range(ir.shape[0]):
            sink.add(RawFrame(number=i, ir=ir[i], depth=depth[i], timestamp_us=int(ts[i])))
        sink.close()
    return origin


def detector(name: str, store: TrialStore) -> tuple[str, Callable[[RawFrame], None]]:
    """A per-frame call of detect plugin ``name`` (or a cv2 stand-in when it cannot run)."""
    from kinegait.artifacts import Frames
    from kinegait.registry import registry
    from kinegait.stage import StageContext

    try:
        cls = registry.get(name)
        stage = cls()
        info = store.info

        def run(f: RawFrame) -> None:
            fr = Frames(ir=f.ir[None], depth=f.depth[None], timestamp_us=np.array([f.timestamp_us]))
            stage.run(StageContext(trial=info, frames=range(f.number, f.number + 1)), frames=fr)

        probe = next(iter(TrialStoreReader(store.path).frames()))
        run(probe)
        return f"plugin {name}", run
    except Exception as exc:  # fall back, and say so in the results
        import cv2

        print(f"detector {name!r} not usable ({type(exc).__name__}: {exc}); using a cv2 stand-in")

        def run_cv(f: RawFrame) -> None:
            mask = (f.ir >= 60000).astype(np.uint8)
            cv2.connectedComponentsWithStats(mask)

        return "cv2 threshold + connectedComponentsWithStats (stand-in)", run_cv


def one_run(src: Path, out: Path, speed: float, on_frame: Callable[[RawFrame], None] | None) -> dict[str, Any]:
    times: list[float] = []

    def timed(f: RawFrame) -> None:
        t0 = time.perf_counter()
        assert on_frame is not None
        on_frame(f)
        times.append(time.perf_counter() - t0)

    with TrialStore.create(out, TrialInfo(trial_id="replay"), overwrite=True) as store:
        attrs = capture_to_store(ReplayDevice(TrialStoreReader(src), speed=speed), store,
                                 on_frame=timed if on_frame else None)
    res = {k: attrs[k] for k in ("n_frames", "n_received", "n_dropped_queue", "n_dropped_device", "queue_high_water",
                                 "elapsed_s", "achieved_rate_hz", "host_interval_ms_p95")}
    if times:
        res["process_ms_p50"] = float(np.percentile(times, 50) * 1e3)
        res["process_ms_p95"] = float(np.percentile(times, 95) * 1e3)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--detect", default="kernel-cluster")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="kg-replay-") as tmp:
        src = Path(tmp) / "rec.zarr"
        origin = make_recording(src, args.frames)
        store = TrialStore.open(src)
        n_frames = store.n_frames
        det_name, det = detector(args.detect, store)
        runs = {
            "speed0_store_only": one_run(src, Path(tmp) / "a.zarr", 0.0, None),
            "speed1_store_only": one_run(src, Path(tmp) / "b.zarr", 1.0, None),
            "speed1_with_detector": one_run(src, Path(tmp) / "c.zarr", 1.0, det),
        }
    print(f"{n_frames} frames from {origin}; detector: {det_name}")
    print(f"{'run':24s} {'frames/s':>9s} {'lost(queue)':>11s} {'queue max':>9s} {'proc p50 ms':>11s} "
          f"{'p95 ms':>7s}")
    for k, r in runs.items():
        print(f"{k:24s} {r['achieved_rate_hz']:9.1f} {r['n_dropped_queue']:11d} {r['queue_high_water']:9d} "
              f"{r.get('process_ms_p50', float('nan')):11.1f} {r.get('process_ms_p95', float('nan')):7.1f}")
    keeps_up = runs["speed1_with_detector"]["n_dropped_queue"] == 0
    print(f"keeps up with 30 frames/s with {det_name}: {'yes' if keeps_up else 'NO'}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "benchmark": "replay_live", "frames": args.frames, "frame_source": origin, "detector": det_name,
        "keeps_up_30hz": keeps_up, "runs": runs,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
