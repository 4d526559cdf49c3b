"""Test-wide settings: isolated ROS domain, locations of ../shared."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

# Each test run gets its own DDS domain on loopback only, so parallel runs never see each other.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
KITTI = SHARED / "data" / "kitti_mini" / "sequences"
SENSORS = SHARED / "data" / "sensors"
GOLDEN = SHARED / "golden" / "official_spherevlad_reference.pt"


def require(path: Path) -> Path:
    """Skip the calling test with a clear reason when shared data is absent."""
    if not path.exists():
        pytest.skip(f"{path} is absent: ../shared holds the real test data and is not part of a fresh clone")
    return path


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    return require(KITTI)


@pytest.fixture(scope="session")
def sensors_dir() -> Path:
    return require(SENSORS)


@pytest.fixture(scope="session")
def golden_path() -> Path:
    return require(GOLDEN)
