"""compile_kernels: compile and cache every kernel of model_node and offline now (the build step).

The README's set-up (scripts/venv.sh) and ``colcon build`` run it, so that a node's first start loads
its kernels from the cache instead of compiling them. The kernels are compiled exactly as the tools
compile them, by running what they run at start-up: model_node's ``ModelRunner`` and look-ahead
warm-up, and ``offline`` (bulk read, whole-bag loop, look-ahead, bulk write) on a tiny bag of its own.
They are cached in ``jit.CACHE_DIR`` (``$WALKER_DYNAMICS_CACHE``, else ``~/.cache/walker_dynamics``),
in a folder named after a hash of the kernel sources: a changed source compiles anew.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from walker_dynamics.compiling import announced
from walker_dynamics.exit_codes import EXIT_OK

TARGETS = ('model_node', 'offline')
BAG_RATE_HZ = 100.0
BAG_SECONDS = 0.5


def model_node_kernels() -> None:
    """What model_node compiles while it configures: the runner's warm-up, the look-ahead's and its messages'."""
    from walker_dynamics.can.paths import resolve_config_path
    from walker_dynamics.engine import ModelRunner, RunnerConfig
    from walker_dynamics.engine.lookahead import BackgroundPredictor, HorizonConfig
    from walker_dynamics.interface.lookahead_messages import LookaheadEncoder
    from walker_dynamics.interface.model_parameters import DEFAULT_PARAMS_FILE
    from walker_dynamics.model import WalkerModel, WalkerParams

    params = WalkerParams.from_yaml(resolve_config_path(DEFAULT_PARAMS_FILE))
    runner = ModelRunner(WalkerModel(params), RunnerConfig())
    predictor = BackgroundPredictor(HorizonConfig())
    try:
        packed = runner.state.packed     # read-only, as model_node's _predict passes it
        LookaheadEncoder('odom').encode(predictor.warm_up(runner.model.constants, packed), packed, (0.0,) * 12,
                                        params, 0.0)
    finally:
        predictor.close()


def offline_kernels() -> None:
    """What ``offline --horizon`` compiles, on a bag of BAG_SECONDS of both handles (each storage)."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import serialize_message

    from walker_dynamics.bags import BagWriter
    from walker_dynamics.can.paths import resolve_config_path
    from walker_dynamics.interface.messages import WRENCH_TOPICS, array_to_wrench
    from walker_dynamics.interface.model_parameters import DEFAULT_PARAMS_FILE
    from walker_dynamics.tools.offline.offline_run import process

    with tempfile.TemporaryDirectory(prefix='compile_kernels-') as tmp:
        for storage in ('mcap', 'sqlite3'):
            bag = Path(tmp) / f'bag_{storage}'
            with BagWriter(bag, storage=storage) as writer:
                for topic in WRENCH_TOPICS.values():
                    writer.add_topic(topic, WrenchStamped, qos_profile_sensor_data)
                for k in range(int(BAG_SECONDS * BAG_RATE_HZ)):
                    t = 1.0 + k / BAG_RATE_HZ
                    for handle, topic in WRENCH_TOPICS.items():
                        data = serialize_message(array_to_wrench([10.0, 0.0, 20.0, 0.0, 0.0, 0.0], t, handle))
                        writer.write(topic, data, int(t * 1e9))
            process(bag, Path(tmp) / f'out_{storage}', [resolve_config_path(DEFAULT_PARAMS_FILE)], storage=storage,
                    plots=False, show_progress=False, horizon=True)


KERNELS = {'model_node': model_node_kernels, 'offline': offline_kernels}


def ready_mark(target: str) -> Path:
    """The file that says ``target``'s kernels are compiled for these sources (jit.CACHE_DIR is per source hash)."""
    from walker_dynamics.kernels import jit
    return jit.CACHE_DIR / f'{target}.ready'


def ensure(target: str, say: Callable[[str], None]) -> None:
    """Compile ``target``'s kernels here unless compiled before (announced; then marked ready): a batch
    compiles once in its own process before its workers start, instead of silently in each of them."""
    mark = ready_mark(target)
    if mark.exists():
        return
    with announced(target, say):
        KERNELS[target]()
    with contextlib.suppress(OSError):
        mark.parent.mkdir(parents=True, exist_ok=True)
        mark.touch()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``compile_kernels`` (``ros2 run walker_dynamics compile_kernels``)."""
    parser = argparse.ArgumentParser(prog='compile_kernels', description=__doc__.splitlines()[0],
                                     epilog='See README.md, "Compiled kernels".')
    parser.add_argument('targets', nargs='*', metavar='TARGET',
                        help=f'whose kernels: {", ".join(TARGETS)} (default: all)')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    targets = list(dict.fromkeys(args.targets)) or list(TARGETS)
    for target in targets:
        if target not in KERNELS:
            parser.error(f'TARGET: {target!r} is not one of {", ".join(TARGETS)}')
    from walker_dynamics.kernels import jit

    def say(text: str) -> None:
        print(f'compile_kernels: {text}', file=sys.stderr, flush=True)

    started = time.monotonic()
    for target in targets:
        with contextlib.suppress(FileNotFoundError):
            ready_mark(target).unlink()          # compile_kernels always compiles (or loads) anew
        ensure(target, say)
    say(f'{", ".join(targets)}: kernels ready in {jit.CACHE_DIR} '
        f'({time.monotonic() - started:.1f} s)')
    return EXIT_OK


if __name__ == '__main__':
    sys.exit(main())
