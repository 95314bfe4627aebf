"""What is in a bag: topics, types, counts, rates, image sizes, which cameras have camera_info."""

from __future__ import annotations

from typing import Any

from wing_inspection.io.bag import CAMERA_INFO_TYPE, IMAGE_TYPES, BagReader
from wing_inspection.io.convert import MessageConversionError, image_msg_to_rgb8


def camera_info_topic_for(image_topic: str) -> str:
    """``/drone1/camera/image_raw`` -> ``/drone1/camera/camera_info`` (image_transport's convention)."""
    base = image_topic.rsplit("/", 1)[0]
    if base.endswith("/compressed") or image_topic.endswith("/compressed"):
        base = image_topic.rsplit("/", 2)[0]
    return f"{base}/camera_info"


def drone_of(topic: str) -> str:
    """The drone (first namespace) a topic belongs to: ``/drone1/camera/image_raw`` -> ``drone1``."""
    return topic.strip("/").split("/")[0]


def bag_summary(reader: BagReader) -> dict[str, Any]:
    """One JSON-ready dict: ``{"bag", "duration_s", "message_count", "damage", "topics": [...], "cameras": [...]}``.

    Each topic: ``{name, type, count, rate_hz, start_s, end_s}`` plus ``width, height, encoding`` for images
    (from the first message).
    """
    topics = reader.topics()
    firsts: dict[str, Any] = {}
    wanted = {t.name for t in topics if t.type in IMAGE_TYPES and t.count > 0}
    for topic, typ, _t, raw in reader.raw_messages(wanted or None):
        if topic in wanted and topic not in firsts:
            firsts[topic] = reader.deserialize(raw, typ, topic)
            if len(firsts) == len(wanted):
                break
    out_topics = []
    for t in topics:
        entry: dict[str, Any] = {"name": t.name, "type": t.type, "count": t.count,
                                 "rate_hz": round(t.rate_hz, 3), "start_s": t.start_ns / 1e9,
                                 "end_s": t.end_ns / 1e9}
        msg = firsts.get(t.name)
        if msg is not None:
            try:
                rgb = image_msg_to_rgb8(msg)
                entry.update(width=int(rgb.shape[1]), height=int(rgb.shape[0]))
            except MessageConversionError as err:
                entry["error"] = str(err)
            entry["encoding"] = str(getattr(msg, "encoding", "") or getattr(msg, "format", ""))
        out_topics.append(entry)
    names = {t.name for t in topics if t.type == CAMERA_INFO_TYPE}
    cameras = [{"image_topic": t.name,
                "camera_info_topic": camera_info_topic_for(t.name) if camera_info_topic_for(t.name) in names else None}
               for t in topics if t.type in IMAGE_TYPES]
    counted = [t for t in topics if t.count]
    start = min((t.start_ns for t in counted), default=0)
    end = max((t.end_ns for t in counted), default=0)
    return {"bag": str(reader.path), "duration_s": (end - start) / 1e9,
            "message_count": sum(t.count for t in topics), "damage": reader.damage,
            "topics": out_topics, "cameras": cameras}


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable table of :func:`bag_summary`."""
    lines = [f"bag:       {summary['bag']}",
             f"duration:  {summary['duration_s']:.2f} s, {summary['message_count']} messages"]
    if summary["damage"]:
        lines.append(f"WARNING:   {summary['damage']}")
    width = max([len(t["name"]) for t in summary["topics"]] + [5])
    lines.append(f"{'topic':<{width}}  {'type':<34} {'count':>6} {'rate Hz':>8}  image")
    for t in summary["topics"]:
        img = f"{t['width']}x{t['height']} {t['encoding']}" if "width" in t else t.get("error", "")
        lines.append(f"{t['name']:<{width}}  {t['type']:<34} {t['count']:>6} {t['rate_hz']:>8.2f}  {img}")
    for cam in summary["cameras"]:
        info = cam["camera_info_topic"] or "MISSING (no camera_info beside it: calibrate or pass --camera-info)"
        lines.append(f"camera {cam['image_topic']}: camera_info {info}")
    return "\n".join(lines)
