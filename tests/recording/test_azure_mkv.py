"""Azure Kinect MKV reader: a real k4arecorder file (shared data) and MKVs written here with PyAV."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.recording import RecordingError, kinect_like_frames
from kinegait.stages.source.azure_mkv import AzureMkvReader, AzureMkvSource, k4a_depth_intrinsics, write_azure_mkv

from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo


def calib_doc(params: list[float]) -> dict:
    return {"CalibrationInformation": {"Cameras": [
        {"Purpose": "CALIBRATION_CameraPurposePhotoVideo", "Intrinsics": {"ModelParameters": [0.0] * 14}},
        {"Purpose": "CALIBRATION_CameraPurposeDepth",
         "Intrinsics": {"ModelType": "CALIBRATION_LensDistortionModelBrownConrady", "ModelParameters": params}}]}}


# cx, cy, fx, fy, k1..k6, codx, cody, p2, p1 (normalised)
PARAMS = [0.5, 0.49, 0.49, 0.4925, 0.1, -0.2, 0.03, 0.0, 0.0, 0.0, 0.0, 0.0, -0.0005, 0.0002]


class TestAzureMkvContract(StageContractTests):
    stage_class = AzureMkvSource


def test_mode_specific_intrinsics_match_k4a_sdk() -> None:
    # A k4a SDK print-out of one device (normalised JSON values and the SDK's NFOV unbinned pixels).
    params = [0.5122697949409485, 0.49451231956481934, 0.4921168386936188, 0.4921667277812958, 3.1305770874023438,
              2.324939012527466, 0.1304156482219696, 3.458651542663574, 3.350114583969116, 0.6629416346549988, 0, 0,
              -0.0000511557373101823, 0.00008132171933539212]
    k, full = k4a_depth_intrinsics(calib_doc(params), "NFOV_UNBINNED", "x")
    assert (k.cx, k.cy, k.fx, k.fy) == pytest.approx((332.064270, 325.880615, 503.927643, 503.978729), abs=1e-4)
    assert (k.p1, k.p2) == pytest.approx((0.000081, -0.000051), abs=1e-6)
    assert full["k4"] == pytest.approx(3.458652, abs=1e-6)
    k2, _ = k4a_depth_intrinsics(calib_doc(params), "WFOV_2X2BINNED", "x")
    assert k2.cx == pytest.approx(0.5122697949409485 * 512 - 0.5)
    with pytest.raises(RecordingError, match="x: unknown depth mode 'FOO'"):
        k4a_depth_intrinsics(calib_doc(params), "FOO", "x")
    with pytest.raises(RecordingError, match="x: no depth camera"):
        k4a_depth_intrinsics({"CalibrationInformation": {"Cameras": []}}, "NFOV_UNBINNED", "x")


@pytest.mark.shared
def test_real_k4arecorder_file(shared_dir: Path, tmp_path: Path) -> None:
    d = shared_dir / "data" / "kinect" / "azure_pyk4a"
    mkv = d / "raw" / "recording.mkv"
    if not mkv.is_file():
        pytest.skip(f"{mkv} not found")
    ref = np.load(d / "azure_kinect_sample.npz")
    assert AzureMkvSource.accepts(str(mkv))
    with TrialStore.create(tmp_path / "a.zarr", TrialInfo(trial_id="a")) as store:
        AzureMkvSource().materialize(StageContext(trial=store.info), str(mkv), store)
    store = TrialStore.open(tmp_path / "a.zarr")
    f = store.read_frames(lazy=False)
    np.testing.assert_array_equal(f.depth, ref["depth_mm"])
    np.testing.assert_array_equal(f.ir, ref["ir"])
    start_offset_us = 336277  # K4A_START_OFFSET_NS of this file
    np.testing.assert_array_equal(f.timestamp_us, np.rint(ref["depth_time_s"] * 1e6).astype(np.int64) + start_offset_us)
    assert store.info.sensor == "azure-kinect" and store.info.mirrored is False
    assert (store.info.width, store.info.height) == (640, 576)
    assert store.info.frame_rate_hz == pytest.approx(float(ref["rate_hz"]))
    k = store.info.intrinsics
    assert 495 < k.fx < 515 and 300 < k.cx < 340  # NFOV unbinned depth camera
    assert store.root["recording"].attrs["details"]["depth_mode"] == "NFOV_UNBINNED"
    # The saturation fact the project relies on: IR 65535 => depth 0.
    assert np.all(f.depth[f.ir == 65535] == 0)


def make_mkv(tmp_path: Path, n: int = 4, *, ts: np.ndarray | None = None, calibration: bool = True,
             name: str = "rec.mkv") -> tuple[Path, np.ndarray, np.ndarray, np.ndarray]:
    ir, depth, _ = kinect_like_frames(n, seed=5, height=288, width=320)
    ir[:, 0, 0] = 4242
    ts = np.arange(n, dtype=np.int64) * 33_000 + 2000 if ts is None else ts
    p = write_azure_mkv(tmp_path / name, ir, depth, ts, calibration=calib_doc(PARAMS) if calibration else None,
                        depth_mode="NFOV_2X2BINNED", start_offset_ns=7_000_000)
    return p, ir, depth, ts


def materialize(src: Path, out: Path, **config) -> TrialStore:
    with TrialStore.create(out, TrialInfo(trial_id="t")) as store:
        AzureMkvSource(config).materialize(StageContext(trial=store.info), str(src), store)
    return TrialStore.open(out)


def test_self_written_mkv_round_trip(tmp_path: Path) -> None:
    src, ir, depth, ts = make_mkv(tmp_path)
    store = materialize(src, tmp_path / "t.zarr")
    f = store.read_frames(lazy=False)
    np.testing.assert_array_equal(f.ir, ir)
    np.testing.assert_array_equal(f.depth, depth)
    np.testing.assert_array_equal(f.timestamp_us, ts + 7000)
    k = store.info.intrinsics
    assert (k.cx, k.cy, k.fx, k.fy) == pytest.approx((0.5 * 512 - 0.5 - 96, 0.49 * 512 - 0.5 - 90, 0.49 * 512,
                                                      0.4925 * 512))
    assert (k.k1, k.p1, k.p2) == pytest.approx((0.1, 0.0002, -0.0005))
    assert store.info.frame_rate_hz == pytest.approx(30.0)
    assert store.root["recording"].attrs["n_dropped"] == 0


def test_dropped_frames_from_timestamps(tmp_path: Path) -> None:
    ts = np.array([0, 33_000, 133_000, 167_000], dtype=np.int64)  # two captures missing
    src, _ir, _, _ = make_mkv(tmp_path, ts=ts)
    store = materialize(src, tmp_path / "t.zarr")
    rec = store.root["recording"]
    np.testing.assert_array_equal(rec["frame_number"][...], [0, 1, 4, 5])
    assert rec.attrs["dropped_ranges"] == [[2, 3]]


def test_calibration_file_option_and_missing_attachment(tmp_path: Path) -> None:
    import json

    src, *_ = make_mkv(tmp_path, calibration=False)
    with pytest.raises(RecordingError, match=r"rec\.mkv: no calibration\.json attachment"):
        materialize(src, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(calib_doc(PARAMS)))
    store = materialize(src, tmp_path / "t.zarr", calibration=str(cal))
    assert store.info.intrinsics.fx == pytest.approx(0.49 * 512)
    cal.write_text("{broken")
    with pytest.raises(RecordingError, match=r"calibration\.json: cannot read calibration JSON"):
        materialize(src, tmp_path / "u.zarr", calibration=str(cal))


def test_truncated_mkv_never_publishes_store(tmp_path: Path) -> None:
    src, *_ = make_mkv(tmp_path, n=6)
    data = src.read_bytes()
    src.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(RecordingError, match=r"rec\.mkv"):
        materialize(src, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_not_a_recording(tmp_path: Path) -> None:
    p = tmp_path / "x.mkv"
    p.write_bytes(b"\x1a\x45\xdf\xa3garbage" * 10)
    assert AzureMkvReader.accepts(p)
    with pytest.raises(RecordingError, match=r"x\.mkv: (cannot open as Matroska|truncated or not Matroska)"):
        _ = AzureMkvReader(p).meta
    (tmp_path / "y.mkv").write_text("text")
    assert not AzureMkvReader.accepts(tmp_path / "y.mkv")


def test_missing_ir_track(tmp_path: Path) -> None:
    import av

    p = tmp_path / "depth_only.mkv"
    with av.open(str(p), "w", format="matroska") as oc:
        s = oc.add_stream("ffv1", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "gray16le"
        s.metadata["title"] = "DEPTH"
        f = av.VideoFrame.from_ndarray(np.zeros((48, 64), np.uint16), format="gray16le")
        for pkt in s.encode(f):
            oc.mux(pkt)
        for pkt in s.encode():
            oc.mux(pkt)
    with pytest.raises(RecordingError, match=r"depth_only\.mkv: no IR track"):
        _ = AzureMkvReader(p).meta
