"""``sandwich recover``: a complete bag from a truncated one or an unfinished recording.

The reading commands refuse an MCAP file without a valid footer (a recording killed
before it finished, a copy cut short), naming the file, the byte where its records break
and what lies whole before it; this command is the documented way to use that part:
:func:`sandwich_estimator.bags.recover_bag` reads the records from the start up to the
first one cut short or damaged and writes every message of the whole chunks before it
into a new bag (metadata.yaml, summary, index), atomically.  Nothing is guessed or
repaired: a chunk cut short is dropped whole.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import bags
from .cli import command


def _recover_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('bag', help='a truncated bag directory or .mcap file, or the output path of a '
                               'recording that never finished (recorder_node killed: its '
                               '.<name>.*.partial directory beside it is read)')
    p.add_argument('--out', default=None,
                   help='the bag to write (default: the recording\'s own output path for an '
                        'unfinished recording, else BAG_recovered beside it)')
    p.add_argument('--model', default=None,
                   help='built-in model or model file to record in the metadata (a killed '
                        'recorder never wrote its own), as recorder_node -p model:=… does')
    p.add_argument('--force', action='store_true', help='replace an existing output bag')


@command('recover', 'Write the readable part of a truncated bag or an unfinished recording '
         'into a new, complete bag', _recover_args)
def cmd_recover(args: argparse.Namespace) -> int:
    import json

    from .model import load_model

    custom = {}
    if args.model:
        custom[bags.META_MODEL] = json.dumps(load_model(args.model).to_dict(), sort_keys=True)
    summary = bags.recover_bag(Path(args.bag), args.out, overwrite=args.force, custom_data=custom)
    for s in summary.scans:
        state = ('complete' if s.complete else
                 f'read up to byte {s.good_end} of {s.size}, the rest dropped: {s.problem}')
        print(f'{s.path}: {s.chunks} chunks, {s.messages} messages; {state}')
    span = (summary.last_ns - summary.first_ns) * 1e-9
    print(f'{summary.path}: {summary.messages} messages on {len(summary.counts)} topics, '
          f'{span:.3f} s of log time')
    for topic, n in sorted(summary.counts.items()):
        print(f'  {topic}: {n}')
    for reason, n in sorted(summary.skipped.items()):
        print(f'  not written: {n} messages ({reason})')
    return 0
