"""Scan Context (Kim & Kim, IROS 2018), written from the paper, vectorised numpy.

The descriptor is an `rings x sectors` polar grid of the cloud around its origin (20 x 60 out to 80 m in the
paper), each bin holding the maximum point height in it. Heights are measured from `height_offset` metres
below the origin (the paper's convention of adding the sensor height, default 2 m), clipped at 0, so an
empty bin (0) is distinct from any real surface above that reference.

Distance (paper, Eq. 5-6): the column-wise cosine distance between the two grids, minimised over all
circular column shifts; the best shift gives the yaw. As in the authors' released code, the mean is taken
over the columns occupied in both grids (the paper averages over all columns, which lets empty sectors
dilute the score). The ring key (paper, Eq. 7: the occupancy ratio of each ring) is rotation invariant and
pre-selects candidates in a k-d tree (scipy `cKDTree`) before the exact column-shift distance.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from spherevlad_ros.descriptors.base import default_panorama, finite_xyz, stack_each
from spherevlad_ros.errors import ConfigError


class ScanContextDescriptor:
    """Scan Context behind the `Descriptor` interface (flattened float32 grid, rings-major).

    ring_key: "occupancy" (the paper, fraction of occupied sectors per ring) or "mean" (mean bin height
    per ring, as in the authors' released code).
    """

    name = "scancontext"
    metric = "column_shift"
    device = "cpu"

    def __init__(
        self,
        rings: int = 20,
        sectors: int = 60,
        max_range: float = 80.0,
        height_offset: float = 2.0,
        ring_key: str = "occupancy",
        candidates: int = 10,
    ) -> None:
        if rings < 1 or sectors < 2 or not max_range > 0:
            raise ConfigError(f"invalid Scan Context shape: rings={rings} sectors={sectors} max_range={max_range}")
        if ring_key not in ("occupancy", "mean"):
            raise ConfigError(f"ring_key must be 'occupancy' or 'mean', got {ring_key!r}")
        self.rings = int(rings)
        self.sectors = int(sectors)
        self.max_range = float(max_range)
        self.height_offset = float(height_offset)
        self.ring_key_mode = ring_key
        self.candidates = int(candidates)
        self.dim = self.rings * self.sectors
        self.identity = (
            f"scancontext:r{self.rings}:s{self.sectors}:R{self.max_range:g}"
            f":h{self.height_offset:g}:{self.ring_key_mode}"
        )
        # Gather index: shifted[s, :, j] = grid[:, (j + s) % sectors]
        self._shift_index = (np.arange(self.sectors)[None, :] + np.arange(self.sectors)[:, None]) % self.sectors

    @property
    def sector_angle(self) -> float:
        """Angular width of one sector, radians."""
        return 2.0 * np.pi / self.sectors

    def compute(self, points: np.ndarray) -> np.ndarray:
        """Scan Context of one cloud (N, >=3) in its own frame: float32 (rings * sectors,)."""
        pts = finite_xyz(points)
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = (r < self.max_range) & (r > 0)
        pts, r = pts[keep], r[keep]
        ring = np.minimum((r / self.max_range * self.rings).astype(np.int64), self.rings - 1)
        theta = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2.0 * np.pi)
        sector = np.minimum((theta / self.sector_angle).astype(np.int64), self.sectors - 1)
        height = np.maximum(pts[:, 2] + self.height_offset, 0.0)
        grid = np.zeros(self.dim, dtype=np.float64)
        np.maximum.at(grid, ring * self.sectors + sector, height)
        return grid.astype(np.float32)

    def compute_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Scan Contexts of several clouds: float32 (B, rings * sectors)."""
        return stack_each(self, clouds)

    def panorama(self, points: np.ndarray) -> np.ndarray:
        """The default spherical projection (yaw hypotheses for verification when a match carries no yaw)."""
        return default_panorama(points)

    def _grids(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim == 1:
            rows = rows[None]
        if rows.shape[-1] != self.dim:
            raise ValueError(f"Scan Context rows must have {self.dim} values, got {rows.shape[-1]}")
        return rows.reshape(-1, self.rings, self.sectors)

    @staticmethod
    def _unit_columns(grids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        norms = np.linalg.norm(grids, axis=1, keepdims=True)  # (M, 1, S)
        occupied = norms[:, 0, :] > 0
        return np.divide(grids, norms, out=np.zeros_like(grids), where=norms > 0), occupied

    def _spectra(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sector-axis spectra of the unit columns (K, R, M) and of the occupancy (K, M) of descriptor rows."""
        unit, occupied = self._unit_columns(self._grids(rows))
        return np.fft.rfft(unit, axis=2).transpose(2, 1, 0), np.fft.rfft(occupied.astype(np.float64), axis=1).T

    def _match(self, queries: np.ndarray, database: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(Q, M) distances and yaws. For shift s the similarity is sum_j cos(query column j + s, database
        column j): a circular cross-correlation along the sectors, computed for all shifts at once by FFT."""
        db_cols, db_occ = database
        q_cols, q_occ = self._spectra(queries)
        n_q, m = q_cols.shape[2], db_cols.shape[2]
        if m == 0 or n_q == 0:
            return np.zeros((n_q, m)), np.zeros((n_q, m))
        # (K, Q, R) @ (K, R, M) -> (K, Q, M): ring sums of conj(C_k) * Q_k for every frequency k.
        cross = np.matmul(q_cols.transpose(0, 2, 1), np.conj(db_cols))
        sims = np.fft.irfft(cross, n=self.sectors, axis=0)  # (S, Q, M)
        engaged = np.rint(np.fft.irfft(q_occ[:, :, None] * np.conj(db_occ)[:, None, :], n=self.sectors, axis=0))
        mean_sim = np.divide(sims, engaged, out=np.zeros_like(sims), where=engaged > 0)
        best = np.argmax(mean_sim, axis=0)
        dist = 1.0 - np.take_along_axis(mean_sim, best[None], axis=0)[0]
        # Query column j + s matches database column j: the query frame is rotated by +s sectors relative to
        # the database frame, so its points map into the database frame by a yaw of -s sectors.
        yaw = np.mod(-best * self.sector_angle + np.pi, 2.0 * np.pi) - np.pi
        yaw[np.isclose(yaw, -np.pi)] = np.pi
        return np.clip(dist, 0.0, 1.0), yaw

    def distance_and_yaw(self, query: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Column-shift distance from `query` to each row of `database`, and the yaw of the best shift.

        dist (M,) float64 in [0, 1] (1 when no column is occupied in both); yaw (M,) radians in (-pi, pi]:
        the rotation about z that maps query-frame points into the database entry's frame (the initial
        yaw of T_match_query), resolved to one sector.
        """
        dist, yaw = self._match(np.asarray(query).reshape(1, -1), self._spectra(database))
        return dist[0], yaw[0]

    def distance_matrix(self, queries: np.ndarray, database: np.ndarray, chunk: int = 64) -> np.ndarray:
        """(Q, M) distances of many queries, the database's spectra computed once."""
        prepared = self._spectra(database)
        queries = np.asarray(queries).reshape(-1, self.dim)
        m = prepared[0].shape[2]
        parts = [self._match(queries[i : i + chunk], prepared)[0] for i in range(0, len(queries), chunk)]
        return np.concatenate(parts) if parts else np.zeros((0, m))

    def distance(self, query: np.ndarray, database: np.ndarray) -> np.ndarray:
        """Exact column-shift distance from one descriptor to every database row: float64 (M,)."""
        return self.distance_and_yaw(query, database)[0]

    def ring_key(self, desc: np.ndarray) -> np.ndarray:
        """Rotation-invariant ring key(s), float32 (rings,) or (M, rings)."""
        grids = self._grids(desc)
        if self.ring_key_mode == "occupancy":
            key = np.count_nonzero(grids > 0, axis=2) / self.sectors
        else:
            key = grids.mean(axis=2)
        key = key.astype(np.float32)
        return key[0] if np.asarray(desc).ndim == 1 else key

    def search(
        self, query: np.ndarray, database: np.ndarray, k: int = 1, *, tree: cKDTree | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The paper's two-stage search: ring-key k-d tree pre-selects `candidates`, then exact distance.

        Returns (indices, distances, yaws) of the best `k` of the pre-selected candidates, closest first.
        Pass a prebuilt `tree = ScanContextDescriptor.build_tree(database)` to search a database repeatedly.
        """
        database = np.asarray(database)
        if len(database) == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        tree = tree if tree is not None else self.build_tree(database)
        n = min(max(self.candidates, k), len(database))
        _, idx = tree.query(self.ring_key(np.asarray(query).ravel()), k=n)
        idx = np.atleast_1d(idx)
        dist, yaw = self.distance_and_yaw(query, database[idx])
        order = np.argsort(dist, kind="stable")[:k]
        return idx[order], dist[order], yaw[order]

    def build_tree(self, database: np.ndarray) -> cKDTree:
        """k-d tree over the ring keys of the database rows."""
        return cKDTree(self.ring_key(np.asarray(database).reshape(-1, self.dim)))
