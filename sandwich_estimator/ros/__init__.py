"""ROS 2 glue: the only subpackage that imports rclpy or message packages.

``conversions`` builds and parses the messages of DESIGN §5, ``params`` declares and
validates node parameters through the core configuration objects, and
``simulator_node`` / ``estimator_node`` are thin nodes over :mod:`sandwich_estimator.plant`
and :mod:`sandwich_estimator.pipeline`.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable, Iterator
from typing import Any

#: the signals that end a node executable
SHUTDOWN_SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: the ``pending`` lists of the active :func:`signals_noted` blocks (innermost last)
_NOTED: list[list[int]] = []


def shutdown_requested() -> bool:
    """Whether SIGINT or SIGTERM was noted by the active :func:`signals_noted` block.

    A callback that loops over many items (the estimator's drain of waiting samples)
    checks it between items, so that the node ends within one item, not one callback.
    """
    return bool(_NOTED and _NOTED[-1])


@contextlib.contextmanager
def signals_noted() -> Iterator[list[int]]:
    """Around a node executable's ``main``: SIGINT and SIGTERM are only noted in the
    yielded list; on leaving, the previous handlers are restored.

    rclpy's own handlers shut the context down at once from another thread, whatever the
    node is doing: one arriving while a node is being built made the construction fail
    with RCLError ('context is invalid', a traceback, exit code 1, and once under heavy
    load a hanging process); one arriving inside a callback cut it short, so the simulator
    published a sample's joint_states without its truth, and the executor raised RCLError.
    So ``main`` calls ``rclpy.init(signal_handler_options=SignalHandlerOptions.NO)`` inside
    this block and spins with :func:`spin_until_signal`, which returns between two
    callbacks once a signal was noted; the node then ends cleanly (exit code 0).
    """
    pending: list[int] = []

    def note(signum: int, frame: Any) -> None:
        pending.append(signum)

    previous = {s: signal.signal(s, note) for s in SHUTDOWN_SIGNALS}
    _NOTED.append(pending)
    try:
        yield pending
    finally:
        _NOTED.remove(pending)
        for s, handler in previous.items():
            signal.signal(s, handler)


def spin_until_signal(node: Any, pending: list[int], *,
                      done: Callable[[], bool] | None = None, period: float = 0.1) -> None:
    """Spin ``node`` on a SingleThreadedExecutor until ``pending`` (see :func:`signals_noted`)
    is non-empty, ``done()`` holds, or the context is shut down.

    Python runs a signal handler only once the executor's wait returns, so a timer of
    ``period`` s, which does nothing, wakes it: a noted signal is acted on once the current
    callback has finished, within ``period`` s when the node is idle. (A timer rather than
    a timeout on each wait: rclpy builds and destroys a timer for every wait with one.)
    """
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    wake = node.create_timer(period, lambda: None)
    try:
        while not pending and node.context.ok() and not (done is not None and done()):
            executor.spin_once()
    finally:
        node.destroy_timer(wake)
        executor.remove_node(node)
        executor.shutdown(timeout_sec=1.0)


def flush_publishers(node: Any, timeout_sec: float = 0.5) -> bool:
    """Wait (at most ``timeout_sec`` in all) until every reliable publisher of ``node`` has
    its messages acknowledged by the matched subscribers; whether they all were.

    Called before a node executable destroys its node: a message published just before
    the end otherwise reached some subscribers and not others (the writer was gone before
    it was sent to, or repeated for, all of them). Acknowledgements come with the
    writer's heartbeats, so this takes up to ``timeout_sec`` even when every message has
    arrived; a message is sent within milliseconds.
    """
    import time

    from rclpy.duration import Duration

    if not node.context.ok():
        return False
    deadline = time.monotonic() + timeout_sec
    acked = True
    for pub in list(node.publishers):
        left = max(0.0, deadline - time.monotonic())
        try:
            acked = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and acked
        except Exception:       # noqa: BLE001 (a destroyed publisher, a shut-down context)
            acked = False
    return acked


def run_node(make_node: Callable[[], Any], args: list[str] | None = None, *,
             done: Callable[[Any], Callable[[], bool] | None] | None = None,
             after_spin: Callable[[Any], None] | None = None, flush: bool = True) -> int:
    """The ``main()`` of a node: build it, spin until SIGINT/SIGTERM, shut down; the exit code.

    A start-up error the user can fix (a bad parameter or model) prints one ``ERROR: ...``
    line and gives 2; SIGINT or SIGTERM, even during start-up, give 0.  ``done(node)``: a
    condition that also ends the spin (:func:`spin_until_signal`), or None; ``after_spin
    (node)``: called once the spin ended without an exception; ``flush``: wait for the
    node's publishers' last messages to be acknowledged (:func:`flush_publishers`) before
    the node is destroyed.
    """
    import faulthandler
    import sys

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from ..errors import SandwichError

    # SIGUSR1 prints every thread's Python stack to stderr (at once, even while a thread is
    # in C code), so that `kill -USR1 <pid>` shows where a stuck node is
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    with signals_noted() as pending:        # see there: a signal ends it between callbacks
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        try:
            node = make_node()
        except SandwichError as err:
            print(f'ERROR: {err}', file=sys.stderr)
            rclpy.try_shutdown()
            return 2
        try:
            spin_until_signal(node, pending, done=None if done is None else done(node))
            if after_spin is not None:
                after_spin(node)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            if flush:
                flush_publishers(node)      # the last messages reach every subscriber
            node.destroy_node()
            rclpy.try_shutdown()
    return 0
