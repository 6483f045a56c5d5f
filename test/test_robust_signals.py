"""Issue 5 (item 12): SIGINT and SIGTERM end a busy estimator process cleanly.

``estimator_node`` processes (the installed executable, ``mkf``) take ``joint_states``
from one ``simulator_node`` publishing as fast as it can (``speed_factor`` 1000); each
gets one signal while it is busy. It must exit with code 0 within 2 s, without a
traceback. 20 of each signal, two processes at a time (one of each signal) while up to
``WAVE`` run (and start) side by side: the start-up cost is shared, and every exit
happens under the load of the others.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray

from sandwich_estimator.ros import conversions as conv
from sandwich_estimator.testing.harness import (
    Harness,
    NodeProcess,
    domain_env,
    fresh_domain_id,
)

pytestmark = pytest.mark.ros

RUNS_PER_SIGNAL = 20
WAVE = 4                    #: estimator processes at a time
AT_ONCE = 2                 #: of which get their signal together (one SIGINT, one SIGTERM)
EXIT_WITHIN_SEC = 2.0
BUSY_SAMPLES = 50           #: samples an estimator has taken before it gets its signal
#: mkf keeps up with ~2.5 k samples/s here; the default imm (~0.5–1 ms per step) falls
#: behind at full rate, and then each sample after a stretch the DDS queue dropped costs up
#: to max_fill predict steps, which is what the exit waits for (see the report of issue 5)
FILTER = 'mkf'


def _exit_time(p: NodeProcess, sent: float, out: dict[str, float]) -> None:
    """Wait for ``p`` to end (at most 10 s); its time from ``sent`` goes into ``out``."""
    try:
        p.popen.wait(timeout=EXIT_WITHIN_SEC + 8.0)
    except subprocess.TimeoutExpired:
        return
    out[p.name] = time.monotonic() - sent


def test_sigint_and_sigterm_at_full_rate_exit_cleanly_within_two_seconds(
        ros_install: Any, tmp_path: Path) -> None:
    domain = fresh_domain_id()
    env = domain_env(domain, ros_install.env)
    signals = [signal.SIGINT, signal.SIGTERM] * RUNS_PER_SIGNAL
    t_start = time.monotonic()
    times: dict[str, float] = {}
    procs: list[NodeProcess] = []
    with Harness(domain_id=domain) as h:
        diag = h.collect(DiagnosticArray, '/diagnostics')
        latest: dict[str, dict[str, str]] = {}

        def taken(name: str) -> int:
            for m in diag.messages[len(diag.messages) - 50:]:
                for s in m.status:
                    if s.name == f'/{name}: state estimate':
                        latest[name] = conv.status_values(s)
            return int(latest.get(name, {}).get('samples', 0))

        sim = NodeProcess('simulator', [ros_install.exe('simulator_node'), '--ros-args',
                                        '-p', 'speed_factor:=1000.0'],
                          log_dir=tmp_path, env=env, cwd=tmp_path)
        try:
            running: list[NodeProcess] = []
            while len(times) < len(signals):
                while len(running) < WAVE and len(procs) < len(signals):   # keep WAVE going
                    name = f'estimator_{len(procs)}'
                    p = NodeProcess(name, [ros_install.exe('estimator_node'), '--ros-args',
                                           '-r', f'__node:={name}', '-p', f'filter:={FILTER}',
                                           '-p', 'diagnostics_period:=0.5'],
                                    log_dir=tmp_path, env=env, cwd=tmp_path)
                    procs.append(p)
                    running.append(p)
                pair, running = running[:AT_ONCE], running[AT_ONCE:]

                def busy(pair: list[NodeProcess] = pair) -> bool:
                    for q in (sim, *pair):
                        if q.returncode is not None:
                            raise AssertionError(f'{q.name} ended early\n{q.describe()}')
                    return all(taken(p.name) >= BUSY_SAMPLES for p in pair)

                h.spin_until(busy, timeout_sec=60.0, what=f'{[p.name for p in pair]} busy')
                waiters = []
                for p in pair:
                    sent = time.monotonic()
                    p.popen.send_signal(signals[procs.index(p)])
                    waiters.append(threading.Thread(target=_exit_time, args=(p, sent, times)))
                    waiters[-1].start()
                # the test's subscription goes on taking /diagnostics meanwhile, as a
                # subscriber in use does (the exiting node flushes its last messages to it)
                h.spin_until(lambda ws=waiters: not any(w.is_alive() for w in ws),
                             timeout_sec=EXIT_WITHIN_SEC + 10.0, what='the exits')
                for w in waiters:
                    w.join()
                for p in pair:
                    if p.name not in times:
                        raise AssertionError(f'{p.name} still running {EXIT_WITHIN_SEC + 8:g} s '
                                             f'after its signal\n{p.describe()}\n{p.stacks()}')
        finally:
            for p in procs:
                if p.returncode is None:
                    p.stop(signal.SIGKILL, timeout_sec=5.0)
            sim_code = sim.stop(signal.SIGINT)
    elapsed = time.monotonic() - t_start
    assert sim_code == 0 and 'Traceback' not in sim.stderr(), sim.describe()
    by_signal: dict[str, list[float]] = {'SIGINT': [], 'SIGTERM': []}
    for p, sig in zip(procs, signals):
        assert p.name in times, f'{p.name} did not end within {EXIT_WITHIN_SEC + 8.0} s after ' \
                                f'{sig.name}\n{p.describe()}'
        by_signal[sig.name].append(times[p.name])
    summary = ', '.join(f'{name}: {len(t)} runs, exit after median {np.median(t):.3f} s, p90 '
                        f'{np.quantile(t, 0.9):.3f} s, max {max(t):.3f} s'
                        for name, t in by_signal.items())
    # a DDS teardown cut short by the exit deadline (ros.arm_exit_deadline) leaves its stacks
    cut = [p.name for p in procs if 'Timeout (' in p.stderr()]
    print(f'{summary}; {elapsed:.1f} s in all for {len(procs)} processes, waves of {WAVE}; '
          f'teardown cut short by the exit deadline: {len(cut)} {cut}')
    for p, sig in zip(procs, signals):
        assert p.returncode == 0, f'{sig.name}: {p.describe()}'
        assert 'Traceback' not in p.stderr() + p.stdout(), p.describe()
        assert times[p.name] <= EXIT_WITHIN_SEC, (f'{p.name} took {times[p.name]:.3f} s to end '
                                                  f'after {sig.name}')
    assert all(len(t) == RUNS_PER_SIGNAL for t in by_signal.values())


# --------------------------------------------------------------------------- the exit deadline

DEADLINE_SCRIPT = """
import sys, threading
from sandwich_estimator.ros import arm_exit_deadline
print(arm_exit_deadline(float(sys.argv[1]), code=int(sys.argv[2])), flush=True)
if sys.argv[3] == 'hang':
    threading.Event().wait()        # a teardown that never returns
sys.exit(5)
"""


@pytest.mark.parametrize('code', [0, 3])
def test_the_exit_deadline_ends_a_process_whose_teardown_hangs(code: int) -> None:
    """Once armed, the process ends with ``code`` when the deadline passes, after printing
    its threads' stacks; a process that ends first keeps its own exit code and prints none."""
    hung = subprocess.run([sys.executable, '-c', DEADLINE_SCRIPT, '0.4', str(code), 'hang'],
                          capture_output=True, text=True, timeout=30, check=False)
    assert hung.stdout.split() == ['timer'], hung.stdout
    assert hung.returncode == code, hung.stderr
    assert 'Timeout (' in hung.stderr and 'most recent call first' in hung.stderr
    assert "in wait" in hung.stderr and 'Traceback' not in hung.stderr
    ended = subprocess.run([sys.executable, '-c', DEADLINE_SCRIPT, '5', str(code), 'end'],
                           capture_output=True, text=True, timeout=30, check=False)
    assert ended.returncode == 5 and ended.stderr == '', ended.stderr
