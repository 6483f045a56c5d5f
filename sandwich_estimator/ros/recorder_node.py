"""``recorder_node``: record live topics into an MCAP rosbag2 bag (``ros2 bag record`` stand-in).

Messages arrive serialised (``raw=True`` subscriptions) and go unchanged into a
:class:`sandwich_estimator.bags.BagWriter`: storage ``mcap``, zstd chunks, metadata.yaml
version 9, written in a temporary sibling directory and renamed to ``output`` when the
node finishes (SIGINT, SIGTERM, ``max_messages``/``duration`` reached, or :meth:`close`).
The log time of a message is its arrival on the node's clock (sim time with
``use_sim_time``).  A callback also takes the messages already waiting on its topic (one
executor round per message would cost more than writing it), and SIGINT or SIGTERM first
take what has arrived on every topic, then finish the bag: a run stopped right after its
last message still has it.  Parameters:

- ``output`` (string, required): the bag directory to create;
- ``topics`` (string array): the topics to record; empty records every topic seen
  except ``/rosout`` and ``/parameter_events``;
- ``overwrite`` (bool, false): replace an existing bag directory at ``output``;
- ``discovery_period`` (double, 0.5 s): how often the graph is checked for new topics;
- ``qos`` (``reliable`` | ``best_effort``), ``qos_depth`` (int, 1000): the subscriptions' QoS;
- ``max_messages`` (int, 0 = no limit), ``duration`` (double s, 0 = no limit): finish
  after that many messages or that long after the first one;
- ``compress`` (bool, true): zstd chunk compression;
- ``chunk_period`` (double s, 1.0; 0 = by size only): close the MCAP chunk being filled
  and hand it to the file this often (besides every 1 MiB), so that a recorder killed
  (SIGKILL, power to the process lost) loses at most the last period: what lies before it
  is recovered into a complete bag by ``sandwich recover OUTPUT`` (the unfinished bag is
  left in ``.<name>.*.partial/<name>`` beside ``output``, without metadata.yaml);
- ``model`` (string, empty): a built-in model name or model file, written into the
  metadata as bags made by this package carry it, so that ``sandwich evaluate`` and
  ``sandwich plot`` know the sample time, the L2 states and the oracle without ``--model``.

Topic types must be known to the rosbags Jazzy typestore (every standard interface);
others are skipped with a warning.
"""

from __future__ import annotations

import functools
import json
import math
import sys
import threading
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import bags
from ..errors import BagError, ConfigError, SandwichError
from ..model import load_model
from . import run_node
from .replay_node import message_class

#: messages a callback takes beyond the one it was called with
DRAIN = 64
#: topics never recorded unless named in ``topics``
SKIPPED_BY_DEFAULT = ('/rosout', '/parameter_events')


def flush_chunk(writer: bags.BagWriter) -> bool:
    """Close the MCAP chunk ``writer`` is filling, if it holds a message, and flush the
    file, so that a process killed afterwards leaves every message so far in whole chunks
    (the operating system has them: a crash of the process loses nothing, of the machine
    whatever it had not yet written to disk).  True if a chunk was written.

    rosbags' MCAP storage keeps its chunk in memory until 1 MiB or the end; this reaches
    into it (the storage of ``BagWriter(bulk=False)``) and does nothing for another.
    """
    storage = getattr(getattr(writer, '_writer', None), 'storage', None)
    chunk = getattr(storage, 'chunk', None)
    if storage is None or chunk is None or not getattr(chunk, 'msgs', None):
        return False
    storage.close_chunk()
    storage.bio.flush()
    return True


class RecorderNode(Node):
    """Subscribes to the selected topics and writes every message to an MCAP bag."""

    def __init__(self, node_name: str = 'recorder', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._lock = threading.Lock()
        self.writer: bags.BagWriter | None = None
        self.path: Path | None = None
        self.finished = threading.Event()
        try:
            self._declare()
            custom = {bags.META_KIND: 'recording'}
            if self.model_name:
                model = load_model(self.model_name)
                custom[bags.META_MODEL] = json.dumps(model.to_dict(), sort_keys=True)
            self.writer = bags.BagWriter(self.output, overwrite=self.overwrite,
                                         compress=self.compress, custom_data=custom).open()
        except SandwichError as err:
            name = self.get_name()
            self.destroy_node()
            raise type(err)(f'{name}: {err}') from err
        depth_qos = QoSProfile(depth=self.qos_depth, history=HistoryPolicy.KEEP_LAST,
                               reliability=(ReliabilityPolicy.RELIABLE if self.qos == 'reliable'
                                            else ReliabilityPolicy.BEST_EFFORT))
        self._qos = depth_qos
        self.subscribed: dict[str, str] = {}
        self._subs: dict[str, Any] = {}
        self.skipped: set[str] = set()
        self.received = 0
        self.first_ns: int | None = None
        self._discover()
        self._timer = self.create_timer(self.discovery_period, self._discover)
        self.chunks_flushed = 0
        self._chunk_timer = (self.create_timer(self.chunk_period, self.flush_chunk)
                             if self.chunk_period > 0 else None)
        what = ', '.join(self.topic_selection) if self.topic_selection else 'every topic'
        self.get_logger().info(f'recording {what} into {self.output}')

    def _declare(self) -> None:
        def get(name: str, default: Any, description: str) -> Any:
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=description, read_only=True)).value

        self.output = str(get('output', '', 'bag directory to create'))
        value = self.declare_parameter('topics', Parameter.Type.STRING_ARRAY, ParameterDescriptor(
            description='topics to record (default: all)', read_only=True)).value
        self.topic_selection = [t if t.startswith('/') else '/' + t
                                for t in (str(v) for v in (value or [])) if t]
        self.overwrite = bool(get('overwrite', False, 'replace an existing bag directory'))
        self.discovery_period = float(get('discovery_period', 0.5, 'seconds between graph checks'))
        self.qos = str(get('qos', 'reliable', 'reliable or best_effort'))
        self.qos_depth = int(get('qos_depth', 1000, 'history depth of the subscriptions'))
        self.max_messages = int(get('max_messages', 0, 'finish after this many messages (0: no limit)'))
        self.duration = float(get('duration', 0.0, 'finish this many s after the first message'))
        self.compress = bool(get('compress', True, 'zstd chunk compression'))
        self.chunk_period = float(get('chunk_period', 1.0, 'seconds between MCAP chunks written '
                                      'to the file (0: by size only, 1 MiB)'))
        self.model_name = str(get('model', '', 'model (built-in name or file) written into '
                                  'the metadata (empty: none)'))
        if not self.output:
            raise ConfigError('output: required (the bag directory to create)')
        if self.qos not in ('reliable', 'best_effort'):
            raise ConfigError(f'qos: expected reliable or best_effort, found {self.qos!r}')
        if not (math.isfinite(self.discovery_period) and self.discovery_period > 0):
            raise ConfigError(
                f'discovery_period: expected a number > 0, found {self.discovery_period!r}')
        if self.qos_depth < 1:
            raise ConfigError(f'qos_depth: expected ≥ 1, found {self.qos_depth}')
        if self.max_messages < 0:
            raise ConfigError(f'max_messages: expected ≥ 0, found {self.max_messages}')
        if not (math.isfinite(self.duration) and self.duration >= 0):
            raise ConfigError(f'duration: expected a number ≥ 0, found {self.duration!r}')
        if not (math.isfinite(self.chunk_period) and self.chunk_period >= 0):
            raise ConfigError(
                f'chunk_period: expected a number ≥ 0, found {self.chunk_period!r}')

    # ----------------------------------------------------------------- subscriptions
    def _discover(self) -> None:
        if self.finished.is_set():
            return
        store = bags.typestore().types
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscribed or topic in self.skipped:
                continue
            if self.topic_selection and topic not in self.topic_selection:
                continue
            if not self.topic_selection and topic in SKIPPED_BY_DEFAULT:
                continue
            if len(types) != 1 or types[0] not in store:
                self.skipped.add(topic)
                self.get_logger().warning(f'{topic}: type {"/".join(types)} cannot be recorded '
                                          '(one type known to the rosbags Jazzy typestore needed)')
                continue
            try:
                cls = message_class(types[0])
            except ConfigError as err:
                self.skipped.add(topic)
                self.get_logger().warning(f'{topic}: {err}')
                continue
            with self._lock:
                assert self.writer is not None
                self.writer.add_topic(topic, types[0])
            self._subs[topic] = self.create_subscription(
                cls, topic, functools.partial(self._on_callback, topic), self._qos, raw=True)
            self.subscribed[topic] = types[0]
            self.get_logger().info(f'recording {topic} ({types[0]})')

    def _on_callback(self, topic: str, data: bytes) -> None:
        self._on_message(topic, data)
        self._take_waiting(topic, DRAIN)

    def _take_waiting(self, topic: str, limit: int) -> int:
        """Write up to ``limit`` messages already waiting on ``topic``; how many."""
        sub = self._subs[topic]
        for i in range(limit):
            if self.finished.is_set():
                return i
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, True)
            except InvalidHandle:
                return i
            if taken is None:
                return i
            self._on_message(topic, taken[0])
        return limit

    def take_all_waiting(self) -> int:
        """Write every message that has arrived and not been taken yet (before finishing)."""
        total = 0
        for topic in list(self._subs):
            total += self._take_waiting(topic, 10 * self.qos_depth + 1000)
        return total

    def _on_message(self, topic: str, data: bytes) -> None:
        now = self.get_clock().now().nanoseconds
        with self._lock:
            if self.writer is None or self.finished.is_set():
                return
            self.writer.write(topic, now, bytes(data))
            self.received += 1
            if self.first_ns is None:
                self.first_ns = now
        if (self.max_messages and self.received >= self.max_messages) or (
                self.duration and now - (self.first_ns or now) >= self.duration * 1e9):
            self.close()

    def flush_chunk(self) -> bool:
        """Close the chunk being filled (if it holds a message) and push it to the file."""
        with self._lock:
            if self.writer is None or self.finished.is_set():
                return False
            done = flush_chunk(self.writer)
        self.chunks_flushed += done
        return done

    # ----------------------------------------------------------------- finishing
    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.writer.counts) if self.writer is not None else {}

    def close(self) -> Path | None:
        """Finish the bag (idempotent); its path, or None if there was nothing open."""
        with self._lock:
            writer, self.writer = self.writer, None
            self.finished.set()
            if writer is None:
                return self.path
            try:
                self.path = writer.close()
            except BagError as err:
                self._say(f'ERROR: {err}', error=True)
                return None
        self._say(f'bag written: {self.path} ({sum(writer.counts.values())} messages)')
        return self.path

    def _say(self, text: str, *, error: bool = False) -> None:
        """Log, or print to stderr once the context is shut down (SIGINT, SIGTERM)."""
        if self.context.ok():
            (self.get_logger().error if error else self.get_logger().info)(text)
        else:
            print(f'[recorder] {text}', file=sys.stderr)

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT or SIGTERM (or ``max_messages`` / ``duration``); the exit code.

    Either signal takes what has arrived, finishes the bag and gives 0, as does one during
    start-up; a start-up error the user can fix prints one ``ERROR: ...`` line and gives 2.
    """
    def take_rest(node: RecorderNode) -> None:
        if node.context.ok() and not node.finished.is_set():
            node.take_all_waiting()

    # destroy_node finishes the bag; the recorder has no topics of its own to flush
    return run_node(RecorderNode, args, done=lambda node: node.finished.is_set,
                    after_spin=take_rest, flush=False, finish=lambda node: node.close())


if __name__ == '__main__':
    sys.exit(main())
