"""The nodes' shared main (walker_dynamics.nodes.node_main) on the colcon-installed executables: Ctrl-C at
any moment of a running node exits 0 without a traceback, and a parameter the node does not know
stops it with one FATAL line naming it and exit code 2.

Half of the runs start the node with SIGINT ignored, as a non-interactive shell starts a background
job (``model_node &`` in a script): Python then raises no KeyboardInterrupt, and rclpy's own handler
used to invalidate the context under a publishing callback ("publisher's context is invalid").
"""
from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.qos import qos_profile_sensor_data

from ros_fixtures import REPO, colcon_install, spin_until  # noqa: F401 (fixture)
from walker_dynamics import processes
from walker_dynamics.interface.messages import WRENCH_TOPICS, array_to_wrench

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures('compiled_kernels')]

PUSH = np.array([0.0, 12.0, 0.0, 0.0, 0.0, 0.0])
STOP_TIMEOUT = 15.0      # s, generous: a loaded machine; a hang fails the test, it does not time it
START_TIMEOUT = 120.0    # s, ten nodes starting at once: a liveness bound (30 s ran out at load 11 on 2 cores)
IGNORING_SIGINT = ['sh', '-c', 'trap "" INT; exec "$0" "$@"']   # exec: the node keeps the shell's pid
COMMANDS = {
    'model_node': ['--ros-args', '--params-file', str(REPO / 'config' / 'walker.yaml')],
    'can_driver_node': ['--ros-args', '-p', 'channel:=shutdown_test', '-p', 'diagnostics_period:=0.01'],
    'loadcell_emulator': ['--ros-args', '-p', 'channel:=shutdown_test'],
}
# what each node logs (INFO) at the end of its construction: from then on it spins
UP_MARKERS = {'model_node': 'running at', 'can_driver_node': ' base 0x0 -> ', 'loadcell_emulator': 'emulating '}


class Run:
    """One installed node process, output in a file, stopped by SIGINT at ``stop_at`` (monotonic)."""

    def __init__(self, install, name: str, folder: Path, index: int, args: list[str] | None = None,
                 sigint_ignored: bool = False, executor: str = 'events'):
        self.name = name
        self.log = folder / f'{name}_{index}.log'
        command = [str(install.executable(name)), '--executor', executor,
                   *(COMMANDS[name] if args is None else args)]
        with open(self.log, 'w', encoding='utf-8') as out:
            self.process = processes.start([*IGNORING_SIGINT, *command] if sigint_ignored else command,
                                           env=install.env, stdout=out, stderr=subprocess.STDOUT)
        self.stop_at: float | None = None

    @property
    def output(self) -> str:
        return self.log.read_text(encoding='utf-8')

    def is_up(self) -> bool:
        return UP_MARKERS[self.name] in self.output

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


@pytest.fixture
def wrench_publisher():
    """A node publishing both handle wrenches every 5 ms (while the test spins it)."""
    rclpy.init()
    node = rclpy.create_node('shutdown_probe')
    publishers = [node.create_publisher(WrenchStamped, WRENCH_TOPICS[h], qos_profile_sensor_data)
                  for h in ('left', 'right')]

    def publish() -> None:
        stamp = node.get_clock().now().nanoseconds * 1e-9
        for publisher in publishers:
            publisher.publish(array_to_wrench(PUSH, stamp, 'load_cell'))
    node.create_timer(0.005, publish)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def interrupt_while_running(install, folder: Path, node: str, delays: list[float], probe,
                            executor: str) -> list[Run]:
    """Start one process per delay at once (every other one ignoring SIGINT from its start); SIGINT
    each ``delay`` s after it is up; wait for all."""
    runs = [Run(install, node, folder, i, sigint_ignored=i % 2 == 1, executor=executor) for i in range(len(delays))]
    try:
        pending = list(zip(runs, delays))
        deadline = time.monotonic() + START_TIMEOUT
        while pending:
            assert time.monotonic() < deadline, 'not up: ' + ' | '.join(run.output for run, _ in pending)
            rclpy.spin_once(probe, timeout_sec=0.005)
            now = time.monotonic()
            for run, delay in list(pending):
                assert run.process.poll() is None, run.output
                if run.stop_at is None and run.is_up():
                    run.stop_at = now + delay
                elif run.stop_at is not None and now >= run.stop_at:
                    run.process.send_signal(signal.SIGINT)
                    pending.remove((run, delay))
        assert spin_until(probe, lambda: all(run.process.poll() is not None for run in runs), STOP_TIMEOUT), \
            'a node did not stop on SIGINT'
        return runs
    finally:
        for run in runs:
            run.close()


@pytest.mark.slow
@pytest.mark.parametrize('node, count, executor', [
    ('model_node', 10, 'events'), ('model_node', 4, 'single'), ('can_driver_node', 4, 'events'),
    ('can_driver_node', 2, 'single'), ('loadcell_emulator', 2, 'events')])
def test_sigint_while_running_exits_0_without_traceback(colcon_install, tmp_path, wrench_publisher,  # noqa: F811
                                                        node, count, executor):
    rng = random.Random(count)
    delays = [rng.uniform(0.3, 1.5) for _ in range(count)]
    for run in interrupt_while_running(colcon_install, tmp_path, node, delays, wrench_publisher, executor):
        assert run.process.returncode == 0, run.output
        assert 'Traceback' not in run.output and 'RCLError' not in run.output, run.output


def test_sigint_during_the_node_construction_exits_0_without_traceback(
        colcon_install, tmp_path, wrench_publisher):  # noqa: F811 (fixture)
    """Without parameters model_node logs where its defaults come from while it declares them: a
    SIGINT sent as that line appears arrives while the node is being built."""
    run = Run(colcon_install, 'model_node', tmp_path, 0, args=[])
    try:
        assert spin_until(wrench_publisher, lambda: 'no model.* parameters given' in run.output, START_TIMEOUT), \
            run.output
        run.process.send_signal(signal.SIGINT)
        assert run.process.wait(STOP_TIMEOUT) == 0, run.output
        assert 'Traceback' not in run.output, run.output
    finally:
        run.close()


@pytest.mark.parametrize('node, typo', [('model_node', 'rate_hx'), ('can_driver_node', 'left.baseid'),
                                        ('loadcell_emulator', 'scenaro')])
def test_unknown_parameter_is_one_fatal_line_and_exit_2(colcon_install, tmp_path, node, typo):  # noqa: F811
    done = subprocess.run([str(colcon_install.executable(node)), *COMMANDS[node], '-p', f'{typo}:=1'],
                          env=colcon_install.env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    output = done.stdout + done.stderr
    assert done.returncode == 2, output
    lines = [line for line in output.splitlines() if typo in line]
    assert len(lines) == 1 and '[FATAL]' in lines[0] and 'unknown parameter' in lines[0], output
    assert 'Traceback' not in output


@pytest.mark.parametrize('args, env', [(['--executor', 'multi'], {}), ([], {'WALKER_EXECUTOR': 'multi'})])
def test_an_unknown_executor_is_refused_before_rclpy_starts(colcon_install, args, env):  # noqa: F811
    done = subprocess.run([str(colcon_install.executable('model_node')), *args],
                          env={**colcon_install.env, **env}, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "'multi'" in done.stderr and 'events' in done.stderr and 'Traceback' not in done.stderr


def test_help_documents_the_executor_choice(colcon_install):  # noqa: F811
    done = subprocess.run([str(colcon_install.executable('model_node')), '--help'],
                          env=colcon_install.env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and '--executor {events,single}' in done.stdout, done.stdout
    assert 'WALKER_EXECUTOR' in done.stdout


HEAP_SCRIPT = """
import gc, rclpy
from walker_dynamics.nodes.model_node import ModelNode
rclpy.init(args=['--ros-args', '--params-file', {config!r}])
node = ModelNode()
print(len(gc.get_objects(generation=2)), gc.get_freeze_count())
node.stop()
print(gc.get_freeze_count())
node.destroy_node()
rclpy.try_shutdown()
"""


def test_a_configured_node_leaves_the_collectors_full_pass_almost_nothing_to_walk():
    """After configure the objects alive (numba's kernels, the model) sit in the frozen generation: a full
    collection while the node ticks walks under 1 % of them; shut down, the node gives them back to the
    collector. Before, the oldest generation held them all and one full pass on a tick stalled model_node
    for 35 periods (170 ms)."""
    script = HEAP_SCRIPT.format(config=str(REPO / 'config' / 'walker.yaml'))
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr
    oldest, frozen, after_shutdown = map(int, done.stdout.split()[-3:])
    assert frozen > 100_000 and oldest < 0.01 * frozen, (oldest, frozen)
    assert after_shutdown == 0
