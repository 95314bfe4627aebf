"""inspection_node (module 6): ``dense_points`` -> ``mesh`` (Marker), ``inspection/report`` and a report folder.

Keeps the latest dense cloud; when it has changed and nothing new came for ``settle_s`` (or on a message
on ``inspection/request``, or at shutdown) a worker thread meshes it, compares it with the reference and
writes ``output_dir/report.html`` + ``report.json``. Publishes ``mesh`` (visualization_msgs/Marker
TRIANGLE_LIST coloured by deviation, or by image colour without a reference; decimated to
``marker_faces``), ``inspection/report`` (wing_inspection_msgs/InspectionReport) and ``inspection/status``.
A stage that fails (empty cloud, reference that does not overlap) is an error in the report, never a crash.
With ``upstream_dirs`` each report also holds the calibration, feature, pose and segmentation nodes' results and
figures (see core/upstream.py). A request about a cloud already reported republishes that report.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rclpy.node import Node

from wing_inspection.core.detectability import DetectabilityConfig
from wing_inspection.core.deviation import DeviationConfig
from wing_inspection.core.inspection import InspectionConfig, inspect_cloud, load_reference
from wing_inspection.core.mesh import LabelledMesh
from wing_inspection.core.parts import Part
from wing_inspection.core.render_views import deviation_colors
from wing_inspection.core.report import SCHEMA_VERSION, Report
from wing_inspection.core.surface import MeshConfig
from wing_inspection.core.upstream import add_upstream
from wing_inspection.errors import WingInspectionError
from wing_inspection.io.convert import MessageConversionError, pointcloud2_to_cloud, transform_stamped
from wing_inspection.io.kit import RclpyKit, header_dict, stamp_to_ns
from wing_inspection.nodes.common import count_error, declare_config, publish_status, reliable_qos, run_node
from wing_inspection.nodes.inputs import publisher, subscription


@dataclass(frozen=True)
class InspectionNodeConfig:
    """Parameters of inspection_node besides the inspection, mesh and deviation configs."""

    output_dir: str = field(default="inspection", metadata={"help": "report folder (report.html, report.json, mesh/)"})
    settle_s: float = field(default=5.0, metadata={"help": "inspect once the cloud has not changed for this long"})
    marker_faces: int = field(default=40000, metadata={"help": "triangles of the published mesh marker"})
    report_at_shutdown: bool = field(default=True, metadata={"help": "inspect the latest cloud when stopped"})
    frame_id: str = field(default="aircraft", metadata={"help": "frame of the marker and the report"})
    upstream_dirs: tuple[str, ...] = field(default=(), metadata={
        "help": "output folders of the upstream nodes (calibration_node's, feature_node's, pose_node's, "
                "segmentation_node's): their results and figures (Fig. 10, the live feature counts, Fig. 14, 15) go "
                "into each report (core/upstream.py)"})


class InspectionNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("inspection_node", **node_kwargs)
        self.node_cfg = declare_config(self, InspectionNodeConfig)
        self.cfg = declare_config(self, InspectionConfig)
        self.mesh_cfg = declare_config(self, MeshConfig)
        self.dev_cfg = declare_config(self, DeviationConfig)
        self.det_cfg = declare_config(self, DetectabilityConfig)
        self.kit = RclpyKit()
        k = self.kit
        self.reference = None
        self.reference_error = ""
        if self.cfg.reference_path:
            try:
                self.reference = load_reference(self.cfg.reference_path)
            except WingInspectionError as err:  # reported in every report, the node keeps running
                self.reference_error = str(err)
                self.get_logger().error(self.reference_error)
        self.cloud = None
        self.cloud_stamp = 0
        self.cloud_time = 0.0
        self.reported_stamp = -1
        self.reports = 0
        self._last = None   # (marker, report message, status text) of the last report
        self._request = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.pub_mesh = publisher(self, k.cls("visualization_msgs/msg/Marker"), "mesh", reliable_qos(1, True))
        self.pub_report = publisher(self, k.cls("wing_inspection_msgs/msg/InspectionReport"),
                                    "inspection/report", reliable_qos(5, True))
        self.pub_status = publisher(self, k.cls("std_msgs/msg/String"), "inspection/status", reliable_qos(20, True))
        subscription(self, k.cls("sensor_msgs/msg/PointCloud2"), "dense_points", self._on_cloud,
                     reliable_qos(1, True))
        subscription(self, k.cls("std_msgs/msg/Empty"), "inspection/request", lambda m: self._request.set(),
                     reliable_qos(5))
        # what every node says about its inputs (received, processed, spooled, dropped, errors): the report's
        # "inputs" section, so an image lost anywhere upstream is counted in the report
        self.inputs: dict[str, dict] = {}
        subscription(self, k.cls("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics", self._on_diagnostics,
                     reliable_qos(50))
        self.pub_findings = publisher(self, k.cls("visualization_msgs/msg/MarkerArray"), "inspection/findings",
                                      reliable_qos(1, True))
        # tf2's /tf_static: frame_id (the reference, metres) -> the cloud's frame, once the alignment is known and
        # rigid (a metric model, e.g. with pose priors); TF has no scale, so a model in arbitrary units gets none
        self.pub_tf_static = publisher(self, k.cls("tf2_msgs/msg/TFMessage"), "/tf_static", reliable_qos(1, True))
        self.cloud_frame = ""
        self._worker = threading.Thread(target=self._work, name="inspection", daemon=True)
        self._worker.start()
        self._status(f"waiting for dense_points; reference "
                     f"{self.cfg.reference_path or 'none'}{' (' + self.reference_error + ')' if self.reference_error else ''}")

    def _status(self, text: str, **fields) -> None:
        publish_status(self, self.pub_status, self.kit, text, **fields)

    def _on_diagnostics(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith(self.get_fully_qualified_name() + ":"):
                continue
            entry = {kv.key: kv.value for kv in st.values}
            entry.update(level=int.from_bytes(bytes(st.level), "little") if isinstance(st.level, bytes)
                         else int(st.level), message=st.message)
            with self._lock:
                self.inputs[st.name] = entry

    def _on_cloud(self, msg) -> None:
        try:
            cloud = pointcloud2_to_cloud(msg)
        except MessageConversionError as err:
            self.get_logger().warning(f"skipping dense_points: {err}")
            return
        with self._lock:
            self.cloud, self.cloud_stamp, self.cloud_time = cloud, stamp_to_ns(msg.header.stamp), time.monotonic()
            self.cloud_frame = msg.header.frame_id
            self._version = getattr(self, "_version", 0) + 1

    def _work(self) -> None:
        done_version = 0
        while not self._stop.is_set():
            asked = self._request.wait(0.3)
            with self._lock:
                version = getattr(self, "_version", 0)
                settled = self.cloud is not None and time.monotonic() - self.cloud_time > self.node_cfg.settle_s
            if (asked or (settled and version != done_version)) and self.cloud is not None:
                self._request.clear()
                if version == done_version and self._last is not None:
                    self._republish()   # asked again about the cloud it has just reported on
                    continue
                done_version = version
                try:
                    self.inspect()
                except Exception as err:  # the worker must never die silently: the next cloud gets its report
                    count_error(self, f"report failed: {type(err).__name__}: {err}")

    def _republish(self) -> None:
        """The last report again (its cloud has not changed since): a request costs no new inspection."""
        marker, msg, text = self._last
        if marker is not None:
            self.pub_mesh.publish(marker)
        self.pub_report.publish(msg)
        self._status(f"{text} (cloud unchanged: republished)")

    def inspect(self) -> None:
        """Mesh + deviation + report of the latest cloud; publishes marker and report."""
        with self._lock:
            cloud, stamp = self.cloud, self.cloud_stamp
        if cloud is None:
            return
        out = Path(self.node_cfg.output_dir)
        report = Report(self.cfg.aircraft_id)
        add_upstream(report, self.node_cfg.upstream_dirs)
        report.add_section("dense", {"points": len(cloud), "stamp_ns": stamp})
        with self._lock:
            if self.inputs:
                report.add_section("inputs", {k: dict(v) for k, v in sorted(self.inputs.items())})
        if self.reference_error:
            report.add_error("reference", self.reference_error)
        t0 = time.perf_counter()
        try:
            res = inspect_cloud(cloud, out, report, self.reference, self.cfg, self.mesh_cfg, self.dev_cfg,
                                self.det_cfg)
        except Exception as err:  # a failing stage must not take the node down; the report says what happened
            report.add_error("inspection", f"{type(err).__name__}: {err}")
            res = {"mesh": None, "deviation": None, "findings": []}
        try:
            paths = report.write(out)
        except OSError as err:   # a full disk or a folder gone: this report is lost, the node goes on
            count_error(self, f"cannot write the report into {out}: {err}")
            paths = {"html": out / "report.html"}
        self.reported_stamp = stamp
        self.reports += 1
        mesh = res["deviation"].mesh if res["deviation"] is not None else res["mesh"]
        marker = None
        if mesh is not None:
            cols = deviation_colors(res["deviation"].deviation_m * 1000, self.cfg.heatmap_limit_mm) \
                if res["deviation"] is not None else mesh.vertex_colors
            marker = self._marker(mesh, cols, stamp)
            self.pub_mesh.publish(marker)
        msg = self.kit.new("wing_inspection_msgs/msg/InspectionReport", {
            "header": header_dict(stamp, self.node_cfg.frame_id), "schema_version": SCHEMA_VERSION,
            "aircraft_id": self.cfg.aircraft_id, "report_dir": str(out.resolve()),
            "findings": [{"part": int(Part.from_label(f["part"])), "kind": f["kind"],
                          "center": {"x": f["center_m"][0], "y": f["center_m"][1], "z": f["center_m"][2]},
                          "area_mm2": f["area_mm2"], "depth_mm": f["depth_mm"], "extent_mm": f["extent_mm"],
                          "confidence": f["confidence"]} for f in res["findings"]]})
        self.pub_report.publish(msg)
        self.pub_findings.publish(findings_markers(res["findings"], stamp, self.node_cfg.frame_id, self.kit))
        if res["deviation"] is not None:
            self._publish_alignment(res["deviation"].alignment, stamp)
        errs = "; ".join(f"{e['stage']}: {e['message']}" for e in report.errors)
        text = (f"report {self.reports}: {len(res['findings'])} findings from {len(cloud)} points in "
                f"{time.perf_counter() - t0:.1f} s -> {paths['html']}{' | errors: ' + errs if errs else ''}")
        self._last = (marker, msg, text)
        self._status(text)

    def _publish_alignment(self, alignment, stamp: int) -> None:
        """``frame_id -> cloud frame`` on /tf_static when the alignment's scale is 1 within 1 %."""
        child = self.cloud_frame or "world"
        if child == self.node_cfg.frame_id or abs(alignment.scale - 1.0) > 0.01:
            if not getattr(self, "_said_scale", False):
                self._said_scale = True
                self.get_logger().info(f"no /tf_static {self.node_cfg.frame_id} -> {child}: the model's scale is "
                                       f"{alignment.scale:.4g} reference metres per unit (TF cannot carry a scale; "
                                       "pose priors make the model metric)")
            return
        T = np.asarray(alignment.transform, float).copy()
        T[:3, :3] /= alignment.scale
        self.pub_tf_static.publish(self.kit.new("tf2_msgs/msg/TFMessage", {
            "transforms": [transform_stamped(self.node_cfg.frame_id, child, T, stamp)]}))

    def _marker(self, mesh: LabelledMesh, colors, stamp: int):
        from geometry_msgs.msg import Point
        from std_msgs.msg import ColorRGBA

        m = mesh
        if len(m.faces) > self.node_cfg.marker_faces:
            import open3d as o3d

            o = m.to_open3d()
            if colors is not None:
                o.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, float) / 255.0)
            o = o.simplify_quadric_decimation(self.node_cfg.marker_faces)
            V, F = np.asarray(o.vertices), np.asarray(o.triangles)
            C = (np.asarray(o.vertex_colors) * 255) if o.has_vertex_colors() else None
        else:
            V, F, C = m.vertices, m.faces, (None if colors is None else np.asarray(colors, float))
        marker = self.kit.new("visualization_msgs/msg/Marker", {
            "header": header_dict(stamp, self.node_cfg.frame_id), "ns": "inspection", "id": 0, "type": 11,
            "action": 0, "scale": {"x": 1.0, "y": 1.0, "z": 1.0}, "color": {"r": 0.8, "g": 0.8, "b": 0.8, "a": 1.0},
            "pose": {"orientation": {"w": 1.0}}})
        tri = V[F.reshape(-1)]
        marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in tri]
        if C is not None:
            cc = np.clip(C[F.reshape(-1)] / 255.0, 0, 1)
            marker.colors = [ColorRGBA(r=float(r), g=float(g), b=float(b), a=1.0) for r, g, b in cc]
        return marker

    def destroy_node(self) -> None:
        self._stop.set()
        self._worker.join(timeout=120)
        if self.node_cfg.report_at_shutdown and self.cloud is not None and self.reported_stamp != self.cloud_stamp:
            self.inspect()
        super().destroy_node()


KIND_COLOURS = {"dent": (0.9, 0.2, 0.1), "bump": (0.1, 0.4, 0.95)}


def findings_markers(findings: list[dict], stamp: int, frame_id: str, kit) -> object:
    """visualization_msgs/MarkerArray of the findings for RViz and Foxglove: per finding a flat cylinder at its
    centre as wide as its extent (namespace ``findings``, id = its index in report.json) and a text label
    (``labels``: id, kind, part, depth in mm); a DELETEALL first, so a shorter list leaves no stale markers."""
    markers = [{"header": header_dict(stamp, frame_id), "ns": "findings", "id": 0, "action": 3}]
    for i, f in enumerate(findings):
        c = f["center_m"]
        d = max(float(f.get("extent_mm", 10.0)) / 1000.0, 0.005)
        r, g, b = KIND_COLOURS.get(f["kind"], (0.9, 0.8, 0.1))
        base = {"header": header_dict(stamp, frame_id), "id": i, "action": 0,
                "pose": {"position": {"x": c[0], "y": c[1], "z": c[2]}, "orientation": {"w": 1.0}}}
        markers.append({**base, "ns": "findings", "type": 3, "scale": {"x": d, "y": d, "z": max(d / 8, 0.002)},
                        "color": {"r": r, "g": g, "b": b, "a": 0.8}})
        markers.append({**base, "ns": "labels", "type": 9, "scale": {"z": max(d / 2, 0.01)},
                        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                        "text": f"#{i} {f['kind']} {f['part']} {float(f['depth_mm']):+.1f} mm"})
    return kit.new("visualization_msgs/msg/MarkerArray", {"markers": markers})


def main(args: list[str] | None = None) -> int:
    """``inspection_node --ros-args -p reference_path:=reference.ply -p output_dir:=run/report``"""
    return run_node(InspectionNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
