"""What every node shares: the Fast DDS environment, parameters from config dataclasses, QoS, main()."""

from __future__ import annotations

import dataclasses
import faulthandler
import os
import signal
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from wing_inspection.paths import config_file

C = TypeVar("C")


def configure_ros_environment() -> None:
    """Point Fast DDS at our big-segment profile unless the user chose one; call before ``rclpy.init``.

    Without it best-effort images above ~512 KiB are silently dropped (shared/design/ROS_WHEELS.md).
    Discovery stays on this machine unless the user set a range or a discovery server (``ROS_DISCOVERY_SERVER``,
    ``wing-inspect discovery``: a graph over several hosts).
    """
    if not os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(config_file("fastdds.xml"))
    if not os.environ.get("ROS_DISCOVERY_SERVER"):
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def declare_config(node: Any, cls: type[C]) -> C:
    """Declare one ROS parameter per field of the config dataclass ``cls`` and return the values."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.parameter import Parameter

    values = {}
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        descriptor = ParameterDescriptor(description=f.metadata.get("help", ""))
        if isinstance(default, tuple):
            kind = Parameter.Type.STRING_ARRAY if not default or isinstance(default[0], str) else (
                Parameter.Type.DOUBLE_ARRAY if isinstance(default[0], float) else Parameter.Type.INTEGER_ARRAY)
            param = node.declare_parameter(f.name, list(default) if default else kind, descriptor)
            value = param.value
            values[f.name] = tuple(value) if value is not None else ()
        else:
            values[f.name] = node.declare_parameter(f.name, default, descriptor).value
    return cls(**values)


def reliable_qos(depth: int = 10, transient_local: bool = False) -> Any:
    """RELIABLE, KEEP_LAST ``depth``; TRANSIENT_LOCAL for latched topics (camera_info, clouds)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE)


def best_effort_qos(depth: int = 5) -> Any:
    """BEST_EFFORT, VOLATILE, KEEP_LAST ``depth`` (the sensor-data profile). As a subscription it matches every
    writer: reliable and best effort, volatile and transient local."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


SHUTDOWN_WATCHDOG_S = 30.0


def run_node(factory: Callable[[], Any], args: list[str] | None = None,
             after_spin: Callable[[Any], int] | None = None, multi_threaded: bool = False) -> int:
    """Standard node main: init, spin until shutdown or Ctrl-C, destroy, shutdown. Returns an exit code.

    ``factory`` builds the node; a :class:`~wing_inspection.errors.WingInspectionError` raised there
    (bad bag, bad parameter) is reported in one line and gives exit code 2. ``after_spin`` (the node's last
    work, e.g. a final report) runs before the node is destroyed. ``multi_threaded``: a MultiThreadedExecutor, for
    a node whose callbacks block (an action server's execute callback).

    Shutdown is bounded. Once ``after_spin`` is done the node's work is complete; if destroying the node and
    shutting rclpy down then take longer than :data:`SHUTDOWN_WATCHDOG_S`, every thread's stack goes to stderr
    with a warning and the process leaves with the exit code it had (a thread that needs the GIL); should a
    native call hold the GIL, a C-level timer 15 s later writes the stacks and exits with code 1. Run as a
    program (``args`` is None, the console scripts), the process leaves with ``os._exit`` once stdout and
    stderr are flushed: the interpreter's own teardown of DDS, torch and OpenMP threads has nothing left to do
    and is where a stuck native thread would hold the exit.
    """
    import threading
    import time

    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from wing_inspection.errors import WingInspectionError

    configure_ros_environment()
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID` prints every thread's stack: how to see where a node hangs
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    # SIGINT/SIGTERM only set a flag that the spin loop polls. rclpy's own handler shuts the context down from
    # a signal-handling thread that can deadlock with a worker thread that is logging at that moment (seen
    # here: a node kept spinning after SIGTERM; rclcpp issue 2982 has the same lock-in-handler pattern).
    stop = threading.Event()

    def on_signal(signum, frame) -> None:  # noqa: ARG001
        stop.set()

    as_program = args is None
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    code = 0
    try:
        node = factory()
        # a library the node loaded may have taken SIGTERM over (pycolmap's glog failure handler aborts the
        # process on it: no shutdown, no last outputs written): ours again
        for sig in previous:
            signal.signal(sig, on_signal)
        ensure_diagnostics(node)   # before the refusal: creating its publisher declares QoS parameters
        refuse_parameter_changes(node)
        # callbacks only store messages and wake each node's worker thread, so one executor thread is enough;
        # the multi-threaded executor's pool could keep a node alive after SIGTERM (rclpy issues 893, 1724)
        executor = MultiThreadedExecutor(num_threads=4) if multi_threaded else SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except WingInspectionError as err:
        print(f"error: {err}", file=sys.stderr)
        code = 2
    finally:
        if node is not None and after_spin is not None:
            code = code or after_spin(node)
        t0 = time.monotonic()
        done = threading.Event()

        def watchdog(exit_code: int) -> None:
            if done.wait(SHUTDOWN_WATCHDOG_S):
                return
            print(f"warning: shutdown stuck for {SHUTDOWN_WATCHDOG_S:.0f} s after the node's work was done; "
                  "every thread's stack follows, then the process exits", file=sys.stderr, flush=True)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            sys.stderr.flush()
            os._exit(exit_code)

        threading.Thread(target=watchdog, args=(code,), name="shutdown-watchdog", daemon=True).start()
        faulthandler.dump_traceback_later(SHUTDOWN_WATCHDOG_S + 15.0, exit=True)
        try:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            done.set()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        took = time.monotonic() - t0
        if took > 5.0:
            print(f"shutdown took {took:.1f} s (node destroyed, rclpy shut down)", file=sys.stderr)
        if not as_program:
            faulthandler.cancel_dump_traceback_later()
    if as_program:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def count_error(node: Any, text: str) -> None:
    """Log ``text`` as an error of ``node`` and count it on its ``/diagnostics`` (and so in the report)."""
    node.get_logger().error(text)
    diag = getattr(node, "diagnostics", None)
    if diag is not None:
        diag.error(text)


def ensure_diagnostics(node: Any) -> None:
    """Give a node without its own :class:`Diagnostics` one (``<node>: node``), so the messages it had to drop are
    counted on ``/diagnostics`` like everyone's."""
    if getattr(node, "diagnostics", None) is None:
        node.diagnostics = Diagnostics(node, "node", lambda: (0, "running", {}))


def refuse_parameter_changes(node: Any) -> None:
    """``ros2 param set`` on a running node is refused with the reason: the nodes read their parameters once, when
    they start (call after every parameter is declared: declaring runs the same callbacks)."""
    from rcl_interfaces.msg import SetParametersResult

    def refuse(params: list) -> Any:
        names = ", ".join(p.name for p in params)
        return SetParametersResult(successful=False, reason=(
            f"{names}: read once at start-up; restart {node.get_fully_qualified_name()} with the new value "
            "(--ros-args -p NAME:=VALUE, or a parameter file)"))

    node.add_on_set_parameters_callback(refuse)


def publish_status(node: Any, pub: Any, kit: Any, text: str, **fields: Any) -> None:
    """Log ``text`` on ``node`` and publish it with ``fields`` on ``pub`` as structured status
    (:mod:`wing_inspection.status`)."""
    from wing_inspection.status import status_data

    node.get_logger().info(text)
    pub.publish(kit.new("std_msgs/msg/String", {"data": status_data(node.get_name(), text, **fields)}))


# ------------------------------------------------------------------ backlog and diagnostics


@dataclasses.dataclass(frozen=True)
class BacklogConfig:
    """Where a node's images wait for its worker (parameters of the nodes with a per-image worker)."""

    queue_size: int = dataclasses.field(default=16, metadata={
        "help": "images waiting for the worker in memory; beyond them the spool on disk"})
    spool_mb: float = dataclasses.field(default=4096.0, metadata={
        "help": "disk for images beyond queue_size (MB; 0: none); only when it is full is an image refused "
                "(counted as dropped on /diagnostics and in the report)"})
    spool_dir: str = dataclasses.field(default="", metadata={
        "help": "folder of the spool (empty: a fresh temporary folder, removed at shutdown)"})


def ros_backlog(cfg: BacklogConfig, name: str) -> Any:
    """A :class:`~wing_inspection.core.backlog.Backlog` of ``(tag, message)`` items; spooled ones are the
    message's CDR bytes with its type and tag."""
    import importlib
    import json

    from rclpy.serialization import deserialize_message, serialize_message

    from wing_inspection.core.backlog import Backlog

    def dump(item: tuple[str, Any]) -> bytes:
        tag, msg = item
        head = json.dumps([tag, type(msg).__module__, type(msg).__name__]).encode()
        return len(head).to_bytes(4, "little") + head + serialize_message(msg)

    def load(data: bytes) -> tuple[str, Any]:
        n = int.from_bytes(data[:4], "little")
        tag, module, cls_name = json.loads(data[4:4 + n])
        cls = getattr(importlib.import_module(module), cls_name)
        return tag, deserialize_message(data[4 + n:], cls)

    return Backlog(max(int(cfg.queue_size), 1), int(cfg.spool_mb * 1e6), cfg.spool_dir or None, dump, load, name)


class Diagnostics:
    """``/diagnostics`` (diagnostic_msgs/DiagnosticArray, as diagnostic_updater sends it) once a second: one
    DiagnosticStatus named ``<node>: <task>`` with the level, a message and key-values from ``collect()``,
    which returns ``(level, message, {key: value})``; level 0 OK, 1 WARN, 2 ERROR."""

    def __init__(self, node: Any, task: str, collect: Callable[[], tuple[int, str, dict[str, Any]]],
                 period_s: float = 1.0) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from wing_inspection.nodes.inputs import publisher

        self.node, self.task, self.collect = node, task, collect
        self.pub = publisher(node, DiagnosticArray, "/diagnostics", reliable_qos(10))
        self.errors = 0
        self.last_error = ""
        self.timer = node.create_timer(period_s, self.publish)

    def error(self, text: str) -> None:
        """Count an error (a message that could not be used) and keep its text for the next status."""
        self.errors += 1
        self.last_error = text

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        try:
            level, message, values = self.collect()
        except Exception as err:  # a status must never take the node down
            level, message, values = 2, f"status failed: {type(err).__name__}: {err}", {}
        values = {**values, "errors": self.errors}
        if self.errors and level == 0:
            level = 1
        if self.last_error:
            values["last_error"] = self.last_error
        st = DiagnosticStatus(level=bytes([level]), name=f"{self.node.get_fully_qualified_name()}: {self.task}",
                              message=message, hardware_id=self.node.get_fully_qualified_name(),
                              values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(arr)
