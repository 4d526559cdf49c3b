"""Descriptor database: exact (numpy) or faiss search behind one interface, crash-safe directory persistence.

On disk a database is a directory holding
  meta.json        format version, back end, identity (model sha256), dim, count, submap parameters, checksums
  descriptors.npy  float32 (count, dim), read with allow_pickle=False
  entries.csv      id, stamps, travelled distance, frame, session, pose (12 values, row-major 3x4)
  clouds.npy       float32 (P, 3): the submaps' (downsampled) points kept for geometric verification,
  cloud_counts.npy int64 (count,): how many of those points belong to each entry (0 = none kept)
`save` writes a complete new directory next to the target, fsyncs it, then swaps it in with one atomic
rename (renameat2 RENAME_EXCHANGE; plain renames plus recovery on load where that is missing), so a kill -9
at any moment leaves the old or the new database loadable, never a mix.
"""

from __future__ import annotations

import csv
import ctypes
import hashlib
import io
import json
import math
import os
import shutil
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.errors import DatabaseError

FORMAT = "spherevlad_ros.descriptor_database"
FORMAT_VERSION = 1
_META, _DESC, _ENTRIES = "meta.json", "descriptors.npy", "entries.csv"
_CLOUDS, _COUNTS = "clouds.npy", "cloud_counts.npy"
_COLUMNS = ["id", "stamp", "stamp_start", "stamp_end", "distance", "frame", "session"] + [
    f"T{r}{c}" for r in range(3) for c in range(4)
]
INDEXES = ("exact", "faiss", "faiss_ivf")


@dataclass
class DatabaseEntry:
    """What is known about one stored submap besides its descriptor."""

    stamp: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    """T_world_submap (gravity aligned) in the map frame of its session."""
    frame: str = ""
    session: str = ""
    distance: float = 0.0
    """Travelled distance at the key pose (metres), for excluding recent submaps."""
    cloud: np.ndarray | None = field(default=None, repr=False)
    """Points (M, 3) float32 in the submap frame kept for verification (persisted), or None."""
    stamp_start: float = math.nan
    stamp_end: float = math.nan
    id: int = -1
    """-1 = assigned by `add`; a value >= the database's next id is kept (ids only ever increase)."""


@dataclass
class SearchResult:
    """Best matches, closest first."""

    ids: np.ndarray
    distances: np.ndarray


class DescriptorDatabase:
    """Append-only store of float32 descriptors with entries; L2 search, or a caller's distance function.

    `index`: "exact" (numpy, default), "faiss" (faiss IndexFlatL2: same results, faster kernels) or
    "faiss_ivf" (faiss IndexIVFFlat, approximate; trained once the database holds `ivf_train_size` entries,
    exact until then).
    """

    def __init__(
        self,
        dim: int,
        identity: str,
        meta: dict[str, Any] | None = None,
        *,
        index: str = "exact",
        ivf_nlist: int = 1024,
        ivf_nprobe: int = 16,
    ) -> None:
        if int(dim) <= 0:
            raise ValueError(f"database dim must be positive, got {dim}")
        if index not in INDEXES:
            raise ValueError(f"database index must be one of {INDEXES}, got {index!r}")
        self.dim = int(dim)
        self.identity = str(identity)
        self.meta: dict[str, Any] = dict(meta or {})
        self.index_kind = index
        self._ivf_nlist, self._ivf_nprobe = int(ivf_nlist), int(ivf_nprobe)
        self._desc = np.zeros((0, self.dim), np.float32)
        self._sqnorm = np.zeros(0, np.float64)
        self._stamps = np.zeros(0, np.float64)
        self._dists = np.zeros(0, np.float64)
        self._ids = np.zeros(0, np.int64)
        self._n = 0
        self.entries: list[DatabaseEntry] = []
        self._next_id = 0
        self._faiss: Any = None
        self._faiss_count = 0

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return self._n

    @property
    def descriptors(self) -> np.ndarray:
        """All descriptors, float32 (len, dim) (a view: do not modify)."""
        return self._desc[: self._n]

    @property
    def stamps(self) -> np.ndarray:
        return self._stamps[: self._n]

    @property
    def distances_travelled(self) -> np.ndarray:
        return self._dists[: self._n]

    @property
    def ids(self) -> np.ndarray:
        return self._ids[: self._n]

    @property
    def next_id(self) -> int:
        return self._next_id

    def entry(self, row: int) -> DatabaseEntry:
        return self.entries[row]

    def row_of(self, entry_id: int) -> int:
        """Row index of an id (ids are increasing, so a binary search)."""
        ids = self.ids
        row = int(np.searchsorted(ids, entry_id))
        if row >= len(ids) or ids[row] != entry_id:
            raise KeyError(entry_id)
        return row

    def _reserve(self, n: int) -> None:
        if n <= len(self._desc):
            return
        cap = max(n, 2 * len(self._desc), 64)
        for name, shape, dtype in (
            ("_desc", (cap, self.dim), np.float32),
            ("_sqnorm", (cap,), np.float64),
            ("_stamps", (cap,), np.float64),
            ("_dists", (cap,), np.float64),
            ("_ids", (cap,), np.int64),
        ):
            grown = np.zeros(shape, dtype)
            grown[: self._n] = getattr(self, name)[: self._n]
            setattr(self, name, grown)

    def add(self, descriptor: np.ndarray, entry: DatabaseEntry) -> int:
        """Store one descriptor; returns its id (ids keep increasing across save/load)."""
        return int(self.add_batch(np.asarray(descriptor).reshape(1, -1), [entry])[0])

    def add_batch(self, descriptors: np.ndarray, entries: Iterable[DatabaseEntry]) -> np.ndarray:
        """Store several descriptors at once (faster for large maps); returns their ids."""
        desc = np.asarray(descriptors, dtype=np.float32)
        entries = list(entries)
        if desc.ndim != 2 or desc.shape[1] != self.dim:
            raise ValueError(f"descriptor shape {desc.shape} does not match database dim {self.dim}")
        if len(entries) != len(desc):
            raise ValueError("one entry per descriptor is needed")
        if not np.all(np.isfinite(desc)):
            raise ValueError("descriptor contains NaN or Inf")
        n0, n1 = self._n, self._n + len(desc)
        self._reserve(n1)
        self._desc[n0:n1] = desc
        self._sqnorm[n0:n1] = np.einsum("ij,ij->i", desc, desc, dtype=np.float64)
        ids = np.empty(len(entries), np.int64)
        next_id = self._next_id
        for i, e in enumerate(entries):
            if e.id >= 0 and e.id < next_id:
                raise ValueError(f"entry id {e.id} is not above the last id {next_id - 1}")
            ids[i] = e.id if e.id >= 0 else next_id
            next_id = int(ids[i]) + 1
        self._ids[n0:n1] = ids
        for i, e in enumerate(entries):
            e.id = int(ids[i])
            e.pose = np.asarray(e.pose, dtype=np.float64).reshape(4, 4)
            if e.cloud is not None:
                e.cloud = np.ascontiguousarray(np.asarray(e.cloud, dtype=np.float32).reshape(-1, 3))
            self._stamps[n0 + i] = e.stamp
            self._dists[n0 + i] = e.distance
        self.entries.extend(entries)
        self._n = n1
        self._next_id = next_id
        return ids

    # ------------------------------------------------------------------ search
    def search(
        self,
        query: np.ndarray,
        k: int,
        exclude: np.ndarray | Iterable[int] | None = None,
        distance: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    ) -> SearchResult:
        """The k closest entries to `query`, closest first.

        `exclude`: a boolean mask over rows (True = skip) or an iterable of ids to skip.
        `distance`: the descriptor's own distance `(query (dim,), rows (M, dim)) -> (M,)` (e.g. Scan Context's
        shift-invariant one); always exact. Without it the distance is L2.
        """
        q = np.asarray(query, dtype=np.float32).reshape(-1)
        if q.shape[0] != self.dim:
            raise ValueError(f"query dim {q.shape[0]} does not match database dim {self.dim}")
        mask = self._exclusion_mask(exclude)
        n_allowed = self._n - (int(mask.sum()) if mask is not None else 0)
        k = min(int(k), n_allowed)
        if k <= 0:
            return SearchResult(np.zeros(0, np.int64), np.zeros(0, np.float64))
        if distance is not None:
            rows = np.flatnonzero(~mask) if mask is not None else np.arange(self._n)
            d = np.asarray(distance(q, self._desc[rows]), dtype=np.float64)
            return self._top(rows, d, k)
        if self.index_kind != "exact" and self._n >= 1:
            found = self._faiss_search(q, k, mask)
            if found is not None:
                return found
        return self._exact(q, k, mask)

    def _exclusion_mask(self, exclude: np.ndarray | Iterable[int] | None) -> np.ndarray | None:
        if exclude is None:
            return None
        if isinstance(exclude, np.ndarray) and exclude.dtype == bool:
            if exclude.shape != (self._n,):
                raise ValueError(f"exclusion mask has shape {exclude.shape}, database has {self._n} rows")
            return exclude
        ids = np.fromiter((int(i) for i in exclude), np.int64)
        return np.isin(self.ids, ids)

    def _top(self, rows: np.ndarray, d: np.ndarray, k: int) -> SearchResult:
        part = np.argpartition(d, k - 1)[:k] if k < len(d) else np.arange(len(d))
        order = part[np.lexsort((rows[part], d[part]))]
        ids = self._ids[rows[order]]
        return SearchResult(ids, d[order])

    def _exact(self, q: np.ndarray, k: int, mask: np.ndarray | None) -> SearchResult:
        d2 = self._sqnorm[: self._n] - 2.0 * (self._desc[: self._n] @ q).astype(np.float64) + float(q @ q)
        if mask is not None:
            d2 = np.where(mask, np.inf, d2)
        d = np.sqrt(np.maximum(d2, 0.0))
        res = self._top(np.arange(self._n), d, k)
        keep = np.isfinite(res.distances)
        return SearchResult(res.ids[keep], res.distances[keep])

    # ------------------------------------------------------------------ faiss
    def _faiss_sync(self) -> Any:
        import faiss  # optional dependency, imported only when an index is asked for

        if self._faiss is None:
            if self.index_kind == "faiss_ivf":
                if self._n < 39 * self._ivf_nlist:
                    return None  # too few entries to train the coarse quantiser: exact search meanwhile
                quantiser = faiss.IndexFlatL2(self.dim)
                index = faiss.IndexIVFFlat(quantiser, self.dim, self._ivf_nlist)
                sample = np.random.default_rng(0).choice(self._n, min(self._n, 64 * self._ivf_nlist), replace=False)
                index.train(np.ascontiguousarray(self._desc[np.sort(sample)]))
                index.nprobe = self._ivf_nprobe
                self._faiss_keep = (quantiser, index)
            else:
                index = faiss.IndexFlatL2(self.dim)
            self._faiss, self._faiss_count = index, 0
        if self._faiss_count < self._n:
            self._faiss.add(np.ascontiguousarray(self._desc[self._faiss_count : self._n]))
            self._faiss_count = self._n
        return self._faiss

    def _faiss_search(self, q: np.ndarray, k: int, mask: np.ndarray | None) -> SearchResult | None:
        index = self._faiss_sync()
        if index is None:
            return None
        n_excluded = int(mask.sum()) if mask is not None else 0
        fetch = min(self._n, k + n_excluded)
        d2, rows = index.search(q.reshape(1, -1), fetch)
        rows, d2 = rows[0], d2[0]
        ok = rows >= 0
        if mask is not None:
            ok &= ~mask[np.clip(rows, 0, None)]
        rows, d2 = rows[ok][:k], d2[ok][:k]
        ids = self.ids[rows] if len(rows) else np.zeros(0, np.int64)
        return SearchResult(ids.astype(np.int64), np.sqrt(np.maximum(d2.astype(np.float64), 0.0)))

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the database to directory `path` atomically (old or new survives any crash)."""
        target = Path(path).absolute()
        target.parent.mkdir(parents=True, exist_ok=True)
        _remove_dead_temporaries(target)
        tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            desc_bytes = _npy_bytes(np.ascontiguousarray(self.descriptors))
            entries_bytes = self._entries_csv().encode("utf-8")
            clouds = [e.cloud if e.cloud is not None else np.zeros((0, 3), np.float32) for e in self.entries]
            counts_bytes = _npy_bytes(np.array([len(c) for c in clouds], dtype=np.int64))
            clouds_bytes = _npy_bytes(np.concatenate(clouds) if clouds else np.zeros((0, 3), np.float32))
            meta = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "identity": self.identity,
                "dim": self.dim,
                "count": self._n,
                "next_id": self._next_id,
                "descriptors_sha256": hashlib.sha256(desc_bytes).hexdigest(),
                "entries_sha256": hashlib.sha256(entries_bytes).hexdigest(),
                "clouds_sha256": hashlib.sha256(clouds_bytes).hexdigest(),
                "cloud_counts_sha256": hashlib.sha256(counts_bytes).hexdigest(),
                **{k: v for k, v in self.meta.items() if k not in _RESERVED_META},
            }
            _write_synced(tmp / _DESC, desc_bytes)
            _write_synced(tmp / _ENTRIES, entries_bytes)
            _write_synced(tmp / _CLOUDS, clouds_bytes)
            _write_synced(tmp / _COUNTS, counts_bytes)
            # meta.json last: a directory without it is never a database.
            _write_synced(tmp / _META, json.dumps(meta, indent=2, sort_keys=True, default=_json_default).encode())
            _fsync_dir(tmp)
            _swap_in(tmp, target)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return target

    def _entries_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(_COLUMNS)
        for e in self.entries:
            pose = np.asarray(e.pose, dtype=np.float64)[:3, :4].reshape(-1)
            writer.writerow(
                [e.id, repr(float(e.stamp)), repr(float(e.stamp_start)), repr(float(e.stamp_end))]
                + [repr(float(e.distance)), e.frame, e.session]
                + [repr(float(v)) for v in pose]
            )
        return buf.getvalue()

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        expected_identity: str | None = None,
        expected_dim: int | None = None,
        *,
        index: str = "exact",
    ) -> DescriptorDatabase:
        """Read a database directory; DatabaseError when it is missing, corrupt, truncated or from another model."""
        target = Path(path).absolute()
        if not (target / _META).exists():
            backup = _backup_of(target)
            if backup is not None and (backup / _META).exists():
                target = backup  # a save was interrupted between its two renames: the old copy is complete
            elif not target.exists():
                raise DatabaseError(f"no database at {target}")
        meta = _read_meta(target)
        if meta.get("format") != FORMAT or not isinstance(meta.get("format_version"), int):
            raise DatabaseError(f"{target / _META} is not a spherevlad_ros descriptor database")
        if meta["format_version"] > FORMAT_VERSION:
            raise DatabaseError(f"{target} has format version {meta['format_version']}; this build reads <= 1")
        try:
            dim, count, next_id = int(meta["dim"]), int(meta["count"]), int(meta["next_id"])
            identity = str(meta["identity"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatabaseError(f"{target / _META} lacks a valid {exc}") from exc
        if expected_dim is not None and dim != int(expected_dim):
            raise DatabaseError(f"database {target} holds {dim}-D descriptors, the descriptor makes {expected_dim}-D")
        if expected_identity is not None and identity != expected_identity:
            raise DatabaseError(
                f"database {target} was made with descriptor identity {identity[:16]}..., "
                f"not {str(expected_identity)[:16]}... (another model or settings): refusing to mix them"
            )
        desc_bytes = _read_checked(target / _DESC, meta.get("descriptors_sha256"))
        entries_bytes = _read_checked(target / _ENTRIES, meta.get("entries_sha256"))
        desc = _npy(desc_bytes, target / _DESC, np.float32, (count, dim))
        entries = _parse_entries(entries_bytes, target / _ENTRIES)
        if len(entries) != count:
            raise DatabaseError(f"{target / _ENTRIES} has {len(entries)} entries, meta.json says {count}")
        counts = _npy(
            _read_checked(target / _COUNTS, meta.get("cloud_counts_sha256")), target / _COUNTS, np.int64, (count,)
        )
        clouds_raw = _read_checked(target / _CLOUDS, meta.get("clouds_sha256"))
        clouds = _npy(clouds_raw, target / _CLOUDS, np.float32, (int(counts.sum()), 3))
        if np.any(counts < 0):
            raise DatabaseError(f"{target / _COUNTS} holds negative counts")
        for e, chunk in zip(entries, np.split(clouds, np.cumsum(counts)[:-1]) if count else [], strict=True):
            e.cloud = chunk if len(chunk) else None
        ids = np.array([e.id for e in entries], dtype=np.int64)
        if len(ids) and (np.any(np.diff(ids) <= 0) or ids[0] < 0 or ids[-1] >= next_id):
            raise DatabaseError(f"{target / _ENTRIES} ids are not increasing and below next_id")
        extra = {k: v for k, v in meta.items() if k not in _RESERVED_META}
        db = cls(dim, identity, extra, index=index)
        db._reserve(count)
        db._desc[:count] = desc
        db._sqnorm[:count] = np.einsum("ij,ij->i", desc, desc, dtype=np.float64)
        db._stamps[:count] = [e.stamp for e in entries]
        db._dists[:count] = [e.distance for e in entries]
        db._ids[:count] = ids
        db.entries = entries
        db._n = count
        db._next_id = next_id
        return db


_RESERVED_META = {
    "format",
    "format_version",
    "identity",
    "dim",
    "count",
    "next_id",
    "descriptors_sha256",
    "entries_sha256",
    "clouds_sha256",
    "cloud_counts_sha256",
}


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove_dead_temporaries(target: Path) -> None:
    """Delete half-written save directories left by processes that died (a kill -9 mid-save)."""
    for tmp in target.parent.glob(f".{target.name}.tmp-*"):
        pid = tmp.name.rsplit(".tmp-", 1)[-1].split("-", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except PermissionError:
            pass  # alive, owned by someone else


def _backup_of(target: Path) -> Path | None:
    backup = target.parent / f".{target.name}.old"
    return backup if backup.exists() else None


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _rename_exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _swap_in(tmp: Path, target: Path) -> None:
    """Make `tmp` the database at `target`, atomically where the platform allows."""
    parent = target.parent
    stale = _backup_of(target)
    if stale is not None and (target / _META).exists():
        shutil.rmtree(stale, ignore_errors=True)  # left by an earlier interrupted save; target is complete
    if target.exists() and not target.is_dir():
        raise DatabaseError(f"{target} exists and is not a directory")
    if target.exists() and _rename_exchange(tmp, target):
        _fsync_dir(parent)
        shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old database
        return
    if not target.exists():
        os.rename(tmp, target)
        _fsync_dir(parent)
        if stale is not None:
            shutil.rmtree(stale, ignore_errors=True)  # the new database supersedes an interrupted save's copy
        return
    # Fallback: two renames; load() picks up `.NAME.old` if a crash falls between them.
    backup = parent / f".{target.name}.old"
    if backup.exists():
        shutil.rmtree(backup)
    os.rename(target, backup)
    _fsync_dir(parent)
    os.rename(tmp, target)
    _fsync_dir(parent)
    shutil.rmtree(backup, ignore_errors=True)


def _read_meta(target: Path) -> dict[str, Any]:
    try:
        meta = json.loads((target / _META).read_text("utf-8"))
    except FileNotFoundError as exc:
        raise DatabaseError(f"{target} is not a database (no {_META})") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatabaseError(f"{target / _META} is corrupt: {exc}") from exc
    if not isinstance(meta, dict):
        raise DatabaseError(f"{target / _META} is corrupt: not an object")
    return meta


def _read_checked(path: Path, sha256: Any) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatabaseError(f"cannot read {path}: {exc}") from exc
    if not isinstance(sha256, str) or hashlib.sha256(data).hexdigest() != sha256:
        raise DatabaseError(f"{path} is truncated or corrupt (checksum differs from meta.json)")
    return data


def _npy(data: bytes, path: Path, dtype: type, shape: tuple[int, ...]) -> np.ndarray:
    """Parse .npy bytes without pickle and check dtype and shape."""
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DatabaseError(f"{path} is not a readable .npy file: {exc}") from exc
    if array.dtype != dtype or array.shape != shape:
        raise DatabaseError(f"{path} holds {array.dtype} {array.shape}, expected {np.dtype(dtype)} {shape}")
    return array


def _parse_entries(data: bytes, path: Path) -> list[DatabaseEntry]:
    try:
        rows = list(csv.reader(io.StringIO(data.decode("utf-8"))))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise DatabaseError(f"{path} is corrupt: {exc}") from exc
    if not rows or rows[0] != _COLUMNS:
        raise DatabaseError(f"{path} has an unexpected header")
    entries = []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(_COLUMNS):
            raise DatabaseError(f"{path} line {line}: {len(row)} columns, expected {len(_COLUMNS)}")
        try:
            pose = np.eye(4)
            pose[:3, :4] = np.array([float(v) for v in row[7:]]).reshape(3, 4)
            entries.append(
                DatabaseEntry(
                    id=int(row[0]),
                    stamp=float(row[1]),
                    stamp_start=float(row[2]),
                    stamp_end=float(row[3]),
                    distance=float(row[4]),
                    frame=row[5],
                    session=row[6],
                    pose=pose,
                )
            )
        except ValueError as exc:
            raise DatabaseError(f"{path} line {line}: {exc}") from exc
    return entries
