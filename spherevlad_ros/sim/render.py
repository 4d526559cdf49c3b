"""One LiDAR sweep of a world: ray casting plus the sensor's physics (porous vegetation, dropouts, noise, intensity).

A sweep is cast in one batch. With `pose_at` the sensor moves during the sweep: each column is fired from the
pose at its own time and reported in that moving frame, which is the motion distortion deskewing undoes.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np

from .sensors import SensorModel, get_sensor
from .world import N_MATERIALS, PASS_THROUGH, POROSITY, Material, World

# Extra range noise of surfaces that are not clean planes (vegetation), metres.
_EXTRA_NOISE = np.zeros(N_MATERIALS)
_EXTRA_NOISE[[Material.FOLIAGE, Material.HEDGE, Material.GROUND]] = [0.05, 0.03, 0.01]


@lru_cache(maxsize=16)
def _float32_dirs(sensor: SensorModel) -> np.ndarray:
    return sensor.ray_table()[0].astype(np.float32)


def _windows(
    r: np.ndarray, mat: np.ndarray, face: np.ndarray, origins: np.ndarray, dirs: np.ndarray, normals, cos_inc
) -> tuple[np.ndarray, np.ndarray]:
    """Window recesses on facades, in a grid fixed to the world (floors 3.1 m, bays of 2.5-4 m per building).

    origins is (1, 3) for a sweep from one pose. Returns ranges with recessed hits pushed 0.25 m into the wall,
    and which hits are on glass.
    """
    on = np.flatnonzero((mat == Material.FACADE) & (np.abs(normals[:, 2]) < 0.3))
    glass = np.zeros(r.shape, dtype=bool)
    if on.size == 0:
        return r, glass
    p = (origins if len(origins) == 1 else origins[on]) + dirs[on] * r[on, None]
    n = normals[on]
    u = p[:, 0] * -n[:, 1] + p[:, 1] * n[:, 0]
    bay = 2.5 + (face[on] // 12 % 7) * 0.25  # one bay width per building box (12 faces each)
    fu = np.mod(u / bay, 1.0)
    fz = np.mod(p[:, 2] / 3.1, 1.0)
    win = (fu > 0.2) & (fu < 0.8) & (fz > 0.3) & (fz < 0.85)
    idx = on[win]
    r = r.copy()
    r[idx] += np.minimum(0.25 / np.maximum(cos_inc[idx], 0.25), 1.0)
    glass[idx] = True
    return r, glass


@lru_cache(maxsize=16)
def _ego(sensor: SensorModel) -> np.ndarray:
    return sensor.ego_mask(sensor.ray_table()[0])


def render_scan(
    world: World,
    sensor: str | SensorModel,
    T_world_lidar: np.ndarray,
    *,
    rng: np.random.Generator | int | None = None,
    pose_at: Callable[[np.ndarray], np.ndarray] | None = None,
    return_times: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Points (N, 4) float32 x, y, z, intensity in the sensor frame of one sweep (and per-point times if asked).

    T_world_lidar is the sensor pose at the start of the sweep. pose_at, if given, maps sweep times (C,) seconds
    (relative to the start) to poses (C, 4, 4) and turns on motion distortion. rng (a Generator or a seed) draws
    the noise; the same rng state gives the same scan.
    """
    model = get_sensor(sensor)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    T = np.asarray(T_world_lidar, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_lidar must be a finite 4x4 matrix, got shape {T.shape}")
    dirs, _ring, times = model.ray_table()
    n_beams = model.beams
    # Spinning sensors are not phase locked to the sweep boundary: each sweep fires at azimuths shifted by a
    # random fraction of a column (without this, every scan samples the same sensor-frame grid).
    phase = gen.uniform(0.0, 2.0 * np.pi / model.columns)
    Rz = np.array([[np.cos(phase), -np.sin(phase), 0.0], [np.sin(phase), np.cos(phase), 0.0], [0.0, 0.0, 1.0]])
    if pose_at is None:
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        R = T[:3, :3] @ Rz
        # Explicit sums: a BLAS matmul of a tall (N,3) array is slow (thread start-up) on a busy machine.
        d32, R32 = _float32_dirs(model), R.astype(np.float32)
        world_dirs = d32[:, 0:1] * R32[:, 0] + d32[:, 1:2] * R32[:, 1] + d32[:, 2:3] * R32[:, 2]
    else:
        col_times = times[::n_beams]
        poses = np.asarray(pose_at(col_times), dtype=np.float64)
        d = dirs.reshape(len(col_times), n_beams, 3)
        world_dirs = np.einsum("cij,cbj->cbi", poses[:, :3, :3] @ Rz, d).reshape(-1, 3)
        origins = np.repeat(poses[:, :3, 3], n_beams, axis=0)
    caster = world.raycaster
    dist, face = caster.cast(origins, world_dirs)
    hit = face >= 0
    mat = np.full(dist.shape, -1, dtype=np.int64)
    mat[hit] = world.face_material[face[hit]]

    # Porous surfaces: a ray either passes through a gap, or scatters somewhere inside the volume.
    porous_idx = np.flatnonzero(hit & ((PASS_THROUGH[np.maximum(mat, 0)] > 0) | (POROSITY[np.maximum(mat, 0)] > 0)))
    if porous_idx.size:
        m = mat[porous_idx]
        u = gen.random(porous_idx.size)
        passing = u < PASS_THROUGH[m]
        vol = ~passing & (POROSITY[m] > 0)
        restart = np.zeros(porous_idx.size)
        if vol.any():
            vi = porous_idx[vol]
            entry = dist[vi]
            start = origins[vi] + world_dirs[vi] * (entry[:, None] + 1e-3)
            exit_d, _ = caster.cast(start, world_dirs[vi])
            depth = gen.exponential(1.0, vi.size) * POROSITY[mat[vi]]
            inside = depth < exit_d
            dist[vi[inside]] = entry[inside] + depth[inside]
            out = np.flatnonzero(vol)[~inside]
            passing[out] = True
            restart[out] = np.minimum(exit_d[~inside], 50.0)
        if passing.any():
            pi = porous_idx[passing]
            skip = dist[pi] + restart[passing] + 0.02
            d2, f2 = caster.cast(origins[pi] + world_dirs[pi] * skip[:, None], world_dirs[pi])
            dist[pi] = skip + d2
            face[pi] = f2
            hit[pi] = f2 >= 0
            mat[pi] = np.where(f2 >= 0, world.face_material[np.maximum(f2, 0)], -1)

    if model.ego_boxes:
        hit &= ~_ego(model)
    sel = np.flatnonzero(hit)
    r = dist[sel]
    f = face[sel]
    m = mat[sel]
    refl = world.face_reflectivity[f].astype(np.float64)
    wd = world_dirs[sel]
    nrm = caster.face_normals[f]
    cos_inc = np.abs(nrm[:, 0] * wd[:, 0] + nrm[:, 1] * wd[:, 1] + nrm[:, 2] * wd[:, 2])
    # Detection: weak (dark, grazing, far) returns fall below the receiver threshold.
    r50 = model.detection_range * np.sqrt(refl / 0.1) * np.maximum(cos_inc, 0.02) ** 0.3
    p_detect = (1.0 - model.dropout) / (1.0 + (r / r50) ** 4)
    hit_origins = origins[:1] if pose_at is None else origins[sel]
    r, glass = _windows(r, m, f, hit_origins, wd, nrm, cos_inc)
    p_detect[glass] *= 0.6
    keep = gen.random(sel.size) < p_detect
    r = r + gen.normal(0.0, 1.0, sel.size) * (model.range_noise + _EXTRA_NOISE[m])
    keep &= (r >= model.min_range) & (r <= model.max_range)
    sel, r, refl, cos_inc = sel[keep], r[keep], refl[keep], cos_inc[keep]
    intensity = refl * (0.75 + 0.25 * cos_inc) * np.exp(-r / 200.0) + gen.normal(0.0, 0.02, sel.size)
    points = np.empty((sel.size, 4), dtype=np.float32)
    d_sel = dirs[sel]
    points[:, 0] = (Rz[0, 0] * d_sel[:, 0] + Rz[0, 1] * d_sel[:, 1]) * r
    points[:, 1] = (Rz[1, 0] * d_sel[:, 0] + Rz[1, 1] * d_sel[:, 1]) * r
    points[:, 2] = d_sel[:, 2] * r
    points[:, 3] = np.clip(intensity, 0.0, 1.0)
    if return_times:
        return points, times[sel].astype(np.float64)
    return points
