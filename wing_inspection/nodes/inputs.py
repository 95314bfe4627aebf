"""Camera inputs that meet what publishers offer, and QoS every user can override.

A camera driver publishes ``image_raw`` and ``camera_info`` with the sensor-data QoS (best effort, volatile);
``ros2 bag play`` replays whatever the recording offered; our own bag player and calibration node publish
reliable, and the calibration's ``camera_info`` is latched (transient local). One subscription cannot meet all of
them: a reliable reader does not match a best-effort writer, and a volatile reader gets no latched history. So:

- images: one best-effort volatile subscription (it matches every writer) on ``image_raw`` and, with
  ``image_transport`` ``compressed`` or ``auto``, one on ``image_raw/compressed`` (``sensor_msgs/CompressedImage``,
  JPEG or PNG, as image_transport's compressed plugin sends them). In ``auto`` an image that arrives on both
  (a driver with image_transport publishes both) is taken once, by its stamp.
- camera_info: the same best-effort volatile subscription, and a reliable transient-local one (entity id
  ``latched``) that receives a latched message published before this node started.

Every publisher and subscription of the nodes is created with ``QoSOverridingOptions``: its policies can be set at
start-up by the read-only parameters ``qos_overrides.<topic>.<publisher|subscription>[_<id>].<policy>`` (policy:
reliability, durability, history, depth, ...), e.g. in a parameter file under ``/**: ros__parameters:``.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from wing_inspection.nodes.common import best_effort_qos, count_error, reliable_qos

TRANSPORTS = ("auto", "raw", "compressed")


@dataclass(frozen=True)
class CameraInputConfig:
    """How a node takes a camera's images (parameters of every node that reads images)."""

    image_transport: str = field(default="auto", metadata={
        "help": "raw: sensor_msgs/Image on image_raw; compressed: sensor_msgs/CompressedImage (JPEG/PNG) on "
                "image_raw/compressed; auto: both, an image that comes on both taken once"})
    input_depth: int = field(default=50, metadata={
        "help": "history depth of the image subscriptions (messages the middleware keeps for a busy executor)"})

    def __post_init__(self) -> None:
        if self.image_transport not in TRANSPORTS:
            raise ValueError(f"image_transport must be one of {', '.join(TRANSPORTS)}, got {self.image_transport!r}")
        if self.input_depth < 1:
            raise ValueError(f"input_depth must be >= 1, got {self.input_depth}")


@dataclass(frozen=True)
class CameraInfoInputConfig:
    """How a node takes camera_info (parameters of every node that reads it)."""

    latched_camera_info: bool = field(default=True, metadata={
        "help": "also a reliable transient-local camera_info subscription, for a latched camera_info published "
                "before this node started (calibration_node); off when only drivers publish it (best effort), "
                "whose logs then show no incompatible-QoS warning"})


def overridable(entity_id: str | None = None) -> Any:
    """``QoSOverridingOptions`` with the default policies (history, depth, reliability, durability...)."""
    from rclpy.qos_overriding_options import QoSOverridingOptions

    return QoSOverridingOptions.with_default_policies(entity_id=entity_id)


def guarded(node: Any, topic: str, callback: Callable) -> Callable:
    """``callback`` that survives any message: an exception is logged with the topic and the message's stamp,
    counted on the node's ``/diagnostics`` (and so in the report), and the message dropped; the node goes on."""

    def cb(msg: Any) -> None:
        try:
            callback(msg)
        except Exception as err:  # noqa: BLE001 - one message must not take the node down
            try:
                st = msg.header.stamp
                where = f" (stamp {st.sec}.{st.nanosec:09d})"
            except AttributeError:
                where = ""
            count_error(node, f"message on {topic}{where} dropped: {type(err).__name__}: {err}")
    return cb


def subscription(node: Any, cls: Any, topic: str, callback: Callable, qos: Any, entity_id: str | None = None,
                 **kwargs: Any) -> Any:
    """``node.create_subscription`` with QoS overrides by parameter and a callback that survives any message
    (:func:`guarded`)."""
    return node.create_subscription(cls, topic, guarded(node, topic, callback), qos,
                                    qos_overriding_options=overridable(entity_id), **kwargs)


def publisher(node: Any, cls: Any, topic: str, qos: Any, entity_id: str | None = None) -> Any:
    """``node.create_publisher`` with QoS overrides by parameter."""
    return node.create_publisher(cls, topic, qos, qos_overriding_options=overridable(entity_id))


class _Once:
    """Passes an image once when it comes on both transports: a stamp already taken from the other transport is
    skipped (unstamped images, stamp 0, always pass)."""

    def __init__(self, callback: Callable, remember: int = 512) -> None:
        self.callback = callback
        self.seen: dict[str, collections.OrderedDict] = {"raw": collections.OrderedDict(),
                                                         "compressed": collections.OrderedDict()}
        self.remember = remember

    def on(self, transport: str) -> Callable:
        other = "compressed" if transport == "raw" else "raw"

        def cb(msg: Any) -> None:
            st = msg.header.stamp
            key = (st.sec, st.nanosec)
            if key != (0, 0):
                if key in self.seen[other]:
                    return
                mine = self.seen[transport]
                mine[key] = None
                while len(mine) > self.remember:
                    mine.popitem(last=False)
            self.callback(msg)
        return cb


def subscribe_images(node: Any, kit: Any, topic: str, callback: Callable, cfg: CameraInputConfig) -> list[Any]:
    """Subscribe ``callback`` to ``topic`` (raw Image) and/or ``topic/compressed`` (CompressedImage) per
    ``cfg.image_transport``; the callback gets either message type (:func:`~wing_inspection.io.convert.image_msg_to_rgb8`
    decodes both)."""
    once = _Once(callback) if cfg.image_transport == "auto" else None
    subs = []
    if cfg.image_transport in ("raw", "auto"):
        subs.append(subscription(node, kit.cls("sensor_msgs/msg/Image"), topic,
                                 once.on("raw") if once else callback, best_effort_qos(cfg.input_depth)))
    if cfg.image_transport in ("compressed", "auto"):
        subs.append(subscription(node, kit.cls("sensor_msgs/msg/CompressedImage"), f"{topic}/compressed",
                                 once.on("compressed") if once else callback, best_effort_qos(cfg.input_depth)))
    return subs


def subscribe_camera_info(node: Any, kit: Any, topic: str, callback: Callable, latched: bool = True,
                          depth: int = 5) -> list[Any]:
    """Subscribe ``callback`` to ``topic`` (CameraInfo) from any writer, with ``latched`` latched ones published
    earlier too (see the module doc); a latched message can arrive twice, so ``callback`` must be idempotent."""
    cls = kit.cls("sensor_msgs/msg/CameraInfo")
    subs = [subscription(node, cls, topic, callback, best_effort_qos(depth))]
    if latched:
        subs.append(subscription(node, cls, topic, callback, reliable_qos(1, transient_local=True),
                                 entity_id="latched"))
    return subs
