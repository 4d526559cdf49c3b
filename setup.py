"""ament_python build of spherevlad_ros (colcon / ros2 run) and a plain pip install (the Makefile's .venv)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "spherevlad_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench", "bench.*"]),
    package_data={PACKAGE: ["models/*.pt", "models/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/rviz", glob("rviz/*.rviz")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy",
        "torch>=2.4",
        "kiss-icp==1.3.0",  # GuardedOdometry drives KISS-ICP 1.3.0 internals (test_odometry_guard.py)
        "rosbags>=0.10",
        "pointcloud2>=0.6",  # PointCloud2 <-> numpy (io/pointcloud.py)
        "small_gicp==1.0.1",  # the verification ICP (core/verification.py)
        "scipy",
        "tqdm",
        "matplotlib",
        "pyyaml",
        "psutil",
        "threadpoolctl",  # numpy's BLAS on one thread next to torch (core/threads.py)
    ],
    extras_require={
        "sim": ["trimesh", "embreex"],
        "index": ["faiss-cpu"],
        "slam": ["gtsam"],
    },
    zip_safe=False,
    maintainer="spherevlad_ros maintainers",
    maintainer_email="maintainers@spherevlad-ros.invalid",
    description="SphereVLAD++ LiDAR place recognition and loop-closure detection for ROS 2",
    license="MIT",
    entry_points={
        "console_scripts": [
            "place_node = spherevlad_ros.node.place_node:main",
            "spherevlad = spherevlad_ros.cli:main",
        ],
    },
)
