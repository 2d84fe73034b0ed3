"""Trial stores: one trial = one zarr v3 group on disk (layout: ``data_schema/trial_store.md``).

Crash safety: every product (and every freshly created store) is written under a temporary
directory beside the store and moved into place only when complete, with its provenance
written last. A product directory without provenance is never taken for complete.
"""

from __future__ import annotations

import errno
import itertools
import json
import os
import shutil
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, overload

import numpy as np
import zarr
import zarr.codecs
from pydantic import ValidationError

from kinegait import smallzarr
from kinegait.artifacts import Artifact, Frames, artifact_types
from kinegait.errors import StoreError
from kinegait.framereader import FrameStack, local_chunk_dir
from kinegait.hashing import ArrayHasher
from kinegait.trial import STORE_FORMAT, STORE_VERSION, TrialInfo, trial_fact_problems

if TYPE_CHECKING:
    from zarr.core.array_spec import ArrayConfigParams

A = TypeVar("A", bound=Artifact)

#: zarr's group access modes (read, read/write, append, create, create-new).
AccessMode = Literal["r", "r+", "a", "w", "w-"]

#: Frames per zarr chunk of the raw frame arrays (see benchmarks/store_codec.py).
FRAME_CHUNK = 32
#: Lossless codec of frame arrays, chosen by benchmarks/store_codec.py.
FRAME_CODEC = {"cname": "lz4", "clevel": 5, "shuffle": "bitshuffle"}
TMP_DIRNAME = ".kinegait-tmp"


def frame_compressor() -> zarr.codecs.BloscCodec:
    return zarr.codecs.BloscCodec(**FRAME_CODEC)  # type: ignore[arg-type]


def _tmp_root(path: Path) -> Path:
    # Beside the store, not inside it: zarr would list a foreign folder as a broken child.
    return path.parent / TMP_DIRNAME


def remove_empty_tmp_dir(folder: Path) -> None:
    """Remove the temporary folder of the stores in ``folder`` if nothing is in it (QA: empty
    ``.kinegait-tmp/`` folders were left after imports and runs). Another writer that is about
    to use it recreates it: every writer makes its directories with ``parents=True``."""
    try:
        (folder / TMP_DIRNAME).rmdir()
    except FileNotFoundError:
        pass
    except OSError as exc:
        if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):  # in use: another product is being written
            raise


def _replace_dir(tmp: Path, final: Path) -> None:
    """Move ``tmp`` to ``final``; an existing ``final`` is removed only after ``tmp`` is complete."""
    final.parent.mkdir(parents=True, exist_ok=True)
    trash = None
    if final.exists():
        trash = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(final, trash)
    os.replace(tmp, final)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


#: Frame-wise product arrays above this many bytes per frame (image stacks) go through
#: zarr-python with the frame codec; smaller ones through :mod:`kinegait.smallzarr`.
BIG_FRAME_BYTES = 64 * 1024


def _is_big(arr: np.ndarray, framewise: bool) -> bool:
    return framewise and arr.ndim >= 1 and arr.dtype.itemsize * int(np.prod(arr.shape[1:])) > BIG_FRAME_BYTES


def write_artifact(path: Path, port: str, art: Artifact, *, frame_chunk: int = 256,
                   n_frames: int | None = None, region: range | None = None) -> None:
    """Write ``art`` as the zarr v3 group ``path/port``, one array per array field.

    With ``region`` (a frame range), only that slice of the frame-wise arrays is written, into
    arrays of ``n_frames`` frames (chunk tasks of one node write disjoint, chunk-aligned ranges).
    ``path`` is a product's private temporary directory (:class:`ProductWriter`), published
    whole, so files inside it are written in place.
    """
    sub = path / port
    if region is None or region.start == 0:
        smallzarr.write_group(sub, {"artifact": art.type_name, "fields": art.attrs_json()}, atomic=False)
    else:
        sub.mkdir(parents=True, exist_ok=True)
    for name, spec in art.array_specs().items():
        arr = np.asarray(getattr(art, name))
        if spec.framewise and region is not None:
            total = n_frames if n_frames is not None else arr.shape[0]
            shape, offset = (total, *arr.shape[1:]), region.start
        elif region is None or region.start == 0:
            shape, offset = arr.shape, 0
        else:
            continue  # trial-wise arrays of a frame-wise node: written by its first chunk
        if spec.framewise:
            chunks = (max(1, min(frame_chunk, shape[0] or 1) if region is None else frame_chunk),
                      *(max(1, s) for s in shape[1:]))
        else:
            chunks = tuple(max(1, s) for s in shape)
        if _is_big(arr, spec.framewise):
            _write_big(sub, name, arr, shape, chunks, spec.dims, offset)
        else:
            smallzarr.write_array(sub / name, arr, chunks, spec.dims, shape=shape, frame_offset=offset)


def _write_big(sub: Path, name: str, arr: np.ndarray, shape: tuple[int, ...], chunks: tuple[int, ...],
               dims: tuple[str, ...], offset: int) -> None:
    g = zarr.open_group(str(sub), mode="a", zarr_format=3)
    if name in g:
        target = g[name]
        if not isinstance(target, zarr.Array):
            raise StoreError(f"{sub / name}: is a zarr group, expected the array {name!r}")
        if target.shape != shape:
            raise StoreError(f"{sub / name}: shape {target.shape} differs from {shape}")
    else:
        target = g.create_array(name, shape=shape, dtype=arr.dtype, chunks=chunks, dimension_names=dims,
                                compressors=frame_compressor(), fill_value=_fill(arr.dtype))
    if arr.size:
        target[offset:offset + arr.shape[0]] = arr


def _fill(dtype: np.dtype) -> Any:
    if np.issubdtype(dtype, np.floating):
        return float("nan")
    if dtype == np.bool_:
        return False
    return 0


def missing_chunks(arr: zarr.Array) -> list[str]:
    """Chunk files of a local frame array that should exist and do not (frames are written with
    every chunk, :class:`FramesWriter`); empty for other stores."""
    root = local_chunk_dir(arr)
    if root is None or arr.size == 0:
        return []
    grid = [range(-(-n // c)) for n, c in zip(arr.shape, arr.chunks, strict=True)]
    files = (root / arr.metadata.encode_chunk_key(ix) for ix in itertools.product(*grid))
    return [str(f) for f in files if not f.is_file()]


@overload
def read_artifact(path: Path, port: str, expected: type[A], frames: range | None = None,
                  lazy: bool = False) -> A: ...
@overload
def read_artifact(path: Path, port: str, expected: None = None, frames: range | None = None,
                  lazy: bool = False) -> Artifact: ...
def read_artifact(path: Path, port: str, expected: type[Artifact] | None = None,
                  frames: range | None = None, lazy: bool = False) -> Artifact:
    """Read group ``path/port`` as its artifact type (optionally a frame slice).

    With ``lazy``, big frame-wise arrays that allow it stay zarr arrays (read when sliced).
    """
    sub = path / port
    if not (sub / "zarr.json").is_file():
        raise StoreError(f"{path}: no port {port!r}")
    try:
        attrs = smallzarr.read_group_attrs(sub)
    except (OSError, ValueError) as exc:
        raise StoreError(f"{sub / 'zarr.json'}: unreadable group metadata: {exc}") from exc
    type_name = attrs.get("artifact")
    cls = artifact_types().get(type_name)  # type: ignore[arg-type]
    if cls is None:
        raise StoreError(f"{sub}: unknown artifact type {type_name!r}")
    if expected is not None and not issubclass(cls, expected):
        raise StoreError(f"{sub}: holds {type_name}, expected {expected.type_name}")
    values: dict[str, Any] = dict(attrs.get("fields", {}))
    for name, spec in cls.array_specs().items():
        apath = sub / name
        if not (apath / "zarr.json").is_file():
            raise StoreError(f"{sub}: array {name!r} of {type_name} is missing")
        want = frames if spec.framewise else None
        arr: Any  # numpy, or a zarr array read when sliced (lazy)
        try:
            arr = None if (spec.framewise and lazy and spec.lazy_ok and frames is None) else \
                smallzarr.read_array(apath, want)
        except Exception as exc:  # a decoder's bare message ("invalid input data") names no file
            raise StoreError(f"{apath}: cannot read array {name!r} of {type_name} ({type(exc).__name__}: {exc}); "
                             "the product is damaged: rerun its node with --from") from exc
        if arr is None:
            z = zarr.open_array(str(apath), mode="r")
            if want is not None:
                arr = z[want.start:want.stop]
            elif spec.framewise and lazy and spec.lazy_ok:
                arr = z
            else:
                arr = z[...]
        values[name] = arr
    return cls(**values)


class TrialStore:
    """A trial's zarr group: raw ``frames/``, ``truth/``, per-node ``products/``."""

    def __init__(self, path: str | os.PathLike[str], root: zarr.Group | None, info: TrialInfo,
                 mode: AccessMode = "r") -> None:
        self.path = Path(path)
        self._root = root
        self._mode = mode
        self.info = info

    @property
    def root(self) -> zarr.Group:
        """The store's zarr root group, opened on first use (most tasks never need it)."""
        if self._root is None:
            try:
                self._root = zarr.open_group(str(self.path), mode=self._mode, use_consolidated=False)
            except Exception as exc:  # zarr raises several types for a corrupt group
                raise StoreError(f"{self.path / 'zarr.json'}: cannot open zarr group: {exc}") from exc
        return self._root

    @root.setter
    def root(self, value: zarr.Group) -> None:
        self._root = value

    def _json(self, *parts: str) -> dict[str, Any] | None:
        f = self.path.joinpath(*parts, "zarr.json")
        try:
            return json.loads(f.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            raise StoreError(f"{f}: unreadable zarr metadata: {exc}") from exc

    # ---------------------------------------------------------------- opening and creating
    @staticmethod
    def is_store(path: str | os.PathLike[str]) -> bool:
        p = Path(path) / "zarr.json"
        if not p.is_file():
            return False
        try:
            meta = json.loads(p.read_text())
        except (OSError, ValueError):
            return False
        return meta.get("attributes", {}).get("kinegait", {}).get("format") == STORE_FORMAT

    @classmethod
    def open(cls, path: str | os.PathLike[str], mode: AccessMode = "r") -> TrialStore:
        p = Path(path)
        meta_file = p / "zarr.json"
        if not meta_file.is_file():
            raise StoreError(f"{p}: not a trial store (no zarr.json)")
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, ValueError) as exc:
            raise StoreError(f"{meta_file}: cannot open zarr group: {exc}") from exc
        if not isinstance(meta, dict) or meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
            raise StoreError(f"{meta_file}: cannot open zarr group: not zarr v3 group metadata")
        attrs = (meta.get("attributes") or {}).get("kinegait")
        if not isinstance(attrs, dict) or attrs.get("format") != STORE_FORMAT:
            raise StoreError(f"{meta_file}: not a kinegait trial store (attribute 'kinegait.format' missing)")
        version = attrs.get("format_version", 0)
        if not isinstance(version, int) or isinstance(version, bool):
            raise StoreError(f"{meta_file}: attribute kinegait.format_version: {version!r}, expected an integer")
        if version > STORE_VERSION:
            raise StoreError(f"{meta_file}: store format {version} is newer than {STORE_VERSION}")
        try:
            info = TrialInfo.model_validate(attrs)
        except ValidationError as exc:
            bad = exc.errors()[0]
            key = ".".join(["kinegait", *(str(x) for x in bad["loc"])])
            more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
            if bad.get("type") == "missing":  # its "input" is the whole attribute dict
                raise StoreError(f"{meta_file}: attribute {key} is missing{more}") from exc
            raise StoreError(f"{meta_file}: attribute {key}: {bad['msg']}, got {bad.get('input')!r}{more}") from exc
        except Exception as exc:
            raise StoreError(f"{meta_file}: invalid trial attributes: {exc}") from exc
        problems = trial_fact_problems(info)
        if problems:
            # stages divide by and project with these: a silent run with wrong figures, or an overflow
            # or undistortion error stages later that named no file
            key, why = problems[0]
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            raise StoreError(f"{meta_file}: attribute kinegait.{key}: {why}{more}")
        if "intrinsics" not in attrs and (p / "frames").is_dir():
            # every writer stores them; without them the stages would silently project with the factory defaults
            raise StoreError(f"{meta_file}: attribute kinegait.intrinsics is missing (a store with frames needs its "
                             "camera's intrinsics: fx, fy, cx, cy in px, k1-k3, p1, p2)")
        store = cls(p, None, info, mode)
        if mode != "r":
            store.root  # noqa: B018 - writers open (and check) the group now
        return store

    @classmethod
    @contextmanager
    def create(cls, path: str | os.PathLike[str], info: TrialInfo, *, overwrite: bool = False,
               keep_products_of: TrialStore | None = None) -> Iterator[TrialStore]:
        """Create a store under a temporary name; publish it at ``path`` when the block ends.

        If the block raises, nothing is published and an existing store at ``path`` is untouched.
        """
        final = Path(path)
        if final.exists() and not overwrite:
            raise StoreError(f"{final}: already exists (use overwrite)")
        if final.exists() and not cls.is_store(final):
            # overwrite replaces a trial store, never a user's folder or a recording that is not one
            raise StoreError(f"{final}: exists and is not a trial store; not replaced")
        tmp_root = _tmp_root(final)
        tmp_root.mkdir(parents=True, exist_ok=True)
        tmp = tmp_root / f"{final.name}.new-{uuid.uuid4().hex[:8]}"
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs["kinegait"] = info.model_dump(mode="json")
        store = cls(tmp, root, info, "r+")
        try:
            yield store
            store._finish_frames()
            problems = trial_fact_problems(store.info)
            if problems:
                # the readers name the file a bad fact came from; this keeps any other writer's out of
                # --out, where a later run found a store it could not open
                key, why = problems[0]
                raise StoreError(f"{final}: not written: trial fact {key}: {why}")
            old = keep_products_of
            if old is not None and old.frames_key and old.frames_key == store.frames_key:
                # Same raw data: the products stay valid, carry them over.
                if (old.path / "products").exists():
                    shutil.copytree(old.path / "products", tmp / "products", dirs_exist_ok=True)
            _replace_dir(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            remove_empty_tmp_dir(final.parent)
            raise
        remove_empty_tmp_dir(final.parent)
        store.path = final
        store.root = zarr.open_group(str(final), mode="r+", use_consolidated=False)

    def update_info(self, **changes: Any) -> None:
        self.info = self.info.model_copy(update=changes)
        self.root.attrs["kinegait"] = self.info.model_dump(mode="json")

    # ---------------------------------------------------------------- raw frames
    def frames_writer(self, height: int | None = None, width: int | None = None) -> FramesWriter:
        return FramesWriter(self, height or self.info.height, width or self.info.width)

    def _finish_frames(self) -> None:
        w = getattr(self, "_writer", None)
        if w is not None:
            w.close()

    @property
    def frames_key(self) -> str | None:
        meta = self._json("frames")
        return None if meta is None else (meta.get("attributes") or {}).get("content_key")

    @property
    def n_frames(self) -> int:
        meta = self._json("frames", "timestamp_us")
        return 0 if meta is None else int(meta["shape"][0])

    def read_frames(self, frames: range | None = None, lazy: bool = True) -> Frames:
        # from the arrays' zarr.json files, not through zarr: its group and array objects cost
        # ~13 ms per call, and three stages of every trial ask for its frames
        g = self.path / "frames"
        if not (g / "zarr.json").is_file():
            raise StoreError(f"{self.path}: no frames/ group (was the trial imported?)")
        for name in ("ir", "depth", "timestamp_us"):
            if not (g / name / "zarr.json").is_file():
                raise StoreError(f"{self.path}: frames/{name} is missing: the store is damaged (re-import the trial)")
        # FrameStack: whole chunks decoded once per process and shared by the stages that read them.
        ir, depth = FrameStack.at(g / "ir"), FrameStack.at(g / "depth")
        try:
            ts = smallzarr.read_array(g / "timestamp_us")
        except (OSError, ValueError) as exc:
            raise StoreError(f"{g / 'timestamp_us'}: cannot read the frame timestamps ({exc}): the store is "
                             "damaged (re-import the trial)") from exc
        if ts is None:  # not the bytes + zstd layout this store writes
            ts = np.asarray(zarr.open_array(str(g / "timestamp_us"), mode="r")[...])
        # shapes and dtypes against each other: a stage indexing past a short array raised a bare
        # IndexError that named neither the store nor the array
        if ts.ndim != 1 or ts.dtype != np.int64:
            raise StoreError(f"{g / 'timestamp_us' / 'zarr.json'}: {ts.dtype} array of shape {ts.shape}, expected "
                             "int64 of shape (frames,): the store is damaged (re-import the trial)")
        if len(ir.shape) != 3 or tuple(ir.shape) != tuple(depth.shape):
            raise StoreError(f"{g}: frames/ir has shape {tuple(ir.shape)} and frames/depth {tuple(depth.shape)}, "
                             "expected the same (frames, height, width): the store is damaged (re-import the trial)")
        if ir.shape[0] != ts.shape[0]:
            raise StoreError(f"{g}: frames/ir and frames/depth hold {ir.shape[0]} frames, frames/timestamp_us "
                             f"{ts.shape[0]} timestamps, expected one per frame: the store is damaged (re-import "
                             "the trial)")
        if ts.size > 1 and not bool(np.all(np.diff(ts) > 0)):
            # the events stage refused it ("timestamps must increase strictly; frame 5 ...") after clean,
            # detect and identify had run, naming no store
            i = int(np.argmax(np.diff(ts) <= 0)) + 1
            raise StoreError(f"{g / 'timestamp_us'}: frame {i} at {int(ts[i])} us is not after frame {i - 1} "
                             f"({int(ts[i - 1])} us), expected increasing timestamps: the store is damaged "
                             "(re-import the trial)")
        for name, arr, dtype in (("ir", ir, np.uint16), ("depth", depth, np.uint16)):
            if arr.dtype != dtype:
                raise StoreError(f"{g / name / 'zarr.json'}: data type {arr.dtype}, expected {np.dtype(dtype)}: the "
                                 "store is damaged (re-import the trial)")
        missing = []
        for name in ("ir", "depth", "timestamp_us"):
            files = smallzarr.chunk_files(g / name)
            missing += ([str(f) for f in files if not f.is_file()] if files is not None
                        else missing_chunks(zarr.open_array(str(g / name), mode="r")))
        if missing:
            raise StoreError(f"{self.path}: the store is damaged: {len(missing)} frame chunk file(s) missing, e.g. "
                             f"{missing[0]} (re-import the trial from its recording)")
        if frames is not None:
            return Frames(ir=ir[frames.start:frames.stop], depth=depth[frames.start:frames.stop],
                          timestamp_us=ts[frames.start:frames.stop])
        if lazy:
            return Frames(ir=ir, depth=depth, timestamp_us=ts)
        return Frames(ir=ir[...], depth=depth[...], timestamp_us=ts)

    def group(self, name: str) -> zarr.Group:
        return self.root.require_group(name)

    # ---------------------------------------------------------------- products
    def _products_dir(self) -> Path:
        return self.path / "products"

    def provenance(self, node: str) -> dict[str, Any] | None:
        """The provenance of a complete product, or None when absent or incomplete."""
        f = self._products_dir() / node / "zarr.json"
        if not f.is_file():
            return None
        try:
            meta = json.loads(f.read_text())
        except (OSError, ValueError):
            return None
        prov = meta.get("attributes", {}).get("provenance")
        return prov if isinstance(prov, dict) and prov.get("complete") else None

    @overload
    def read_product(self, node: str, port: str, expected: type[A], frames: range | None = None,
                     lazy: bool = False) -> A: ...
    @overload
    def read_product(self, node: str, port: str, expected: None = None, frames: range | None = None,
                     lazy: bool = False) -> Artifact: ...
    def read_product(self, node: str, port: str, expected: type[Artifact] | None = None,
                     frames: range | None = None, lazy: bool = False) -> Artifact:
        if self.provenance(node) is None:
            raise StoreError(f"{self.path}: product {node!r} is missing or incomplete")
        return read_artifact(self._products_dir() / node, port, expected, frames, lazy)

    def product_writer(self, node: str, token: str) -> ProductWriter:
        return ProductWriter(self, node, token)

    def nodes(self) -> list[str]:
        d = self._products_dir()
        return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []


class FramesWriter:
    """Streams frames into ``frames/`` in chunks and hashes their content as it goes."""

    def __init__(self, store: TrialStore, height: int, width: int) -> None:
        self.store = store
        g = store.root.require_group("frames")
        comp = frame_compressor()
        # every chunk is written, even an all-zero one: a missing chunk file then means damage,
        # not zarr's fill value (read_frames refuses it instead of reading zeros)
        every: ArrayConfigParams = {"write_empty_chunks": True}
        self.ir = g.create_array("ir", shape=(0, height, width), dtype="uint16", chunks=(FRAME_CHUNK, height, width),
                                 compressors=comp, dimension_names=("frame", "y", "x"), overwrite=True, config=every)
        self.depth = g.create_array("depth", shape=(0, height, width), dtype="uint16",
                                    chunks=(FRAME_CHUNK, height, width), compressors=comp,
                                    dimension_names=("frame", "y", "x"), overwrite=True, config=every)
        self.ts = g.create_array("timestamp_us", shape=(0,), dtype="int64", chunks=(4096,),
                                 dimension_names=("frame",), overwrite=True, config=every)
        self.group = g
        self.hasher = ArrayHasher()
        self.n = 0
        self._buf: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._buffered = 0
        store._writer = self  # type: ignore[attr-defined]

    def append(self, ir: np.ndarray, depth: np.ndarray, timestamp_us: np.ndarray) -> None:
        """Append a block of frames (T x H x W uint16 each, T timestamps)."""
        ir = np.asarray(ir, dtype=np.uint16)
        depth = np.asarray(depth, dtype=np.uint16)
        ts = np.asarray(timestamp_us, dtype=np.int64).reshape(-1)
        if ir.ndim == 2:
            ir, depth = ir[None], depth[None]
        if not (ir.shape == depth.shape and ir.shape[0] == ts.shape[0]):
            raise StoreError(f"frame block shapes differ: ir {ir.shape}, depth {depth.shape}, timestamps {ts.shape}")
        if ir.shape[1:] != self.ir.shape[1:]:
            raise StoreError(f"frame size {ir.shape[1:]} differs from the store's {self.ir.shape[1:]}")
        self._buf.append((ir, depth, ts))
        self._buffered += ir.shape[0]
        if self._buffered >= FRAME_CHUNK:
            self._flush(whole_chunks_only=True)

    def _flush(self, whole_chunks_only: bool) -> None:
        if not self._buf:
            return
        ir = np.concatenate([b[0] for b in self._buf])
        depth = np.concatenate([b[1] for b in self._buf])
        ts = np.concatenate([b[2] for b in self._buf])
        n = (ir.shape[0] // FRAME_CHUNK) * FRAME_CHUNK if whole_chunks_only else ir.shape[0]
        if n:
            # Writes are whole chunks except the last: no read-modify-write of shared chunks.
            new = self.n + n
            for arr in (self.ir, self.depth):
                arr.resize((new, *arr.shape[1:]))
            self.ts.resize((new,))
            self.ir[self.n:new] = ir[:n]
            self.depth[self.n:new] = depth[:n]
            self.ts[self.n:new] = ts[:n]
            self.hasher.update("ir", ir[:n])
            self.hasher.update("depth", depth[:n])
            self.hasher.update("ts", ts[:n])
            self.n = new
        rest = ir.shape[0] - n
        self._buf = [(ir[n:], depth[n:], ts[n:])] if rest else []
        self._buffered = rest

    def close(self) -> None:
        self._flush(whole_chunks_only=False)
        self.group.attrs.update({"content_key": self.hasher.hexdigest(), "n_frames": self.n})
        self.store._writer = None  # type: ignore[attr-defined]


class ProductWriter:
    """Writes one node's product under a temporary directory, then publishes it.

    Chunk tasks of a frame-wise node share a writer token, so they write disjoint frame
    ranges of the same temporary arrays (each range aligned to the arrays' frame chunks).
    """

    def __init__(self, store: TrialStore, node: str, token: str) -> None:
        self.store = store
        self.node = node
        self.tmp = _tmp_root(store.path) / f"{store.path.name}.{node}.{token}"
        self.final = store.path / "products" / node

    def write(self, outputs: Mapping[str, Artifact], *, region: range | None = None, n_frames: int | None = None,
              frame_chunk: int = 256) -> None:
        if not (self.tmp / "zarr.json").is_file():
            smallzarr.write_group(self.tmp, {}, atomic=False)
        for port, art in outputs.items():
            write_artifact(self.tmp, port, art, frame_chunk=frame_chunk, n_frames=n_frames, region=region)

    def publish(self, provenance: dict[str, Any]) -> None:
        """Write the provenance (last) and move the product into place."""
        smallzarr.write_group(self.tmp, {"provenance": {**provenance, "complete": True}})
        products = self.final.parent
        if not (products / "zarr.json").is_file():  # a plain zarr group, so zarr tools can walk the store
            products.mkdir(parents=True, exist_ok=True)
            smallzarr.write_group(products, {})
        _replace_dir(self.tmp, self.final)

    def discard(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def clean_tmp(store_path: Path, older_than_s: float = 0.0) -> int:
    """Remove leftovers of interrupted writes for ``store_path``; returns how many were removed."""
    import time

    root = _tmp_root(store_path)
    if not root.is_dir():
        return 0
    n = 0
    now = time.time()
    for p in root.glob(f"{store_path.name}.*"):
        if now - p.stat().st_mtime >= older_than_s:
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n
