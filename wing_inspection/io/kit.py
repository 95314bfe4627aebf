"""Build messages by field name for either flavour: rclpy classes or rosbags dataclasses.

Conversions in :mod:`wing_inspection.io.convert` describe a message as a plain nested ``dict``
(``{"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam"}, "height": 480, ...}``);
a kit turns that into a real message. Missing fields get their zero default, field names match
case-insensitively (ROS 1 CameraInfo spells ``D K R P``), and big arrays are handed over with as
few copies as each flavour allows.
"""

from __future__ import annotations

import array
import importlib
from typing import Any, Protocol

import numpy as np

_NUMPY_OF_BASE = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
    "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
    "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64,
}
# rclpy spells base types the IDL way.
_RCLPY_TYPECODE = {
    "float": "f", "double": "d", "int8": "b", "uint8": "B", "int16": "h", "uint16": "H",
    "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q",
}


class MessageKit(Protocol):
    """Makes a message of ROS type ``typename`` (``pkg/msg/Name``) from a nested dict."""

    def new(self, typename: str, values: dict[str, Any]) -> Any: ...


def _match(names: list[str], key: str) -> str:
    if key in names:
        return key
    lower = {n.lower(): n for n in names}
    if key.lower() in lower:
        return lower[key.lower()]
    raise KeyError(key)


class RosbagsKit:
    """Builds rosbags dataclasses from a :class:`rosbags.typesys.store.Typestore`."""

    def __init__(self, store: Any, lenient: bool = False) -> None:
        self.store = store
        self.lenient = lenient  # drop fields the target type lacks (ROS 1 ``seq`` going to ROS 2)

    def new(self, typename: str, values: dict[str, Any]) -> Any:
        _, fields = self.store.fielddefs[typename]
        names = [f[0] for f in fields]
        given = {}
        for key, value in values.items():
            try:
                given[_match(names, key)] = value
            except KeyError:
                if self.lenient:
                    continue
                raise KeyError(f"{typename} has no field {key!r} (fields: {', '.join(names)})") from None
        kwargs = {}
        for name, desc in fields:
            kwargs[name] = self._value(desc, given[name]) if name in given else self._default(desc)
        return self.store.types[typename](**kwargs)

    def _value(self, desc: tuple, value: Any) -> Any:
        nodetype, detail = desc
        kind = int(nodetype)
        if kind == 2:  # NAME: nested message
            return self.new(detail, value) if isinstance(value, dict) else value
        if kind in (3, 4):  # ARRAY / SEQUENCE
            (subtype, subdetail), _count = detail
            if int(subtype) == 1 and subdetail[0] != "string":
                dtype = _NUMPY_OF_BASE[subdetail[0]]
                if isinstance(value, (bytes, bytearray, memoryview)):
                    return np.frombuffer(value, dtype=dtype)
                return np.ascontiguousarray(value, dtype=dtype).reshape(-1)
            return [self._value((subtype, subdetail), v) for v in value]
        return value

    def _default(self, desc: tuple) -> Any:
        nodetype, detail = desc
        kind = int(nodetype)
        if kind == 1:
            base = detail[0]
            return "" if base == "string" else (False if base == "bool" else (0.0 if base.startswith("float") else 0))
        if kind == 2:
            return self.new(detail, {})
        (subtype, subdetail), count = detail
        if int(subtype) == 1 and subdetail[0] != "string":
            return np.zeros(count if kind == 3 else 0, dtype=_NUMPY_OF_BASE[subdetail[0]])
        return [self._default((subtype, subdetail)) for _ in range(count if kind == 3 else 0)]


class RclpyKit:
    """Builds rclpy message objects (imports the generated Python classes lazily)."""

    def __init__(self) -> None:
        self._classes: dict[str, type] = {}

    def cls(self, typename: str) -> type:
        """Message class of ``pkg/msg/Name`` or ``pkg/Name``."""
        if typename not in self._classes:
            parts = typename.split("/")
            pkg, name = parts[0], parts[-1]
            self._classes[typename] = getattr(importlib.import_module(f"{pkg}.msg"), name)
        return self._classes[typename]

    def new(self, typename: str, values: dict[str, Any]) -> Any:
        cls = self.cls(typename)
        msg = cls()
        types = cls._fields_and_field_types  # type: ignore[attr-defined]
        names = list(types)
        for key, value in values.items():
            name = _match(names, key)
            setattr(msg, name, self._value(types[name], value))
        return msg

    def _value(self, ftype: str, value: Any) -> Any:
        if isinstance(value, dict):
            return self.new(ftype, value)
        if ftype.startswith("sequence<") and ftype.endswith(">"):
            inner = ftype[len("sequence<"):-1].split(",")[0]
            if "/" in inner:
                return [self.new(inner, v) if isinstance(v, dict) else v for v in value]
            if inner in ("uint8", "octet", "byte") and isinstance(value, np.ndarray):
                # bytes is the cheapest hand-over (one copy in tobytes, one in the setter)
                return np.ascontiguousarray(value, dtype=np.uint8).tobytes()
            code = _RCLPY_TYPECODE.get(inner)
            if code and isinstance(value, np.ndarray):
                out = array.array(code)
                out.frombytes(np.ascontiguousarray(value, dtype=np.dtype(code)).tobytes())
                return out
            return value
        if "[" in ftype and isinstance(value, (list, tuple)):
            return np.asarray(value)
        return value


def get_field(msg: Any, name: str) -> Any:
    """Field ``name`` of a message of either flavour, ROS 1 upper-case spellings included."""
    try:
        return getattr(msg, name)
    except AttributeError:
        try:
            return getattr(msg, name.upper())
        except AttributeError:
            raise AttributeError(f"{type(msg).__name__} has no field {name!r}") from None


def as_bytes_view(data: Any) -> np.ndarray:
    """Zero-copy uint8 view of a message's ``data`` (bytes, array.array, list or numpy array)."""
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview, array.array)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8)


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a builtin_interfaces/Time of either flavour."""
    return int(get_field(stamp, "sec")) * 1_000_000_000 + int(get_field(stamp, "nanosec"))


def header_dict(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """``std_msgs/Header`` as a dict for :class:`MessageKit`."""
    return {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
            "frame_id": frame_id}
