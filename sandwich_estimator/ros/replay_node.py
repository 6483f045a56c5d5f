"""``replay_node``: publish a bag's topics with their recorded timing (``ros2 bag play`` stand-in).

The bag (rosbag2 directory or .mcap, read with :mod:`sandwich_estimator.bags`) is read
through once at start (a damaged bag is refused then), and streamed from the file on each
pass, so memory does not grow with the bag (:class:`ReplaySource`); each message is
published as its serialised CDR bytes (no re-encoding) on its
recorded topic, at ``t_wall = t_start + (t_log − t_first) / rate``.  Parameters:

- ``bag`` (string, required): the bag;
- ``rate`` (double, 1.0): playback speed factor;
- ``loop`` (bool, false): start again at the end (stamps repeat, and with ``clock`` the
  clock jumps back: the estimator restarts its filter, see ``backward_restart``);
  ``play_count`` (int, 0): with ``loop``, stop after the bag was played this many times
  in all (0: loop until stopped);
- ``start_offset`` (double, 0.0): seconds of the bag skipped at the start;
- ``topics`` (string array, all): the topics to publish;
- ``clock`` (bool, false): publish ``/clock`` (rosgraph_msgs/Clock) with the log time of
  each message before it, so ``use_sim_time`` nodes follow the bag;
- ``wait_for_subscribers`` (int, 1): start only once each of ``wait_topics`` has this many
  matched subscriptions (0: start at once); ``wait_topics`` (string array): default the
  selected JointState ``…joint_states`` topics, else every selected topic;
  ``wait_timeout`` (double, 0 = no limit): start anyway after that many seconds;
- ``qos_depth`` (int, 100): history depth of the (reliable) publishers;
- ``exit_when_done`` (bool, true): ``main`` returns once everything is published and
  acknowledged (with ``loop`` only when ``play_count`` limits it).

Playback runs in a thread of its own; the executor only serves the node's services.
"""

from __future__ import annotations

import importlib
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock

from .. import bags
from ..errors import ConfigError, SandwichError
from . import run_node


class Record(NamedTuple):
    topic: str
    log_ns: int
    data: bytes


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Name`` (ConfigError if not installed)."""
    parts = msgtype.split('/')
    if len(parts) != 3:
        msg = f'message type {msgtype!r}: expected pkg/msg/Name'
        raise ConfigError(msg)
    pkg, sub, name = parts
    try:
        return getattr(importlib.import_module(f'{pkg}.{sub}'), name)
    except (ImportError, AttributeError) as err:
        msg = f'message type {msgtype}: not installed ({err})'
        raise ConfigError(msg) from err


class ReplaySource:
    """The messages of a bag to replay (selected topics, from ``start_offset`` s on),
    streamed from the file on every pass, so memory is one chunk's, not the bag's.

    Built, it has read the selection through once (``count``, ``first_log_ns``): a bag
    damaged anywhere, or with none of the topics, is refused at start-up (BagError), not
    part-way through playback.
    """

    def __init__(self, path: str | Path, topics: list[str] | None, start_offset: float) -> None:
        self.path = path
        info = bags.bag_info(path)
        wanted = list(info.topics) if not topics else [
            t if t.startswith('/') else '/' + t for t in topics]
        missing = [t for t in wanted if t not in info.topics]
        if missing:
            msg = f'{path}: no topic {", ".join(missing)} (topics: {", ".join(sorted(info.topics))})'
            raise bags.BagError(msg)
        self.wanted = wanted
        self.first_ns = info.start_ns + round(start_offset * 1e9)
        #: the type of each selected topic
        self.types = {t: info.topics[t].msgtype for t in wanted}
        self.count = 0
        #: the log time of the first message played (None: nothing to play)
        self.first_log_ns: int | None = None
        for rec in self:
            if self.first_log_ns is None:
                self.first_log_ns = rec.log_ns
            self.count += 1

    def __iter__(self) -> Iterator[Record]:
        """One pass over the messages, in log-time order (BagError if the file changed)."""
        for t, _, log, data in bags.iter_raw(self.path, self.wanted):
            if log >= self.first_ns:
                yield Record(t, log, data)

    def __len__(self) -> int:
        return self.count


class ReplayNode(Node):
    """Publishes a bag's messages with their recorded timing, from a playback thread."""

    bag: str
    rate: float
    loop: bool
    play_count: int
    start_offset: float
    topic_selection: list[str]
    publish_clock: bool
    wait_for_subscribers: int
    wait_topics: list[str]
    wait_timeout: float
    qos_depth: int
    exit_when_done: bool

    def __init__(self, node_name: str = 'replay', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            self._declare()
            self.records = ReplaySource(self.bag, self.topic_selection, self.start_offset)
            self.types = self.records.types
            self.msg_classes = {t: message_class(mt) for t, mt in self.types.items()}
        except SandwichError as err:
            name = self.get_name()
            self.destroy_node()
            raise type(err)(f'{name}: {err}') from err
        qos = QoSProfile(depth=self.qos_depth, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.pubs = {t: self.create_publisher(cls, t, qos) for t, cls in self.msg_classes.items()}
        self.clock_pub = (self.create_publisher(Clock, '/clock', QoSProfile(depth=10))
                          if self.publish_clock else None)
        if not self.wait_topics:
            js = [t for t, mt in self.types.items()
                  if mt == bags.JOINT_STATE and t.endswith('joint_states') and '/truth/' not in t]
            self.wait_topics = js or list(self.types)
        unknown = [t for t in self.wait_topics if t not in self.pubs]
        if unknown:
            self.get_logger().warning(f'wait_topics {unknown} are not published; not waited for')
            self.wait_topics = [t for t in self.wait_topics if t in self.pubs]
        self.published = 0
        self.loops = 0
        self.done = Future()
        self.finished = threading.Event()
        self._stop = threading.Event()
        self.get_logger().info(
            f'replaying {len(self.records)} messages on {len(self.pubs)} topics from {self.bag} '
            f'at x{self.rate:g}' + (' with /clock' if self.publish_clock else '')
            + (', looping' if self.loop else ''))
        self._thread = threading.Thread(target=self._play, name='replay', daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- parameters
    def _declare(self) -> None:
        def get(name: str, default: Any, description: str) -> Any:
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=description, read_only=True)).value

        def get_list(name: str, description: str) -> list[str]:
            value = self.declare_parameter(name, Parameter.Type.STRING_ARRAY, ParameterDescriptor(
                description=description, read_only=True)).value
            return [str(v) for v in (value or []) if str(v)]

        self.bag = str(get('bag', '', 'rosbag2 directory or .mcap file to replay'))
        self.rate = float(get('rate', 1.0, 'playback speed factor (> 0)'))
        self.loop = bool(get('loop', False, 'start again at the end'))
        self.play_count = int(get('play_count', 0, 'with loop: plays in all (0: no limit)'))
        self.start_offset = float(get('start_offset', 0.0, 'seconds of the bag skipped'))
        self.topic_selection = get_list('topics', 'topics to publish (default all)')
        self.publish_clock = bool(get('clock', False, 'publish /clock with the bag time'))
        self.wait_for_subscribers = int(get('wait_for_subscribers', 1,
                                            'matched subscriptions needed on each wait topic'))
        self.wait_topics = [t if t.startswith('/') else '/' + t for t in
                            get_list('wait_topics', 'topics whose subscribers are waited for')]
        self.wait_timeout = float(get('wait_timeout', 0.0, 'seconds to wait (0: no limit)'))
        self.qos_depth = int(get('qos_depth', 100, 'history depth of the publishers'))
        self.exit_when_done = bool(get('exit_when_done', True, 'return from main when done'))
        if not self.bag:
            raise ConfigError('bag: required (the rosbag2 directory or .mcap file to replay)')
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ConfigError(f'rate: expected a number > 0, found {self.rate!r}')
        if not (math.isfinite(self.start_offset) and self.start_offset >= 0):
            raise ConfigError(f'start_offset: expected a number ≥ 0, found {self.start_offset!r}')
        if self.wait_for_subscribers < 0:
            raise ConfigError(f'wait_for_subscribers: expected ≥ 0, found {self.wait_for_subscribers}')
        if not (math.isfinite(self.wait_timeout) and self.wait_timeout >= 0):
            raise ConfigError(f'wait_timeout: expected a number ≥ 0, found {self.wait_timeout!r}')
        if self.play_count < 0:
            raise ConfigError(f'play_count: expected ≥ 0, found {self.play_count}')
        if self.qos_depth < 1:
            raise ConfigError(f'qos_depth: expected ≥ 1, found {self.qos_depth}')

    # ----------------------------------------------------------------- playback
    def _sleep_until(self, t: float) -> bool:
        """Sleep until monotonic time ``t``; False if stopped meanwhile."""
        while True:
            left = t - time.monotonic()
            if left <= 0:
                return not self._stop.is_set()
            if self._stop.wait(min(left, 0.1)):
                return False

    def _wait_for_subscribers(self) -> bool:
        if self.wait_for_subscribers == 0 or not self.wait_topics:
            return True
        t0 = time.monotonic()
        while not self._stop.is_set() and self.context.ok():
            short = [t for t in self.wait_topics
                     if self.pubs[t].get_subscription_count() < self.wait_for_subscribers]
            if not short:
                return True
            if self.wait_timeout and time.monotonic() - t0 >= self.wait_timeout:
                self.get_logger().warning(f'no subscriber on {", ".join(short)} after '
                                          f'{self.wait_timeout:g} s; starting anyway')
                return True
            self.get_logger().info(f'waiting for subscribers on {", ".join(short)}',
                                   throttle_duration_sec=5.0)
            self._stop.wait(0.02)
        return False

    def _play(self) -> None:
        try:
            if not self._wait_for_subscribers():
                return
            while True:
                if not self._play_once():
                    return
                self.loops += 1
                if not self.loop or not self.records or (
                        self.play_count and self.loops >= self.play_count):
                    break
            for pub in self.pubs.values():
                pub.wait_for_all_acked(Duration(seconds=5.0))
            self.get_logger().info(f'replay done: {self.published} messages')
        except Exception as err:  # noqa: BLE001 - a dying context ends playback, not the process
            if self.context.ok() and not self._stop.is_set():
                self.get_logger().error(f'replay stopped: {err}')
        finally:
            self.finished.set()
            if not self.done.done():
                self.done.set_result(self.published)

    def _play_once(self) -> bool:
        t_bag0 = self.records.first_log_ns
        if t_bag0 is None:
            return True
        t_wall0 = time.monotonic()
        last_clock = -1
        for rec in self.records:
            if not self._sleep_until(t_wall0 + (rec.log_ns - t_bag0) * 1e-9 / self.rate):
                return False
            if not self.context.ok():
                return False
            if self.clock_pub is not None and rec.log_ns > last_clock:
                sec, nsec = divmod(rec.log_ns, 1_000_000_000)
                msg = Clock()
                msg.clock.sec, msg.clock.nanosec = sec, nsec
                self.clock_pub.publish(msg)
                last_clock = rec.log_ns
            self.pubs[rec.topic].publish(rec.data)
            self.published += 1
        return True

    def stop(self) -> None:
        """Stop playback and wait for the thread."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)

    def destroy_node(self) -> None:
        if hasattr(self, '_thread'):
            self.stop()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Replay until done (``exit_when_done``), or until SIGINT or SIGTERM; the exit code.

    Either signal gives 0, even during start-up; a start-up error the user can fix prints
    one ``ERROR: ...`` line and gives 2.
    """
    def until_done(node: ReplayNode) -> Callable[[], bool] | None:
        if node.exit_when_done and (not node.loop or node.play_count > 0):
            return node.finished.is_set
        return None

    return run_node(ReplayNode, args, done=until_done, finish=lambda node: node.stop())


if __name__ == '__main__':
    sys.exit(main())
