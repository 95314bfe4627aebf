"""Regenerate config/<node>.yaml from the config dataclasses (keeps each file's header comment).

Run after adding or changing a field: ``.venv/bin/python tools/gen_node_yaml.py [node ...]``;
test/test_config.py checks that every file holds every parameter with its default.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
from pathlib import Path

import yaml

CONFIG = Path(__file__).resolve().parents[1] / "config"
NODES = {
    "calibration_node": ("wing_inspection.nodes.calibration_node",
                         ["CalibrationNodeConfig", "CalibrationConfig", "CameraInputConfig"]),
    "feature_node": ("wing_inspection.nodes.feature_node",
                     ["FeatureNodeConfig", "FeatureConfig", "StreamPairConfig", "CameraInputConfig",
                      "CameraInfoInputConfig", "BacklogConfig"]),
    "pose_node": ("wing_inspection.nodes.pose_node", ["PoseNodeConfig", "PoseConfig", "CameraInfoInputConfig"]),
    "segmentation_node": ("wing_inspection.nodes.segmentation_node",
                          ["SegmentationNodeConfig", "SegmentationConfig", "CameraInputConfig", "BacklogConfig"]),
    "dense_node": ("wing_inspection.nodes.dense_node", ["DenseNodeConfig", "DenseConfig", "PhotometricConfig",
                                                        "CameraInputConfig", "CameraInfoInputConfig"]),
    "inspection_node": ("wing_inspection.nodes.inspection_node",
                        ["InspectionNodeConfig", "InspectionConfig", "MeshConfig", "DeviationConfig", "DetectabilityConfig"]),
}


def _default(f: dataclasses.Field):
    v = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
    return list(v) if isinstance(v, tuple) else v


def generate(node: str) -> None:
    module, classes = NODES[node]
    mod = importlib.import_module(module)
    params: dict = {}
    for name in classes:
        for f in dataclasses.fields(getattr(mod, name)):
            params.setdefault(f.name, _default(f))
    path = CONFIG / f"{node}.yaml"
    header = [line for line in path.read_text().splitlines() if line.startswith("#")] if path.exists() else \
        [f"# ROS 2 parameters of {node}: {', '.join(classes)}."]
    # "/**": the file applies to the node in any namespace (ros2 run ... --params-file, launch files)
    body = yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=False, default_flow_style=False)
    path.write_text("\n".join(header) + "\n" + body)
    print(f"wrote {path} ({len(params)} parameters)")


if __name__ == "__main__":
    for n in sys.argv[1:] or list(NODES):
        generate(n)
