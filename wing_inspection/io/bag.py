"""Read and write ROS 1 ``.bag`` and ROS 2 ``.db3`` / ``.mcap`` bags with rosbags.

Reading: :class:`BagReader` gives topics with counts and rates, messages in time order across
topics, and decoded images; every failure (missing, corrupt or truncated bag, unknown encoding,
absent topic) is a :class:`BagError` naming the file or topic and what was expected. A truncated
MCAP file (a recorder killed mid-flight) is recovered: every complete message before the damage is
still read, and :attr:`BagReader.damage` says what was lost.

Writing: :class:`BagWriter` writes ``mcap`` (default), ``db3`` or ROS 1 ``bag``; build messages with
its :attr:`BagWriter.kit` so they have the flavour of the target format.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_types_from_msg
from rosbags.typesys.store import Typestore

from wing_inspection.errors import WingInspectionError
from wing_inspection.io.convert import MessageConversionError, image_msg_to_rgb8
from wing_inspection.io.kit import RosbagsKit, stamp_to_ns
from wing_inspection.io.typestore import typestore

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
FORMATS = ("mcap", "db3", "bag")


class BagError(WingInspectionError):
    """A bag cannot be read or written as asked; the message names the file/topic."""


@dataclass
class TopicInfo:
    """One topic of a bag."""

    name: str
    type: str
    count: int
    start_ns: int = 0
    end_ns: int = 0

    @property
    def rate_hz(self) -> float:
        """Mean message rate over the topic's own time span (0 for fewer than 2 messages)."""
        span = (self.end_ns - self.start_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass
class BagMessage:
    """A message as read: ``log_time_ns`` is the bag's record time, ``msg`` the deserialised message."""

    topic: str
    type: str
    log_time_ns: int
    msg: Any
    raw: bytes = field(repr=False, default=b"")

    @property
    def stamp_ns(self) -> int:
        """``header.stamp`` when the message has one, else the record time."""
        header = getattr(self.msg, "header", None)
        return stamp_to_ns(header.stamp) if header is not None else self.log_time_ns


def _ros2_store_of(path: Path) -> bool:
    return not (path.suffix == ".bag" and path.is_file())


class BagReader:
    """Context manager over one bag (a ROS 2 bag folder, a bare ``.mcap``/``.db3`` file, or a ROS 1 ``.bag``)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.is_ros1 = not _ros2_store_of(self.path)
        self.damage: str | None = None
        self._reader: AnyReader | None = None
        self._recovered: _McapRecovery | None = None
        self._topics: list[TopicInfo] | None = None  # counting needs a pass over the bag: do it once
        if not self.path.exists():
            raise BagError(f"bag not found: {self.path}")

    # -- opening ---------------------------------------------------------------------------
    def __enter__(self) -> BagReader:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        store = typestore(ros1=self.is_ros1)
        try:
            self._reader = AnyReader([self.path], default_typestore=store)
            self._reader.open()
        except Exception as err:  # rosbags raises several classes; all mean "unreadable"
            self._reader = None
            mcap = self._mcap_file()
            if mcap is None:
                raise BagError(f"cannot read bag {self.path}: {err} "
                               f"(expected a ROS 1 .bag, or a ROS 2 bag folder / .mcap / .db3 file)") from err
            try:
                self._recovered = _McapRecovery(mcap, store)
            except BagError:
                raise
            except Exception as err2:  # the scanner keeps what came before damage; anything else is unreadable
                raise BagError(f"cannot read bag {self.path}: {err}; recovery failed: {type(err2).__name__}: "
                               f"{err2}") from err2
            if not self._recovered.messages and not self._recovered.channels:
                raise BagError(f"cannot read bag {self.path}: {err}; no message could be recovered") from err
            self.damage = (f"{mcap.name} is damaged ({err}); recovered {len(self._recovered.messages)} "
                           f"complete messages before {self._recovered.stopped}")
            log.warning("%s", self.damage)

    def _mcap_file(self) -> Path | None:
        if self.path.is_file() and self.path.suffix == ".mcap":
            return self.path
        if self.path.is_dir():
            found = sorted(self.path.glob("*.mcap"))
            return found[0] if found else None
        return None

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    # -- content ---------------------------------------------------------------------------
    def topics(self) -> list[TopicInfo]:
        """Topics sorted by name, with counts and time spans (one pass over the bag, then cached)."""
        if self._topics is not None:
            return self._topics
        infos: dict[str, TopicInfo] = {}
        for m in self._iter_raw(None):
            info = infos.get(m[0])
            if info is None:
                infos[m[0]] = TopicInfo(m[0], m[1], 1, m[2], m[2])
            else:
                info.count += 1
                info.start_ns = min(info.start_ns, m[2])
                info.end_ns = max(info.end_ns, m[2])
        for name, typ in self._connections():
            infos.setdefault(name, TopicInfo(name, typ, 0))
        self._topics = sorted(infos.values(), key=lambda t: t.name)
        return self._topics

    def _connections(self) -> list[tuple[str, str]]:
        if self._reader is not None:
            return [(c.topic, c.msgtype) for c in self._reader.connections]
        assert self._recovered is not None
        return [(topic, typ) for topic, typ in self._recovered.channels.values()]

    def _check_topics(self, topics: Iterable[str] | None) -> set[str] | None:
        if topics is None:
            return None
        wanted = set(topics)
        have = {name for name, _ in self._connections()}
        missing = sorted(wanted - have)
        if missing:
            raise BagError(f"topic(s) {', '.join(missing)} not in bag {self.path}; it has: "
                           + (", ".join(sorted(have)) or "no topics"))
        return wanted

    def _iter_raw(self, topics: set[str] | None) -> Iterator[tuple[str, str, int, bytes]]:
        if self._reader is None and self._recovered is None:
            raise BagError(f"bag {self.path} is not open (use it as a context manager)")
        if self._recovered is not None:
            for topic, typ, t, raw in self._recovered.messages:
                if topics is None or topic in topics:
                    yield topic, typ, t, raw
            return
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        try:
            for conn, t, raw in self._reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, t, raw
        except Exception as err:
            raise BagError(f"bag {self.path} is corrupt: {err}") from err

    def deserialize(self, raw: bytes, typ: str, topic: str = "") -> Any:
        """Message object (rosbags dataclass) from the raw bytes of a record."""
        try:
            if self._reader is not None:
                return self._reader.deserialize(raw, typ)
            assert self._recovered is not None
            return self._recovered.store.deserialize_cdr(raw, typ)
        except Exception as err:
            raise BagError(f"cannot decode a {typ} message on {topic or '?'} in {self.path}: {err}") from err

    def messages(self, topics: Iterable[str] | None = None, *, keep_raw: bool = False) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in record-time order across topics."""
        wanted = self._check_topics(topics)
        for topic, typ, t, raw in self._iter_raw(wanted):
            yield BagMessage(topic, typ, t, self.deserialize(raw, typ, topic), raw if keep_raw else b"")

    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """``(topic, type, log_time_ns, raw)`` in time order; raw is CDR for ROS 2 bags, ROS 1 wire format otherwise."""
        yield from self._iter_raw(self._check_topics(topics))

    def image_topics(self) -> list[str]:
        """Topics carrying Image or CompressedImage (from the connections: no pass over the messages)."""
        return sorted({name for name, typ in self._connections() if typ in IMAGE_TYPES})

    def images(self, topic: str) -> Iterator[tuple[int, np.ndarray]]:
        """``(header stamp ns, RGB [H x W x 3] uint8)`` for each image of ``topic``."""
        for m in self.messages([topic]):
            if m.type not in IMAGE_TYPES:
                raise BagError(f"topic {topic} in {self.path} carries {m.type}, not an image")
            try:
                yield m.stamp_ns, image_msg_to_rgb8(m.msg)
            except MessageConversionError as err:
                raise BagError(f"image at {m.stamp_ns} ns on {topic} in {self.path}: {err}") from err


class _McapRecovery:
    """Reads a damaged MCAP record by record, keeping every complete message before the damage.

    rosbags needs the footer and summary, which a recorder killed mid-write never writes; the
    ``mcap`` library's stream reader drops a whole chunk when it is cut. Here a cut chunk is
    decompressed as far as its bytes go and its complete message records are kept.
    """

    def __init__(self, path: Path, store: Typestore) -> None:
        self.path = path
        self.store = store
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, str]] = {}
        self.messages: list[tuple[str, str, int, bytes]] = []
        self.stopped = "end of file"
        import mmap

        with open(path, "rb") as f:   # mapped, not read: a flight's file can exceed memory
            try:
                mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except ValueError as err:   # an empty file cannot be mapped
                raise BagError(f"{path} is empty") from err
        try:
            view = memoryview(mapped)
            try:
                if bytes(view[:8]) != b"\x89MCAP0\r\n":
                    raise BagError(f"{path} is not an MCAP file (bad magic)")
                self._scan(view, 8, top=True)
            finally:
                view.release()
        finally:
            mapped.close()
        self.messages.sort(key=lambda m: m[2])
        self._register_types()

    def _scan(self, buf: memoryview, pos: int, top: bool) -> None:
        end = len(buf)
        while pos < end:
            if pos + 9 > end:
                self.stopped = f"a cut record header at byte {pos}"
                return
            op = buf[pos]
            (length,) = struct.unpack_from("<Q", buf, pos + 1)
            body_start = pos + 9
            if body_start + length > end:
                if op == 0x06 and top:
                    self._chunk(buf[body_start:end], partial=True)
                self.stopped = f"a cut record (op 0x{op:02x}) at byte {pos}"
                return
            body = buf[body_start:body_start + length]
            try:
                done = self._record(op, body, top)
            except (struct.error, UnicodeDecodeError, ValueError, IndexError) as err:
                self.stopped = f"a malformed record (op 0x{op:02x}) at byte {pos}: {err}"
                return
            if done:
                return
            pos = body_start + length

    def _record(self, op: int, body: memoryview, top: bool) -> bool:
        """Take one record; True at the footer."""
        if op == 0x03:
            sid, = struct.unpack_from("<H", body, 0)
            name, p = _mcap_str(body, 2)
            enc, p = _mcap_str(body, p)
            (dlen,) = struct.unpack_from("<I", body, p)
            self.schemas[sid] = (name, enc, bytes(body[p + 4:p + 4 + dlen]))
        elif op == 0x04:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = _mcap_str(body, 4)
            self.channels[cid] = (topic, self.schemas.get(sid, ("", "", b""))[0])
        elif op == 0x05:
            cid, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
            if cid in self.channels:
                topic, typ = self.channels[cid]
                self.messages.append((topic, typ, log_time, bytes(body[22:])))
        elif op == 0x06 and top:
            self._chunk(body, partial=False)
        elif op == 0x02:  # footer
            return True
        return False

    def _chunk(self, body: memoryview, partial: bool) -> None:
        """The records of a chunk (``partial``: cut by the end of the file): as far as they decompress and parse."""
        if len(body) < 32:
            return
        comp, p = _mcap_str(body, 28)
        if p + 8 > len(body):
            return
        (clen,) = struct.unpack_from("<Q", body, p)
        payload = bytes(body[p + 8:p + 8 + clen])
        try:
            if comp == "":
                records = payload
            elif comp == "zstd":
                try:
                    from compression import zstd  # type: ignore[import-not-found]
                except ImportError:
                    from backports import zstd  # type: ignore[no-redef]
                records = zstd.ZstdDecompressor().decompress(payload)
            elif comp == "lz4":
                import lz4.frame  # type: ignore[import-untyped]
                records = lz4.frame.LZ4FrameDecompressor().decompress(payload)
            else:
                return
        except Exception:  # a cut compressed stream: keep what came before
            return
        self._scan(memoryview(records), 0, top=False)

    def _register_types(self) -> None:
        for name, enc, data in self.schemas.values():
            if name and name not in self.store.fielddefs and enc == "ros2msg":
                try:
                    self.store.register(get_types_from_msg(data.decode(), name))
                except Exception as err:
                    log.warning("cannot parse schema of %s in %s: %s", name, self.path, err)


def _mcap_str(buf: memoryview, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


class BagWriter:
    """Writes messages into a new bag: ``mcap`` (default) or ``db3`` folder, or a ROS 1 ``.bag`` file.

    Build messages with :attr:`kit` (``numpy_to_image(arr, "rgb8", writer.kit, ...)``) so they have
    the flavour of the format; ROS 2-flavoured rosbags messages are accepted for ROS 1 bags too.
    """

    def __init__(self, path: str | Path, fmt: str = "mcap") -> None:
        if fmt not in FORMATS:
            raise BagError(f"unknown bag format {fmt!r}; expected one of {', '.join(FORMATS)}")
        self.path = Path(path)
        self.fmt = fmt
        self.store = typestore(ros1=fmt == "bag")
        self.kit = RosbagsKit(self.store)
        self._lenient = RosbagsKit(self.store, lenient=True)
        self._conns: dict[str, Any] = {}
        if self.path.exists():
            raise BagError(f"refusing to overwrite existing {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "bag":
            from rosbags.rosbag1 import Writer as Writer1
            self._writer = Writer1(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self.path, version=9, storage_plugin=plugin)
        self._writer.open()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, topic: str, typename: str, msg: Any, log_time_ns: int) -> None:
        """Append ``msg`` (rosbags message or nested dict) of ROS type ``typename`` at ``log_time_ns``."""
        if isinstance(msg, dict):
            msg = self._lenient.new(typename, msg)
        elif type(msg) is not self.store.types[typename]:
            # e.g. a ROS 2-flavoured message into a ROS 1 bag: rebuild by field name
            msg = self._lenient.new(typename, to_dict(msg))
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, typename, typestore=self.store)
            self._conns[topic] = conn
        data = self.store.serialize_ros1(msg, typename) if self.fmt == "bag" else self.store.serialize_cdr(msg, typename)
        self._writer.write(conn, int(log_time_ns), data)

    def write_raw(self, topic: str, typename: str, raw: bytes, log_time_ns: int,
                  qos: Callable[[], Sequence[Any]] | None = None) -> None:
        """Append an already serialised message (CDR for ROS 2 formats). ``qos()``, called once per topic, gives the
        publishers' offered QoS (rosbags ``Qos``) to record with the topic, so ``ros2 bag play`` offers the same
        (a latched topic is replayed latched)."""
        conn = self._conns.get(topic)
        if conn is None:
            extra = {"offered_qos_profiles": list(qos())} if qos is not None and self.fmt != "bag" else {}
            conn = self._writer.add_connection(topic, typename, typestore=self.store, **extra)
            self._conns[topic] = conn
        self._writer.write(conn, int(log_time_ns), raw)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def to_dict(msg: Any) -> Any:
    """Nested dict of a rosbags dataclass (arrays kept as numpy), for re-building in another flavour."""
    fields = getattr(msg, "__dataclass_fields__", None)
    if fields is None:
        if isinstance(msg, list):
            return [to_dict(m) for m in msg]
        return msg
    return {name: to_dict(getattr(msg, name)) for name in fields if name != "__msgtype__"}
