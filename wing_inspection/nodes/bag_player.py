"""bag_player: publishes a bag's images and camera_info on their topics (ros2 bag play is not in the wheels).

Messages go out as the bag's own CDR bytes (no deserialise/serialise round trip for ROS 2 bags).
With RELIABLE QoS the player waits for subscribers to acknowledge before its history could
overwrite an unacknowledged message, so nothing is dropped however slow a subscriber is (as long
as the subscriber's own queue is at least ``depth`` deep or it keeps up).
"""

from __future__ import annotations

import threading
import time

from rclpy.node import Node
from rclpy.time import Duration

from wing_inspection.io.bag import BagError, BagReader
from wing_inspection.io.kit import RclpyKit
from wing_inspection.io.playback import PlayerConfig, cdr_messages, map_topic, playable_topics
from wing_inspection.nodes.common import best_effort_qos, declare_config, reliable_qos, run_node
from wing_inspection.nodes.inputs import publisher


class BagPlayerNode(Node):
    """Plays one bag; see :class:`~wing_inspection.io.playback.PlayerConfig` for its parameters."""

    def __init__(self, **node_kwargs) -> None:
        super().__init__("bag_player", **node_kwargs)
        self.config = declare_config(self, PlayerConfig)
        if not self.config.bag:
            raise BagError("parameter 'bag' is empty: give the bag to play (-p bag:=PATH)")
        self.reader = BagReader(self.config.bag)
        self.reader.open()
        if self.reader.damage:
            self.get_logger().warning(self.reader.damage)
        self.topics = playable_topics(self.reader, self.config)
        qos = reliable_qos(self.config.depth) if self.config.reliable else best_effort_qos(self.config.depth)
        # camera_info is state, not a stream: latched (transient local) as the calibration node publishes it,
        # so the pose and dense nodes' transient-local subscriptions match and late joiners still get it
        latched = reliable_qos(self.config.depth, transient_local=True)
        kit = RclpyKit()
        self.pubs = {topic: publisher(self, kit.cls(typ), map_topic(topic, self.config),
                                                  latched if typ.endswith("/CameraInfo") else qos)
                     for topic, typ in self.topics.items()}
        self.published = 0
        self.error: str | None = None
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, name="bag_player", daemon=True)
        self._thread.start()

    def _wait_for_subscribers(self) -> bool:
        need = {topic: max(self.config.wait_for_subscribers,
                           self.config.latched_subscribers if typ.endswith("/CameraInfo") else 0)
                for topic, typ in self.topics.items()}
        if max(need.values(), default=0) <= 0:
            return True
        deadline = time.monotonic() + self.config.wait_timeout_s
        while not self._stop.is_set():
            missing = [p.topic_name for topic, p in self.pubs.items() if p.get_subscription_count() < need[topic]]
            if not missing:
                return True
            if time.monotonic() > deadline:
                self.error = (f"no subscriber after {self.config.wait_timeout_s:.0f} s on: {', '.join(missing)}")
                return False
            time.sleep(0.05)
        return False

    def _wait_acked(self, ack: Duration) -> None:
        """Block until every subscriber acknowledged every sample (a slow one is waited for, a dead one unmatches)."""
        for p in self.pubs.values():
            while not p.wait_for_all_acked(ack) and not self._stop.is_set():
                self.get_logger().warning(f"{p.topic_name}: a subscriber has not acknowledged after "
                                          f"{self.config.ack_timeout_s:g} s; still waiting")

    def _play(self) -> None:
        try:
            if not self._wait_for_subscribers():
                return
            cfg = self.config
            self.get_logger().info(f"playing {cfg.bag}: {len(self.pubs)} topics at "
                                   + ("max speed" if cfg.rate <= 0 else f"x{cfg.rate:g}"))
            start_wall = time.monotonic()
            first_t = None
            in_flight = 0
            ack = Duration(seconds=cfg.ack_timeout_s)
            for topic, _typ, t_ns, raw in cdr_messages(self.reader, self.topics):
                if self._stop.is_set():
                    return
                first_t = t_ns if first_t is None else first_t
                if cfg.rate > 0:
                    delay = (t_ns - first_t) / 1e9 / cfg.rate - (time.monotonic() - start_wall)
                    if delay > 0:
                        time.sleep(delay)
                pub = self.pubs[topic]
                if cfg.reliable and in_flight >= max(1, cfg.depth // 2):
                    # never let KEEP_LAST overwrite a sample a subscriber has not acknowledged
                    self._wait_acked(ack)
                    in_flight = 0
                pub.publish(raw)
                in_flight += 1
                self.published += 1
            if cfg.reliable:  # leaving before the acknowledgements would lose what is still in flight
                self._wait_acked(ack)
            rate = self.published / max(time.monotonic() - start_wall, 1e-9)
            self.get_logger().info(f"played {self.published} messages ({rate:.1f} msg/s)")
        except BagError as err:
            self.error = str(err)
        finally:
            self.done.set()
            if self.config.exit_when_done or self.error:
                if self.error:
                    self.get_logger().error(self.error)
                self.context.try_shutdown()

    def destroy_node(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.reader.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Console entry point ``bag_player --ros-args -p bag:=PATH [-p rate:=0] [-r __ns:=/drone1]``."""
    return run_node(BagPlayerNode, args, after_spin=lambda node: 1 if node.error else 0)


if __name__ == "__main__":
    raise SystemExit(main())
