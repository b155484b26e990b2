"""FeatureStore: a (36, D) float32 array per (scan, viewpoint), looked up by id.

Observations carry ids; models gather features here (DESIGN principle 1). Back-ends:

- ``objects``: computed from REVERIE object annotations (``objects/{scan}_{viewpoint}.json``): per view a
  bag of object-name tokens, each weighted by its box area as a fraction of the 640x480 image, hashed into
  D buckets (or mapped through a given token vocabulary, :func:`object_vocabulary`); a token's summed area
  ``a`` is stored as ``log(1 + 100 a)`` (a box of 1% of the image -> 0.69, the whole image -> 4.6), so the
  many small boxes are not a hundred times weaker than the angle features a model adds them to. Names such as ``bath#cabinet`` are split at ``#``;
  ``room_prefix`` says whether the room word is kept as its own token (``"token"``), dropped (``"drop"``),
  or the whole name kept as one token (``"join"``). ``weighting`` says what a token's value in a view is:
  ``"area"`` (the summed box area, as above) or ``"presence"`` (1 where the token is seen in the view, else
  0: a measure of what the area weighting buys).
- ``tsv``: the R2R TSV (``scanId, viewpointId, image_w, image_h, vfov, features``; base64 float32 (36, 2048)).
- ``hdf5``: one dataset per viewpoint, key ``f"{scan}_{viewpoint}"``, shape (36, D), read lazily by ``get`` /
  ``gather``; ``array`` (what the models gather from) converts them once into the cache.

A run picks its store with a *kind* (:func:`open_features`): ``objects``, ``tsv``, ``hdf5``, or an object store
and an image store concatenated along D (``objects+tsv``, ``objects+hdf5``).

``objects``, ``tsv`` (and ``hdf5``'s ``array``) are converted once into a ``.npy`` file in the cache directory and memory-mapped, so
every process on a machine shares one copy through the page cache. A wrong shape, a missing included
viewpoint or a corrupt row is a DataError naming the file and the key.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .errors import DataError, is_finite_number
from .geometry import IMAGE_H, IMAGE_W, NUM_VIEWS
from .paths import atomic_write_bytes, cache_dir
from .scan import Scan

BACKENDS = ("objects", "tsv", "hdf5")
KINDS = ("objects", "tsv", "hdf5", "objects+tsv", "objects+hdf5")  # what a config's features.kind may be
ROOM_PREFIX = ("token", "drop", "join")
WEIGHTING = ("area", "presence")
_CACHE_VERSION = 2
AREA_SCALE = 100.0  # a token's summed box area a (fraction of the image) is stored as log(1 + 100 a)


def object_tokens(name: str, room_prefix: str = "token") -> list[str]:
    """Normalised tokens of a REVERIE object name (lower case; ``#`` joins words)."""
    parts = [p for p in name.lower().strip().replace(" ", "#").split("#") if p]
    if not parts:
        return []
    if room_prefix == "join":
        return ["#".join(parts)]
    if room_prefix == "drop" and len(parts) > 1:
        return [parts[-1]]
    return parts


def object_vocabulary(objects_dir: Path, scans: Iterable[str], dim: int, room_prefix: str = "token",
                      min_count: int = 1) -> dict[str, int]:
    """Token -> feature index for the ``objects`` back-end, built from the object files of ``scans`` only
    (the training houses): the ``dim - 1`` most frequent tokens seen at least ``min_count`` times, ties
    broken alphabetically; index ``dim - 1`` is left as the unknown bucket. Unlike hashing, no two known
    tokens share an index (hashing 65 synthetic tokens into 128 buckets puts 9 pairs together, e.g.
    towel / treadmill)."""
    objects_dir, wanted = Path(objects_dir), set(scans)
    counts: dict[str, int] = {}
    for f in sorted(objects_dir.glob("*.json")):
        scan, vp = _split_key(f.stem, f)
        if scan not in wanted:
            continue
        for name, _, _ in read_object_file(f)[2].values():
            for t in object_tokens(name, room_prefix):
                counts[t] = counts.get(t, 0) + 1
    ranked = sorted((t for t, c in counts.items() if c >= min_count), key=lambda t: (-counts[t], t))
    return {t: i for i, t in enumerate(ranked[: dim - 1])}


def read_object_file(path: Path) -> tuple[str, str, dict[str, tuple[str, list[int], list[list[float]]]]]:
    """``(scan, viewpoint, {object_id: (name, views, boxes)})`` of one ``objects/{scan}_{viewpoint}.json``, every
    value checked: ``name`` a string, ``visible_pos`` view indices in 0..35, ``bbox2d`` one ``[x, y, w, h]``
    per view, four finite numbers >= 0 with the box inside the 640x480 view. A DataError names the file,
    the object and the bad value."""
    path = Path(path)
    scan, vp = _split_key(path.stem, path)
    data = _read_json(path)
    objs = data.get(vp) if isinstance(data, dict) else None
    if not isinstance(objs, dict):
        raise DataError(path, f"expected {{{vp!r}: {{object_id: ...}}}}", f"{scan}_{vp}")
    out = {}
    for oid, obj in objs.items():
        def bad(message):
            raise DataError(path, f"bad object annotation: {message}", f"{scan}_{vp} object {oid}")

        if not isinstance(obj, dict):
            bad(f"expected a map, got {type(obj).__name__}")
        for key in ("name", "visible_pos", "bbox2d"):
            if key not in obj:
                bad(f"missing field {key!r}")
        name, views, boxes = obj["name"], obj["visible_pos"], obj["bbox2d"]
        if not isinstance(name, str):
            bad(f"field 'name' must be a string, got {name!r:.40}")
        if not isinstance(views, list):
            bad(f"field 'visible_pos' must be a list of view indices, got {views!r:.40}")
        for ix in views:
            if not _is_int(ix) or not 0 <= ix < NUM_VIEWS:
                bad(f"view index {ix!r:.40} outside 0..{NUM_VIEWS - 1} (field 'visible_pos')")
        if not isinstance(boxes, list) or len(boxes) != len(views):
            n = len(boxes) if isinstance(boxes, list) else type(boxes).__name__
            bad(f"field 'bbox2d' must hold one box per visible_pos entry ({len(views)}), got {n}")
        for k, box in enumerate(boxes):
            problem = _box_problem(box)
            if problem:
                bad(f"field 'bbox2d' box {k} {str(box)[:60]}: {problem}")
        out[str(oid)] = (name, views, boxes)
    return scan, vp, out


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _box_problem(box) -> str | None:
    """Why ``box`` is not an ``[x, y, w, h]`` inside the 640x480 view (None when it is)."""
    if not isinstance(box, list) or len(box) != 4:
        return "expected [x, y, w, h]"
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in box):
        return "x, y, w and h must be numbers"
    if not all(is_finite_number(v) for v in box):
        return "x, y, w and h must be finite"
    x, y, w, h = box
    if min(box) < 0:
        return "x, y, w and h must be >= 0"
    if x + w > IMAGE_W or y + h > IMAGE_H:
        return f"the box reaches beyond the {IMAGE_W}x{IMAGE_H} view"
    return None


def token_bucket(token: str, dim: int) -> int:
    """Stable bucket of a token (crc32: the same in every process and Python version)."""
    return zlib.crc32(token.encode()) % dim


class FeatureStore:
    """Features of every (scan, viewpoint) a source holds, as one (N, 36, D) array (memory-mapped)."""

    def __init__(self, array: np.ndarray, keys: list[tuple[str, str]], source: str, backend: str):
        if array.ndim != 3 or array.shape[1] != NUM_VIEWS or array.shape[0] != len(keys):
            raise DataError(source, f"feature array must be ({len(keys)}, 36, D), got {array.shape}")
        self.array = array
        self.keys = keys
        self.source = source
        self.backend = backend
        self.row = {k: i for i, k in enumerate(keys)}
        self._scan_rows: dict[str, np.ndarray] = {}

    @property
    def dim(self) -> int:
        return int(self.array.shape[2])

    def __len__(self) -> int:
        return len(self.keys)

    def __contains__(self, key: tuple[str, str]) -> bool:
        return key in self.row

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        """(36, D) float32 features of one viewpoint; KeyError naming the source and the key."""
        try:
            return np.asarray(self.array[self.row[(scan, viewpoint)]])
        except KeyError:
            raise KeyError(f"{self.source}: no features for {scan}_{viewpoint}") from None

    def scan_rows(self, scan: Scan) -> np.ndarray:
        """Row of every viewpoint index of a scan (-1 where absent): gathers become one fancy index."""
        rows = self._scan_rows.get(scan.name)
        if rows is None:
            rows = np.array([self.row.get((scan.name, vp), -1) for vp in scan.viewpoint_ids.tolist()], dtype=np.int64)
            self._scan_rows[scan.name] = rows
        return rows

    def gather(self, scan: Scan, viewpoints) -> np.ndarray:
        """Features (..., 36, D) of viewpoint indices of one scan."""
        rows = self.scan_rows(scan)[np.asarray(viewpoints)]
        if (rows < 0).any():
            vp = scan.viewpoint_ids[np.asarray(viewpoints)[rows < 0].flat[0]]
            raise KeyError(f"{self.source}: no features for {scan.name}_{vp}")
        return np.asarray(self.array[rows])

    def validate(self, scans: Iterable[Scan]) -> None:
        """Every included viewpoint of these scans must have features."""
        for scan in scans:
            rows = self.scan_rows(scan)
            missing = np.flatnonzero((rows < 0) & scan.included)
            if len(missing):
                raise DataError(self.source, "missing features of an included viewpoint",
                                f"{scan.name}_{scan.viewpoint_ids[missing[0]]}")

    # --- back-ends ------------------------------------------------------------------------------------
    @classmethod
    def open(cls, data_dir: Path | None, backend: str, path: Path | None = None, **options) -> "FeatureStore":
        """Open a back-end by name: ``objects`` reads ``data_dir/objects``; ``tsv`` / ``hdf5`` read ``path``
        (default: the single ``*.tsv`` / ``*.hdf5`` / ``*.h5`` file in ``data_dir/features``)."""
        if backend not in BACKENDS:
            raise ValueError(f"unknown feature back-end {backend!r}; expected one of {', '.join(BACKENDS)}")
        if backend == "objects":
            return cls.from_objects(Path(data_dir) / "objects", **options)
        if path is None:
            patterns = ("*.tsv",) if backend == "tsv" else ("*.hdf5", "*.h5")
            found = sorted(p for pat in patterns for p in (Path(data_dir) / "features").glob(pat))
            if len(found) != 1:
                raise DataError(Path(data_dir) / "features",
                                f"expected exactly one {' or '.join(patterns)} file, found {len(found)}; pass its path")
            path = found[0]
        if backend == "tsv":
            return cls.from_tsv(path, **options)
        return H5FeatureStore(path)

    @classmethod
    def from_objects(cls, objects_dir: Path, dim: int = 256, room_prefix: str = "token",
                     vocab: dict[str, int] | None = None, weighting: str = "area") -> "FeatureStore":
        """The ``objects`` back-end (see module docstring). With ``vocab`` (token -> bucket < dim), tokens
        outside it go to bucket ``dim - 1`` (the unknown bucket); otherwise tokens are hashed."""
        objects_dir = Path(objects_dir)
        if dim < 2:
            raise ValueError(f"objects feature dim must be at least 2, got {dim}")
        if room_prefix not in ROOM_PREFIX:
            raise ValueError(f"room_prefix must be one of {ROOM_PREFIX}, got {room_prefix!r}")
        if weighting not in WEIGHTING:
            raise ValueError(f"weighting must be one of {WEIGHTING}, got {weighting!r}")
        if not objects_dir.is_dir():
            raise DataError(objects_dir, "no objects/ folder: the objects feature back-end needs REVERIE annotations")
        if vocab is not None and any(not 0 <= int(i) < dim - 1 for i in vocab.values()):
            raise ValueError(f"object vocabulary indices must lie in 0..{dim - 2} (index {dim - 1} is the unknown bucket)")
        files = sorted(objects_dir.glob("*.json"))
        if not files:
            raise DataError(objects_dir, "no object annotation files")
        h = hashlib.blake2b(digest_size=10)
        key = [dim, room_prefix, sorted((vocab or {}).items()), _CACHE_VERSION]
        # old caches stay valid across weightings; arrays from before the value checks are built again
        h.update(json.dumps(key + ([weighting] if weighting != "area" else []) + ["checked"]).encode())
        for f in files:
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns};".encode())
        base = cache_dir("features") / f"objects-{h.hexdigest()}"
        keys = [_split_key(f.stem, f) for f in files]

        def fill(out: np.ndarray) -> None:
            area = 1.0 / (IMAGE_W * IMAGE_H)
            for r, f in enumerate(files):
                for name, views, boxes in read_object_file(f)[2].values():
                    toks = object_tokens(name, room_prefix)
                    buckets = [vocab.get(t, dim - 1) if vocab is not None else token_bucket(t, dim) for t in toks]
                    for ix, box in zip(views, boxes):
                        w = float(box[2]) * float(box[3]) * area
                        for b in buckets:
                            out[r, ix, b] += w
            if weighting == "presence":
                np.greater(out, 0.0, out=out)
            else:
                np.log1p(AREA_SCALE * out, out=out)
            bad = np.flatnonzero(~np.isfinite(out).all(axis=(1, 2)))
            if len(bad):
                raise DataError(files[bad[0]], "object features hold NaN or infinite values", "{}_{}".format(*keys[bad[0]]))

        array = _cached_array(base, (len(files), NUM_VIEWS, dim), fill, keys)
        return cls(array, keys, str(objects_dir), "objects")

    @classmethod
    def from_tsv(cls, path: Path) -> "FeatureStore":
        """The R2R TSV back-end: converted once to a cached memory-mapped array."""
        path = Path(path)
        if not path.is_file():
            raise DataError(path, "feature file not found")
        st = path.stat()
        key = hashlib.blake2b(f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}:{_CACHE_VERSION}".encode(),
                              digest_size=10).hexdigest()
        base = cache_dir("features") / f"tsv-{key}"
        rows = [(scan, vp, raw) for _, scan, vp, raw in _tsv_rows(path)]
        if not rows:
            raise DataError(path, "no feature rows")
        dim = len(rows[0][2]) // 4 // NUM_VIEWS
        keys = [(s, v) for s, v, _ in rows]

        def fill(out: np.ndarray) -> None:
            for r, (_, _, raw) in enumerate(rows):
                out[r] = np.frombuffer(raw, dtype=np.float32).reshape(NUM_VIEWS, dim)

        array = _cached_array(base, (len(rows), NUM_VIEWS, dim), fill, keys)
        bad = np.flatnonzero(~np.isfinite(array).all(axis=(1, 2)))
        if len(bad):
            s, v = keys[bad[0]]
            raise DataError(path, "features hold NaN or infinite values", f"{s}_{v}")
        return cls(array, keys, str(path), "tsv")


class H5FeatureStore(FeatureStore):
    """The HDF5 back-end: datasets read lazily on first use (h5py shares the OS page cache)."""

    def __init__(self, path: Path):
        import h5py

        path = Path(path)
        try:
            self._file = h5py.File(path, "r")
        except OSError as e:
            raise DataError(path, f"cannot open HDF5 feature file: {e}") from None
        names = sorted(self._file.keys())
        if not names:
            raise DataError(path, "no datasets in the HDF5 feature file")
        first = self._file[names[0]]
        if first.ndim != 2 or first.shape[0] != NUM_VIEWS:
            raise DataError(path, f"dataset must have shape (36, D), got {first.shape}", names[0])
        self._dim = int(first.shape[1])
        self.keys = [_split_key(n, path) for n in names]
        self._names = names
        self.row = {k: i for i, k in enumerate(self.keys)}
        self.source, self.backend, self._scan_rows = str(path), "hdf5", {}
        self._array = None

    @property
    def array(self) -> np.ndarray:
        """Every dataset in one (N, 36, D) array: converted once into the cache (checking each dataset's shape
        and values) and memory-mapped, so the processes of a node share one copy."""
        if self._array is None:
            path = Path(self.source)
            st = path.stat()
            key = hashlib.blake2b(f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}:{_CACHE_VERSION}".encode(),
                                  digest_size=10).hexdigest()

            def fill(out: np.ndarray) -> None:
                for r in range(len(self._names)):
                    out[r] = self._read(r)

            self._array = _cached_array(cache_dir("features") / f"hdf5-{key}", (len(self.keys), NUM_VIEWS, self._dim),
                                        fill, self.keys)
        return self._array

    @property
    def dim(self) -> int:
        return self._dim

    def _read(self, r: int) -> np.ndarray:
        name = self._names[r]
        try:
            data = np.asarray(self._file[name], dtype=np.float32)
        except (OSError, KeyError, ValueError) as e:
            raise DataError(self.source, f"cannot read dataset: {e}", name) from None
        if data.shape != (NUM_VIEWS, self._dim):
            raise DataError(self.source, f"dataset has shape {data.shape}, expected (36, {self._dim})", name)
        if not np.isfinite(data).all():
            raise DataError(self.source, "dataset holds NaN or infinite values", name)
        return data

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        try:
            return self._read(self.row[(scan, viewpoint)])
        except KeyError:
            raise KeyError(f"{self.source}: no features for {scan}_{viewpoint}") from None

    def gather(self, scan: Scan, viewpoints) -> np.ndarray:
        vps = np.asarray(viewpoints)
        rows = self.scan_rows(scan)[vps.ravel()]
        if (rows < 0).any():
            raise KeyError(f"{self.source}: no features for {scan.name}_{scan.viewpoint_ids[vps.ravel()[rows < 0][0]]}")
        out = np.stack([self._read(int(r)) for r in rows]) if len(rows) else np.zeros((0, NUM_VIEWS, self._dim), np.float32)
        return out.reshape(vps.shape + (NUM_VIEWS, self._dim))


def _tsv_rows(path: Path):
    """``(line number, scan, viewpoint, raw float32 bytes)`` of each row of an R2R TSV feature file, checked
    for its fields, base64 and a (36, D) shape that is the same on every row."""
    dim = None
    with open(path, "rb") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            fields = line.rstrip(b"\r\n").split(b"\t")
            if len(fields) != 6:
                raise DataError(path, f"expected 6 tab-separated fields, got {len(fields)}", f"line {lineno}")
            try:
                scan, vp = fields[0].decode(), fields[1].decode()
            except UnicodeDecodeError as e:
                raise DataError(path, f"scanId and viewpointId must be UTF-8 text: {e}", f"line {lineno}") from None
            try:
                raw = base64.b64decode(fields[5], validate=True)
            except (binascii.Error, ValueError) as e:
                raise DataError(path, f"features are not valid base64: {e}", f"line {lineno} ({scan}_{vp})") from None
            n = len(raw) // 4
            if len(raw) % 4 or n % NUM_VIEWS or n == 0:
                raise DataError(path, f"features hold {len(raw)} bytes, not float32 (36, D)", f"line {lineno} ({scan}_{vp})")
            if dim is None:
                dim = n // NUM_VIEWS
            elif n != dim * NUM_VIEWS:
                raise DataError(path, f"features have shape (36, {n // NUM_VIEWS}), expected (36, {dim})",
                                f"line {lineno} ({scan}_{vp})")
            yield lineno, scan, vp, raw


def check_feature_file(path: Path) -> int:
    """Read every row (TSV) or dataset (HDF5) of an image feature file without caching it, checking its
    shape and that every value is finite; returns the number of viewpoints. A DataError names the file and
    the row or dataset."""
    path = Path(path)
    if path.suffix == ".tsv":
        n = 0
        for lineno, scan, vp, raw in _tsv_rows(path):
            if not np.isfinite(np.frombuffer(raw, dtype=np.float32)).all():
                raise DataError(path, "features hold NaN or infinite values", f"line {lineno} ({scan}_{vp})")
            n += 1
        if not n:
            raise DataError(path, "no feature rows")
        return n
    store = H5FeatureStore(path)
    try:
        for r in range(len(store.keys)):
            store._read(r)
    finally:
        store._file.close()
    return len(store.keys)


def _split_key(stem: str, source: Path) -> tuple[str, str]:
    scan, sep, vp = stem.partition("_")
    if not sep or not scan or not vp:
        raise DataError(source, f"key {stem!r} is not of the form scan_viewpoint")
    return scan, vp


def _read_json(path: Path):
    try:
        return json.loads(path.read_bytes())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(path, f"not valid JSON: {e}") from None


def _cached_array(base: Path, shape: tuple[int, ...], fill, keys) -> np.ndarray:
    """A float32 array computed once by ``fill`` into ``base.npy`` (written to a temp name and renamed,
    so a crash never leaves a half file in use) and memory-mapped read-only afterwards."""
    npy = base.with_suffix(".npy")
    meta = base.with_suffix(".json")
    if npy.is_file() and meta.is_file():
        try:
            arr = np.load(npy, mmap_mode="r")
            if arr.shape == shape and json.loads(meta.read_text()) == [list(k) for k in keys]:
                return arr
        except (OSError, ValueError):
            pass
    tmp = npy.with_name(f".{npy.name}.{os.getpid()}.tmp")
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=shape)
    try:
        fill(out)
        out.flush()
    except BaseException:
        del out
        tmp.unlink(missing_ok=True)
        raise
    del out
    os.replace(tmp, npy)
    atomic_write_bytes(meta, json.dumps([list(k) for k in keys]).encode())
    return np.load(npy, mmap_mode="r")


class ConcatFeatureStore(FeatureStore):
    """Several stores' features of the same viewpoints side by side: (36, D_1 + D_2 + ...) per viewpoint."""

    def __init__(self, stores: list[FeatureStore]):
        self.stores = stores
        self.source = " + ".join(st.source for st in stores)
        self.backend = "+".join(st.backend for st in stores)
        self.keys = [k for k in stores[0].keys if all(k in st for st in stores[1:])]
        self.row = {k: i for i, k in enumerate(self.keys)}
        self._scan_rows = {}

    @property
    def dim(self) -> int:
        return sum(st.dim for st in self.stores)

    @property
    def array(self) -> np.ndarray:
        """The parts' arrays side by side, (N, 36, D_1 + D_2 + ...): written once into the cache (keyed by the
        parts' own cache files) and memory-mapped."""
        if getattr(self, "_array", None) is None:
            parts = [st.array for st in self.stores]
            names = [str(getattr(a, "filename", "")) for a in parts]
            rows = [np.array([st.row[k] for k in self.keys], dtype=np.int64) for st in self.stores]
            shape = (len(self.keys), NUM_VIEWS, self.dim)
            if not all(names):  # a part held in memory: so is the whole
                self._array = np.concatenate([a[r] for a, r in zip(parts, rows)], axis=-1)
                return self._array
            key = hashlib.blake2b("|".join(names + [str(_CACHE_VERSION)]).encode(), digest_size=10).hexdigest()

            def fill(out: np.ndarray) -> None:
                at = 0
                for a, r in zip(parts, rows):
                    out[:, :, at:at + a.shape[2]] = a[r]
                    at += a.shape[2]

            self._array = _cached_array(cache_dir("features") / f"concat-{key}", shape, fill, self.keys)
        return self._array

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        return np.concatenate([st.get(scan, viewpoint) for st in self.stores], axis=-1)

    def gather(self, scan: Scan, viewpoints) -> np.ndarray:
        return np.concatenate([st.gather(scan, viewpoints) for st in self.stores], axis=-1)


def open_features(data_dir: Path, options: dict | None = None) -> FeatureStore:
    """The store a run's (or a saved policy's) feature options name: ``kind`` (one of :data:`KINDS`; default
    ``objects``), ``path`` (the TSV / HDF5 file of an image kind; default: the single one in
    ``data_dir/features``), and the object back-end's options (``dim``, ``vocab``, ``room_prefix``,
    ``weighting``). A bad kind is a ValueError naming it; a bad file, key or shape a DataError naming them."""
    options = dict(options or {})
    kind = options.pop("kind", "objects")
    path = options.pop("path", None)
    if kind not in KINDS:
        raise ValueError(f"features kind {kind!r} is invalid: expected one of {', '.join(KINDS)}")
    stores = []
    for part in kind.split("+"):
        if part == "objects":
            stores.append(FeatureStore.open(data_dir, "objects", **options))
        else:
            stores.append(FeatureStore.open(data_dir, part, path=Path(path) if path else None))
    return stores[0] if len(stores) == 1 else ConcatFeatureStore(stores)
