"""Crash-safe directory format of the descriptor database.

On disk a database is a directory holding
  meta.json        format version, back end, identity (model sha256), dim, count, submap parameters, checksums
  descriptors.npy  float32 (count, dim), read with allow_pickle=False
  entries.csv      id, stamps, travelled distance, frame, session, pose (12 values, row-major 3x4)
  clouds.npy       float32 (P, 3): the submaps' (downsampled) points kept for geometric verification,
  cloud_counts.npy int64 (count,): how many of those points belong to each entry (0 = none kept)
  views.npy        float32 (V, dim): descriptors of the entries' one-sided cuts, searched as their entries too,
  view_counts.npy  int64 (count,): how many of those belong to each entry (both absent in older databases: none)
`write_database` writes a complete new directory next to the target, fsyncs it, then swaps it in with one atomic
rename (renameat2 RENAME_EXCHANGE; plain renames plus recovery on read where that is missing), so a kill -9
at any moment leaves the old or the new database loadable, never a mix.
"""

from __future__ import annotations

import csv
import ctypes
import hashlib
import io
import json
import os
import shutil
import stat
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.files import file_kind
from spherevlad_ros.core.types import DatabaseEntry
from spherevlad_ros.errors import DatabaseError

FORMAT = "spherevlad_ros.descriptor_database"
FORMAT_VERSION = 1
_META, _DESC, _ENTRIES = "meta.json", "descriptors.npy", "entries.csv"
_CLOUDS, _COUNTS = "clouds.npy", "cloud_counts.npy"
_VIEWS, _VIEW_COUNTS = "views.npy", "view_counts.npy"
_FILES = frozenset({_META, _DESC, _ENTRIES, _CLOUDS, _COUNTS, _VIEWS, _VIEW_COUNTS})
MAX_META_BYTES = 1 << 20
MAX_DIM = 1 << 20
MAX_ID = 1 << 62  # ids are int64 in memory; far below its limit so a session can always add more
_NPY_HEADER = 1 << 16  # an .npy header is at most this long (format 2/3 headers included)
_ROW_BYTES = 4096  # an entries.csv row: 19 numbers and two short names
_COLUMNS = ["id", "stamp", "stamp_start", "stamp_end", "distance", "frame", "session"] + [
    f"T{r}{c}" for r in range(3) for c in range(4)
]


@dataclass
class StoredDatabase:
    """What a database directory holds."""

    dim: int
    identity: str
    next_id: int
    descriptors: np.ndarray
    entries: list[DatabaseEntry]
    meta: dict[str, Any]
    """The caller's metadata (back end, submap settings, ...), without the format's own keys."""


def write_database(
    path: str | os.PathLike[str],
    identity: str,
    dim: int,
    next_id: int,
    descriptors: np.ndarray,
    entries: list[DatabaseEntry],
    meta: dict[str, Any],
) -> Path:
    """Write a database to directory `path` atomically (old or new survives any crash); returns the path.

    `path` may be a symbolic link to the directory (it is followed). An existing directory is replaced only when it
    is empty or a database of ours (our meta.json and nothing but our files); anything else is refused with a
    DatabaseError, as are values that `read_database` would refuse (NaN/Inf, ids, next_id).
    """
    target = Path(os.path.realpath(Path(path).expanduser()))
    validate_contents(dim, next_id, descriptors, entries, "cannot save")
    check_replaceable(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_temporaries(target)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        desc_bytes = _npy_bytes(np.ascontiguousarray(descriptors))
        entries_bytes = _entries_csv(entries).encode("utf-8")
        clouds = [e.cloud if e.cloud is not None else np.zeros((0, 3), np.float32) for e in entries]
        counts_bytes = _npy_bytes(np.array([len(c) for c in clouds], dtype=np.int64))
        clouds_bytes = _npy_bytes(np.concatenate(clouds) if clouds else np.zeros((0, 3), np.float32))
        views = [e.views if e.views is not None else np.zeros((0, dim), np.float32) for e in entries]
        view_counts_bytes = _npy_bytes(np.array([len(v) for v in views], dtype=np.int64))
        views_bytes = _npy_bytes(np.concatenate(views).astype(np.float32) if views else np.zeros((0, dim), np.float32))
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "identity": identity,
            "dim": dim,
            "count": len(entries),
            "next_id": next_id,
            "descriptors_sha256": hashlib.sha256(desc_bytes).hexdigest(),
            "entries_sha256": hashlib.sha256(entries_bytes).hexdigest(),
            "clouds_sha256": hashlib.sha256(clouds_bytes).hexdigest(),
            "cloud_counts_sha256": hashlib.sha256(counts_bytes).hexdigest(),
            "views_sha256": hashlib.sha256(views_bytes).hexdigest(),
            "view_counts_sha256": hashlib.sha256(view_counts_bytes).hexdigest(),
            **{k: v for k, v in meta.items() if k not in _RESERVED_META},
        }
        _write_synced(tmp / _DESC, desc_bytes)
        _write_synced(tmp / _ENTRIES, entries_bytes)
        _write_synced(tmp / _CLOUDS, clouds_bytes)
        _write_synced(tmp / _COUNTS, counts_bytes)
        _write_synced(tmp / _VIEWS, views_bytes)
        _write_synced(tmp / _VIEW_COUNTS, view_counts_bytes)
        # meta.json last: a directory without it is never a database.
        _write_synced(tmp / _META, json.dumps(meta, indent=2, sort_keys=True, default=_json_default).encode())
        _fsync_dir(tmp)
        _swap_in(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def check_replaceable(target: Path) -> None:
    """DatabaseError unless `target` is absent, an empty directory or a database directory of ours."""
    if not os.path.lexists(target):
        return
    if not target.is_dir():
        raise DatabaseError(f"{target} exists and is not a directory: refusing to replace it with a database")
    try:
        names = set(os.listdir(target))
    except OSError as exc:
        raise DatabaseError(f"cannot list {target}: {exc}") from exc
    if not names:
        return
    if _META not in names:
        raise DatabaseError(
            f"{target} is not a spherevlad_ros database (no {_META}, it holds {_some(names)}): refusing to replace "
            "a directory that is not ours; set database.path to a new or empty directory"
        )
    meta = _read_meta(target)
    if meta.get("format") != FORMAT:
        raise DatabaseError(f"{target / _META} is not a spherevlad_ros database's: refusing to replace {target}")
    foreign = names - _FILES
    if foreign:
        raise DatabaseError(
            f"{target} holds files that are not part of a database ({_some(foreign)}): refusing to replace it; "
            "move them or set database.path to a new or empty directory"
        )


def _some(names: set[str], n: int = 5) -> str:
    listed = sorted(names)
    return ", ".join(listed[:n]) + (f" and {len(listed) - n} more" if len(listed) > n else "")


def validate_contents(dim: int, next_id: int, descriptors: np.ndarray, entries: list[DatabaseEntry], what: str) -> None:
    """DatabaseError naming the first field that a database may not hold (shared by save and load)."""
    if isinstance(dim, bool) or not isinstance(dim, int | np.integer) or not 1 <= dim <= MAX_DIM:
        raise DatabaseError(f"{what}: dim = {dim!r} is not an integer in 1 .. {MAX_DIM}")
    if isinstance(next_id, bool) or not isinstance(next_id, int | np.integer) or not 0 <= next_id <= MAX_ID:
        raise DatabaseError(f"{what}: next_id = {_short(next_id)} is not an integer in 0 .. 2^62")
    if descriptors.shape != (len(entries), dim):
        raise DatabaseError(f"{what}: descriptors have shape {descriptors.shape}, expected {(len(entries), dim)}")
    if not np.all(np.isfinite(descriptors)):
        row = int(np.flatnonzero(~np.all(np.isfinite(descriptors), axis=1))[0])
        raise DatabaseError(f"{what}: descriptors row {row} holds NaN or Inf")
    previous = -1
    for row, e in enumerate(entries):
        where = f"{what}: entry {row} (id {e.id})"
        if isinstance(e.id, bool) or not isinstance(e.id, int | np.integer) or not previous < e.id < next_id:
            raise DatabaseError(f"{where}: id is not increasing and below next_id = {next_id}")
        previous = int(e.id)
        for name, unknown_ok in (("stamp", False), ("stamp_start", True), ("stamp_end", True), ("distance", False)):
            value = getattr(e, name)
            number = isinstance(value, float | int | np.floating | np.integer)
            if not number or not (np.isfinite(value) or (unknown_ok and np.isnan(value))):
                allowed = "a finite number or NaN (unknown)" if unknown_ok else "a finite number"
                raise DatabaseError(f"{where}: {name} = {value!r} is not {allowed}")
        pose = np.asarray(e.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise DatabaseError(f"{where}: pose is not a finite 4x4 matrix")
        if e.cloud is not None and not np.all(np.isfinite(e.cloud)):
            raise DatabaseError(f"{where}: cloud holds NaN or Inf points")
        if e.views is not None:
            views = np.asarray(e.views)
            if views.ndim != 2 or views.shape[1] != dim or not np.all(np.isfinite(views)):
                raise DatabaseError(f"{where}: views are not finite ({dim},)-descriptors")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:20] + f"...({len(text)} characters)"


def _entries_csv(entries: list[DatabaseEntry]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(_COLUMNS)
    for e in entries:
        pose = np.asarray(e.pose, dtype=np.float64)[:3, :4].reshape(-1)
        writer.writerow(
            [e.id, repr(float(e.stamp)), repr(float(e.stamp_start)), repr(float(e.stamp_end))]
            + [repr(float(e.distance)), e.frame, e.session]
            + [repr(float(v)) for v in pose]
        )
    return buf.getvalue()


def read_database(
    path: str | os.PathLike[str], expected_identity: str | None = None, expected_dim: int | None = None
) -> StoredDatabase:
    """Read a database directory; DatabaseError when it is missing, corrupt, truncated or from another model.

    Only regular files are opened (never a FIFO or a device), and each file's size is checked against meta.json
    before it is read. Every field is validated (`validate_contents`).
    """
    target = Path(os.path.realpath(Path(path).expanduser()))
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
    for key, high in (("dim", MAX_DIM), ("count", MAX_ID), ("next_id", MAX_ID)):
        value = meta.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= high:
            raise DatabaseError(f"{target / _META}: {key} = {_short(value)} is not an integer in 0 .. {high}")
    dim, count, next_id = meta["dim"], meta["count"], meta["next_id"]
    if not isinstance(meta.get("identity"), str):
        raise DatabaseError(f"{target / _META}: identity = {_short(meta.get('identity'))} is not a string")
    identity = meta["identity"]
    if dim < 1 or next_id < count:
        raise DatabaseError(f"{target / _META}: dim = {dim}, count = {count}, next_id = {next_id} do not fit together")
    if expected_dim is not None and dim != int(expected_dim):
        raise DatabaseError(f"database {target} holds {dim}-D descriptors, the descriptor makes {expected_dim}-D")
    if expected_identity is not None and identity != expected_identity:
        raise DatabaseError(
            f"database {target} was made with descriptor identity {identity[:16]}..., "
            f"not {str(expected_identity)[:16]}... (another model or settings): refusing to mix them"
        )
    desc_bytes = _read_checked(target / _DESC, meta.get("descriptors_sha256"), _NPY_HEADER + 4 * count * dim)
    entries_bytes = _read_checked(target / _ENTRIES, meta.get("entries_sha256"), _ROW_BYTES * (count + 1))
    desc = _npy(desc_bytes, target / _DESC, np.float32, (count, dim))
    entries = _parse_entries(entries_bytes, target / _ENTRIES)
    if len(entries) != count:
        raise DatabaseError(f"{target / _ENTRIES} has {len(entries)} entries, meta.json says {count}")
    counts_raw = _read_checked(target / _COUNTS, meta.get("cloud_counts_sha256"), _NPY_HEADER + 8 * count)
    counts = _npy(counts_raw, target / _COUNTS, np.int64, (count,))
    if np.any(counts < 0) or np.any(counts > MAX_ID // 16):
        raise DatabaseError(f"{target / _COUNTS} holds negative or impossible counts")
    total = int(counts.sum(dtype=np.float64)) if count else 0
    clouds_raw = _read_checked(target / _CLOUDS, meta.get("clouds_sha256"), _NPY_HEADER + 12 * total)
    clouds = _npy(clouds_raw, target / _CLOUDS, np.float32, (total, 3))
    for e, chunk in zip(entries, np.split(clouds, np.cumsum(counts)[:-1]) if count else [], strict=True):
        e.cloud = chunk if len(chunk) else None
    if "view_counts_sha256" in meta:  # databases written before the one-sided cuts have none
        raw = _read_checked(target / _VIEW_COUNTS, meta.get("view_counts_sha256"), _NPY_HEADER + 8 * count)
        view_counts = _npy(raw, target / _VIEW_COUNTS, np.int64, (count,))
        if np.any(view_counts < 0) or np.any(view_counts > 64):
            raise DatabaseError(f"{target / _VIEW_COUNTS} holds negative or impossible counts")
        total = int(view_counts.sum()) if count else 0
        raw = _read_checked(target / _VIEWS, meta.get("views_sha256"), _NPY_HEADER + 4 * total * dim)
        views = _npy(raw, target / _VIEWS, np.float32, (total, dim))
        for e, chunk in zip(entries, np.split(views, np.cumsum(view_counts)[:-1]) if count else [], strict=True):
            e.views = chunk if len(chunk) else None
    validate_contents(dim, next_id, desc, entries, f"{target} is corrupt")
    extra = {k: v for k, v in meta.items() if k not in _RESERVED_META}
    return StoredDatabase(dim, identity, next_id, desc, entries, extra)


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
    "views_sha256",
    "view_counts_sha256",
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


def _read_regular(path: Path, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most `max_bytes`; DatabaseError for anything else (FIFO, device, ...)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise DatabaseError(f"cannot open {path}: {exc}") from exc
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise DatabaseError(f"{path} is not a regular file (it is {file_kind(info.st_mode)}): refusing to read it")
        if info.st_size > max_bytes:
            raise DatabaseError(f"{path} is {info.st_size} bytes, more than meta.json allows ({max_bytes})")
        chunks, size = [], 0
        while True:
            chunk = os.read(fd, min(1 << 24, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
            if size > max_bytes:
                raise DatabaseError(f"{path} grew beyond {max_bytes} bytes while it was read")
        return b"".join(chunks)
    except OSError as exc:
        raise DatabaseError(f"cannot read {path}: {exc}") from exc
    finally:
        os.close(fd)


def _read_meta(target: Path) -> dict[str, Any]:
    try:
        meta = json.loads(_read_regular(target / _META, MAX_META_BYTES).decode("utf-8"))
    except FileNotFoundError as exc:
        raise DatabaseError(f"{target} is not a database (no {_META})") from exc
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: bad JSON, 5000-digit numbers
        raise DatabaseError(f"{target / _META} is corrupt: {type(exc).__name__}: {str(exc)[:200]}") from exc
    if not isinstance(meta, dict):
        raise DatabaseError(f"{target / _META} is corrupt: not an object")
    return meta


def _read_checked(path: Path, sha256: Any, max_bytes: int) -> bytes:
    try:
        data = _read_regular(path, max_bytes)
    except FileNotFoundError as exc:
        raise DatabaseError(f"cannot read {path}: it does not exist") from exc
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
