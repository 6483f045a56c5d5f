"""ROS 2 glue: the only subpackage that imports rclpy or message packages.

``conversions`` builds and parses the messages of DESIGN §5, ``params`` declares and
validates node parameters through the core configuration objects, and
``simulator_node`` / ``estimator_node`` are thin nodes over :mod:`sandwich_estimator.plant`
and :mod:`sandwich_estimator.pipeline`.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

#: the signals that end a node executable
SHUTDOWN_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def signals_deferred() -> Iterator[list[int]]:
    """Around ``rclpy.init(signal_handler_options=NO)`` and the node's construction.

    rclpy's signal handlers shut the context down from whichever thread takes the signal;
    one arriving while a node is being built makes the construction fail with RCLError
    ('context is invalid', a traceback and exit code 1) and, once under heavy load, left the
    process hanging. Inside this block SIGINT and SIGTERM are only noted in the
    yielded list; on leaving it Python's handlers are restored and rclpy's installed, so
    during spin rclpy handles them as usual. A caller that finds the list non-empty ends
    cleanly instead of spinning.
    """
    from rclpy.signals import SignalHandlerOptions, install_signal_handlers

    pending: list[int] = []

    def note(signum: int, frame: Any) -> None:
        pending.append(signum)

    previous = {s: signal.signal(s, note) for s in SHUTDOWN_SIGNALS}
    try:
        yield pending
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    install_signal_handlers(SignalHandlerOptions.ALL)
