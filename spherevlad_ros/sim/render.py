"""One LiDAR sweep of a world: ray casting plus the sensor's physics (porous vegetation, dropouts, noise, intensity).

A sweep is cast in one batch. With `pose_at` the sensor moves during the sweep: each column is fired from the
pose at its own time and reported in that moving frame, which is the motion distortion deskewing undoes.
A `FrameLayer` (sim.dynamic) adds what changes between visits and moves during the sweep. Sensor artefacts:
range-, incidence- and reflectivity-dependent dropout (dark, wet, glass), mixed pixels at depth edges, per-beam
range and angle calibration offsets, intensity noise, rain-like returns just past the minimum range, and the
carrying vehicle's body hiding part of the view.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .sensors import SensorModel, beam_range_offsets, get_sensor
from .world import N_MATERIALS, PASS_THROUGH, POROSITY, Material, World

# Extra range noise of surfaces that are not clean planes (vegetation), metres.
_EXTRA_NOISE = np.zeros(N_MATERIALS)
_EXTRA_NOISE[[Material.FOLIAGE, Material.HEDGE, Material.GROUND]] = [0.05, 0.03, 0.01]


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[idx] for an index array over the first axis: np.take is several times faster than fancy indexing of rows."""
    return np.take(a, idx, axis=0)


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
    p = (origins if len(origins) == 1 else _rows(origins, on)) + _rows(dirs, on) * r[on, None]
    n = _rows(normals, on)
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
def _column_dirs(sensor: SensorModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of the sensor-frame rays as contiguous (columns, beams) float32 arrays."""
    d = _float32_dirs(sensor).reshape(sensor.columns, sensor.beams, 3)
    return tuple(np.ascontiguousarray(d[..., j]) for j in range(3))


@lru_cache(maxsize=16)
def _ego(sensor: SensorModel) -> np.ndarray:
    return sensor.ego_mask(sensor.ray_table()[0])


@lru_cache(maxsize=16)
def _elevations(sensor: SensorModel) -> np.ndarray:
    return np.deg2rad(np.asarray(sensor.elevations_deg, dtype=np.float64))


@lru_cache(maxsize=16)
def _ring_offsets(sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    ring = sensor.ray_table()[1]
    return ring.astype(np.uint16), beam_range_offsets(sensor)[ring]


def _wet_cells(seed: int, keys: np.ndarray) -> np.ndarray:
    from .dynamic import hash_uniform

    return hash_uniform(seed, keys, np.zeros(len(keys), np.int64), 11) < 0.33


_WET_TABLE_CELLS = 200
"""The wet-patch table covers cells -200..199 (+-600 m); points outside are hashed one by one."""


@lru_cache(maxsize=4)
def _wet_table(seed: int) -> np.ndarray:
    """_wet_cells of the table's cells on both axes, as an [x, y] table (hashing per point is the slow part)."""
    c = np.arange(-_WET_TABLE_CELLS, _WET_TABLE_CELLS, dtype=np.int64)
    return _wet_cells(seed, (c[:, None] * 1_000_003 + c[None, :]).ravel()).reshape(len(c), len(c))


def _wet_patch(xy: np.ndarray, seed: int) -> np.ndarray:
    """True where the ground at xy is in a wet patch (3 m cells, a third of them, fixed in the world)."""
    cell = np.floor(xy / 3.0).astype(np.int64)
    if not np.all((cell >= -_WET_TABLE_CELLS) & (cell < _WET_TABLE_CELLS)):
        return _wet_cells(seed, cell[:, 0] * 1_000_003 + cell[:, 1])
    index = cell + _WET_TABLE_CELLS
    return _wet_table(seed)[index[:, 0], index[:, 1]]


@dataclass
class _Sweep:
    """The rays of one sweep in the world frame and what each returns from, updated by the steps of `render_scan`.

    origins is (N, 3), a broadcast view of one origin when the sensor does not move during the sweep.
    face: index of the static face hit, -1 none, -2 a changing object, -3 a rain drop; mat -1 where unknown.
    """

    origins: np.ndarray
    dirs: np.ndarray
    dist: np.ndarray
    face: np.ndarray
    hit: np.ndarray
    mat: np.ndarray
    moving: bool
    dyn_refl: np.ndarray | None = None
    dyn_nrm: np.ndarray | None = None

    def hit_origins(self, idx: np.ndarray) -> np.ndarray:
        """Origins of rays idx: (1, 3) for a sweep from one pose, else (len(idx), 3)."""
        return _rows(self.origins, idx) if self.moving else self.origins[:1]


def _fire(model: SensorModel, T: np.ndarray, Rz: np.ndarray, pose_at) -> tuple[np.ndarray, np.ndarray]:
    """World-frame origins and unit directions of every ray of the sweep, column by column."""
    dirs, _ring, times = model.ray_table()
    if pose_at is None:
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        R = T[:3, :3] @ Rz
        # Explicit sums: a BLAS matmul of a tall (N,3) array is slow (thread start-up) on a busy machine.
        d32, R32 = _float32_dirs(model), R.astype(np.float32)
        world_dirs = d32[:, 0:1] * R32[:, 0] + d32[:, 1:2] * R32[:, 1] + d32[:, 2:3] * R32[:, 2]
        return origins, world_dirs
    n_beams = model.beams
    col_times = times[::n_beams]
    poses = np.asarray(pose_at(col_times), dtype=np.float64)
    M = (poses[:, :3, :3] @ Rz).astype(np.float32)  # float32 like the rays Embree casts
    dx, dy, dz = _column_dirs(model)
    world_dirs = np.empty((len(col_times), n_beams, 3), np.float32)
    acc, term = np.empty_like(dx), np.empty_like(dx)
    for i in range(3):  # each column's rotation applied to its beams (explicit sums: twice as fast as einsum)
        np.multiply(M[:, i, 0:1], dx, out=acc)
        acc += np.multiply(M[:, i, 1:2], dy, out=term)
        acc += np.multiply(M[:, i, 2:3], dz, out=term)
        world_dirs[..., i] = acc
    return np.repeat(poses[:, :3, 3], n_beams, axis=0), world_dirs.reshape(-1, 3)


def _cast_static(world: World, origins: np.ndarray, world_dirs: np.ndarray, moving: bool) -> _Sweep:
    """First hits of every ray against the static town."""
    dist, face = world.raycaster.cast(origins, world_dirs)
    hit = face >= 0
    mat = np.full(len(dist), -1, dtype=np.int64)
    mat[hit] = world.face_material[face[hit]]
    return _Sweep(origins, world_dirs, dist, face, hit, mat, moving)


def _porous(world: World, sw: _Sweep, gen: np.random.Generator, layer) -> None:
    """Porous surfaces: a ray either passes through a gap, or scatters somewhere inside the volume. Tree crowns
    are denser or sparser on each visit (layer.crown_density)."""
    hit, mat = sw.hit, sw.mat
    m0 = np.maximum(mat, 0)
    porous_idx = np.flatnonzero(hit & ((PASS_THROUGH[m0] > 0) | (POROSITY[m0] > 0)))
    if not porous_idx.size:
        return
    caster, origins, world_dirs, dist, face = world.raycaster, sw.origins, sw.dirs, sw.dist, sw.face
    m = mat[porous_idx]
    u = gen.random(porous_idx.size)
    p_pass = PASS_THROUGH[m]
    crowns = world.crowns
    if layer is not None and layer.crown_density is not None and crowns is not None:
        fol = np.flatnonzero(m == Material.FOLIAGE)
        cid = np.clip((face[porous_idx[fol]] - crowns[0]) // crowns[1], 0, len(layer.crown_density) - 1)
        p_pass = p_pass.copy()
        p_pass[fol] = np.clip(1.0 - (1.0 - p_pass[fol]) * layer.crown_density[cid], 0.0, 0.95)
    passing = u < p_pass
    vol = ~passing & (POROSITY[m] > 0)
    restart = np.zeros(porous_idx.size)
    if vol.any():
        vi = porous_idx[vol]
        entry = dist[vi]
        dirs_vi = _rows(world_dirs, vi)
        start = _rows(origins, vi) + dirs_vi * (entry[:, None] + 1e-3)
        exit_d, _ = caster.cast(start, dirs_vi)
        depth = gen.exponential(1.0, vi.size) * POROSITY[mat[vi]]
        inside = depth < exit_d
        dist[vi[inside]] = entry[inside] + depth[inside]
        out = np.flatnonzero(vol)[~inside]
        passing[out] = True
        restart[out] = np.minimum(exit_d[~inside], 50.0)
    if passing.any():
        pi = porous_idx[passing]
        skip = dist[pi] + restart[passing] + 0.02
        dirs_pi = _rows(world_dirs, pi)
        d2, f2 = caster.cast(_rows(origins, pi) + dirs_pi * skip[:, None], dirs_pi)
        dist[pi] = skip + d2
        face[pi] = f2
        hit[pi] = f2 >= 0
        mat[pi] = np.where(f2 >= 0, world.face_material[np.maximum(f2, 0)], -1)


def _changing_objects(sw: _Sweep, layer, model: SensorModel, T: np.ndarray) -> None:
    """Changing objects (parked cars, items, gates, road users): nearer hits replace the static ones."""
    tilt = float(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))
    di, dm, dr, dn = layer.cast(sw.origins, sw.dirs, _elevations(model), tilt, sw.dist)
    if len(di):
        n_rays = len(sw.dist)
        sw.hit[di] = True
        sw.mat[di] = dm
        sw.face[di] = -2
        sw.dyn_refl = np.zeros(n_rays)
        sw.dyn_refl[di] = dr
        sw.dyn_nrm = np.zeros((n_rays, 3), np.float32)
        sw.dyn_nrm[di] = dn


def _rain(sw: _Sweep, model: SensorModel, gen: np.random.Generator) -> None:
    """Rain drops and dust: a few rays return just past the minimum range."""
    n_rays = len(sw.dist)
    rain = np.unique(gen.integers(0, n_rays, gen.binomial(n_rays, model.spurious_rate)))
    if rain.size:
        sw.dist[rain] = model.min_range + 0.05 + np.minimum(gen.exponential(1.0, rain.size), 4.0)
        sw.hit[rain] = True
        sw.mat[rain] = -1
        sw.face[rain] = -3


def _mixed_pixels(sw: _Sweep, model: SensorModel, gen: np.random.Generator) -> None:
    """Mixed pixels: at a depth edge between two columns the footprint straddles both surfaces."""
    n_beams, dist, hit = model.beams, sw.dist, sw.hit
    prev = dist[:-n_beams]
    cur = dist[n_beams:]
    both = hit[n_beams:] & hit[:-n_beams]
    jump = np.zeros(both.shape)
    np.subtract(cur, prev, out=jump, where=both)
    edge = both & (np.abs(jump) > 0.3)
    e = np.flatnonzero(edge)
    e = e[gen.random(e.size) < model.mixed_pixel_prob]
    if e.size:
        a, b = prev[e], cur[e]
        dist[e + n_beams] = np.minimum(a, b) + gen.random(e.size) * np.abs(a - b)


@dataclass
class _Returns:
    """The rays that hit something (sel, into the sweep) with range, face, material and surface properties."""

    sel: np.ndarray
    r: np.ndarray
    face: np.ndarray
    mat: np.ndarray
    dirs: np.ndarray
    refl: np.ndarray
    nrm: np.ndarray
    cos_inc: np.ndarray
    origins: np.ndarray
    """(1, 3) for a sweep from one pose, else the origin of each return."""


def _surfaces(world: World, sw: _Sweep, model: SensorModel, wetness: float) -> _Returns:
    """What each return sees: reflectivity (darker on wet road), surface normal and the incidence cosine."""
    hit = sw.hit & ~_ego(model) if model.ego_boxes else sw.hit
    sel = np.flatnonzero(hit)
    f = sw.face[sel]
    wd = _rows(sw.dirs, sel)
    # Looked up for every return (static faces are most of them), then replaced where no static face was hit.
    fi = np.maximum(f, 0)
    refl = world.face_reflectivity[fi].astype(np.float64)
    nrm = _rows(world.raycaster.face_normals, fi)
    other = np.flatnonzero(f < 0)
    refl[other] = 0.05
    nrm[other] = -wd[other]
    if sw.dyn_refl is not None:
        dyn = f == -2
        refl[dyn] = sw.dyn_refl[sel[dyn]]
        nrm[dyn] = _rows(sw.dyn_nrm, sel[dyn])
    cos_inc = np.abs(nrm[:, 0] * wd[:, 0] + nrm[:, 1] * wd[:, 1] + nrm[:, 2] * wd[:, 2])
    ret = _Returns(sel, sw.dist[sel], f, sw.mat[sel], wd, refl, nrm, cos_inc, sw.hit_origins(sel))
    if wetness > 0:
        road = np.flatnonzero(ret.mat == Material.ROAD)
        if road.size:
            o = ret.origins if len(ret.origins) == 1 else _rows(ret.origins, road)
            xy = (o + _rows(wd, road) * ret.r[road, None])[:, :2]
            refl[road] *= np.where(_wet_patch(xy, world.seed), 1.0 - 0.8 * wetness, 1.0)
    return ret


def _detect(
    ret: _Returns, model: SensorModel, gen: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weak (dark, wet, grazing, far, glass) returns fall below the receiver threshold; the rest get range noise
    and per-beam offsets. Returns (rays, ranges, reflectivities, incidence cosines) of those kept within the
    sensor's range limits."""
    r, f, refl, cos_inc = ret.r, ret.face, ret.refl, ret.cos_inc
    r50 = model.detection_range * np.sqrt(refl / 0.1) * np.maximum(cos_inc, 0.02) ** 0.2
    p_detect = (1.0 - model.dropout) / (1.0 + (r / r50) ** 4) / (1.0 + (r / model.range_cutoff) ** 12)
    if model.near_range > 0:
        p_detect /= 1.0 + (model.near_range / np.maximum(r, 1e-3)) ** 12
    p_detect[f == -3] = 1.0
    r, glass = _windows(r, np.where(f >= 0, ret.mat, -1), f, ret.origins, ret.dirs, ret.nrm, cos_inc)
    p_detect[glass] *= 0.6
    keep = gen.random(ret.sel.size) < p_detect
    _, offsets = _ring_offsets(model)
    m = np.maximum(ret.mat, 0)
    r = r + gen.normal(0.0, 1.0, ret.sel.size) * (model.range_noise + _EXTRA_NOISE[m]) + offsets[ret.sel]
    keep &= (r >= model.min_range) & (r <= model.max_range)
    return ret.sel[keep], r[keep], refl[keep], cos_inc[keep]


def _points(
    sel: np.ndarray, r: np.ndarray, refl: np.ndarray, cos_inc: np.ndarray, model: SensorModel, Rz, gen
) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity in the sensor frame of rays sel at ranges r, with intensity noise."""
    intensity = refl * (0.75 + 0.25 * cos_inc) * np.exp(-r / 200.0)
    if model.intensity_noise > 0:
        intensity = intensity * np.exp(gen.normal(0.0, model.intensity_noise, sel.size))
    intensity = intensity + gen.normal(0.0, 0.02, sel.size)
    points = np.empty((sel.size, 4), dtype=np.float32)
    d_sel = _rows(model.ray_table()[0], sel)
    points[:, 0] = (Rz[0, 0] * d_sel[:, 0] + Rz[0, 1] * d_sel[:, 1]) * r
    points[:, 1] = (Rz[1, 0] * d_sel[:, 0] + Rz[1, 1] * d_sel[:, 1]) * r
    points[:, 2] = d_sel[:, 2] * r
    points[:, 3] = np.clip(intensity, 0.0, 1.0)
    return points


def render_scan(
    world: World,
    sensor: str | SensorModel,
    T_world_lidar: np.ndarray,
    *,
    rng: np.random.Generator | int | None = None,
    pose_at: Callable[[np.ndarray], np.ndarray] | None = None,
    return_times: bool = False,
    layer=None,
    wetness: float = 0.0,
    return_rings: bool = False,
) -> np.ndarray | tuple[np.ndarray, ...]:
    """Points (N, 4) float32 x, y, z, intensity in the sensor frame of one sweep (and per-point times, rings).

    T_world_lidar is the sensor pose at the start of the sweep. pose_at, if given, maps sweep times (C,) seconds
    (relative to the start) to poses (C, 4, 4) and turns on motion distortion. rng (a Generator or a seed) draws
    the noise; the same rng state gives the same scan. layer (a `sim.dynamic.FrameLayer`) holds the objects that
    change between visits; by default every one in its first-visit state. wetness (0..1) darkens wet patches of
    road. Returns points, then times (float64 s after the stamp) if return_times, then rings (uint16) if
    return_rings.
    """
    from .dynamic import default_layer

    model = get_sensor(sensor)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    T = np.asarray(T_world_lidar, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_lidar must be a finite 4x4 matrix, got shape {T.shape}")
    if layer is None:
        layer = default_layer(world)
    # Spinning sensors are not phase locked to the sweep boundary: each sweep fires at azimuths shifted by a
    # random fraction of a column (without this, every scan samples the same sensor-frame grid).
    phase = gen.uniform(0.0, 2.0 * np.pi / model.columns)
    Rz = np.array([[np.cos(phase), -np.sin(phase), 0.0], [np.sin(phase), np.cos(phase), 0.0], [0.0, 0.0, 1.0]])
    origins, world_dirs = _fire(model, T, Rz, pose_at)
    sweep = _cast_static(world, origins, world_dirs, pose_at is not None)
    _porous(world, sweep, gen, layer)
    if layer is not None:
        _changing_objects(sweep, layer, model, T)
    _rain(sweep, model, gen)
    if model.mixed_pixel_prob > 0:
        _mixed_pixels(sweep, model, gen)
    sel, r, refl, cos_inc = _detect(_surfaces(world, sweep, model, wetness), model, gen)
    out: tuple[np.ndarray, ...] = (_points(sel, r, refl, cos_inc, model, Rz, gen),)
    if return_times:
        out += (model.ray_table()[2][sel].astype(np.float64),)
    if return_rings:
        out += (_ring_offsets(model)[0][sel],)
    return out[0] if len(out) == 1 else out
