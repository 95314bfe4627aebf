"""dense_node (module 5): posed keyframes with their part masks -> ``dense_points`` (PointCloud2), incrementally.

Per drone namespace in ``cameras`` it subscribes ``<ns>/image_raw``, ``<ns>/parts/mask`` (when
``use_masks``), ``<ns>/camera_info`` and the pose node's ``<ns>/path`` (one PoseStamped per registered
image, stamped like the image); plus ``sparse_points`` for the depth ranges. An image becomes a keyframe
once its pose, mask and camera are known and its viewing direction differs from every keyframe's by
``keyframe_angle_deg`` (or its centre by ``keyframe_distance`` of the scene size). A worker thread
computes depth maps as keyframes come and fuses those whose sources are done; after ``settle_s``
without news the rest are fused too. Every update republishes the whole cloud on ``dense_points``
(x y z rgb normal part views confidence; transient local) and writes ``output_dir/dense_points.ply``.
Bad messages are logged and skipped.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rclpy.node import Node

from wing_inspection.core.cloud import write_cloud_ply
from wing_inspection.core.dense import DenseConfig, DenseError, DenseReconstructor, PhotometricConfig, prepare_view
from wing_inspection.core.keyframes import scene_size, select_keyframes
from wing_inspection.core.upstream import written_whole
from wing_inspection.io.convert import (
    MessageConversionError,
    camera_info_to_model,
    cloud_to_pointcloud2,
    image_msg_to_rgb8,
    image_to_numpy,
    pointcloud2_to_numpy,
    pose_to_cam_from_world,
)
from wing_inspection.io.kit import RclpyKit, stamp_to_ns
from wing_inspection.nodes.common import Diagnostics, declare_config, publish_status, reliable_qos, run_node
from wing_inspection.nodes.inputs import (
    CameraInfoInputConfig,
    CameraInputConfig,
    publisher,
    subscribe_camera_info,
    subscribe_images,
    subscription,
)


@dataclass(frozen=True)
class DenseNodeConfig:
    """Parameters of dense_node besides :class:`DenseConfig`."""

    cameras: tuple[str, ...] = field(default=("drone1/camera", "drone2/camera"), metadata={
        "help": "namespaces whose image_raw, parts/mask, camera_info and path feed the cloud"})
    keyframe_angle_deg: float = field(default=4.0, metadata={
        "help": "a new keyframe's viewing direction differs from every keyframe's by at least this"})
    keyframe_distance: float = field(default=0.05, metadata={
        "help": "... or its centre lies this share of the scene size away from every keyframe"})
    max_keyframes: int = field(default=120, metadata={"help": "keyframes kept (bounded memory)"})
    buffer_images: int = field(default=150, metadata={
        "help": "images waiting for their pose (beyond: the oldest dropped, counted on /diagnostics)"})
    settle_s: float = field(default=3.0, metadata={"help": "fuse everything after this long without news"})
    repose_distance: float = field(default=0.001, metadata={
        "help": "a keyframe whose refined pose moved this share of the scene size (after the change of frame) "
                "is fused again"})
    repose_angle_deg: float = field(default=0.1, metadata={"help": "... or whose rotation changed this much"})
    repose_recompute_factor: float = field(default=3.0, metadata={
        "help": "recompute a depth map once its view or a source drifted this many times the repose tolerances "
                "since it was computed"})
    output_dir: str = field(default="", metadata={"help": "write dense_points.ply here"})
    frame_id: str = field(default="world", metadata={"help": "frame of the cloud (the pose node's frame)"})


class DenseNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("dense_node", **node_kwargs)
        self.node_cfg = declare_config(self, DenseNodeConfig)
        self.info_cfg = declare_config(self, CameraInfoInputConfig)
        self.cfg = declare_config(self, DenseConfig)
        self.photometric_cfg = declare_config(self, PhotometricConfig)
        self.input_cfg = declare_config(self, CameraInputConfig)
        self.kit = RclpyKit()
        k = self.kit
        self.rec = DenseReconstructor(self.cfg, log=lambda m: self.get_logger().info(m), photometric=self.photometric_cfg)
        self.images: collections.OrderedDict = collections.OrderedDict()   # (ns, stamp) -> rgb
        self.masks: collections.OrderedDict = collections.OrderedDict()
        self.poses: dict = {}                                              # (ns, stamp) -> 4x4
        self.cams: dict = {}
        self.keys: list = []                                               # keyframes, in rec order
        self._pose_news = 0          # Path messages since the keyframes last followed the poses
        self.points: np.ndarray | None = None
        self.published = 0
        self._lock = threading.Lock()
        self._news = time.monotonic()
        self._dirty = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.pub = publisher(self, k.cls("sensor_msgs/msg/PointCloud2"), "dense_points", reliable_qos(1, True))
        self.pub_status = publisher(self, k.cls("std_msgs/msg/String"), "dense/status", reliable_qos(20, True))
        image_cls = k.cls("sensor_msgs/msg/Image")
        for ns in self.node_cfg.cameras:
            ns = ns.strip("/")
            subscribe_images(self, k, f"{ns}/image_raw", lambda m, ns=ns: self._on_image(ns, m), self.input_cfg)
            if self.cfg.use_masks:
                subscription(self, image_cls, f"{ns}/parts/mask", lambda m, ns=ns: self._on_mask(ns, m),
                             reliable_qos(50))
            subscribe_camera_info(self, k, f"{ns}/camera_info", lambda m, ns=ns: self._on_camera_info(ns, m),
                                  self.info_cfg.latched_camera_info)
            subscription(self, k.cls("nav_msgs/msg/Path"), f"{ns}/path", lambda m, ns=ns: self._on_path(ns, m),
                         reliable_qos(5, True))
        subscription(self, k.cls("sensor_msgs/msg/PointCloud2"), "sparse_points", self._on_sparse,
                     reliable_qos(1, True))
        self.received = 0
        self.evicted = 0
        self.diagnostics = Diagnostics(self, "dense", self._health)
        self._worker = threading.Thread(target=self._work, name="dense", daemon=True)
        self._worker.start()
        self._status(f"waiting for posed images from {', '.join(self.node_cfg.cameras)} "
                     f"({'inside part masks' if self.cfg.use_masks else 'whole images'}) on {self.rec.device}")

    # -- callbacks (cheap: store and wake the worker) -------------------------------------------
    def _status(self, text: str, **fields) -> None:
        publish_status(self, self.pub_status, self.kit, text, **fields)

    def _touch(self) -> None:
        self._news = time.monotonic()
        self._dirty = True
        self._wake.set()

    def _store(self, buf: collections.OrderedDict, key, value) -> None:
        buf[key] = value
        while len(buf) > self.node_cfg.buffer_images:
            buf.popitem(last=False)
            if buf is self.images:
                self.evicted += 1   # gone before it was used: counted as dropped on /diagnostics

    def _health(self) -> tuple[int, str, dict]:
        with self._lock:
            waiting, keys = len(self.images), len(self.keys)
        return (1 if self.evicted else 0), f"{keys} keyframes, {waiting} images waiting for a pose", \
            {"received": self.received, "keyframes": keys, "waiting": waiting, "dropped": self.evicted}

    def _on_image(self, ns: str, msg) -> None:
        self.received += 1
        try:
            rgb = image_msg_to_rgb8(msg)
        except MessageConversionError as err:
            self.get_logger().warning(f"skipping image on {ns}: {err}")
            return
        with self._lock:
            self._store(self.images, (ns, stamp_to_ns(msg.header.stamp)), rgb)
        self._touch()

    def _on_mask(self, ns: str, msg) -> None:
        try:
            lab = image_to_numpy(msg)
            if lab.ndim != 2 or lab.dtype != np.uint8:
                raise MessageConversionError(f"parts/mask must be mono8, got {msg.encoding}")
        except MessageConversionError as err:
            self.get_logger().warning(f"skipping mask on {ns}: {err}")
            return
        with self._lock:
            self._store(self.masks, (ns, stamp_to_ns(msg.header.stamp)), lab.copy())
        self._touch()

    def _on_camera_info(self, ns: str, msg) -> None:
        try:
            self.cams[ns] = camera_info_to_model(msg, ns)
        except MessageConversionError as err:
            self.get_logger().warning(f"bad camera_info on {ns}: {err}")
            return
        self._touch()

    def _on_path(self, ns: str, msg) -> None:
        with self._lock:
            for ps in msg.poses:
                try:
                    self.poses[(ns, stamp_to_ns(ps.header.stamp))] = pose_to_cam_from_world(ps.pose)
                except MessageConversionError as err:   # that pose only
                    self.get_logger().warning(f"{ns}/path: pose at {stamp_to_ns(ps.header.stamp)} ns skipped: {err}")
            self._pose_news += 1
        self._touch()

    def _on_sparse(self, msg) -> None:
        try:
            arr = pointcloud2_to_numpy(msg)
            pts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(float)
        except (MessageConversionError, ValueError) as err:
            self.get_logger().warning(f"bad sparse_points: {err}")
            return
        with self._lock:
            self.points = pts[np.all(np.isfinite(pts), 1)]
        self._touch()

    # -- worker -----------------------------------------------------------------------------------
    def _scene_size(self) -> float:
        return scene_size(self.points)

    def _ready_keys(self) -> list:
        """Images that have everything a keyframe needs (pose, camera, mask) and are not keyframes yet; under lock."""
        return [key for key in self.images if key in self.poses and key[0] in self.cams
                and (not self.cfg.use_masks or key in self.masks) and key not in self.keys]

    def _new_keyframes(self) -> list:
        """(key, rgb, label, camera, pose) of candidates that pass the keyframe test."""
        out = []
        with self._lock:
            ready = self._ready_keys()
            size = self._scene_size()
            existing = [self.poses[key] if key in self.poses else None for key in self.keys]
            taken = set(select_keyframes([self.poses[key] for key in ready], existing,
                                         self.node_cfg.keyframe_angle_deg, self.node_cfg.keyframe_distance * size))
            for k, key in enumerate(ready):
                if k in taken:
                    out.append((key, self.images[key], self.masks.get(key), self.cams[key[0]], self.poses[key]))
                self.images.pop(key, None)  # keyframe or not, the image is done with
                self.masks.pop(key, None)
        return out

    def _work(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            try:
                self._step()
            except DenseError as err:
                self._status(f"dense step failed: {err}")
            except Exception as err:  # a failing step must not take the node down
                self._status(f"dense step failed ({type(err).__name__}: {err})")

    def _follow_poses(self) -> bool:
        """Move the keyframes to the pose node's latest poses (its bundle adjustment keeps refining them)."""
        with self._lock:
            if not self._pose_news or not self.keys:
                return False
            self._pose_news = 0
            poses = {i: self.poses[key] for i, key in enumerate(self.keys) if key in self.poses}
            size = self._scene_size()
        done = self.rec.update_poses(poses, self.node_cfg.repose_distance * size, self.node_cfg.repose_angle_deg,
                                     self.node_cfg.repose_recompute_factor)
        if done["refuse"] or done["recompute"] or abs(done["scale"] - 1) > 1e-6:
            self.get_logger().info(f"keyframes follow the refined poses: frame scale x{done['scale']:.4f}, "
                                   f"{len(done['refuse'])} fused again, {len(done['recompute'])} depth maps recomputed")
        return bool(done["refuse"] or done["recompute"])

    def _step(self) -> None:
        added = 0
        if self.points is not None:
            self.rec.set_points(self.points)
        moved = self._follow_poses()
        for key, rgb, lab, cam, T in self._new_keyframes():
            if len(self.keys) >= self.node_cfg.max_keyframes:
                self.get_logger().warning(f"max_keyframes {self.node_cfg.max_keyframes} reached: ignoring {key}")
                continue
            try:
                view = prepare_view(f"{key[0]}/{key[1]}", rgb, cam, T, lab, self.cfg.max_image_size)
            except DenseError as err:
                self.get_logger().warning(f"skipping keyframe {key}: {err}")
                continue
            self.rec.add_view(view)
            self.keys.append(key)
            added += 1
        todo = [i for i in range(len(self.rec.views)) if i not in self.rec.depth_maps]
        computed = 0
        batch = self.rec.views_at_a_time()
        for b in range(0, len(todo), batch):
            if self._stop.is_set():
                return
            before = computed
            computed += sum(dm is not None for dm in self.rec.compute_depths(todo[b:b + batch]))
            if computed // 4 > before // 4:
                self._fuse_publish(final=False)
        with self._lock:  # "all fused" only when no posed image is still waiting to become a keyframe
            pending = bool(self._ready_keys())
        settled = time.monotonic() - self._news > self.node_cfg.settle_s and not pending
        if computed or added or moved or (settled and self._dirty):
            self._fuse_publish(final=settled)
            if settled:
                self._dirty = False
                for name, why in self.rec.skipped.items():
                    self.get_logger().info(f"view {name} skipped: {why}")

    def _fuse_publish(self, final: bool) -> None:
        self.rec.fuse(sorted(set(self.rec.depth_maps) - self.rec.fused) if final else None)
        allraw = self.rec.fused_points()
        if not len(allraw) and not final:
            return
        cloud = self.rec.finish(allraw, self.cfg.voxel_m or self.rec.auto_voxel())
        stamp = max((k[1] for k in self.keys), default=0)
        self.pub.publish(cloud_to_pointcloud2(cloud, self.kit, stamp_ns=stamp, frame_id=self.node_cfg.frame_id))
        self.published += 1
        if self.node_cfg.output_dir:
            with written_whole(Path(self.node_cfg.output_dir) / "dense_points.ply") as tmp:   # rewritten each update
                write_cloud_ply(tmp, cloud)
        self._status(f"dense cloud: {len(cloud)} points from {len(self.rec.fused)}/{len(self.rec.views)} keyframes"
                     f"{' (all fused)' if final else ''}", points=len(cloud), fused=len(self.rec.fused),
                     keyframes=len(self.rec.views), all_fused=bool(final))

    def destroy_node(self) -> None:
        self._stop.set()
        self._worker.join(timeout=60)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """``dense_node --ros-args -p cameras:="['drone1/camera']" -p output_dir:=run/dense``"""
    return run_node(DenseNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
