"""Simulator speed (issue 3: at least 100 rendered frames/s on one core) and noise figures.

Renders generated trials (healthy and hemiparetic, 25 mm markers, full sensor model) with numpy
limited to one thread, and reports frames per second as CPU time (the machine may be shared, so
wall time is printed too), split into the per-trial setup (motion, static scene, noise bank) and
the per-frame rendering. Also measures the axial noise on a flat wall at 2 m and 3 m against
Fankhauser et al. 2015, and the full path into a trial store (zarr compression included).

Usage: ``python benchmarks/simulator_speed.py [--frames 300] [--out benchmarks/results/simulator_speed.json]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from kinegait.stages.source.simulated import SimulatedConfig, simulate_trial
from kinegait.stages.source.simulator.engine import SimParams, prepare, render_frames
from kinegait.stages.source.simulator.gaitgen import GaitParams, generate_gait
from kinegait.stages.source.simulator.render import RayGrid
from kinegait.stages.source.simulator.sensor import NoiseBank, Sensor, SensorParams, fankhauser_sigma_mm
from threadpoolctl import threadpool_limits

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS


def render_speed(pattern: str, n_strides: int, seed: int) -> dict:
    params = SimParams()
    c0, w0 = time.process_time(), time.perf_counter()
    g = generate_gait(GaitParams(pattern=pattern, n_strides=n_strides), seed=seed)
    prep = prepare(g, params, seed)
    it = render_frames(prep, params, seed)
    first = next(it)  # includes the static scene, ray tables and noise bank
    c1 = time.process_time()
    n = len(first[2])
    for blk in it:
        n += len(blk[2])
    c2, w2 = time.process_time(), time.perf_counter()
    n_rest = n - len(first[2])
    return {"pattern": pattern, "frames": n, "setup_and_first_block_cpu_s": round(c1 - c0, 3),
            "frames_per_s_cpu": round(n / (c2 - c0), 1),
            "frames_per_s_cpu_steady": round(n_rest / (c2 - c1), 1) if n_rest else None,
            "frames_per_s_wall": round(n / (w2 - w0), 1)}


def wall_noise(z_m: float, n_frames: int = 200) -> dict:
    rays = RayGrid.create(KINECT_V2_DEFAULT_INTRINSICS)
    Z = np.full((424, 512), z_m)
    cos = 1.0 / rays.nrm.astype(np.float64)
    alb = np.full((424, 512), 0.6)
    s = Sensor(Z, cos, alb, SensorParams(), NoiseBank(np.random.default_rng(1), 424 * 512), KINECT_V2_DEFAULT_INTRINSICS.fx)
    d = np.stack([s.frame(Z, cos, alb, None, [])[0] for _ in range(n_frames)]).astype(np.float64)
    centre = d[:, 192:232, 236:276]
    sd = float(np.sqrt(np.mean(centre.var(axis=0, ddof=1)) - 1 / 12))  # remove uint16 rounding variance
    return {"z_m": z_m, "sigma_z_mm_measured": round(sd, 3), "sigma_z_mm_fankhauser": round(float(fankhauser_sigma_mm(z_m, 0.0)), 3)}


def store_speed(n_strides: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        c0, w0 = time.process_time(), time.perf_counter()
        out = simulate_trial(Path(d) / "t.zarr", {"pattern": "healthy", "seed": 1, "n_strides": n_strides},
                             config=SimulatedConfig())
        c1, w1 = time.process_time(), time.perf_counter()
        from kinegait.store import TrialStore

        n = TrialStore.open(out).n_frames
        size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    return {"frames": n, "frames_per_s_cpu": round(n / (c1 - c0), 1), "frames_per_s_wall": round(n / (w1 - w0), 1),
            "store_mb": round(size / 1e6, 2)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--strides", type=int, default=6, help="full strides per rendered trial")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "simulator_speed.json")
    a = ap.parse_args()
    with threadpool_limits(1):
        runs = [render_speed("healthy", a.strides, 1), render_speed("hemiparetic", a.strides, 2)]
        noise = [wall_noise(2.0), wall_noise(3.0)]
        store = store_speed(3)
    res = {"target_frames_per_s": 100, "render": runs, "noise_flat_wall": noise, "into_trial_store": store,
           "note": "CPU-time rates on one thread (numpy limited by threadpoolctl); wall rates depend on machine load"}
    for r in runs:
        print(f"render {r['pattern']:<12} {r['frames']:4d} frames: {r['frames_per_s_cpu']:6.1f} frames/s CPU "
              f"(steady {r['frames_per_s_cpu_steady']}, setup {r['setup_and_first_block_cpu_s']} s), "
              f"{r['frames_per_s_wall']} frames/s wall")
    for n in noise:
        print(f"flat wall {n['z_m']} m: sigma_z {n['sigma_z_mm_measured']} mm (Fankhauser {n['sigma_z_mm_fankhauser']} mm)")
    print(f"into a trial store: {store['frames']} frames at {store['frames_per_s_cpu']} frames/s CPU, {store['store_mb']} MB")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
