"""ament_python package wing_inspection (colcon, or ``pip install -e ros/wing_inspection``).

The Python sources, config/, models/ and launch/ live at the repository's top level; this folder holds what makes
them a ROS 2 package (package.xml, setup.cfg, the ament index marker), so that the repository's root is no
package and colcon also finds the interface package in interfaces/wing_inspection_msgs.
"""

from pathlib import Path

from setuptools import find_packages, setup

package = "wing_inspection"
here = Path(__file__).resolve().parent
root = here.parents[1]                      # the repository
rel = Path("..") / ".."                     # setuptools wants paths relative to this folder


def files(folder: str, pattern: str = "*") -> list[str]:
    return sorted(str(rel / folder / p.name) for p in (root / folder).glob(pattern) if p.is_file())


setup(
    name=package,
    version="0.1.0",
    description="Drone images of an aircraft -> measured 3D surface and damage report (ROS 2 Jazzy)",
    package_dir={"": str(rel)},
    packages=find_packages(str(root), include=[package, f"{package}.*"]),
    package_data={package: ["schema/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package}"]),
        (f"share/{package}", ["package.xml"]),
        (f"share/{package}/config", files("config")),
        (f"share/{package}/launch", files("launch", "*.py")),
        (f"share/{package}/models", files("models", "*.pt")),
    ],
    python_requires=">=3.11",
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "wing-inspect = wing_inspection.cli:main",
            "bag_player = wing_inspection.nodes.bag_player:main",
            "calibration_node = wing_inspection.nodes.calibration_node:main",
            "feature_node = wing_inspection.nodes.feature_node:main",
            "pose_node = wing_inspection.nodes.pose_node:main",
            "segmentation_node = wing_inspection.nodes.segmentation_node:main",
            "dense_node = wing_inspection.nodes.dense_node:main",
            "inspection_node = wing_inspection.nodes.inspection_node:main",
            "inspection_server = wing_inspection.nodes.inspection_server:main",
        ],
    },
)
