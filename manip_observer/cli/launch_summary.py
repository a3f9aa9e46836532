"""``python -m manip_observer.cli.launch_summary BAG``: the run's summary from its bag."""

import json
from pathlib import Path
import sys
from typing import Optional, Sequence


from ..bag.bagfile import BagError
from ..config.params import ConfigError, load_arm, load_params_files, node_params
from ..core.model import ModelError
from ..exits import BadInput, Parser, run
from ..offline.launch_summary import failures, format_summary, summarize

PROG = 'launch_summary'


def _main(argv: Optional[Sequence[str]]) -> int:
    parser = Parser(prog=PROG, description='Print the tracking and estimation summary of a '
                    'bag recorded by scripts/launch.sh.')
    parser.add_argument('bag', metavar='BAG', help='the bag folder')
    parser.add_argument('--json', metavar='FILE', help='also write the summary as JSON')
    parser.add_argument('--max-error', type=float, metavar='DEG', default=None,
                        help="fail when a joint's largest tracking error exceeds DEG")
    parser.add_argument('--params', metavar='YAML', default=None, action='append',
                        help="the run's parameter file: its URDF's effort limits count the "
                             "commands at a limit, which fail the run (default: the package's);"
                             ' repeated, the files apply in order')
    parser.add_argument('--urdf', metavar='FILE', default=None,
                        help="the run's URDF (default: the urdf_path of --params)")
    parser.add_argument('-r', '--remap', action='append', default=[], metavar='NAME:=TOPIC',
                        help='the topic NAME (e.g. joint_states) was recorded as TOPIC, as '
                        "remapped by the nodes' -r NAME:=TOPIC (repeatable)")
    parser.add_argument('--estimates-only', action='store_true',
                        help='a run of the observer alone (launch.sh --no-sim): counts, '
                        'rejections and rates, no tracking; fails without an estimate')
    args = parser.parse_args(argv)
    names = {}
    for rule in args.remap:
        name, sep, topic = rule.partition(':=')
        if not sep or not name.strip('/') or not topic.strip('/'):
            parser.error(f'--remap {rule}: not NAME:=TOPIC')
        names['/' + name.strip('/')] = '/' + topic.strip('/')
    shared = node_params(load_params_files(args.params or [None]), '**')
    urdf = shared.get('urdf_path') or '' if args.urdf is None else args.urdf
    arm = load_arm(urdf, shared.get('joints') or None)
    try:
        summary = summarize(Path(args.bag), arm.effort_limit.tolist(), names,
                            args.estimates_only)
    except BagError as exc:
        raise BadInput(str(exc)) from None
    print(format_summary(summary))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + '\n')
    failed = failures(summary, args.max_error)
    for line in failed:
        print(f'{PROG}: FAILED: {line}', file=sys.stderr)
    return 1 if failed else 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print the summary of a bag; exit 1 when the run failed, 2 when it cannot be read."""
    return run(PROG, _main, argv, bad_input=(ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
