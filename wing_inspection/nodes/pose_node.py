"""pose_node (module 3): ``features``, ``matches``, ``camera_info`` of every drone -> one model.

Subscribes ``<ns>/features``, ``<ns>/matches`` and ``<ns>/camera_info`` for each namespace in
``cameras`` (e.g. ``drone1/camera``), reconstructs once ``min_images`` have arrived and extends the
model every ``update_every`` new images (online mode) on a worker thread. Publishes ``poses``
(PoseArray, the model frame), ``<ns>/path`` (nav_msgs/Path per drone), ``sparse_points``
(PointCloud2 x y z rgb, transient local) and ``poses/status`` (what it is doing or waiting for);
writes the COLMAP model to ``output_dir``. With ``pose_priors_file`` (RTK-GNSS centres) everything is in
metres in the priors' frame, else in the first model's frame, up to scale. Bad input is reported on the status
topic, never fatal.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rclpy.node import Node

from wing_inspection.core.poses import (
    PoseConfig,
    PoseError,
    SparseModel,
    extend,
    in_frame_of,
    read_pose_priors,
    reconstruct,
    to_metric,
)
from wing_inspection.errors import WingInspectionError
from wing_inspection.io.convert import (
    MessageConversionError,
    cam_from_world_to_pose,
    camera_info_to_model,
    numpy_to_pointcloud2,
    points_to_fields,
    transform_stamped,
)
from wing_inspection.io.feature_msgs import msg_to_features, msg_to_matches
from wing_inspection.io.kit import RclpyKit, header_dict
from wing_inspection.nodes.common import Diagnostics, declare_config, publish_status, reliable_qos, run_node
from wing_inspection.nodes.inputs import CameraInfoInputConfig, publisher, subscribe_camera_info, subscription


@dataclass(frozen=True)
class PoseNodeConfig:
    """Parameters of pose_node besides :class:`PoseConfig`."""

    cameras: tuple[str, ...] = field(default=("drone1/camera", "drone2/camera"), metadata={
        "help": "namespaces whose features, matches and camera_info feed the one model"})
    min_images: int = field(default=6, metadata={"help": "images before the first reconstruction"})
    update_every: int = field(default=4, metadata={"help": "new images between model updates"})
    max_images: int = field(default=5000, metadata={
        "help": "images one model takes (a bound on the memory of a long stream); the features of more are refused "
                "and counted as dropped on /diagnostics"})
    settle_s: float = field(default=5.0, metadata={
        "help": "also update when new features/matches have come and nothing else for this long, and for 2.5 "
                "times the stream's median gap between new images (the end of a stream, a pause; s)"})
    output_dir: str = field(default="", metadata={"help": "write the COLMAP model and poses.json here"})
    frame_id: str = field(default="world", metadata={"help": "frame of poses, paths and points"})
    pose_priors_file: str = field(default="", metadata={
        "help": "camera centres in metres (JSON {image_id: [x, y, z]} or CSV image_id,x,y,z; image ids as "
                "<ns>/<index>): once 3 registered images have one, everything is published in their frame, in metres"})


class PoseNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("pose_node", **node_kwargs)
        self.node_cfg = declare_config(self, PoseNodeConfig)
        self.info_cfg = declare_config(self, CameraInfoInputConfig)
        self.cfg = declare_config(self, PoseConfig)
        # a bad priors file is a bad parameter: one line and exit code 2 (run_node), before anything is set up
        self.priors = read_pose_priors(self.node_cfg.pose_priors_file) if self.node_cfg.pose_priors_file else None
        self.kit = RclpyKit()
        k = self.kit
        self.features: dict = {}
        self.stamps: dict[str, int] = {}
        self.matches: dict = {}
        self.cameras: dict = {}
        self._batch_retry = 0       # image count of the last batch re-solve
        self.dropped = 0            # images refused beyond max_images
        self._bad_pairs: set = set()  # matches whose indices do not fit their features (left out, said once)
        self._scratch: Path | None = None   # COLMAP's work folder without output_dir (removed at shutdown)
        self.model: SparseModel | None = None      # the solver's model, in its own (moving) gauge
        self.published: SparseModel | None = None  # the same in the frame of the first model (what goes out)
        self._pending = 0          # new images since the last update
        self._pending_matches = 0  # new matches since the last update
        self._last_msg = time.monotonic()
        self._arrivals: collections.deque = collections.deque(maxlen=9)   # when the latest new images came
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.pub_poses = publisher(self, k.cls("geometry_msgs/msg/PoseArray"), "poses", reliable_qos(5, True))
        self.pub_points = publisher(self, k.cls("sensor_msgs/msg/PointCloud2"), "sparse_points", reliable_qos(1, True))
        self.pub_status = publisher(self, k.cls("std_msgs/msg/String"), "poses/status", reliable_qos(20, True))
        self.pub_paths = {}
        for ns in self.node_cfg.cameras:
            ns = ns.strip("/")
            subscription(self, k.cls("wing_inspection_msgs/msg/Features"), f"{ns}/features", self._on_features,
                                     reliable_qos(200))
            subscription(self, k.cls("wing_inspection_msgs/msg/Matches"), f"{ns}/matches", self._on_matches,
                                     reliable_qos(500))
            subscribe_camera_info(self, k, f"{ns}/camera_info", lambda msg, ns=ns: self._on_camera_info(ns, msg),
                                  self.info_cfg.latched_camera_info)
            self.pub_paths[ns] = publisher(self, k.cls("nav_msgs/msg/Path"), f"{ns}/path", reliable_qos(5, True))
        # tf2's /tf: each camera's latest registered image as <drone>/camera_optical_frame (REP-103 optical: z
        # forward, x right, y down, as COLMAP's cameras) in frame_id, stamped with that image's stamp
        self.pub_tf = publisher(self, k.cls("tf2_msgs/msg/TFMessage"), "/tf", reliable_qos(100))
        self.diagnostics = Diagnostics(self, "poses", self._health)
        self._worker = threading.Thread(target=self._work, name="poses", daemon=True)
        self._worker.start()
        self._status(f"waiting for {self.node_cfg.min_images} images from {', '.join(self.node_cfg.cameras)}")

    def _health(self) -> tuple[int, str, dict]:
        with self._lock:
            n, pairs = len(self.features), len(self.matches)
        reg = len(self.model.registered) if self.model is not None else 0
        return (1 if self.dropped else 0), f"{reg}/{n} images registered", \
            {"received": n, "registered": reg, "pairs": pairs, "dropped": self.dropped}

    # -- callbacks -----------------------------------------------------------------------------
    def _status(self, text: str, **fields) -> None:
        publish_status(self, self.pub_status, self.kit, text, **fields)

    def _on_camera_info(self, ns: str, msg) -> None:
        try:
            cam = camera_info_to_model(msg, ns)
        except MessageConversionError as err:
            self._status(f"bad camera_info on {ns}: {err}")
            return
        with self._lock:
            if ns not in self.cameras:  # images of this camera that waited can join now
                self._pending_matches += 1
                self._last_msg = time.monotonic()
            self.cameras[ns] = cam

    def _on_features(self, msg) -> None:
        try:
            image_id, stamp, feats = msg_to_features(msg)
        except MessageConversionError as err:
            self._status(f"bad features message: {err}")
            return
        with self._lock:
            if image_id not in self.features:
                if len(self.features) >= self.node_cfg.max_images:
                    self.dropped += 1
                    if self.dropped == 1 or self.dropped % 100 == 0:
                        self.get_logger().warning(f"max_images {self.node_cfg.max_images} reached: features of "
                                                  f"{image_id} refused ({self.dropped} so far)")
                    return
                self._pending += 1
                self._arrivals.append(time.monotonic())
            self.features[image_id] = feats
            self.stamps[image_id] = stamp
            self._last_msg = time.monotonic()
        self._wake.set()

    def _on_matches(self, msg) -> None:
        try:
            a, b, m = msg_to_matches(msg)
        except MessageConversionError as err:
            self._status(f"bad matches message: {err}")
            return
        with self._lock:
            # a full model takes no matches of images it refused (matches may come before their features)
            if len(self.features) >= self.node_cfg.max_images and not (a in self.features and b in self.features):
                return
            self.matches[(a, b)] = m
            self._pending_matches += 1
            self._last_msg = time.monotonic()

    # -- worker --------------------------------------------------------------------------------
    def _camera_of(self, image_id: str):
        for ns, cam in self.cameras.items():
            if image_id.startswith(ns + "/"):
                return cam
        return None

    def _work(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.2)
            self._wake.clear()
            with self._lock:
                n = len(self.features)
                news = self._pending + self._pending_matches
                quiet = time.monotonic() - self._last_msg
                # a stream slower than settle_s per image is not a paused one: quiet means 2.5 of its usual gaps
                gaps = np.diff(np.asarray(self._arrivals))
                settled = news > 0 and quiet >= max(self.node_cfg.settle_s,
                                                    2.5 * float(np.median(gaps)) if len(gaps) >= 3 else 0.0)
                # the first model as soon as min_images are in, then every update_every new images, and
                # whatever came since once the stream has been quiet for settle_s; an image's matches follow
                # its features at once, so a burst is let finish first (0.3 s)
                due = news > 0 and quiet >= 0.3 and n >= self.node_cfg.min_images and (
                    self.model is None or self._pending >= self.node_cfg.update_every or settled)
                if not due:
                    continue
                cams = {i: self._camera_of(i) for i in self.features}
                ready = {i for i, c in cams.items() if c is not None}
                feats = {i: self.features[i] for i in ready}
                matches = {}
                for pair, m in self.matches.items():
                    if not set(pair) <= ready:
                        continue
                    if len(m) and (m.indices.min() < 0 or m.indices[:, 0].max() >= len(feats[pair[0]])
                                   or m.indices[:, 1].max() >= len(feats[pair[1]])):
                        if pair not in self._bad_pairs:   # one such message must not stop every later update
                            self._bad_pairs.add(pair)
                            self.get_logger().error(f"matches {pair[0]} - {pair[1]} index keypoints those images do "
                                                    "not have: left out")
                            self.diagnostics.error(f"matches {pair[0]} - {pair[1]}: indices out of range")
                        continue
                    matches[pair] = m
                self._pending = self._pending_matches = 0
            if len(ready) < len(cams):
                waiting = sorted({i.rsplit("/", 1)[0] for i in set(cams) - ready})
                self._status(f"no camera_info yet for {', '.join(waiting)}: those images wait")
            if len(feats) < self.node_cfg.min_images:
                continue  # a camera_info arriving later counts as news and wakes this up again
            try:
                self._update(feats, matches, {i: cams[i] for i in feats}, settled)
            except WingInspectionError as err:
                self._status(f"no model yet: {err}")
            except Exception as err:  # a failing solver must not take the node down
                self._status(f"reconstruction failed ({type(err).__name__}: {err}); keeping the last model")

    def _update(self, feats, matches, cams, settled: bool = False) -> None:
        if not self.node_cfg.output_dir and self._scratch is None:   # a folder of its own, not a shared /tmp path
            import tempfile

            self._scratch = Path(tempfile.mkdtemp(prefix="wing_inspection_pose_node_"))
        work = Path(self.node_cfg.output_dir or self._scratch) / "colmap"
        if self.model is None:
            model = reconstruct(feats, matches, cams, work / "batch", self.cfg)
        else:
            model = extend(self.model, feats, matches, cams, work / "online", self.cfg)
            # an image the online extension left out stays out of every later extension; once the stream has
            # paused, a batch solve over everything that came gets another start (kept when it registers more)
            if settled and len(model.registered) < len(feats) and len(feats) != self._batch_retry:
                self._batch_retry = len(feats)
                try:
                    batch = reconstruct(feats, matches, cams, work / "batch_retry", self.cfg)
                except WingInspectionError as err:
                    self._status(f"batch re-solve after the pause: {err}")
                    batch = None
                if batch is not None and len(batch.registered) > len(model.registered):
                    self._status(f"batch re-solve after the pause registered {len(batch.registered)}/{len(feats)} "
                                 f"images (online {len(model.registered)})")
                    model = batch
        self.model = model
        out, sim = self._metric_frame(model) if self.priors else (None, None)
        if out is None:
            out, sim = in_frame_of(model, self.published)  # in the frame already published
        self.published = out
        self._publish(out)
        if self.node_cfg.output_dir:
            from wing_inspection.core.sparse_pipeline import write_model

            write_model(out, Path(self.node_cfg.output_dir), frame=sim)
        self._status(f"registered {len(model.registered)}/{len(feats)} images, {len(model.points)} points, "
                     f"mean reprojection error {model.mean_reproj_error_px:.3f} px", registered=len(model.registered),
                     images=len(feats), points=int(len(model.points)))

    def _metric_frame(self, model: SparseModel):
        """``model`` in the pose priors' frame (metres, stable by construction); (None, None) until 3 registered
        images have priors."""
        try:
            return to_metric(model, self.priors)
        except PoseError as err:
            self._status(f"metric frame not yet: {err}")
            return None, None

    def _publish(self, model: SparseModel) -> None:
        frame = self.node_cfg.frame_id
        ids = sorted(model.cam_from_world, key=lambda i: self.stamps.get(i, 0))
        last = max((self.stamps.get(i, 0) for i in ids), default=0)

        pose = cam_from_world_to_pose

        self.pub_poses.publish(self.kit.new("geometry_msgs/msg/PoseArray", {
            "header": header_dict(last, frame), "poses": [pose(model.cam_from_world[i]) for i in ids]}))
        transforms = []
        for ns, pub in self.pub_paths.items():
            mine = [i for i in ids if i.startswith(ns + "/")]
            pub.publish(self.kit.new("nav_msgs/msg/Path", {
                "header": header_dict(last, frame),
                "poses": [{"header": header_dict(self.stamps.get(i, 0), frame), "pose": pose(model.cam_from_world[i])}
                          for i in mine]}))
            if mine:   # the camera's latest registered image, for /tf
                T = np.linalg.inv(model.cam_from_world[mine[-1]])
                transforms.append(transform_stamped(frame, optical_frame(ns), T, self.stamps.get(mine[-1], 0)))
        if transforms:
            self.pub_tf.publish(self.kit.new("tf2_msgs/msg/TFMessage", {"transforms": transforms}))
        pts = points_to_fields(model.points, rgb=model.colors)
        self.pub_points.publish(numpy_to_pointcloud2(pts, self.kit, stamp_ns=last, frame_id=frame))

    def destroy_node(self) -> None:
        self._stop.set()
        self._worker.join(timeout=30)
        if self._scratch is not None:
            import shutil

            shutil.rmtree(self._scratch, ignore_errors=True)
        super().destroy_node()


def optical_frame(ns: str) -> str:
    """The optical frame of a camera namespace: ``drone1/camera`` -> ``drone1/camera_optical_frame``."""
    return f"{ns.strip('/')}_optical_frame"


def main(args: list[str] | None = None) -> int:
    """``pose_node --ros-args -p cameras:="['drone1/camera','drone2/camera']" -p output_dir:=run/poses``"""
    return run_node(PoseNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
