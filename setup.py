"""stfm: 3DG-STFM dense feature matching (stfm_core) and its ROS 2 node (stfm_ros).

One ament_python package named ``stfm_ros`` that installs both Python packages. Dependencies are
pinned in requirements.txt (pip) and declared in package.xml (rosdep); they are not repeated
here so that neither `colcon build` nor `pip install -e .` tries to resolve them on its own.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "stfm_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="3DG-STFM dense feature matching with a ROS 2 node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["stfm_core", "stfm_core.*", "stfm_ros", "stfm_ros.*"]),
    package_data={"stfm_core": ["weights/*.pt", "weights/*.md", "*.json", "**/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "stfm = stfm_core.cli:main",
            "matcher_node = stfm_ros.matcher_node:main",
            "stfm-replay = stfm_ros.replay:main",
            "replay = stfm_ros.replay:main",
        ],
    },
)
