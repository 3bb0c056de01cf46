"""observer_bags: walks made with the model itself for the observer's tests and ``bench/bench_observer.py``: a
scenario's noisy handle wrenches, the true motion of a walker whose parameters may change mid-walk (a floor
change), and its wheel odometry (nav_msgs/Odometry at 50 Hz) with Gaussian noise and its covariance."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synthetic_bags import scenario_samples
from walker_dynamics.engine import ModelRunner, RunnerConfig
from walker_dynamics.engine.layout import MEASUREMENT_POSE_COV, MEASUREMENT_SIZE, MEASUREMENT_TWIST_COV
from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.model.frames import tick_values
from walker_dynamics.parameters import HANDLES
from walker_dynamics.scenario import Scenario

ODOMETRY_TOPIC = '/walker/wheel_odom'
START_S = 1000.0
"""s, the bag clock at the scenario's time 0."""
WALKER_10_6 = {'m1': 10.2}
"""The walker of these walks: the shipped placeholders with m1 + m2 = 10.6 kg."""


@dataclass(frozen=True)
class OdometryNoise:
    """Gaussian noise of the wheel odometry (sd): position (m), yaw (rad), forward and sideways speed (m/s),
    yaw rate (rad/s); the messages' covariances say the same."""

    position: float = 0.005
    yaw: float = 0.005
    speed: float = 0.02
    yaw_rate: float = 0.02


@dataclass(frozen=True)
class Walk:
    """A generated walk: the wrench samples (``run_loop``'s arrays), the true motion at every tick (t s on the
    bag clock; x, y, yaw, v_forward, v_left, yaw_rate in odom / base_link) and the odometry (receive time ns,
    stamp s, ``layout.MEASUREMENT_SIZE`` values)."""

    samples: tuple[np.ndarray, ...]
    truth_t: np.ndarray
    truth: np.ndarray
    odometry: tuple[np.ndarray, np.ndarray, np.ndarray]


def walking(duration: float = 60.0, seed: int = 3, harder_from: float = math.inf, harder: float = 1.0) -> Scenario:
    """A walk of ``duration`` s: push off, then cycles of walking, pushing harder, easing off, turning and
    braking (rolling resistance and acceleration both excited); from ``harder_from`` s on the user pushes
    ``harder`` times as hard (a heavier floor)."""
    cycle = [(3.0, 0.5, 2.6, 2.6, 'walk'), (1.5, 0.3, 4.0, 4.0, 'push'), (2.0, 0.4, 1.5, 1.5, 'ease'),
             (1.5, 0.4, 1.5, 3.5, 'turn left'), (1.5, 0.4, 3.5, 1.5, 'turn right'), (0.6, 0.2, -1.5, -1.5, 'brake')]
    segments = [{'label': 'rest', 'until': 1.0, 'ramp': 0.0, 'left': [0, 0, -10, 0, 0, 0],
                 'right': [0, 0, -10, 0, 0, 0]},
                {'label': 'push off', 'until': 2.5, 'ramp': 0.3, 'left': [0, 6, -20, 0, 0, 0],
                 'right': [0, 6, -20, 0, 0, 0]}]
    t = 2.5
    while t < duration:
        for length, ramp, left, right, label in cycle:
            if t >= harder_from:
                left, right = harder * left, harder * right
            t = min(duration, t + length)
            segments.append({'label': label, 'until': t, 'ramp': ramp, 'left': [0, left, -20, 0, 0, 0],
                             'right': [0, right, -20, 0, 0, 0]})
            if t >= duration:
                break
    return Scenario.from_mapping({'rate_hz': 250, 'segments': segments,
                                  'noise': {'force': 0.3, 'torque': 0.01, 'seed': seed}})


def sliding(duration: float = 30.0, twist: float = 35.0, pulse: float = 0.4, calm_from: float = math.inf,
            seed: int = 3) -> Scenario:
    """A walk of ``duration`` s whose steady pushes alternate with ``pulse`` s twists of the handles (one pulled
    back and the other pushed by ``twist`` N, left then right) that spin the walker faster than its rear tyres
    hold: the rear axle slides sideways; from ``calm_from`` s on the twists stop (walking and easing off only)."""
    cycle = [(2.0, 0.3, 4.0, 4.0), (pulse, 0.1, -twist, twist), (2.0, 0.3, 3.0, 3.0), (pulse, 0.1, twist, -twist)]
    segments = [{'until': 1.0, 'ramp': 0.0, 'left': [0, 0, -10, 0, 0, 0], 'right': [0, 0, -10, 0, 0, 0]}]
    t = 1.0
    while t < duration:
        for length, ramp, left, right in cycle:
            if t >= calm_from and left != right:
                left = right = 3.5
            end = min(duration, t + length)
            segments.append({'until': end, 'ramp': min(ramp, end - t), 'left': [0, left, -20, 0, 0, 0],
                             'right': [0, right, -20, 0, 0, 0]})
            t = end
            if t >= duration:
                break
    return Scenario.from_mapping({'rate_hz': 250, 'segments': segments,
                                  'noise': {'force': 0.3, 'torque': 0.01, 'seed': seed}})


def held(duration: float, left, right, *, seed: int = 5) -> Scenario:
    """The same wrenches throughout (N, N·m per handle): standing with the hands resting, or a steady push."""
    segment = {'until': duration, 'left': list(left), 'right': list(right)}
    return Scenario.from_mapping({'rate_hz': 250, 'segments': [segment],
                                  'noise': {'force': 0.3, 'torque': 0.01, 'seed': seed}})


def params_of(base: WalkerParams, **changes: float) -> WalkerParams:
    """``base`` with ``changes``, validated."""
    params = dataclasses.replace(base, **changes)
    params.validate()
    return params


def generate(scenario: Scenario, params: WalkerParams, runner: RunnerConfig, *, changes: dict | None = None,
             change_at: float = 30.0, noise: OdometryNoise = OdometryNoise(),
             rate_hz: float = 50.0, latency: float = 0.002, seed: int = 0) -> Walk:
    """The true motion of the walker with ``params`` under ``scenario``'s wrenches, ``changes`` (parameter
    values) from ``change_at`` s on, and its noisy odometry at ``rate_hz`` (received ``latency`` s after its
    stamp)."""
    samples = scenario_samples(scenario, START_S)
    times_ns, handles, stamps, wrenches = samples
    model = ModelRunner(WalkerModel(params), runner)
    ticks = np.arange(START_S + runner.period, START_S + scenario.duration, runner.period)
    rows, k, changed = [], 0, changes is None
    model.tick(START_S)
    for now in ticks:
        while k < len(stamps) and stamps[k] <= now + 1e-9:
            model.on_wrench(HANDLES[handles[k]], stamps[k], wrenches[k])
            k += 1
        if not changed and now - START_S >= change_at:
            model.update(model=WalkerModel(params_of(params, **changes)))
            changed = True
        for result in model.tick(now + 1e-7):
            values = tick_values(result.state.packed)
            rows.append((result.stamp, *values[:3], *values[5:8]))
    table = np.array(rows)
    truth_t, truth = table[:, 0], table[:, 1:]
    every = max(1, int(round(runner.rate_hz / rate_hz)))
    picked = np.arange(every - 1, len(truth_t), every)
    rng = np.random.default_rng(seed)
    sigma = np.array([noise.position, noise.position, noise.yaw, noise.speed, noise.speed, noise.yaw_rate])
    measured = truth[picked] + sigma * rng.standard_normal((len(picked), 6))
    values = np.zeros((len(picked), MEASUREMENT_SIZE))
    values[:, :6] = measured
    for i in range(3):
        values[:, MEASUREMENT_POSE_COV + 4 * i] = sigma[i] ** 2
        values[:, MEASUREMENT_TWIST_COV + 4 * i] = sigma[3 + i] ** 2
    odometry = (np.rint((truth_t[picked] + latency) * 1e9).astype(np.int64), truth_t[picked].copy(), values)
    return Walk(samples, truth_t, truth, odometry)


def write_walk_bag(path: str | Path, walk: Walk, topic: str = ODOMETRY_TOPIC,
                   odometry: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
    """A bag of the walk's wrenches and its odometry (``odometry``: another one, e.g. with faults) on ``topic``."""
    from rclpy.serialization import serialize_message
    from synthetic_bags import write_wrenches_and_odometry
    receive_ns, stamps, values = walk.odometry if odometry is None else odometry
    write_wrenches_and_odometry(path, walk.samples, topic, [
        (int(t), serialize_message(odometry_message(stamp, row)))
        for t, stamp, row in zip(receive_ns.tolist(), stamps.tolist(), values)])


def odometry_message(stamp: float, values):
    """A nav_msgs/Odometry (odom → base_link) of measurement ``values`` stamped ``stamp`` s."""
    from nav_msgs.msg import Odometry
    from walker_dynamics.model.frames import yaw_quaternion
    msg = Odometry()
    sec = int(np.floor(stamp))
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, int(round((stamp - sec) * 1e9))
    msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(values[0]), float(values[1])
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = yaw_quaternion(float(values[2]))
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(values[3]), float(values[4])
    msg.twist.twist.angular.z = float(values[5])
    pose, twist = np.zeros((6, 6)), np.zeros((6, 6))
    axes = (0, 1, 5)
    for i, a in enumerate(axes):
        for j, b in enumerate(axes):
            pose[a, b] = values[MEASUREMENT_POSE_COV + 3 * i + j]
            twist[a, b] = values[MEASUREMENT_TWIST_COV + 3 * i + j]
    msg.pose.covariance, msg.twist.covariance = pose.ravel().tolist(), twist.ravel().tolist()
    return msg
