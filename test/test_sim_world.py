"""Procedural towns: deterministic, preset-specific, streets kept clear for driving."""

from __future__ import annotations

import numpy as np
import pytest

from spherevlad_ros.sim import PRESETS, generate_world
from spherevlad_ros.sim.world import Material


@pytest.fixture(scope="module")
def urban():
    return generate_world("urban", seed=3, size=300.0)


def test_same_seed_same_world_bytes(urban):
    again = generate_world("urban", seed=3, size=300.0)
    for name in ("vertices", "faces", "face_material", "face_reflectivity"):
        assert getattr(urban, name).tobytes() == getattr(again, name).tobytes()
    other = generate_world("urban", seed=4, size=300.0)
    assert other.vertices.shape != urban.vertices.shape or not np.array_equal(other.vertices, urban.vertices)


def test_presets_have_their_character():
    worlds = {p: generate_world(p, seed=1, size=300.0) for p in PRESETS}
    assert set(worlds) >= {"urban", "suburban", "campus"}
    for w in worlds.values():
        for key in ("buildings", "trees", "poles"):
            assert w.counts[key] > 0, (w.preset, key)
        mats = set(np.unique(w.face_material).tolist())
        assert {Material.ROAD, Material.FACADE, Material.FOLIAGE, Material.TRUNK, Material.CURB} <= mats
    assert worlds["urban"].counts["cars"] > worlds["campus"].counts["cars"]
    assert worlds["suburban"].counts["hedges"] > worlds["urban"].counts["hedges"]
    assert worlds["campus"].counts["buildings"] < worlds["suburban"].counts["buildings"]


def test_street_centres_are_free_to_drive(urban):
    # Nothing but the road surface (street-light arms start at 6 m) above any street centre line.
    pts = np.concatenate([pl[2:-2] for pl in urban.roads.polylines])
    z = urban.height(pts[:, 0], pts[:, 1]) + 0.3
    origins = np.column_stack([pts, z])
    dirs = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    dist, _ = urban.raycaster.cast(origins, dirs)
    assert np.all(dist > 4.5)
    down, face = urban.raycaster.cast(origins, -dirs)
    assert np.all(down < 0.6)
    assert np.all(urban.face_material[face] == Material.ROAD)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown preset"):
        generate_world("desert")
    with pytest.raises(ValueError, match="size"):
        generate_world("urban", size=10.0)
