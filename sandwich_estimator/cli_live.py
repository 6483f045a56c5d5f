"""``sandwich`` subcommands over the live nodes: ``demo`` and ``latency``.

Both start DDS, so both first move into a private network namespace that has only loopback
(DESIGN §6): they re-run themselves under ``unshare -n`` (root) or ``unshare -rn``, and only
where neither works fall back to loopback-only discovery with a warning.

- ``demo`` (README command 1): ``simulator_node``, three ``estimator_node`` processes named
  after their filters (``mkf``, the MKF; ``kf``, the conventional KF it is compared with;
  ``imm``, the node's default) and a ``recorder_node`` run as separate processes on
  loopback at real time for ~30 s of the X-axis rig, while this process listens; then it
  prints the samples, the zone time shares, the RMSE of each filter against the
  simulator's truth, a check that the core on the same samples gives the same estimates,
  the latency, and the bag it recorded (``out/demo_<time>``, or ``--record DIR``) with the
  commands that evaluate and plot it.
- ``latency``: ``estimator_node`` in its own process fed at 50 Hz from this one; prints the
  median and p99 of receive ``joint_states`` → publish ``~/state`` (the node's own figure)
  and of the round trip seen from here.

:func:`run_load` (issue 5 item 13; ``sandwich bench --only load`` and ``test/test_load.py``)
runs estimator processes, one namespace per axis, fed by simulators paced to a multiple of
the model's rate (:func:`simulators_main`), and reports per estimator the samples sent,
received and lost, its latency figures and its memory over the run.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import random
import shlex
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from . import topics
from .cli import command
from .errors import ConfigError, SandwichError
from .evaluation import l2_rms
from .model import ZONES, load_model

ESTIMATOR_MODULE = 'sandwich_estimator.ros.estimator_node'
SIMULATOR_MODULE = 'sandwich_estimator.ros.simulator_node'
RECORDER_MODULE = 'sandwich_estimator.ros.recorder_node'
#: the demo's estimators, each an estimator_node named after its filter (the namespaces
#: ``sandwich estimate --filter mkf --filter kf --filter imm`` writes): the MKF and the
#: conventional KF of the paper's comparison (issue 3), and the node's default
DEMO_FILTERS = ('mkf', 'kf', 'imm')
#: where the demo's bag goes unless --record says otherwise (under the current directory)
DEMO_OUT = Path('out')
DISCOVERY_TIMEOUT = 60.0
#: DESIGN §2, xaxis at Q = 1e-4·I, R = 1e-3 (seeds 0–4, 3000 samples): L2 RMSE / the oracle's
DESIGN_XAXIS = {'mkf': 1.40, 'kf': 4.95}



class LiveError(SandwichError, RuntimeError):
    """A live run failed: a node process ended early, or discovery or samples timed out."""


# --------------------------------------------------------------------------- the network rule


def _private_network() -> bool:
    return {name for _, name in socket.if_nameindex()} <= {'lo'}


def _ip_command() -> str | None:
    found = shutil.which('ip')
    if found:
        return found
    for candidate in ('/usr/sbin/ip', '/sbin/ip', '/usr/bin/ip', '/bin/ip'):
        if os.access(candidate, os.X_OK):
            return candidate
    return None


def ensure_private_network(argv: Sequence[str]) -> str:
    """Re-run ``sandwich ARGV`` in a loopback-only network namespace unless already in one.

    Returns a description of where this process runs (if it returns at all: on success
    the process is replaced). Where no namespace can be made, sets loopback-only discovery
    and warns.
    """
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_STATIC_PEERS'] = ''
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 101)))
    unshare, ip = shutil.which('unshare'), _ip_command()
    if _private_network():
        if ip:      # a fresh namespace starts with loopback down
            subprocess.run([ip, 'link', 'set', 'lo', 'up'], stdin=subprocess.DEVNULL,
                           capture_output=True, check=False)
        return 'private network namespace (loopback only)'
    if unshare and ip:
        modes = (['-n'] if os.geteuid() == 0 else []) + ['-rn']
        for mode in modes:
            probe = subprocess.run([unshare, mode, ip, 'link', 'set', 'lo', 'up'],
                                   stdin=subprocess.DEVNULL, capture_output=True, check=False)
            if probe.returncode == 0:
                os.environ['SANDWICH_NETNS'] = '1'
                inner = f'{ip} link set lo up && exec "$@"'
                cmd = [unshare, mode, 'sh', '-c', inner, 'sh', sys.executable, '-c', _MAIN, *argv]
                sys.stdout.flush()
                sys.stderr.flush()
                _exec(cmd)
    print('WARNING: cannot create a private network namespace (unshare -n / -rn failed, or '
          "no 'ip'); running with loopback-only discovery only "
          f'(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]})',
          file=sys.stderr)
    return 'loopback-only discovery (no private network namespace)'


#: run ``sandwich ARGV`` (``python -m sandwich_estimator.cli`` would register the subcommands
#: into a second copy of the module)
_MAIN = 'import sys; from sandwich_estimator.cli import main; sys.exit(main(sys.argv[1:]))'


def _exec(cmd: list[str]) -> NoReturn:
    os.execv(cmd[0], cmd)


# --------------------------------------------------------------------------- helpers


def _quantiles_ms(values_ns: Sequence[float]) -> dict[str, float]:
    if len(values_ns) == 0:
        return {'p50': math.nan, 'p99': math.nan, 'max': math.nan, 'n': 0}
    a = np.asarray(values_ns, dtype=float) / 1e6
    return {'p50': float(np.median(a)), 'p99': float(np.quantile(a, 0.99)),
            'max': float(np.max(a)), 'n': int(a.size)}


def _node_cmd(module: str, *ros_args: str) -> list[str]:
    return [sys.executable, '-m', module, '--ros-args', '--log-level', 'warn', *ros_args]


class _Processes:
    """The node processes of a run; stops them all (SIGINT) and reports bad exits."""

    def __init__(self, log_dir: Path) -> None:
        from .testing.harness import NodeProcess

        self._cls = NodeProcess
        self.log_dir = log_dir
        self.procs: list[Any] = []

    def start(self, name: str, cmd: list[str]) -> Any:
        env = dict(os.environ, PYTHONUNBUFFERED='1')
        proc = self._cls(name, cmd, log_dir=self.log_dir, env=env, require_private=False)
        self.procs.append(proc)
        return proc

    def check_alive(self) -> bool:
        for p in self.procs:
            if p.returncode is not None:
                msg = f'{p.name} ended early with exit code {p.returncode}: {_last_line(p)}'
                raise LiveError(msg)
        return True

    def stop_one(self, p: Any) -> None:
        """SIGINT one process now; a bad exit is reported by :meth:`stop` with the others."""
        p.stop(signal.SIGINT)

    def stop(self) -> list[str]:
        problems = []
        for p in reversed(self.procs):
            code = p.stop(signal.SIGINT)
            if code != 0 or 'Traceback' in p.stderr():
                problems.append(f'{p.name} exited with code {code}: {_last_line(p)}')
        return problems


def _last_line(p: Any) -> str:
    lines = [line for line in p.stderr().splitlines() if line.strip()]
    return lines[-1] if lines else '(no output)'


def _harness() -> Any:
    from .testing.harness import Harness

    return Harness(require_private=False)


def _diag_latency(diags: Any, node: str) -> dict[str, float]:
    """The node's own latency figures from its last /diagnostics message."""
    from .ros import conversions as conv

    name = f'/{node}: state estimate'
    for msg in reversed(diags.messages):
        for status in msg.status:
            if status.name == name:
                v = conv.status_values(status)
                return {'p50': float(v.get('latency p50 (ms)', 'nan')),
                        'p99': float(v.get('latency p99 (ms)', 'nan')),
                        'samples': float(v.get('samples', 'nan')),
                        'skipped': float(v.get('skipped', 'nan')),
                        'gaps': float(v.get('gaps', 'nan'))}
    return {'p50': math.nan, 'p99': math.nan, 'samples': math.nan, 'skipped': math.nan,
            'gaps': math.nan}


# --------------------------------------------------------------------------- demo


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--seconds', type=float, default=30.0,
                   help='how long the simulator runs, in s of real time (default 30)')
    p.add_argument('--model', default='xaxis', help='built-in model or model file (default xaxis)')
    p.add_argument('--seed', type=int, default=1, help='seed of the plant noise (default 1)')
    p.add_argument('--burn-in', type=int, default=200,
                   help='samples dropped from the RMSE (default 200)')
    p.add_argument('--record', metavar='DIR', default=None,
                   help='bag directory to record the live topics into (default: '
                        'out/demo_<date>_<time>; must not exist)')
    p.add_argument('--no-record', action='store_true', help='record no bag')
    p.add_argument('--json', action='store_true', help='print a JSON object instead of text')


def default_record_path(now: float | None = None) -> Path:
    """``out/demo_<YYYYmmdd>_<HHMMSS>`` (local time), with a suffix if that exists."""
    stamp = time.strftime('%Y%m%d_%H%M%S', time.localtime(now))
    path = DEMO_OUT / f'demo_{stamp}'
    for i in itertools.count(2):
        if not path.exists():
            return path
        path = DEMO_OUT / f'demo_{stamp}_{i}'
    raise AssertionError('unreachable')


def recorded_topics(filters: Sequence[str] = DEMO_FILTERS,
                    probabilities: Sequence[str] = ('imm',)) -> list[str]:
    """The live topics of the demo: joint_states, truth/*, each estimator's, /diagnostics."""
    out = ['/' + t for t in (topics.JOINT_STATES, topics.TRUTH_STATE, topics.TRUTH_ZONE,
                             topics.TRUTH_BACKLASH)]
    for f in filters:
        names = [topics.EST_STATE, topics.EST_COVARIANCE, topics.EST_ZONE, topics.EST_BACKLASH]
        if f in probabilities:
            names.append(topics.EST_ZONE_PROBABILITIES)
        out += [topics.estimator_topic(f, t) for t in names]
    out.append(topics.DIAGNOSTICS)
    return out


def demo_commands(bag: Path | str) -> list[str]:
    """The commands that evaluate and plot a demo bag: it holds the truth as well, and the
    recorder wrote the model into its metadata."""
    q = shlex.quote(str(bag))
    return [f'sandwich evaluate {q} --truth {q}',
            f'sandwich plot {q} --truth {q} --dir {shlex.quote(str(Path(bag) / "figures"))}']


@dataclass
class DemoResult:
    model: str
    seconds: float
    seed: int
    network: str
    domain_id: str
    samples: int = 0
    rate_hz: float = math.nan
    estimates: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, float] = field(default_factory=dict)
    gaps: dict[str, float] = field(default_factory=dict)
    zone_shares: dict[str, dict[int, float]] = field(default_factory=dict)
    burn_in: int = 200
    rmse: dict[str, list[float]] = field(default_factory=dict)
    l2: dict[str, float] = field(default_factory=dict)
    rmse_samples: int = 0
    scored_samples: dict[str, int] = field(default_factory=dict)
    offline_max_diff: dict[str, float] = field(default_factory=dict)
    latency_node: dict[str, dict[str, float]] = field(default_factory=dict)
    latency_listener: dict[str, dict[str, float]] = field(default_factory=dict)
    state_names: list[str] = field(default_factory=list)
    n1: int = 0
    zone_probabilities: dict[str, int] = field(default_factory=dict)  #: messages received
    #: the recorded bag: path, message count per topic (from its metadata.yaml), commands
    bag: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


def run_demo(*, model_name: str, seconds: float, seed: int, burn_in: int, network: str,
             record: Path | None = None, log: Any = print) -> DemoResult:
    """Run the demo's processes and listen; the figures (see :func:`format_demo`).

    With ``record``, a ``recorder_node`` process records :func:`recorded_topics` into that
    bag directory. It is subscribed to every one of them before the first sample (this
    process starts the simulator once the recorder is seen on every estimator topic, and
    the simulator waits until the estimators, the recorder and this listener are matched
    on joint_states and the last two on each truth topic) and stopped with SIGINT, which
    finishes the bag, after the last estimates arrived here.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray, UInt8

    model = load_model(model_name)          # a bad model fails here, before any process
    result = DemoResult(model=model.name, seconds=seconds, seed=seed, network=network,
                        domain_id=os.environ.get('ROS_DOMAIN_ID', '0'), burn_in=burn_in,
                        state_names=model.state_names, n1=model.n1)
    names = {f: f for f in DEMO_FILTERS}
    wanted = recorded_topics(DEMO_FILTERS) if record is not None else []
    with tempfile.TemporaryDirectory(prefix='sandwich-demo-') as tmp, _harness() as h:
        procs = _Processes(Path(tmp))
        truth = h.collect(JointState, topics.TRUTH_STATE)
        truth_zone = h.collect(UInt8, topics.TRUTH_ZONE)
        truth_v = h.collect(Float64, topics.TRUTH_BACKLASH)
        states = {f: h.collect(JointState, topics.estimator_topic(n, topics.EST_STATE))
                  for f, n in names.items()}
        zone = h.collect(UInt8, topics.estimator_topic(names['mkf'], topics.EST_ZONE))
        probs = h.collect(Float64MultiArray, topics.estimator_topic(
            names['imm'], topics.EST_ZONE_PROBABILITIES))
        diags = h.collect(DiagnosticArray, topics.DIAGNOSTICS)
        heard = {c.topic for c in (truth, truth_zone, truth_v, zone, probs, diags,
                                   *states.values())}
        recorder = None

        def recorder_on(topic_names: Sequence[str]) -> bool:
            """The recorder subscribes each topic: seen from here, one subscriber more than
            this listener and the estimators (on joint_states) account for."""
            node = h.listener
            others = {'/' + topics.JOINT_STATES: len(names)}
            return all(node.count_subscribers(t) >= 1 + others.get(t, 0) + (
                t.lstrip('/') in heard or t in heard) for t in topic_names)

        try:
            t0 = time.monotonic()
            if record is not None:
                recorder = procs.start('recorder', _node_cmd(
                    RECORDER_MODULE, '-p', f'output:={record}', '-p', f'model:={model_name}',
                    '-p', f'topics:=[{",".join(wanted)}]'))
            for f, n in names.items():
                procs.start(n, _node_cmd(ESTIMATOR_MODULE, '-r', f'__node:={n}',
                                         '-p', f'filter:={f}', '-p', f'model:={model_name}'))
            sim_topics = wanted[:4]
            h.spin_until(lambda: procs.check_alive() and all(
                c.subscription.get_publisher_count() >= 1 for c in states.values())
                and recorder_on([t for t in wanted if t not in sim_topics]),
                timeout_sec=DISCOVERY_TIMEOUT, what='the estimators (and the recorder)')
            # the estimators, the recorder and this listener subscribe joint_states
            subscribers = len(names) + 1 + (record is not None)
            procs.start('simulator', _node_cmd(
                SIMULATOR_MODULE, '-p', f'model:={model_name}', '-p', f'seed:={seed}',
                '-p', f'wait_for_subscribers:={subscribers}',
                '-p', f'wait_for_truth_subscribers:={1 + (record is not None)}'))
            h.spin_until(lambda: procs.check_alive() and recorder_on(sim_topics),
                         timeout_sec=DISCOVERY_TIMEOUT, what='the simulator (and the recorder)')
            joint = h.collect(JointState, topics.JOINT_STATES)     # the last subscriber
            h.spin_until(lambda: procs.check_alive() and len(joint) > 0,
                         timeout_sec=DISCOVERY_TIMEOUT, what='the first sample')
            log(f'  nodes up and connected after {time.monotonic() - t0:.1f} s; '
                f'running {seconds:g} s at real time')
            start = time.monotonic()
            for report in [*np.arange(10.0, seconds, 10.0), seconds]:
                h.spin_until(lambda until=float(report): procs.check_alive() and (
                    time.monotonic() - start >= until),
                    timeout_sec=seconds + 10.0, what='the run')
                if report < seconds:
                    log(f'  {report:4.0f} s: {len(joint)} samples')
            stop_ns = time.monotonic_ns()
            procs.procs[-1].stop(signal.SIGINT)      # the simulator first: no new samples
            h.settle([joint, truth, truth_zone, truth_v, zone, probs, *states.values()])
            # one more /diagnostics from each estimator, with the final counts
            n_diag = len(diags)
            h.spin_until(lambda: len(diags) >= n_diag + len(names), timeout_sec=3.0,
                         what='/diagnostics')
            if recorder is not None:                 # SIGINT finishes the bag
                procs.stop_one(recorder)
        finally:
            result.problems = procs.stop()
        _demo_figures(result, model, joint, truth, truth_zone, truth_v, zone, states, diags,
                      names, stop_ns)
        result.zone_probabilities = {'imm': len(probs)}
    if record is not None:
        result.bag = _recorded(record, result.problems)
    return result


def _recorded(path: Path, problems: list[str]) -> dict[str, Any]:
    """What the recorder left: the path, message counts per topic from metadata.yaml."""
    from . import bags

    out: dict[str, Any] = {'path': str(path)}
    try:
        info = bags.bag_info(path)
    except SandwichError as err:
        problems.append(f'recorder: no bag at {path}: {err}')
        return out
    out['counts'] = {t: e.count for t, e in sorted(info.topics.items())}
    out['messages'] = info.message_count
    out['commands'] = demo_commands(path)
    return out


def _demo_figures(result: DemoResult, model: Any, joint: Any, truth: Any, truth_zone: Any,
                  truth_v: Any, zone: Any, states: dict[str, Any], diags: Any,
                  names: dict[str, str], stop_ns: int) -> None:
    from .filters import make_estimator
    from .pipeline import EstimationPipeline, PipelineConfig
    from .ros import conversions as conv

    result.samples = len(joint)
    # the rate over what arrived while this process listened at real time (what it takes
    # after it asked the simulator to stop arrives as late as the stop took)
    running = [t for t in joint.arrivals_ns if t <= stop_ns]
    if len(running) > 1:
        span = (running[-1] - running[0]) / 1e9
        result.rate_hz = (len(running) - 1) / span if span > 0 else math.nan
    parsed = [conv.parse_joint_state(m, topics.DEFAULT_JOINT) for m in joint.messages]
    samples = [s for s in parsed if isinstance(s, conv.JointSample)]
    joint_arrival = {conv.stamp_to_ns(m.header.stamp): t
                     for m, t in zip(joint.messages, joint.arrivals_ns)}
    truth_x = {conv.stamp_to_ns(m.header.stamp): np.array(m.position) for m in truth.messages}
    for label, msgs in (('truth', truth_zone.messages), ('mkf', zone.messages)):
        z = np.array([m.data for m in msgs])
        result.zone_shares[label] = {i: float(np.mean(z == i)) if z.size else math.nan
                                     for i in ZONES}
    stamps = sorted(truth_x)
    scored = set(stamps[result.burn_in:])
    def score(f: str, x_by_stamp: dict[int, np.ndarray], within: set[int] = scored) -> None:
        errs = [x_by_stamp[s] - truth_x[s] for s in sorted(within & set(x_by_stamp))]
        if errs:
            rmse = np.sqrt(np.mean(np.array(errs) ** 2, axis=0))
            result.rmse[f] = rmse.tolist()
            result.l2[f] = l2_rms(rmse, model.n1)
            result.rmse_samples = max(result.rmse_samples, len(errs))
            result.scored_samples[f] = len(errs)

    for f, c in states.items():
        result.estimates[f] = len(c)
        d = _diag_latency(diags, names[f])
        result.latency_node[f] = {'p50': d['p50'], 'p99': d['p99']}
        result.skipped[f], result.gaps[f] = d['skipped'], d['gaps']
        live = {conv.stamp_to_ns(m.header.stamp): (np.array(m.position), t)
                for m, t in zip(c.messages, c.arrivals_ns)}
        score(f, {s: x for s, (x, _) in live.items()})
        result.latency_listener[f] = _quantiles_ms(
            [t - joint_arrival[s] for s, (_, t) in live.items() if s in joint_arrival])
        # the core on the very samples the listener received (the estimator got the same)
        if samples and set(live) == {s.stamp_ns for s in samples}:
            pipeline = EstimationPipeline(model, PipelineConfig(filter=f))
            diffs = [np.max(np.abs(o.result.x - live[o.stamp_ns][0]))
                     for o in (pipeline.process(*s) for s in samples) if o is not None]
            result.offline_max_diff[f] = float(max(diffs)) if diffs else math.nan
    # the oracle (offline, told the true zones and v[k−1]): the accuracy limit of DESIGN §2.
    # truth/zone and truth/backlash_output carry no stamp: the simulator stopped first, so
    # their last m messages belong to the last m samples (a late subscription misses the
    # first ones, never the last)
    m = min(len(truth_zone), len(truth_v), len(samples))
    tail = samples[len(samples) - m:]
    period = round(model.sample_time * 1e9)
    if m > 1 and all(b.stamp_ns - a.stamp_ns == period for a, b in itertools.pairwise(tail)):
        oracle = make_estimator('oracle', model)
        run = oracle.run(np.array([s.effort for s in tail]),
                         np.array([s.velocity for s in tail]) * model.velocity_scale,
                         truth=(np.array([x.data for x in truth_zone.messages[-m:]]),
                                np.array([x.data for x in truth_v.messages[-m:]])))
        # scored after its own burn-in, should it start late
        own = {s.stamp_ns for s in tail[result.burn_in:]}
        score('oracle', {s.stamp_ns: x for s, x in zip(tail, run.x)}, scored & own)


def format_demo(r: DemoResult) -> str:
    zone_names = {1: 'up', 2: 'memory', 3: 'down'}
    lines = [
        '',
        (f'samples       {r.samples} from the simulator at {r.rate_hz:.2f} Hz; estimated: '
         + ', '.join(f'{f} {n}' for f, n in r.estimates.items())
         + '; skipped ' + ', '.join(f'{f} {_int(v)}' for f, v in r.skipped.items())
         + '; gaps ' + ', '.join(f'{f} {_int(v)}' for f, v in r.gaps.items())),
        'zone shares   ' + '   '.join(
            f'{label}: ' + ', '.join(f'{zone_names[i]} {100 * s:.1f} %' for i, s in shares.items())
            for label, shares in r.zone_shares.items()),
        '',
        (f'RMSE against the simulator\'s truth ({r.rmse_samples} samples after the first '
         f'{r.burn_in})'),
    ]
    head = ['filter', *r.state_names, 'L2 RMS']
    oracle = r.l2.get('oracle')
    if oracle:
        head.append('/ oracle')
    rows = [[f, *(f'{e:.4g}' for e in rmse), f'{r.l2[f]:.4g}',
             *([f'{r.l2[f] / oracle:.2f}'] if oracle else [])] for f, rmse in r.rmse.items()]
    widths = [max(len(x[i]) for x in [head, *rows]) for i in range(len(head))]
    for row in [head, *rows]:
        lines.append('  ' + '  '.join(c.ljust(w) for c, w in zip(row, widths)))
    if oracle:
        n_oracle = r.scored_samples.get('oracle', 0)
        lines.append('  oracle: offline, on the same samples, told the true zones and v[k−1] '
                     '(the accuracy limit)'
                     + ('' if n_oracle == r.rmse_samples else f'; {n_oracle} samples: the '
                        'truth topics joined late'))
    if 'mkf' in r.l2 and 'kf' in r.l2:
        ratio = r.l2['kf'] / r.l2['mkf']
        ref = ''
        if r.model == 'xaxis':
            ref = (f'   (DESIGN §2, seeds 0–4 x 3000 samples: {DESIGN_XAXIS["kf"]:.2f} / '
                   f'{DESIGN_XAXIS["mkf"]:.2f} = {DESIGN_XAXIS["kf"] / DESIGN_XAXIS["mkf"]:.2f} '
                   'at the model\'s noise)')
        lines.append(f'  L2 RMS kf / mkf: {ratio:.2f}{ref}')
    if 'imm' in r.l2 and 'mkf' in r.l2:
        lines.append(f'  L2 RMS mkf / imm: {r.l2["mkf"] / r.l2["imm"]:.2f}, kf / imm: '
                     f'{r.l2["kf"] / r.l2["imm"]:.2f}   (imm: the estimator node\'s default)'
                     if 'kf' in r.l2 else
                     f'  L2 RMS mkf / imm: {r.l2["mkf"] / r.l2["imm"]:.2f}')
    if r.offline_max_diff:
        lines.append('  live = offline: max |x̂ live − x̂ of the core on the same samples| = '
                     + ', '.join(f'{v:.3g} ({f})' for f, v in r.offline_max_diff.items()))
    lines += ['', 'latency joint_states → ~/state']
    for f in r.latency_node:
        n, e = r.latency_node[f], r.latency_listener[f]
        lines.append(f'  {f:<4} inside the estimator (receive → publish, last 1000 samples): '
                     f'p50 {n["p50"]:.3f} ms, p99 {n["p99"]:.3f} ms;  at this listener (~/state arrival '
                     f'− joint_states arrival): '
                     f'p50 {e["p50"]:.3f} ms, p99 {e["p99"]:.3f} ms')
    if r.bag.get('counts'):
        counts = r.bag['counts']
        per = ', '.join(f'{t} {n}' for t, n in counts.items()
                        if t.endswith(('/joint_states', '/state', '/zone_probabilities',
                                       '/diagnostics')))
        bag_line = (f'bag           {r.bag["path"]}: {r.bag["messages"]} messages on '
                    f'{len(counts)} topics ({per}, …)')
        lines += ['', bag_line, '  evaluate and plot it:']
        lines += [f'    {c}' for c in r.bag['commands']]
    for problem in r.problems:
        lines.append(f'WARNING: {problem}')
    return '\n'.join(lines)


def _int(v: float) -> str:
    return '?' if math.isnan(v) else str(int(v))


@command('demo', 'Simulator and MKF, conventional KF and imm estimators live on loopback for '
         '~30 s, recorded into a bag: samples, zone shares, RMSE, latency', _demo_args)
def cmd_demo(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or not math.isfinite(args.seconds):
        raise ConfigError(f'--seconds: expected a number > 0, found {args.seconds}')
    if args.burn_in < 0:
        raise ConfigError(f'--burn-in: expected an integer ≥ 0, found {args.burn_in}')
    if args.no_record and args.record:
        raise ConfigError('--record and --no-record: give one of them')
    load_model(args.model)                  # fail early, before the namespace
    record: Path | None = None
    if not args.no_record:
        record = Path(args.record) if args.record else default_record_path()
        if record.exists():
            raise ConfigError(f'--record: {record} already exists (the recorder never '
                              'overwrites a bag)')
    argv = ['demo', '--seconds', repr(args.seconds), '--model', args.model,
            '--seed', str(args.seed), '--burn-in', str(args.burn_in),
            *(['--no-record'] if record is None else ['--record', str(record)])]
    network = ensure_private_network(argv + (['--json'] if args.json else []))
    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    log(f'sandwich demo: model {args.model}, seed {args.seed}; simulator, estimators '
        f'{", ".join(DEMO_FILTERS)}' + ('' if record is None else f' and a recorder ({record})')
        + f' as processes; {network}, ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]}')
    if record is not None:
        record.parent.mkdir(parents=True, exist_ok=True)
    try:
        result = run_demo(model_name=args.model, seconds=args.seconds, seed=args.seed,
                          burn_in=args.burn_in, network=network, record=record, log=log)
    except TimeoutError as err:
        raise LiveError(str(err)) from err
    if args.json:
        print(json.dumps(_jsonable(result.__dict__), indent=2))
    else:
        print(format_demo(result))
    return 1 if result.problems else 0


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------- latency


def _latency_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--samples', type=int, default=1500,
                   help='samples to send (default 1500: 30 s at 50 Hz)')
    p.add_argument('--rate', type=float, default=50.0, help='samples per second (default 50)')
    p.add_argument('--filter', default='mkf', help='estimator (default mkf)')
    p.add_argument('--model', default='xaxis', help='built-in model or model file (default xaxis)')
    p.add_argument('--warmup', type=int, default=50,
                   help='first samples left out of the figures (default 50)')
    p.add_argument('--json', action='store_true', help='print a JSON object instead of text')


def run_latency(*, model_name: str, filter_name: str, samples: int, rate: float,
                warmup: int) -> dict[str, Any]:
    """Feed ``estimator_node`` in its own process; latency figures in ms."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from .model import excitation_sample
    from .plant import Plant
    from .ros import conversions as conv
    from .testing.harness import reliable_qos

    model = load_model(model_name)
    plant = Plant(model, seed=0)
    period_ns = round(model.sample_time * 1e9)
    sent_ns: dict[int, int] = {}
    with tempfile.TemporaryDirectory(prefix='sandwich-latency-') as tmp, _harness() as h:
        procs = _Processes(Path(tmp))
        name = topics.DEFAULT_ESTIMATOR
        state = h.collect(JointState, topics.estimator_topic(name, topics.EST_STATE))
        diags = h.collect(DiagnosticArray, topics.DIAGNOSTICS)
        pub = h.listener.create_publisher(JointState, topics.JOINT_STATES, reliable_qos(100))
        try:
            procs.start(name, _node_cmd(ESTIMATOR_MODULE, '-p', f'model:={model_name}',
                                        '-p', f'filter:={filter_name}'))
            h.spin_until(lambda: procs.check_alive() and pub.get_subscription_count() >= 1
                         and state.subscription.get_publisher_count() >= 1,
                         timeout_sec=DISCOVERY_TIMEOUT, what='the estimator')
            t0_ns = time.time_ns()

            def send() -> None:
                k = plant.k
                if k >= samples:
                    return
                u = excitation_sample(model.excitation, k)
                y = plant.step(u)[0]
                stamp = t0_ns + k * period_ns
                msg = conv.joint_sample_msg(stamp, topics.DEFAULT_JOINT, u,
                                            y / model.velocity_scale)
                sent_ns[stamp] = time.monotonic_ns()
                pub.publish(msg)

            timer = h.listener.create_timer(1.0 / rate, send)
            h.spin_until(lambda: procs.check_alive() and plant.k >= samples,
                         timeout_sec=samples / rate + 30.0, what='all samples sent')
            h.listener.destroy_timer(timer)
            h.spin_until(lambda: len(state) >= samples, timeout_sec=5.0,
                         what='the last estimates')
            n_diag = len(diags)
            h.spin_until(lambda: len(diags) > n_diag, timeout_sec=3.0, what='/diagnostics')
        finally:
            problems = procs.stop()
    keep = set(sorted(sent_ns)[warmup:])
    round_trip = [t - sent_ns[s] for s, t in (
        (conv.stamp_to_ns(m.header.stamp), t) for m, t in zip(state.messages, state.arrivals_ns))
        if s in keep]
    node = _diag_latency(diags, name)
    return {'model': model.name, 'filter': filter_name, 'samples': samples, 'rate_hz': rate,
            'warmup': warmup, 'received': len(state),
            'node_ms': {'p50': node['p50'], 'p99': node['p99'], 'window': min(samples, 1000)},
            'round_trip_ms': _quantiles_ms(round_trip), 'problems': problems}


@command('latency', 'Benchmark: receive joint_states → publish ~/state latency of '
         'estimator_node at 50 Hz across processes', _latency_args)
def cmd_latency(args: argparse.Namespace) -> int:
    if args.samples <= args.warmup:
        raise ConfigError(f'--samples: expected more than --warmup={args.warmup}, '
                          f'found {args.samples}')
    if not (math.isfinite(args.rate) and 0 < args.rate <= 10_000):
        raise ConfigError(f'--rate: expected 0 … 10000, found {args.rate}')
    from .filters import PRACTICAL

    if args.filter not in PRACTICAL:
        raise ConfigError(f'--filter: expected one of {", ".join(PRACTICAL)}, found {args.filter!r}')
    load_model(args.model)
    argv = ['latency', '--samples', str(args.samples), '--rate', repr(args.rate),
            '--filter', args.filter, '--model', args.model, '--warmup', str(args.warmup)]
    network = ensure_private_network(argv + (['--json'] if args.json else []))
    try:
        r = run_latency(model_name=args.model, filter_name=args.filter, samples=args.samples,
                        rate=args.rate, warmup=args.warmup)
    except TimeoutError as err:
        raise LiveError(str(err)) from err
    r['network'] = network
    if args.json:
        print(json.dumps(_jsonable(r), indent=2))
    else:
        n, e = r['node_ms'], r['round_trip_ms']
        print(f'sandwich latency: estimator_node ({r["filter"]}, {r["model"]}) in its own '
              f'process, {r["samples"]} samples at {r["rate_hz"]:g} Hz from this one; {network}')
        print(f'  receive joint_states → publish ~/state, inside the node '
              f'(last {n["window"]} samples): median {n["p50"]:.3f} ms, p99 {n["p99"]:.3f} ms')
        print(f'  publish joint_states → receive ~/state here (two hops, {e["n"]} samples '
              f'after {r["warmup"]}): median {e["p50"]:.3f} ms, p99 {e["p99"]:.3f} ms, '
              f'max {e["max"]:.3f} ms')
        print(f'  estimates received: {r["received"]} of {r["samples"]}')
        for problem in r['problems']:
            print(f'WARNING: {problem}')
    return 1 if r['problems'] else 0


# --------------------------------------------------------------------------- load (issue 5, item 13)


#: the axes' namespaces of the load run's many-estimator case (one namespace per axis)
LOAD_AXES = tuple(f'/axis{i}' for i in range(1, 9))
#: the namespace of the load run's fast axis (the simulator at 20× the model's rate)
LOAD_FAST = '/fast'
#: RSS readings this far into the run (s after the first sample) are the warm-up
LOAD_WARMUP_S = 10.0
#: the paced simulators' niceness below the default, where allowed (root): they stand for a
#: drive interface, which runs above the estimators on a rig
LOAD_SOURCE_NICE = 5
#: how long a stopped paced simulator waits for its samples to be acknowledged (a loaded
#: estimator process may take a while; the default 0.5 s of the node executables loses
#: the samples still unacknowledged when its writer goes)
LOAD_FLUSH_S = 10.0


@dataclass(frozen=True)
class LoadGroup:
    """Axes run alike: one estimator process per namespace, fed by a simulator.

    ``host``: ``'paced'`` runs one :class:`~.ros.simulator_node.SimulatorNode` per
    namespace in a single process, each paced to its rate (a machine's drive interface
    publishing every axis; :func:`simulators_main`); ``'own'`` gives each axis its own
    stock ``simulator_node`` process, paced by its rclpy timer.
    """

    name: str
    namespaces: tuple[str, ...]
    speed_factor: float = 1.0
    filter: str = 'imm'
    host: str = 'paced'


def _rss_kb(pid: int) -> int | None:
    """VmRSS of a process (kB) from /proc/<pid>/status; None once it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cpu_s(pid: int) -> float | None:
    """User + system CPU time of a process (s) from /proc/<pid>/stat; None once it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


class _StampCounter:
    """Counts ``joint_states`` of one namespace by stamp: how many arrived here, how many the
    simulator sent (its stamps are t0 + k·T, so first to last stamp counts every sample
    sent even if this listener missed one), and the rate they arrived at."""

    def __init__(self, node: Any, topic: str, period_ns: int, qos: Any) -> None:
        from sensor_msgs.msg import JointState

        self._type = JointState
        self.topic = topic
        self.period_ns = period_ns
        self.count = 0
        self.first: int | None = None
        self.last: int | None = None
        self.holes = 0                              #: stamp steps other than T seen here
        self.t_first = 0.0                          #: time.monotonic() of the first sample
        self.t_last = 0.0
        self.sub = node.create_subscription(JointState, topic, self._on, qos)

    def _on(self, msg: Any) -> None:
        from rclpy.exceptions import InvalidHandle

        self._note(msg)
        sub = self.sub
        for _ in range(256):          # what else waits: one executor round each is too slow
            try:
                with sub.handle:
                    taken = sub.handle.take_message(self._type, False)
            except InvalidHandle:
                return
            if taken is None:
                return
            self._note(taken[0])

    def _note(self, msg: Any) -> None:
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        now = time.monotonic()
        if self.first is None:
            self.first, self.t_first = stamp, now
        elif stamp != (self.last or 0) + self.period_ns:
            self.holes += 1
        self.last, self.t_last = stamp, now
        self.count += 1

    @property
    def sent(self) -> int:
        if self.first is None or self.last is None:
            return 0
        return (self.last - self.first) // self.period_ns + 1

    @property
    def rate(self) -> float:
        span = self.t_last - self.t_first
        return (self.count - 1) / span if self.count > 1 and span > 0 else math.nan


def simulators_main(argv: Sequence[str] | None = None) -> int:
    """One process, one ``SimulatorNode`` per namespace, each paced at speed_factor / T.

    ``argv``: ``SPEED_FACTOR WAIT_FOR_SUBSCRIBERS NAMESPACE...``; axis i (from 0) has seed i.
    The nodes' own timers are stopped: this loop calls :meth:`SimulatorNode.publish_sample`
    on each node when its next sample is due, catching up at once on samples that fell due
    while the process was not running (an rclpy timer instead skips them: the stock
    ``simulator_node`` at speed_factor 20 reaches ~900 of 1000 samples/s on an idle 2-core
    machine and a third of that under load). So the mean rate is the one asked for, and a
    stall arrives as a burst, as from a real drive whose driver process was held up.
    A node starts (t0) once its ``wait_for_subscribers`` are matched. Parameter services
    and /rosout are off. Ends cleanly on SIGINT or SIGTERM, like the node executables;
    prints one JSON line: samples published and the largest catch-up burst of each axis.
    """
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from .ros import flush_publishers, signals_noted
    from .ros.simulator_node import SimulatorNode

    args = list(sys.argv[1:] if argv is None else argv)
    speed, wait, namespaces = float(args[0]), int(args[1]), args[2:]
    try:                     # a drive interface runs above the rest (where allowed: root)
        niceness = os.nice(-LOAD_SOURCE_NICE)
    except OSError:
        niceness = os.nice(0)
    with signals_noted() as pending:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        nodes: list[Any] = []
        try:
            for i, ns in enumerate(namespaces):
                node = SimulatorNode(
                    namespace=ns, start_parameter_services=False, enable_rosout=False,
                    parameter_overrides=[Parameter('speed_factor', value=speed),
                                         Parameter('wait_for_subscribers', value=wait),
                                         Parameter('seed', value=i)])
                node.stop()                          # paced here, not by its timer
                nodes.append(node)
            period = nodes[0].settings.timer_period if nodes else 1.0
            due: list[float | None] = [None] * len(nodes)   # perf_counter of the next sample
            began = [math.nan] * len(nodes)
            burst = [0] * len(nodes)
            while nodes and not pending and rclpy.ok():
                now = time.perf_counter()
                for i, node in enumerate(nodes):
                    d = due[i]
                    if d is None:                    # not started: subscribers matched yet?
                        if node.publish_sample() is not None:
                            began[i] = time.perf_counter()       # sample 0 went out
                            due[i] = began[i] + period
                        continue
                    n = 0
                    while d <= now and not pending:
                        node.publish_sample()
                        d += period
                        n += 1
                    due[i] = d
                    burst[i] = max(burst[i], n)
                started = [d for d in due if d is not None]
                wake = min(started) if len(started) == len(due) else now + 0.005
                delay = wake - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        finally:
            end = time.perf_counter()
            for node in nodes:       # the estimators may lag: wait for them to acknowledge
                flush_publishers(node, timeout_sec=max(0.1, end + LOAD_FLUSH_S - time.perf_counter()))
            # per axis: samples published; seconds from sample 0 to the stop; samples due by
            # then (fewer published: the process was held up when it was stopped)
            print(json.dumps({ns: {'published': n.plant.k, 'seconds': end - b, 'largest_burst': m,
                                   'due': int((end - b) / period) + 1 if math.isfinite(b) else 0,
                                   'niceness': niceness}
                              for ns, n, b, m in zip(namespaces, nodes, began, burst)}),
                  flush=True)
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
    return 0


_SIMULATORS = ('import sys; from sandwich_estimator.cli_live import simulators_main; '
               'sys.exit(simulators_main())')


def run_load(groups: Sequence[LoadGroup], *, seconds: float, warmup: float = LOAD_WARMUP_S,
             model_name: str = 'xaxis', domain_id: int | None = None,
             log: Any = None) -> dict[str, Any]:
    """Every group's estimators and simulators at once, as processes, for ``seconds``.

    The estimators start first; once each has published /diagnostics, the simulators
    (:class:`LoadGroup` ``host``), each waiting for its estimator. This process listens to
    ``/diagnostics`` (the estimators' counters and latency figures), to the
    ``joint_states`` of stock simulators (which do not report what they sent; the paced
    ones print it), and reads every process's VmRSS and CPU time once a second. After
    ``seconds`` from the first sample of every axis the simulators stop (SIGINT), the
    estimators take what is queued (until /diagnostics counts every sample sent, at most
    15 s), then stop. Per estimator: samples sent, received, lost (sent − received), stamp
    gaps; latency p50/p99 from its /diagnostics (receive → publish ~/state over its last
    1000 samples; median and worst of the windows after the warm-up); RSS (see
    :func:`_rss_summary`) and CPU share, and the same of its simulator process.
    """
    from diagnostic_msgs.msg import DiagnosticArray

    from .ros import conversions as conv
    from .testing.harness import Harness, reliable_qos

    model = load_model(model_name)
    period_ns = round(model.sample_time * 1e9)
    say = log or (lambda *a: None)
    t_drained = math.nan
    cpu0 = sum(os.times()[:2])
    t_begin = time.monotonic()
    names = [ns for g in groups for ns in g.namespaces]
    if len(set(names)) != len(names):
        raise ConfigError(f'load: every axis needs its own namespace, found {names}')
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    with tempfile.TemporaryDirectory(prefix='sandwich-load-') as tmp, \
            Harness(require_private=False, domain_id=domain_id) as h:
        from .testing.harness import NodeProcess

        def start(name: str, cmd: list[str]) -> Any:
            p = NodeProcess(name, cmd, log_dir=Path(tmp), env=env, require_private=False)
            procs.append(p)
            return p

        procs: list[Any] = []
        problems: list[str] = []
        paced: dict[str, dict[str, float]] = {}    # what the paced simulators say they sent
        # the stock simulator_node says nothing of what it sent: count its joint_states here
        # (the paced simulators report their counts, and this listener stays off their topics)
        counters = {ns: _StampCounter(h.listener, f'{ns}/{topics.JOINT_STATES}', period_ns,
                                      reliable_qos(1000))
                    for g in groups if g.host != 'paced' for ns in g.namespaces}
        diags = h.collect(DiagnosticArray, topics.DIAGNOSTICS)
        status_name = {ns: f'{ns}/{topics.DEFAULT_ESTIMATOR}: state estimate' for ns in names}
        estimators: dict[str, Any] = {}
        simulators: dict[str, Any] = {}          # namespace → its simulator process
        rss: dict[str, list[tuple[float, int]]] = {}
        cpu: dict[str, list[tuple[float, float]]] = {}     # CPU seconds used, by process
        t_ref: list[float] = []                  # time.monotonic() of the first sample

        def alive() -> bool:
            for p in procs:
                if p.returncode is not None:
                    msg = f'{p.name} ended early with exit code {p.returncode}: {_last_line(p)}'
                    raise LiveError(msg)
            return True

        def seen_status(ns: str) -> bool:
            return any(st.name == status_name[ns] for m in diags.messages for st in m.status)

        def final(ns: str) -> dict[str, str] | None:
            """The values of the estimator's last /diagnostics status."""
            for m in reversed(diags.messages):
                for st in m.status:
                    if st.name == status_name[ns]:
                        return conv.status_values(st)
            return None

        def sample_rss() -> None:
            t = time.monotonic() - (t_ref[0] if t_ref else time.monotonic())
            for p in procs:
                kb = _rss_kb(p.popen.pid)
                if kb is not None:
                    rss.setdefault(p.name, []).append((t if t_ref else -1.0, kb))
                cpu_s = _cpu_s(p.popen.pid)
                if cpu_s is not None:
                    cpu.setdefault(p.name, []).append((t if t_ref else -1.0, cpu_s))

        try:
            for g in groups:
                for ns in g.namespaces:
                    estimators[ns] = start(f'estimator{ns.replace("/", "_")}', _node_cmd(
                        ESTIMATOR_MODULE, '-r', f'__ns:={ns}', '-p', f'model:={model_name}',
                        '-p', f'filter:={g.filter}'))
            sample_rss()                                     # the start: just launched
            h.spin_until(lambda: alive() and all(seen_status(ns) for ns in names),
                         timeout_sec=DISCOVERY_TIMEOUT + 30.0 * len(names) / 8,
                         what='/diagnostics from every estimator')
            sample_rss()                                     # up, before any sample
            say(f'load: {len(names)} estimators up; starting the simulators')
            for g in groups:
                wait = 1 if g.host == 'paced' else 2         # its estimator (and this listener)
                if g.host == 'paced':
                    p = start(f'simulators_{g.name}', [sys.executable, '-c', _SIMULATORS,
                                                       repr(g.speed_factor), str(wait),
                                                       *g.namespaces])
                    simulators.update({ns: p for ns in g.namespaces})
                else:
                    for i, ns in enumerate(g.namespaces):
                        simulators[ns] = start(f'simulator{ns.replace("/", "_")}', _node_cmd(
                            SIMULATOR_MODULE, '-r', f'__ns:={ns}', '-p', f'model:={model_name}',
                            '-p', f'speed_factor:={float(g.speed_factor)!r}',
                            '-p', f'wait_for_subscribers:={wait}', '-p', f'seed:={i}'))
            def started(ns: str) -> bool:
                if ns in counters:
                    return counters[ns].count > 0
                v = final(ns)
                return v is not None and int(v['messages']) > 0
            h.spin_until(lambda: alive() and all(started(ns) for ns in names),
                         timeout_sec=DISCOVERY_TIMEOUT, what='the first sample of every axis')
            t_ref.append(time.monotonic())
            timer = h.listener.create_timer(1.0, sample_rss)
            sample_rss()
            h.spin_until(lambda: alive() and time.monotonic() - t_ref[0] >= seconds,
                         timeout_sec=seconds + 10.0, what=f'{seconds:g} s of samples')
            sample_rss()
            h.listener.destroy_timer(timer)
            t_stop = time.monotonic()
            for p in dict.fromkeys(simulators.values()):
                p.stop(signal.SIGINT, timeout_sec=LOAD_FLUSH_S + 10.0)
            paced.update(_paced_counts(simulators, problems))

            # the estimators take what is queued: wait until each reports in /diagnostics
            # after the stop as many messages as were sent (the stock simulator_node does
            # not say: the same count twice), at most 15 s
            seen: dict[str, list[int]] = {ns: [] for ns in names}
            n_diag = len(diags)

            def drained() -> bool:
                nonlocal n_diag
                for m in diags.messages[n_diag:]:
                    for st in m.status:
                        for ns in names:
                            if st.name == status_name[ns]:
                                seen[ns].append(int(conv.status_values(st)['messages']))
                n_diag = len(diags)
                return all(v and (v[-1] >= int(paced[ns]['published']) if ns in paced else (
                    len(v) >= 2 and v[-1] == v[-2])) for ns, v in seen.items())
            try:
                h.spin_until(drained, timeout_sec=15.0, what='the estimators to drain')
            except TimeoutError:
                pass                                 # what is missing counts as lost
            t_drained = time.monotonic() - t_stop
        finally:
            for p in reversed(procs):
                code = p.stop(signal.SIGINT)
                if code != 0 or 'Traceback' in p.stderr():
                    problems.append(f'{p.name} exited with code {code}: {_last_line(p)}')
            if not paced:
                paced.update(_paced_counts(simulators, problems))
    axes = []
    for g in groups:
        for ns in g.namespaces:
            c = counters.get(ns)
            v = final(ns) or {}
            windows = []                             # (p50, p99) of each diagnostics window
            for t_arr, m in zip(diags.arrivals_ns, diags.messages):
                for st in m.status:
                    if st.name == status_name[ns]:
                        vals = conv.status_values(st)
                        windows.append((t_arr / 1e9, float(vals.get('latency p50 (ms)', 'nan')),
                                        float(vals.get('latency p99 (ms)', 'nan'))))
            t0_mono = t_ref[0] if t_ref else 0.0
            after = [(a, b) for t, a, b in windows if t - t0_mono >= warmup
                     and math.isfinite(a)] or [(a, b) for _, a, b in windows if math.isfinite(a)]
            est_rss = rss.get(estimators[ns].name, [])
            sim_rss = rss.get(simulators[ns].name, [])
            pub = paced.get(ns, {})
            sent = int(pub['published']) if pub else (c.sent if c is not None else -1)
            rate = (sent / pub['seconds'] if pub.get('seconds') else
                    c.rate if c is not None else math.nan)
            axes.append({
                'group': g.name, 'namespace': ns, 'filter': g.filter, 'host': g.host,
                'target_rate_hz': g.speed_factor / model.sample_time,
                'sent': sent, 'sent_rate_hz': rate, 'largest_burst': pub.get('largest_burst'),
                'due': pub.get('due'),
                'received': int(v.get('messages', -1)), 'estimates': int(v.get('estimates', -1)),
                'lost': sent - int(v.get('messages', 0)), 'gaps': int(v.get('gaps', -1)),
                'lost_by_stamps': int(v.get('lost', -1)),
                'source_niceness': pub.get('niceness'),
                'latency_ms': {
                    'p50': statistics.median(a for a, _ in after) if after else math.nan,
                    'p99': statistics.median(b for _, b in after) if after else math.nan,
                    'p99_worst': max(b for _, b in after) if after else math.nan,
                    'windows': len(after)},
                'rss_MB': _rss_summary(est_rss, warmup),
                'simulator_rss_MB': _rss_summary(sim_rss, warmup),
                'cpu_share': _cpu_share(cpu.get(estimators[ns].name, [])),
                'simulator_cpu_share': _cpu_share(cpu.get(simulators[ns].name, [])),
            })
    own = os.times()
    t_end = time.monotonic()
    return {'model': model.name, 'seconds': seconds, 'warmup_s': warmup,
            'groups': [g.__dict__ for g in groups], 'axes': axes, 'problems': problems,
            'processes': len(procs), 'drain_s': t_drained,
            'startup_s': (t_ref[0] - t_begin) if t_ref else math.nan,
            'wall_s': t_end - t_begin,
            'listener_cpu_s': own.user + own.system - cpu0,
            'load_average': [round(v, 2) for v in os.getloadavg()]}


def _paced_counts(simulators: dict[str, Any], problems: list[str]) -> dict[str, dict[str, float]]:
    """What the stopped paced simulator processes printed: per namespace, samples published,
    seconds run and the largest catch-up burst."""
    out: dict[str, dict[str, float]] = {}
    for p in dict.fromkeys(simulators.values()):
        if p.name.startswith('simulators_') and p.returncode is not None:
            try:
                out.update(json.loads(p.stdout().strip().splitlines()[-1]))
            except (IndexError, json.JSONDecodeError):
                problems.append(f'{p.name} printed no counts: {_last_line(p)}')
    return out


def _rss_summary(readings: Sequence[tuple[float, int]], warmup: float) -> dict[str, float]:
    """RSS (MB) at the first sample, after the warm-up, at the end, its largest value after
    the warm-up, and the largest |RSS − RSS after the warm-up| after the warm-up relative
    to it (``deviation``; 0.1 = 10 %)."""
    if not readings:
        return {'start': math.nan, 'warm': math.nan, 'end': math.nan, 'max': math.nan,
                'deviation': math.nan, 'readings': 0}
    run = [kb for t, kb in readings if t >= 0] or [readings[-1][1]]
    later = [kb for t, kb in readings if t >= warmup] or [readings[-1][1]]
    warm = later[0]
    return {'start': run[0] / 1024, 'warm': warm / 1024, 'end': readings[-1][1] / 1024,
            'max': max(later) / 1024,
            'deviation': max(abs(kb - warm) for kb in later) / warm, 'readings': len(later)}


def _cpu_share(readings: Sequence[tuple[float, float]]) -> float:
    """CPU time used per second of the run (1.0 = one core busy), first sample to the end."""
    run = [(t, c) for t, c in readings if t >= 0]
    if len(run) < 2 or run[-1][0] <= run[0][0]:
        return math.nan
    return (run[-1][1] - run[0][1]) / (run[-1][0] - run[0][0])
