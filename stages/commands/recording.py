"""CLI commands ``kinegait import`` (any recording -> trial store) and ``kinegait record`` (live / replay).

Both write through :meth:`kinegait.store.TrialStore.create`: the store is built under a
temporary name and published only when complete, so a corrupt or truncated input (or an
interrupted capture) never leaves a store that looks complete.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn, TypeGuard

import typer

from kinegait.hashing import path_fingerprint
from kinegait.store import StoreError, TrialStore
from kinegait.trial import TrialInfo


def _fail(msg: str, code: int) -> NoReturn:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _is_depth_pipeline(name: str) -> TypeGuard[Literal["cpu", "opengl", "opencl", "cuda"]]:
    """``name`` is a libfreenect2 depth pipeline (Freenect2Device's ``pipeline``)."""
    return name in ("cpu", "opengl", "opencl", "cuda")


def _check_out(out: Path, overwrite: bool, src: Path | None = None) -> None:
    if src is not None and src.exists():
        a, b = src.resolve(), out.resolve()
        # OUT is SRC or holds it; or inside a trial store SRC (a store in a store's zarr group). A store
        # kept inside the frame folder it was imported from is fine.
        if a == b or b in a.parents:
            # a trial store imported onto itself kept its frames and lost its products and truth/
            _fail(f"{out}: is the recording being imported{' (or holds it)' if a != b else ''}; give another OUT", 2)
        if a in b.parents and TrialStore.is_store(src):
            _fail(f"{out}: lies inside the trial store being imported ({src}); give an OUT outside it", 2)
    if out.exists() and not overwrite:
        _fail(f"{out}: already exists (use --overwrite)", 2)
    if out.exists() and not TrialStore.is_store(out):
        # --overwrite replaced any folder or file: a folder of the user's, or the recording itself
        # (`import rec.zarr rec.zarr --overwrite` with rec.zarr a frame directory) was lost
        _fail(f"{out}: exists and is not a trial store; --overwrite replaces trial stores only", 2)
    if out.suffix != ".zarr":
        _fail(f"{out}: a trial store path must end in .zarr", 2)


def _summary(out: Path, attrs: dict[str, Any]) -> str:
    store = TrialStore.open(out)
    i = store.info
    skipped = int(attrs.get("same_slot_pairs") or 0)
    details = attrs.get("details") or {}
    shift = int(details.get("timestamp_shift_us") or 0)
    return (f"wrote {out}: {store.n_frames} frames ({attrs.get('format')}), {i.width}x{i.height} at "
            f"{i.frame_rate_hz:g} Hz, {attrs.get('n_dropped', 0)} dropped, mirrored={i.mirrored}"
            + (f"; {skipped} IR/depth pair(s) skipped: their stamps fell in an earlier pair's frame slot "
               "(jittery stamps; recording/same_slot_pairs)" if skipped else "")
            + (f"; timestamps shifted by +{shift} us: the recording's clock starts below zero "
               "(recording/details)" if shift else ""))


def _ids(meta: Any, out: Path, trial_id: str | None, subject_id: str | None) -> tuple[str, str]:
    """Trial and subject ids of a new store: as given, else the recording's own (a trial store's),
    else OUT's name and 'unknown'."""
    return (trial_id or meta.trial_id or out.name.split(".")[0], subject_id or meta.subject_id or "unknown")


def import_recording(src: Path, out: Path, *, fmt: str = "auto", trial_id: str | None = None,
                     subject_id: str | None = None, overwrite: bool = False, unmirror: bool = False,
                     options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Import recording ``src`` into a new trial store ``out``; returns the ``recording/`` attributes.

    ``trial_id`` / ``subject_id`` default to the recording's own (an input trial store's), else
    OUT's name and ``unknown``."""
    from kinegait.stages.common.recording import reader_counts, write_recording
    from kinegait.stages.source.recording import open_recording

    reader = open_recording(src, fmt, **(options or {}))  # type: ignore[arg-type]
    source = {"plugin": "import", "format": reader.format, "input": str(src), "fingerprint": path_fingerprint(src)}
    tid, sid = _ids(reader.meta, out, trial_id, subject_id)
    info = TrialInfo(trial_id=tid, subject_id=sid, source=source)
    with reader, TrialStore.create(out, info, overwrite=overwrite) as store:
        attrs = write_recording(reader, store, unmirror=unmirror)
        counts = reader_counts(reader)
        attrs.update(counts)
        store.group("recording").attrs.update(counts)
    return attrs


def register(app: typer.Typer) -> None:
    """Add ``kinegait import``."""

    @app.command("import")
    def import_cmd(
        src: Annotated[Path, typer.Argument(help="recording: frame directory, ROS .bag / ROS 2 bag folder, "
                                                 "Azure Kinect .mkv, or a trial store")],
        out: Annotated[Path, typer.Argument(help="trial store to create (OUT.zarr)")],
        fmt: Annotated[str, typer.Option("--format", help="auto, frame-dir, rosbag, azure-mkv, trial-store")] = "auto",
        trial_id: Annotated[str | None, typer.Option(help="trial id (default: a trial store's own, else OUT's "
                                                          "name)")] = None,
        subject: Annotated[str | None, typer.Option(help="subject id (default: a trial store's own, else "
                                                         "unknown)")] = None,
        overwrite: Annotated[bool, typer.Option(help="replace an existing store")] = False,
        unmirror: Annotated[bool, typer.Option(help="flip mirrored recordings back (cx -> W-1-cx)")] = False,
        base_topic: Annotated[str, typer.Option(help="ROS bags: kinect2_bridge topic prefix")] = "/kinect2/sd",
        depth_topic: Annotated[str, typer.Option(help="ROS bags: auto, image_depth or image_depth_rect")] = "auto",
        calibration: Annotated[Path | None, typer.Option(help="Azure MKV: calibration.json instead of the "
                                                              "attachment")] = None,
    ) -> None:
        """Import a Kinect recording (format auto-detected) into a trial store."""
        from kinegait.stages.common.recording import RecordingError
        from kinegait.stages.source.recording import FORMATS

        if fmt != "auto" and fmt not in FORMATS:
            _fail(f"--format {fmt!r}: expected auto or one of {', '.join(FORMATS)}", 2)
        if depth_topic not in ("auto", "image_depth", "image_depth_rect"):
            _fail(f"--depth-topic {depth_topic!r}: expected auto, image_depth or image_depth_rect", 2)
        if not src.exists():
            _fail(f"{src}: no such file or directory", 2)
        _check_out(out, overwrite, src)
        if calibration is not None:
            from kinegait.stages.source.recording import detect_format

            found = fmt if fmt != "auto" else detect_format(src)
            if found is not None and found != "azure-mkv":  # the other readers take their calibration from the file
                _fail(f"--calibration {calibration}: only Azure Kinect MKV recordings take a calibration file; "
                      f"{src} is a {found} recording", 2)
        try:
            attrs = import_recording(src, out, fmt=fmt, trial_id=trial_id, subject_id=subject, overwrite=overwrite,
                                     unmirror=unmirror, options={"base_topic": base_topic, "depth_topic": depth_topic,
                                                                 "calibration": calibration})
        except (RecordingError, StoreError) as exc:
            _fail(str(exc), 1)
        except OSError as exc:  # an unwritable OUT (or an unreadable input file): was a traceback
            _fail(f"cannot import {src} into {out}: {exc.filename or out}: {exc.strerror or exc}", 1)
        typer.echo(_summary(out, attrs))


def register_record(app: typer.Typer) -> None:
    """Add ``kinegait record`` (Kinect v2 through libfreenect2, or ``--replay`` of a recording)."""

    @app.command("record")
    def record_cmd(
        out: Annotated[Path, typer.Argument(help="trial store to create (OUT.zarr)")],
        duration_s: Annotated[float, typer.Option(
            help="capture length, s of wall-clock time (a replay at --speed 0 covers more: use --frames; "
                 "0 = until --frames or Ctrl-C)")] = 10.0,
        frames: Annotated[int, typer.Option(help="stop after this many frames (0 = no limit)")] = 0,
        serial: Annotated[str, typer.Option(help="Kinect serial number (default: the first device)")] = "",
        pipeline: Annotated[str, typer.Option(help="libfreenect2 depth pipeline: cpu, opengl, opencl, cuda")] = "cpu",
        queue_size: Annotated[int, typer.Option(help="frames buffered between device thread and writer")] = 64,
        replay: Annotated[Path | None, typer.Option(help="replay this recording instead of a device")] = None,
        speed: Annotated[float, typer.Option(help="replay speed factor (1 = recorded rate, 0 = max)")] = 1.0,
        trial_id: Annotated[str | None, typer.Option(help="trial id (default: a replayed trial store's own, "
                                                          "else OUT's name)")] = None,
        subject: Annotated[str | None, typer.Option(help="subject id (default: a replayed trial store's own, "
                                                         "else unknown)")] = None,
        overwrite: Annotated[bool, typer.Option(help="replace an existing store")] = False,
    ) -> None:
        """Capture IR + depth into a trial store (live Kinect v2, or a replayed recording)."""
        from kinegait.stages.common.capture import CaptureError, capture_to_store
        from kinegait.stages.common.recording import RecordingError

        _check_out(out, overwrite, replay)
        if not _is_depth_pipeline(pipeline):
            _fail(f"--pipeline {pipeline!r}: expected cpu, opengl, opencl or cuda", 2)
        if queue_size < 1 or duration_s < 0 or frames < 0 or speed < 0:
            _fail("--queue-size must be >= 1; --duration-s, --frames and --speed must be >= 0", 2)
        try:
            if replay is not None:
                from kinegait.stages.source.recording import open_recording
                from kinegait.stages.source.replay import ReplayDevice

                reader = open_recording(replay)
                device: Any = ReplayDevice(reader, speed=speed)
                source = {"plugin": "record", "replay": str(replay), "speed": speed}
                tid, sid = _ids(reader.meta, out, trial_id, subject)
            else:
                from kinegait.stages.source.kinect_live import Freenect2Device

                device = Freenect2Device(serial=serial or None, pipeline=pipeline)
                source = {"plugin": "record", "device": "kinect-v2", "serial": serial}
                tid, sid = trial_id or out.name.split(".")[0], subject or "unknown"
            info = TrialInfo(trial_id=tid, subject_id=sid, source=source)
            with TrialStore.create(out, info, overwrite=overwrite) as store:
                attrs = capture_to_store(device, store, max_frames=frames or None, duration_s=duration_s or None,
                                         queue_size=queue_size, progress=sys.stderr.isatty())
        except (CaptureError, RecordingError, StoreError) as exc:
            _fail(str(exc), 1)
        except KeyboardInterrupt:
            _fail("interrupted: nothing written", 130)
        typer.echo(_summary(out, attrs) + f"; {attrs['n_dropped_queue']} lost in the queue, "
                   f"{attrs['achieved_rate_hz']:.1f} frames/s written")


__all__ = ["import_recording", "register", "register_record"]
