"""DescriptorDatabase: search (exact, faiss), exclusion, persistence, identity checks, corrupt files."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest

from spherevlad_ros.core.database import DatabaseEntry, DescriptorDatabase
from spherevlad_ros.errors import DatabaseError


def unit_rows(n: int, dim: int = 32, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def filled(n: int = 50, dim: int = 32, index: str = "exact", clouds: bool = True) -> DescriptorDatabase:
    db = DescriptorDatabase(dim, "sha-A", {"backend": "test", "submap": {"spacing": 3.0}}, index=index)
    rng = np.random.default_rng(1)
    for i, d in enumerate(unit_rows(n, dim)):
        pose = np.eye(4)
        pose[:3, 3] = [i, 2 * i, 0.5]
        cloud = rng.normal(size=(i % 5 * 10, 3)).astype(np.float32) if clouds else None
        db.add(d, DatabaseEntry(stamp=10.0 + i, pose=pose, frame="lidar", session="s,1", distance=3.0 * i, cloud=cloud))
    return db


def brute(db: DescriptorDatabase, q: np.ndarray, k: int, excluded: np.ndarray | None = None):
    d = np.linalg.norm(db.descriptors.astype(np.float64) - q, axis=1)
    if excluded is not None:
        d[excluded] = np.inf
    order = np.argsort(d, kind="stable")[:k]
    return db.ids[order], d[order]


def test_exact_search_matches_brute_force_with_exclusion():
    db = filled()
    q = unit_rows(1, seed=9)[0]
    res = db.search(q, 5)
    ids, d = brute(db, q, 5)
    np.testing.assert_array_equal(res.ids, ids)
    np.testing.assert_allclose(res.distances, d, atol=1e-5)
    mask = np.zeros(len(db), bool)
    mask[ids[:2]] = True
    res2 = db.search(q, 5, exclude=mask)
    assert not set(res2.ids) & set(ids[:2])
    np.testing.assert_array_equal(res2.ids, brute(db, q, 5, mask)[0])
    np.testing.assert_array_equal(db.search(q, 5, exclude=[int(ids[0])]).ids[:4], res.ids[1:5])


def test_search_edge_cases():
    db = DescriptorDatabase(8, "x")
    assert len(db.search(np.zeros(8), 3).ids) == 0
    db = filled(3, 8)
    assert len(db.search(unit_rows(1, 8)[0], 10).ids) == 3
    assert len(db.search(unit_rows(1, 8)[0], 10, exclude=np.ones(3, bool)).ids) == 0
    with pytest.raises(ValueError):
        db.search(np.zeros(7), 1)
    with pytest.raises(ValueError):
        db.add(np.full(8, np.nan), DatabaseEntry(stamp=0.0))
    with pytest.raises(ValueError):
        db.add(np.zeros(9), DatabaseEntry(stamp=0.0))


@pytest.mark.parametrize("index", ["faiss", "faiss_ivf"])
def test_faiss_index_gives_the_exact_results(index):
    pytest.importorskip("faiss")
    exact, indexed = filled(300, 32), filled(300, 32, index=index)
    rng = np.random.default_rng(3)
    for q in unit_rows(5, seed=4):
        mask = rng.random(300) < 0.1
        a, b = exact.search(q, 4, exclude=mask), indexed.search(q, 4, exclude=mask)
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_allclose(a.distances, b.distances, atol=1e-4)


def test_faiss_ivf_trains_on_a_large_database():
    pytest.importorskip("faiss")
    db = DescriptorDatabase(16, "x", index="faiss_ivf", ivf_nlist=8, ivf_nprobe=8)
    rows = unit_rows(2000, 16)
    db.add_batch(rows, [DatabaseEntry(stamp=float(i)) for i in range(2000)])
    q = rows[123] + 0.01
    assert db.search(q, 1).ids[0] == 123  # nprobe == nlist: exhaustive, so exact


def test_custom_distance_function_is_used():
    db = filled(20, 8)
    res = db.search(np.zeros(8), 3, distance=lambda q, rows: -np.arange(len(rows), dtype=float))
    np.testing.assert_array_equal(res.ids, [19, 18, 17])


def test_save_load_round_trip_and_ids_continue(tmp_path):
    db = filled()
    db.save(tmp_path / "db")
    back = DescriptorDatabase.load(tmp_path / "db", expected_identity="sha-A", expected_dim=32)
    assert len(back) == len(db) and back.identity == "sha-A" and back.meta["backend"] == "test"
    np.testing.assert_array_equal(back.descriptors, db.descriptors)
    for a, b in zip(db.entries, back.entries, strict=True):
        assert (a.id, a.stamp, a.frame, a.session, a.distance) == (b.id, b.stamp, b.frame, b.session, b.distance)
        np.testing.assert_array_equal(a.pose, b.pose)
        if a.cloud is None or len(a.cloud) == 0:
            assert b.cloud is None
        else:
            np.testing.assert_array_equal(a.cloud, b.cloud)
    assert back.add(unit_rows(1)[0], DatabaseEntry(stamp=99.0)) == 50
    back.save(tmp_path / "db")  # overwrite in place
    again = DescriptorDatabase.load(tmp_path / "db")
    assert len(again) == 51 and again.next_id == 51
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_explicit_ids_must_increase():
    db = DescriptorDatabase(4, "x")
    assert db.add(np.ones(4), DatabaseEntry(stamp=0.0, id=10)) == 10
    assert db.add(np.ones(4), DatabaseEntry(stamp=0.0)) == 11
    with pytest.raises(ValueError):
        db.add(np.ones(4), DatabaseEntry(stamp=0.0, id=5))


def test_other_model_or_dim_is_refused(tmp_path):
    filled().save(tmp_path / "db")
    with pytest.raises(DatabaseError, match="another model"):
        DescriptorDatabase.load(tmp_path / "db", expected_identity="sha-B")
    with pytest.raises(DatabaseError, match="32-D"):
        DescriptorDatabase.load(tmp_path / "db", expected_dim=512)


def corrupt_cases():
    def truncate(path, name):
        data = (path / name).read_bytes()
        (path / name).write_bytes(data[: len(data) // 2])

    def flip(path, name):
        data = bytearray((path / name).read_bytes())
        data[len(data) - 3] ^= 0xFF
        (path / name).write_bytes(bytes(data))

    return {
        "truncated descriptors": lambda p: truncate(p, "descriptors.npy"),
        "truncated entries": lambda p: truncate(p, "entries.csv"),
        "flipped descriptor byte": lambda p: flip(p, "descriptors.npy"),
        "flipped entries byte": lambda p: flip(p, "entries.csv"),
        "flipped cloud byte": lambda p: flip(p, "clouds.npy"),
        "missing descriptors": lambda p: (p / "descriptors.npy").unlink(),
        "missing cloud counts": lambda p: (p / "cloud_counts.npy").unlink(),
        "missing meta": lambda p: (p / "meta.json").unlink(),
        "meta not json": lambda p: (p / "meta.json").write_text("{nope"),
        "meta a list": lambda p: (p / "meta.json").write_text("[]"),
        "meta wrong format": lambda p: (p / "meta.json").write_text(json.dumps({"format": "x"})),
        "meta no dim": lambda p: _edit_meta(p, lambda m: m.pop("dim")),
        "meta count too big": lambda p: _edit_meta(p, lambda m: m.update(count=51)),
        "meta future version": lambda p: _edit_meta(p, lambda m: m.update(format_version=99)),
        "meta binary junk": lambda p: (p / "meta.json").write_bytes(b"\xff\xfe\x00"),
    }


def _edit_meta(path, edit):
    meta = json.loads((path / "meta.json").read_text())
    edit(meta)
    (path / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("case", list(corrupt_cases()))
def test_corrupt_or_truncated_database_gives_a_clear_error(tmp_path, case):
    filled().save(tmp_path / "db")
    corrupt_cases()[case](tmp_path / "db")
    with pytest.raises(DatabaseError):
        DescriptorDatabase.load(tmp_path / "db")


def test_pickled_object_array_is_refused_without_unpickling(tmp_path):
    """A descriptors.npy holding a pickle (with a matching checksum) must not be unpickled."""
    import hashlib

    filled(3, 4).save(tmp_path / "db")
    buf = io.BytesIO()
    np.save(buf, np.array([{"evil": 1}, None, None], dtype=object), allow_pickle=True)
    (tmp_path / "db" / "descriptors.npy").write_bytes(buf.getvalue())
    _edit_meta(tmp_path / "db", lambda m: m.update(descriptors_sha256=hashlib.sha256(buf.getvalue()).hexdigest()))
    with pytest.raises(DatabaseError, match=r"not a readable \.npy"):
        DescriptorDatabase.load(tmp_path / "db")


def test_no_database_and_a_file_in_the_way(tmp_path):
    with pytest.raises(DatabaseError, match="no database"):
        DescriptorDatabase.load(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatabaseError):
        DescriptorDatabase.load(tmp_path / "empty")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatabaseError):
        filled(2, 4).save(tmp_path / "file")


def test_interrupted_fallback_swap_recovers_the_old_copy(tmp_path):
    """The two-rename fallback: a crash between the renames leaves `.NAME.old`, which load() uses."""
    filled(5, 4).save(tmp_path / "db")
    shutil.move(tmp_path / "db", tmp_path / ".db.old")
    assert len(DescriptorDatabase.load(tmp_path / "db")) == 5
    filled(7, 4).save(tmp_path / "db")  # a later save completes normally and cleans the stale copy
    assert len(DescriptorDatabase.load(tmp_path / "db")) == 7
    assert not (tmp_path / ".db.old").exists()


def test_empty_database_round_trip(tmp_path):
    DescriptorDatabase(16, "x").save(tmp_path / "db")
    back = DescriptorDatabase.load(tmp_path / "db", expected_identity="x", expected_dim=16)
    assert len(back) == 0 and back.next_id == 0


@pytest.mark.parametrize("index", ["exact", "faiss"])
def test_entry_views_are_searched_as_their_entry_and_persisted(tmp_path, index):
    if index != "exact":
        pytest.importorskip("faiss")
    db = filled(30, index=index)
    q = unit_rows(1, seed=11)[0]
    plain = db.search(q, 3)
    assert q.tolist() not in db.descriptors.tolist()
    views = np.stack([unit_rows(1, seed=12)[0], q])  # the second view of this entry is the query itself
    db.add(unit_rows(1, seed=13)[0], DatabaseEntry(stamp=50.0, distance=200.0, views=views))
    found = db.search(q, 3)
    assert found.ids[0] == 30 and found.distances[0] < 1e-3
    np.testing.assert_array_equal(found.ids[1:], plain.ids[:2])
    assert 30 not in db.search(q, 3, exclude=[30]).ids  # excluded with its entry
    assert db.view_rows.tolist() == [30, 30] and db.view_descriptors.shape == (2, 32)
    db.save(tmp_path / "db")
    back = DescriptorDatabase.load(tmp_path / "db", index=index)
    np.testing.assert_array_equal(back.entries[30].views, views)
    assert back.entries[0].views is None and back.search(q, 3).ids.tolist() == found.ids.tolist()
    with pytest.raises(ValueError, match="views"):
        db.add(unit_rows(1)[0], DatabaseEntry(stamp=51.0, views=np.full((1, 32), np.nan)))


def test_a_database_without_view_files_loads_without_views(tmp_path):
    import json

    filled(5).save(tmp_path / "db")
    meta = json.loads((tmp_path / "db" / "meta.json").read_text())
    for key, name in (("views_sha256", "views.npy"), ("view_counts_sha256", "view_counts.npy")):
        del meta[key]
        (tmp_path / "db" / name).unlink()
    (tmp_path / "db" / "meta.json").write_text(json.dumps(meta))
    back = DescriptorDatabase.load(tmp_path / "db")
    assert len(back) == 5 and all(e.views is None for e in back.entries) and len(back.view_rows) == 0
