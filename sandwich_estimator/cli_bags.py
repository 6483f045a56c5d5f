"""``sandwich`` subcommands over rosbag2 bags: make-bags, estimate, evaluate, plot, bags-report.

Each parses its arguments, calls :mod:`sandwich_estimator.bags` and prints; none imports
rclpy.  Errors the user can fix are :class:`~sandwich_estimator.errors.SandwichError`s,
which ``sandwich`` prints as one ``ERROR: ...`` line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import bags, topics
from .cli import command
from .errors import BagError, ConfigError
from .filters import PRACTICAL, SMOOTHABLE, FilterConfig
from .model import SandwichModel, load_model

#: DESIGN §2's ratios (seeds 0–4, mean over runs) for the scenario of each shipped bag
DESIGN_RATIOS: dict[str, dict[str, float]] = {
    'xaxis_square_sine': {'mkf_paper': 2.80, 'mkf': 1.40, 'kf': 4.95},
    'xaxis_low_noise': {'mkf_paper': 2.01, 'mkf': 1.44, 'kf': 90.1},
    'xaxis_high_noise': {'mkf_paper': 2.81, 'mkf': 1.41, 'kf': 1.73},
    'paper_sim': {'mkf_paper': 1.69, 'mkf': 1.02, 'kf': 1.01},
}
FILTER_LABELS = {'mkf_paper': 'MKF as printed', 'mkf': 'MKF (every sample)',
                 'kf': 'conventional KF'}
REPORT_BEGIN = '<!-- BEGIN sandwich bags-report: generated, do not edit by hand -->'
REPORT_END = '<!-- END sandwich bags-report -->'


# --------------------------------------------------------------------------- helpers


class Progress:
    """A tiny progress bar on stderr (only on a terminal, unless ``force``)."""

    def __init__(self, label: str, *, enabled: bool | None = None, width: int = 30) -> None:
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.width = width
        self._last = -1.0
        self._t0 = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        frac = min(done / total, 1.0)
        if frac < 1.0 and frac - self._last < 0.01:
            return
        self._last = frac
        filled = round(frac * self.width)
        bar = '#' * filled + '.' * (self.width - filled)
        elapsed = time.monotonic() - self._t0
        sys.stderr.write(f'\r{self.label} [{bar}] {frac:4.0%} {done}/{total} {elapsed:.1f} s')
        if frac >= 1.0:
            sys.stderr.write('\n')
        sys.stderr.flush()


#: the filters ``sandwich estimate`` runs: the practical ones and the particle filter (slow:
#: ≈ 1 ms per sample with its default 10 000 particles; ``--particles``)
ESTIMATE_FILTERS = (*PRACTICAL, 'pf')


def _filters(values: Sequence[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or ():
        for f in v.split(','):
            f = f.strip()
            if not f:
                continue
            if f not in ESTIMATE_FILTERS:
                msg = f'--filter: expected one of {", ".join(ESTIMATE_FILTERS)}, found {f!r}'
                raise ConfigError(msg)
            if f in out:
                msg = f'--filter: {f} given more than once'
                raise ConfigError(msg)
            out.append(f)
    return out


#: the estimator node's parameters (ros/params.py) that ``--params`` understands
PARAM_KEYS = ('model', 'joint', 'filter', 'q', 'r', 'gap_factor', 'max_fill', 'diagnostics_period',
              'nis_gate', 'gate_limit', 'psd_every', 'backward_restart')
#: the node's parameters that mean nothing offline (accepted, ignored)
PARAM_IGNORED = ('qos', 'qos_depth', 'stale_timeout', 'use_sim_time')


def load_params(path: str | Path, node: str = 'estimator') -> dict[str, Any]:
    """Estimator parameters from a ROS 2 parameter file or a flat YAML mapping.

    A ROS 2 file (``<node>: {ros__parameters: {...}}``) contributes ``/**`` first, then
    the entry of ``node`` (default ``estimator``); a flat mapping is taken as is.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
    except OSError as err:
        msg = f'{path}: cannot read parameter file: {err.strerror or err}'
        raise ConfigError(msg) from err
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        msg = f'{path}: not valid YAML: {err}'.replace('\n', ' ')
        raise ConfigError(msg) from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        msg = f'{path}: expected a mapping of parameters, found {type(data).__name__}'
        raise ConfigError(msg)
    values: dict[str, Any] = {}
    nested = {k: v for k, v in data.items() if isinstance(v, dict) and 'ros__parameters' in v}
    if nested:
        for key in ('/**', node, '/' + node):
            if key in nested:
                section = nested[key]['ros__parameters']
                if not isinstance(section, dict):
                    msg = f'{path}: {key}.ros__parameters: expected a mapping'
                    raise ConfigError(msg)
                values.update(section)
        if not values and len(nested) == 1:
            values.update(next(iter(nested.values()))['ros__parameters'] or {})
    else:
        values = dict(data)
    for key in values:
        if key not in PARAM_KEYS and key not in PARAM_IGNORED:
            msg = f'{path}: unknown estimator parameter {key!r} (known: {", ".join(PARAM_KEYS)})'
            raise ConfigError(msg)
    for key in ('q', 'r', 'gap_factor', 'diagnostics_period', 'nis_gate', 'backward_restart'):
        if key in values and (isinstance(values[key], bool) or not isinstance(values[key], (int, float))
                              or not math.isfinite(values[key]) or values[key] < 0):
            msg = f'{path}: {key}: expected a number ≥ 0, found {values[key]!r}'
            raise ConfigError(msg)
    for key, low in (('max_fill', 0), ('gate_limit', 1), ('psd_every', 0)):
        if key in values and (isinstance(values[key], bool)
                              or not isinstance(values[key], int) or values[key] < low):
            msg = f'{path}: {key}: expected an integer ≥ {low}, found {values[key]!r}'
            raise ConfigError(msg)
    for key in ('model', 'joint', 'filter'):
        if key in values and (not isinstance(values[key], str) or not values[key]):
            msg = f'{path}: {key}: expected a non-empty string, found {values[key]!r}'
            raise ConfigError(msg)
    return {k: values[k] for k in PARAM_KEYS if k in values}


def resolve_model(arg: str | None, params: Mapping[str, Any], info: bags.BagInfo
                  ) -> tuple[SandwichModel, str]:
    """The model and where it came from: --model, the params file, the bag, else xaxis."""
    if arg:
        return load_model(arg), f'--model {arg}'
    if 'model' in params:
        return load_model(params['model']), f"parameter file model {params['model']}"
    recorded = info.model()
    if recorded is not None:
        return recorded, "the bag's metadata"
    return load_model('xaxis'), 'the default (xaxis)'


def _fmt(value: Any, spec: str = '.4g') -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return format(value, spec)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    lines = ['  '.join(str(h).ljust(w) for h, w in zip(head, widths)).rstrip(),
             '  '.join('-' * w for w in widths)]
    lines += ['  '.join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return '\n'.join(lines)


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob('*') if p.is_file())


# --------------------------------------------------------------------------- make-bags


def _make_bags_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--out', default='bags', help='directory of the bags (default: bags)')
    p.add_argument('--only', action='append', choices=sorted(bags.SCENARIOS), metavar='NAME',
                   help=f'make only this bag (repeatable): {", ".join(bags.SCENARIOS)}')
    p.add_argument('--quiet', action='store_true', help='no progress bar')


@command('make-bags', 'Regenerate the shipped experiment bags in bags/ (deterministic)', _make_bags_args)
def cmd_make_bags(args: argparse.Namespace) -> int:
    out = Path(args.out)
    for name in args.only or list(bags.SCENARIOS):
        sc = bags.SCENARIOS[name]
        bar = Progress(f'{name:18s}', enabled=None if not args.quiet else False)
        summary = bags.write_experiment(out / name, sc, overwrite=True, progress=bar)
        total = sum(summary.counts.values())
        print(f'{summary.path}: {summary.samples} samples, {total} messages, '
              f'{_size(summary.path) / 1e6:.2f} MB  ({sc.description})')
    return 0


# --------------------------------------------------------------------------- estimate


def _estimate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('bag', help='input bag (rosbag2 directory or .mcap) with joint_states')
    p.add_argument('--out', required=True, help='output bag directory (written atomically)')
    p.add_argument('--model', default=None,
                   help="built-in model or model file (default: the params file's, else the "
                        "model recorded in the bag's metadata, else xaxis)")
    p.add_argument('--filter', action='append', default=None, metavar='F',
                   help=f'estimator, repeatable or comma-separated: {", ".join(ESTIMATE_FILTERS)} '
                        '(default mkf). One filter writes /estimator/…, several /<filter>/…')
    p.add_argument('--params', default=None, metavar='FILE',
                   help='estimator parameters (the estimator node\'s ROS 2 parameter file, or a '
                        'flat YAML mapping): model, joint, filter, q, r, gap_factor, max_fill, '
                        'nis_gate, gate_limit, psd_every, backward_restart, diagnostics_period')
    p.add_argument('--joint', default=None, help='joint name in joint_states (default x_axis)')
    p.add_argument('--topic', default=None, help='joint_states topic (default /joint_states)')
    p.add_argument('--particles', type=int, default=None, metavar='N',
                   help='particles of the pf filter (default 10000)')
    p.add_argument('--smooth', action='store_true',
                   help='also write fixed-interval (RTS) smoothed estimates of every filter, '
                        'beside the online ones: /<ns>/smoothed/state, covariance, '
                        'backlash_output (filters: ' + ', '.join(SMOOTHABLE) + '; memory grows '
                        'with the bag, ≈ 1 kB per sample for mkf, 1.9 kB for imm)')
    p.add_argument('--force', action='store_true', help='replace an existing output bag')
    p.add_argument('--quiet', action='store_true', help='no progress bar')


@command('estimate', 'Run estimators over a bag (no DDS) and write their topics to a new bag',
         _estimate_args)
def cmd_estimate(args: argparse.Namespace) -> int:
    params = load_params(args.params) if args.params else {}
    src = Path(args.bag)
    info = bags.bag_info(src)
    model, origin = resolve_model(args.model, params, info)
    filters = _filters(args.filter) or _filters([params.get('filter', 'mkf')])
    rough = [f for f in filters if f not in SMOOTHABLE]
    if args.smooth and rough:
        msg = (f'--smooth: {", ".join(rough)} has no smoother (filters with one: '
               f'{", ".join(SMOOTHABLE)})')
        raise ConfigError(msg)
    q, r = params.get('q', 0), params.get('r', 0)
    if args.particles is not None and args.particles < 2:
        msg = f'--particles: expected an integer ≥ 2, found {args.particles}'
        raise ConfigError(msg)
    cfg = FilterConfig(Q=q or None, R=r or None)
    if args.particles is not None:
        # imported only here: with the imm and mkf_aug modules ≈ 25 ms of start-up
        from .particle import ParticleConfig

        cfg = ParticleConfig(Q=q or None, R=r or None, particles=args.particles)
    try:
        cfg.resolve(model)
    except ConfigError as err:
        msg = f'{args.params}: {err}'
        raise ConfigError(msg) from err
    joint = args.joint or params.get('joint')
    print(f'estimate {src} → {args.out}: model {model.name} (from {origin}), '
          f'filters {", ".join(filters)}', file=sys.stderr)
    summary = bags.estimate_bag(
        src, args.out, model=model, filters=filters, filter_config=cfg, joint=joint,
        topic=args.topic, overwrite=args.force,
        gap_factor=float(params.get('gap_factor', 1.5)), max_fill=int(params.get('max_fill', 1000)),
        diagnostics_period=float(params.get('diagnostics_period', 1.0)),
        nis_gate=float(params.get('nis_gate', 0.0)) or None,
        gate_limit=int(params.get('gate_limit', 50)), psd_every=int(params.get('psd_every', 16)),
        backward_restart=float(params.get('backward_restart', 1.0)),
        progress=Progress('estimating', enabled=None if not args.quiet else False), info=info,
        smooth=args.smooth)
    js = summary.joint
    bad = ', '.join(f'{k} {v}' for k, v in sorted(js.malformed.items())) or 'none'
    print(f'{summary.path}: {len(js)} samples of {js.joint!r} from {js.topic} '
          f'({js.messages} messages; not samples: {bad})')
    for ns, pipe in summary.pipelines.items():
        rej = ', '.join(f'{k} {v}' for k, v in sorted(pipe.rejected.items())) or 'none'
        print(f'  /{ns}/…  {pipe.config.filter}: {pipe.steps} estimates, rejected: {rej}, '
              f'gaps {pipe.gaps} ({pipe.lost} samples filled), resets {pipe.resets}, '
              f'mean NIS {_fmt(pipe.mean_nis, ".3f")}')
        if args.smooth:
            n = summary.counts.get(f'/{ns}/{topics.EST_SMOOTHED}/{topics.EST_STATE}', 0)
            print(f'  /{ns}/{topics.EST_SMOOTHED}/…  {pipe.config.filter} smoothed: {n} '
                  f'estimates (RTS over the filter\'s {pipe.trace.steps} steps, '
                  f'{len(pipe.trace.starts)} interval(s))')
    return 0


# --------------------------------------------------------------------------- evaluate


def _evaluate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('estimate', help='estimate bag (from `sandwich estimate` or a recorded live run)')
    p.add_argument('--truth', default=None,
                   help='bag with the truth/* topics (a simulated experiment); without it only '
                        'innovation statistics')
    p.add_argument('--burn-in', type=int, default=200, help='samples dropped first (default 200)')
    p.add_argument('--model', default=None,
                   help="model for a recorded live run (default: the one in the bags' metadata); "
                        'gives the sample time, the L2 states and the oracle')
    p.add_argument('--json', action='store_true', help='print a JSON object instead of tables')


def _filter_cell(e: Mapping[str, Any]) -> str:
    f = e.get('filter') or '-'
    return f'{f} smoothed' if e.get('smoothed_from') else f


def format_evaluation(res: Mapping[str, Any]) -> str:
    """The text report of :func:`bags.evaluate_bag`'s result."""
    T = res.get('sample_time') or math.nan
    lines = [f"estimate {res['estimate']}" + (f" against truth {res['truth']}" if res['truth'] else '')
             + f", burn-in {res['burn_in']} samples, T = {_fmt(T * 1e3, 'g')} ms"]
    ests: Mapping[str, Any] = res['estimators']
    if res.get('truth'):
        names = res['states']
        oracle = res.get('oracle_l2_rms')
        if oracle:
            lines.append(f'oracle L2 RMS {oracle:.4g} (a KF told the true zones and v[k-1]); '
                         f'ratio = L2 RMS / oracle\'s, as DESIGN §2')
        head = ['estimator', 'filter', *(f'rmse {s}' for s in names), *(f'max {s}' for s in names),
                'L2 rms', 'ratio', 'v rmse', 'zone ok']
        rows = []
        for ns, e in ests.items():
            a = e['accuracy']
            rows.append([ns, _filter_cell(e), *(_fmt(x) for x in a['rmse']),
                         *(_fmt(x) for x in a['max_abs_error']), _fmt(a['l2_rms']),
                         _fmt(a.get('ratio'), '.3f'),
                         _fmt(a.get('backlash_output', {}).get('rmse')),
                         _fmt(a.get('zone_agreement'), '.1%')])
        lines += ['', 'accuracy (errors against the actual simulated state)', _table(head, rows)]
        smoothed = [(ns, e) for ns, e in ests.items() if 'l2_rms_over_online' in e['accuracy']]
        if smoothed:
            lines += ['', 'smoothed (RTS over the filter\'s own steps) against online: L2 RMS']
            for ns, e in smoothed:
                online = ests[e['smoothed_from']]['accuracy']
                lines.append(f"  {ns}: {e['accuracy']['l2_rms']:.4g} vs {e['smoothed_from']} "
                             f"{online['l2_rms']:.4g} (× {e['accuracy']['l2_rms_over_online']:.3f})")
        probs = [(ns, a['zone_probabilities']) for ns, e in ests.items()
                 if (a := e['accuracy']).get('zone_probabilities', {}).get('samples')]
        if probs:
            level = probs[0][1]['level']
            head = ['estimator', 'samples', f'share with max p ≥ {level:g}',
                    'of those, zone right', 'most probable zone right', 'mean p(true zone)',
                    'Brier score']
            rows = [[ns, str(z['samples']), _fmt(z['confident_share'], '.1%'),
                     _fmt(z['calibration'], '.1%'), _fmt(z['zone_agreement'], '.1%'),
                     _fmt(z['mean_p_true'], '.3f'), _fmt(z['brier'], '.3f')] for ns, z in probs]
            lines += ['', (f'zone probabilities (…/{topics.EST_ZONE_PROBABILITIES}; calibrated: '
                           f'where max p ≥ {level:g} that zone is right ≥ {level:.0%} of the time)'),
                      _table(head, rows)]
        head = ['estimator', 'true zone', 'samples', *(f'rmse {s}' for s in names)]
        rows = []
        for ns, e in ests.items():
            for z, d in e['accuracy']['rmse_by_zone'].items():
                rows.append([ns, z, str(d['samples']), *(_fmt(x) for x in d['rmse'])])
        lines += ['', 'RMSE per true zone (1 up, 2 memory, 3 down)', _table(head, rows)]
        conf = [(ns, e['accuracy']) for ns, e in ests.items() if 'zone_confusion' in e['accuracy']]
        if conf:
            lines += ['', 'zone confusion (rows: true zone 1, 2, 3; columns: estimated 1, 2, 3)']
            for ns, a in conf:
                c = a['zone_confusion']
                lines.append(f'  {ns:10s} ' + '   '.join(' '.join(f'{v:6d}' for v in row) for row in c))
        dw = res.get('dwell_true', {})
        head = ['zones of', *(f'zone {z}: stays, mean s, share' for z in ('1', '2', '3'))]

        def dwell_row(label: str, d: Mapping[str, Any]) -> list[str]:
            return [label, *(f"{d[z]['stays']}, {d[z]['mean_s']:.3f}, {d[z]['share']:.1%}"
                             for z in ('1', '2', '3'))]
        rows = [dwell_row('truth', dw)] if dw else []
        rows += [dwell_row(ns, a['dwell_estimated']) for ns, a in conf]
        if rows:
            lines += ['', 'dwell times', _table(head, rows)]
    head = ['estimator', 'samples', 'mean ν', 'std ν', 'mean NIS', '95% band of mean NIS',
            'share in χ²₁ 95% band', 'lag-1 corr']
    rows = []
    for ns, e in ests.items():
        if e.get('smoothed_from'):
            continue                      # the innovations are its online filter's
        s = e.get('innovation')
        if not s or not s.get('samples'):
            rows.append([ns, '0', '-', '-', '-', '-', '-', '-'])
            continue
        band = s['mean_nis_band']
        rows.append([ns, str(s['samples']), _fmt(s['mean_innovation']), _fmt(s['std_innovation']),
                     _fmt(s['mean_nis'], '.3f'), f'{band[0]:.3f} … {band[1]:.3f}',
                     _fmt(s['share_in_band'], '.1%'), _fmt(s['lag1_autocorrelation'], '.3f')])
    lines += ['', ('innovations (NIS = ν²/S; a consistent filter: mean NIS in the band, 95% of '
                   'samples in the χ²₁ band)'), _table(head, rows)]
    if any(not e.get('innovation') and not e.get('smoothed_from') for e in ests.values()):
        lines.append(f'(no …/{bags.EST_INNOVATION} topic for some estimators: no NIS for them)')
    return '\n'.join(lines)


@command('evaluate', 'Accuracy (with --truth) and innovation statistics of an estimate bag', _evaluate_args)
def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.burn_in < 0:
        msg = f'--burn-in: expected an integer ≥ 0, found {args.burn_in}'
        raise ConfigError(msg)
    model = load_model(args.model) if args.model else None
    res = bags.evaluate_bag(args.estimate, args.truth, burn_in=args.burn_in, model=model)
    if args.json:
        print(json.dumps(res, indent=2, default=_json_default))
    else:
        print(format_evaluation(res))
    return 0


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)


# --------------------------------------------------------------------------- plot


def _plot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('estimate', help='estimate bag')
    p.add_argument('--truth', required=True, help='bag with the truth/* topics')
    p.add_argument('--dir', required=True, help='directory for the PNG files')
    p.add_argument('--start', type=float, default=0.0, help='window start, s from the first sample')
    p.add_argument('--duration', type=float, default=None,
                   help='window length in s (default 500 samples)')
    p.add_argument('--dpi', type=int, default=90, help='resolution (default 90)')


def plot_figures(estimate: str | Path, truth: str | Path, out_dir: str | Path, *,
                 start: float = 0.0, duration: float | None = None, dpi: int = 90,
                 states: Sequence[str] | None = None) -> list[Path]:
    """PNG figures of an estimate bag against the truth; returns the files written.

    states_<ns>.png (estimates and truth per state, the paper's Fig. 5–8; with the
    smoothed estimates of ``sandwich estimate --smooth`` beside the online ones),
    errors.png (estimation errors per state, every estimator, Fig. 11–14; smoothed dotted),
    mkf_vs_kf.png (L2 states: MKF against the conventional KF), zones.png,
    zone_probabilities.png (for the estimators that give them, imm and pf: p(zone) against
    the true zone), characteristic.png (backlash output against input, Fig. 10 and 15).
    ``states`` limits the states_<ns>.png figures to those namespaces (default: all).
    Namespaces with a ``/`` (``a/b``) name their figure ``states_a_b.png``.
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    info = bags.bag_info(estimate)
    series = bags.read_estimates(estimate)
    tr = bags.read_truth(truth)
    model = info.model() or bags.bag_info(truth).model()
    T = model.sample_time if model is not None else float(np.median(np.diff(tr.stamp_ns))) * 1e-9
    t0 = int(tr.stamp_ns[0])
    length = duration if duration is not None else 500 * T
    lo, hi = t0 + int(start * 1e9), t0 + int((start + length) * 1e9)
    win_t = (tr.stamp_ns >= lo) & (tr.stamp_ns <= hi)
    if not np.any(win_t):
        msg = f'{truth}: no sample in the window {start:g} … {start + length:g} s'
        raise BagError(msg)
    tt = (tr.stamp_ns[win_t] - t0) * 1e-9
    names = tr.names
    n = len(names)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    colours = {'mkf': 'tab:blue', 'kf': 'tab:red', 'mkf_paper': 'tab:green', 'estimator': 'tab:blue',
               'mkf_aug': 'tab:orange', 'imm': 'tab:purple', 'pf': 'tab:brown'}
    online = [ns for ns in series if series[ns].smoothed_from is None]
    smoothed_of = {series[ns].smoothed_from: ns for ns in series
                   if series[ns].smoothed_from is not None}

    def label(ns: str) -> str:
        est = series[ns]
        f = est.filter or est.smoothed_from or ns
        own = est.smoothed_from or ns
        return (FILTER_LABELS.get(f, f) + (' smoothed' if est.smoothed_from else '')
                + ('' if own == f else f' (/{ns})'))

    def colour(ns: str) -> str | None:
        est = series[ns]
        return colours.get(est.filter or est.smoothed_from or ns)

    def on_truth(ns: str) -> tuple[np.ndarray, np.ndarray]:
        """Indices (estimate, truth-window) of the common stamps in the window."""
        est = series[ns]
        _, ie, it = np.intersect1d(est.stamp_ns, tr.stamp_ns[win_t], return_indices=True)
        return ie, it

    def save(fig: Any, name: str) -> None:
        path = out / name
        tmp = out / f'.{name}.tmp.png'
        fig.savefig(tmp, dpi=dpi)
        plt.close(fig)
        os.replace(tmp, path)
        written.append(path)

    def fig_rows(rows: int, title: str) -> tuple[Any, Any]:
        fig, axes = plt.subplots(rows, 1, figsize=(9, 1.9 * rows + 0.8), sharex=True, squeeze=False)
        fig.suptitle(title)
        return fig, axes[:, 0]

    for ns in online:
        if states is not None and ns not in states:
            continue
        ie, it = on_truth(ns)
        sm = smoothed_of.get(ns)
        fig, axes = fig_rows(n, f'state estimates: {label(ns)}' + (' and smoothed' if sm else ''))
        for j, ax in enumerate(axes):
            ax.plot(tt, tr.x[win_t][:, j], color='black', lw=1.0, label='truth')
            ax.plot(tt[it], series[ns].x[ie, j], color=colour(ns) or 'tab:blue',
                    lw=0.9, ls='--', label='estimate')
            if sm is not None:
                se, st = on_truth(sm)
                ax.plot(tt[st], series[sm].x[se, j], color='tab:cyan', lw=0.9, ls='-',
                        alpha=0.9, label='smoothed (RTS)')
            ax.set_ylabel(names[j])
            ax.grid(alpha=0.3)
        axes[0].legend(loc='upper right', fontsize=8)
        axes[-1].set_xlabel('time [s]')
        fig.tight_layout()
        save(fig, f'states_{ns.replace("/", "_")}.png')

    fig, axes = fig_rows(n, 'estimation errors (estimate − truth)')
    for ns in series:
        ie, it = on_truth(ns)
        for j, ax in enumerate(axes):
            ax.plot(tt[it], series[ns].x[ie, j] - tr.x[win_t][it, j], lw=0.8,
                    ls=':' if series[ns].smoothed_from else '-', color=colour(ns), label=label(ns))
    for j, ax in enumerate(axes):
        ax.set_ylabel(f'error {names[j]}')
        ax.grid(alpha=0.3)
    axes[0].legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel('time [s]')
    fig.tight_layout()
    save(fig, 'errors.png')

    by_filter = {series[ns].filter or ns: ns for ns in online}
    if 'mkf' in by_filter and 'kf' in by_filter:
        n1 = model.n1 if model is not None else n // 2
        l2 = list(range(n1, n))
        fig, axes = fig_rows(len(l2), 'L2 states: MKF against the conventional KF')
        for ax, j in zip(axes, l2):
            ax.plot(tt, tr.x[win_t][:, j], color='black', lw=1.0, label='truth')
            for f in ('kf', 'mkf'):
                ns = by_filter[f]
                ie, it = on_truth(ns)
                ax.plot(tt[it], series[ns].x[ie, j], lw=0.9, ls='--', color=colours[f], label=label(ns))
            ax.set_ylabel(names[j])
            ax.grid(alpha=0.3)
        axes[0].legend(loc='upper right', fontsize=8)
        axes[-1].set_xlabel('time [s]')
        fig.tight_layout()
        save(fig, 'mkf_vs_kf.png')

    zoned = {ns: z for ns in series if (z := series[ns].zone) is not None and np.any(z > 0)}
    fig, axes = fig_rows(1 + len(zoned), 'backlash zone (1 up, 2 memory, 3 down)')
    axes[0].step(tt, tr.zone[win_t], where='post', color='black', lw=1.0)
    axes[0].set_ylabel('truth')
    for ax, (ns, zone) in zip(axes[1:], zoned.items()):
        ie, it = on_truth(ns)
        ax.step(tt[it], zone[ie], where='post', lw=1.0, color=colour(ns))
        ax.step(tt, tr.zone[win_t], where='post', color='black', lw=0.6, alpha=0.35)
        ax.set_ylabel(series[ns].filter or ns)
    for ax in axes:
        ax.set_yticks([1, 2, 3])
        ax.set_ylim(0.5, 3.5)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel('time [s]')
    fig.tight_layout()
    save(fig, 'zones.png')

    probs = {ns: p for ns in online if (p := series[ns].zone_probabilities) is not None}
    if probs:
        fig, axes = fig_rows(3 * len(probs), 'zone probabilities (grey: the true zone)')
        for r, (ns, p) in enumerate(probs.items()):
            ie, it = on_truth(ns)
            for i, zname in enumerate(('up', 'memory', 'down')):
                ax = axes[3 * r + i]
                ax.fill_between(tt, 0.0, (tr.zone[win_t] == i + 1).astype(float), step='post',
                                color='0.85', lw=0)
                ax.plot(tt[it], p[ie, i], lw=0.9, color=colour(ns))
                ax.set_ylim(-0.05, 1.05)
                ax.set_ylabel(f'{series[ns].filter or ns}\np({zname})', fontsize=8)
                ax.grid(alpha=0.3)
        axes[-1].set_xlabel('time [s]')
        fig.tight_layout()
        save(fig, 'zone_probabilities.png')

    if model is not None and np.any(np.isfinite(tr.v)):
        C1, n1 = np.asarray(model.C1), model.n1
        fig, ax = plt.subplots(figsize=(6.5, 5.5))
        o_true = tr.x[:, :n1] @ C1
        ax.plot(o_true, tr.v, color='black', lw=1.2, label='truth')
        for ns in online:
            est = series[ns]
            if est.v is None:
                continue
            ax.plot(est.x[:, :n1] @ C1, est.v, lw=0.6, alpha=0.8, color=colour(ns), label=label(ns))
        ax.set_xlabel('backlash input o = C1 x1')
        ax.set_ylabel('backlash output v')
        ax.set_title('backlash input–output characteristic (whole bag)')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        save(fig, 'characteristic.png')
    return written


@command('plot', 'PNG figures of an estimate bag against the truth', _plot_args)
def cmd_plot(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:
        msg = f'--duration: expected a number > 0, found {args.duration}'
        raise ConfigError(msg)
    for path in plot_figures(args.estimate, args.truth, args.dir, start=args.start,
                             duration=args.duration, dpi=args.dpi):
        print(path)
    return 0


# --------------------------------------------------------------------------- bags-report


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--bags', default='bags', help='directory of the shipped bags (default bags)')
    p.add_argument('--readme', default=None,
                   help='markdown file whose generated section is replaced (default BAGS/README.md)')
    p.add_argument('--figures', default=None,
                   help='also write the figures of each bag to FIGURES/<bag>/ (default: none)')
    p.add_argument('--burn-in', type=int, default=200, help='samples dropped first (default 200)')
    p.add_argument('--quiet', action='store_true', help='no progress bar')


def report_rows(bag_dir: str | Path, *, burn_in: int = 200, figures: str | Path | None = None,
                quiet: bool = True) -> list[dict[str, Any]]:
    """estimate (mkf_paper, mkf, kf) + evaluate every shipped bag; one result per bag."""
    rows = []
    work = Path(tempfile.mkdtemp(prefix='sandwich-report-'))
    try:
        for name, sc in bags.SCENARIOS.items():
            src = Path(bag_dir) / name
            info = bags.bag_info(src)
            model = info.model() or sc.build_model()
            out = work / name
            bags.estimate_bag(src, out, model=model, filters=['mkf_paper', 'mkf', 'kf'],
                              progress=Progress(f'{name:18s}', enabled=False if quiet else None))
            res = bags.evaluate_bag(out, src, burn_in=burn_in)
            if figures is not None:
                plot_figures(out, src, Path(figures) / name, dpi=72, states=['mkf'])
            rows.append({'bag': name, 'scenario': sc, 'result': res, 'size': _size(src)})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


SHORT_LABELS = {'mkf_paper': 'MKF as printed', 'mkf': 'MKF', 'kf': 'KF'}


def _order(ratios: Mapping[str, float]) -> str:
    """The filters from the best (lowest ratio) to the worst, e.g. ``MKF < KF < MKF as printed``."""
    return ' < '.join(SHORT_LABELS.get(f, f) for f in sorted(ratios, key=lambda k: ratios[k]))


def report_markdown(rows: Sequence[Mapping[str, Any]], *, burn_in: int) -> str:
    """The markdown tables of :func:`report_rows` (what bags/README.md shows)."""
    filters = ('mkf_paper', 'mkf', 'kf')
    out = ['| bag | Q, R | ' + ' | '.join(FILTER_LABELS[f] for f in filters)
           + ' | ordering (best first) | as DESIGN §2 (seeds 0–4) |',
           '|---|---|' + '---|' * len(filters) + '---|---|']
    for row in rows:
        sc, res = row['scenario'], row['result']
        ests = res['estimators']
        ratios = {f: ests[f]['accuracy']['ratio'] for f in filters}
        ref = DESIGN_RATIOS.get(row['bag'], {})
        same = _order(ratios) == _order(ref) if ref else None
        cells = [f"{ratios[f]:.2f} ({ests[f]['accuracy']['l2_rms']:.3g})" for f in filters]
        refcell = ', '.join(f'{ref[f]:g}' for f in filters) if ref else '-'
        out.append(f"| `{row['bag']}` | {sc.Q:g}·I, {sc.R:g} | " + ' | '.join(cells)
                   + f" | {_order(ratios)} | {'yes' if same else 'no'}: {refcell} |")
    out += ['', ("Cells: ratio = RMS over the L2 states (x21, x22) divided by the oracle KF's "
                 '(told the true zones) on the same bag, with that L2 RMS in brackets; '
                 f"first {burn_in} samples dropped; filter noise = the bag's simulation noise."), '',
            '| bag | ' + ' | '.join(f'{FILTER_LABELS[f]}: mean NIS, share in χ²₁ 95% band'
                                     for f in filters) + ' | zone agreement MKF, MKF as printed |',
            '|---|' + '---|' * len(filters) + '---|']
    for row in rows:
        ests = row['result']['estimators']
        cells = []
        for f in filters:
            s = ests[f].get('innovation') or {}
            band = s.get('mean_nis_band', [math.nan, math.nan])
            cells.append(f"{s.get('mean_nis', math.nan):.2f} (band {band[0]:.2f}–{band[1]:.2f}), "
                         f"{s.get('share_in_band', math.nan):.1%}")
        agree = ', '.join(f"{ests[f]['accuracy'].get('zone_agreement', math.nan):.1%}"
                          for f in ('mkf', 'mkf_paper'))
        out.append(f"| `{row['bag']}` | " + ' | '.join(cells) + f' | {agree} |')
    return '\n'.join(out)


def replace_section(text: str, section: str) -> str:
    """``text`` with the generated section between the markers replaced (or appended)."""
    block = f'{REPORT_BEGIN}\n{section}\n{REPORT_END}'
    if REPORT_BEGIN in text and REPORT_END in text:
        head, rest = text.split(REPORT_BEGIN, 1)
        _, tail = rest.split(REPORT_END, 1)
        return head + block + tail
    return text.rstrip('\n') + '\n\n' + block + '\n'


@command('bags-report', 'Estimate + evaluate every shipped bag; write the table into bags/README.md',
         _report_args)
def cmd_bags_report(args: argparse.Namespace) -> int:
    rows = report_rows(args.bags, burn_in=args.burn_in, figures=args.figures, quiet=args.quiet)
    table = report_markdown(rows, burn_in=args.burn_in)
    readme = Path(args.readme) if args.readme else Path(args.bags) / 'README.md'
    text = readme.read_text(encoding='utf-8') if readme.is_file() else ''
    tmp = readme.with_name(f'.{readme.name}.tmp')
    tmp.write_text(replace_section(text, table), encoding='utf-8')
    os.replace(tmp, readme)
    print(table)
    print(f'\nwritten into {readme}')
    return 0
