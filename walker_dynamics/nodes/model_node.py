"""model_node: the walker dynamics model live on the ROS 2 graph.

A managed (lifecycle) node: configure checks the parameters and builds the model, activate starts
the ticks at the initial pose. Subscribes to the two handle wrenches (sensor-data QoS), runs the
model at a fixed ``rate_hz`` on the node clock (sim time works), publishes odometry, caster joint,
normal and constraint forces and the slip mode (reliable, keep last), /diagnostics at about 1 Hz
and offers ``~/reset``. Live parameters (model.*, input limits, timeout, covariances, ...) are
applied from the next tick on; the others are read-only. Every ``horizon_period`` a look-ahead
(walker_dynamics.engine.lookahead, on a worker thread) adds the predicted and stop paths, its summary
and markers. All behaviour lives in walker_dynamics.engine, walker_dynamics.nodes.messages and
walker_dynamics.nodes.lookahead_messages (the outputs as CDR bytes); this module only wires ROS to them.
"""
from __future__ import annotations

import ast
import inspect
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry, Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, UInt8
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray
from diagnostic_msgs.msg import DiagnosticArray

from walker_dynamics.can.paths import resolve_config_path
from walker_dynamics.compiling import announced
from walker_dynamics.engine import (
    HANDLES, IDENTITY_ROTATION, ModelRunner, RunnerConfig, TickResult)
from walker_dynamics.engine.lookahead import (
    MAX_PATH_POSES, STEP_BUDGET, BackgroundPredictor, HorizonConfig, next_prediction)
from walker_dynamics.nodes.messages import (
    CASTER_JOINT_TOPIC, CONSTRAINT_FORCES_TOPIC, DIAGNOSTICS_TOPIC, LOOKAHEAD_TOPIC, MARKERS_TOPIC,
    NORMAL_FORCES_TOPIC, ODOMETRY_TOPIC, PREDICTED_PATH_TOPIC, SLIP_MODE_TOPIC, STOP_PATH_TOPIC, WRENCH_TOPICS,
    DiagnosticsWindow, NonFiniteOutputError, OutputConfig, TickEncoder, tick_outputs, wrench_sample)
from walker_dynamics.nodes.lookahead_messages import LookaheadEncoder
from walker_dynamics.model import (
    InvalidParameterError, NonFiniteInputError, NonFiniteStateError, WalkerModel, WalkerParams)
from walker_dynamics.parameters import ParameterError, check_number, read_params_file
from walker_dynamics.nodes.node_main import (
    AUTOSTART, PARAMETER_PREFIXES_OF_ROS, ManagedNode, UnknownParameterError, descriptor, parse_cli, plain_value,
    reject_undeclared, run_node)

NODE_NAME = 'model_node'
MODEL_PREFIX = 'model.'
DEFAULT_PARAMS_FILE = 'walker.yaml'
"""Parameters file used, from the installed share/walker_dynamics/config, when no ``model.*`` is given."""


class InvalidNodeParameterError(ParameterError):
    """A parameter of model_node is missing, of the wrong type or out of range; ``name`` names it."""


@dataclass(frozen=True)
class Param:
    """One declared parameter: name, default (None: required), kind, description with units, and
    whether a change is applied at run time (``live``; else it is read-only)."""

    name: str
    default: Any
    kind: str
    description: str
    live: bool = False


_DEFAULTS = RunnerConfig()
_OUTPUT_DEFAULTS = OutputConfig()
_HORIZON_DEFAULTS = HorizonConfig()
_ZERO = (0.0,) * 6

NODE_PARAMETERS = (
    Param('rate_hz', _DEFAULTS.rate_hz, 'float', 'Hz, output and tick rate, (0, 1000]'),
    Param('substeps', _DEFAULTS.substeps, 'int', 'model steps per tick (dt = 1/(rate_hz·substeps))'),
    Param('max_catchup_ticks', _DEFAULTS.max_catchup_ticks, 'int',
          'periods integrated at most in one late tick; older lag is dropped and counted', live=True),
    Param('input_timeout', _DEFAULTS.input_timeout, 'float',
          's, a handle without a valid sample for longer is stale: ERROR, its wrench taken as zero', live=True),
    Param('input_delay', _DEFAULTS.input_delay, 'float',
          's, a period waits this long past its end for samples stamped in it before it is integrated: '
          'replays give the offline result tick for tick when every sample comes within it (0: no added '
          'latency)', live=True),
    Param('max_force', _DEFAULTS.max_force, 'float', 'N, samples with a larger |F| are dropped', live=True),
    Param('max_torque', _DEFAULTS.max_torque, 'float', 'N·m, samples with a larger |T| are dropped', live=True),
    Param('resync_after', _DEFAULTS.resync_after, 'int',
          'out-of-order samples in a row that re-anchor a handle\'s stamp order (a sensor clock that jumped)',
          live=True),
    Param('input_rate_hz', _DEFAULTS.input_rate_hz, 'float',
          'Hz, the load cells\' nominal rate: stamp gaps count lost samples on /diagnostics (0: not known)',
          live=True),
    *(Param(f'{handle}_handle.mounting_rotation', list(IDENTITY_ROTATION), 'floats9',
            f'row-major 3×3 rotation from the {handle} load-cell axes to frame-1 axes', live=True)
      for handle in HANDLES),
    Param('initial_pose.x_w', _DEFAULTS.initial_pose[0], 'float', 'm, initial x_w in the model frame 0 '
          '(a change applies at the next ~/reset)', live=True),
    Param('initial_pose.y_w', _DEFAULTS.initial_pose[1], 'float', 'm, initial y_w in the model frame 0', live=True),
    Param('initial_pose.theta_w', _DEFAULTS.initial_pose[2], 'float', 'rad, initial heading theta_w', live=True),
    Param('odom_frame_id', _OUTPUT_DEFAULTS.odom_frame_id, 'str', 'frame of the odometry pose'),
    Param('base_frame_id', _OUTPUT_DEFAULTS.base_frame_id, 'str', 'frame of the walker (rear-axle midpoint)'),
    Param('pose_covariance_diagonal', list(_OUTPUT_DEFAULTS.pose_covariance_diagonal), 'floats6',
          'variances of x, y, z (m²), roll, pitch, yaw (rad²) of the odometry pose', live=True),
    Param('twist_covariance_diagonal', list(_OUTPUT_DEFAULTS.twist_covariance_diagonal), 'floats6',
          'variances of the odometry twist (m²/s², rad²/s²)', live=True),
    Param('input_qos_depth', 50, 'int', 'keep-last depth of the wrench subscriptions (best effort): holds the samples '
          'that arrive while a tick and its look-ahead run (25 ms at 2 kHz)'),
    Param('output_qos_depth', 10, 'int', 'keep-last depth of the outputs (reliable)'),
    Param('diagnostics_period', 1.0, 'float', 's, period of /diagnostics'),
    Param('horizon_period', _HORIZON_DEFAULTS.period, 'float',
          's, look-ahead every this long on the tick grid (paths, /walker/lookahead, markers), 0 (off) or '
          '[1/rate_hz, 60]; (2·horizon_s + horizon_trend_s)/horizon_step model steps every period, at most '
          f'{STEP_BUDGET:g} a second'),
    Param('horizon_s', _HORIZON_DEFAULTS.horizon, 'float', 's, how far ahead the look-ahead predicts, (0, 10]'),
    Param('horizon_dt', _HORIZON_DEFAULTS.path_dt, 'float',
          f's, one predicted pose every this long, (0, horizon_s], horizon_s a multiple of it, at most '
          f'{MAX_PATH_POSES} poses a path'),
    Param('horizon_step', _HORIZON_DEFAULTS.step, 'float',
          's, model step of the look-ahead, [1e-4, horizon_dt], horizon_dt a multiple of it'),
    Param('horizon_trend_s', _HORIZON_DEFAULTS.trend, 'float',
          's, the look-ahead also runs the wrenches on at their recent rate of change this long, for the '
          'slide and lift warnings, [0, horizon_s] (0: off)'),
    Param('horizon_trend_window', _HORIZON_DEFAULTS.trend_window, 'float',
          's, that rate is the slope of the wrenches of the predictions within this long, (0, 2]'),
    Param(AUTOSTART[0], AUTOSTART[1], 'bool', AUTOSTART[2]),
)


def model_parameters() -> tuple[Param, ...]:
    """The model's parameters, under ``model.``; physical ones are required (no default)."""
    defaults = WalkerParams.__dataclass_fields__
    required = set(WalkerParams.required_names())
    described = _field_descriptions(WalkerParams)
    return tuple(Param(MODEL_PREFIX + name, None if name in required else defaults[name].default,
                       'float', described.get(name, f'model parameter {name} (see WalkerParams)'), live=True)
                 for name in WalkerParams.names())


def _field_descriptions(cls: type) -> dict[str, str]:
    """Field name -> the docstring under it in the class body (units first), as Sphinx reads them."""
    try:
        body = ast.parse(inspect.getsource(cls)).body[0].body
    except (OSError, TypeError, IndexError, AttributeError):  # no source (frozen install): no texts
        return {}
    return {field.target.id: text.value.value.strip().removesuffix('.') for field, text in zip(body, body[1:])
            if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
            and isinstance(text, ast.Expr) and isinstance(text.value, ast.Constant)
            and isinstance(text.value.value, str)}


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
            f'no model.* parameters given and no installed {DEFAULT_PARAMS_FILE}: pass '
            f'--ros-args --params-file <prefix>/share/walker_dynamics/config/{DEFAULT_PARAMS_FILE}')
    return path, values


def values_from_files(paths: Sequence[str | Path]) -> dict[str, Any]:
    """name -> value of every parameter as model_node declares them when started with these
    parameters files (later ones override earlier ones), read without rclpy; raises ParamsFileError,
    UnknownParameterError for a name model_node does not declare."""
    given: dict[str, Any] = {}
    for path in paths:
        given.update(read_params_file(path, NODE_NAME))
    for name in given:
        if name not in _PARAMETERS and name != 'use_sim_time' and not name.startswith(PARAMETER_PREFIXES_OF_ROS):
            raise UnknownParameterError(name, NODE_NAME)
    _, shipped = shipped_defaults(given)
    return {name: plain_value(given.get(name, shipped.get(name, param.default))) for name, param in _PARAMETERS.items()}


def shipped_parameters() -> tuple[Path | None, dict[str, Any]]:
    """The installed (else the source tree's) config/walker.yaml and its model_node parameters;
    (None, {}) when there is none."""
    path = resolve_config_path(DEFAULT_PARAMS_FILE)
    if not path.is_file():
        return None, {}
    return path, read_params_file(path, NODE_NAME)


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


def declare_parameters(node: Node) -> dict[str, Any]:
    """Declare every parameter (one place; read-only unless live); returns name -> value."""
    path, shipped = shipped_defaults(node._parameter_overrides)  # noqa: SLF001 (rclpy keeps the given values only here)
    if path is not None:
        node.get_logger().info(f'no model.* parameters given: defaults from {path}')
    for param in NODE_PARAMETERS + model_parameters():
        node.declare_parameter(param.name, shipped.get(param.name, param.default),
                               descriptor(param.description, param.live, dynamic_typing=True))
    reject_undeclared(node)
    return {param.name: plain_value(node.get_parameter(param.name).value)
            for param in NODE_PARAMETERS + model_parameters()}


def settings_from(raw: Mapping[str, Any]) -> NodeSettings:
    """Validate parameter values (name -> value); raises a ValueError naming the parameter."""
    values = {param.name: _convert(param, raw[param.name]) for param in NODE_PARAMETERS + model_parameters()}
    model = {name[len(MODEL_PREFIX):]: value for name, value in values.items() if name.startswith(MODEL_PREFIX)}
    try:
        params = WalkerParams.from_mapping(model)
    except InvalidParameterError as error:
        raise InvalidNodeParameterError(MODEL_PREFIX + error.name, str(error).partition(': ')[2]) from None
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
        pose_covariance_diagonal=_variances('pose_covariance_diagonal', values),
        twist_covariance_diagonal=_variances('twist_covariance_diagonal', values))
    for name in ('input_qos_depth', 'output_qos_depth'):
        if values[name] < 1:
            raise InvalidNodeParameterError(name, f'must be >= 1, got {values[name]!r}')
    if not values['diagnostics_period'] > 0.0:
        raise InvalidNodeParameterError('diagnostics_period', f'must be > 0 s, got {values["diagnostics_period"]!r}')
    if 0.0 < values['horizon_period'] < runner.period * (1.0 - 1e-9):
        raise InvalidNodeParameterError('horizon_period', f'must be 0 (off) or at least one tick period '
                                        f'(1/rate_hz = {runner.period:g} s), got {values["horizon_period"]!r}')
    horizon = HorizonConfig(period=values['horizon_period'], horizon=values['horizon_s'],
                            path_dt=values['horizon_dt'], step=values['horizon_step'],
                            trend=values['horizon_trend_s'], trend_window=values['horizon_trend_window'])
    return NodeSettings(params, runner, output, values['input_qos_depth'], values['output_qos_depth'],
                        values['diagnostics_period'], horizon)


class ModelNode(ManagedNode):
    """The walker model on the graph: wrenches in, odometry and friends out at rate_hz while active."""

    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._values = declare_parameters(self)
        except ValueError:  # UnknownParameterError, InvalidNodeParameterError (no walker.yaml)
            self.destroy_node()
            raise
        self._settings: NodeSettings | None = None
        self._active_entities: list[Subscription | Timer] = []
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.autostart()

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Check the parameters, build the model and runner, publishers, ~/reset."""
        try:
            settings = settings_from(self._values)
        except ParameterError as error:  # InvalidNodeParameterError, InvalidRunnerParameterError, ...
            return self.configure_failed(error)
        except Exception as error:  # noqa: BLE001 - rclpy would swallow it: the transition fails, with the reason
            return self.configure_failed(ValueError(f'{type(error).__name__}: {error}'))
        self._settings = settings
        self._predictor = BackgroundPredictor(settings.horizon) if settings.horizon.enabled else None
        with announced(NODE_NAME, self.get_logger().info):  # compile (or load) every kernel now, not on a tick
            self._runner = ModelRunner(WalkerModel(settings.params), settings.runner)
            if self._predictor is not None:   # and what its messages call (markers, paths) from Python
                packed = self._runner.state.packed     # read-only, as _predict passes it
                LookaheadEncoder(settings.output.odom_frame_id).encode(
                    self._predictor.warm_up(self._runner.model.constants, packed), packed, (0.0,) * 12,
                    settings.params, 0.0)
        self._encoder = TickEncoder(settings.output)
        self._diagnostics = DiagnosticsWindow(self.get_name())
        self._stale = (False, False)
        self._failed_steps, self._failing = 0, False   # the runner's failed_steps at the last tick; logged
        output_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=settings.output_qos_depth,
                                reliability=ReliabilityPolicy.RELIABLE)
        self._publishers_of_tick = [  # in the order of TickMessages
            self.create_lifecycle_publisher(msg_type, topic, output_qos) for msg_type, topic in (
                (Odometry, ODOMETRY_TOPIC), (JointState, CASTER_JOINT_TOPIC), (Vector3Stamped, NORMAL_FORCES_TOPIC),
                (Vector3Stamped, CONSTRAINT_FORCES_TOPIC), (UInt8, SLIP_MODE_TOPIC))]
        self._diagnostics_pub = self.create_lifecycle_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, output_qos)
        self._predicted_from = None   # (packed state, wrenches, params, stamp) of the prediction under way
        self._lookahead_encoder = LookaheadEncoder(settings.output.odom_frame_id)
        self._publishers_of_horizon = [  # paths, summary, markers: see _predict
            self.create_lifecycle_publisher(msg_type, topic, output_qos) for msg_type, topic in (
                (PathMsg, PREDICTED_PATH_TOPIC), (PathMsg, STOP_PATH_TOPIC), (Float64MultiArray, LOOKAHEAD_TOPIC),
                (MarkerArray, MARKERS_TOPIC))] if self._predictor is not None else []
        self._forget_prediction()
        self._reset_service = self.create_service(Trigger, '~/reset', self._on_reset)
        return super().on_configure(state)

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        """Start at the initial pose: subscriptions, tick and diagnostics timers, publishing."""
        settings = self._settings
        self._runner.reset()
        self._forget_prediction()
        input_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=settings.input_qos_depth,
                               reliability=qos_profile_sensor_data.reliability,
                               durability=qos_profile_sensor_data.durability)
        self._active_entities = [
            *(self.create_subscription(WrenchStamped, WRENCH_TOPICS[handle], self._wrench_callback(handle),
                                       input_qos, raw=True) for handle in HANDLES),
            self.create_timer(settings.runner.period, self._on_tick),
            self.create_timer(settings.diagnostics_period, self._on_diagnostics)]
        self._held_back = False
        if self._predictor is not None:   # the ticks held back for a look-ahead go on when it is done (wall time)
            self._active_entities.append(self.create_timer(settings.runner.period, self._on_held_back,
                                                           clock=Clock(clock_type=ClockType.STEADY_TIME)))
        self.get_logger().info(
            f'running at {settings.runner.rate_hz:g} Hz × {settings.runner.substeps} substeps '
            f'(dt {1e3 * settings.runner.dt:.3g} ms), input_timeout {settings.runner.input_timeout:g} s, '
            f'input_delay {settings.runner.input_delay:g} s')
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        """Stop ticking and listening; the publishers go quiet."""
        self._destroy_active_entities()
        self._forget_prediction()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        """Forget the model, destroy the publishers and ~/reset: back to unconfigured."""
        self._destroy_configured_entities()
        return super().on_cleanup(state)

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        """From any state: release what the node holds."""
        self._destroy_active_entities()
        self._destroy_configured_entities()
        return super().on_shutdown(state)

    def _destroy_active_entities(self) -> None:
        for entity in self._active_entities:
            if isinstance(entity, Timer):
                self.destroy_timer(entity)
            else:
                self.destroy_subscription(entity)
        self._active_entities = []

    def _destroy_configured_entities(self) -> None:
        if self._settings is None:
            return
        if self._predictor is not None:
            self._predictor.close()
        for publisher in (*self._publishers_of_tick, *self._publishers_of_horizon, self._diagnostics_pub):
            self.destroy_lifecycle_publisher(publisher)
        self.destroy_service(self._reset_service)
        self._settings = None

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Refuse a change (set or delete, live or unconfigured) that the settings as a whole refuse,
        with the reason; whatever goes wrong in checking refuses it rather than kill the node."""
        try:
            reason = self._refusal(parameters)
        except Exception as error:  # noqa: BLE001 - an exception here would end the executor's spin
            reason = f'cannot check the change: {type(error).__name__}: {error}'
        return SetParametersResult(successful=reason is None, reason=reason or '')

    def _refusal(self, parameters: list[Parameter]) -> str | None:
        """Why the change is refused (None: accepted). A declared parameter cannot be deleted; live, every
        rule holds and the model can step with new model.* values; unconfigured, a rule that fails on a
        parameter not in the change was broken before (configure reports it), so only the changed ones
        are checked then, so that bad values can be mended one at a time."""
        deleted = [p.name for p in parameters if p.type_ == Parameter.Type.NOT_SET and self.has_parameter(p.name)]
        if deleted:
            return f'{deleted[0]!r} is declared by {NODE_NAME}: it cannot be deleted, only set to a valid value'
        changed = {p.name: plain_value(p.value) for p in parameters if p.name in self._values}
        try:
            settings = settings_from({**self._values, **changed})
        except ParameterError as error:
            if self._settings is not None or error.name in changed:
                return str(error)
            try:
                for name, value in changed.items():
                    _convert(_PARAMETERS[name], value)
            except ParameterError as error:
                return str(error)
            return None
        if self._settings is not None and settings.params != self._settings.params:
            failure = trial_steps(WalkerModel(settings.params), self._runner)
            if failure:
                names = ', '.join(repr(name) for name in changed if name.startswith(MODEL_PREFIX))
                return f'invalid parameter {names}: {failure}'
        return None

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Use accepted changes from the next tick on; logged and counted."""
        self._values, changes = self.apply_changes(self._values, parameters)
        if self._settings is None or not changes:
            return
        settings = settings_from(self._values)
        self._runner.update(model=WalkerModel(settings.params) if settings.params != self._settings.params else None,
                            config=settings.runner if settings.runner != self._settings.runner else None)
        if settings.output != self._settings.output:
            self._encoder = TickEncoder(settings.output)
            self._lookahead_encoder = LookaheadEncoder(settings.output.odom_frame_id)
        self._settings = settings

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _wrench_callback(self, handle: str) -> Callable[[bytes], None]:
        def on_wrench(data: bytes) -> None:  # serialized: ~1 µs to decode instead of rclpy's message
            sample = wrench_sample(data)
            self._runner.on_wrench(handle, sample.stamp, sample.wrench)
        return on_wrench

    def _on_tick(self) -> None:
        """Publish every period due, each its own tick with its own stamp. With input_delay > 0 and the
        look-ahead on, the tick after a prediction carries it: a prediction not done yet holds the
        periods back until a later timer call (the wrench callbacks meanwhile go on filling the
        runner's buffers; no callback waits)."""
        now = self._now()
        wait = self._predictor is not None and self._settings.runner.input_delay > 0.0
        self._held_back = True
        while not (wait and self._predicted_from is not None and not self._predictor.ready()):
            results = self._runner.tick(now, limit=1 if wait else None)
            if results[0].time_reset:
                self.get_logger().warning('clock jumped back (bag looping?): model reset to the initial pose')
                self._forget_prediction()
            for result in results:
                self._publish_tick(result)
            if not wait or results[-1].steps == 0:
                self._held_back = False
                return

    def _on_held_back(self) -> None:
        """Periods held back for a look-ahead that is done now: publish them (a replay's /clock may
        have stopped, so the tick timer would not come again)."""
        if self._held_back and self._predictor.ready():
            self._on_tick()

    def _publish_tick(self, result: TickResult) -> None:
        self._log_stale_changes(result.stale)
        self._log_failed_steps(result)
        self._diagnostics.add(result)
        if result.steps == 0:
            return
        try:
            outputs = tick_outputs(result)
        except NonFiniteOutputError as error:
            self._diagnostics.add_unpublishable()
            self.get_logger().error(f'not published: {error}', throttle_duration_sec=1.0)
            return
        if self._predicted_from is not None and self._predictor.ready():
            self._publish_prediction()
        outputs = outputs._replace(slip_mode=outputs.slip_mode | self._warning_bits)  # the last prediction's bits
        for publisher, data in zip(self._publishers_of_tick, self._encoder.encode(outputs)):
            publisher.publish(data)   # CDR bytes: a third of the cost of rclpy messages
        if self._predictor is not None and result.stamp >= self._next_prediction and self._predicted_from is None:
            self._predict(result)

    def _forget_prediction(self) -> None:
        """No prediction yet: no warning bits, the next tick predicts (one under way is dropped)."""
        self._warning_bits = 0
        self._next_prediction = -math.inf
        self._predicted_from = None
        if self._predictor is not None:
            self._predictor.forget()

    def _predict(self, result: TickResult) -> None:
        """Start the look-ahead from this tick's state with the wrenches it integrated (as offline's
        ``--horizon``); it runs on the predictor's thread while the node waits for the next ticks. With
        ``input_delay`` > 0 the next tick publishes it and takes its warning bits, held back until it is
        done (``_on_tick``): which tick carries which prediction is fixed by the stamps, as offline.
        With ``input_delay`` 0 (no added latency) no tick is held back: the first one after it is done
        publishes it (a prediction due while one is under way waits for the tick after it is published)."""
        self._next_prediction = next_prediction(result.stamp, self._settings.horizon.period)
        left, right = result.used
        packed = result.state.packed.copy()
        packed.flags.writeable = False    # one type for every kernel called on it (compiled at configure)
        self._predictor.submit(self._runner.model.constants, packed, left, right, result.stamp)
        self._predicted_from = (packed, (*left, *right), self._settings.params, result.stamp)

    def _publish_prediction(self) -> None:
        """Publish the prediction under way once done (paths, summary, markers, all stamped with the
        stamp of the tick it started from; poses at future times) and take its warning bits."""
        packed, wrenches, params, stamp = self._predicted_from
        self._predicted_from = None
        prediction = self._predictor.collect()
        try:
            messages = self._lookahead_encoder.encode(prediction, packed, wrenches, params, stamp)
        except NonFiniteOutputError as error:
            self._warning_bits = 0
            self.get_logger().error(f'look-ahead not published: {error}', throttle_duration_sec=1.0)
            return
        self._warning_bits = prediction.warning_bits
        for publisher, data in zip(self._publishers_of_horizon, messages):
            publisher.publish(data)

    def _log_stale_changes(self, stale: tuple[bool, bool]) -> None:
        for handle, was, now in zip(HANDLES, self._stale, stale):
            if now and not was:
                self.get_logger().error(f'{handle} handle stale: no valid wrench for more than input_timeout, '
                                        'taken as zero (user let go)')
            elif was and not now:
                self.get_logger().info(f'{handle} handle wrench back')
        self._stale = stale

    def _log_failed_steps(self, result: TickResult) -> None:
        """ERROR once when model steps start failing (the model diverges: the state stands still), INFO
        when a tick steps without a failure again; /diagnostics counts them (failed_steps, ERROR)."""
        failed = result.counters.failed_steps
        if failed > self._failed_steps and not self._failing:
            self.get_logger().error(f'model steps fail ({failed} so far): the state is not advancing; '
                                    'check the model.* parameters and the wrenches')
            self._failing = True
        elif failed == self._failed_steps and result.steps > 0 and self._failing:
            self.get_logger().info('model steps succeed again')
            self._failing = False
        self._failed_steps = failed

    def _on_diagnostics(self) -> None:
        array = self._diagnostics.build(self._now(), {'parameter_changes': str(self.parameter_changes),
                                                      'last_parameter_change': self.last_parameter_change})
        if array is not None:
            self._diagnostics_pub.publish(array)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._runner.reset()
        self._forget_prediction()
        response.success = True
        response.message = 'reset to the initial pose, caster trailing, at rest'
        self.get_logger().info(response.message)
        return response


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics model_node [--ros-args ...]``; ``argv`` without the
    program name. Exit codes: 0 (Ctrl-C or SIGTERM), 2 (invalid or unknown parameter)."""
    path, shipped = shipped_parameters()
    table = {p.name: (shipped.get(p.name) if p.default is None else p.default, p.description)
             for p in NODE_PARAMETERS + model_parameters()}
    ros_args = parse_cli(
        NODE_NAME, __doc__.splitlines()[0], argv, table,
        epilog=f'Without model.* parameters, {path or "config/" + DEFAULT_PARAMS_FILE} gives the defaults '
               '(the model.* ones above come from it).\n'
               f'Example: {NODE_NAME} --ros-args --params-file config/walker.yaml -p use_sim_time:=true\n'
               'Topics: ' + ', '.join([*WRENCH_TOPICS.values(), ODOMETRY_TOPIC, CASTER_JOINT_TOPIC,
                                      NORMAL_FORCES_TOPIC, CONSTRAINT_FORCES_TOPIC, SLIP_MODE_TOPIC,
                                      PREDICTED_PATH_TOPIC, STOP_PATH_TOPIC, LOOKAHEAD_TOPIC, MARKERS_TOPIC,
                                      DIAGNOSTICS_TOPIC]) + '\nSee docs/model_node.md.')
    return run_node(ModelNode, NODE_NAME, ros_args)


TRIAL_SPEED = 1.0
"""m/s, walking pace: a live model.* change must also step a walker rolling this fast (``trial_steps``)."""


def trial_steps(model: WalkerModel, runner: ModelRunner) -> str | None:
    """Why ``model`` (new parameters) cannot run (None: it can): one tick of steps from the runner's
    state with the wrenches it integrates, and hands off from rest and rolling at TRIAL_SPEED at the
    initial pose (a value that only fails once the walker moves is refused at rest too)."""
    config = runner.config
    starts = (('from the current state', runner.state, runner.used),
              ('from rest', model.initial_state(*config.initial_pose), (_ZERO, _ZERO)),
              (f'rolling at {TRIAL_SPEED:g} m/s', model.initial_state(*config.initial_pose, speed=TRIAL_SPEED),
               (_ZERO, _ZERO)))
    for where, state, (left, right) in starts:
        try:
            for _ in range(config.substeps):
                state = model.step(state, left, right, config.dt)
        except (NonFiniteStateError, NonFiniteInputError) as error:
            return f'the model cannot step {where} with it ({error})'
    return None


def _convert(param: Param, value: Any) -> Any:
    """Check a parameter value's type (ints are fine for floats); None (not set) is refused."""
    if value is None:
        hint = ' (no default: give it in the parameters file)' if param.default is None else ''
        raise InvalidNodeParameterError(param.name, f'is not set{hint}')
    if param.kind == 'float':
        check_number(InvalidNodeParameterError, param.name, value)
        return float(value)
    if param.kind == 'int':
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidNodeParameterError(param.name, f'must be an integer, got {value!r}')
        return value
    if param.kind == 'bool':
        if not isinstance(value, bool):
            raise InvalidNodeParameterError(param.name, f'must be true or false, got {value!r}')
        return value
    if param.kind == 'str':
        if not isinstance(value, str) or not value:
            raise InvalidNodeParameterError(param.name, f'must be a non-empty string, got {value!r}')
        return value
    length = int(param.kind.removeprefix('floats'))
    numbers = list(value) if not isinstance(value, (str, bytes)) else []
    if len(numbers) != length or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                         and math.isfinite(v) for v in numbers):
        raise InvalidNodeParameterError(param.name, f'needs {length} finite numbers, got {value!r}')
    return [float(v) for v in numbers]


def _variances(name: str, values: dict[str, Any]) -> tuple[float, ...]:
    if any(v < 0.0 for v in values[name]):
        raise InvalidNodeParameterError(name, f'variances must be >= 0, got {values[name]!r}')
    return tuple(values[name])


_PARAMETERS = {param.name: param for param in NODE_PARAMETERS + model_parameters()}
"""Every declared parameter by name."""

if __name__ == '__main__':
    sys.exit(main())
