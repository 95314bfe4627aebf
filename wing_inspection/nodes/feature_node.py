"""feature_node (module 2): ``image_raw`` (+ optional ``parts/mask``) -> ``features`` and ``matches``.

Inference runs on a worker thread fed by a backlog (memory, then a disk spool), so the executor never waits on
the network and a slow CPU loses no image. Images come raw or compressed from any publisher's QoS
(:mod:`wing_inspection.nodes.inputs`).
Each new image is matched with the previous ``window`` images and with the ``retrieval_k`` most
similar older images in a bounded cache (loops of the orbit), the rule of :mod:`wing_inspection.core.pairs`
that the offline pipeline applies too; every pair goes out as one Matches.
Before the features go out, their matched keypoints are refined against the nearest earlier image that
matched them (``refine_keypoints``, see core/keypoint_refine.py), so features precede their matches.
Each pair's matches that their neighbours' local affine map puts more than ``consistency_px`` from their
partner are dropped (``keypoint_refine.consistent``). With ``verify_px`` each pair's matches are checked against
its epipolar geometry; the stream's ``camera_info`` (latest per namespace) undistorts the keypoints for that
check, and without one it runs on the raw pixels.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rclpy.node import Node

from wing_inspection.core.features import FeatureConfig, FeatureError, Features, make_extractor
from wing_inspection.core.keypoint_refine import RefineConfig, RefineImage, RefineRef, consistent, refine_keypoints
from wing_inspection.core.matching import match_features, verified
from wing_inspection.core.pairs import StreamPairConfig, image_signature, stream_partners
from wing_inspection.io.convert import MessageConversionError, camera_info_to_model, image_msg_to_rgb8, image_to_numpy
from wing_inspection.io.feature_msgs import features_to_msg, matches_to_msg, msg_to_features
from wing_inspection.io.kit import RclpyKit, stamp_to_ns
from wing_inspection.nodes.common import BacklogConfig, Diagnostics, declare_config, reliable_qos, ros_backlog, run_node
from wing_inspection.nodes.inputs import (
    CameraInfoInputConfig,
    CameraInputConfig,
    publisher,
    subscribe_camera_info,
    subscribe_images,
    subscription,
)

STATS_EVERY_S = 5.0   # feature_stats.json: the longest its counts lag the stream
STATS_MAX_IMAGES = 20000   # feature_stats.json keeps the latest images' counts (a long live stream stays bounded)


@dataclass(frozen=True)
class FeatureNodeConfig:
    """Parameters of feature_node besides :class:`FeatureConfig`."""

    use_mask: bool = field(default=False, metadata={"help": "drop keypoints outside parts/mask (same stamp)"})
    mask_wait_s: float = field(default=1.0, metadata={"help": "how long to wait for the mask of an image"})
    image_id_prefix: str = field(default="", metadata={"help": "prefix of image ids (default: the node namespace)"})
    output_dir: str = field(default="", metadata={
        "help": "write feature_stats.json here (keypoints per image, verified matches per pair, seconds; at most "
                "every 5 s while new images come, and at shutdown) for the inspection report (inspection_node "
                "upstream_dirs); empty: none"})
    cameras: tuple[str, ...] = field(default=(), metadata={
        "help": "serve these namespaces from one node as one time-ordered stream, so drones flying together get "
                "cross-drone pairs (e.g. ['drone1/camera','drone2/camera']); empty: this node's own image_raw"})
    shard_count: int = field(default=1, metadata={
        "help": "instances sharing the stream (1: this node does every image); >= 1"})
    shard_index: int = field(default=0, metadata={
        "help": "this instance's share: the images whose crc32(image id) % shard_count is this; 0..shard_count-1"})
    shard_wait_s: float = field(default=30.0, metadata={
        "help": "shared stream: how long an image waits for an earlier image's features from another instance (s)"})

    def __post_init__(self) -> None:
        if self.shard_count < 1 or not 0 <= self.shard_index < self.shard_count:
            raise FeatureError(f"shard_index {self.shard_index} of shard_count {self.shard_count}: need "
                               "shard_count >= 1 and 0 <= shard_index < shard_count")
        if self.shard_wait_s < 0:
            raise FeatureError(f"shard_wait_s {self.shard_wait_s} must be >= 0")


def shard_of(image_id: str, shard_count: int) -> int:
    """The instance (0..shard_count-1) that computes image ``image_id``'s features: the same on every host."""
    return zlib.crc32(image_id.encode()) % max(shard_count, 1)


@dataclass
class _Cached:
    """One earlier image: its (refined) features, retrieval signature, the detector's keypoints and the grey
    image at the network's working size (uint8, for the keypoint refinement). On a shared stream another
    instance's image is held with its features still to come (``features`` None)."""

    image_id: str
    stamp: int
    features: Features | None
    descriptor: np.ndarray | None
    detected: np.ndarray | None
    gray: np.ndarray | None
    scale: float
    camera: object = None   # CameraModel of its stream's camera_info when there was one
    since: float = 0.0      # when this instance met the image (monotonic s): its features are awaited from then

    @property
    def complete(self) -> bool:
        return self.features is not None and self.detected is not None

    def key(self) -> tuple[int, str]:
        return self.stamp, self.image_id


class FeatureNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("feature_node", **node_kwargs)
        self.node_cfg = declare_config(self, FeatureNodeConfig)
        self.info_cfg = declare_config(self, CameraInfoInputConfig)
        self.cfg = declare_config(self, FeatureConfig)
        self.pairs = declare_config(self, StreamPairConfig)
        self.input_cfg = declare_config(self, CameraInputConfig)
        self.backlog_cfg = declare_config(self, BacklogConfig)
        self.refine = RefineConfig.from_features(self.cfg)
        self.kit = RclpyKit()
        self.extractor = make_extractor(self.cfg)  # load weights once, before any message
        if self.cfg.matcher == "lightglue":
            match_features(Features.empty((1, 1), self.extractor.dim, self.cfg.extractor),
                           Features.empty((1, 1), self.extractor.dim, self.cfg.extractor), self.cfg)
        own = self.node_cfg.image_id_prefix or self.get_namespace().strip("/") or "camera"
        streams = [ns.strip("/") for ns in self.node_cfg.cameras] or [""]
        self.prefix = {ns: (ns or own) for ns in streams}
        self.pub_features, self.pub_matches = {}, {}
        self.masks: collections.OrderedDict[tuple[str, int], np.ndarray] = collections.OrderedDict()
        self.cameras: dict[str, object] = {}   # namespace -> CameraModel of its latest camera_info
        self._warned_no_camera: set[str] = set()
        image_cls = self.kit.cls("sensor_msgs/msg/Image")
        self.queue = ros_backlog(self.backlog_cfg, "features")
        self.processed = 0
        self.received = 0
        self.diagnostics = Diagnostics(self, "features", self._health)
        for ns in streams:
            rel = (lambda name, ns=ns: f"{ns}/{name}" if ns else name)
            self.pub_features[ns] = publisher(self, self.kit.cls("wing_inspection_msgs/msg/Features"),
                                              rel("features"), reliable_qos(depth=50))
            self.pub_matches[ns] = publisher(self, self.kit.cls("wing_inspection_msgs/msg/Matches"),
                                             rel("matches"), reliable_qos(depth=200))
            subscribe_images(self, self.kit, rel("image_raw"), lambda m, ns=ns: self._on_image(m, ns), self.input_cfg)
            if self.cfg.verify_px > 0:
                subscribe_camera_info(self, self.kit, rel("camera_info"), lambda m, ns=ns: self._on_camera_info(m, ns),
                                  self.info_cfg.latched_camera_info)
            if self.node_cfg.use_mask:
                subscription(self, image_cls, rel("parts/mask"), lambda m, ns=ns: self._on_mask(m, ns),
                             reliable_qos(50))
        self.shards = self.node_cfg.shard_count
        self._lock = threading.Lock()   # the cache and the other instances' features (shared stream)
        self._peer: collections.OrderedDict[str, dict] = collections.OrderedDict()   # id -> features / detected
        self.peer_images = 0     # images whose features came from another instance
        self.peer_missing = 0    # images given up on after shard_wait_s
        self.pub_detected: dict[str, object] = {}
        if self.shards > 1:
            feats_cls = self.kit.cls("wing_inspection_msgs/msg/Features")
            for ns in streams:
                rel = (lambda name, ns=ns: f"{ns}/{name}" if ns else name)
                self.pub_detected[ns] = publisher(self, feats_cls, rel("features/detected"), reliable_qos(depth=50))
                subscription(self, feats_cls, rel("features"), lambda m: self._on_peer(m, "features"),
                             reliable_qos(200))
                subscription(self, feats_cls, rel("features/detected"), lambda m: self._on_peer(m, "detected"),
                             reliable_qos(200))
        self.cache: collections.deque = collections.deque(maxlen=self.pairs.cache_size)
        self.stats: dict[str, dict] = {}   # image id -> keypoints, seconds, matches per partner (output_dir)
        self._stats_dirty, self._stats_written = False, 0.0
        self._stats_left_out = 0   # older images' counts no longer in feature_stats.json
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name="features", daemon=True)
        self._worker.start()
        self.get_logger().info(f"{self.cfg.extractor} + {self.cfg.matcher}, window {self.pairs.window}, "
                               f"retrieval {self.pairs.retrieval_k}"
                               + (f"; share {self.node_cfg.shard_index} of {self.shards}" if self.shards > 1 else ""))

    def _image_id(self, msg, ns: str) -> str:
        return f"{self.prefix[ns]}/{stamp_to_ns(msg.header.stamp)}"

    def owns(self, image_id: str) -> bool:
        return self.shards == 1 or shard_of(image_id, self.shards) == self.node_cfg.shard_index

    def _on_peer(self, msg, kind: str) -> None:
        """Another instance's features (``features``) or detector keypoints (``features/detected``)."""
        try:
            image_id, _, feats = msg_to_features(msg)
        except MessageConversionError as err:
            self.get_logger().warning(f"bad shared {kind}: {err}")
            return
        if self.owns(image_id):
            return   # this instance's own, heard back
        with self._lock:
            slot = next((c for c in self.cache if c.image_id == image_id), None)
            if slot is not None:
                self._fill(slot, kind, feats)
                return
            self._peer.setdefault(image_id, {})[kind] = feats
            while len(self._peer) > 4 * max(self.pairs.cache_size, 1):
                self._peer.popitem(last=False)

    @staticmethod
    def _fill(slot: _Cached, kind: str, feats: Features) -> None:
        if kind == "features":
            slot.features, slot.descriptor = feats, image_signature(feats)
        else:
            slot.detected = feats.keypoints

    def _insert(self, slot: _Cached) -> None:
        """Into the cache: processing order for one instance; stamp order on a shared stream (every instance
        then sees the same stream, whatever order the images reached it in). Caller holds the lock."""
        if self.shards == 1:
            self.cache.append(slot)
            return
        items = list(self.cache)
        items.insert(bisect.bisect([c.key() for c in items], slot.key()), slot)
        self.cache = collections.deque(items[-self.pairs.cache_size:] if self.pairs.cache_size > 0 else [],
                                       maxlen=self.pairs.cache_size)

    def _hold_peer_image(self, msg, ns: str) -> None:
        """Another instance's image: held in the cache, its features to come from that instance."""
        stamp, image_id = stamp_to_ns(msg.header.stamp), self._image_id(msg, ns)
        gray, scale = None, 1.0
        if self.refine.enabled:
            gray, scale = RefineImage.working_gray(image_msg_to_rgb8(msg), self.cfg.resize_long_edge)
        camera = self._camera(ns) if self.cfg.verify_px > 0 else None
        slot = _Cached(image_id, stamp, None, None, None, gray, scale, camera, since=time.monotonic())
        with self._lock:
            for kind, feats in self._peer.pop(image_id, {}).items():
                self._fill(slot, kind, feats)
            self._insert(slot)

    def _earlier(self, stamp: int, image_id: str) -> list[_Cached]:
        """The cached images before this one: all of them for one instance; on a shared stream the earlier ones
        (by stamp) once their features have come, waiting ``shard_wait_s`` at most for each."""
        if self.shards == 1:
            return list(self.cache)
        key = (stamp, image_id)
        while True:
            with self._lock:
                before = [c for c in self.cache if c.key() < key]
                waiting = [c for c in before if not c.complete]
                late = [c for c in waiting if time.monotonic() - c.since > self.node_cfg.shard_wait_s]
                for c in late:
                    self.cache.remove(c)
                    self.peer_missing += 1
                    self.get_logger().warning(f"no features of {c.image_id} from the instance that owns it after "
                                              f"{self.node_cfg.shard_wait_s:.0f} s: {image_id} goes on without it")
                if len(waiting) == len(late) or self._stop.is_set():
                    return [c for c in before if c.complete]
            time.sleep(0.01)

    def _on_image(self, msg, ns: str = "") -> None:
        self.received += 1
        if not self.queue.put((ns, msg)):
            self.get_logger().warning(f"backlog and spool full: image at {stamp_to_ns(msg.header.stamp)} ns dropped "
                                      f"({self.queue.dropped} so far)")
        self._wake.set()

    def _health(self) -> tuple[int, str, dict]:
        st = self.queue.stats()
        shared = {"shard": f"{self.node_cfg.shard_index}/{self.shards}", "peer_images": self.peer_images,
                  "peer_missing": self.peer_missing} if self.shards > 1 else {}
        return (1 if st["dropped"] or self.peer_missing else 0), f"{self.processed}/{self.received} images with " \
            f"features, {st['waiting']} waiting", {"received": self.received, "processed": self.processed, **st,
                                                   **shared}

    def _on_camera_info(self, msg, ns: str = "") -> None:
        try:
            self.cameras[ns] = camera_info_to_model(msg, self.prefix[ns])
        except MessageConversionError as err:
            self.get_logger().warning(f"bad camera_info on {ns or 'camera_info'}: {err}")

    def _camera(self, ns: str):
        cam = self.cameras.get(ns)
        if cam is None and ns not in self._warned_no_camera:
            self._warned_no_camera.add(ns)
            self.get_logger().warning(f"no camera_info for {ns or 'this camera'} yet: verify_px checks its matches on "
                                      "distorted pixels, which drops right matches towards the image corners")
        return cam

    def _on_mask(self, msg, ns: str = "") -> None:
        try:
            self.masks[(ns, stamp_to_ns(msg.header.stamp))] = image_to_numpy(msg).copy()
        except MessageConversionError as err:
            self.get_logger().warning(f"bad parts/mask: {err}")
            return
        while len(self.masks) > 64:
            self.masks.popitem(last=False)

    def _work(self) -> None:
        while not self._stop.is_set():
            self._write_stats()   # due counts (output_dir), also while idle: the stream's last images
            if not self._wake.wait(0.2):
                continue
            self._wake.clear()
            while not self._stop.is_set():
                item = self.queue.get()
                if item is None:
                    break
                ns, msg = item
                try:
                    if self.owns(self._image_id(msg, ns)):
                        self._process(msg, ns)
                    else:
                        self._hold_peer_image(msg, ns)
                        self.peer_images += 1
                except (MessageConversionError, FeatureError) as err:
                    self.diagnostics.error(f"image at {stamp_to_ns(msg.header.stamp)} ns: {err}")
                    self.get_logger().warning(f"skipping image at {stamp_to_ns(msg.header.stamp)} ns: {err}")
                except Exception as err:  # the worker must never die silently
                    self.diagnostics.error(f"image at {stamp_to_ns(msg.header.stamp)} ns: {type(err).__name__}: {err}")
                    self.get_logger().error(f"features failed on image at {stamp_to_ns(msg.header.stamp)} ns "
                                            f"({type(err).__name__}: {err}); skipped")
                self._write_stats()   # a backlog is worked off in this loop: its counts are due meanwhile too

    def _process(self, msg, ns: str = "") -> None:
        t0 = time.perf_counter()
        stamp = stamp_to_ns(msg.header.stamp)
        rgb = image_msg_to_rgb8(msg)
        mask = None
        if self.node_cfg.use_mask:
            deadline = time.monotonic() + self.node_cfg.mask_wait_s
            while (ns, stamp) not in self.masks and time.monotonic() < deadline and not self._stop.is_set():
                time.sleep(0.01)
            mask = self.masks.get((ns, stamp))
        feats = self.extractor.extract(rgb, mask)
        image_id = self._image_id(msg, ns)
        frame = msg.header.frame_id
        # nearest in the stream first: the previous `window` images (latest first), then the retrieved ones
        signature = image_signature(feats)
        t_wait = time.perf_counter()
        earlier = self._earlier(stamp, image_id)
        t0 += time.perf_counter() - t_wait   # the counts' seconds are this node's work, not the wait for another
        partners = [earlier[k] for k in stream_partners([c.descriptor for c in earlier], signature, self.pairs)]
        matches = [(other, match_features(other.features, feats, self.cfg)) for other in partners]
        # the grey image is kept only when the refinement will use it (memory of the cache)
        gray, scale = RefineImage.working_gray(rgb, self.cfg.resize_long_edge) if self.refine.enabled else (None, 1.0)
        detected = feats.keypoints
        if self.refine.enabled and matches:
            # matched keypoints move onto their matches in earlier images; indices (so matches) do not change
            prepared = RefineImage.from_gray(gray, scale, self.refine.blur_sigma)
            refs = [RefineRef(o.features.keypoints, o.detected, RefineImage.from_gray(o.gray, o.scale,
                                                                                     self.refine.blur_sigma), m.indices)
                    for o, m in matches]
            feats, _ = refine_keypoints(feats, prepared, refs, self.refine)
        camera = self._camera(ns) if self.cfg.verify_px > 0 else None
        matches = [(o, verified(o.features, feats, consistent(o.features, feats, m, self.cfg), self.cfg, o.camera,
                                camera)) for o, m in matches]
        if self.shards > 1:   # the other instances refine against this image's detector keypoints too
            self.pub_detected[ns].publish(features_to_msg(dataclasses.replace(
                feats, keypoints=detected, descriptors=np.zeros((len(detected), 0), np.float32)), self.kit,
                image_id=image_id, stamp_ns=stamp, frame_id=frame))
        self.pub_features[ns].publish(features_to_msg(feats, self.kit, image_id=image_id, stamp_ns=stamp, frame_id=frame))
        for other, m in matches:
            self.pub_matches[ns].publish(matches_to_msg(m, self.kit, image_id0=other.image_id, image_id1=image_id,
                                                    stamp0_ns=other.stamp, stamp1_ns=stamp, matcher=self.cfg.matcher,
                                                    frame_id=frame))
        with self._lock:
            self._insert(_Cached(image_id, stamp, feats, signature, detected, gray, scale, camera))
        self.processed += 1
        if self.node_cfg.output_dir:
            self.stats[image_id] = {"keypoints": int(len(feats)), "seconds": round(time.perf_counter() - t0, 3),
                                    "matches": {o.image_id: int(len(m)) for o, m in matches}}
            self._stats_dirty = True
            while len(self.stats) > STATS_MAX_IMAGES:
                self.stats.pop(next(iter(self.stats)))
                self._stats_left_out += 1

    def _write_stats(self, force: bool = False) -> None:
        """``feature_stats.json`` in ``output_dir``, written whole (a reader never sees half), at most every
        ``STATS_EVERY_S``: the whole flight's counts are rewritten each time, so not after every image."""
        import json

        from wing_inspection.core.upstream import written_whole

        if not self._stats_dirty or (not force and time.monotonic() - self._stats_written < STATS_EVERY_S):
            return
        self._stats_dirty, self._stats_written = False, time.monotonic()
        out = Path(self.node_cfg.output_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
            name = "feature_stats.json" if self.shards == 1 else f"feature_stats.{self.node_cfg.shard_index}.json"
            with written_whole(out / name) as tmp:
                tmp.write_text(json.dumps({"extractor": self.cfg.extractor, "matcher": self.cfg.matcher,
                                           "window": self.pairs.window, "retrieval_k": self.pairs.retrieval_k,
                                           "images": dict(self.stats), "images_left_out": self._stats_left_out,
                                           "shard": [self.node_cfg.shard_index, self.shards]}))
        except OSError as err:
            self.get_logger().warning(f"cannot write feature_stats.json into {out}: {err}")

    def destroy_node(self) -> None:
        self._stop.set()
        self._worker.join(timeout=10)
        self._write_stats(force=True)
        self.queue.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """``feature_node --ros-args -r __ns:=/drone1/camera [-p extractor:=sift -p matcher:=mutual_nn]``"""
    return run_node(FeatureNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
