"""A launch-free harness for the nodes: in-process on a private rclpy Context, or as processes.

In-process (after ros2/rclpy ``test/test_executor.py``)::

    with Harness() as h:
        sim = h.node(SimulatorNode, params={'seed': 1})
        est = h.node(EstimatorNode)
        sim.stop()                                   # no timer: the test steps the plant
        states = h.collect(JointState, '/estimator/state')
        h.step(sim, 3000, wait_for=[states])         # publish, spin until the estimate is back

Nothing sleeps: :meth:`Harness.spin_until` spins the executor (which blocks in the rcl wait
set, waking on work) until a condition holds or a deadline passes.

As processes (the way ``ros2 run`` runs them): :func:`resolve_executable` finds
``<prefix>/lib/<package>/<exe>`` through ``ament_index_python``, :func:`install_env` gives
the environment of a sourced install tree, and :class:`NodeProcess` starts and stops one
with a signal, keeping its stdout and stderr in files.

Every process that starts DDS must run in a loopback-only network namespace (DESIGN §6);
:class:`Harness` refuses to start outside one unless told otherwise.
"""

from __future__ import annotations

import itertools
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import rclpy
from rclpy.client import Client
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

if TYPE_CHECKING:
    from typing import Self

NodeT = TypeVar('NodeT', bound=Node)
MsgT = TypeVar('MsgT')

NETNS_HINT = ('run it inside a loopback-only network namespace, e.g. '
              '`scripts/ros_sandbox.sh python -m pytest ...` or `bash scripts/test.sh` '
              '(DESIGN §6, network rule)')


# --------------------------------------------------------------------------- the network rule


def network_interfaces() -> list[str]:
    """Names of the network interfaces of this process's network namespace."""
    return sorted(name for _, name in socket.if_nameindex())


def network_is_private() -> bool:
    """True inside a network namespace that has only loopback."""
    return set(network_interfaces()) <= {'lo'}


def require_private_network(what: str = 'ROS 2 tests') -> None:
    """Raise RuntimeError unless this process sits in a loopback-only network namespace."""
    if not network_is_private():
        msg = (f'{what} start DDS, which must not reach the outside network; this process '
               f'sees the interfaces {", ".join(network_interfaces())}: {NETNS_HINT}')
        raise RuntimeError(msg)


# --------------------------------------------------------------------------- in-process


#: ROS domain ids handed out by :func:`fresh_domain_id` (a shuffled 1 … 101, then again)
_DOMAIN_IDS = itertools.cycle(random.Random().sample(range(1, 102), 101))


def fresh_domain_id() -> int:
    """A ROS domain id for one test, so that tests cannot hear each other's nodes."""
    return next(_DOMAIN_IDS)


def overrides(params: Mapping[str, Any] | None) -> list[Parameter]:
    """``parameter_overrides`` for a node from a plain mapping."""
    return [Parameter(name, value=value) for name, value in (params or {}).items()]


def reliable_qos(depth: int = 1000) -> QoSProfile:
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)


class Collector(Generic[MsgT]):
    """Every message received on one topic, with its arrival time (``time.monotonic_ns``)."""

    def __init__(self, node: Node, msg_type: type[MsgT], topic: str, qos: QoSProfile) -> None:
        self.topic = topic
        self.messages: list[MsgT] = []
        self.arrivals_ns: list[int] = []
        self.subscription = node.create_subscription(msg_type, topic, self._on_message, qos)

    def _on_message(self, msg: MsgT) -> None:
        self.arrivals_ns.append(time.monotonic_ns())
        self.messages.append(msg)

    def __len__(self) -> int:
        return len(self.messages)

    @property
    def last(self) -> MsgT:
        return self.messages[-1]

    def clear(self) -> None:
        self.messages.clear()
        self.arrivals_ns.clear()


class Harness:
    """A private Context, a SingleThreadedExecutor on it, nodes, collectors, bounded polling.

    ``domain_id`` (default: ``ROS_DOMAIN_ID``) isolates one harness from another; give node
    processes the same id (``env=domain_env(h.domain_id)``) to talk to them.
    """

    def __init__(self, *, args: Sequence[str] = (), domain_id: int | None = None,
                 require_private: bool = True) -> None:
        if require_private:
            require_private_network('the rclpy harness')
        self.context = Context()
        self.domain_id = domain_id
        rclpy.init(args=['harness', *args], context=self.context, domain_id=domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list[Node] = []
        self._listener: Node | None = None

    # ----------------------------------------------------------------- lifecycle
    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Destroy every node, shut the executor and the context down (idempotent)."""
        for node in reversed(self.nodes):
            self.executor.remove_node(node)
            node.destroy_node()
        self.nodes.clear()
        self._listener = None
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)

    # ----------------------------------------------------------------- nodes
    def node(self, cls: Callable[..., NodeT], name: str | None = None, *,
             params: Mapping[str, Any] | None = None, **kwargs: Any) -> NodeT:
        """``cls(name, context=..., parameter_overrides=params, ...)``, added to the executor.

        Parameter services and /rosout are off unless asked for (fewer entities, faster
        spinning); call ``node.set_parameters`` directly instead.
        """
        kwargs.setdefault('start_parameter_services', False)
        kwargs.setdefault('enable_rosout', False)
        args = () if name is None else (name,)
        node = cls(*args, context=self.context, parameter_overrides=overrides(params), **kwargs)
        self.add(node)
        return node

    def add(self, node: NodeT) -> NodeT:
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    @property
    def listener(self) -> Node:
        """The harness's own node, which holds collectors and clients."""
        if self._listener is None:
            self._listener = self.add(Node('harness_listener', context=self.context,
                                           start_parameter_services=False,
                                           enable_rosout=False))
        return self._listener

    def collect(self, msg_type: type[MsgT], topic: str, *,
                qos: QoSProfile | None = None) -> Collector[MsgT]:
        """Subscribe ``topic`` (reliable, depth 1000 unless given) and keep what arrives."""
        return Collector(self.listener, msg_type, topic, qos or reliable_qos())

    # ----------------------------------------------------------------- spinning
    def spin_until(self, predicate: Callable[[], bool], *, timeout_sec: float = 10.0,
                   what: str = 'a condition') -> None:
        """Spin until ``predicate()`` holds; TimeoutError after ``timeout_sec`` (wall clock)."""
        deadline = time.monotonic() + timeout_sec
        while not predicate():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                msg = f'timed out after {timeout_sec:g} s waiting for {what}'
                raise TimeoutError(msg)
            self.executor.spin_once(timeout_sec=min(remaining, 0.1))

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds`` of wall-clock time (a real-time run)."""
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0.0:
            self.executor.spin_once(timeout_sec=min(remaining, 0.1))

    def settle(self, collectors: Sequence[Collector[Any]], *, quiet_sec: float = 0.25,
               timeout_sec: float = 5.0) -> None:
        """Spin until no collector has received anything for ``quiet_sec`` (messages in flight
        when the publishers stopped are taken); at most ``timeout_sec``."""
        deadline = time.monotonic() + timeout_sec
        counts = [len(c) for c in collectors]
        quiet_from = time.monotonic()
        while (now := time.monotonic()) < deadline and now - quiet_from < quiet_sec:
            self.executor.spin_once(timeout_sec=min(quiet_sec, deadline - now))
            new = [len(c) for c in collectors]
            if new != counts:
                counts, quiet_from = new, time.monotonic()

    def step(self, simulator: Any, samples: int = 1, *, wait_for: Sequence[Collector[Any]] = (),
             batch: int = 1, timeout_sec: float = 10.0) -> list[int]:
        """Publish ``samples`` samples through ``simulator.publish_sample()``.

        After every ``batch`` samples, spin until each collector in ``wait_for`` has received
        one message per sample published. Returns the stamps (ns).
        """
        stamps: list[int] = []
        while len(stamps) < samples:
            n = min(batch, samples - len(stamps))
            targets = [len(c) + n for c in wait_for]
            for _ in range(n):
                stamp = simulator.publish_sample()
                if stamp is None:
                    msg = ('the simulator published nothing: its clock reads 0 or it waits '
                           'for subscribers')
                    raise RuntimeError(msg)
                stamps.append(stamp)
            def arrived(targets: list[int] = targets) -> bool:
                return all(len(c) >= t for c, t in zip(wait_for, targets))

            self.spin_until(arrived, timeout_sec=timeout_sec,
                what=f'sample {len(stamps)} on ' + ', '.join(c.topic for c in wait_for))
        return stamps

    def call(self, client: Client, request: Any, *, timeout_sec: float = 10.0) -> Any:
        """Wait for the service, call it, spin until the response; the response."""
        self.spin_until(client.service_is_ready, timeout_sec=timeout_sec,
                        what=f'service {client.srv_name}')
        future = client.call_async(request)
        self.spin_until(future.done, timeout_sec=timeout_sec,
                        what=f'a response from {client.srv_name}')
        return future.result()


# --------------------------------------------------------------------------- processes


def resolve_executable(package: str, executable: str) -> Path:
    """``<prefix>/lib/<package>/<executable>``, the file ``ros2 run package executable`` runs.

    The prefix comes from ``ament_index_python`` (so from ``AMENT_PREFIX_PATH``).
    """
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(package)) / 'lib' / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        msg = f'{path}: no such executable (ros2 run {package} {executable})'
        raise FileNotFoundError(msg)
    return path


def domain_env(domain_id: int | None, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment (``base``, else this process's) with ``ROS_DOMAIN_ID`` = ``domain_id``."""
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    return env


def install_env(prefix: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment a sourced ``install/`` tree gives for an isolated package prefix."""
    env = dict(os.environ if base is None else base)
    prefix = Path(prefix)
    sites = sorted(str(p) for p in (prefix / 'lib').glob('python3*/site-packages'))
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(prefix), *filter(None, [env.get('AMENT_PREFIX_PATH', '')])])
    env['PYTHONPATH'] = os.pathsep.join([*sites, *filter(None, [env.get('PYTHONPATH', '')])])
    env['PYTHONUNBUFFERED'] = '1'
    return env


class NodeProcess:
    """One node process; stdout and stderr go to ``<log_dir>/<name>.{out,err}``."""

    def __init__(self, name: str, cmd: Sequence[str], *, log_dir: Path,
                 env: Mapping[str, str] | None = None, cwd: Path | None = None,
                 require_private: bool = True) -> None:
        if require_private:
            require_private_network(f'the node process {name}')
        self.name = name
        self.cmd = list(cmd)
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        self.stdout_path = log_dir / f'{name}.out'
        self.stderr_path = log_dir / f'{name}.err'
        with open(self.stdout_path, 'wb') as out, open(self.stderr_path, 'wb') as err:
            self.popen = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=out,
                                          stderr=err, env=None if env is None else dict(env),
                                          cwd=cwd)

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def stdout(self) -> str:
        return self.stdout_path.read_text(encoding='utf-8', errors='replace')

    def stderr(self) -> str:
        return self.stderr_path.read_text(encoding='utf-8', errors='replace')

    def stop(self, sig: int = signal.SIGINT, *, timeout_sec: float = 10.0) -> int:
        """Send ``sig`` and wait; kill after ``timeout_sec`` (then return -9). The exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout=timeout_sec)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=timeout_sec)
        return int(self.popen.returncode)

    def describe(self) -> str:
        """Command, exit code and the tail of stderr, for assertion messages."""
        return (f'{self.name}: {" ".join(self.cmd)} → exit {self.returncode}\n'
                f'--- stderr ---\n{self.stderr()[-3000:]}')

    def stacks(self, timeout_sec: float = 60.0) -> str:
        """Where a hung process is: its Python stacks (the node executables dump them on
        SIGUSR1, see :func:`sandwich_estimator.ros.run_node`) and, when ``gdb`` is there,
        the native stack of every thread; for the report of a process that does not end.
        '' once it has ended."""
        if self.popen.poll() is not None:
            return ''
        self.popen.send_signal(signal.SIGUSR1)      # a C-level handler: works even in C code
        native = '(no gdb here)'
        gdb = shutil.which('gdb')
        if gdb is not None:
            try:
                run = subprocess.run([gdb, '-p', str(self.popen.pid), '-batch', '-nx',
                                      '-ex', 'thread apply all bt 30'], capture_output=True,
                                     text=True, timeout=timeout_sec, check=False)
                native = run.stdout[-30000:] or run.stderr[-2000:]
            except (OSError, subprocess.TimeoutExpired) as err:
                native = f'(gdb failed: {err})'
        return (f'--- {self.name}: Python stacks (stderr tail) ---\n{self.stderr()[-6000:]}\n'
                f'--- {self.name}: native stacks ---\n{native}')


def python_module_cmd(module: str, *ros_args: str) -> list[str]:
    """``python -m module --ros-args ...`` with the running interpreter."""
    cmd = [sys.executable, '-m', module]
    if ros_args:
        cmd += ['--ros-args', *ros_args]
    return cmd
