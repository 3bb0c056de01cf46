"""model_node's parameters (ROS-free): their Specs, the shipped defaults, the reading of parameters
files, and the validated settings they give, shared by model_node and ``offline`` (a tool imports
this, not the node). Units SI; poses in the model's global frame 0.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml

from walker_dynamics.can.paths import not_found, resolve_config_path
from walker_dynamics.engine import HANDLES, IDENTITY_ROTATION, RunnerConfig
from walker_dynamics.engine.layout import ADAPTED_NAMES, FILTER_SIZE
from walker_dynamics.engine.lookahead import MAX_PATH_POSES, STEP_BUDGET, HorizonConfig
from walker_dynamics.engine.observer import ObserverConfig
from walker_dynamics.interface.messages import OutputConfig
from walker_dynamics.model import InvalidParameterError, WalkerParams
from walker_dynamics.parameters import (
    AUTOSTART, PARAMETER_PREFIXES_OF_ROS, ParameterError, Spec, UnknownParameterError, check_all, read_params_file,
    read_params_files)

NODE_NAME = 'model_node'
MODEL_PREFIX = 'model.'
DEFAULT_PARAMS_FILE = 'walker.yaml'
"""Parameters file used, from the installed share/walker_dynamics/config, when no ``model.*`` is given."""
MAX_QOS_DEPTH = 2**31 - 1
"""The largest keep-last depth rclpy hands to rmw (a C int; a larger one fails the node's activation)."""


class InvalidNodeParameterError(ParameterError):
    """A parameter of model_node is missing, of the wrong type or out of range; ``name`` names it."""


_DEFAULTS = RunnerConfig()
_OUTPUT_DEFAULTS = OutputConfig()
_HORIZON_DEFAULTS = HorizonConfig()
_OBSERVER_DEFAULTS = ObserverConfig()

NODE_PARAMETERS = (
    Spec('rate_hz', 'float', _DEFAULTS.rate_hz, 'tick and output rate', 'Hz', '(0, 1000]'),
    Spec('substeps', 'int', _DEFAULTS.substeps, 'model steps per tick, dt = 1/(rate_hz·substeps) (2.5 ms shipped)',
         range='[1, 1000]'),
    Spec('max_catchup_ticks', 'int', _DEFAULTS.max_catchup_ticks,
         'a late tick integrates at most this many periods; older lag is dropped and counted', range='[1, 10000]',
         live=True),
    Spec('input_timeout', 'float', _DEFAULTS.input_timeout,
         "a handle without a valid sample for longer (its held sample stamped longer before a period's end) is "
         'stale in that period: ERROR, its wrench taken as zero', 's', '> 0', live=True),
    Spec('input_delay', 'float', _DEFAULTS.input_delay,
         'a period waits this long past its end for the samples stamped in it before it is integrated (see '
         "*Input handling*); replays then give offline's ticks bit for bit when every sample reaches the node "
         'within it. 0 = no added latency (a live walker as before); at most 8188 periods', 's', '>= 0', live=True),
    Spec('max_force', 'float', _DEFAULTS.max_force, 'a sample with a larger |F| is dropped as absurd', 'N', '> 0',
         live=True),
    Spec('max_torque', 'float', _DEFAULTS.max_torque, 'a sample with a larger |T| is dropped as absurd', 'N·m',
         '> 0', live=True),
    Spec('resync_after', 'int', _DEFAULTS.resync_after,
         "out-of-order samples in a row (a stamp from the future, a sensor clock that jumped back) after which a "
         "handle's stamp order re-anchors on the newest: counted as resyncs, the handle is never locked out",
         range='[1, 1000]', live=True),
    Spec('input_rate_hz', 'float', _DEFAULTS.input_rate_hz,
         "the load cells' nominal rate: gaps in the accepted stamps count the samples missing between them as "
         'lost on /diagnostics (what a full subscription queue dropped); 0: not known, nothing counted',
         'Hz', '[0, 100000]', live=True),
    *(Spec(f'{handle}_handle.mounting_rotation', 'floats', list(IDENTITY_ROTATION),
           f'row-major 3×3 proper rotation from the {handle} load-cell axes to frame-1 axes', length=9, live=True)
      for handle in HANDLES),
    Spec('initial_pose.x_w', 'float', _DEFAULTS.initial_pose[0],
         "initial x_w (at start and after ~/reset; a change applies at the next ~/reset), in the model's global "
         'frame 0 (odom y = −x_w)', 'm', live=True),
    Spec('initial_pose.y_w', 'float', _DEFAULTS.initial_pose[1], 'initial y_w in frame 0 (odom x = y_w)', 'm',
         live=True),
    Spec('initial_pose.theta_w', 'float', _DEFAULTS.initial_pose[2], 'initial heading theta_w (odom yaw)', 'rad',
         live=True),
    Spec('odom_frame_id', 'str', _OUTPUT_DEFAULTS.odom_frame_id, 'frame id of the odometry pose'),
    Spec('base_frame_id', 'str', _OUTPUT_DEFAULTS.base_frame_id, 'frame id of the walker (rear-axle midpoint)'),
    Spec('pose_covariance_diagonal', 'floats', list(_OUTPUT_DEFAULTS.pose_covariance_diagonal),
         'variances of x, y, z (m²), roll, pitch, yaw (rad²) of the odometry pose', range='>= 0', length=6,
         live=True),
    Spec('twist_covariance_diagonal', 'floats', list(_OUTPUT_DEFAULTS.twist_covariance_diagonal),
         'variances of the odometry twist (m²/s², rad²/s²)', range='>= 0', length=6, live=True),
    Spec('input_qos_depth', 'int', 50, 'keep-last depth of the wrench subscriptions (best effort): holds the '
         'samples that arrive while a tick and its look-ahead run (25 ms at 2 kHz; a look-ahead blocks the '
         'executor 2–3 ms, with 5 the wrench queue dropped samples at 1 kHz per handle)',
         range=f'[1, {MAX_QOS_DEPTH}]'),
    Spec('output_qos_depth', 'int', 10, 'keep-last depth of the outputs (reliable)',
         range=f'[1, {MAX_QOS_DEPTH}]'),
    Spec('diagnostics_period', 'float', 1.0, 'period of /diagnostics', 's', '> 0'),
    Spec('horizon_period', 'float', _HORIZON_DEFAULTS.period,
         'look-ahead every this long on the tick grid (paths, /walker/lookahead, markers): 0 = off (no look-ahead '
         'topics, bits 3/4 stay 0) or [1e-3, 60] and at least one tick (1/rate_hz); (2·horizon_s + '
         f'horizon_trend_s)/horizon_step model steps every period, at most {STEP_BUDGET:,.0f} a second '
         '(STEP_BUDGET; 17,200 at the defaults)', 's', '>= 0'),
    Spec('horizon_s', 'float', _HORIZON_DEFAULTS.horizon,
         'how far ahead the look-ahead predicts, a multiple of horizon_dt', 's', '(0, 10]'),
    Spec('horizon_dt', 'float', _HORIZON_DEFAULTS.path_dt,
         'one pose of the predicted paths every this long, at most horizon_s, a multiple of horizon_step; at most '
         f'{MAX_PATH_POSES} poses a path (MAX_PATH_POSES)', 's', '> 0'),
    Spec('horizon_step', 'float', _HORIZON_DEFAULTS.step,
         'model step of the look-ahead, at most horizon_dt (400 steps per path at the defaults)', 's', '>= 0.0001'),
    Spec('horizon_trend_s', 'float', _HORIZON_DEFAULTS.trend,
         'the trend roll-out (the wrenches run on at their recent rate of change this long) for the slide and '
         'lift warnings, at most horizon_s; 0 = off', 's', '>= 0'),
    Spec('horizon_trend_window', 'float', _HORIZON_DEFAULTS.trend_window,
         "the trend's rate is the slope of the wrenches of the predictions within this long", 's', '(0, 2]'),
    Spec('observer.odom_topic', 'str', '', 'nav_msgs/Odometry topic of measured odometry (odom → base_link, REP '
         '105; wheel encoders or motion capture) that the observer corrects the state to; empty = no observer '
         '(the open-loop model)', empty=True),
    Spec('observer.adapt', 'str', '', f'parameters the observer adapts online, comma-separated, of '
         f'{", ".join(ADAPTED_NAMES)} (e.g. "mu,m1,mu_n"); each estimate is the node\'s model.<name> value; '
         'empty = none', empty=True),
    Spec('observer.gate', 'float', _OBSERVER_DEFAULTS.gate,
         'a measurement whose squared Mahalanobis distance from the state exceeds this is gated (counted, not '
         'applied); chi-square with 5 dof, 20.515 = 99.9 %', range='> 0'),
    Spec('observer.resync_after', 'int', _OBSERVER_DEFAULTS.resync_after,
         'gated measurements in a row after which the state re-anchors on the measurement (counted as resyncs)',
         range='[1, 100000]'),
    Spec('observer.max_age', 'float', _OBSERVER_DEFAULTS.max_age,
         'a measurement stamped longer than this before the last period corrected is late (counted, not applied)',
         's', '[0, 10]'),
    Spec('observer.process_noise', 'floats', list(_OBSERVER_DEFAULTS.process_noise),
         'variance gained a second by x, y (m²/s), yaw (rad²/s), v_forward (m²/s³), yaw_rate (rad²/s³), mu (1/s), '
         'm1 (kg²/s), mu_n (1/s): how fast the filter lets the state and the adapted parameters move', range='>= 0',
         length=FILTER_SIZE),
    Spec('observer.initial_sd', 'floats', list(_OBSERVER_DEFAULTS.initial_sd),
         'sd of x, y (m), yaw (rad), v_forward (m/s), yaw_rate (rad/s), mu, m1 (kg), mu_n at the start; a '
         'parameter\'s sd never grows past it', range='>= 0', length=FILTER_SIZE),
    Spec('observer.variance_floor', 'floats', list(_OBSERVER_DEFAULTS.variance_floor),
         'least variance of a measured x, y (m²), yaw (rad²), v_forward (m²/s²), yaw_rate (rad²/s²) (a message '
         'covariance of 0 means unknown)', range='>= 0', length=5),
    Spec('observer.min_speed', 'float', _OBSERVER_DEFAULTS.min_speed,
         'mu is adapted only while |v_forward| exceeds this (otherwise held)', 'm/s', '>= 0'),
    Spec('observer.min_accel', 'float', _OBSERVER_DEFAULTS.min_accel,
         'm1 is adapted only while the forward acceleration exceeds this (otherwise held)', 'm/s²', '>= 0'),
    Spec('observer.min_slip', 'float', _OBSERVER_DEFAULTS.min_slip,
         'mu_n is adapted only while a lateral contact of the model (rear axle or caster) slides faster than this '
         '(otherwise held)', 'm/s', '>= 0'),
    Spec('observer.estimate_file', 'str', 'walker_estimate.yaml',
         'where ~/save_estimate writes the estimates as a parameters overlay (model_node, offline and identify '
         'take it as a further parameters file)'),
    Spec(AUTOSTART.name, 'bool', AUTOSTART.default, AUTOSTART.description),
)
"""model_node's own parameters (besides ``model.*`` and ROS's ``use_sim_time``), in the order of --help."""

_MODEL_TEXTS = {   # name -> (unit, range, description) of the WalkerParams field; the ranges are its own rules
    'm1': ('kg', '> 0', 'mass of body 1 (frame, rear wheels, electronics)'),
    'u1': ('m', '', 'body-1 centre of mass, x in frame 1'),
    'v1': ('m', '', 'body-1 centre of mass, y in frame 1'),
    'I1': ('kg·m²', '', 'body-1 yaw inertia about the rear-axle midpoint (not about its COM), more than m1·(u1²+v1²)'),
    'm2': ('kg', '> 0', 'mass of body 2 (the swivel caster)'),
    'u2': ('m', '', 'caster centre of mass along its trail arm (frame 2 x, from the swivel axis)'),
    'v2': ('m', '', 'caster centre of mass across its trail arm (frame 2 y)'),
    'I2': ('kg·m²', '', 'caster yaw inertia about the swivel axis (not about its COM), more than m2·(u2²+v2²)'),
    'L': ('m', '> 0', 'rear track: distance between the rear wheels A (left) and B (right)'),
    'x_c': ('m', '', 'swivel axis x in frame 1'),
    'y_c': ('m', '', 'swivel axis y in frame 1 (the wheelbase when x_c = 0), more than L_c'),
    'L_c': ('m', '> 0', 'caster trail: horizontal distance from the swivel axis to the wheel contact'),
    'x_lc': ('m', '>= 0', 'load cells at (-x_lc, y_lc) (left) and (+x_lc, y_lc) (right) in frame 1'),
    'y_lc': ('m', '', 'load-cell y in frame 1'),
    'h': ('m', '>= 0', 'load-cell height above the ground'),
    'g': ('m/s²', '> 0', 'gravitational acceleration'),
    'mu': ('', '[0, 1]', 'rolling-resistance coefficient of all three wheels (force = mu·N along the rolling '
                         'direction)'),
    'mu_n': ('', '>= 0', 'lateral friction coefficient: a wheel slides sideways once it needs more than mu_n·N'),
    'k': ('N·m·s/rad', '>= 0', 'viscous damping of the caster swivel'),
    'z1': ('m', '>= 0', "height of body 1's centre of mass above the floor, at most h (load transfer; 0 with z2 = 0: "
                        'quasi-static N)'),
    'z2': ('m', '>= 0', "height of the caster's centre of mass above the floor, at most h (load transfer)"),
    'breakaway_margin': ('', '>= 0', 'relative: a contact at rest breaks away above (1 + margin)·limit '
                                     '(stick-slip hysteresis)'),
    'stick_velocity': ('m/s', '>= 0', 'a contact with no slip history counts as at rest below this speed'),
    'regularization': ('', '(0, 0.001)', 'relative constraint-force mixing; keeps redundant stuck contacts solvable'),
}


def _model_specs() -> tuple[Spec, ...]:
    """The model's parameters, under ``model.``, live; the physical ones have no default (the file gives them)."""
    if set(_MODEL_TEXTS) != set(WalkerParams.names()):
        stale = sorted(set(_MODEL_TEXTS) ^ set(WalkerParams.names()))
        raise RuntimeError(f'model parameter texts out of date: {stale}')
    defaults = {f.name: f.default for f in dataclasses.fields(WalkerParams) if f.default is not dataclasses.MISSING}
    return tuple(Spec(MODEL_PREFIX + name, 'float', defaults.get(name), _MODEL_TEXTS[name][2], _MODEL_TEXTS[name][0],
                      _MODEL_TEXTS[name][1], live=True) for name in WalkerParams.names())


MODEL_PARAMETERS = _model_specs()
"""``model.*``: WalkerParams' fields, in its order."""
PARAMETERS = {spec.name: spec for spec in NODE_PARAMETERS + MODEL_PARAMETERS}
"""Every parameter model_node declares, by name."""


def shipped_defaults(given: Iterable[str]) -> tuple[Path | None, dict[str, Any]]:
    """Without any ``model.*`` parameter in ``given`` (the names given), the shipped config/walker.yaml
    supplies the defaults (as if ``--params-file .../config/walker.yaml`` came first; given parameters
    still win): (its path, its values); (None, {}) when a model.* is given."""
    if any(name.startswith(MODEL_PREFIX) for name in given):
        return None, {}
    path, values = shipped_parameters()
    if path is None:
        raise InvalidNodeParameterError(
            MODEL_PREFIX + WalkerParams.required_names()[0],
            f'no model.* parameters given and {not_found(DEFAULT_PARAMS_FILE)}: pass '
            f'--ros-args --params-file <prefix>/share/walker_dynamics/config/{DEFAULT_PARAMS_FILE}')
    return path, values


def shipped_parameters() -> tuple[Path | None, dict[str, Any]]:
    """The installed (else the source tree's) config/walker.yaml and its model_node parameters;
    (None, {}) when there is none."""
    path = resolve_config_path(DEFAULT_PARAMS_FILE)
    if not path.is_file():
        return None, {}
    return path, read_params_file(path, NODE_NAME)


def values_from_files(paths: Sequence[str | Path]) -> dict[str, Any]:
    """name -> value of every parameter as model_node declares them when started with these
    parameters files (``--params-file`` each, in this order: ``parameters.read_params_files``), read without rclpy;
    raises ParamsFileError, UnknownParameterError for a name model_node does not declare."""
    given = read_params_files(paths, NODE_NAME)
    for name in given:
        if name not in PARAMETERS and name != 'use_sim_time' and not name.startswith(PARAMETER_PREFIXES_OF_ROS):
            raise UnknownParameterError(name, NODE_NAME)
    _, shipped = shipped_defaults(given)
    return {name: given.get(name, shipped.get(name, spec.default)) for name, spec in PARAMETERS.items()}


@dataclass(frozen=True)
class NodeSettings:
    """Everything model_node reads from its parameters."""

    params: WalkerParams
    runner: RunnerConfig
    output: OutputConfig
    input_qos_depth: int
    output_qos_depth: int
    diagnostics_period: float
    horizon: HorizonConfig = _HORIZON_DEFAULTS
    observer: ObserverConfig = _OBSERVER_DEFAULTS
    odom_topic: str = ''
    estimate_file: str = 'walker_estimate.yaml'


def check_value(name: str, value: Any) -> Any:
    """One parameter value checked against its Spec (kind, length, range); raises InvalidNodeParameterError."""
    return PARAMETERS[name].check(InvalidNodeParameterError, value)


def settings_from(raw: Mapping[str, Any]) -> NodeSettings:
    """Validate parameter values (name -> value): each against its Spec, then the rules between them
    (the model's, the runner's, the look-ahead's); raises a ParameterError naming the parameter."""
    values = check_all(InvalidNodeParameterError, PARAMETERS.values(), raw)
    model = {name[len(MODEL_PREFIX):]: value for name, value in values.items() if name.startswith(MODEL_PREFIX)}
    try:
        params = WalkerParams.from_mapping(model)
    except InvalidParameterError as error:
        raise InvalidNodeParameterError(MODEL_PREFIX + error.name, error.reason) from None
    runner = RunnerConfig(
        rate_hz=values['rate_hz'], substeps=values['substeps'],
        input_timeout=values['input_timeout'], max_force=values['max_force'],
        max_torque=values['max_torque'], max_catchup_ticks=values['max_catchup_ticks'],
        resync_after=values['resync_after'], input_rate_hz=values['input_rate_hz'],
        input_delay=values['input_delay'],
        mounting={handle: tuple(values[f'{handle}_handle.mounting_rotation']) for handle in HANDLES},
        initial_pose=(values['initial_pose.x_w'], values['initial_pose.y_w'], values['initial_pose.theta_w']))
    output = OutputConfig(
        odom_frame_id=values['odom_frame_id'], base_frame_id=values['base_frame_id'],
        pose_covariance_diagonal=tuple(values['pose_covariance_diagonal']),
        twist_covariance_diagonal=tuple(values['twist_covariance_diagonal']))
    if 0.0 < values['horizon_period'] < runner.period * (1.0 - 1e-9):
        raise InvalidNodeParameterError('horizon_period', f'must be 0 (off) or at least one tick period '
                                        f'(1/rate_hz = {runner.period:g} s), got {values["horizon_period"]!r}')
    horizon = HorizonConfig(period=values['horizon_period'], horizon=values['horizon_s'],
                            path_dt=values['horizon_dt'], step=values['horizon_step'],
                            trend=values['horizon_trend_s'], trend_window=values['horizon_trend_window'])
    observer = observer_config(values, values['observer.odom_topic'] != '', adapt_names(values['observer.adapt']))
    return NodeSettings(params, runner, output, values['input_qos_depth'], values['output_qos_depth'],
                        values['diagnostics_period'], horizon, observer, values['observer.odom_topic'],
                        values['observer.estimate_file'])


def adapt_names(text: str) -> tuple[str, ...]:
    """The parameter names of ``observer.adapt`` / ``--adapt`` ("mu,m1"; spaces and empty items ignored)."""
    return tuple(name.strip() for name in text.split(',') if name.strip())


def observer_config(values: Mapping[str, Any], enabled: bool, adapt: tuple[str, ...]) -> ObserverConfig:
    """The observer's settings from checked ``observer.*`` values; raises InvalidObserverParameterError."""
    return ObserverConfig(
        enabled=enabled, gate=values['observer.gate'], resync_after=values['observer.resync_after'],
        process_noise=tuple(values['observer.process_noise']), initial_sd=tuple(values['observer.initial_sd']),
        adapt=adapt, min_speed=values['observer.min_speed'], min_accel=values['observer.min_accel'],
        min_slip=values['observer.min_slip'],
        variance_floor=tuple(values['observer.variance_floor']), max_age=values['observer.max_age'])


def estimate_overlay(estimates: Mapping[str, float], node_name: str = NODE_NAME) -> str:
    """A parameters overlay (YAML text) of the adapted parameters: ``node: ros__parameters: model: {...}``,
    exact floats; model_node, offline and identify read it after their other parameters files."""
    body = {node_name: {'ros__parameters': {'model': {name: float(value) for name, value in estimates.items()}}}}
    return '# model parameters estimated online by the observer (observer.adapt)\n' + yaml.safe_dump(body)
