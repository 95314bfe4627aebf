"""The node graph: every module as its own process, fed by the bag player, watched by the launcher.

``wing-inspect graph --bag BAG --out DIR`` (there is no ``ros2 launch`` in the wheels) starts, per drone
``dK``: ``calibration_node`` (``/dK/calibration``, calibrate mode, publishing ``/dK/camera/camera_info``) and
``segmentation_node`` (``/dK/camera``); then one ``feature_node`` serving every drone's ``image_raw`` as one
time-ordered stream (cross-drone pairs), one ``pose_node``, ``dense_node`` and ``inspection_node``. Parameters come
from ``config/<node>.yaml`` (``ros__parameters``), a ``--params`` file and ``--set`` overrides
(:class:`~wing_inspection.config.StageParams`, as ``inspect`` reads them), with the run's own settings, written to
``DIR/params/`` so each run says exactly what it used. Logs go to
``DIR/logs/<node>.log``. Once every node is up the ``bag_player`` plays the flight; the launcher records
every output topic into ``DIR/outputs.mcap``, waits until the bag is played and the graph has been quiet
for ``settle_s`` with a report newer than the last dense cloud, then stops the nodes with SIGINT. A node
that exits early is reported with its name and exit code, and the launcher exits non-zero. The report
(``DIR/report``) gathers what the upstream nodes wrote (``DIR/calibration/<drone>``, ``DIR/features``,
``DIR/poses``, ``DIR/masks/<drone>``: Fig. 10, the live feature counts, Fig. 14, 15) beside modules 5 and 6.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from wing_inspection.config import ConfigError, StageParams
from wing_inspection.errors import WingInspectionError
from wing_inspection.status import count, parse_status


class GraphError(WingInspectionError):
    """The graph could not run to the end."""

    def __init__(self, message: str, code: int = 3) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class GraphConfig:
    """Options of ``wing-inspect graph``."""

    drones: int = field(default=0, metadata={"help": "drones to run (0: every /<drone>/camera/image_raw in the bag)"})
    live: tuple[str, ...] = field(default=(), metadata={
        "help": "live mode: these drones' /<drone>/camera/image_raw[/compressed] and camera_info from other "
                "processes (drivers, ros2 bag play); no bag player. Ends on /inspection/finish or settle_s "
                "without a new image once images have come"})
    reference_path: str = field(default="", metadata={"help": "reference mesh for the inspection node"})
    board: tuple[int, ...] = field(default=(9, 6), metadata={"help": "chessboard inner corners (cols, rows)"})
    square_m: float = field(default=0.022, metadata={"help": "chessboard square size (m)"})
    calibrate: bool = field(default=True, metadata={
        "help": "calibrate each drone from its chessboard topic (else play the bag's camera_info)"})
    rate: float = field(default=1.0, metadata={
        "help": "bag playback rate: 1 as recorded (live-like), 0 as fast as DDS takes it (nodes may then miss images)"})
    settle_s: float = field(default=20.0, metadata={
        "help": "quiet time after the bag (live: after the last image) that ends the run"})
    timeout_s: float = field(default=1800.0, metadata={"help": "give up after this long"})
    startup_timeout_s: float = field(default=120.0, metadata={"help": "longest wait for the nodes to come up"})
    record: bool = field(default=True, metadata={"help": "record every output topic into outputs.mcap"})
    aircraft_id: str = field(default="aircraft", metadata={"help": "name in the report"})
    overrides: tuple[str, ...] = field(default=(), metadata={
        "help": "extra parameters 'node.param=value' (YAML value), e.g. dense_node.max_image_size=640"})
    params_file: str = field(default="", metadata={
        "help": "ROS 2 parameter YAML with a section per node over the shipped config/*.yaml (as inspect reads it)"})
    feature_nodes: int = field(default=1, metadata={
        "help": "feature_node instances sharing the flight (each computes its share of the images, "
                "feature_node.shard_index/shard_count); >= 1"})
    overwrite: bool = field(default=False, metadata={
        "help": "replace what an earlier run left in the output folder (else a folder holding one is refused)"})


# what a run writes into its output folder: an earlier run's files there would mix into this one's report (the
# segmentation overlays are named by stamp, the report lists every file of the upstream folders)
RUN_OUTPUTS = ("calibration", "features", "poses", "masks", "dense", "report", "params", "logs", "outputs.mcap",
               "graph_result.json", "pids.json")


def prepare_output(out: Path, overwrite: bool) -> None:
    """Make ``out`` ready for a run: refuse (:class:`GraphError`, code 2) a folder an earlier run wrote into, or with
    ``overwrite`` remove exactly what that run wrote (:data:`RUN_OUTPUTS`; anything else there is left alone)."""
    import shutil

    if out.exists() and not out.is_dir():
        raise GraphError(f"{out} is a file, not a folder: choose another --out", code=2)
    old = [out / n for n in RUN_OUTPUTS if (out / n).exists() or (out / n).is_symlink()]
    if old and not overwrite:
        raise GraphError(f"{out} holds an earlier run ({', '.join(p.name for p in old)}): its files would mix into "
                         "this run's report; pass --overwrite to replace them, or choose another --out", code=2)
    for p in old:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _bin(name: str) -> str:
    cand = Path(sys.executable).parent / name
    return str(cand) if cand.exists() else name


@dataclass
class NodeProc:
    """One node of the plan: how ``graph`` starts it (``argv``) and what a launch file needs (executable,
    namespace, parameter file, remappings)."""

    name: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    executable: str = ""
    namespace: str = "/"
    params_file: str = ""
    remaps: tuple[str, ...] = ()


IMAGE_TOPICS = ("camera/image_raw", "camera/image_raw/compressed")


def _drones_in(bag: Path) -> tuple[list[str], dict[str, int]]:
    """Drones with a ``/<drone>/camera/image_raw`` (or ``image_raw/compressed``) topic, and the message count of
    every topic."""
    from wing_inspection.io.bag import BagReader
    from wing_inspection.io.info import drone_of

    with BagReader(bag) as reader:
        topics = reader.image_topics()
        counts = {t.name: t.count for t in reader.topics()}
    drones = sorted({drone_of(t) for t in topics if t.endswith(IMAGE_TOPICS)})
    return drones, counts


def _camera_topic(d: str, topics: dict[str, int]) -> str:
    """The drone's image topic in the bag: raw when it has one, else compressed."""
    raw = f"/{d}/camera/image_raw"
    return raw if raw in topics or f"{raw}/compressed" not in topics else f"{raw}/compressed"


def check_drone_names(drones: list[str] | tuple[str, ...]) -> list[str]:
    """Drone names as ROS name tokens (letters, digits, underscores, not starting with a digit)."""
    import re

    out = []
    for d in drones:
        d = d.strip().strip("/")
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", d):
            raise GraphError(f"drone name {d!r} is not a ROS name token (letters, digits, _; not starting with a "
                             "digit)", 2)
        out.append(d)
    if not out:
        raise GraphError("--live needs at least one drone name", 2)
    if len(set(out)) != len(out):
        raise GraphError(f"drone names repeat: {', '.join(out)}", 2)
    return out


def _typed(defaults: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` with whole numbers given for a float parameter made floats: ``--set node.settle_s=15`` must
    not fail on the ROS parameter's type (DOUBLE, given INTEGER)."""
    out = {}
    for k, v in overrides.items():
        d = defaults.get(k)
        if isinstance(d, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        out[k] = v
    return out


def plan_graph(bag: Path | None, out: Path, cfg: GraphConfig, in_process: bool = False,
               inventory: tuple[list[str], dict[str, int]] | None = None) -> tuple[list[NodeProc], list[str]]:
    """The node processes (params files written) and the drones. ``inventory``: the bag's ``_drones_in`` when the
    caller has read it already (it is a pass over the whole bag).

    ``bag`` None: live mode (``cfg.live`` names the drones), no bag player; a calibration node per drone listens
    on ``/<drone>/calibration/image_raw`` unless ``cfg.calibrate`` is off (the drivers' camera_info).
    ``in_process``: torch's thread count is one per process, so no node pins it (``threads`` 0), and the
    player does not shut the shared context down when the bag ends.
    """
    if bag is None:
        drones = check_drone_names(cfg.live)
        topics = {f"/{d}/calibration/image_raw": 0 for d in drones} if cfg.calibrate else {}
    else:
        drones, topics = inventory or _drones_in(bag)  # topics: name -> message count
        if drones:   # they become folder names (masks/<drone>) and namespaces
            check_drone_names(drones)
    if cfg.drones:
        drones = drones[: cfg.drones]
    if not drones:
        raise GraphError(f"{bag} has no /<drone>/camera/image_raw topic", 2)
    (out / "params").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    try:
        params_of = StageParams(cfg.params_file or None, cfg.overrides)
        params_of.check()
    except ConfigError as err:
        raise GraphError(str(err), 2) from err
    cams = [f"{d}/camera" for d in drones]
    procs: list[NodeProc] = []

    def add(name: str, exe: str, extra: dict[str, Any], ns: str = "/", remaps: tuple[str, ...] = ()) -> None:
        shipped = params_of.shipped(exe)
        base = {**_typed(shipped, params_of.values(exe)), **extra}
        values = {**base, **_typed(shipped, params_of.overrides.get(exe, {})),
                  **_typed(shipped, params_of.overrides.get(name, {}))}
        values = {k: v for k, v in values.items() if v != []}  # rcl cannot type an empty array: keep the default
        pfile = out / "params" / f"{name}.yaml"
        pfile.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}, sort_keys=False))
        argv = [_bin(exe), "--ros-args", "-r", f"__ns:={ns}", "--params-file", str(pfile)]
        for r in remaps:
            argv += ["-r", r]
        procs.append(NodeProc(name, argv, out / "logs" / f"{name}.log", executable=exe, namespace=ns,
                              params_file=str(pfile), remaps=tuple(remaps)))

    for d in drones:
        calib_topic = f"/{d}/calibration/image_raw"
        if cfg.calibrate and calib_topic in topics:
            add(f"calibration_node_{d}", "calibration_node",
                {"mode": "calibrate", "output_dir": str(out / "calibration" / d), "board_cols": cfg.board[0],
                 "board_rows": cfg.board[1], "square_size_m": cfg.square_m, "camera_name": d,
                 "min_view_distance": 0.0, "views_needed": 12, "queue_size": 1000},
                ns=f"/{d}/calibration", remaps=(f"camera_info:=/{d}/camera/camera_info",))
        # a bag at full speed outruns the networks: queues as long as the bag, nothing dropped
        add(f"segmentation_node_{d}", "segmentation_node", {"publish_masked_image": False, "queue_size": 2000,
                                                             "threads": 0 if in_process else 1,
                                                             "output_dir": str(out / "masks" / d)},
            ns=f"/{d}/camera")
    # one feature node for all drones: one time-ordered stream, so interleaved drones are matched to each other
    # live without calibration: camera_info comes only from the drivers (best effort), no latched subscription
    info = {"latched_camera_info": False} if bag is None and not cfg.calibrate else {}
    if cfg.feature_nodes < 1:
        raise GraphError(f"feature_nodes {cfg.feature_nodes}: need at least 1", 2)
    for k in range(cfg.feature_nodes):   # several: each computes its share of the images (nodes/feature_node.py)
        name = "feature_node" if k == 0 else f"feature_node_{k}"
        add(name, "feature_node", {"cameras": cams, "queue_size": 2000, "output_dir": str(out / "features"), **info,
                                   **({"shard_index": k, "shard_count": cfg.feature_nodes}
                                      if cfg.feature_nodes > 1 else {})},
            remaps=(f"__node:={name}",) if k else ())
    add("pose_node", "pose_node", {"cameras": cams, "output_dir": str(out / "poses"), **info})
    add("dense_node", "dense_node", {"cameras": cams, "output_dir": str(out / "dense"), **info})
    # the report gathers what the upstream nodes wrote (Fig. 10, 14, 15), as the offline pipeline's does
    upstream = [str(out / "calibration" / d) for d in drones if any(p.name == f"calibration_node_{d}" for p in procs)]
    upstream += [str(out / "features"), str(out / "poses")] + [str(out / "masks" / d) for d in drones]
    add("inspection_node", "inspection_node", {"reference_path": cfg.reference_path, "aircraft_id": cfg.aircraft_id,
                                               "output_dir": str(out / "report"), "upstream_dirs": upstream})
    if bag is None:
        return procs, drones
    play = [_camera_topic(d, topics) for d in drones]
    play += [f"/{d}/calibration/image_raw" for d in drones if cfg.calibrate and f"/{d}/calibration/image_raw" in topics]
    if not cfg.calibrate:
        play += [f"/{d}/camera/camera_info" for d in drones if f"/{d}/camera/camera_info" in topics]
    add("bag_player", "bag_player", {"bag": str(bag), "rate": float(cfg.rate), "topics": play,
                                     "wait_for_subscribers": 1, "exit_when_done": not in_process,
                                     "latched_subscribers": 2})  # camera_info: pose_node and dense_node
    return procs, drones


def launch_plan(bag: str | Path | None, out: str | Path, cfg: GraphConfig,
                enclaves: str = "") -> list[dict[str, Any]]:
    """The graph's plan as ``launch_ros.actions.Node`` arguments (``launch/inspection.launch.py``): the same nodes,
    namespaces, remappings and parameter files (written into ``out/params``) as ``wing-inspect graph``.
    ``enclaves`` (e.g. ``/wing_inspection``): each node runs in the SROS2 enclave ``<enclaves><namespace>/<exe>``
    of the keystore in ``ROS_SECURITY_KEYSTORE``."""
    procs, _ = plan_graph(Path(bag) if bag else None, Path(out), cfg)
    nodes = []
    for p in procs:
        node = {"package": "wing_inspection", "executable": p.executable,
                "namespace": p.namespace, "parameters": [p.params_file],
                "remappings": [tuple(r.split(":=", 1)) for r in p.remaps if not r.startswith("__node:=")],
                "output": "screen"}
        if _node_name(p) != p.executable:
            node["name"] = _node_name(p)
        if enclaves:
            node["ros_arguments"] = ["--enclave", f"/{enclaves.strip('/')}{p.namespace.rstrip('/')}/{p.executable}"]
        nodes.append(node)
    return nodes


OUTPUT_TOPICS = [("/poses", "geometry_msgs/msg/PoseArray"), ("/sparse_points", "sensor_msgs/msg/PointCloud2"),
                 ("/dense_points", "sensor_msgs/msg/PointCloud2"), ("/mesh", "visualization_msgs/msg/Marker"),
                 ("/inspection/report", "wing_inspection_msgs/msg/InspectionReport"),
                 ("/poses/status", "std_msgs/msg/String"), ("/dense/status", "std_msgs/msg/String"),
                 ("/inspection/status", "std_msgs/msg/String"),
                 ("/inspection/findings", "visualization_msgs/msg/MarkerArray"),
                 ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"), ("/tf", "tf2_msgs/msg/TFMessage"),
                 ("/tf_static", "tf2_msgs/msg/TFMessage")]
PER_DRONE_TOPICS = [("camera/parts/mask", "sensor_msgs/msg/Image"),
                    ("camera/features", "wing_inspection_msgs/msg/Features"),
                    ("camera/matches", "wing_inspection_msgs/msg/Matches"), ("camera/path", "nav_msgs/msg/Path"),
                    ("camera/camera_info", "sensor_msgs/msg/CameraInfo")]


NODE_CLASSES = {"calibration_node": "calibration_node:CalibrationNode",
                "segmentation_node": "segmentation_node:SegmentationNode", "feature_node": "feature_node:FeatureNode",
                "pose_node": "pose_node:PoseNode", "dense_node": "dense_node:DenseNode",
                "inspection_node": "inspection_node:InspectionNode", "bag_player": "bag_player:BagPlayerNode"}


class _Processes:
    """Every node its own process (``wing-inspect graph``)."""

    def __init__(self, out: Path, log) -> None:
        from wing_inspection.nodes.common import configure_ros_environment

        configure_ros_environment()
        self.env = dict(os.environ)
        self.env.setdefault("ROS_LOG_DIR", str(out / "logs" / "ros"))
        self.env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
        self.out, self.procs, self.player, self.log = out, [], None, log
        self.client = None

    def attach(self, client) -> None:
        self.client = client

    def _spawn(self, p: NodeProc) -> None:
        p.proc = subprocess.Popen(p.argv, stdout=open(p.log, "w"), stderr=subprocess.STDOUT,  # noqa: SIM115
                                  env=self.env)
        self.procs.append(p)

    def start(self, nodes: list[NodeProc]) -> None:
        for p in nodes:
            self._spawn(p)
        (self.out / "pids.json").write_text(json.dumps({p.name: p.proc.pid for p in nodes}))

    def start_player(self, player: NodeProc) -> None:
        self.player = player
        self._spawn(player)

    def check(self) -> None:
        for p in self.procs:
            code = p.proc.poll() if p.proc else None
            if code is not None and not (p is self.player and code == 0):
                tail = p.log.read_text(errors="replace")[-1500:] if p.log.exists() else ""
                raise GraphError(f"node {p.name} exited with code {code} (log {p.log}):\n{tail}")

    def played(self) -> bool:
        return self.player is not None and self.player.proc.poll() == 0

    def spin_once(self, timeout: float) -> None:
        import rclpy

        rclpy.spin_once(self.client, timeout_sec=timeout)

    def peak_memory(self) -> dict[str, float]:
        """Each running node's peak resident memory (VmHWM, MiB), read before it is stopped."""
        out = {}
        for p in self.procs:
            try:
                for line in Path(f"/proc/{p.proc.pid}/status").read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        out[p.name] = round(int(line.split()[1]) / 1024, 1)
            except (OSError, ValueError, AttributeError):
                continue
        return out

    def stop(self) -> dict[str, int | None]:
        return _stop_all(self.procs, log=self.log)


class _InProcess:
    """Every node in this process, all on one executor (``wing-inspect run``)."""

    def __init__(self, out: Path, log) -> None:
        self.out, self.log, self.nodes, self.player = out, log, [], None
        self.executor = None

    def attach(self, client) -> None:  # after rclpy.init: the executor belongs to the default context
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor()
        self.executor.add_node(client)

    def _make(self, p: NodeProc):
        import importlib

        mod, cls = NODE_CLASSES[_exe_name(p)].split(":")
        factory = getattr(importlib.import_module(f"wing_inspection.nodes.{mod}"), cls)
        try:
            node = factory(cli_args=p.argv[1:], use_global_arguments=False)
        except WingInspectionError as err:
            raise GraphError(f"node {p.name} could not start: {err}", 2) from err
        from wing_inspection.nodes.common import ensure_diagnostics, refuse_parameter_changes

        ensure_diagnostics(node)   # before the refusal: creating its publisher declares QoS parameters
        refuse_parameter_changes(node)
        self.nodes.append((p, node))
        self.executor.add_node(node)
        return node

    def start(self, nodes: list[NodeProc]) -> None:
        for p in nodes:
            self.log(f"[run] starting {p.name}")
            self._make(p)

    def start_player(self, player: NodeProc) -> None:
        self.player = self._make(player)

    def check(self) -> None:
        if self.player is not None and self.player.error:
            raise GraphError(f"node bag_player failed: {self.player.error}")

    def played(self) -> bool:
        return self.player is not None and self.player.done.is_set() and not self.player.error

    def spin_once(self, timeout: float) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def peak_memory(self) -> dict[str, float]:
        import resource

        return {"this process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}  # ru_maxrss: peak, KiB

    def stop(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        for p, node in reversed(self.nodes):  # the player first, the inspection node (its last report) late
            try:
                self.executor.remove_node(node)
                node.destroy_node()
                codes[p.name] = 0
            except Exception as err:  # report every node, not only the first that fails
                self.log(f"[run] {p.name} failed at shutdown: {type(err).__name__}: {err}")
                codes[p.name] = 1
        self.executor.shutdown()
        return codes


def _log(text: str) -> None:
    print(text, flush=True)   # a caller reading the progress through a pipe sees each line when it is said


def run_graph(bag: str | Path | None, out: str | Path, cfg: GraphConfig = GraphConfig(), log=_log,
              in_process: bool = False) -> dict[str, Any]:
    """Run the graph on ``bag`` (see the module doc); raises :class:`GraphError` when a node fails.

    ``bag`` None: live mode on the drones of ``cfg.live`` (images from other processes). In both modes a
    ``std_srvs/Trigger`` on ``/inspection/finish`` ends the run early: the graph works off what has arrived,
    waits for the final report and answers with its path. ``in_process``: the same nodes with the same
    parameters, all in this process on one executor (``wing-inspect run``) instead of one process each.
    """
    import rclpy

    from wing_inspection.io.bag import BagWriter
    from wing_inspection.io.kit import RclpyKit, stamp_to_ns
    from wing_inspection.nodes.common import best_effort_qos, configure_ros_environment, reliable_qos
    from wing_inspection.nodes.inputs import guarded

    live = bag is None
    if live:
        check_drone_names(cfg.live)
    else:
        bag = Path(bag)
        if not bag.exists():
            raise GraphError(f"no bag at {bag}", 2)
        from wing_inspection.io.bag import BagError

        try:   # a bag that cannot be read is refused before an earlier run's outputs are removed
            inventory = _drones_in(bag)
        except BagError as err:
            raise GraphError(str(err), 2) from err
        if not inventory[0]:
            raise GraphError(f"{bag} has no /<drone>/camera/image_raw topic", 2)
    out = Path(out)
    prepare_output(out, cfg.overwrite)
    procs, drones = plan_graph(bag, out, cfg, in_process=in_process, inventory=None if live else inventory)
    counts = {} if live else inventory[1]
    total_images = sum(counts.get(_camera_topic(d, counts), 0) for d in drones)
    configure_ros_environment()
    tag = "[run]" if in_process else "[graph]"
    t0 = time.monotonic()
    player = next((p for p in procs if p.name == "bag_player"), None)
    nodes = [p for p in procs if p is not player]
    backend = _InProcess(out, log) if in_process else _Processes(out, log)
    if not in_process:
        backend.start(nodes)
        log(f"{tag} {len(nodes)} nodes for {', '.join(drones)}; logs in {out / 'logs'}")
    writer = None
    try:
        rclpy.init(args=[])
        client = rclpy.create_node("graph_launcher")
        backend.attach(client)
        writer = BagWriter(out / "outputs.mcap") if cfg.record else None
        kit = RclpyKit()
        state = {"last_activity": time.monotonic(), "reports": [], "last_dense_ns": 0, "registered": 0, "counts": {},
                 "status": {}, "pose_images": [], "diag": {}, "images_seen": 0, "last_image_t": 0.0}

        def recorder(topic: str, typ: str):
            def cb(raw: bytes) -> None:
                if topic != "/diagnostics":   # once a second from every node: not a sign of progress
                    state["last_activity"] = time.monotonic()
                state["counts"][topic] = state["counts"].get(topic, 0) + 1
                if writer is not None:
                    writer.write_raw(topic, typ, bytes(raw), time.time_ns(), qos=lambda: offered_qos(client, topic))
            return cb

        topics = list(OUTPUT_TOPICS) + [(f"/{d}/{t}", typ) for d in drones for t, typ in PER_DRONE_TOPICS]
        latched = {"/poses", "/sparse_points", "/dense_points", "/mesh", "/inspection/report", "/poses/status",
                   "/dense/status", "/inspection/status", "/inspection/findings", "/tf_static"} | \
            {f"/{d}/camera/path" for d in drones} | \
            {f"/{d}/camera/camera_info" for d in drones}
        for topic, typ in topics:
            # live camera_info comes from drivers (best effort, volatile): a reliable reader would not match them
            qos = best_effort_qos(200) if live and topic.endswith("/camera_info") else reliable_qos(200, topic in latched)
            client.create_subscription(kit.cls(typ), topic, guarded(client, topic, recorder(topic, typ)), qos, raw=True)

        def on_report(msg) -> None:
            state["reports"].append((time.monotonic(), stamp_to_ns(msg.header.stamp), len(msg.findings)))
            del state["reports"][:-50]

        def on_dense(msg) -> None:
            state["last_dense_ns"] = stamp_to_ns(msg.header.stamp)
            state["last_dense_t"] = time.monotonic()

        def on_status(topic):
            def cb(msg) -> None:
                st = parse_status(msg.data)
                state["status"][topic] = st["text"]
                if topic == "/poses/status":
                    state["pose_images"].append((time.monotonic(), count(st.get("images"))))
                    del state["pose_images"][:-50]   # a long live stream: the latest are the ones that count
                if topic == "/dense/status" and st.get("all_fused"):
                    state["dense_done_t"] = time.monotonic()
            return cb

        client.create_subscription(kit.cls("wing_inspection_msgs/msg/InspectionReport"), "/inspection/report",
                                   guarded(client, "/inspection/report", on_report),
                                   reliable_qos(5, True))
        client.create_subscription(kit.cls("sensor_msgs/msg/PointCloud2"), "/dense_points",
                                   guarded(client, "/dense_points", on_dense), reliable_qos(1, True))
        client.create_subscription(kit.cls("geometry_msgs/msg/PoseArray"), "/poses",
                                   guarded(client, "/poses", lambda m: state.__setitem__("registered", len(m.poses))),
                                   reliable_qos(5, True))
        for t in ("/poses/status", "/dense/status", "/inspection/status"):
            client.create_subscription(kit.cls("std_msgs/msg/String"), t, guarded(client, t, on_status(t)),
                                       reliable_qos(20, True))
        request = client.create_publisher(kit.cls("std_msgs/msg/Empty"), "/inspection/request", reliable_qos(5))

        def on_diagnostics(msg) -> None:
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                state["diag"][st.name] = values
                if st.name == "/feature_node: features":   # the graph's own node, by its full name
                    seen = count(values.get("received"))
                    if seen > state["images_seen"]:
                        state["images_seen"], state["last_image_t"] = seen, time.monotonic()

        client.create_subscription(kit.cls("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics",
                                   guarded(client, "/diagnostics", on_diagnostics),
                                   reliable_qos(50))

        # /inspection/finish is answered when the final report is written: its callback blocks until then, so it
        # lives on a node of its own, spun by its own executor thread (a coroutine awaiting on the launcher's
        # executor starved the launcher's subscriptions: the run stopped following the nodes)
        import threading

        from rclpy.executors import MultiThreadedExecutor
        from std_srvs.srv import Trigger

        finish = {"asked": threading.Event(), "done": threading.Event(), "answer": (False, "")}

        def on_finish(req, response):  # noqa: ARG001  (Trigger's request is empty)
            if not finish["asked"].is_set():
                state["finish_t"] = time.monotonic()
                finish["asked"].set()
                log(f"{tag} /inspection/finish called: working off what has arrived, then the final report")
            finish["done"].wait()
            response.success, response.message = finish["answer"]
            return response

        finisher = rclpy.create_node("graph_finish")
        finisher.create_service(Trigger, "/inspection/finish", on_finish)
        finish_exec = MultiThreadedExecutor(num_threads=4)   # several callers may wait at once
        finish_exec.add_node(finisher)
        threading.Thread(target=finish_exec.spin, name="finish-service", daemon=True).start()

        def spin(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                backend.spin_once(0.05)

    except BaseException:   # no node outlives a launcher that could not start
        backend.stop()
        if writer is not None:
            writer.close()
        rclpy.try_shutdown()
        raise
    result: dict[str, Any] = {"drones": drones, "out": str(out), "in_process": in_process}
    codes: dict[str, int | None] = {}
    try:
        if in_process:
            backend.start(nodes)
            log(f"{tag} {len(nodes)} nodes for {', '.join(drones)} in this process, one executor")
        expected = {(p.argv[p.argv.index("-r") + 1].split(":=")[1].rstrip("/") + "/" + _node_name(p)).replace("//", "/")
                    for p in nodes}
        deadline = time.monotonic() + cfg.startup_timeout_s
        while True:
            spin(0.5)
            backend.check()
            have = {f"{ns.rstrip('/')}/{n}" for n, ns in client.get_node_names_and_namespaces()}
            if expected <= have:
                break
            if time.monotonic() > deadline:
                raise GraphError(f"nodes not up after {cfg.startup_timeout_s:.0f} s: "
                                 f"{', '.join(sorted(expected - have))}")
        # a node's name shows before its subscriptions exist (models load first): wait for every consumer of
        # the played topics, or a bag played at full speed is gone before the last one listens
        consumers = {(f"/{d}/camera/image_raw" if live else _camera_topic(d, counts)):   # segmentation, dense and
                     2 + cfg.feature_nodes for d in drones}                                   # each feature node
        consumers.update({f"/{d}/calibration/image_raw": 1 for d in drones
                          if any(p.name == f"calibration_node_{d}" for p in nodes)})
        while True:
            spin(0.3)
            backend.check()
            waiting = {t: n for t, n in consumers.items() if client.count_subscribers(t) < n}
            if not waiting:
                break
            if time.monotonic() > deadline:
                raise GraphError(f"subscribers missing after {cfg.startup_timeout_s:.0f} s on "
                                 + ", ".join(f"{t} ({client.count_subscribers(t)}/{n})" for t, n in waiting.items()))
        if live:
            log(f"{tag} all nodes up in {time.monotonic() - t0:.0f} s; listening on "
                + ", ".join(f"/{d}/camera/image_raw[/compressed]" for d in drones)
                + f"; ends on /inspection/finish or {cfg.settle_s:.0f} s without a new image")
        else:
            log(f"{tag} all nodes up in {time.monotonic() - t0:.0f} s; playing {bag}")
            spin(2.0)
            backend.start_player(player)
        t_play = time.monotonic()
        played = False
        asked = 0.0
        last_print = 0.0
        while True:
            spin(0.5)
            backend.check()
            now = time.monotonic()
            if not live and not played and backend.played():
                played = True
                state["played_t"] = now
                log(f"{tag} bag played in {now - t_play:.0f} s")
            if live and not played and state["images_seen"] and now - state["last_image_t"] > cfg.settle_s:
                played = True
                state["played_t"] = now
                log(f"{tag} no new image for {cfg.settle_s:.0f} s after {state['images_seen']}: finishing")
            if finish["asked"].is_set() and not played:
                played = True
                state["played_t"] = now
            if now - last_print > 15:
                last_print = now
                log(f"{tag} {now - t0:5.0f} s: registered {state['registered']}; "
                    + " | ".join(v for v in state["status"].values()))
            # the images to wait for: the bag's (all of them, unless the run was asked to finish), or what came
            asked_to_finish = finish["asked"].is_set()
            target = state["images_seen"] if live or asked_to_finish else total_images
            quiet = now - state["last_activity"] > cfg.settle_s or (asked_to_finish and target > 0)
            # done: every image has its features, the pose node has seen them all, the dense node fused after
            # that, and a report came after the last cloud
            feats = sum(state["counts"].get(f"/{d}/camera/features", 0) for d in drones)
            # images the pose node refused beyond its max_images count as seen by it (its bound accounts for them)
            refused = count(state["diag"].get("/pose_node: poses", {}).get("dropped"))
            pose_t = max((t for t, n in state["pose_images"] if n + refused >= target), default=0.0) if target else 0.0
            state["pose_done_t"] = pose_t or state.get("pose_done_t", 0.0)
            dense_t = state.get("last_dense_t", 0.0)
            dense_done = state.get("dense_done_t", 0.0) > pose_t > 0
            fresh = [r for r in state["reports"] if r[0] > max(dense_t, state.get("dense_done_t", 0.0))]
            if played and quiet and feats >= target and dense_done and fresh:
                break
            if played and now - state["last_activity"] > 3 * cfg.settle_s and dense_done and fresh:
                log(f"{tag} WARNING: only {feats}/{target} images got features (messages lost upstream); "
                    "finishing with what arrived")
                break
            if played and quiet and dense_done and not fresh and now - asked > min(cfg.settle_s, 10.0):
                request.publish(kit.new("std_msgs/msg/Empty", {}))  # the node reports on demand
                asked = now
            if played and asked_to_finish and target == 0 and now - state["finish_t"] > 2:
                raise GraphError("/inspection/finish called before any image arrived: no report", 4)
            if now - t0 > cfg.timeout_s:
                raise GraphError(f"no final report after {cfg.timeout_s:.0f} s; status: {state['status']}")
        total_images = target
        result.update(registered=state["registered"], findings=state["reports"][-1][2], seconds=now - t0,
                      images=total_images, startup_s=t_play - t0, play_s=state.get("played_t", now) - t_play,
                      poses_done_s=state.get("pose_done_t", now) - t_play,
                      dense_done_s=state.get("dense_done_t", now) - t_play,
                      counts=dict(state["counts"]), live=live, inputs=dict(state["diag"]))
        log(f"{tag} done in {now - t0:.0f} s: {state['registered']} poses, {result['findings']} findings")
        if finish["asked"].is_set():
            finish["answer"] = (True, str(out / "report" / "report.json"))
            finish["done"].set()
            time.sleep(1.0)   # the response goes out before the nodes stop
    finally:
        if "finish" in locals():
            if finish["asked"].is_set() and not finish["done"].is_set():
                finish["answer"] = (False, "the graph stopped before its final report; see its log")
                finish["done"].set()
                time.sleep(0.5)
            finish["done"].set()
            finish_exec.shutdown(timeout_sec=2.0)
            finisher.destroy_node()
        result["peak_rss_mib"] = backend.peak_memory()
        codes = backend.stop()
        result["exit_codes"] = codes
        if writer is not None:
            writer.close()
        client.destroy_node()
        rclpy.try_shutdown()
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    if bad:
        logs = {p.name: p.log for p in getattr(backend, "procs", [])}
        tails = "".join(f"\n--- {n}: last lines of {logs[n]}\n" + logs[n].read_text(errors="replace")[-2500:]
                        for n in bad if n in logs and logs[n].exists())
        raise GraphError("nodes failed at shutdown: " + ", ".join(f"{n} (exit code {c})" for n, c in bad.items())
                         + tails)
    result["report"] = str(out / "report" / "report.html")
    try:  # the last report's own errors (no reference overlap, empty cloud...): the caller exits non-zero on them
        result["report_errors"] = json.loads((out / "report" / "report.json").read_text()).get("errors", [])
    except (OSError, ValueError) as err:
        result["report_errors"] = [{"stage": "report", "message": f"cannot read report.json: {err}"}]
    (out / "graph_result.json").write_text(json.dumps(result, indent=2, default=str))
    return result


def offered_qos(node: Any, topic: str) -> list[Any]:
    """The QoS that ``topic``'s publishers offer, as rosbags ``Qos`` for a bag's metadata (as ``ros2 bag record``
    stores them)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def t(d) -> Any:
        ns = int(d.nanoseconds)
        return QosTime(2147483647, 4294967295) if ns <= 0 or ns >= 2**62 else QosTime(ns // 10**9, ns % 10**9)

    out = []
    for info in node.get_publishers_info_by_topic(topic):
        q = info.qos_profile
        out.append(Qos(history=QosHistory(int(q.history)), depth=int(q.depth),
                       reliability=QosReliability(int(q.reliability)), durability=QosDurability(int(q.durability)),
                       deadline=t(q.deadline), lifespan=t(q.lifespan), liveliness=QosLiveliness(int(q.liveliness)),
                       liveliness_lease_duration=t(q.liveliness_lease_duration),
                       avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions)))
    return out


def _exe_name(p: NodeProc) -> str:
    return Path(p.argv[0]).name


def _node_name(p: NodeProc) -> str:
    """The node's ROS name: its executable's unless a ``__node:=`` remapping renames it."""
    return next((r.split(":=", 1)[1] for r in p.remaps if r.startswith("__node:=")), _exe_name(p))


def _stop_all(procs: list[NodeProc], timeout_s: float = 90.0, log=None) -> dict[str, int | None]:
    """SIGINT to every running node (clean rclpy shutdown); one still running after ``timeout_s`` gets SIGUSR1
    (every thread's stack into its log, see :func:`wing_inspection.nodes.common.run_node`) and then SIGKILL.
    Each node's time to exit goes to ``log`` when it took longer than 10 s."""
    t0 = time.monotonic()
    for p in procs:
        if p.proc and p.proc.poll() is None:
            p.proc.send_signal(signal.SIGINT)
    end = t0 + timeout_s
    codes: dict[str, int | None] = {}
    for p in procs:
        if not p.proc:
            continue
        try:
            codes[p.name] = p.proc.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            if hasattr(signal, "SIGUSR1"):
                p.proc.send_signal(signal.SIGUSR1)
                try:
                    codes[p.name] = p.proc.wait(timeout=3.0)
                    continue
                except subprocess.TimeoutExpired:
                    pass
            p.proc.kill()
            codes[p.name] = p.proc.wait()
        took = time.monotonic() - t0
        if log is not None and took > 10:
            log(f"[graph] {p.name} took {took:.0f} s to exit after SIGINT (code {codes[p.name]})")
    return codes
