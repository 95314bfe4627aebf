"""calibration_node (module 1): publishes ``camera_info`` for one camera (one namespace per drone).

Two modes:

* ``load``: reads a camera_info YAML (``camera_info_url``, ``file://`` or a path) and publishes it
  latched (transient local); with ``follow_images`` it also publishes one with each image's stamp.
* ``calibrate``: subscribes ``image_raw``, keeps the chessboard views that add diversity (board
  position, size, skew — camera_calibration's descriptor), calibrates once it has
  ``views_needed``, checks the quality gate, writes the YAML/JSON/plots to ``output_dir`` and from
  then on publishes like ``load``. Detection runs off the executor on a worker with a drop-oldest queue.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np
from rclpy.node import Node

from wing_inspection.core.calibration import (
    CalibrationConfig,
    CalibrationError,
    calibrate_from_chessboard,
    check_quality,
    detect_corners,
    view_diversity,
)
from wing_inspection.core.calibration_output import read_camera_info_yaml
from wing_inspection.core.camera import CameraModel
from wing_inspection.io.convert import MessageConversionError, image_msg_to_rgb8, model_to_camera_info
from wing_inspection.io.kit import RclpyKit, stamp_to_ns
from wing_inspection.nodes.common import count_error, declare_config, reliable_qos, run_node
from wing_inspection.nodes.inputs import CameraInputConfig, publisher, subscribe_images


@dataclass(frozen=True)
class CalibrationNodeConfig:
    """Parameters of calibration_node besides the calibration itself (:class:`CalibrationConfig`)."""

    mode: str = field(default="load", metadata={"help": "load (publish a YAML) or calibrate (from image_raw)"})
    camera_info_url: str = field(default="", metadata={"help": "camera_info YAML to publish in load mode"})
    follow_images: bool = field(default=True, metadata={
        "help": "also publish camera_info with the stamp and frame of every image on image_raw"})
    views_needed: int = field(default=15, metadata={"help": "diverse chessboard views to collect before calibrating"})
    min_view_distance: float = field(default=0.12, metadata={
        "help": "a view is kept when its (x, y, size, skew) descriptor is this far from every kept view"})
    max_views: int = field(default=40, metadata={"help": "stop collecting after this many views"})
    output_dir: str = field(default="", metadata={"help": "write camera_info.yaml, calibration.json and plots here"})
    force: bool = field(default=False, metadata={"help": "accept a calibration that fails the quality gate"})
    frame_id: str = field(default="", metadata={"help": "frame_id of the published camera_info (default: the image's)"})
    queue_size: int = field(default=2, metadata={
        "help": "images waiting for detection, the oldest dropped (live: 2; a bag played at full speed: its length)"})


class CalibrationNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("calibration_node", **node_kwargs)
        self.cfg = declare_config(self, CalibrationNodeConfig)
        self.calib_cfg = declare_config(self, CalibrationConfig)
        self.input_cfg = declare_config(self, CameraInputConfig)
        self.kit = RclpyKit()
        self.camera: CameraModel | None = None
        self.result = None
        self.pub = publisher(self, self.kit.cls("sensor_msgs/msg/CameraInfo"), "camera_info",
                                         reliable_qos(depth=1, transient_local=True))
        self.views: list[tuple[str, np.ndarray, np.ndarray]] = []  # name, grey image, descriptor
        self._queue: collections.deque = collections.deque(maxlen=max(1, self.cfg.queue_size))  # drop-oldest
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        if self.cfg.mode == "load":
            self.camera = read_camera_info_yaml(self.cfg.camera_info_url)
            self._publish(self.get_clock().now().nanoseconds, self.cfg.frame_id)
            self.get_logger().info(f"publishing {self.camera.name} from {self.cfg.camera_info_url}")
        elif self.cfg.mode != "calibrate":
            raise CalibrationError(f"parameter mode must be 'load' or 'calibrate', got {self.cfg.mode!r}")
        else:
            self._worker = threading.Thread(target=self._work, name="calibration", daemon=True)
            self._worker.start()
        if self.cfg.mode == "calibrate" or self.cfg.follow_images:
            subscribe_images(self, self.kit, "image_raw", self._on_image, self.input_cfg)

    # -- callbacks (short) -------------------------------------------------------------------
    def _on_image(self, msg) -> None:
        stamp, frame = stamp_to_ns(msg.header.stamp), msg.header.frame_id
        if self.camera is not None:
            self._publish(stamp, self.cfg.frame_id or frame)
            return
        self._queue.append(msg)
        self._wake.set()

    def _publish(self, stamp_ns: int, frame_id: str) -> None:
        with self._lock:
            cam = self.camera
        if cam is not None:
            self.pub.publish(model_to_camera_info(cam, self.kit, stamp_ns=stamp_ns, frame_id=frame_id))

    # -- worker ------------------------------------------------------------------------------
    def _work(self) -> None:
        cc = self.calib_cfg
        while not self._stop.is_set():
            if not self._wake.wait(timeout=0.2):
                continue
            self._wake.clear()
            while self._queue and self.camera is None and not self._stop.is_set():
                msg = self._queue.popleft()
                try:
                    self._take(msg, cc)
                except MessageConversionError as err:
                    self.get_logger().warning(f"skipping an image: {err}")
                except Exception as err:  # the worker must never die silently (a full disk, a bad frame)
                    count_error(self, f"calibration step failed on the image at {stamp_to_ns(msg.header.stamp)} ns "
                                      f"({type(err).__name__}: {err}); skipped")

    def _take(self, msg, cc) -> None:
        """One chessboard image: kept as a view when its board is new enough; calibrate when there are enough."""
        rgb = image_msg_to_rgb8(msg)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        corners, _ = detect_corners(gray, cc.board_cols, cc.board_rows, cc.detector)
        if corners is None:
            return
        desc = view_diversity(corners, gray.shape[1], gray.shape[0])
        if self.views and min(np.linalg.norm(desc - d) for _, _, d in self.views) < self.cfg.min_view_distance:
            return
        name = f"{stamp_to_ns(msg.header.stamp)}"
        self.views.append((name, gray, desc))
        self.get_logger().info(f"kept view {len(self.views)}/{self.cfg.views_needed} (x {desc[0]:.2f} "
                               f"y {desc[1]:.2f} size {desc[2]:.2f} skew {desc[3]:.2f})")
        if len(self.views) >= self.cfg.views_needed:
            self._calibrate(frame_id=msg.header.frame_id, stamp_ns=stamp_to_ns(msg.header.stamp))

    def _calibrate(self, frame_id: str, stamp_ns: int) -> None:
        try:
            result = calibrate_from_chessboard([(n, g) for n, g, _ in self.views], self.calib_cfg)
            check_quality(result, force=self.cfg.force)
        except CalibrationError as err:
            if len(self.views) >= self.cfg.max_views:
                self.get_logger().error(f"{err}; giving up after {len(self.views)} views")
                self._stop.set()
            else:
                self.get_logger().warning(f"{err}; collecting more views")
                self.cfg = dataclasses.replace(self.cfg, views_needed=len(self.views) + 3)
            return
        if self.cfg.output_dir:
            from wing_inspection.core.calibration_output import write_calibration

            write_calibration(result, self.cfg.output_dir)
        with self._lock:
            self.result, self.camera = result, result.camera
        self.get_logger().info(f"calibrated from {len(result.used_views)} views: RMS {result.rms_px:.3f} px, "
                               f"fx {result.camera.fx:.1f} fy {result.camera.fy:.1f}")
        self._publish(stamp_ns, self.cfg.frame_id or frame_id)

    def destroy_node(self) -> None:
        self._stop.set()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """``calibration_node --ros-args -r __ns:=/drone1/camera -p mode:=load -p camera_info_url:=file://...``"""
    return run_node(CalibrationNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
