"""segmentation_node (module 4): ``image_raw`` -> ``parts/mask`` (mono8) and ``parts/masked_image`` (rgb8).

Mask R-CNN runs on a worker thread fed by a backlog (memory, then a disk spool: nothing is lost to a slow CPU);
the executor only queues messages. Images come as raw ``image_raw`` or ``image_raw/compressed`` from any
publisher's QoS (:mod:`wing_inspection.nodes.inputs`). Both
outputs carry the header of their image, so downstream nodes pair them by stamp. A bad message
(unknown encoding, empty image) is logged and skipped. With ``output_dir`` every ``overlay_every``-th image's
part overlay (Fig. 15) is written there for the inspection report.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

from rclpy.node import Node

from wing_inspection.core.segmentation import (
    PartSegmenter,
    SegmentationConfig,
    SegmentationError,
    masked_image,
    overlay,
)
from wing_inspection.core.upstream import OVERLAY_PREFIX, written_whole
from wing_inspection.io.convert import MessageConversionError, image_msg_to_rgb8, numpy_to_image
from wing_inspection.io.kit import RclpyKit, stamp_to_ns
from wing_inspection.nodes.common import BacklogConfig, Diagnostics, declare_config, reliable_qos, ros_backlog, run_node
from wing_inspection.nodes.inputs import CameraInputConfig, publisher, subscribe_images


@dataclass(frozen=True)
class SegmentationNodeConfig:
    """Parameters of segmentation_node besides :class:`SegmentationConfig`."""

    publish_masked_image: bool = field(default=True, metadata={"help": "also publish parts/masked_image"})
    output_dir: str = field(default="", metadata={
        "help": "write the part overlay (Fig. 15) of every overlay_every-th image here as overlay_<stamp>.png, "
                "for the inspection report (inspection_node upstream_dirs); empty: none"})
    overlay_every: int = field(default=10, metadata={"help": "which images get an overlay file (1: all)"})


class SegmentationNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("segmentation_node", **node_kwargs)
        self.node_cfg = declare_config(self, SegmentationNodeConfig)
        self.cfg = declare_config(self, SegmentationConfig)
        self.input_cfg = declare_config(self, CameraInputConfig)
        self.backlog_cfg = declare_config(self, BacklogConfig)
        self.kit = RclpyKit()
        self.segmenter = PartSegmenter(self.cfg)  # load weights once, before any message
        image_cls = self.kit.cls("sensor_msgs/msg/Image")
        self.pub_mask = publisher(self, image_cls, "parts/mask", reliable_qos(depth=50))
        self.pub_masked = publisher(self, image_cls, "parts/masked_image", reliable_qos(depth=20)) \
            if self.node_cfg.publish_masked_image else None
        self.queue = ros_backlog(self.backlog_cfg, "segmentation")
        self.processed = 0
        self.received = 0
        self.diagnostics = Diagnostics(self, "segmentation", self._health)
        subscribe_images(self, self.kit, "image_raw", self._on_image, self.input_cfg)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name="segmentation", daemon=True)
        self._worker.start()
        self.get_logger().info(f"segmenter {self.segmenter.path} ({self.segmenter.spec.arch}) on "
                               f"{self.segmenter.device}, score threshold {self.cfg.score_threshold}")

    def _on_image(self, msg) -> None:
        self.received += 1
        if not self.queue.put(("", msg)):
            self.get_logger().warning(f"backlog and spool full: image at {stamp_to_ns(msg.header.stamp)} ns dropped "
                                      f"({self.queue.dropped} so far)")
        self._wake.set()

    def _health(self) -> tuple[int, str, dict]:
        st = self.queue.stats()
        level = 1 if st["dropped"] else 0
        return level, f"{self.processed}/{self.received} images segmented, {st['waiting']} waiting", \
            {"received": self.received, "processed": self.processed, **st}

    def _work(self) -> None:
        while not self._stop.is_set():
            if not self._wake.wait(0.2):
                continue
            self._wake.clear()
            while not self._stop.is_set():
                item = self.queue.get()
                if item is None:
                    break
                msg = item[1]
                try:
                    self._process(msg)
                except (MessageConversionError, SegmentationError) as err:
                    self.diagnostics.error(f"image at {stamp_to_ns(msg.header.stamp)} ns: {err}")
                    self.get_logger().warning(f"skipping image at {stamp_to_ns(msg.header.stamp)} ns: {err}")
                except Exception as err:  # the worker must never die silently
                    self.diagnostics.error(f"image at {stamp_to_ns(msg.header.stamp)} ns: {type(err).__name__}: {err}")
                    self.get_logger().error(f"segmentation failed on image at {stamp_to_ns(msg.header.stamp)} ns "
                                            f"({type(err).__name__}: {err}); skipped")

    def _process(self, msg) -> None:
        rgb = image_msg_to_rgb8(msg)
        seg = self.segmenter.segment(rgb)
        out = numpy_to_image(seg.label, "mono8", self.kit)
        out.header = msg.header
        self.pub_mask.publish(out)
        if self.pub_masked is not None:
            masked = numpy_to_image(masked_image(rgb, seg.label), "rgb8", self.kit)
            masked.header = msg.header
            self.pub_masked.publish(masked)
        if self.node_cfg.output_dir and self.processed % max(self.node_cfg.overlay_every, 1) == 0:
            self._write_overlay(rgb, seg.label, stamp_to_ns(msg.header.stamp))
        self.processed += 1
        parts = ", ".join(f"{i.part.label} {i.score:.2f}" for i in seg.instances) or "no aircraft"
        self.get_logger().debug(f"image {stamp_to_ns(msg.header.stamp)}: {parts}")

    def _write_overlay(self, rgb, label, stamp: int) -> None:
        """``overlay_<stamp>.png``, written whole (a reader never sees half a file)."""
        import cv2

        out = Path(self.node_cfg.output_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
            with written_whole(out / f"{OVERLAY_PREFIX}{stamp}.png") as tmp:
                cv2.imwrite(str(tmp), cv2.cvtColor(overlay(rgb, label), cv2.COLOR_RGB2BGR))
        except OSError as err:   # a full disk costs the figure, not the masks
            self.get_logger().warning(f"cannot write the overlay into {out}: {err}")

    def destroy_node(self) -> None:
        self._stop.set()
        self._worker.join(timeout=10)
        self.queue.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """``segmentation_node --ros-args -r __ns:=/drone1/camera [-p model_path:=segmenter.pt]``"""
    return run_node(SegmentationNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
