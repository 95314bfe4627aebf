"""config/*.yaml and the config dataclasses are one source of truth."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from wing_inspection.config import ConfigError, describe, load_config
from wing_inspection.io.playback import PlayerConfig, map_topic

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_player_yaml_matches_dataclass():
    cfg = load_config(PlayerConfig, CONFIG / "bag_player.yaml", "bag_player")
    assert cfg == PlayerConfig()
    assert all(describe(PlayerConfig).values())  # every parameter is documented
    assert load_config(PlayerConfig, CONFIG / "bag_player.yaml", "bag_player", rate=0).rate == 0.0


def test_unknown_parameter_is_refused(tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("bag_player:\n  ros__parameters:\n    speed: 2\n")
    with pytest.raises(ConfigError, match="unknown parameter.*speed"):
        load_config(PlayerConfig, bad, "bag_player")


def test_topic_mapping():
    cfg = dataclasses.replace(PlayerConfig(), namespace="/drone2")
    assert map_topic("/camera/image_raw", cfg) == "/drone2/camera/image_raw"
    cfg = dataclasses.replace(cfg, remap=("/camera/camera_info:=/cam/info",))
    assert map_topic("/camera/camera_info", cfg) == "/cam/info"


@pytest.mark.parametrize("node_name,module,classes", [
    ("calibration_node", "wing_inspection.nodes.calibration_node",
     ["CalibrationNodeConfig", "CalibrationConfig", "CameraInputConfig"]),
    ("feature_node", "wing_inspection.nodes.feature_node",
     ["FeatureNodeConfig", "FeatureConfig", "StreamPairConfig", "CameraInputConfig", "CameraInfoInputConfig",
      "BacklogConfig"]),
    ("pose_node", "wing_inspection.nodes.pose_node", ["PoseNodeConfig", "PoseConfig", "CameraInfoInputConfig"]),
    ("segmentation_node", "wing_inspection.nodes.segmentation_node",
     ["SegmentationNodeConfig", "SegmentationConfig", "CameraInputConfig", "BacklogConfig"]),
    ("dense_node", "wing_inspection.nodes.dense_node",
     ["DenseNodeConfig", "DenseConfig", "PhotometricConfig", "CameraInputConfig", "CameraInfoInputConfig"]),
    ("inspection_node", "wing_inspection.nodes.inspection_node",
     ["InspectionNodeConfig", "InspectionConfig", "MeshConfig", "DeviationConfig", "DetectabilityConfig"]),
])
def test_node_yaml_holds_every_parameter_with_its_default(node_name, module, classes):
    import importlib

    import yaml
    mod = importlib.import_module(module)
    params = yaml.safe_load((CONFIG / f"{node_name}.yaml").read_text())["/**"]["ros__parameters"]
    names = set()
    for cls_name in classes:
        cls = getattr(mod, cls_name)
        fields = {f.name for f in dataclasses.fields(cls)}
        names |= fields
        cfg = load_config(cls, None, node_name, **{k: v for k, v in params.items() if k in fields})
        assert cfg == cls(), f"{node_name}.yaml differs from the defaults of {cls_name}"
        assert all(describe(cls).values())
    assert set(params) == names


def test_graph_overrides_take_the_parameters_types(tmp_path):
    """``--set pose_node.settle_s=15`` reaches the node as 15.0: a ROS DOUBLE parameter refuses an INTEGER, and
    the node would die at start-up on a value a user wrote naturally; a malformed override is refused."""
    import numpy as np
    import yaml

    from wing_inspection.graph import GraphConfig, GraphError, plan_graph
    from wing_inspection.io.bag import BagWriter
    from wing_inspection.io.convert import numpy_to_image

    bag = tmp_path / "flight"
    with BagWriter(bag) as w:
        w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                numpy_to_image(np.zeros((8, 8, 3), np.uint8), "rgb8", w.kit, stamp_ns=1, frame_id="drone1"), 1)
    cfg = GraphConfig(overrides=("pose_node.settle_s=15", "pose_node.update_every=6",
                                 "feature_node.max_keypoints=512"))
    procs, drones = plan_graph(bag, tmp_path / "run", cfg)
    assert drones == ["drone1"]

    def params(name):
        return yaml.safe_load((tmp_path / "run" / "params" / f"{name}.yaml").read_text())["/**"]["ros__parameters"]

    pose = params("pose_node")
    assert pose["settle_s"] == 15.0 and isinstance(pose["settle_s"], float)
    assert pose["update_every"] == 6 and isinstance(pose["update_every"], int)
    assert params("feature_node")["max_keypoints"] == 512
    with pytest.raises(GraphError, match="node.param=value"):
        plan_graph(bag, tmp_path / "run2", GraphConfig(overrides=("settle_s=15",)))


def test_graph_plans_feature_node_instances_that_share_the_flight(tmp_path):
    """``graph --feature-nodes 3``: three feature nodes by their own names, each told its share, one output folder;
    the launch file gets the same names."""
    import numpy as np
    import yaml

    from wing_inspection.graph import GraphConfig, GraphError, launch_plan, plan_graph
    from wing_inspection.io.bag import BagWriter
    from wing_inspection.io.convert import numpy_to_image

    bag = tmp_path / "flight"
    with BagWriter(bag) as w:
        w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                numpy_to_image(np.zeros((8, 8, 3), np.uint8), "rgb8", w.kit, stamp_ns=1, frame_id="drone1"), 1)
    procs, _ = plan_graph(bag, tmp_path / "run", GraphConfig(feature_nodes=3))
    feats = [p for p in procs if p.executable == "feature_node"]
    assert [p.name for p in feats] == ["feature_node", "feature_node_1", "feature_node_2"]
    for k, p in enumerate(feats):
        values = yaml.safe_load(Path(p.params_file).read_text())["/**"]["ros__parameters"]
        assert (values["shard_index"], values["shard_count"]) == (k, 3)
        assert values["output_dir"] == str(tmp_path / "run" / "features")
    assert "__node:=feature_node_2" in feats[2].argv
    names = [n.get("name", n["executable"]) for n in launch_plan(bag, tmp_path / "run_l", GraphConfig(feature_nodes=2))
             if n["executable"] == "feature_node"]
    assert names == ["feature_node", "feature_node_1"]
    one, _ = plan_graph(bag, tmp_path / "run1", GraphConfig())
    values = yaml.safe_load(Path(next(p for p in one if p.executable == "feature_node").params_file).read_text())
    assert "shard_count" not in values["/**"]["ros__parameters"] or \
        values["/**"]["ros__parameters"]["shard_count"] == 1
    with pytest.raises(GraphError, match="feature_nodes 0"):
        plan_graph(bag, tmp_path / "run0", GraphConfig(feature_nodes=0))


def test_graph_refuses_an_earlier_runs_folder_unless_told_to_replace_it(tmp_path):
    """A second run into a folder an earlier one wrote would list the first run's overlays and files in its
    report: it is refused (exit code 2) with what to do; ``--overwrite`` removes exactly the run's own outputs."""
    from wing_inspection.graph import RUN_OUTPUTS, GraphError, prepare_output

    out = tmp_path / "run"
    prepare_output(out, overwrite=False)                     # a new folder
    prepare_output(out, overwrite=False)                     # an empty one
    (out / "masks" / "drone1").mkdir(parents=True)
    (out / "masks" / "drone1" / "overlay_17.png").write_bytes(b"old")
    (out / "graph_result.json").write_text("{}")
    (out / "notes.txt").write_text("the inspector's own file")
    with pytest.raises(GraphError, match="earlier run .*masks.*--overwrite") as err:
        prepare_output(out, overwrite=False)
    assert err.value.code == 2 and (out / "masks" / "drone1" / "overlay_17.png").exists()
    prepare_output(out, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and "notes.txt" not in RUN_OUTPUTS
    (tmp_path / "file").write_text("x")
    with pytest.raises(GraphError, match="is a file"):
        prepare_output(tmp_path / "file", overwrite=True)


def test_graph_plays_a_bags_compressed_images(tmp_path):
    """A drone bag with only ``image_raw/compressed`` (CompressedImage, as drones record): `graph` finds the drone
    and its player plays that topic; a bag with both plays the raw one."""
    import numpy as np
    import yaml

    from wing_inspection.graph import GraphConfig, plan_graph
    from wing_inspection.io.bag import BagWriter
    from wing_inspection.io.convert import numpy_to_compressed, numpy_to_image

    bag = tmp_path / "flight"
    with BagWriter(bag) as w:
        for k in range(3):
            w.write("/uav3/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                    numpy_to_compressed(np.zeros((8, 8, 3), np.uint8), w.kit, stamp_ns=k + 1), k + 1)
            w.write("/uav4/camera/image_raw", "sensor_msgs/msg/Image",
                    numpy_to_image(np.zeros((8, 8, 3), np.uint8), "rgb8", w.kit, stamp_ns=k + 1), k + 1)
            w.write("/uav4/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                    numpy_to_compressed(np.zeros((8, 8, 3), np.uint8), w.kit, stamp_ns=k + 1), k + 1)
    procs, drones = plan_graph(bag, tmp_path / "run", GraphConfig(calibrate=False))
    assert drones == ["uav3", "uav4"]
    player = yaml.safe_load((tmp_path / "run" / "params" / "bag_player.yaml").read_text())["/**"]["ros__parameters"]
    assert player["topics"][:2] == ["/uav3/camera/image_raw/compressed", "/uav4/camera/image_raw"]


def test_graph_overwrite_keeps_the_earlier_run_when_the_new_bag_is_unreadable(tmp_path):
    """`graph --overwrite` with a bag that cannot be read: exit 2 with the reader's message, and the earlier
    run's report is still there (the bag is checked before anything is removed)."""
    import subprocess
    import sys

    out = tmp_path / "run"
    (out / "report").mkdir(parents=True)
    (out / "report" / "report.json").write_text('{"earlier": true}')
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    for cmd in (["--bag", str(bad)], ["--bag", str(tmp_path / "missing.mcap")], ["--live", "1drone"]):
        proc = subprocess.run([sys.executable, "-m", "wing_inspection.cli", "graph", *cmd, "--out", str(out),
                               "--overwrite"], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
        assert (out / "report" / "report.json").read_text() == '{"earlier": true}'
    assert "broken.mcap" in subprocess.run([sys.executable, "-m", "wing_inspection.cli", "graph", "--bag", str(bad),
                                            "--out", str(out), "--overwrite"], capture_output=True, text=True,
                                           timeout=300).stderr


def test_stage_params_are_one_truth_for_the_offline_path_and_the_graph(tmp_path):
    """The shipped YAML, then a parameter file's node sections, then --set overrides: the offline path's
    dataclasses and the graph's node parameter files get the same values; a parameter no node has is refused."""
    import numpy as np
    import yaml

    from wing_inspection.config import StageParams
    from wing_inspection.core.dense import DenseConfig
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.pairs import StreamPairConfig
    from wing_inspection.graph import GraphConfig, GraphError, plan_graph
    from wing_inspection.io.bag import BagWriter
    from wing_inspection.io.convert import numpy_to_image

    pfile = tmp_path / "params.yaml"
    pfile.write_text(yaml.safe_dump({"feature_node": {"ros__parameters": {"max_keypoints": 700, "window": 4}},
                                     "/dense_node": {"ros__parameters": {"max_image_size": 640}}}))
    over = ("feature_node.window=5", "dense_node.min_ncc=0.6")
    p = StageParams(pfile, over)
    p.check()
    fc, pc, dc = (p.config(FeatureConfig, "feature_node"), p.config(StreamPairConfig, "feature_node"),
                  p.config(DenseConfig, "dense_node"))
    assert (fc.max_keypoints, pc.window, pc.retrieval_k) == (700, 5, StreamPairConfig().retrieval_k)
    assert (dc.max_image_size, dc.min_ncc, dc.window) == (640, 0.6, DenseConfig().window)
    bag = tmp_path / "flight"
    with BagWriter(bag) as w:
        w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                numpy_to_image(np.zeros((8, 8, 3), np.uint8), "rgb8", w.kit, stamp_ns=1, frame_id="drone1"), 1)
    plan_graph(bag, tmp_path / "run", GraphConfig(params_file=str(pfile), overrides=over))
    node = {n: yaml.safe_load((tmp_path / "run" / "params" / f"{n}.yaml").read_text())["/**"]["ros__parameters"]
            for n in ("feature_node", "dense_node")}
    assert (node["feature_node"]["max_keypoints"], node["feature_node"]["window"]) == (700, 5)
    assert (node["dense_node"]["max_image_size"], node["dense_node"]["min_ncc"]) == (640, 0.6)
    with pytest.raises(ConfigError, match="unknown parameter.*dense_node.slanted_sweeps"):
        StageParams(None, ("dense_node.slanted_sweeps=true",)).check()
    with pytest.raises(GraphError, match="unknown parameter"):
        plan_graph(bag, tmp_path / "run2", GraphConfig(overrides=("feature_node.max_keypont=5",)))
    with pytest.raises(ConfigError, match="node.param=value"):
        StageParams(None, ("max_keypoints=5",))
