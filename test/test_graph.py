"""The real graph (one process per node) on a small simulated 2-drone bag, and a node killed mid-run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from wing_inspection.core.parts import Part
from wing_inspection.io.bag import BagReader
from wing_inspection.sim.aircraft import DamageSpec
from wing_inspection.sim.flight import SimConfig, bag_path_for, load_truth, simulate_to_folder

# A small flight for 2 CPU cores: 16 images per drone at 512x384, 512 keypoints per image (LightGlue near 0.3 s a
# pair on CPU), feature_node window 2 + retrieval 1 (the other drone's image of the same moment and the drone's own
# previous one). The inspection node reports when the graph asks (bag played, poses and cloud complete), not on
# each pause of the cloud: interim reports slow the upstream nodes on 2 cores. --timeout and the subprocess
# timeouts are hang guards, not speed checks. docs/performance.md has the measured times.
KEYPOINTS = 512
VENV_BIN = Path(sys.executable).parent
# one parameter file for the three paths (graph, run, inspect): they read it the same way
PARAMS = {"feature_node": {"ros__parameters": {"max_keypoints": KEYPOINTS, "window": 2, "retrieval_k": 1}},
          "pose_node": {"ros__parameters": {"update_every": 6}},
          "inspection_node": {"ros__parameters": {"settle_s": 300.0}}}
# dents deep enough to see at 512 px (about 2.1 mm per pixel on the 1 m model)
DAMAGE = (DamageSpec("dent", Part.RIGHT_WING, 0.5, 0.4, radius_m=0.06, depth_m=0.012),
          DamageSpec("bump", Part.LEFT_WING, 0.55, 0.4, radius_m=0.06, depth_m=0.012))


@pytest.fixture(scope="module")
def small_flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("graph") / "sim"
    cfg = SimConfig.from_preset("demo", seed=2, drones=2, images_per_drone=16, width=512, height=384,
                                calib_views=14, seg_images=0, damage=DAMAGE, depression_deg=(40.0, 22.0))
    simulate_to_folder(cfg, out, progress=False)
    import yaml

    (out / "params.yaml").write_text(yaml.safe_dump(PARAMS))
    return out, cfg


def _graph_cmd(sim, out, *extra, verb="graph"):
    bag = ["--bag", str(bag_path_for(sim, "mcap"))] if verb == "graph" else [str(bag_path_for(sim, "mcap"))]
    return [sys.executable, "-m", "wing_inspection.cli", verb, *bag, "--out", str(out),
            "--reference", str(sim / "truth" / "aircraft_reference.ply"), "--settle", "8",
            "--timeout", "2400", "--params", str(sim / "params.yaml"), *extra]


@pytest.fixture(scope="module")
def graph_run(small_flight, tmp_path_factory):
    """The graph run as a fleet client asks for it: a goal to inspection_server's /inspect_flight action, which runs
    `wing-inspect graph` on the bag; the run's folder, with the action's feedback and result beside it."""
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor

    from wing_inspection.nodes.common import configure_ros_environment
    from wing_inspection_msgs.action import InspectFlight

    sim, _ = small_flight
    root = tmp_path_factory.mktemp("graph_run")
    log = root / "server.log"
    with open(log, "w") as f:
        server = subprocess.Popen([str(VENV_BIN / "inspection_server"), "--ros-args", "-p", f"out_root:={root}",
                                   "-p", f"params_file:={sim / 'params.yaml'}", "-p", "timeout_s:=2400.0"],
                                  stdout=f, stderr=subprocess.STDOUT)
    configure_ros_environment()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    feedback = []
    try:
        node = rclpy.create_node("fleet_client", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        client = ActionClient(node, InspectFlight, "/inspect_flight")
        assert client.wait_for_server(timeout_sec=120), log.read_text()

        def until(future, seconds):
            end = time.monotonic() + seconds
            while not future.done() and time.monotonic() < end and server.poll() is None:
                ex.spin_once(timeout_sec=0.2)
            assert future.done(), log.read_text()[-3000:]
            return future.result()

        bad = InspectFlight.Goal(aircraft_id="x", bag=str(sim / "no_such_bag.mcap"))
        assert not until(client.send_goal_async(bad), 60).accepted   # refused at once, nothing runs
        goal = InspectFlight.Goal(aircraft_id="test-jet", reference_path=str(sim / "truth" / "aircraft_reference.ply"),
                                  bag=str(bag_path_for(sim, "mcap")), calibrate=True, settle_s=8.0)
        handle = until(client.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m.feedback)), 60)
        assert handle.accepted
        answer = until(handle.get_result_async(), 3000)
    finally:
        rclpy.try_shutdown(context=ctx)
        server.send_signal(signal.SIGINT)
        server.wait(timeout=120)
    result = answer.result
    out = Path(result.output_dir)
    assert result.success, (result.message, (out.parent / f"{out.name}.log").read_text()[-3000:])
    assert out.parent == root and out.name.startswith("test-jet-") and result.report_path == str(out / "report" / "report.json")
    (out / "action.json").write_text(json.dumps({
        "images": result.images, "registered": result.registered,
        "findings": [{"part": f.part, "kind": f.kind, "depth_mm": f.depth_mm} for f in result.findings],
        "feedback": [{"received": f.images_received, "registered": f.images_registered, "points": f.dense_points,
                      "findings": f.findings, "stage": f.stage} for f in feedback]}))
    return out


def test_graph_end_to_end(small_flight, graph_run):
    sim, cfg = small_flight
    out = graph_run
    result = json.loads((out / "graph_result.json").read_text())
    assert result["registered"] == cfg.drones * cfg.images_per_drone
    assert all(c in (0, -signal.SIGINT, 130) for c in result["exit_codes"].values()), result["exit_codes"]
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["schema_version"] == "1.1" and (out / "report" / "report.html").stat().st_size > 50_000
    # what the fleet client got from the action: the counts and the findings of the report, feedback on the way
    action = json.loads((out / "action.json").read_text())
    assert action["registered"] == result["registered"] and action["images"] == cfg.drones * cfg.images_per_drone
    assert [(f["kind"], round(f["depth_mm"], 3)) for f in action["findings"]] == \
        [(f["kind"], round(f["depth_mm"], 3)) for f in report["findings"]]
    fb = action["feedback"]
    assert len(fb) > 20 and fb[-1]["received"] == cfg.drones * cfg.images_per_drone, fb[-3:]
    assert max(f["registered"] for f in fb) == cfg.drones * cfg.images_per_drone and max(f["points"] for f in fb) > 10_000
    regs = [f["registered"] for f in fb]
    assert any(0 < r < max(regs) for r in regs)   # it came in while the graph ran, not only at the end
    assert (out / "dense" / "dense_points.ply").stat().st_size > 10_000
    # the live report holds the upstream modules too, from what their nodes wrote: calibration (Fig. 10), feature
    # counts, poses (Fig. 14), part overlays (Fig. 15)
    sec, figs = report["sections"], report["figures"]
    drones = [f"drone{k + 1}" for k in range(cfg.drones)]
    assert sorted(sec["calibration"]) == drones and all(sec["calibration"][d]["rms_px"] < 0.5 for d in drones), sec
    assert sec["features"]["images"] == cfg.drones * cfg.images_per_drone and sec["features"]["keypoints_mean"] > 200
    assert sec["features"]["matches_per_pair_median"] > 20, sec["features"]   # 38-44 measured at 512 keypoints
    assert sec["poses"]["registered"] == cfg.drones * cfg.images_per_drone and sec["poses"]["points"] > 300, sec
    assert sorted(sec["segmentation"]) == drones and all(v["shown"] >= 1 for v in sec["segmentation"].values())
    assert len(figs["calibration"]) == 2 * cfg.drones and len(figs["poses"]) == 1 and len(figs["segmentation"]) >= 2
    assert all((out / "report" / f["file"]).stat().st_size > 1000 for v in figs.values() for f in v)
    truth = load_truth(sim)["damage"]["damages"]
    from wing_inspection.core.evaluation import evaluate_findings

    m = evaluate_findings(report["findings"], truth, match_radius_m=0.02)
    assert not m.missed, (report["findings"], m)
    for fi, did in m.matched:
        f, d = report["findings"][fi], truth[did]
        assert f["part"] == d["part"] and np.sign(f["depth_mm"]) == np.sign(d["depth_m"])
    # every output topic was recorded and reads back with the project's own reader
    with BagReader(out / "outputs.mcap") as reader:
        names = {t.name: t.count for t in reader.topics()}
    for topic in ("/poses", "/dense_points", "/mesh", "/inspection/report", "/drone1/camera/parts/mask",
                  "/drone2/camera/features"):
        assert names.get(topic, 0) >= 1, names
    assert names["/drone1/camera/parts/mask"] == cfg.images_per_drone
    # /tf: each drone's latest camera as <drone>/camera_optical_frame in the pose node's frame
    with BagReader(out / "outputs.mcap") as reader:
        tf = [t for m in reader.messages(["/tf"]) for t in m.msg.transforms]
    assert {t.child_frame_id for t in tf} == {f"{d}/camera_optical_frame" for d in drones}
    assert all(t.header.frame_id == "world" and abs(np.linalg.norm(
        [t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w]) - 1) < 1e-6
        for t in tf)
    # the node's report.json is valid against the published schema
    import jsonschema

    from wing_inspection.core.report import SCHEMA_PATH

    jsonschema.validate(report, json.loads(SCHEMA_PATH.read_text()))
    # the offered QoS is recorded with each topic, so `ros2 bag play` re-latches what was latched
    from rosbags.interfaces import QosDurability, QosReliability
    from rosbags.rosbag2 import Reader

    with Reader(out / "outputs.mcap") as raw:
        qos = {c.topic: c.ext.offered_qos_profiles for c in raw.connections}
    assert qos["/dense_points"] and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in qos["/dense_points"])
    assert qos["/drone1/camera/features"][0].durability == QosDurability.VOLATILE
    assert all(q.reliability == QosReliability.RELIABLE for q in qos["/drone1/camera/features"])
    for node in ("pose_node", "dense_node", "inspection_node", "feature_node", "segmentation_node_drone2"):
        assert (out / "logs" / f"{node}.log").stat().st_size > 0


def _call_finish(timeout_s: float, alive=lambda: True):
    """Call the graph's /inspection/finish (std_srvs/Trigger) from this process; the response, or None (also when
    ``alive()`` turns false: the graph ended without answering)."""
    import rclpy
    from std_srvs.srv import Trigger

    from wing_inspection.nodes.common import configure_ros_environment

    configure_ros_environment()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("fleet_client", context=ctx)
        client = node.create_client(Trigger, "/inspection/finish")
        if not client.wait_for_service(timeout_sec=60):
            return None
        future = client.call_async(Trigger.Request())
        from rclpy.executors import SingleThreadedExecutor

        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        end = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < end and alive():
            ex.spin_once(timeout_sec=0.2)
        return future.result() if future.done() else None
    finally:
        rclpy.try_shutdown(context=ctx)


def _hostile_messages(stop: threading.Event, seconds: float = 60.0) -> None:
    """What any process on the domain may send for a while: /diagnostics under the graph's own node names with
    counts that are not numbers, status strings that are not JSON or carry nonsense fields. The launcher and the
    nodes must take none of it down and none of it into their counts (the real nodes' diagnostics, once a second,
    replace it in the report)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from std_msgs.msg import String

    from wing_inspection.nodes.common import configure_ros_environment

    configure_ros_environment()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("hostile", context=ctx)
    diag = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
    status = node.create_publisher(String, "/poses/status", 10)
    t0 = time.monotonic()
    try:
        while not stop.wait(2.0) and time.monotonic() - t0 < seconds:
            diag.publish(DiagnosticArray(status=[
                DiagnosticStatus(name="/pose_node: poses", values=[KeyValue(key="dropped", value="many")]),
                DiagnosticStatus(name="/feature_node: features", values=[KeyValue(key="received", value="-5")])]))
            status.publish(String(data='{"node": "pose_node", "text": "x", "images": "lots", "registered": [1]}'))
            status.publish(String(data="not json"))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_live_graph_takes_drivers_best_effort_and_compressed_images(small_flight, tmp_path):
    """`graph --live`: no bag player; a separate driver process publishes as camera drivers do (sensor-data QoS,
    best effort, volatile; camera_info with every image): drone1 JPEG CompressedImage, drone2 raw Image. Every
    image is registered, nothing is dropped, and the run ends by itself once no image has come for --settle s."""
    sim, cfg = small_flight
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "wing_inspection.cli", "graph", "--live", "drone1,drone2", "--no-calibrate",
           "--out", str(out), "--reference", str(sim / "truth" / "aircraft_reference.ply"), "--settle", "15",
           "--timeout", "2400", "--params", str(sim / "params.yaml")]
    graph = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(graph.stdout.readline, "")), daemon=True)
    reader.start()
    driver_log = tmp_path / "driver.log"
    with open(driver_log, "w") as log:
        driver = subprocess.Popen([sys.executable, "-m", "wing_inspection.sim.driver", str(bag_path_for(sim, "mcap")),
                                   "drone1:compressed,drone2:raw", "--period", "0.5"], stdout=log, stderr=subprocess.STDOUT)
    stop = threading.Event()
    hostile = threading.Thread(target=_hostile_messages, args=(stop,), daemon=True)
    hostile.start()
    try:
        # once the run has ended by itself, a fleet client asks /inspection/finish: the answer waits for the final
        # report and names it
        deadline = time.monotonic() + 2400
        while not any("no new image for 15 s" in ln for ln in lines) and graph.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.5)
        answer = _call_finish(timeout_s=1200, alive=lambda: graph.poll() is None) if graph.poll() is None else None
        graph.wait(timeout=600)
        reader.join(timeout=10)
        stdout, stderr = "".join(lines), graph.stderr.read()
    finally:
        stop.set()
        hostile.join(timeout=30)
        if driver.poll() is None:
            driver.kill()
        if graph.poll() is None:
            graph.kill()
    assert graph.returncode == 0, stdout[-3000:] + stderr[-3000:] + driver_log.read_text()[-2000:]
    assert driver.wait(timeout=60) == 0 and f"sent {cfg.drones * cfg.images_per_drone} images" in driver_log.read_text()
    result = json.loads((out / "graph_result.json").read_text())
    assert result["live"] is True and result["images"] == cfg.drones * cfg.images_per_drone, result
    assert result["registered"] == cfg.drones * cfg.images_per_drone, result
    assert "no new image for 15 s" in stdout
    assert answer is not None and answer.success and answer.message == str(out / "report" / "report.json"), answer
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["sections"]["poses"]["registered"] == cfg.drones * cfg.images_per_drone
    inputs = report["sections"]["inputs"]
    feats = next(v for k, v in inputs.items() if k.endswith("feature_node: features"))
    assert int(feats["received"]) == int(feats["processed"]) == cfg.drones * cfg.images_per_drone, inputs
    assert all(int(v.get("dropped", 0)) == 0 for v in inputs.values()), inputs
    with BagReader(out / "outputs.mcap") as reader:
        names = {t.name: t.count for t in reader.topics()}
    assert names["/drone1/camera/parts/mask"] == names["/drone2/camera/parts/mask"] == cfg.images_per_drone, names


def test_killed_node_is_named_with_its_exit_code(small_flight, tmp_path):
    sim, _ = small_flight
    out = tmp_path / "run"
    proc = subprocess.Popen(_graph_cmd(sim, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (out / "pids.json").exists() and time.monotonic() < deadline:
        time.sleep(0.5)
    time.sleep(5)
    pids = json.loads((out / "pids.json").read_text())
    os.kill(pids["dense_node"], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 3, stdout[-2000:] + stderr[-2000:]
    assert "node dense_node exited with code -9" in stderr


def _poses_by_index(poses_json):
    """image id -> cam_from_world, ids made path-independent: '<drone>/<k>' for the k-th image in time order."""
    poses = json.loads(poses_json.read_text())["cam_from_world"]
    out = {}
    for drone in sorted({i.split("/")[0] for i in poses}):
        mine = sorted((i for i in poses if i.split("/")[0] == drone), key=lambda i: int(i.rsplit("/", 1)[1]))
        out.update({f"{drone}/{k}": np.asarray(poses[i]) for k, i in enumerate(mine)})
    return out


def _truth_poses_by_index(truth_poses):
    out = {}
    images = truth_poses["images"]
    for drone in sorted({i["image_id"].split("/")[0] for i in images}):
        mine = sorted((i for i in images if i["image_id"].split("/")[0] == drone), key=lambda i: i["stamp_ns"])
        out.update({f"{drone}/{k}": np.asarray(i["cam_from_world"]) for k, i in enumerate(mine)})
    return out


def test_graph_in_process_and_offline_agree(small_flight, graph_run, tmp_path):
    """`graph` (a process per node), `run` (every node on one executor) and `inspect` (core functions, no ROS;
    serial and on Ray) on the same bag: same poses, same cloud, the same damages found."""
    sim, cfg = small_flight
    inproc = tmp_path / "inproc"
    proc = subprocess.run(_graph_cmd(sim, inproc, verb="run"), capture_output=True, text=True, timeout=3000)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert json.loads((inproc / "graph_result.json").read_text())["in_process"] is True
    offline = tmp_path / "offline"
    proc = subprocess.run([sys.executable, "-m", "wing_inspection.cli", "inspect", str(bag_path_for(sim, "mcap")),
                           "--out", str(offline), "--reference", str(sim / "truth" / "aircraft_reference.ply"),
                           "--board", "9x6", "--params", str(sim / "params.yaml")], capture_output=True, text=True,
                          timeout=3000)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # module 2's study in the offline report (the paper's Table 1 and Fig. 13): fewer keypoints at a higher
    # confidence threshold v1, a cumulative share that only grows with v2, the figures on disk
    study = json.loads((offline / "report.json").read_text())["sections"]["features"]
    kp = [r["keypoints_mean"] for r in study["table1"]]
    assert [r["v1"] for r in study["table1"]] == [0.01, 0.02, 0.03, 0.04] and kp[-1] > 0, study
    assert all(a > b for a, b in zip(kp, kp[1:])) and study["pairs"] == 3, study
    shares = list(study["fig13_share_below_v2"].values())
    assert all(a <= b for a, b in zip(shares, shares[1:])) and shares[-1] > 0.5, study
    assert (offline / "features" / "feature_study.png").stat().st_size > 10_000
    # the offline path with its per-image and per-pair work (features, matches, segmentation) on a local Ray of
    # 2 worker processes: the same poses, cloud and findings as the serial path
    on_ray = tmp_path / "offline_ray"
    proc = subprocess.run([sys.executable, "-m", "wing_inspection.cli", "inspect", str(bag_path_for(sim, "mcap")),
                           "--out", str(on_ray), "--reference", str(sim / "truth" / "aircraft_reference.ply"),
                           "--board", "9x6", "--params", str(sim / "params.yaml"), "--workers", "2",
                           "--fig17-views", "0"], capture_output=True, text=True, timeout=3000)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert json.loads((on_ray / "report.json").read_text())["sections"]["workers"] == \
        {"backend": "ray", "address": "local", "workers": 2}

    runs = {"graph": (graph_run / "poses" / "poses.json", graph_run / "dense" / "dense_points.ply",
                      graph_run / "report" / "report.json"),
            "run": (inproc / "poses" / "poses.json", inproc / "dense" / "dense_points.ply",
                    inproc / "report" / "report.json"),
            "offline": (offline / "sparse" / "poses.json", offline / "dense" / "dense_points.ply",
                        offline / "report.json"),
            "offline on Ray": (on_ray / "sparse" / "poses.json", on_ray / "dense" / "dense_points.ply",
                               on_ray / "report.json")}
    _check_agreement(sim, cfg, runs)
    # serial and Ray ran the same computations: the same poses to far below the paths' tolerance (the serial
    # model brought into the truth frame, in metres, as the reference)
    from wing_inspection.core.evaluation import camera_center, evaluate_poses, pose_in_frame, umeyama

    serial = _poses_by_index(offline / "sparse" / "poses.json")
    truth_poses = _truth_poses_by_index(load_truth(sim)["poses"])
    ids = sorted(serial)
    frame = umeyama(np.array([camera_center(serial[i]) for i in ids]),
                    np.array([camera_center(truth_poses[i]) for i in ids]))
    serial_m = {i: pose_in_frame(serial[i], *frame) for i in ids}
    e = evaluate_poses(_poses_by_index(on_ray / "sparse" / "poses.json"), serial_m, cfg.aircraft.span_m)
    assert e.registered == len(ids) and e.center_median_frac < 1e-3 and e.rotation_max_deg < 0.1, e


def _check_agreement(sim, cfg, runs):
    """Poses, clouds and matched findings of the runs agree (``runs``: name -> poses, cloud, report paths)."""
    from scipy.spatial import cKDTree

    from wing_inspection.core.cloud import read_cloud_ply
    from wing_inspection.core.evaluation import (
        camera_center,
        distance_to_mesh,
        evaluate_findings,
        evaluate_poses,
        pose_in_frame,
        umeyama,
    )
    from wing_inspection.core.mesh import read_ply

    span = cfg.aircraft.span_m
    base = _poses_by_index(runs["graph"][0])
    truth_poses = _truth_poses_by_index(load_truth(sim)["poses"])
    reference = read_ply(sim / "truth" / "aircraft_reference.ply")
    truth = load_truth(sim)["damage"]["damages"]
    found = {}
    ids = sorted(base)

    def to_truth(poses):
        """The similarity taking a run's camera centres onto the truth's: into the truth frame, in metres (each
        model has its own arbitrary scale; the online one once came out ~9 units per metre)."""
        return umeyama(np.array([camera_center(poses[i]) for i in ids]),
                       np.array([camera_center(truth_poses[i]) for i in ids]))

    def metric_cloud(poses, cloud_path):
        s, R, t = to_truth(poses)
        return (s * (R @ read_cloud_ply(cloud_path).points.T)).T + t

    tree = cKDTree(metric_cloud(base, runs["graph"][1]))
    base_m = {i: pose_in_frame(base[i], *to_truth(base)) for i in ids}   # errors below in metres
    for name, (poses_path, cloud_path, report_path) in runs.items():
        poses = _poses_by_index(poses_path)
        assert sorted(poses) == ids, name
        # poses agree with the graph's up to the similarity SfM leaves free (each is ~0.3 % of the span from the
        # truth; the online and the batch mapper err independently)
        e = evaluate_poses(poses, base_m, span)
        assert e.center_median_frac < 0.01 and e.rotation_max_deg < 1.0, (name, e)
        # the dense clouds lie on one surface: each brought onto the truth by its own poses, in metres, lies
        # on the truth surface and on the graph's cloud
        cloud = metric_cloud(poses, cloud_path)
        d, _ = tree.query(cloud)
        assert np.median(d) < 0.006 * span, (name, np.median(d))
        assert np.median(distance_to_mesh(cloud, reference)) < 0.003 * span, name
        report = json.loads(report_path.read_text())
        # the departures beyond tolerance, findings and elongated deviations alike: the paths must agree on where
        # the surface departs and by how much; whether a departure this coarse flight measures ragged is round
        # enough to count as a finding (min_compactness) is a borderline call, tested in test_inspection.py (the
        # graph once listed the 12 mm bump at compactness 0.29, the other two at 0.40 and 0.66)
        departures = report["findings"] + report["sections"].get("elongated deviations", {}).get("regions", [])
        assert report["findings"], name
        m = evaluate_findings(departures, truth, match_radius_m=0.02)
        found[name] = {did: departures[fi] for fi, did in m.matched}
    geometric = {d["id"] for d in truth if d["kind"] in ("dent", "bump")}
    assert set(found["run"]) == set(found["graph"]) == set(found["offline"]) == set(found["offline on Ray"]) == \
        geometric, found
    for did in found["graph"]:
        c = [np.asarray(found[n][did]["center_m"]) for n in found]
        depth = [found[n][did]["depth_mm"] for n in found]
        assert max(np.linalg.norm(a - b) for a in c for b in c) < 0.02 * span, (did, c)
        assert len({np.sign(x) for x in depth}) == 1 and max(depth) - min(depth) < 0.3 * max(abs(x) for x in depth), \
            (did, depth)
