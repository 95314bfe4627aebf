"""What the bag player does, without ROS: which topics, under which names, at which times, as CDR."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from wing_inspection.io.bag import CAMERA_INFO_TYPE, IMAGE_TYPES, BagError, BagReader, to_dict
from wing_inspection.io.kit import RosbagsKit
from wing_inspection.io.typestore import typestore


@dataclass(frozen=True)
class PlayerConfig:
    """Parameters of ``bag_player`` (node) and ``wing-inspect play`` (CLI)."""

    bag: str = field(default="", metadata={"help": "bag to play: ROS 2 folder, .mcap, .db3 or ROS 1 .bag"})
    topics: tuple[str, ...] = field(default=(), metadata={
        "help": "topics to play; empty: every Image, CompressedImage and CameraInfo topic"})
    namespace: str = field(default="", metadata={
        "help": "publish under this namespace: '/drone2' turns /camera/image_raw into /drone2/camera/image_raw"})
    remap: tuple[str, ...] = field(default=(), metadata={"help": "explicit renames 'FROM:=TO' (applied first)"})
    rate: float = field(default=1.0, metadata={
        "help": "playback speed: 1 recorded rate, 2 twice as fast; 0 as fast as subscribers keep up"})
    reliable: bool = field(default=True, metadata={"help": "RELIABLE QoS (no drops); false: BEST_EFFORT"})
    depth: int = field(default=50, metadata={"help": "publisher history depth (messages in flight)"})
    wait_for_subscribers: int = field(default=1, metadata={
        "help": "start only when every played topic has this many subscribers (0: start at once)"})
    latched_subscribers: int = field(default=0, metadata={
        "help": "camera_info topics (latched) wait for this many subscribers: a latched sample leaves with the player, "
                "so a subscriber matched after the player exits never gets it"})
    wait_timeout_s: float = field(default=30.0, metadata={"help": "give up waiting for subscribers after this"})
    ack_timeout_s: float = field(default=10.0, metadata={
        "help": "reliable mode: warn when subscribers have not acknowledged within this (the player keeps waiting: "
                "leaving earlier would lose the samples in flight)"})
    exit_when_done: bool = field(default=True, metadata={"help": "exit (code 0) once the bag has been played"})


def map_topic(name: str, config: PlayerConfig) -> str:
    """The published name of bag topic ``name`` under ``config.remap`` and ``config.namespace``."""
    for rule in config.remap:
        src, sep, dst = rule.partition(":=")
        if not sep:
            raise BagError(f"remap rule {rule!r} must look like FROM:=TO")
        if src == name:
            return dst
    if config.namespace:
        return "/" + "/".join(p for p in (config.namespace.strip("/"), name.strip("/")) if p)
    return name


def playable_topics(reader: BagReader, config: PlayerConfig) -> dict[str, str]:
    """``{bag topic: type}`` that the player will publish."""
    infos = {t.name: t.type for t in reader.topics()}
    if config.topics:
        missing = [t for t in config.topics if t not in infos]
        if missing:
            raise BagError(f"topic(s) {', '.join(missing)} not in bag {reader.path}; it has: {', '.join(sorted(infos))}")
        return {t: infos[t] for t in config.topics}
    chosen = {t: typ for t, typ in infos.items() if typ in IMAGE_TYPES or typ == CAMERA_INFO_TYPE}
    if not chosen:
        raise BagError(f"bag {reader.path} has no image or camera_info topic; name topics explicitly")
    return chosen


def cdr_messages(reader: BagReader, topics: dict[str, str]) -> Iterator[tuple[str, str, int, bytes]]:
    """``(bag topic, type, log_time_ns, CDR bytes)`` in time order; ROS 1 messages are rebuilt as ROS 2."""
    if not reader.is_ros1:
        yield from reader.raw_messages(topics)
        return
    ros2 = typestore()
    kit = RosbagsKit(ros2, lenient=True)
    for m in reader.messages(topics):
        yield m.topic, m.type, m.log_time_ns, bytes(ros2.serialize_cdr(kit.new(m.type, to_dict(m.msg)), m.type))
