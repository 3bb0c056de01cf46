"""demo_chain: the demo's live chain (steps 1 and 2 of ``demo``): model_node and can_driver_with_emulator as
processes, a recorder in this process (EventsExecutor) writing the wrenches, the model's outputs and
/diagnostics into a bag until the samples' stamps span the scenario; both processes stopped in every case.
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from walker_dynamics import processes
from walker_dynamics.model.contacts import Mode

CAN_CHANNEL = 'walker_demo'
DRIVER_NODE = 'can_driver_node'
RETRY_S = 0.25
"""s between two requests of one lifecycle transition of the driver (an answer can be lost while discovery is
one-sided); the emulated load cells play the scenario from the driver's first start command, so a late
activation only delays the walk."""
START_SILENCE = 30.0
"""s a starting process may stay silent: model_node logs its compile's progress every few seconds."""
STOP_TIMEOUT = 5.0
LAG_LIMIT = 10.0
"""s the recording may run past the scenario's duration while the chain's last samples are still on their way."""
WRENCH_DEPTH = 5000
"""The recorder's queue of each wrench topic (best effort, as published): 10 s of samples at 500 Hz, so that
a stall of the recording process on a loaded machine loses nothing (with 1 s, a 2.2 s stall under a CPU hog
lost 7.5 % of the samples the driver had published)."""


def model_node_command(params: list[Path]) -> list[str]:
    """model_node as its own process, from this interpreter (works in a venv and a colcon install)."""
    from walker_dynamics.tools.offline.offline_run import params_file_args
    return [sys.executable, '-m', 'walker_dynamics.nodes.model_node', '--ros-args', *params_file_args(params)]


def chain_command(args: argparse.Namespace, scenario_path: Path, params_file: Path) -> list[str]:
    """can_driver_with_emulator as its own process, its parameters written to ``params_file``."""
    import yaml
    bus = {'interface': 'virtual', 'channel': CAN_CHANNEL, 'profile': args.profile}
    params_file.write_text(yaml.safe_dump({
        'loadcell_emulator': {'ros__parameters': {**bus, 'scenario': str(scenario_path),
                                                  'rate_hz': float(args.sensor_rate)}},
        'can_driver_node': {'ros__parameters': {**bus, 'autostart': False}}}), encoding='utf-8')
    return [sys.executable, '-m', 'walker_dynamics.nodes.emulated_driver', '--ros-args', '--params-file',
            str(params_file)]


def record(args: argparse.Namespace, params: list[Path], scenario_path: Path, bag: Path,
           out: Path) -> dict[str, int]:
    """Steps 1 and 2: run the live chain for the scenario's duration; returns messages per topic."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from rclpy.signals import SignalHandlerOptions
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from std_msgs.msg import UInt8

    from walker_dynamics.bags import BagWriter
    from walker_dynamics.bags.recorder import BagRecorder
    from walker_dynamics.compiling import BAG_RECORDER, announced
    from walker_dynamics.interface.messages import ODOMETRY_TOPIC, SLIP_MODE_TOPIC, WRENCH_TOPICS, wrench_sample
    from walker_dynamics.parameters import HANDLES
    from walker_dynamics.progress import ProgressLine
    from walker_dynamics.scenario import Scenario
    from walker_dynamics.tools.offline.output_bag import OUTPUT_TOPICS

    scenario = Scenario.from_yaml(scenario_path)
    reliable = QoSProfile(depth=100)
    sensor = QoSProfile(depth=WRENCH_DEPTH, reliability=qos_profile_sensor_data.reliability,
                        durability=qos_profile_sensor_data.durability)
    topics = {**{topic: (WrenchStamped, sensor) for topic in WRENCH_TOPICS.values()},
              **{topic: (msg_type, reliable) for topic, msg_type in OUTPUT_TOPICS}}
    logs = {name: out / f'{name}.log' for name in ('model_node', 'can_driver_with_emulator')}
    started = []
    signal.signal(signal.SIGINT, _on_ctrl_c)  # Ctrl-C = KeyboardInterrupt, also when started with SIGINT ignored
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    recorder = None
    executor = EventsExecutor()
    try:
        with BagWriter(bag, storage=args.storage) as writer:
            with announced(BAG_RECORDER, lambda text: print(f'demo: {text}', flush=True)):
                recorder = BagRecorder(writer, topics)
            latest = {}
            recorder.create_subscription(Odometry, ODOMETRY_TOPIC,
                                         lambda m: latest.__setitem__('odom', m), reliable)
            recorder.create_subscription(UInt8, SLIP_MODE_TOPIC,
                                         lambda m: latest.__setitem__('mode', m.data), reliable)
            stamps = []    # (first, newest) header stamp of the left wrenches recorded, s
            recorder.create_subscription(
                WrenchStamped, WRENCH_TOPICS[HANDLES[0]],
                lambda data: _note_stamp(stamps, wrench_sample(data).stamp), sensor, raw=True)
            executor.add_node(recorder)
            started.append(_start(model_node_command(params), logs['model_node']))
            _wait_until(executor, lambda: recorder.count_publishers(ODOMETRY_TOPIC) > 0, started, logs)
            started.append(_start(chain_command(args, scenario_path, out / 'chain_params.yaml'),
                                  logs['can_driver_with_emulator']))
            # the driver starts its load cells only once the recorder hears its wrench topics: no sample
            # is published before discovery has matched them (configure, matched, activate)
            driver = recorder.create_client(ChangeState, f'/{DRIVER_NODE}/change_state')
            _wait_until(executor, driver.service_is_ready, started, logs)
            _transition(executor, driver, Transition.TRANSITION_CONFIGURE,
                        lambda: all(recorder.count_publishers(t) for t in WRENCH_TOPICS.values()), started, logs)
            _transition(executor, driver, Transition.TRANSITION_ACTIVATE,
                        lambda: any(recorder.counts[t] for t in WRENCH_TOPICS.values()), started, logs)
            progress = ProgressLine('demo', scenario.duration, enabled=not args.quiet)
            start = time.monotonic()
            # until the bag holds the whole scenario (by the samples' own stamps: a loaded machine delays
            # the chain, and the walker's coming to rest is at the scenario's end), at most LAG_LIMIT more
            while not _recorded(scenario.duration + 0.3, elapsed := time.monotonic() - start, stamps):
                executor.spin_once(timeout_sec=0.01)
                _check(started, logs)
                progress.update(min(elapsed, scenario.duration), _status(latest))
            progress.finish(scenario.duration, _status(latest))
            # the driver stops its load cells (deactivate: they get their stop command) before its process
            # ends, so every sample they sent was sent to a driver still reading; the recorder drains the rest
            request = ChangeState.Request()
            request.transition.id = Transition.TRANSITION_DEACTIVATE
            answer, given_up = driver.call_async(request), time.monotonic() + STOP_TIMEOUT
            _wait_until(executor, lambda: answer.done() or time.monotonic() > given_up, started, logs)
            _drain(executor, recorder, WRENCH_TOPICS.values())
            processes.stop(started.pop(), STOP_TIMEOUT)
            return dict(recorder.counts)
    finally:
        for process in reversed(started):
            processes.stop(process, STOP_TIMEOUT)
        if recorder is not None:
            executor.remove_node(recorder)
            recorder.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()


def _transition(executor, client, transition: int, reached: Callable[[], bool], started: list[subprocess.Popen],
                logs: dict[str, Path]) -> None:
    """Ask the driver (a lifecycle node) for ``transition`` until ``reached()`` (judged by the graph: a
    service answer can be lost while discovery is one-sided, so the request is sent again every
    RETRY_S); RuntimeError after START_SILENCE s."""
    from lifecycle_msgs.srv import ChangeState
    given_up = time.monotonic() + START_SILENCE
    while not reached():
        if time.monotonic() > given_up:
            raise RuntimeError(f'{DRIVER_NODE} did not take lifecycle transition {transition} within '
                               f'{START_SILENCE:g} s; see {list(logs.values())[-1]}')
        request = ChangeState.Request()
        request.transition.id = transition
        client.call_async(request)       # a repeated request for a state reached already is refused: harmless
        retry = time.monotonic() + RETRY_S
        _wait_until(executor, lambda: reached() or time.monotonic() > retry, started, logs)


def _drain(executor, recorder, topics, quiet_s: float = 0.3, limit_s: float = 5.0) -> None:
    """Spin until no message of ``topics`` came for ``quiet_s`` (at most ``limit_s``)."""
    counts = None
    quiet_since = given_up = time.monotonic()
    given_up += limit_s
    while time.monotonic() - quiet_since < quiet_s and time.monotonic() < given_up:
        executor.spin_once(timeout_sec=0.02)
        CtrlC.check()
        now = [recorder.counts[t] for t in topics]
        if now != counts:
            counts, quiet_since = now, time.monotonic()


def _recorded(duration: float, elapsed: float, stamps: list[float]) -> bool:
    """True once ``duration`` s have passed and the recorded samples' stamps span it, or LAG_LIMIT s more."""
    spanned = bool(stamps) and stamps[1] - stamps[0] >= duration
    return elapsed >= duration + LAG_LIMIT or (elapsed >= duration and spanned)


def _note_stamp(stamps: list[float], stamp: float) -> None:
    """Keep the first and the newest header stamp (s) of the recorded wrenches in ``stamps``."""
    stamps[:] = [stamps[0] if stamps else stamp, stamp]


def _start(command: list[str], log_path: Path) -> subprocess.Popen:
    with open(log_path, 'w', encoding='utf-8') as log:  # dies with the demo, even on SIGKILL
        return processes.start(command, stdout=log, stderr=subprocess.STDOUT)


def _check(started: list[subprocess.Popen], logs: dict[str, Path]) -> None:
    """Raise if Ctrl-C came or a started process exited."""
    CtrlC.check()
    for process, (name, log) in zip(started, logs.items()):
        if process.poll() is not None:
            raise RuntimeError(f'{name} exited with {process.returncode}:\n' + log.read_text(encoding='utf-8'))


def _wait_until(executor, condition, started: list[subprocess.Popen], logs: dict[str, Path]) -> None:
    """Spin until ``condition()``; the process started last may take as long as it keeps logging
    (a first compile), at most START_SILENCE s in silence. Its compile lines are shown here."""
    name, log = list(logs.items())[len(started) - 1]
    size, shown, quiet_since = 0, 0, time.monotonic()
    while not condition():
        _check(started, logs)
        now_size = log.stat().st_size
        if now_size != size:
            size, quiet_since = now_size, time.monotonic()
            lines = log.read_text(encoding='utf-8', errors='replace').splitlines()
            for line in lines[shown:]:
                if 'compil' in line:
                    print(f'demo: {line.rsplit("]: ", 1)[-1]}', flush=True)
            shown = len(lines)
        elif time.monotonic() - quiet_since > START_SILENCE:
            raise RuntimeError(f'{name} did not come up: silent for {START_SILENCE:g} s; see {log}')
        executor.spin_once(timeout_sec=0.05)


class CtrlC:
    """Whether Ctrl-C came. The KeyboardInterrupt the handler raises can be lost: raised inside an
    rclpy callback it reaches main as another exception (pybind11: "RuntimeError: Unable to convert
    call argument"), raised inside a ``__del__`` Python prints and drops it. So every loop and every
    stage also checks the flag (``check``)."""

    seen = False

    @classmethod
    def check(cls) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came, even if its first KeyboardInterrupt was lost."""
        if cls.seen:
            raise KeyboardInterrupt


def _on_ctrl_c(signum: int, frame) -> None:
    """SIGINT handler: remember it, then raise KeyboardInterrupt as Python's default handler does."""
    CtrlC.seen = True
    raise KeyboardInterrupt


def _status(latest: dict) -> str:
    odom = latest.get('odom')
    if odom is None:
        return 'waiting for the model'
    twist = odom.twist.twist.linear
    mode = latest.get('mode', 0)
    named = ((Mode.REAR_SLIDING, 'rear sliding'), (Mode.CASTER_SLIDING, 'caster sliding'), (Mode.LIFTED, 'lifted'))
    flags = ','.join(name for bit, name in named if mode & bit) or 'rolling'
    return (f'x {odom.pose.pose.position.x:+6.2f} m  y {odom.pose.pose.position.y:+6.2f} m  '
            f'v {twist.x:+5.2f} m/s  {flags}')
