"""clean / detect / identify configs refuse values that cannot work, at spec validation, naming the key.

QA: ``max_blobs: 0`` for kernel-cluster (no blob slots: nothing is ever labelled), zero gates,
fractions above 1 and upside-down ranges were accepted and gave empty or silently changed
results. Each case goes through ``load_pipeline`` on pipelines/paper.yaml with ``--set``
overrides, as ``kinegait validate`` / ``plan`` / ``run`` do.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.detect.fixed_threshold import FixedThreshold
from kinegait.stages.detect.kernel_cluster import KernelCluster
from kinegait.stages.detect.simple_blob import SimpleBlob
from kinegait.stages.identify.subject_model import SubjectModel
from kinegait.stages.identify.tracking import Tracking

from kinegait.spec import SpecErrors, load_pipeline

PAPER = Path(__file__).resolve().parents[2] / "pipelines" / "paper.yaml"

# (node, plugin, key, bad value as on the command line): one field bound each
FIELD_CASES = [
    ("clean", "walkway-roi", "beta_deg", "180"),
    ("clean", "walkway-roi", "static_min_fraction", "1.5"),
    ("clean", "walkway-roi", "auto_frames", "0"),
    ("clean", "walkway-roi", "ransac_threshold_m", "0"),
    ("clean", "walkway-roi", "static_threshold_counts", "70000"),
    ("detect", "kernel-cluster", "max_blobs", "0"),
    ("detect", "kernel-cluster", "circle_count", "1"),
    ("detect", "kernel-cluster", "ellipse_min_points", "4"),
    ("detect", "kernel-cluster", "single_point_fitdepth", "2"),
    ("detect", "kernel-cluster", "split_elongation", "0.5"),
    ("detect", "kernel-cluster", "marker_diameter_m", "0"),
    ("detect", "kernel-cluster", "kernel_radius_px", "-1"),
    ("detect", "kernel-cluster", "rng_seed", str(2**31)),
    ("detect", "simple-blob", "threshold_step_8bit", "0"),
    ("detect", "simple-blob", "min_threshold_8bit", "255"),
    ("detect", "simple-blob", "min_circularity", "1.5"),
    ("detect", "simple-blob", "pixel_offset_px", "5"),
    ("detect", "fixed-threshold", "threshold_counts", "0"),
    ("detect", "fixed-threshold", "max_blobs", "0"),
    ("detect", "fixed-threshold", "window_px", "-1"),
    ("identify", "subject-model", "bezier_history", "3"),
    ("identify", "subject-model", "upper_gate_m", "0"),
    ("identify", "subject-model", "min_cluster_weight", "1.5"),
    ("identify", "subject-model", "near_quantile", "1.5"),
    ("identify", "subject-model", "tracklet_gate_still_px", "0"),
    ("identify", "subject-model", "min_valid_markers", "8"),
    ("identify", "subject-model", "frontal_offsets_m", "{HEEL: 0.045}"),
    ("identify", "subject-model", "frontal_offsets_m", "{HEE: -0.02}"),
    ("identify", "tracking", "max_coast_frames", "0"),
    ("identify", "tracking", "gate_m", "0"),
    ("identify", "tracking", "seed_min_labels", "15"),
    ("identify", "tracking", "foot_midline_offset_m", "-0.1"),  # redefined in Tracking: its own bound
    ("identify", "tracking", "bezier_history", "2"),  # inherited from the subject model
    # StageConfig allow_inf_nan=False: .inf passed gt=0 bounds, nan passed none of them
    ("clean", "walkway-roi", "ransac_threshold_m", ".inf"),
    ("detect", "kernel-cluster", "marker_diameter_m", ".nan"),
    ("identify", "subject-model", "upper_gate_m", ".inf"),
    ("fill", "bezier", "max_gap_s", ".inf"),
]

# (node, plugin, overrides, keys the message must name): ranges given as two keys
PAIR_CASES = [
    ("clean", "walkway-roi", {"height_min_m": "2.5"}, ("height_min_m", "height_max_m")),
    ("clean", "walkway-roi", {"z_min_m": "3", "z_max_m": "2"}, ("z_min_m", "z_max_m")),
    ("detect", "kernel-cluster", {"min_radius_ratio": "2.5"}, ("min_radius_ratio", "max_radius_ratio")),
    ("detect", "simple-blob", {"min_area_px": "400"}, ("min_area_px", "max_area_px")),
    ("detect", "fixed-threshold", {"min_area_px": "500"}, ("min_area_px", "max_area_px")),
    ("identify", "subject-model", {"tracklet_min_support": "1.5"}, ("tracklet_min_support", "tracklet_own_weight")),
    ("identify", "tracking", {"tracklet_min_support": "1.2", "tracklet_own_weight": "0.1"},
     ("tracklet_min_support", "tracklet_own_weight")),
]

# values documented as meaningful (0 = off, a negative quantile = the weighted mean, ...): kept
ALLOWED_CASES = [
    ("clean", "walkway-roi", {"lateral_margin_m": "0", "height_min_m": "-0.2", "static_min_fraction": "1"}),
    ("detect", "kernel-cluster", {"kernel_radius_px": "0", "split_elongation": "0", "float_window_px": "0",
                                  "min_threshold_counts": "0", "ellipse_min_points": "5", "rng_seed": "-1"}),
    ("detect", "kernel-cluster", {"split_elongation": "1"}),
    ("detect", "simple-blob", {"min_circularity": "0", "min_area_px": "0", "pixel_offset_px": "0"}),
    ("detect", "fixed-threshold", {"min_area_px": "20", "max_area_px": "20", "threshold_counts": "65535"}),
    ("identify", "subject-model", {"near_quantile": "-1", "near_fallback_mm": "0", "relabel_protect_frames": "0",
                                   "tracklet_vote_prior": "0", "far_plane_max_dev_mm": "0", "toe_behind_cost": "0",
                                   "frontal_offsets_m": "{}", "tracklet_own_weight": "0.5",
                                   "tracklet_min_support": "1.5"}),
    ("identify", "tracking", {"seed_min_labels": "0", "near_fallback_mm": "0", "min_valid_markers": "7"}),
]


def _load(node: str, plugin: str, overrides: dict[str, str]):
    sets = [f"{node}.use={plugin}", *(f"{node}.with.{k}={v}" for k, v in overrides.items())]
    return load_pipeline(PAPER, sets)


@pytest.mark.parametrize(("node", "plugin", "key", "value"), FIELD_CASES,
                         ids=[f"{c[1]}-{c[2]}={c[3]}" for c in FIELD_CASES])
def test_a_value_that_cannot_work_is_refused_naming_its_key(node: str, plugin: str, key: str, value: str) -> None:
    with pytest.raises(SpecErrors) as info:
        _load(node, plugin, {key: value})
    errs = info.value.errors
    assert [e.path for e in errs] == [f"stages.{node}.with.{key}"], str(info.value)
    assert str(errs[0].loc).startswith("<command line>")  # where the value came from


@pytest.mark.parametrize(("node", "plugin", "overrides", "keys"), PAIR_CASES,
                         ids=[f"{c[1]}-{'-'.join(c[2])}" for c in PAIR_CASES])
def test_an_empty_range_is_refused_naming_both_keys(node: str, plugin: str, overrides: dict[str, str],
                                                    keys: tuple[str, str]) -> None:
    with pytest.raises(SpecErrors) as info:
        _load(node, plugin, overrides)
    (err,) = info.value.errors
    assert err.path == f"stages.{node}.with"
    assert all(k in err.message for k in keys), err.message
    assert str(err.loc).startswith(f"{PAPER}:")  # the node in the spec file


@pytest.mark.parametrize(("node", "plugin", "overrides"), ALLOWED_CASES,
                         ids=[f"{c[1]}-{i}" for i, c in enumerate(ALLOWED_CASES)])
def test_documented_special_values_stay_allowed(node: str, plugin: str, overrides: dict[str, str]) -> None:
    pipe = _load(node, plugin, overrides)
    cfg = pipe.nodes[node].config
    for key, value in overrides.items():
        assert getattr(cfg, key) is not None
        if not value.startswith("{"):
            assert float(getattr(cfg, key)) == float(value)


@pytest.mark.parametrize("cls", [WalkwayRoi, KernelCluster, SimpleBlob, FixedThreshold, SubjectModel, Tracking],
                         ids=lambda c: c.name)
def test_defaults_validate(cls) -> None:
    cfg = cls.Config()
    # the defaults pass the bounds when given explicitly too (validate_default covers the Field defaults)
    assert cls.Config(**cfg.model_dump()) == cfg


@pytest.mark.parametrize(("node", "plugin"), [("detect", "kernel-cluster"), ("detect", "fixed-threshold"),
                                              ("detect", "simple-blob"), ("identify", "subject-model"),
                                              ("identify", "tracking")])
def test_paper_pipeline_with_each_alternative_validates(node: str, plugin: str) -> None:
    assert _load(node, plugin, {}).nodes[node].plugin.name == plugin


def test_a_bad_value_in_the_spec_file_is_reported_at_its_line(tmp_path: Path) -> None:
    text = PAPER.read_text().replace("    use: kernel-cluster\n", "    use: kernel-cluster\n    with:\n"
                                     "      max_blobs: 0\n")
    f = tmp_path / "spec.yaml"
    f.write_text(text)
    line = text.splitlines().index("      max_blobs: 0") + 1
    with pytest.raises(SpecErrors) as info:
        load_pipeline(f)
    (err,) = info.value.errors
    assert f"{f}:{line}:" in str(info.value)
    assert err.path == "stages.detect.with.max_blobs" and "greater than or equal to 1" in err.message
