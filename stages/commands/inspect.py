"""``kinegait inspect TRIAL.zarr --frame N --png out.png``: look at a frame with its markers.

IR (left, scaled like the Kinect SDK's InfraredBasics sample: 0.08 full-scale scene average x 3 SD,
i.e. displayed as min(1, ir / (0.24 x 65535)) with a gamma for the dark scene) and depth (right,
0.5-4.5 m colour map, invalid = black) side by side, with

* truth markers (simulated stores): circles, green = visible, red = occluded, grey = outside view;
  distractors as small grey squares;
* ``Blobs`` products: cyan crosses (``centroid_px``);
* ``Markers`` products: yellow crosses with labels (``centroid_px``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer


def _products(store: Any, frame: int) -> tuple[list[tuple[str, np.ndarray]], list[tuple[str, list[str], np.ndarray]]]:
    """((node, Blobs centroids) per node, (node, labels, Markers centroids) per node) at ``frame``."""
    import zarr

    from kinegait.artifacts import Blobs, Markers

    blobs: list[tuple[str, np.ndarray]] = []
    markers: list[tuple[str, list[str], np.ndarray]] = []
    for node in store.nodes():
        if store.provenance(node) is None:
            continue
        g = zarr.open_group(str(store.path / "products" / node), mode="r", use_consolidated=False)
        for port in g.group_keys():
            kind = g[port].attrs.get("artifact")
            fr = range(frame, frame + 1)
            if kind == Blobs.type_name:
                b = store.read_product(node, port, Blobs, frames=fr)
                blobs.append((node, np.asarray(b.centroid_px[0])))
            elif kind == Markers.type_name:
                m = store.read_product(node, port, Markers, frames=fr)
                if m.frame == "camera":
                    markers.append((node, list(m.labels), np.asarray(m.centroid_px[0])))
    return blobs, markers


def found_in_frame(blobs: list[tuple[str, np.ndarray]], markers: list[tuple[str, list[str], np.ndarray]],
                   frame: int) -> str:
    """What the drawing of ``frame`` shows of its products (:func:`_products`), as a sentence: the
    picture of a recording with nothing found (the Azure Kinect sample, a mug) looked like one whose
    pipeline had not run."""
    if not blobs and not markers:
        return "no detect or identify products to draw yet (run a pipeline on the store first)"
    counts = [f"{int(np.isfinite(c[:, 0]).sum())} blob(s) from {node}" for node, c in blobs]
    counts += [f"{int(np.isfinite(c[:, 0]).sum())} labelled marker(s) from {node}" for node, _labels, c in markers]
    return f"frame {frame}: " + ", ".join(counts)


def render_inspection(store_path: Path, frame: int, scale: int = 2) -> tuple[np.ndarray, str]:
    """The inspection image (BGR uint8) of ``frame`` of a trial store, and what it shows
    (:func:`found_in_frame`)."""
    import cv2
    from kinegait.stages.common.zarr_nodes import array_at, group_at, list_attr, read_array

    from kinegait.store import StoreError, TrialStore

    store = TrialStore.open(store_path)
    n = store.n_frames
    if n == 0:  # a motion-capture store ("0..-1" said nothing)
        raise StoreError(f"{store_path}: no IR / depth frames to draw (a store of marker trajectories only, "
                         "e.g. imported from motion capture, or a recording stopped before its first frame)")
    if not 0 <= frame < n:
        raise StoreError(f"{store_path}: frame {frame} out of range (the store has {n} frames, 0..{n - 1})")
    fr = store.read_frames(range(frame, frame + 1))
    ir = np.asarray(fr.ir[0], np.float64)
    depth = np.asarray(fr.depth[0], np.float64)
    vis_ir = np.clip(ir / (0.24 * 65535.0), 0.0, 1.0) ** 0.5
    ir8 = (vis_ir * 255).astype(np.uint8)
    d = np.clip((depth - 500.0) / 4000.0, 0.0, 1.0)
    d8 = cv2.applyColorMap((255 - d * 255).astype(np.uint8), cv2.COLORMAP_JET)
    d8[depth == 0] = 0
    left = cv2.cvtColor(ir8, cv2.COLOR_GRAY2BGR)
    _h, w = ir.shape
    img = np.hstack([left, d8])
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    def pt(u: float, v: float, off: int) -> tuple[int, int]:
        return round((u + 0.5 + off) * scale - 0.5), round((v + 0.5) * scale - 0.5)

    font = cv2.FONT_HERSHEY_SIMPLEX
    if "truth" in store.root:
        g = group_at(store.root, "truth")
        truth_labels = [str(name) for name in list_attr(g, "labels", [])]
        px = np.asarray(array_at(g, "marker_px")[frame])
        vis = np.asarray(array_at(g, "visibility")[frame])
        colours = {0: (0, 255, 0), 1: (0, 0, 255), 2: (160, 160, 160)}
        for k, (u, v) in enumerate(px):
            if not np.isfinite(u):
                continue
            for off in (0, w):
                cv2.circle(img, pt(u, v, off), 5 * scale, colours.get(int(vis[k]), (160, 160, 160)), 1)
            if k < len(truth_labels):
                cv2.putText(img, truth_labels[k], pt(u + 6, v - 4, 0), font, 0.3 * scale, colours.get(int(vis[k]), (160, 160, 160)), 1)
        if "distractor_px" in g:
            for u, v in read_array(g, "distractor_px"):
                if np.isfinite(u):
                    for off in (0, w):
                        c = pt(u, v, off)
                        cv2.rectangle(img, (c[0] - 4 * scale, c[1] - 4 * scale), (c[0] + 4 * scale, c[1] + 4 * scale), (160, 160, 160), 1)
    blobs, markers = _products(store, frame)
    for _node, cen in blobs:
        for u, v in cen:
            if np.isfinite(u):
                for off in (0, w):
                    cv2.drawMarker(img, pt(u, v, off), (255, 255, 0), cv2.MARKER_CROSS, 4 * scale, 1)
    for _node, labels, cen in markers:
        for lab, (u, v) in zip(labels, cen, strict=False):
            if np.isfinite(u):
                for off in (0, w):
                    cv2.drawMarker(img, pt(u, v, off), (0, 255, 255), cv2.MARKER_TILTED_CROSS, 5 * scale, 1)
                cv2.putText(img, lab, pt(u + 6, v + 10, 0), font, 0.3 * scale, (0, 255, 255), 1)
    ts = int(fr.timestamp_us[0])
    cv2.putText(img, f"{store_path.name} frame {frame}/{n - 1}  t={ts / 1e6:.3f} s", (6, 14 * scale // 2 + 6), font,
                0.35 * scale, (255, 255, 255), 1)
    return _with_legend(img, scale, "truth" in store.root), found_in_frame(blobs, markers, frame)


#: (colour BGR, symbol, meaning) of the marks drawn on the frame.
LEGEND = [((0, 255, 255), "x", "labelled marker (identify) + label"), ((255, 255, 0), "+", "detected blob (detect)"),
          ((0, 255, 0), "o", "truth: visible marker"), ((0, 0, 255), "o", "truth: occluded marker"),
          ((160, 160, 160), "o", "truth: out of view / distractor (square)")]


def _with_legend(img: np.ndarray, scale: int, truth: bool) -> np.ndarray:
    """``img`` with a legend band below it explaining the colours (truth rows only with truth)."""
    import cv2

    rows = LEGEND if truth else LEGEND[:2]
    line = 9 * scale
    band = np.zeros((line * len(rows) + 4 * scale, img.shape[1], 3), np.uint8)
    for i, (colour, symbol, text) in enumerate(rows):
        y = line * (i + 1)
        cv2.putText(band, f"{symbol}  {text}", (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.3 * scale, colour, 1)
    return np.vstack([img, band])


def register(app: typer.Typer) -> None:
    """Add ``kinegait inspect``."""

    @app.command("inspect")
    def inspect_cmd(
        trial: Annotated[Path, typer.Argument(help="trial store (TRIAL.zarr)")],
        frame: Annotated[int, typer.Option("--frame", help="frame index (0-based)")] = 0,
        png: Annotated[Path, typer.Option("--png", help="PNG file to write")] = Path("inspect.png"),
        scale: Annotated[int, typer.Option(min=1, max=4, help="pixel magnification")] = 2,
    ) -> None:
        """Write IR and depth side by side with truth markers, blobs and labelled markers drawn."""
        import cv2

        from kinegait.store import StoreError, TrialStore

        if not trial.exists():
            typer.echo(f"error: {trial}: no such file or directory", err=True)
            raise typer.Exit(2)
        if not TrialStore.is_store(trial):
            # a recording (frame folder, bag, MKV) is drawn after `kinegait import` makes it a store
            store = trial.with_name(f"{trial.stem}-import.zarr" if trial.suffix == ".zarr" else f"{trial.name}.zarr")
            typer.echo(f"error: {trial}: not a kinegait trial store (a recording? 'kinegait import {trial} "
                       f"{store}' makes one)", err=True)
            raise typer.Exit(2)
        if png.is_dir():  # os.replace onto a folder raised IsADirectoryError and left the .tmp.png
            typer.echo(f"error: --png {png}: is a folder, expected a PNG file to write (e.g. {png / 'frame.png'})",
                       err=True)
            raise typer.Exit(2)
        if png.suffix.lower() != ".png":  # cv2 picks the encoder by the name; the temp file is .png
            typer.echo(f"error: --png {png}: expected a file name ending in .png", err=True)
            raise typer.Exit(2)
        try:
            img, found = render_inspection(trial, frame, scale)
        except StoreError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        png.parent.mkdir(parents=True, exist_ok=True)
        tmp = png.with_name(png.name + ".tmp.png")
        try:
            if not cv2.imwrite(str(tmp), img):
                typer.echo(f"error: {png}: could not write the PNG", err=True)
                raise typer.Exit(1)
            tmp.replace(png)
        except OSError as exc:
            typer.echo(f"error: {png}: could not write the PNG: {exc}", err=True)
            raise typer.Exit(1) from None
        finally:
            tmp.unlink(missing_ok=True)
        typer.echo(f"wrote {png}: {found}")
