"""ROS 2 glue: the only subpackage that imports rclpy or message packages.

``conversions`` builds and parses the messages of DESIGN §5, ``params`` declares and
validates node parameters through the core configuration objects, and
``simulator_node`` / ``estimator_node`` are thin nodes over :mod:`sandwich_estimator.plant`
and :mod:`sandwich_estimator.pipeline`.
"""

from __future__ import annotations

import contextlib
import ctypes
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


#: at most this long for a node's publishers' last messages to be acknowledged at its exit
FLUSH_SEC = 0.5
#: what is left of a node's exit once its own work is done (a recorder's bag finished, the
#: last messages acknowledged) gets this long: destroying the node and its DDS participant,
#: rclpy's shutdown and the interpreter's exit take 0.1-0.4 s, up to ~1 s on a loaded machine
TEARDOWN_DEADLINE_SEC = 1.2


class _Timespec(ctypes.Structure):
    _fields_ = [('tv_sec', ctypes.c_long), ('tv_nsec', ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [('it_interval', _Timespec), ('it_value', _Timespec)]


class _SigevThread(ctypes.Structure):
    _fields_ = [('function', ctypes.c_void_p), ('attribute', ctypes.c_void_p)]


class _SigevUnion(ctypes.Union):
    _fields_ = [('pad', ctypes.c_int * 12), ('tid', ctypes.c_int), ('thread', _SigevThread)]


class _Sigevent(ctypes.Structure):      # glibc's struct sigevent (64 bytes on Linux)
    _fields_ = [('sigev_value', ctypes.c_void_p), ('sigev_signo', ctypes.c_int),
                ('sigev_notify', ctypes.c_int), ('un', _SigevUnion)]


_SIGEV_THREAD = 2
_CLOCK_MONOTONIC = 1
#: the armed timer (kept so that nothing frees it); see :func:`arm_exit_deadline`
_DEADLINE: list[Any] = []


def arm_exit_deadline(seconds: float = TEARDOWN_DEADLINE_SEC, code: int = 0) -> str:
    """End this process with ``code`` in ``seconds`` from now, unless it has ended by then;
    called once a node's own work is done, before the middleware's teardown.

    CI once saw one estimator of 40 still running 10 s after SIGINT, its start-up line its
    only output (about 2300 exits here, under load too, did not reproduce it). The Python
    side of the exit is bounded everywhere; what is not is the C++ teardown (the node's and
    the DDS participant's destruction, rclpy's shutdown, the interpreter's exit), and rclpy
    holds the GIL through it, so no Python thread could act. A POSIX timer whose expiry
    calls libc's ``_exit(code)`` on a thread of its own does (glibc's SIGEV_THREAD). Just
    before it, faulthandler prints every thread's Python stack to stderr under
    ``Timeout (0:00:01.650000)!``: that is what a cut-short exit leaves. What is given up is
    the participant's goodbye (other nodes see it leave after its lease) and the removal of
    its shared-memory files (they stay in /dev/shm, as after a SIGKILL).

    Returns how it was armed: ``'timer'``, or ``'faulthandler'`` where there is no
    ``timer_create`` (that one ends the process with code 1), or ``''`` when ``seconds``
    is not positive.
    """
    import faulthandler
    import sys

    if not seconds > 0:
        return ''
    warn = max(0.01, seconds - 0.05)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        event = _Sigevent(sigev_value=code or None, sigev_notify=_SIGEV_THREAD)
        event.un.thread.function = ctypes.cast(libc._exit, ctypes.c_void_p).value
        timer = ctypes.c_void_p()
        if libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer)) != 0:
            raise OSError(ctypes.get_errno(), 'timer_create failed')
        whole = int(seconds)
        spec = _Itimerspec(it_value=_Timespec(whole, int((seconds - whole) * 1e9)))
        if libc.timer_settime(timer, 0, ctypes.byref(spec), None) != 0:
            raise OSError(ctypes.get_errno(), 'timer_settime failed')
    except (OSError, AttributeError, ValueError):
        faulthandler.dump_traceback_later(seconds, exit=True, file=sys.stderr)
        return 'faulthandler'
    _DEADLINE.append((timer, event))
    sys.stdout.flush()
    sys.stderr.flush()
    faulthandler.dump_traceback_later(warn, exit=False, file=sys.stderr)
    return 'timer'


def run_node(make_node: Callable[[], Any], args: list[str] | None = None, *,
             done: Callable[[Any], Callable[[], bool] | None] | None = None,
             after_spin: Callable[[Any], None] | None = None, flush: bool = True,
             finish: Callable[[Any], None] | None = None) -> int:
    """The ``main()`` of a node: build it, spin until SIGINT/SIGTERM, shut down; the exit code.

    A start-up error the user can fix (a bad parameter or model) prints one ``ERROR: ...``
    line and gives 2; SIGINT or SIGTERM, even during start-up, give 0.  ``done(node)``: a
    condition that also ends the spin (:func:`spin_until_signal`), or None; ``after_spin
    (node)``: called once the spin ended without an exception; ``flush``: wait for the
    node's publishers' last messages to be acknowledged (:func:`flush_publishers`) before
    the node is destroyed; ``finish(node)``: the rest of the node's own work (a recorder
    finishes its bag), first.  After a clean spin, the flush and the middleware's teardown
    then get :data:`FLUSH_SEC` + :data:`TEARDOWN_DEADLINE_SEC` (:func:`arm_exit_deadline`):
    that deadline stays armed after the return, to cover the interpreter's exit too, so this
    is an executable's ``main`` (the process ends within that time); a program that goes on
    after one node builds the node class itself.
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
        clean = False
        try:
            spin_until_signal(node, pending, done=None if done is None else done(node))
            if after_spin is not None:
                after_spin(node)
            clean = True
        except (KeyboardInterrupt, ExternalShutdownException):
            clean = True
        finally:
            if finish is not None:
                finish(node)
            if clean:                       # an error's traceback and exit code stay its own
                arm_exit_deadline(TEARDOWN_DEADLINE_SEC + (FLUSH_SEC if flush else 0.0))
            if flush:                       # the last messages reach every subscriber
                flush_publishers(node, FLUSH_SEC)
            node.destroy_node()
            rclpy.try_shutdown()
    return 0
