"""model_node: the walker dynamics model live on the ROS 2 graph.

A managed (lifecycle) node: configure checks the parameters and builds the model, activate starts
the ticks at the initial pose. Subscribes to the two handle wrenches (sensor-data QoS), runs the
model at a fixed ``rate_hz`` on the node clock (sim time works), publishes odometry, caster joint,
normal and constraint forces and the slip mode (reliable, keep last), /diagnostics at about 1 Hz
and offers ``~/reset``. With ``observer.odom_topic`` it subscribes to measured nav_msgs/Odometry and
corrects its state to it (walker_dynamics.engine.observer); with ``observer.adapt`` the estimates become
its model.* parameter values (through the same checks as ``ros2 param set``) and ``~/save_estimate``
writes them as a parameters overlay. Live parameters (model.*, input limits, timeout, covariances, ...) are
applied from the next tick on; the others are read-only. Every ``horizon_period`` a look-ahead
(walker_dynamics.engine.lookahead, on a worker thread) adds the predicted and stop paths, its summary
and markers. All behaviour lives in walker_dynamics.engine, walker_dynamics.interface.messages and
walker_dynamics.interface.lookahead_messages (the outputs as CDR bytes); this module only wires ROS to them.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Callable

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

from walker_dynamics.compiling import announced
from walker_dynamics.engine import HANDLES, ModelRunner, TickResult
from walker_dynamics.engine.layout import WRENCHES_SIZE
from walker_dynamics.engine.lookahead import BackgroundPredictor, next_prediction
from walker_dynamics.engine.observer import adapted_constants
from walker_dynamics.interface.lookahead_messages import LookaheadEncoder
from walker_dynamics.interface.messages import (
    CASTER_JOINT_TOPIC, CONSTRAINT_FORCES_TOPIC, DIAGNOSTICS_TOPIC, LOOKAHEAD_TOPIC, MARKERS_TOPIC,
    NORMAL_FORCES_TOPIC, ODOMETRY_TOPIC, PREDICTED_PATH_TOPIC, SLIP_MODE_TOPIC, STOP_PATH_TOPIC, WRENCH_TOPICS,
    DiagnosticsWindow, NonFiniteOutputError, TickEncoder, odometry_measurement, tick_outputs, wrench_sample)
from walker_dynamics.interface.model_parameters import (
    DEFAULT_PARAMS_FILE, MODEL_PREFIX, NODE_NAME, PARAMETERS, NodeSettings, check_value, estimate_overlay,
    settings_from, shipped_defaults, shipped_parameters)
from walker_dynamics.model import NonFiniteInputError, NonFiniteStateError, WalkerModel
from walker_dynamics.model.contacts import PREDICTION_STALE_BIT
from walker_dynamics.nodes.node_main import ManagedNode, declare, parse_cli, plain_value, run_node
from walker_dynamics.parameters import ParameterError

_ZERO = (0.0,) * 6


def declare_parameters(node: Node) -> dict[str, Any]:
    """Declare every parameter (model_parameters.PARAMETERS; read-only unless live), the shipped
    walker.yaml giving the defaults when no model.* is given; returns name -> value."""
    path, shipped = shipped_defaults(node._parameter_overrides)  # noqa: SLF001 (rclpy keeps the given values only here)
    if path is not None:
        node.get_logger().info(f'no model.* parameters given: defaults from {path}')
    return declare(node, PARAMETERS.values(), shipped, dynamic_typing=True)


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
            self._runner = ModelRunner(WalkerModel(settings.params), settings.runner, settings.observer)
            if self._predictor is not None:   # and what its messages call (markers, paths) from Python
                packed = self._runner.state.packed     # read-only, as _predict passes it
                LookaheadEncoder(settings.output.odom_frame_id).encode(
                    self._predictor.warm_up(self._runner.model.constants, packed), packed, (0.0,) * WRENCHES_SIZE,
                    settings.params, 0.0)
        self._encoder = TickEncoder(settings.output)
        self._diagnostics = DiagnosticsWindow(self.get_name())
        self._stale = (False, False)
        self._failed_steps, self._failing = 0, False   # the runner's failed_steps at the last tick; logged
        output_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=settings.output_qos_depth,
                                reliability=ReliabilityPolicy.RELIABLE)
        self._publishers_of_tick = [  # in the order of TickEncoder.TOPICS
            self.create_lifecycle_publisher(msg_type, topic, output_qos) for msg_type, topic in (
                (Odometry, ODOMETRY_TOPIC), (JointState, CASTER_JOINT_TOPIC), (Vector3Stamped, NORMAL_FORCES_TOPIC),
                (Vector3Stamped, CONSTRAINT_FORCES_TOPIC), (UInt8, SLIP_MODE_TOPIC))]
        self._diagnostics_pub = self.create_lifecycle_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, output_qos)
        self._predicted_from = None   # (packed state, wrenches, params, stamp, periods skipped) of the one under way
        self._lookahead_encoder = LookaheadEncoder(settings.output.odom_frame_id)
        self._publishers_of_horizon = [  # paths, summary, markers: see _predict
            self.create_lifecycle_publisher(msg_type, topic, output_qos) for msg_type, topic in (
                (PathMsg, PREDICTED_PATH_TOPIC), (PathMsg, STOP_PATH_TOPIC), (Float64MultiArray, LOOKAHEAD_TOPIC),
                (MarkerArray, MARKERS_TOPIC))] if self._predictor is not None else []
        self._forget_prediction()
        self._reset_service = self.create_service(Trigger, '~/reset', self._on_reset)
        self._save_service = (self.create_service(Trigger, '~/save_estimate', self._on_save_estimate)
                              if settings.observer.adapt else None)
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
        if settings.odom_topic:
            self._active_entities.append(self.create_subscription(Odometry, settings.odom_topic, self._on_odometry,
                                                                  input_qos, raw=True))
        self._held_back = False
        if self._predictor is not None:   # the ticks held back for a look-ahead go on when it is done (wall time)
            self._active_entities.append(self.create_timer(settings.runner.period, self._on_held_back,
                                                           clock=Clock(clock_type=ClockType.STEADY_TIME)))
        self.get_logger().info(
            f'running at {settings.runner.rate_hz:g} Hz × {settings.runner.substeps} substeps '
            f'(dt {1e3 * settings.runner.dt:.3g} ms), input_timeout {settings.runner.input_timeout:g} s, '
            f'input_delay {settings.runner.input_delay:g} s'
            + (f', observer on {settings.odom_topic}' if settings.odom_topic else '')
            + (f' adapting {", ".join(settings.observer.adapt)}' if settings.observer.adapt else ''))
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
        if self._save_service is not None:
            self.destroy_service(self._save_service)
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
                    check_value(name, value)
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

    def _on_odometry(self, data: bytes) -> None:
        self._runner.on_odometry(*odometry_measurement(data))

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
        bits = self._warning_bits                 # the last prediction's, marked when it is stale
        stale_after = 2.0 * self._settings.horizon.period + 1e-9
        if self._bits_stamp is not None and result.stamp - self._bits_stamp > stale_after:
            bits |= PREDICTION_STALE_BIT
            self._diagnostics.add_stale_prediction_tick()
        outputs = outputs._replace(slip_mode=outputs.slip_mode | bits)
        for publisher, data in zip(self._publishers_of_tick, self._encoder.encode(outputs)):
            publisher.publish(data)   # CDR bytes: a third of the cost of rclpy messages
        if self._predictor is not None and result.stamp >= self._next_prediction and self._predicted_from is None:
            self._predict(result)

    def _forget_prediction(self) -> None:
        """No prediction yet: no warning bits, the next tick predicts (one under way is dropped)."""
        self._warning_bits = 0
        self._bits_stamp = None       # stamp of the prediction whose bits the ticks carry (None: no prediction)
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
        period = self._settings.horizon.period
        due, self._next_prediction = self._next_prediction, next_prediction(result.stamp, period)
        skipped = max(0, int((result.stamp - due) / period + 1e-9)) if math.isfinite(due) else 0
        left, right = result.used
        packed = result.state.packed.copy()
        packed.flags.writeable = False    # one type for every kernel called on it (compiled at configure)
        constants = (adapted_constants(self._runner.model.constants, result.estimates) if result.estimates
                     else self._runner.model.constants)     # the parameters as estimated at this tick
        self._predictor.submit(constants, packed, left, right, result.stamp)
        self._predicted_from = (packed, (*left, *right), self._settings.params, result.stamp, skipped)

    def _publish_prediction(self) -> None:
        """Publish the prediction under way once done (paths, summary, markers, all stamped with the
        stamp of the tick it started from; poses at future times) and take its warning bits."""
        packed, wrenches, params, stamp, skipped = self._predicted_from
        self._predicted_from = None
        prediction = self._predictor.collect()
        self._diagnostics.add_prediction(self._predictor.last_seconds, skipped)
        self._bits_stamp = stamp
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
        self._publish_estimates()
        array = self._diagnostics.build(self._now(), {'parameter_changes': str(self.parameter_changes),
                                                      'last_parameter_change': self.last_parameter_change})
        if array is not None:
            self._diagnostics_pub.publish(array)

    def _publish_estimates(self) -> None:
        """Once an estimate moved by more than a tenth of its sd, make every estimate the node's model.<name>
        value at once (``set_parameters_atomically``, the checks of a ``ros2 param set``): the runner's new
        model then has exactly the constants it already steps with (an estimate left out would go back to
        its older value)."""
        estimates = self._runner.estimates
        if any(abs(estimate - self._values[MODEL_PREFIX + name]) > 0.1 * sd
               for name, (estimate, sd) in estimates.items()):
            result = self.set_parameters_atomically(
                [Parameter(MODEL_PREFIX + name, value=estimate) for name, (estimate, _) in estimates.items()])
            if not result.successful:
                self.get_logger().warning(f'estimates not taken as parameters: {result.reason}',
                                          throttle_duration_sec=10.0)

    def _on_save_estimate(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Write the estimates now as a parameters overlay to observer.estimate_file (whole or not at all)."""
        estimates = {name: value for name, (value, _) in self._runner.estimates.items()}
        path = Path(self._settings.estimate_file).expanduser()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            staging = path.with_name(f'.{path.name}.partial')
            staging.write_text(estimate_overlay(estimates), encoding='utf-8')
            staging.replace(path)
        except OSError as error:
            response.success, response.message = False, f'cannot write {path}: {error}'
            self.get_logger().error(response.message)
            return response
        shown = ', '.join(f'{name} = {value!r}' for name, value in estimates.items())
        response.success, response.message = True, f'wrote {path.resolve()}: {shown}'
        self.get_logger().info(response.message)
        return response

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
    ros_args = parse_cli(
        NODE_NAME, __doc__.splitlines()[0], argv, PARAMETERS.values(), shipped,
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


if __name__ == '__main__':
    sys.exit(main())
