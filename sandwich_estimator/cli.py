"""The ``sandwich`` command: subcommands parse their arguments, call the core and print.

Each subcommand lives in a function ``cmd_<name>(args) -> int``; errors the user can fix
print one ``ERROR: ...`` line and return a non-zero code, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
import sys
from collections.abc import Callable, Sequence

from .errors import SandwichError

#: name → (help, add_arguments, run); filled by :func:`command`
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None],
                          Callable[[argparse.Namespace], int]]] = {}


def command(name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None]):
    def register(func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[name] = (help, add_arguments, func)
        return func
    return register


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        msg = f'expected an integer > 0, found {text}'
        raise argparse.ArgumentTypeError(msg)
    return value


def _seeds(text: str) -> list[int]:
    """``0-4`` or ``0,1,2`` or ``7``."""
    try:
        if '-' in text.strip('-'):
            lo, hi = text.split('-', 1)
            return list(range(int(lo), int(hi) + 1))
        return [int(s) for s in text.split(',') if s]
    except ValueError as err:
        msg = f'expected seeds like 0-4 or 0,1,2, found {text!r}'
        raise argparse.ArgumentTypeError(msg) from err


def _compare_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--model', default='xaxis', help='built-in model name or model file (default xaxis)')
    p.add_argument('--excitation', choices=('square_sine', 'sine'), default=None,
                   help="input signal (default: the model's: square_sine, sine for paper_sim)")
    p.add_argument('--q', type=float, default=None, help="process noise Q = q·I (default the model's)")
    p.add_argument('--r', type=float, default=None, help="measurement noise R (default the model's)")
    p.add_argument('--seeds', type=_seeds, default=list(range(5)), help='seeds, e.g. 0-4 (default)')
    p.add_argument('--samples', type=_positive_int, default=None,
                   help='samples per run (default 3000; 2000 for paper_sim)')
    p.add_argument('--burn-in', type=int, default=200, help='samples dropped from the RMSE (200)')
    p.add_argument('--filters', default=None,
                   help='comma-separated estimators (default: all); the oracle is always added')
    p.add_argument('--smooth', action='store_true',
                   help='also the fixed-interval (RTS) smoothers, as smooth_<filter>')
    p.add_argument('--json', action='store_true', help='print a JSON object instead of a table')


@command('compare', 'Monte Carlo RMSE of every estimator against the simulated truth', _compare_args)
def cmd_compare(args: argparse.Namespace) -> int:
    from .evaluation import compare
    from .model import load_model

    model = load_model(args.model)
    samples = args.samples or (2000 if model.name == 'paper_sim' else 3000)
    filters = args.filters.split(',') if args.filters else None
    result = compare(model, estimators=filters, excitation=args.excitation, Q=args.q, R=args.r,
                     seeds=args.seeds, samples=samples, burn_in=args.burn_in,
                     smooth=args.smooth)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(f'model {result.model}, excitation {result.excitation}, Q = {result.Q}·I, '
              f'R = {result.R}, seeds {",".join(map(str, result.seeds))}, '
              f'{result.samples} samples, burn-in {result.burn_in}')
        print(result.table())
        print('ratio: RMS over the L2 states divided by the oracle\'s (told the true zones).')
    return 0


#: the rows of DESIGN §2 (model, Q, R, samples) and two further models of other orders
REPORT_ROWS: tuple[tuple[str, float, float, int], ...] = (
    ('paper_sim', 5e-3, 2e-4, 2000), ('paper_sim', 1e-4, 1e-4, 2000),
    ('paper_sim', 1e-6, 1e-4, 2000), ('xaxis', 1e-3, 1e-2, 3000),
    ('xaxis', 1e-4, 1e-3, 3000), ('xaxis', 1e-6, 1e-4, 3000),
    ('motor1_load3', 1e-4, 1e-3, 3000), ('motor3_load2', 1e-5, 1e-3, 3000),
)


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--seeds', type=_seeds, default=list(range(5)), help='seeds (default 0-4)')
    p.add_argument('--burn-in', type=int, default=200, help='samples dropped (default 200)')
    p.add_argument('--filters', default=None, help='comma-separated estimators (default all)')
    p.add_argument('--no-smooth', action='store_true', help='leave out the smoothers')
    p.add_argument('--json', action='store_true', help='print JSON instead of markdown')


@command('report', 'Every estimator on every DESIGN §2 row and two further models: a markdown '
         'table of L2 ratios to the oracle, zone agreement and time per step', _report_args)
def cmd_report(args: argparse.Namespace) -> int:
    from .evaluation import compare, l2_rms
    from .model import load_model

    filters = args.filters.split(',') if args.filters else None
    results = []
    for name, q, r, samples in REPORT_ROWS:
        print(f'... {name} Q={q:g} R={r:g}', file=sys.stderr, flush=True)
        results.append(compare(load_model(name), estimators=filters, Q=q, R=r, seeds=args.seeds,
                               samples=samples, burn_in=args.burn_in, smooth=not args.no_smooth))
    if args.json:
        print(json.dumps([c.to_json() for c in results], indent=2))
        return 0
    names = list(results[0].rmse)
    print('| row | ' + ' | '.join(names) + ' |')
    print('|---|' + '---|' * len(names))
    for c in results:
        row = f'{c.model} Q={c.Q:g} R={c.R:g}' if isinstance(c.Q, float) else c.model
        best = min((c.ratio(n) for n in names if n not in ('oracle', 'pf')
                    and not n.startswith('smooth_')), default=math.nan)
        cells = []
        for n in names:
            text = f'{c.ratio(n):.3f}'
            cells.append(f'**{text}**' if c.ratio(n) == best else text)
        print(f'| {row} | ' + ' | '.join(cells) + ' |')
    print()
    print('| zone agreement | ' + ' | '.join(names) + ' |')
    print('|---|' + '---|' * len(names))
    for c in results:
        cells = ['-' if c.zone_agreement.get(n) is None else f'{c.zone_agreement[n]:.1%}'
                 for n in names]
        print(f'| {c.model} Q={c.Q:g} | ' + ' | '.join(cells) + ' |')
    print()
    c = results[4]
    print(f'time per step on {c.model} (µs, whole-sequence run, this machine): '
          + ', '.join(f'{n} {c.us_per_step[n]:.3g}' for n in names))
    print('L2 RMS of the oracle per row: '
          + ', '.join(f'{c.model} {l2_rms(c.rmse["oracle"], c.n1):.4g}' for c in results))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='sandwich',
        description='State estimation for backlash sandwich systems (Li, Tan, Dong, Li 2016).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for name, (help_text, add_arguments, func) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(func=func)
    return parser


#: the optional modules and the subcommands each registers (the table only picks what to
#: import: a command it does not name, or a stale entry, imports them all)
COMMAND_MODULES: dict[str, tuple[str, ...]] = {
    'sandwich_estimator.cli_bags': ('make-bags', 'estimate', 'evaluate', 'plot', 'bags-report'),
    'sandwich_estimator.cli_live': ('demo', 'latency'),
    'sandwich_estimator.bench': ('bench',),
    'sandwich_estimator.identify': ('identify',),
    'sandwich_estimator.cli_recover': ('recover',),
}


def _load_commands(argv: Sequence[str] | None = None) -> None:
    """Import the modules that register further subcommands (optional parts).

    With ``argv``, only the module of its subcommand (the first argument, if
    :data:`COMMAND_MODULES` names it): each import compiles its module's source where
    no bytecode is cached, ≈ 0.1 s for all of them, a start-up cost of every command.
    Otherwise (``--help``, an unknown command) all of them.
    """
    import importlib

    name = argv[0] if argv else None
    modules = [m for m, names in COMMAND_MODULES.items() if name in names]
    for module in modules or list(COMMAND_MODULES):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
    if modules and name not in COMMANDS:
        _load_commands()


#: the commands that read bags, and the size under which every file or bag directory a
#: command line names must stay for such a command to keep its heap lean (:func:`_lean_heap`)
LEAN_HEAP_COMMANDS = frozenset({'estimate', 'evaluate', 'identify', 'plot', 'recover'})
LEAN_HEAP_BYTES = 2 << 20


def _largest_named(words: Sequence[str]) -> int:
    """The size of the largest file or directory the words of a command line name (a
    directory: its regular files one level down, as a bag's); nothing is opened."""
    largest = 0
    for word in words:
        try:
            st = os.stat(word)
            if stat.S_ISREG(st.st_mode):
                largest = max(largest, st.st_size)
            elif stat.S_ISDIR(st.st_mode):
                with os.scandir(word) as entries:
                    largest = max(largest, sum(e.stat().st_size for e in entries if e.is_file()))
        except (OSError, ValueError):
            continue
    return largest


def _lean_heap() -> bool:
    """:func:`.heap.lean`: glibc's malloc thresholds fixed at 128 KiB, and the whole-bag
    readers' free memory given back when they return.  Peak memory of ``sandwich evaluate``
    with a 0.8 MB truth bag, above the same command with a 0.1 MB one, in fresh processes:
    1.06-1.40 MiB with the thresholds alone, against 1.34-1.70 without them; with the free
    memory given back as well (and the fixed bytes compared in blocks) 0.79-0.93 MiB
    (doc/limits.md).  It costs time where arrays of more than 128 KiB come and go (identify
    on a 4 MB bag: 9.4-10.2 s against 8.0-9.5 s; on a 20 MB one 33 s against 25-30 s), so
    only small inputs get it (:data:`LEAN_HEAP_BYTES`; none measurable on a 1.9 MB bag).
    False where the C library has no ``mallopt`` (not glibc)."""
    from . import heap

    return heap.lean()


def main(argv: Sequence[str] | None = None) -> int:
    """The ``sandwich`` command; ``argv`` None: this process is the command (its own
    arguments, and, for a command reading small bags, a lean heap: :func:`_lean_heap`)."""
    if argv is None and len(sys.argv) > 1 and sys.argv[1] in LEAN_HEAP_COMMANDS \
            and _largest_named(sys.argv[2:]) < LEAN_HEAP_BYTES:
        _lean_heap()
    _load_commands(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        code: int = args.func(args)
    except SandwichError as err:
        print(f'ERROR: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    return code


if __name__ == '__main__':
    # Run the imported module's main, so subcommands registered by the optional modules
    # (which import ``sandwich_estimator.cli``) land in the registry this call reads.
    from sandwich_estimator.cli import main as _main  # noqa: PLW0406
    sys.exit(_main())
