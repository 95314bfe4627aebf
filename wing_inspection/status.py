"""Node status as structured data: each node's ``*/status`` topic (std_msgs/String) carries one JSON object with a
human-readable ``text`` and the figures a launcher or fleet software acts on (e.g. ``registered`` and ``images``
from the pose node, ``all_fused`` from the dense node). No ROS import: the launcher, tests and tools read it."""

from __future__ import annotations

import json
from typing import Any


def status_data(node: str, text: str, **fields: Any) -> str:
    """The ``data`` of a status message: ``{"node": ..., "text": ..., **fields}`` as JSON."""
    return json.dumps({"node": node, "text": text, **fields}, default=float)


def parse_status(data: str) -> dict[str, Any]:
    """A status message's fields (``{"text": data}`` for a plain string, as another publisher may send)."""
    try:
        out = json.loads(data)
    except (ValueError, TypeError):
        return {"text": str(data)}
    return out if isinstance(out, dict) and "text" in out else {"text": str(data)}


def count(value: Any) -> int:
    """A count from a status field or a diagnostic value (a string there): anything that is not a non-negative
    integer, as another publisher on the same topic may send, counts 0."""
    try:
        n = int(value)
    except (TypeError, ValueError):
        return 0
    return n if n >= 0 else 0
