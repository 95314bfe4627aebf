"""ament_python package wing_inspection; the interfaces (msg/) are built by interfaces/build.sh."""

from pathlib import Path

from setuptools import find_packages, setup

here = Path(__file__).parent
package = "wing_inspection"

setup(
    name=package,
    version="0.1.0",
    description="Drone images of an aircraft -> measured 3D surface and damage report (ROS 2 Jazzy)",
    packages=find_packages(include=[package, f"{package}.*"]),
    package_data={package: ["schema/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package}"]),
        (f"share/{package}", ["package.xml"]),
        (f"share/{package}/config", sorted(str(p) for p in (here / "config").glob("*") if p.is_file())),
        (f"share/{package}/msg", sorted(str(p) for p in (here / "msg").glob("*.msg"))),
        (f"share/{package}/models", sorted(str(p) for p in (here / "models").glob("*.pt"))),
    ],
    python_requires=">=3.11,<3.12",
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
        ],
    },
)
