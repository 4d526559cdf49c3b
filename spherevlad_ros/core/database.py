"""Descriptor database: exact (numpy) or faiss search behind one interface; files in core/database_store.py."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.database_store import read_database, write_database
from spherevlad_ros.core.types import DatabaseEntry
from spherevlad_ros.errors import ConfigError, DatabaseError

INDEXES = ("exact", "faiss", "faiss_ivf")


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
            raise ConfigError(f"database dim must be positive, got {dim}")
        if index not in INDEXES:
            raise ConfigError(f"database index must be one of {INDEXES}, got {index!r}")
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
        # descriptors of the entries' one-sided cuts, each searched as its entry (row) too
        self._vdesc = np.zeros((0, self.dim), np.float32)
        self._vsqnorm = np.zeros(0, np.float64)
        self._vrow = np.zeros(0, np.int64)
        self._vn = 0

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

    @property
    def view_descriptors(self) -> np.ndarray:
        """Descriptors of the entries' one-sided cuts, float32 (V, dim) (a view: do not modify)."""
        return self._vdesc[: self._vn]

    @property
    def view_rows(self) -> np.ndarray:
        """The row of the entry each of `view_descriptors` belongs to."""
        return self._vrow[: self._vn]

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
        self._grow(("_desc", "_sqnorm", "_stamps", "_dists", "_ids"), n, self._n)

    def _grow(self, names: tuple[str, ...], n: int, used: int) -> None:
        """Room for n rows in the named arrays (first axis; capacity doubled), keeping their `used` first rows."""
        arrays = [getattr(self, name) for name in names]
        if n <= len(arrays[0]):
            return
        cap = max(n, 2 * len(arrays[0]), 64)
        for name, old in zip(names, arrays, strict=True):
            grown = np.zeros((cap, *old.shape[1:]), old.dtype)
            grown[:used] = old[:used]
            setattr(self, name, grown)

    def add(self, descriptor: np.ndarray, entry: DatabaseEntry) -> int:
        """Store one descriptor; returns its id (ids keep increasing across save/load)."""
        return int(self.add_batch(np.asarray(descriptor).reshape(1, -1), [entry])[0])

    def add_batch(self, descriptors: np.ndarray, entries: Iterable[DatabaseEntry]) -> np.ndarray:
        """Store several descriptors at once (faster for large maps); returns their ids."""
        desc = np.asarray(descriptors, dtype=np.float32)
        entries = list(entries)
        if desc.ndim != 2 or desc.shape[1] != self.dim:
            raise DatabaseError(f"descriptor shape {desc.shape} does not match database dim {self.dim}")
        if len(entries) != len(desc):
            raise DatabaseError("one entry per descriptor is needed")
        if not np.all(np.isfinite(desc)):
            raise DatabaseError("descriptor contains NaN or Inf")
        views = [None if e.views is None else np.ascontiguousarray(e.views, dtype=np.float32) for e in entries]
        for v in views:
            if v is not None and (v.ndim != 2 or v.shape[1] != self.dim or not np.isfinite(v).all()):
                raise DatabaseError(f"entry views must be finite (V, {self.dim}) descriptors")
        n0, n1 = self._n, self._n + len(desc)
        self._reserve(n1)
        self._desc[n0:n1] = desc
        self._sqnorm[n0:n1] = np.einsum("ij,ij->i", desc, desc, dtype=np.float64)
        ids = np.empty(len(entries), np.int64)
        next_id = self._next_id
        for i, e in enumerate(entries):
            if e.id >= 0 and e.id < next_id:
                raise DatabaseError(f"entry id {e.id} is not above the last id {next_id - 1}")
            ids[i] = e.id if e.id >= 0 else next_id
            next_id = int(ids[i]) + 1
        self._ids[n0:n1] = ids
        for i, e in enumerate(entries):
            e.id = int(ids[i])
            e.pose = np.asarray(e.pose, dtype=np.float64).reshape(4, 4)
            if e.cloud is not None:
                e.cloud = np.ascontiguousarray(np.asarray(e.cloud, dtype=np.float32).reshape(-1, 3))
            e.views = views[i]
            self._stamps[n0 + i] = e.stamp
            self._dists[n0 + i] = e.distance
        self.entries.extend(entries)
        self._n = n1
        self._next_id = next_id
        self._add_views(entries, n0)
        return ids

    def _add_views(self, entries: list[DatabaseEntry], first_row: int) -> None:
        views, rows = [], []
        for i, e in enumerate(entries):
            if e.views is not None and len(e.views):
                views.append(e.views)
                rows.append(np.full(len(e.views), first_row + i, np.int64))
        if not views:
            return
        new = np.concatenate(views)
        n0, n1 = self._vn, self._vn + len(new)
        self._grow(("_vdesc", "_vsqnorm", "_vrow"), n1, n0)
        self._vdesc[n0:n1] = new
        self._vsqnorm[n0:n1] = np.einsum("ij,ij->i", new, new, dtype=np.float64)
        self._vrow[n0:n1] = np.concatenate(rows)
        self._vn = n1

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
            raise DatabaseError(f"query dim {q.shape[0]} does not match database dim {self.dim}")
        mask = self._exclusion_mask(exclude)
        n_allowed = self._n - (int(mask.sum()) if mask is not None else 0)
        k = min(int(k), n_allowed)
        if k <= 0:
            return SearchResult(np.zeros(0, np.int64), np.zeros(0, np.float64))
        if distance is not None:
            rows = np.flatnonzero(~mask) if mask is not None else np.arange(self._n)
            d = np.asarray(distance(q, self._desc[rows]), dtype=np.float64)
            found = self._top(rows, d, k)
        else:
            found = None
            if self.index_kind != "exact" and self._n >= 1:
                found = self._faiss_search(q, k, mask)
            if found is None:
                found = self._exact(q, k, mask)
        return self._with_views(found, q, k, mask, distance) if self._vn else found

    def view_distances(
        self, q: np.ndarray, distance: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    ) -> np.ndarray:
        """Per row, the smallest distance from q to the entry's one-sided cuts (inf for an entry without)."""
        views = self._vdesc[: self._vn]
        if distance is None:
            d2 = self._vsqnorm[: self._vn] - 2.0 * (views @ q).astype(np.float64) + float(q @ q)
            d = np.sqrt(np.maximum(d2, 0.0))
        else:
            d = np.asarray(distance(q, views), dtype=np.float64)
        best = np.full(self._n, np.inf)
        np.minimum.at(best, self._vrow[: self._vn], d)
        return best

    def _with_views(
        self,
        found: SearchResult,
        q: np.ndarray,
        k: int,
        mask: np.ndarray | None,
        distance: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
    ) -> SearchResult:
        """`found` (the entries' own descriptors) merged with the entries' cuts: each entry at its smaller distance."""
        best = self.view_distances(q, distance)
        if mask is not None:
            best[mask] = np.inf
        found_rows = np.array([self.row_of(int(i)) for i in found.ids], np.int64)
        best[found_rows] = np.minimum(best[found_rows], found.distances)
        rows = np.flatnonzero(np.isfinite(best))
        if len(rows) == 0:
            return found
        return self._top(rows, best[rows], min(k, len(rows)))

    def _exclusion_mask(self, exclude: np.ndarray | Iterable[int] | None) -> np.ndarray | None:
        if exclude is None:
            return None
        if isinstance(exclude, np.ndarray) and exclude.dtype == bool:
            if exclude.shape != (self._n,):
                raise DatabaseError(f"exclusion mask has shape {exclude.shape}, database has {self._n} rows")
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

    # ------------------------------------------------------------------ persistence (core/database_store.py)
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the database to directory `path` atomically (old or new survives any crash)."""
        return write_database(path, self.identity, self.dim, self._next_id, self.descriptors, self.entries, self.meta)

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
        stored = read_database(path, expected_identity, expected_dim)
        count, desc, entries = len(stored.entries), stored.descriptors, stored.entries
        db = cls(stored.dim, stored.identity, stored.meta, index=index)
        db._reserve(count)
        db._desc[:count] = desc
        db._sqnorm[:count] = np.einsum("ij,ij->i", desc, desc, dtype=np.float64)
        db._stamps[:count] = [e.stamp for e in entries]
        db._dists[:count] = [e.distance for e in entries]
        db._ids[:count] = [e.id for e in entries]
        db.entries = entries
        db._n = count
        db._next_id = stored.next_id
        db._add_views(entries, 0)
        return db
