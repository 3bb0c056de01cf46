"""demo: the whole chain without hardware, in one command (the README's main command).

1. ``model_node`` starts as its own process with the parameters file; the demo waits while it
   starts, however long a first compile of its kernels takes (as long as it reports progress);
2. ``can_driver_with_emulator`` starts as another process: the load-cell emulator plays the scenario
   as CAN frames on python-can's ``virtual`` bus (it only links buses inside one process) and the CAN
   driver decodes them into the two handle wrenches; in this process a recorder (EventsExecutor)
   writes the wrenches, the model's outputs and /diagnostics into a bag (walker_dynamics.bags). Three
   processes, so that neither the model's ticks nor the recording takes CPU from the load cells;
3. ``offline`` runs on the recorded bag and writes the plots and the summary, waiting for each sample
   as long as the recorder lagged (``analysis_settings``); the demo reports the share of the load
   cells' samples that reached the bag.

Steps 1 and 2 are ``demo_chain``; this module is the command line and step 3.
Nothing is left running: both processes are stopped in every case (also on Ctrl-C).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.tools.demo.demo_chain import CtrlC, record

DEFAULT_SCENARIO = 'scenarios/demo.yaml'
DEFAULT_PARAMS = ('walker.yaml', 'wet_floor.yaml')


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``demo``."""
    parser = argparse.ArgumentParser(
        prog='demo', description=__doc__.splitlines()[0],
        epilog='Outputs: OUT/demo_bag (everything recorded), OUT/offline/ (plots, CSV, summary). '
               'See README.md and docs/bags.md.')
    parser.add_argument('--out', default='demo_output',
                        help='output directory (default ./demo_output; replaced if it holds a demo)')
    parser.add_argument('--scenario', default=DEFAULT_SCENARIO,
                        help=f'scenario file (default config/{DEFAULT_SCENARIO})')
    parser.add_argument('--params', nargs='+', default=list(DEFAULT_PARAMS), metavar='FILE',
                        help='model_node parameters files, later ones override earlier ones (default: '
                             + ' + '.join(f'config/{name}' for name in DEFAULT_PARAMS)
                             + ', a floor slippery enough for the shove to slide the walker)')
    parser.add_argument('--profile', default='can_profile_sri_m8123b2.yaml',
                        help='CAN protocol profile of the emulated load cells (default: SRI, streaming)')
    parser.add_argument('--sensor-rate', type=_positive_rate, default=500.0,
                        help='Hz, load-cell sample rate of the emulator (default 500)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage format of the recorded bag (default mcap)')
    parser.add_argument('--sample-out', metavar='DIR',
                        help='also write the wrench topics alone to the bag DIR (the test sample)')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    return parser


def _positive_rate(text: str) -> float:
    """argparse type of ``--sensor-rate``: a finite rate > 0, Hz."""
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a rate > 0 Hz, got {text}')
    return value


def skipped_samples(chain_log: Path) -> int:
    """The due times the emulated load cells skipped (their thread starved longer than MAX_CATCH_UP_S), from
    the chain's log (0 if it does not say)."""
    import re

    from walker_dynamics.can.device import SKIPPED_LINE

    found = re.search(re.escape(SKIPPED_LINE) + r'(\d+)', chain_log.read_text(encoding='utf-8', errors='replace'))
    return int(found.group(1)) if found else 0


def sample_shares(bag: Path, chain_log: Path) -> dict[str, tuple[int, int, float]]:
    """handle -> (its wrench samples in ``bag``, the samples its emulated load cell sent (from its
    log), the span of their stamps in s): how many of the load cells' samples reached the bag."""
    import re

    from walker_dynamics.bags import BagReader
    from walker_dynamics.can.device import SENT_LINE
    from walker_dynamics.parameters import HANDLES
    from walker_dynamics.tools.offline.wrench_input import wrench_samples

    found = re.search(re.escape(SENT_LINE) + r'(.*)', chain_log.read_text(encoding='utf-8', errors='replace'))
    sent = {name: int(n) for name, n in re.findall(r'(\w+) (\d+)', found.group(1))} if found else {}
    with BagReader(bag) as reader:
        _, handles, stamps, _ = wrench_samples(reader)
    shares = {}
    for index, handle in enumerate(HANDLES):
        mine = stamps[handles == index]
        shares[handle] = (len(mine), sent.get(handle, 0), float(mine.max() - mine.min()) if len(mine) else 0.0)
    return shares


def analysis_settings(bag: Path, params: list[Path]):
    """Step 3's settings: model_node's from ``params``, with ``input_delay`` as long as the recording lagged
    the samples (the bag's largest receive time − header stamp, ``compare.bag_latency``), so that the physics
    follows the samples' own stamps however late a loaded machine let the recorder take them (with 0, a
    sample received after its period counts from the next one, and a recorder seconds behind left the
    replayed handles stale: a walk of 0.00 m instead of 8 m)."""
    import dataclasses

    from walker_dynamics.engine.runner import MAX_INPUT_DELAY_PERIODS
    from walker_dynamics.tools.live.compare import auto_delay, bag_latency
    from walker_dynamics.tools.offline.offline_run import load_settings

    settings = load_settings(params)
    period, latency = settings.runner.period, bag_latency(bag)
    delay = auto_delay(latency, 0.0, period, MAX_INPUT_DELAY_PERIODS * period)
    print(f'demo: the recorder took the samples up to {latency:.3f} s after their stamps; offline waits '
          f'{delay:g} s for them (input_delay)', flush=True)
    return dataclasses.replace(settings, runner=dataclasses.replace(settings.runner, input_delay=delay))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics demo`` and ``./run-demo.sh``."""
    argv = sys.argv if argv is None else argv
    from rclpy.utilities import remove_ros_args
    args = build_parser().parse_args(remove_ros_args(argv)[1:])

    import shutil

    from rclpy.executors import ExternalShutdownException

    from walker_dynamics.bags import copy_topics
    from walker_dynamics.can import InvalidCanParameterError
    from walker_dynamics.can.device import MAX_CATCH_UP_S
    from walker_dynamics.can.paths import not_found, resolve_config_path
    from walker_dynamics.compiling import announced
    from walker_dynamics.interface.messages import WRENCH_TOPICS
    from walker_dynamics.scenario import ScenarioError
    from walker_dynamics.tools.offline.events import summarize
    from walker_dynamics.tools.offline.offline_run import process

    params = [resolve_config_path(name) for name in args.params]
    scenario = resolve_config_path(args.scenario)
    for option, name in (*(('--params', p) for p in args.params), ('--scenario', args.scenario),
                         ('--profile', args.profile)):
        if not resolve_config_path(name).is_file():
            print(f'demo: {option}: {not_found(name)}', file=sys.stderr)
            return EXIT_INVALID
    out = Path(args.out).absolute()
    bag, offline_dir = out / 'demo_bag', out / 'offline'
    for old in (bag, offline_dir):
        if old.exists():
            shutil.rmtree(old)
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    print(f'demo: scenario {scenario.name}, parameters {" + ".join(p.name for p in params)}, '
          f'outputs in {out}', flush=True)
    try:
        counts = record(args, params, scenario, bag, out)
        CtrlC.check()
        print('demo: recorded ' + ', '.join(f'{topic} {n}' for topic, n in sorted(counts.items())),
              flush=True)
        shares = sample_shares(bag, out / 'can_driver_with_emulator.log')
        print('demo: load cells: ' + ', '.join(
            f'{handle} {got:,} of the {sent:,} samples sent ({100.0 * got / max(sent, 1):.1f} %)'
            for handle, (got, sent, _) in shares.items()) + ' reached the bag; they sent '
            + ', '.join(f'{sent / max(span, 1e-9):.0f} Hz' for _, sent, span in shares.values())
            + f' (--sensor-rate {args.sensor_rate:g})', flush=True)
        skipped = skipped_samples(out / 'can_driver_with_emulator.log')
        if skipped:
            print(f'demo: note: the emulated load cells skipped {skipped} sample times '
                  f'({skipped / args.sensor_rate:.2f} s of the scenario): their process was not scheduled for more '
                  f'than {MAX_CATCH_UP_S:g} s at a time (a loaded machine), so the walk lacks them', flush=True)
        if args.sample_out:
            sample = copy_topics(bag, args.sample_out, list(WRENCH_TOPICS.values()), storage='mcap',
                                 compress=True)
            print(f'demo: wrench-only sample bag {args.sample_out}: {sample}')
        settings = analysis_settings(bag, params)
        with announced('offline', lambda text: print(f'demo: {text}', flush=True)):
            result = process(bag, offline_dir, (), settings=settings, show_progress=not args.quiet, horizon=True,
                             csv=True)
        CtrlC.check()
    except (InvalidCanParameterError, ScenarioError) as error:  # a readable file with bad content
        print(f'demo: {error}', file=sys.stderr)
        return EXIT_INVALID
    except (KeyboardInterrupt, ExternalShutdownException, RuntimeError) as error:
        if isinstance(error, RuntimeError) and not CtrlC.seen:  # else: Ctrl-C, converted by rclpy
            print(f'demo: {error}', file=sys.stderr)
            return EXIT_FAILED
        print('\ndemo: interrupted, everything stopped', file=sys.stderr)
        return EXIT_INTERRUPTED
    summary = (offline_dir / 'summary.txt').read_text(encoding='utf-8')
    print(summary, end='')
    s = summarize(result.table, result.settings.runner.period)
    if s.rear_sliding_time + s.caster_sliding_time == 0.0 or not s.lift_off_times:
        print('demo: note: this run shows no sliding or no lift-off; the scenario may need tuning')
    print(f'demo: done in {time.monotonic() - started:.1f} s. Plots: {offline_dir / "trajectory.png"}, '
          f'{offline_dir / "timeline.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
