"""inspection_server: the fleet interface, an action ``/inspect_flight`` (wing_inspection_msgs/action/InspectFlight).

Each goal (aircraft id, reference, a bag or live drones) runs the whole node graph (``wing-inspect graph``, a
process per node) into ``<out_root>/<aircraft_id>-<UTC time>/``; one goal at a time (another is rejected while
one runs). Feedback once a second from what the graph publishes (images received, registered, fused points,
findings so far, the latest status line); the result has the report's path, its findings (DamageFinding) and
the image counts. Cancelling a goal stops its graph (SIGINT: every node stops cleanly).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rclpy.node import Node

from wing_inspection.nodes.common import declare_config, reliable_qos, run_node
from wing_inspection.nodes.inputs import subscription
from wing_inspection.status import count, parse_status


@dataclass(frozen=True)
class InspectionServerConfig:
    """Parameters of inspection_server."""

    out_root: str = field(default="inspections", metadata={"help": "each goal's run goes into a folder here"})
    params_file: str = field(default="", metadata={
        "help": "ROS 2 parameter YAML over the shipped config/*.yaml for every run (graph --params)"})
    default_settle_s: float = field(default=20.0, metadata={"help": "settle_s of a goal that gives 0"})
    timeout_s: float = field(default=3600.0, metadata={"help": "a run that takes longer is stopped (graph --timeout)"})


class InspectionServer(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        from rclpy.action import ActionServer, CancelResponse, GoalResponse
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup

        from wing_inspection_msgs.action import InspectFlight

        super().__init__("inspection_server", **node_kwargs)
        self.cfg = declare_config(self, InspectionServerConfig)
        self.Action = InspectFlight
        self._busy = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._state: dict = {}
        self._lock = threading.Lock()
        topics = MutuallyExclusiveCallbackGroup()
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        from wing_inspection_msgs.msg import InspectionReport

        for t in ("/poses/status", "/dense/status", "/inspection/status"):
            subscription(self, String, t, lambda m, t=t: self._on_status(t, m), reliable_qos(20, True),
                         callback_group=topics)
        subscription(self, InspectionReport, "/inspection/report", self._on_report, reliable_qos(5, True),
                     callback_group=topics)
        subscription(self, DiagnosticArray, "/diagnostics", self._on_diagnostics, reliable_qos(50),
                     callback_group=topics)
        self._reject = GoalResponse.REJECT
        self._accept = GoalResponse.ACCEPT
        self._cancel_ok = CancelResponse.ACCEPT
        self.server = ActionServer(self, InspectFlight, "/inspect_flight", execute_callback=self._execute,
                                   goal_callback=self._on_goal, cancel_callback=lambda goal: self._cancel_ok,
                                   callback_group=ReentrantCallbackGroup())
        self.get_logger().info(f"action /inspect_flight ready; runs go into {Path(self.cfg.out_root).resolve()}")

    # -- what the running graph says ---------------------------------------------------------------
    def _on_status(self, topic: str, msg) -> None:
        st = parse_status(msg.data)
        with self._lock:
            self._state["status"] = st.get("text", "")
            if topic == "/poses/status" and "registered" in st:
                self._state["registered"] = count(st["registered"])
            if topic == "/dense/status" and "points" in st:
                self._state["points"] = count(st["points"])

    def _on_report(self, msg) -> None:
        with self._lock:
            self._state["findings"] = len(msg.findings)

    def _on_diagnostics(self, msg) -> None:
        for st in msg.status:
            if st.name.endswith("feature_node: features"):
                values = {kv.key: kv.value for kv in st.values}
                with self._lock:
                    self._state["received"] = count(values.get("received"))

    # -- goals -------------------------------------------------------------------------------------
    def _on_goal(self, goal):
        if self._busy.locked():
            self.get_logger().warning("goal rejected: a flight is being inspected")
            return self._reject
        if not goal.bag and not list(goal.drones):
            self.get_logger().warning("goal rejected: neither a bag nor live drones")
            return self._reject
        if goal.bag and not Path(goal.bag).exists():
            self.get_logger().warning(f"goal rejected: no bag at {goal.bag}")
            return self._reject
        return self._accept

    def _command(self, goal, out: Path) -> list[str]:
        cmd = [sys.executable, "-m", "wing_inspection.cli", "graph", "--out", str(out),
               "--settle", str(goal.settle_s if goal.settle_s > 0 else self.cfg.default_settle_s),
               "--timeout", str(self.cfg.timeout_s), "--aircraft-id", goal.aircraft_id or "aircraft"]
        cmd += ["--bag", goal.bag] if goal.bag else ["--live", ",".join(goal.drones)]
        if goal.reference_path:
            cmd += ["--reference", goal.reference_path]
        if not goal.calibrate:
            cmd += ["--no-calibrate"]
        if self.cfg.params_file:
            cmd += ["--params", self.cfg.params_file]
        return cmd

    def _execute(self, handle):
        with self._busy:
            return self._run(handle)

    def _run(self, handle):
        goal = handle.request
        result = self.Action.Result()
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", goal.aircraft_id or "aircraft")
        out = Path(self.cfg.out_root).resolve() / f"{name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
        out.parent.mkdir(parents=True, exist_ok=True)
        result.output_dir = str(out)
        with self._lock:
            self._state = {"stage": "starting"}
        log = out.parent / f"{out.name}.log"
        self.get_logger().info(f"inspecting {goal.aircraft_id or 'aircraft'} "
                               f"({goal.bag or 'live ' + ','.join(goal.drones)}) into {out}")
        with open(log, "w") as f:
            proc = self._proc = subprocess.Popen(self._command(goal, out), stdout=f, stderr=subprocess.STDOUT,
                                                 env=dict(os.environ))
        canceled = False
        while proc.poll() is None:
            if handle.is_cancel_requested and not canceled:
                canceled = True
                proc.send_signal(signal.SIGINT)
            fb = self.Action.Feedback()
            with self._lock:
                st = dict(self._state)
            fb.stage = "running" if st.get("received") else "starting"
            fb.images_received = st.get("received", 0)
            fb.images_registered = st.get("registered", 0)
            fb.dense_points = st.get("points", 0)
            fb.findings = st.get("findings", 0)
            fb.status = st.get("status", "")
            handle.publish_feedback(fb)
            time.sleep(1.0)
        code = proc.returncode
        tail = log.read_text(errors="replace")[-1500:] if log.exists() else ""
        if canceled:
            result.success, result.message = False, "canceled: the graph was stopped"
            handle.canceled()
            return result
        try:
            graph = json.loads((out / "graph_result.json").read_text())
            report = json.loads((out / "report" / "report.json").read_text())
        except (OSError, ValueError):
            result.success = False
            result.message = f"the graph ended with exit code {code} and no report (log {log}): {tail}"
            handle.abort()
            return result
        result.report_path = str(out / "report" / "report.json")
        result.images, result.registered = int(graph.get("images", 0)), int(graph.get("registered", 0))
        result.findings = [_finding_msg(f) for f in report.get("findings", [])]
        errors = "; ".join(f"{e.get('stage')}: {e.get('message')}" for e in report.get("errors", []))
        result.success = code == 0
        result.message = "" if code == 0 else f"exit code {code}{': ' + errors if errors else ''} (log {log})"
        (handle.succeed if code == 0 else handle.abort)()
        return result


    def destroy_node(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:   # a run in progress stops with the server
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
        super().destroy_node()


def _finding_msg(f: dict):
    from wing_inspection.core.parts import Part
    from wing_inspection_msgs.msg import DamageFinding

    m = DamageFinding()
    m.part = int(Part.from_label(f["part"]))
    m.kind = f["kind"]
    m.center.x, m.center.y, m.center.z = (float(v) for v in f["center_m"])
    m.area_mm2, m.depth_mm, m.extent_mm = float(f["area_mm2"]), float(f["depth_mm"]), float(f["extent_mm"])
    m.confidence = float(f["confidence"])
    return m


def main(args: list[str] | None = None) -> int:
    """``inspection_server --ros-args -p out_root:=/data/inspections``"""
    return run_node(InspectionServer, args, multi_threaded=True)


if __name__ == "__main__":
    raise SystemExit(main())
