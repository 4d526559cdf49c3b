"""A cheap synthetic drive (a point world seen without occlusion) for fast evaluator tests and benchmarks.

Not a simulator (see `spherevlad_ros.sim` for ray-cast sensors): the world is a fixed set of points on the
ground, boxes and poles, and each scan is simply the world points within range, in the sensor frame, with a
little noise. The route laps a rectangle twice (same-direction revisits) and then once backwards
(reverse-direction revisits).
"""

from __future__ import annotations

import numpy as np


def _box_surface(rng: np.random.Generator, centre: np.ndarray, size: np.ndarray, n: int) -> np.ndarray:
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 5, n)  # four walls and the roof
    axis = np.where(face < 2, 0, np.where(face < 4, 1, 2))
    sign = np.where(face % 2 == 0, 0.5, -0.5)
    sign[face == 4] = 0.5
    u[np.arange(n), axis] = sign * size[axis]
    return centre + u


def synthetic_world(seed: int = 0, size: float = 160.0, boxes: int = 70, density: float = 1.0) -> np.ndarray:
    """(N, 3) float32 points of a random town square of `size` metres: ground, boxes, poles."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-size / 2, size / 2, (int(6000 * density), 2)), np.zeros(int(6000 * density))]]
    for _ in range(boxes):
        centre = np.r_[rng.uniform(-size / 2, size / 2, 2), 0.0]
        dims = np.r_[rng.uniform(2.0, 12.0, 2), rng.uniform(2.0, 15.0)]
        centre[2] = dims[2] / 2
        parts.append(_box_surface(rng, centre, dims, int(300 * density)))
    for _ in range(boxes):
        base = rng.uniform(-size / 2, size / 2, 2)
        h = rng.uniform(3.0, 8.0)
        parts.append(np.c_[np.tile(base, (20, 1)), np.linspace(0, h, 20)])
    return np.vstack(parts).astype(np.float32)


def rectangle_route(width: float = 80.0, height: float = 50.0, step: float = 1.5, laps: int = 2) -> np.ndarray:
    """(T, 4, 4) sensor poses (1.8 m above ground): `laps` laps counter-clockwise, then one clockwise."""
    corners = np.array(
        [[-width / 2, -height / 2], [width / 2, -height / 2], [width / 2, height / 2], [-width / 2, height / 2]]
    )
    loop = np.vstack([corners, corners[:1]])
    lengths = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    s = np.arange(0, lengths.sum(), step)
    cum = np.r_[0, np.cumsum(lengths)]
    seg = np.minimum(np.searchsorted(cum, s, side="right") - 1, 3)
    t = (s - cum[seg]) / lengths[seg]
    xy = loop[seg] + (loop[seg + 1] - loop[seg]) * t[:, None]
    heading = np.arctan2(*(loop[seg + 1] - loop[seg]).T[::-1])
    fwd_xy, fwd_h = np.vstack([xy] * laps), np.concatenate([heading] * laps)
    back_xy, back_h = xy[::-1], heading[::-1] + np.pi
    all_xy, all_h = np.vstack([fwd_xy, back_xy]), np.concatenate([fwd_h, back_h])
    poses = np.tile(np.eye(4), (len(all_xy), 1, 1))
    c, sn = np.cos(all_h), np.sin(all_h)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -sn, sn, c
    poses[:, :2, 3] = all_xy
    poses[:, 2, 3] = 1.8
    return poses


def synthetic_drive(
    seed: int = 0, step: float = 1.5, max_range: float = 60.0, noise: float = 0.02, laps: int = 2
) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Frames (stamp, points (N, 3) float32 sensor frame, T_world_sensor) of the rectangle route."""
    rng = np.random.default_rng(seed + 1)
    world = synthetic_world(seed)
    frames = []
    for i, T in enumerate(rectangle_route(step=step, laps=laps)):
        local = (world - T[:3, 3]) @ T[:3, :3]
        local = local[np.linalg.norm(local, axis=1) < max_range]
        keep = rng.random(len(local)) < 0.7  # a different subset each visit
        local = local[keep] + rng.normal(0.0, noise, (int(keep.sum()), 3))
        frames.append((0.1 * i, local.astype(np.float32), T))
    return frames
