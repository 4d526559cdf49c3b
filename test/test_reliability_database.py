"""Hostile database directories and paths (issue 17, items 1, 2, 6, 7, 8): a save never destroys files that are
not ours, a symlinked path is followed, FIFOs and devices are never opened, every field is validated, and
any corrupt file is a DatabaseError naming the problem."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from spherevlad_ros.core.database import DescriptorDatabase
from spherevlad_ros.core.types import DatabaseEntry
from spherevlad_ros.errors import DatabaseError


def small_db(n: int = 5, dim: int = 8) -> DescriptorDatabase:
    db = DescriptorDatabase(dim, "identity", {"backend": "test"})
    rows = np.eye(n, dim, dtype=np.float32)
    cloud = np.ones((3, 3), np.float32)
    db.add_batch(rows, [DatabaseEntry(stamp=10.0 + i, distance=float(i), cloud=cloud) for i in range(n)])
    return db


def rewrite(path: Path, name: str, data: bytes, key: str | None) -> None:
    """Replace one file of a saved database and recompute its checksum in meta.json (a 'valid' hostile file)."""
    (path / name).write_bytes(data)
    if key:
        meta = json.loads((path / "meta.json").read_text())
        meta[key] = hashlib.sha256(data).hexdigest()
        (path / "meta.json").write_text(json.dumps(meta))


def edit_meta(path: Path, **values) -> None:
    meta = json.loads((path / "meta.json").read_text())
    meta.update(values)
    (path / "meta.json").write_text(json.dumps(meta))


def npy(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def finishes(fn, timeout: float = 60.0):
    """Run fn on a thread; (finished, exception). A hang shows as finished False instead of a stuck test run."""
    box: list = []

    def run():
        try:
            fn()
            box.append(None)
        except Exception as exc:  # the test inspects it
            box.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    return (not t.is_alive()), (box[0] if box else None)


# ------------------------------------------------------------------------------------------- item 1: not ours


def test_save_refuses_a_directory_that_is_not_a_database(tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "my_map.pcd").write_text("precious")
    (maps / "notes").mkdir()
    with pytest.raises(DatabaseError, match=r"not a spherevlad_ros database.*refusing"):
        small_db().save(maps)
    assert (maps / "my_map.pcd").read_text() == "precious" and (maps / "notes").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]  # no temporary left


def test_save_refuses_a_database_with_foreign_files_and_replaces_a_clean_one(tmp_path):
    path = tmp_path / "db"
    small_db(3).save(path)
    small_db(4).save(path)  # ours: replaced
    assert len(DescriptorDatabase.load(path)) == 4
    (path / "user.txt").write_text("mine")
    with pytest.raises(DatabaseError, match=r"user\.txt"):
        small_db(5).save(path)
    assert (path / "user.txt").read_text() == "mine" and len(DescriptorDatabase.load(path)) == 4


def test_save_accepts_an_empty_directory_and_refuses_a_foreign_meta(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    small_db().save(empty)
    assert len(DescriptorDatabase.load(empty)) == 5
    other = tmp_path / "other"
    other.mkdir()
    (other / "meta.json").write_text('{"format": "something else"}')
    with pytest.raises(DatabaseError, match="not a spherevlad_ros database"):
        small_db().save(other)
    assert (other / "meta.json").read_text() == '{"format": "something else"}'


def test_save_to_home_via_tilde_is_refused(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    (home / ".bashrc").write_text("alias x=y")
    monkeypatch.setenv("HOME", str(home))
    with pytest.raises(DatabaseError, match="refusing"):
        small_db().save("~")
    assert (home / ".bashrc").read_text() == "alias x=y"


# ------------------------------------------------------------------------------------------- item 2: symlinks


def test_a_symlinked_database_path_is_followed(tmp_path):
    real = tmp_path / "real_db"
    link = tmp_path / "db_link"
    small_db(3).save(real)
    link.symlink_to(real, target_is_directory=True)
    small_db(6).save(link)
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert len(DescriptorDatabase.load(real)) == 6 and len(DescriptorDatabase.load(link)) == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db_link", "real_db"]  # nothing stranded


def test_a_dangling_symlink_creates_its_target(tmp_path):
    link = tmp_path / "db_link"
    link.symlink_to(tmp_path / "later", target_is_directory=True)
    small_db().save(link)
    assert link.is_symlink() and len(DescriptorDatabase.load(tmp_path / "later")) == 5


# ------------------------------------------------------------------------------------------- item 6: special files


def test_a_fifo_as_meta_file_is_refused_without_blocking(tmp_path):
    path = tmp_path / "db"
    small_db().save(path)
    (path / "meta.json").unlink()
    os.mkfifo(path / "meta.json")
    done, exc = finishes(lambda: DescriptorDatabase.load(path))
    assert done, "load blocked on a FIFO"
    assert isinstance(exc, DatabaseError) and "FIFO" in str(exc)


@pytest.mark.parametrize("name", ["clouds.npy", "descriptors.npy", "entries.csv"])
def test_a_data_file_linked_to_dev_zero_is_refused(tmp_path, name):
    path = tmp_path / "db"
    small_db().save(path)
    (path / name).unlink()
    (path / name).symlink_to("/dev/zero")
    done, exc = finishes(lambda: DescriptorDatabase.load(path))
    assert done and isinstance(exc, DatabaseError) and "character device" in str(exc), exc


def test_a_file_larger_than_the_meta_allows_is_refused_before_reading(tmp_path):
    path = tmp_path / "db"
    small_db().save(path)
    with open(path / "clouds.npy", "r+b") as f:
        f.truncate(1 << 30)  # sparse 1 GB: reading it would take the memory
    with pytest.raises(DatabaseError, match=r"more than meta\.json allows"):
        DescriptorDatabase.load(path)


# ------------------------------------------------------------------------------------------- item 7: every field


@pytest.mark.parametrize(
    "case, needle",
    [
        ("nan_descriptor", "descriptors row 2"),
        ("inf_pose", "pose"),
        ("nan_stamp", "stamp"),
        ("inf_cloud", "cloud"),
        ("negative_next_id", "next_id"),
        ("huge_next_id", "next_id"),
        ("float_count", "count"),
        ("bool_dim", "dim"),
    ],
)
def test_bad_values_with_valid_checksums_are_refused_naming_the_field(tmp_path, case, needle):
    path = tmp_path / "db"
    db = small_db()
    db.save(path)
    if case == "nan_descriptor":
        desc = db.descriptors.copy()
        desc[2, 0] = np.nan
        rewrite(path, "descriptors.npy", npy(desc), "descriptors_sha256")
    elif case == "inf_cloud":
        clouds = np.ones((15, 3), np.float32)
        clouds[4] = np.inf
        rewrite(path, "clouds.npy", npy(clouds), "clouds_sha256")
    elif case in ("inf_pose", "nan_stamp"):
        lines = (path / "entries.csv").read_text().splitlines()
        cells = lines[2].split(",")
        cells[-1 if case == "inf_pose" else 1] = "inf" if case == "inf_pose" else "nan"
        lines[2] = ",".join(cells)
        rewrite(path, "entries.csv", ("\n".join(lines) + "\n").encode(), "entries_sha256")
    elif case == "negative_next_id":
        edit_meta(path, next_id=-5)
    elif case == "huge_next_id":
        edit_meta(path, next_id=2**70)
    elif case == "float_count":
        edit_meta(path, count=5.0)
    elif case == "bool_dim":
        edit_meta(path, dim=True)
    with pytest.raises(DatabaseError, match=needle):
        DescriptorDatabase.load(path)


@pytest.mark.parametrize("case", ["negative_next_id", "huge_next_id", "inf_stamp"])
def test_save_refuses_what_load_would_refuse(tmp_path, case):
    """A next_id of -5 was saved, then refused on load: with load_on_start the node could not start again."""
    db = small_db()
    if case == "negative_next_id":
        db._next_id = -5
    elif case == "huge_next_id":
        db._next_id = 2**70
    else:
        db.entries[1].stamp = float("inf")
    with pytest.raises(DatabaseError, match="stamp" if case == "inf_stamp" else "next_id"):
        db.save(tmp_path / "db")
    assert not (tmp_path / "db").exists()


# ------------------------------------------------------------------------------------------- item 8: parser limits


@pytest.mark.parametrize("case", ["deep", "digits", "huge_meta"])
def test_deep_json_and_huge_numbers_are_database_errors(tmp_path, case):
    path = tmp_path / "db"
    small_db().save(path)
    if case == "deep":
        text = "[" * 100_000 + "]" * 100_000
    elif case == "digits":
        meta = json.loads((path / "meta.json").read_text())
        text = json.dumps(meta).replace('"count": 5', '"count": ' + "9" * 5000)
    else:  # a valid meta.json padded beyond 1 MB: refused by its size, before it is parsed
        meta = json.loads((path / "meta.json").read_text())
        text = json.dumps({**meta, "pad": "x" * (2 << 20)})
    (path / "meta.json").write_text(text)
    with pytest.raises(DatabaseError, match=r"meta\.json is \d+ bytes" if case == "huge_meta" else "corrupt"):
        DescriptorDatabase.load(path)


# ------------------------------------------------------------------------------- red-team cases that held before


@pytest.mark.parametrize("fault", ["disk_full", "read_only"])
def test_a_save_that_the_filesystem_refuses_keeps_the_old_database(tmp_path, monkeypatch, fault):
    """Disk full part-way through the files, or a read-only filesystem: the error says so, the old database is
    still there and loads, and no temporary directory is left behind."""
    from spherevlad_ros.core import database_store

    path = tmp_path / "db"
    small_db(3).save(path)
    if fault == "disk_full":
        write = database_store._write_synced

        def full(target: Path, data: bytes) -> None:
            if target.name == "clouds.npy":
                target.write_bytes(data[: len(data) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))
            write(target, data)

        monkeypatch.setattr(database_store, "_write_synced", full)
    else:
        mkdir = Path.mkdir

        def read_only(self: Path, *args, **kwargs) -> None:
            if ".tmp-" in self.name:
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
            mkdir(self, *args, **kwargs)

        monkeypatch.setattr(Path, "mkdir", read_only)
    with pytest.raises(OSError, match="No space left" if fault == "disk_full" else "Read-only file system"):
        small_db(6).save(path)
    monkeypatch.undo()
    assert len(DescriptorDatabase.load(path)) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db"]
