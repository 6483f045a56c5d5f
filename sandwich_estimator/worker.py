"""The pipeline process of the offline estimate (:class:`bags._PipelineRunner`), and its
early start.

``sandwich estimate`` runs the filters in a forked process beside the reading and writing:
:func:`serve` takes blocks of samples from a queue and returns their batches.  numba's
compiled loop would do a long bag's filtering in a few tens of ms (≈ 0.08 µs per step,
against ≈ 5 µs for the generated scalar loop), but importing numba and setting it up
costs ≈ 0.3 + 0.2 s, as much as it saves on a one-hour bag.  So the command forks that
process at its very start (:func:`prestart`, called by :func:`cli.main` before the
command's own imports): the process imports numba and warms it up
(:func:`fast.warm_numba`) on the second CPU while the command imports, opens and reads
the bag, then reports ``('ready', numba)``.  The runner takes it (:func:`take`), holds the
blocks it reads until that report, then sends the pipelines (pickled, with their state)
and the blocks; the process runs numba's loop, the same numbers as the scalar loop.  A
process nobody takes is ended by :func:`stop` (``cli.main`` calls it on every way out, the
runner as soon as it runs in-process) or, should the command die, by itself within a
second of it.

Light on purpose: this module imports nothing beyond the standard library until
:func:`prestart` imports the filter modules (what the command imports first anyway).
"""

from __future__ import annotations

import os
import sys
from typing import Any, NamedTuple

#: seconds between the checks of an idle pipeline process that its parent still runs
POLL_S = 1.0


class Early(NamedTuple):
    proc: Any           #: the forked ``multiprocessing`` process
    jobs: Any           #: queue to it: ``(pipes, numba)`` first, then blocks, then None
    results: Any        #: queue from it: ``('ready', numba)`` first, then as :func:`serve`


_early: Early | None = None


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def can_fork() -> bool:
    """Fork only where it is cheap and safe: Linux, two CPUs, no other Python thread
    running here (a host with threads, e.g. a ROS executor, keeps everything in-process)."""
    import threading

    return (sys.platform.startswith('linux') and usable_cpus() >= 2
            and threading.active_count() == 1)


def _numba_installed() -> bool:
    if os.environ.get('SANDWICH_NO_NUMBA', '') not in ('', '0'):
        return False
    import importlib.util

    try:
        return importlib.util.find_spec('numba') is not None
    except (ImportError, ValueError):
        return False


def _get(jobs: Any, parent: int) -> Any:
    """The next job; once the parent process is gone, this process ends at once (nothing
    flushed: no one reads its queue any more)."""
    import queue

    while True:
        try:
            return jobs.get(timeout=POLL_S)
        except queue.Empty:
            if os.getppid() != parent:
                os._exit(0)


def serve(pipes: dict[str, Any], jobs: Any, results: Any, numba: bool,
          parent: int | None = None) -> None:
    """The pipeline process: blocks ``(stamp, u, velocity, snapshot positions)`` in,
    :meth:`EstimationPipeline.process_many`'s batches out (one list per block, in the order
    of ``pipes``), then, at the None that ends the input, the pipelines themselves (their
    counters and filter state).  ``numba``: the whole-sequence runs take numba's loop."""
    parent = os.getppid() if parent is None else parent
    try:
        if numba:
            from . import fast

            fast.have_numba()             # loaded: the whole-sequence runs take its loop
        while True:
            job = _get(jobs, parent)
            if job is None:
                results.put(('done', pipes))
                return
            stamp, u, vel, diag_at = job
            results.put(('batches', [p.process_many(stamp, u, vel, snapshots=diag_at)
                                     for p in pipes.values()]))
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        results.put(('error', f'{type(err).__name__}: {err}'))


def _early_main(jobs: Any, results: Any, parent: int) -> None:
    """The process :func:`prestart` forks: numba warmed up, ``('ready', numba)``, then
    :func:`serve` once the pipelines come (or nothing, if the parent ends it first)."""
    try:
        from . import fast, pipeline  # noqa: F401 - what the pipelines unpickle into

        try:
            numba = fast.warm_numba()     # not chosen yet: serve's fast.have_numba() does
        except Exception:  # noqa: BLE001 - a broken numba: the scalar loop (same numbers)
            numba = False
        results.put(('ready', numba))
        job = _get(jobs, parent)
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        results.put(('error', f'{type(err).__name__}: {err}'))
        return
    if job is None:
        return
    pipes, use_numba = job
    serve(pipes, jobs, results, use_numba and numba, parent)


def wanted(argv: list[str]) -> bool:
    """Whether the ``sandwich`` command line ``argv`` is an estimate that runs the pipelines
    in their own process (not ``--smooth``, which runs them in the command's)."""
    def smooth_or_help(arg: str) -> bool:    # argparse takes any unambiguous prefix
        word = arg.split('=', 1)[0]
        return arg == '-h' or (len(word) > 2 and ('--smooth'.startswith(word)
                                                  or '--help'.startswith(word)))

    return bool(argv) and argv[0] == 'estimate' and not any(map(smooth_or_help, argv[1:]))


def prestart(argv: list[str]) -> bool:
    """Fork the pipeline process now, for the command line ``argv`` (see the module
    docstring), if it is an estimate (:func:`wanted`) and numba is installed; whether it
    did."""
    global _early  # one early process per command
    if _early is not None or not wanted(argv) or not _numba_installed() or not can_fork():
        return False
    import multiprocessing

    # what both need, imported (and, without cached bytecode, compiled) once, before the fork
    from . import pipeline  # noqa: F401

    ctx = multiprocessing.get_context('fork')
    jobs, results = ctx.Queue(), ctx.Queue()
    proc = ctx.Process(target=_early_main, args=(jobs, results, os.getpid()),
                       name='sandwich-pipelines', daemon=True)
    proc.start()
    _early = Early(proc, jobs, results)
    return True


def early() -> Early | None:
    """The process :func:`prestart` forked, if it runs and nobody has taken it."""
    if _early is not None and not _early.proc.is_alive():
        stop()
    return _early


def take() -> Early | None:
    """:func:`early`, handed over: the caller sends it the pipelines and ends it."""
    global _early
    got = early()
    _early = None
    return got


def stop() -> None:
    """End the process :func:`prestart` forked if nobody took it."""
    global _early
    got, _early = _early, None
    if got is not None:
        got.proc.terminate()
        got.proc.join(timeout=5)
