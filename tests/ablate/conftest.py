"""Cohorts for the ablation tests: kgtest synthetic trials and kinematic-walker mocap trials."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer

REPO = Path(__file__).resolve().parents[2]

BASE = """kinegait: 1
name: t
stages:
  src: {use: kg-synth}
  det: {use: kg-bright}
  ident: {use: kg-collect}
  fill: {use: kg-shift, with: {offset_m: 0.1}}
  an: {use: kg-summary, inputs: {markers: fill.markers}}
"""

#: Plug-in-Gait names of the 14 model markers (the shipped plug-in-gait map resolves them).
PIG = ["RSHO", "RTRC", "RTHI", "RLKN", "RLMA", "RHEE", "RTOE", "LSHO", "LTRC", "LTHI", "LLKN", "LLMA", "LHEE", "LTOE"]


def make_synth(d: Path, n: int, frames: int = 24) -> list[str]:
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        f = d / f"t{i}.synth.yaml"
        f.write_text(f"n_frames: {frames}\nseed: {i}\nsubject: S{i}\n")
        out.append(str(f))
    return out


def write_walker_npz(path: Path, seed: int, gap_s: float = 0.15) -> dict:
    """A realgait-layout npz of a walker trial (100 Hz, 5 s) with one heel-marker gap; returns the walk."""
    from kinegait.stages.common.walker import WalkerParams, walk

    rng = np.random.default_rng(seed)
    w = walk(WalkerParams(stride_time_s=float(rng.uniform(1.0, 1.2)), stride_length_m=float(rng.uniform(1.1, 1.4)),
                          duration_s=5.0, seed=seed))
    pos = w["position_m"].copy()
    a = int(rng.integers(150, 300))
    pos[a:a + round(gap_s * 100), 5] = np.nan  # R_HEE
    ev = np.array([(e["side"], e["kind"], e["time_s"]) for e in w["events"]],
                  dtype=[("side", "U1"), ("kind", "U12"), ("time_s", "f8")])
    np.savez(path, markers=pos, marker_names=np.array(PIG), rate_hz=np.float64(100.0), events=ev,
             ref_knee_time_s=w["time_s"], ref_knee_flexion_deg=w["knee_angle_deg"],
             meta_json=json.dumps({"vertical_axis": "+Z", "progression_axis": "+X"}))
    return w


@pytest.fixture
def synth_dir(tmp_path: Path) -> Path:
    d = tmp_path / "study"
    make_synth(d, 3)
    (d / "base.yaml").write_text(BASE)
    return d


@pytest.fixture
def walker_dir(tmp_path: Path) -> Path:
    """Four walker mocap trials (npz) with truth events and knee angles, and a copy of pipelines/mocap.yaml."""
    d = tmp_path / "walk"
    d.mkdir()
    for i in range(4):
        write_walker_npz(d / f"w{i}.npz", i)
    (d / "mocap.yaml").write_text((REPO / "pipelines" / "mocap.yaml").read_text())
    return d



@pytest.fixture
def ablate_app() -> typer.Typer:
    """A typer app with the ablate and prune commands mounted, as the kinegait CLI mounts them."""
    from kinegait import prune
    from kinegait.ablate import register

    app = typer.Typer()

    @app.command()
    def version() -> None:  # a second command keeps typer in multi-command mode
        pass

    register(app)
    prune.register(app)
    return app
