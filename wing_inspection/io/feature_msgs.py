"""wing_inspection_msgs/Features and Matches <-> core Features/Matches (rclpy or rosbags messages)."""

from __future__ import annotations

from typing import Any

import numpy as np

from wing_inspection.core.features import Features, Matches
from wing_inspection.io.convert import MessageConversionError
from wing_inspection.io.kit import MessageKit, header_dict, stamp_to_ns


def _floats(values: Any) -> np.ndarray:
    if isinstance(values, np.ndarray):
        return values.astype(np.float32, copy=False)
    return np.frombuffer(values, dtype=np.float32) if not isinstance(values, list) else np.asarray(values, np.float32)


def features_to_msg(f: Features, kit: MessageKit, *, image_id: str, stamp_ns: int, frame_id: str = "") -> Any:
    """Features message; keypoints/descriptors flattened row-major."""
    return kit.new("wing_inspection_msgs/msg/Features", {
        "header": header_dict(stamp_ns, frame_id), "image_id": image_id, "extractor": f.extractor,
        "image_width": int(f.image_size[0]), "image_height": int(f.image_size[1]),
        "keypoints": np.ascontiguousarray(f.keypoints, np.float32).reshape(-1),
        "scores": np.ascontiguousarray(f.scores, np.float32), "descriptor_dim": f.dim,
        "descriptors": np.ascontiguousarray(f.descriptors, np.float32).reshape(-1)})


def msg_to_features(msg: Any) -> tuple[str, int, Features]:
    """``(image_id, stamp_ns, Features)`` of a Features message; inconsistent sizes are refused."""
    kp = _floats(msg.keypoints)
    scores = _floats(msg.scores)
    dim = int(msg.descriptor_dim)
    desc = _floats(msg.descriptors)
    n = len(scores)
    if kp.size != 2 * n or (dim and desc.size != n * dim) or (not dim and desc.size):
        raise MessageConversionError(f"Features {msg.image_id!r}: {kp.size // 2} keypoints, {n} scores, "
                                     f"{desc.size} descriptor values of dim {dim} do not agree")
    if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(scores)) and np.all(np.isfinite(desc))):
        raise MessageConversionError(f"Features {msg.image_id!r}: NaN or infinite keypoints, scores or descriptors")
    if not str(msg.image_id):
        raise MessageConversionError("Features without an image_id")
    feats = Features(kp.reshape(n, 2).copy(), scores.copy(), desc.reshape(n, max(dim, 0)).copy(),
                     (int(msg.image_width), int(msg.image_height)), str(msg.extractor))
    return str(msg.image_id), stamp_to_ns(msg.header.stamp), feats


def matches_to_msg(m: Matches, kit: MessageKit, *, image_id0: str, image_id1: str, stamp0_ns: int, stamp1_ns: int,
                   matcher: str, frame_id: str = "") -> Any:
    def t(ns: int) -> dict:
        return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}

    return kit.new("wing_inspection_msgs/msg/Matches", {
        "header": header_dict(max(stamp0_ns, stamp1_ns), frame_id), "image_id0": image_id0, "image_id1": image_id1,
        "stamp0": t(stamp0_ns), "stamp1": t(stamp1_ns), "matcher": matcher,
        "indices": np.ascontiguousarray(m.indices, np.uint32).reshape(-1),
        "scores": np.ascontiguousarray(m.scores, np.float32)})


def msg_to_matches(msg: Any) -> tuple[str, str, Matches]:
    idx = msg.indices
    idx = idx.astype(np.int64) if isinstance(idx, np.ndarray) else np.frombuffer(idx, np.uint32).astype(np.int64)
    scores = _floats(msg.scores)
    if idx.size != 2 * scores.size:
        raise MessageConversionError(f"Matches {msg.image_id0}-{msg.image_id1}: {idx.size} indices for {scores.size} scores")
    if not str(msg.image_id0) or not str(msg.image_id1) or msg.image_id0 == msg.image_id1:
        raise MessageConversionError(f"Matches need two different image ids, got {msg.image_id0!r}, {msg.image_id1!r}")
    return str(msg.image_id0), str(msg.image_id1), Matches(idx.reshape(-1, 2), scores.copy())
