"""What changes between visits and during a sweep, the sensor artefacts, every preset with every sensor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spherevlad_ros.sim import PRESETS, SENSORS, generate_world, get_sensor, render_scan, simulate_drive
from spherevlad_ros.sim.dynamic import Dynamics, Traffic, VisitTable, hash_uniform
from spherevlad_ros.sim.world import SLOT_CAR


@pytest.fixture(scope="module")
def urban():
    return generate_world("urban", seed=5, size=200.0)


def _street_pose(world, sensor, edge: int = 0) -> np.ndarray:
    pl = world.roads.polylines[edge]
    x, y = pl[len(pl) // 2]
    T = np.eye(4)
    T[:3, 3] = [x, y, float(world.height(x, y)) + sensor.mount_height]
    return T


def test_hash_is_a_pure_function_of_its_arguments():
    ids, visits = np.arange(1000), np.zeros(1000, np.int64)
    a = hash_uniform(3, ids, visits, 0)
    assert np.array_equal(a, hash_uniform(3, ids, visits, 0))
    assert np.all((a >= 0) & (a < 1)) and abs(a.mean() - 0.5) < 0.05
    assert not np.array_equal(a, hash_uniform(3, ids, visits + 1, 0))
    assert not np.array_equal(a, hash_uniform(4, ids, visits, 0))


def test_visits_start_when_the_sensor_comes_back():
    xy = np.array([[0.0, 0.0], [500.0, 0.0]])
    t = np.arange(0.0, 100.0, 0.5)
    # Near object 0 until 10 s, away until 60 s, back near it: two visits; object 1 never visited.
    path = np.where(((t < 10) | (t >= 60))[:, None], [[5.0, 0.0]], [[300.0, 0.0]])
    table = VisitTable(xy, t, path)
    assert table.visits(np.array([0, 0, 0, 1]), 5.0).tolist() == [0, 0, 0, 0]
    assert table.visits(np.array([0]), 30.0).tolist() == [0]
    assert table.visits(np.array([0]), 70.0).tolist() == [1]
    assert table.visits(np.array([1]), 70.0).tolist() == [0]


def test_parked_cars_change_between_visits_and_stay_within_one(urban):
    sensor = get_sensor("hdl64")
    T = _street_pose(urban, sensor)
    slots = urban.slots
    assert np.sum(slots.kind == SLOT_CAR) > 10
    dyn = Dynamics(urban, 5, None, None)
    near = np.flatnonzero(np.hypot(*(slots.base[:, :2] - T[:2, 3]).T) < 60)
    scans = []
    for visit in (0, 0, 1, 2):

        class _Visits:
            @staticmethod
            def visits(ids, t, v=visit):
                return np.full(len(ids), v, np.int64)

        dyn.visits, dyn._cache = _Visits, None
        layer = dyn.layer(0.0, T, sensor.period)
        scans.append(render_scan(urban, sensor, T, rng=1, layer=layer))
    assert np.array_equal(scans[0], scans[1])  # the same visit: the same street
    assert near.size > 0 and not np.array_equal(scans[0], scans[2]) and not np.array_equal(scans[2], scans[3])


def test_road_users_move_during_a_drive():
    world = generate_world("urban", seed=6, size=200.0)
    traffic = Traffic.generate(world, 6, per_100m=3.0)
    assert {0, 1, 2} <= set(traffic.kind.tolist())
    centre = world.roads.nodes.mean(axis=0)
    k0, b0, *_ = traffic.boxes_at(0.0, centre, 1e4, 0.0)
    k1, b1, *_ = traffic.boxes_at(1.0, centre, 1e4, 0.0)
    moved = np.linalg.norm(b1[:, :2].mean(0) - b0[:, :2].mean(0)) if len(k0) == len(k1) else 1.0
    assert len(k0) > 5 and (len(k0) != len(k1) or moved > 0.0)
    cars = traffic.kind == 0
    assert np.all(np.abs(traffic.speed[cars]) >= 5.0)


def test_a_revisit_sees_a_changed_world():
    kw = {"seed": 9, "length": 260.0, "revisit": "both", "world_size": 300.0}
    moving = simulate_drive("urban", "vlp16", **kw)
    static = simulate_drive("urban", "vlp16", changes=False, **kw)
    _i, j, _ = moving.revisits(radius=3.0)[0]
    # The same pose and noise: only what changed between visits (and the road users) differs.
    assert moving.poses[j].tobytes() == static.poses[j].tobytes()
    assert not np.array_equal(moving.scan(j).points, static.scan(j).points)
    assert moving.metadata["changes_between_visits"] and not static.metadata["changes_between_visits"]


def test_artefacts_rain_mixed_pixels_and_ego_occlusion(urban):
    hdl = get_sensor("hdl64")
    T = _street_pose(urban, hdl)
    pts, rings = render_scan(urban, hdl, T, rng=3, return_rings=True)
    assert rings.dtype == np.uint16 and rings.max() < hdl.beams and len(rings) == len(pts)
    r = np.linalg.norm(pts[:, :3], axis=1)

    # Rain-like returns just past the minimum range, above the ground (a heavy shower to count them).
    def near(p):
        return np.sum((np.linalg.norm(p[:, :3], axis=1) < hdl.min_range + 4.1) & (p[:, 2] > -1.2))

    rain = render_scan(urban, dataclasses.replace(hdl, spurious_rate=0.01), T, rng=3)
    dry = render_scan(urban, dataclasses.replace(hdl, spurious_rate=0.0), T, rng=3)
    assert near(rain) > near(dry) + 100
    free = render_scan(urban, hdl.without_ego(), T, rng=3)
    low = np.deg2rad(-20.0)
    el = np.arcsin(pts[:, 2] / r)
    el_free = np.arcsin(free[:, 2] / np.linalg.norm(free[:, :3], axis=1))
    assert np.sum(el_free < low) > np.sum(el < low) * 1.05
    clean = render_scan(urban, dataclasses.replace(hdl, mixed_pixel_prob=0.0), T, rng=3)
    assert len(clean) > 0 and not np.array_equal(clean, pts)


@pytest.mark.parametrize("preset", sorted(set(PRESETS) - {"rural"}))
def test_every_preset_with_every_sensor(preset):
    world = generate_world(preset, seed=2, size=300.0)
    for name in SENSORS:
        sensor = get_sensor(name)
        pts = render_scan(world, sensor, _street_pose(world, sensor), rng=0)
        assert len(pts) > 0.2 * sensor.beams * sensor.columns, (preset, name)


@pytest.mark.parametrize("command", ["simulate", "evaluate", "demo"])
def test_every_preset_is_offered_by_the_commands_that_simulate(command):
    from spherevlad_ros.cli import build_parser

    flag, dest = ("--sim", "sim") if command == "evaluate" else ("--preset", "preset")
    extra = ["--out", "o"] if command == "simulate" else []
    for preset in PRESETS:
        assert getattr(build_parser().parse_args([command, flag, preset, *extra]), dest) == preset
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, flag, "atlantis", *extra])


def test_the_held_out_drives_cover_every_preset():
    from pathlib import Path

    from spherevlad_ros.training.recipe import load_recipe

    recipe = load_recipe(Path(__file__).resolve().parent.parent / "config" / "default_model.yaml")
    held_out = {d["preset"] for d in recipe["evaluation"]["sim"]}
    assert held_out == set(PRESETS) - {"rural"}


def test_highway_is_long_straight_and_sparse():
    hw = generate_world("highway", seed=1, size=1000.0)
    ur = generate_world("urban", seed=1, size=1000.0)
    mean_edge = np.mean([hw.roads.edge_length(e) for e in range(len(hw.roads.edges))])
    assert mean_edge > 2.5 * np.mean([ur.roads.edge_length(e) for e in range(len(ur.roads.edges))])
    assert hw.counts["buildings"] < 0.2 * ur.counts["buildings"]
    assert PRESETS["rural"] is PRESETS["village"]


def test_a_frame_renders_the_same_alone_or_in_a_drive():
    kw = {"seed": 3, "length": 40.0, "revisit": "none", "world_size": 200.0, "scan_spacing": 4.0}
    a = simulate_drive("urban", "vlp16", **kw)
    b = simulate_drive("urban", "vlp16", **kw)
    in_order = [f.points.tobytes() for f in a.iter_frames()]
    k = len(b) - 2
    assert b.scan(k).points.tobytes() == in_order[k]  # rendered first, out of order
    assert b.scan(1).points.tobytes() == in_order[1]
