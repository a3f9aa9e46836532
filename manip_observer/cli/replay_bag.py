"""``replay_bag``: the command line of :mod:`manip_observer.offline.replay`."""

import contextlib
import json
from pathlib import Path
import sys
from typing import Optional, Sequence


from .. import exits
from ..bag.bagfile import BagError
from ..config.params import ConfigError
from ..core.model import ModelError
from ..estimators import ESTIMATORS
from ..offline import compare
from ..offline.fleet import compare_one, find_bags, fleet_paths, format_overall, over_bags, \
    overall_ranking
from ..offline.pool import Cluster
from ..offline.replay import (compare_bag, EffortMissing, ESTIMATED_TOPIC, format_counts,
                              format_ranking, format_summary, PROG, replay, ReplaySettings,
                              write_report)
from ..offline.runs import default_jobs
from ..runtime.pipeline import EFFORT_SOURCES

USAGE = ('%(prog)s INPUT_BAG -o OUTPUT_BAG [--estimator NAME] [--gains G...] [--params YAML]\n'
         '       [--urdf PATH] [--joints J...] [--rotor-inertia I...] [--joint-states-topic T]\n'
         '       [--effort-topic T] [--report FILE.json] [--model-params MODEL.yaml]\n'
         '       [--effort-source command|joint_states]\n'
         '       %(prog)s INPUT_BAG... --compare NAME... [--compare-window S]\n'
         '       [--jobs J] [--cluster ADDRESS|local] [options above]')


#: what to do about a bag without the efforts the estimator needs, per effort source
EFFORT_REMEDY = {'command': ' (use --effort-topic, or --estimator filtered_diff)',
                 'joint_states': '; record the effort field or use --effort-source command'}


def build_parser() -> exits.Parser:
    """Return the command-line parser."""
    p = exits.Parser(
        prog=PROG, usage=USAGE,
        description='Run a joint-velocity estimator over a recorded rosbag2 bag (sqlite3 or '
                    'mcap) and write a sqlite3 bag with the input topics and '
                    f'{ESTIMATED_TOPIC}. Defaults come from the parameter file (observer '
                    'section and shared keys).')
    p.add_argument('input', metavar='INPUT_BAG', nargs='+',
                   help='the bag to replay (directory, .db3 or .mcap); with --compare, several '
                        'bags or folders of bags (a fleet: a table per bag and one over all)')
    p.add_argument('-o', '--output', metavar='OUTPUT_BAG',
                   help='the bag to write (sqlite3); must not exist (not with --compare)')
    p.add_argument('--estimator', metavar='NAME',
                   help=f"{' | '.join(ESTIMATORS)} (default: the parameter file's)")
    p.add_argument('--gains', metavar='G', nargs='+', type=float,
                   help="the estimator's gains, one per joint or one for all: 1/s for observer, "
                        'filtered_diff and full_order, rad^2/s^5 for kalman, rad/s^3 for levant, '
                        'N^2 m^2/s for model_kf '
                        "(default: the parameter file's gains / kalman_gains / levant_gains / "
                        "full_order_gains / model_kf_gains; the paper's 20 30 on the PUMA)")
    p.add_argument('--params', metavar='YAML',
                   help="ROS 2 parameter file (default: the package's manip_observer.yaml)")
    p.add_argument('--urdf', metavar='PATH',
                   help="arm URDF (default: the parameter file's urdf_path, the shipped PUMA)")
    p.add_argument('--joints', metavar='J', nargs='+',
                   help='estimated joints (default: every movable joint of the URDF; others '
                        'are locked at neutral)')
    p.add_argument('--rotor-inertia', metavar='I', nargs='+', type=float,
                   help='kg m^2, one per joint or one for all (default: PUMA values on the '
                        'shipped URDF, 0 otherwise)')
    p.add_argument('--joint-states-topic', metavar='T', default='/joint_states',
                   help='measured joint states (default: %(default)s)')
    p.add_argument('--effort-topic', metavar='T', default='/effort_controller/commands',
                   help='effort commands, Float64MultiArray in joint order '
                        '(default: %(default)s)')
    p.add_argument('--report', metavar='FILE.json', help='write the summary as JSON')
    p.add_argument('--compare', metavar='NAME', nargs='+', choices=list(ESTIMATORS),
                   help='rank these estimators on the bag without ground truth, by decimation '
                        'cross-validation: each runs on the even samples, and its estimate is '
                        'scored against a local cubic fit of the hidden odd samples, minus that '
                        "fit's known noise (each with the parameter file's gains; no bag is "
                        'written)')
    p.add_argument('--compare-window', metavar='S', type=float, default=compare.WINDOW,
                   help="s, half-width of the hidden samples' fit (default: %(default)s)")
    p.add_argument('--model-params', metavar='MODEL.yaml',
                   help="an identified model (identify_model); default the parameter file's "
                        "model_params, '' = the URDF's values")
    p.add_argument('--jobs', type=int, default=default_jobs(),
                   help='--compare over several bags: processes, one bag each '
                        '(default: 2, or 1 on a one-core machine)')
    p.add_argument('--cluster', metavar='ADDRESS|local', default=None,
                   help='--compare over several bags: on a Dask cluster, the scheduler at '
                        'ADDRESS (tcp://HOST:8786), or local: a LocalCluster of --jobs workers; '
                        'the workers read the bags and files at the paths given')
    p.add_argument('--effort-source', choices=EFFORT_SOURCES,
                   help="the effort the model uses: the effort topic (command) or joint_states' "
                        "effort field (default: the parameter file's effort_source, command)")
    return p


def _fleet(args, bags) -> int:
    # one task per bag (compare_one), the tables in the bags' order, then the one over all
    if args.jobs < 1:
        raise exits.BadInput(f'--jobs: must be >= 1, got {args.jobs}')
    if args.cluster is not None and not args.cluster:
        raise exits.BadInput('--cluster: empty address (tcp://HOST:PORT, or local)')
    shared = ReplaySettings.from_options(args, input='')
    with contextlib.ExitStack() as stack:
        cluster = None
        if args.cluster is not None:
            cluster = stack.enter_context(Cluster(args.cluster, args.jobs, prog=PROG))
            cluster.check_paths(read=fleet_paths(bags, shared))
        rankings = over_bags(compare_one, bags, shared, args.jobs, cluster)
    overall = overall_ranking(rankings)
    for ranking in rankings:
        sys.stdout.write(format_ranking(ranking) + '\n')
    sys.stdout.write(format_overall(overall))
    if args.report:
        write_report(args.report, {'bags': rankings, 'overall': overall})
    return exits.EXIT_OK


def _main(argv: Optional[Sequence[str]]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.compare:
        if args.output:
            raise exits.BadInput('-o/--output: no bag is written with --compare')
        if not args.compare_window > 0.0:
            raise exits.BadInput(f'--compare-window: must be > 0 s, got {args.compare_window}')
        bags = find_bags(args.input)
        if len(args.input) > 1 or len(bags) > 1 or bags[0] != Path(args.input[0]):
            return _fleet(args, bags)
        ranking = compare_bag(ReplaySettings.from_options(args, input=args.input[0]))
        sys.stdout.write(format_ranking(ranking))
        if args.report:
            write_report(args.report, {'compare': ranking})
        return exits.EXIT_OK
    if len(args.input) > 1:
        raise exits.BadInput(f'INPUT_BAG: one bag to replay, got {len(args.input)} (several '
                             'bags or a folder of bags: with --compare)')
    args.input = args.input[0]
    if not args.output:
        raise exits.BadInput('-o/--output: required (the bag to write), unless --compare')
    try:
        summary = replay(ReplaySettings.from_options(args))
    except EffortMissing as exc:
        raise exits.BadInput(f'{exc}{EFFORT_REMEDY[exc.source]}') from None
    sys.stdout.write(format_summary(summary))
    if summary['joint_states'] and not summary['estimated']:
        sys.stderr.write(f'{PROG}: warning: {args.input}: no joint state was accepted '
                         f'(rejected: {format_counts(summary["rejected"])}); '
                         "check --urdf / --joints against the bag's joint names\n")
    if args.report:
        report = Path(args.report)
        try:
            report.write_text(json.dumps(summary, indent=2) + '\n')
        except OSError as exc:
            raise exits.BadInput(f'{report}: cannot write report ({exc.strerror})') from None
    return exits.EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``replay_bag``; returns the exit code (0, 1 or 2)."""
    return exits.run(PROG, _main, argv, bad_input=(BagError, ConfigError, ModelError))


if __name__ == '__main__':
    sys.exit(main())
