"""offline: run the walker model over a bag's handle wrenches, as fast as possible, deterministically.

The command line of ``offline`` (one bag, or a batch: ``tools.offline.batch``); the run itself is
``tools.offline.offline_run``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from walker_dynamics.bags import BagOpenError
from walker_dynamics.can.paths import not_found, resolve_config_path
from walker_dynamics.compiling import announced
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.interface.model_parameters import DEFAULT_PARAMS_FILE
from walker_dynamics.optional import MissingOptionalLibraryError, require
from walker_dynamics.parameters import ParameterError, ParamsFileError
from walker_dynamics.processes import command, interrupt_on_stop_signals, outputs_committed
from walker_dynamics.tools.offline import batch
from walker_dynamics.tools.offline.odometry_input import OdometryTopicError
from walker_dynamics.tools.offline.offline_run import load_settings, process, summary_text
from walker_dynamics.tools.offline.output_dir import (
    OutputDirError, OutputExistsError, check_output_dir, owned, remove_staging)


@command
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics offline BAG --out DIR``."""
    parser = argparse.ArgumentParser(
        prog='offline', description=__doc__.splitlines()[0],
        epilog='Example: offline test/data/sample_bag --out /tmp/walker_run  (see docs/bags.md)')
    parser.add_argument('bags', nargs='+', metavar='BAG_OR_DIR',
                        help='rosbag2 directory (sqlite3 or mcap), a bare .db3/.mcap file, or a folder of bags '
                             '(searched recursively); more than one bag: a batch (see docs/bags.md)')
    parser.add_argument('--out', required=True,
                        help='output directory (created if needed); other files in it are left alone; a batch '
                             'writes each bag into its own subfolder and the fleet report')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace the outputs of an earlier run in --out (default: refuse, exit 2)')
    parser.add_argument('--params', nargs='+', default=[DEFAULT_PARAMS_FILE], metavar='FILE',
                        help='model_node parameters file(s), later ones override earlier ones '
                             '(default: the package config/walker.yaml)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage format of the output bag (default mcap)')
    parser.add_argument('--horizon', action='store_true',
                        help="also model_node's look-ahead every horizon_period of the bag clock: its topics in the "
                             'bag, its fields in the CSV, stop points and predicted-lift warnings in the plots')
    parser.add_argument('--observer', metavar='TOPIC',
                        help="correct the state to the bag's nav_msgs/Odometry on TOPIC (model_node's observer, "
                             'observer.odom_topic): the outputs, the CSV and the look-ahead are of the corrected state')
    parser.add_argument('--adapt', metavar='NAMES',
                        help='with --observer: adapt these parameters online, comma-separated (of mu, m1, mu_n; '
                             'observer.adapt): est_<name> and est_<name>_sd in the CSV, the final estimates in the '
                             "summary and a batch's fleet report")
    parser.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    parser.add_argument('--csv', action=argparse.BooleanOptionalAction, default=False,
                        help="also write model_output.csv: every tick's outputs, model coordinates and the wrenches "
                             'used, exact (default off: it costs more than the rest of the run; the bag, summary.txt '
                             "and a batch's fleet report hold what a run found)")
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    batch.add_arguments(parser)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    interrupt_on_stop_signals()
    params = [resolve_config_path(name) for name in args.params]
    missing = [name for name, path in zip(args.params, params) if not path.is_file()]
    if missing:
        print(f'offline: --params: {not_found(missing[0])}', file=sys.stderr)
        return EXIT_INVALID
    if not args.no_plots:
        try:
            require('matplotlib', 'plots', '--no-plots')
        except MissingOptionalLibraryError as error:
            print(f'offline: {error}', file=sys.stderr)
            return EXIT_INVALID
    if args.adapt is not None and args.observer is None:
        print('offline: --adapt needs --observer TOPIC (the measured odometry the estimates come from)',
              file=sys.stderr)
        return EXIT_INVALID
    out = Path(args.out)
    try:
        single = len(args.bags) == 1 and (not Path(args.bags[0]).exists() or batch.is_bag(Path(args.bags[0])))
    except OSError as error:
        print(f'offline: {args.bags[0]}: cannot be read ({error.strerror})', file=sys.stderr)
        return EXIT_INVALID
    if not single:
        return batch.main(args, params)
    holder = batch.inside_bag(out.resolve())
    if holder is not None:
        print(f'offline: --out {out}: inside the bag {holder}; choose an --out outside the bags', file=sys.stderr)
        return EXIT_INVALID
    try:
        check_output_dir(out)
        with announced('offline', lambda text: print(text, file=sys.stderr, flush=True)), owned(out):
            remove_staging(out)         # a killed run's leftovers: this run holds out
            settings = load_settings(params, args.observer, args.adapt)
            result = process(args.bags[0], out, params, storage=args.storage, plots=not args.no_plots,
                             show_progress=not args.quiet, overwrite=args.overwrite, horizon=args.horizon,
                             csv=args.csv, settings=settings)
            outputs_committed()
    except (OutputExistsError, OutputDirError, ParamsFileError, OdometryTopicError) as error:
        print(f'offline: {error}', file=sys.stderr)
        return EXIT_INVALID
    except BagOpenError as error:
        print(f'offline: {error}', file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print('\noffline: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED
    except ParameterError as error:    # a bad value in a parameters file: it names the parameter
        print(f'offline: {" + ".join(map(str, params))}: {error}', file=sys.stderr)
        return EXIT_INVALID
    print(summary_text(result, args.bags[0], out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
