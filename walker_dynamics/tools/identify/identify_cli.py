"""identify: fit the walker's parameters to bags of its handle wrenches and its measured motion.

The model, driven by the recorded wrenches, is made to reproduce the measured motion (wheel odometry
or motion capture).

The shell around ``walker_dynamics.tools.identify.identify``: reads the parameters files with model_node's own code
(``offline_run.load_settings``), loads the bags, fits, and writes into ``--out DIR``: ``identified.yaml``
(a parameters overlay with the fitted values), ``report.md`` and one ``fit_*.png`` per bag.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.processes import command, interrupt_on_stop_signals
from walker_dynamics.tools.offline.backends import positive_int


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``identify``."""
    from walker_dynamics.tools.identify.identify import BOUNDS, DEFAULT_FIT
    parser = argparse.ArgumentParser(
        prog='identify', description=__doc__.splitlines()[0],
        epilog='Example: identify bag1 bag2 --truth /odom --params config/walker.yaml --out calib  '
               '(see docs/identify.md)')
    parser.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 directories of one walker (sqlite3 or mcap)')
    parser.add_argument('--truth', required=True, metavar='TOPIC',
                        help='measured motion: nav_msgs/Odometry (REP 105) or geometry_msgs/PoseStamped')
    parser.add_argument('--fit', metavar='NAMES',
                        help=f'comma-separated parameters to fit (default {",".join(DEFAULT_FIT)}, plus mu_n when '
                             f'the bags slide sideways; fittable: {",".join(BOUNDS)})')
    parser.add_argument('--params', nargs='+', metavar='FILE', default=None,
                        help='start parameters: model_node parameters file(s), later ones override earlier ones '
                             '(default: the package config/walker.yaml)')
    parser.add_argument('--out', required=True, help='output directory (created if needed; its outputs replaced)')
    parser.add_argument('--jobs', type=positive_int, default=1,
                        help='worker processes (default 1; at most the cores and the segments)')
    parser.add_argument('--scheduler', metavar='ADDRESS',
                        help="evaluate on the Dask cluster whose scheduler is at ADDRESS (tcp://host:8786; pip install "
                             "'.[fleet]'), as offline --scheduler")
    parser.add_argument('--segment', type=float, default=2.0,
                        help='s, the model restarts from the measured state this often (default 2)')
    parser.add_argument('--max-evaluations', type=positive_int, default=30,
                        help='least-squares iterations at most (default 30); a fit that stops there says so')
    parser.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    return parser


@command
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics identify BAG... --truth TOPIC --out DIR``.

    Exit codes: 0 fitted, 1 a bag unreadable or the fit did not converge (the report is still
    written), 2 invalid arguments, parameters or bags that cannot be fitted, 130 interrupted.
    """
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    interrupt_on_stop_signals()
    from walker_dynamics.bags import BagOpenError
    from walker_dynamics.can.paths import not_found, resolve_config_path
    from walker_dynamics.interface.model_parameters import DEFAULT_PARAMS_FILE
    from walker_dynamics.optional import MissingOptionalLibraryError
    from walker_dynamics.parameters import ParameterError, ParamsFileError
    from walker_dynamics.tools.identify import identify as core, identify_data, identify_report
    from walker_dynamics.tools.offline import backends
    from walker_dynamics.tools.offline.offline_run import load_settings
    from walker_dynamics.tools.offline.output_dir import OutputDirError, check_output_dir

    names = args.params or [DEFAULT_PARAMS_FILE]
    params = [resolve_config_path(name) for name in names]
    missing = [name for name, path in zip(names, params) if not path.is_file()]
    if missing:
        return _fail(f'--params: {not_found(missing[0])}', EXIT_INVALID)
    if not args.segment > 0.0:
        return _fail(f'--segment must be > 0 s, got {args.segment}', EXIT_INVALID)
    if args.fit is not None and not args.fit.strip(' ,'):
        return _fail('--fit names no parameter: give a comma-separated list, or leave --fit out for the '
                     'default set', EXIT_INVALID)
    out = Path(args.out)
    try:
        if args.scheduler:
            backends.reach_scheduler(args.scheduler)
        check_output_dir(out)
        settings = load_settings(params)
        bags = [identify_data.load_bag(bag, args.truth, settings.params, settings.runner, args.segment)
                for bag in args.bags]
        names = tuple(n.strip() for n in args.fit.split(',')) if args.fit is not None else core.default_fit(bags)
        result = core.identify(bags, settings.params, names, jobs=args.jobs, max_evaluations=args.max_evaluations,
                               scheduler=args.scheduler)
    except (OutputDirError, ParamsFileError, backends.SchedulerAddressError) as error:
        return _fail(str(error), EXIT_INVALID)
    except ParameterError as error:
        return _fail(f'{" + ".join(map(str, params))}: {error}', EXIT_INVALID)
    except (identify_data.IdentifyInputError, MissingOptionalLibraryError) as error:
        return _fail(str(error), EXIT_INVALID)
    except BagOpenError as error:
        return _fail(str(error), EXIT_FAILED)
    except backends.SchedulerUnreachableError as error:
        return _fail(str(error), EXIT_FAILED)
    except KeyboardInterrupt:
        return _fail('interrupted', EXIT_INTERRUPTED)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'identified.yaml').write_text(identify_report.overlay_yaml(result), encoding='utf-8')
    report = identify_report.report_text(result, args.truth, params, args.segment)
    (out / 'report.md').write_text(report, encoding='utf-8')
    if not args.no_plots:
        identify_report.plot_fit(result, out)
    print(report)
    print(f'identify: wrote {out}/identified.yaml (load it after {" ".join(map(str, params))}), report.md'
          + ('' if args.no_plots else ', fit_*.png'))
    if not result.converged:
        return _fail(f'the fit did not converge ({result.message}); see {out}/report.md', EXIT_FAILED)
    return 0


def _fail(message: str, code: int) -> int:
    print(f'identify: {message}', file=sys.stderr)
    return code


if __name__ == '__main__':
    sys.exit(main())
