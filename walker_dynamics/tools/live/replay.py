"""replay: publish a bag's messages with their recorded timing (or R times faster) and /clock.

Each message is published as recorded (serialized bytes, the recorded publisher's QoS: best effort
for sensor-data topics such as the wrenches), then ``/clock`` (rosgraph_msgs/Clock) is set to its
bag time, so that ``model_node --ros-args -p use_sim_time:=true`` runs on bag time and sees every
message before the clock tick it belongs to (see docs/bags.md). Before the first message ``/clock``
holds the bag's start time for ``--delay`` seconds so subscribers connect and sim-time timers start;
after the last one it holds the last message's time for ``END_HOLD_S``. A replay held up (a busy
machine) by more than ``HELD_UP_S`` goes on at the bag's pace from where it stopped, the bag's time
paused meanwhile: it never catches up in a burst, which a best-effort subscriber's queue may not
hold (lost wrenches change the ticks). The pauses are logged at the end of each pass.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Optional

from walker_dynamics.bags import BagOpenError, BagReader, message_class
from walker_dynamics.processes import command, interrupt_on_stop_signals
from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_INVALID
from walker_dynamics.progress import ProgressLine

CLOCK_TOPIC = '/clock'
NODE_NAME = 'walker_replay'
WAIT_FOR_SUBSCRIBERS_TIMEOUT = 15.0
END_HOLD_S = 0.5
"""s that /clock repeats the last message's time before replay ends (or loops): /clock is best effort, and a
busy machine may lose its last samples, which would leave a sim-time node's clock short of the bag's end,
its last periods never due."""

HELD_UP_S = 0.02
"""s behind the bag's pace that a replay catches up (messages sent at once); held up longer, the rest of
the bag is played later by that much."""


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``replay`` (parsed before rclpy.init; ``--ros-args`` pass through)."""
    parser = argparse.ArgumentParser(
        prog='replay', description=__doc__.splitlines()[0],
        epilog='Example: model_node --ros-args --params-file config/walker.yaml -p use_sim_time:=true\n'
               '         replay test/data/sample_bag --rate 1.0',
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('bag', help='rosbag2 directory (sqlite3 or mcap) or a bare .db3/.mcap file')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1.0)')
    parser.add_argument('--loop', action='store_true', help='start again at the end (until Ctrl-C)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='publish only these topics (default: all)')
    parser.add_argument('--delay', type=float, default=1.0,
                        help='s to hold /clock at the start time before playing (default 1.0)')
    parser.add_argument('--wait-for-subscribers', action='store_true',
                        help='before playing, wait until every topic has a subscriber')
    parser.add_argument('--no-clock', action='store_true', help='do not publish /clock')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    return parser


class TopicsError(ValueError):
    """``--topics`` names no topic of the bag (exit 2: nothing would be played)."""


class Player:
    """Publishes the messages of one bag through an rclpy node at the recorded pace."""

    def __init__(self, node, bag: str, *, rate: float, topics: Optional[list[str]],
                 clock: bool, progress: bool) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        self.node = node
        self.bag = bag
        self.rate = rate
        self.reader = BagReader(bag)
        wanted = set(topics) if topics else set(self.reader.topics) - {CLOCK_TOPIC}
        missing = wanted - set(self.reader.topics)
        if topics and missing == wanted:
            self.reader.close()
            raise TopicsError(f'--topics {" ".join(topics)}: none is in {bag} (its topics: '
                              f'{", ".join(sorted(self.reader.topics)) or "none"})')
        if missing:
            node.get_logger().warning(f'not in {bag}: {", ".join(sorted(missing))}')
        self.classes: dict[str, type] = {}
        self.publishers = {}
        for name in sorted(wanted & set(self.reader.topics)):
            info = self.reader.topics[name]
            try:
                self.classes[name] = message_class(info.msgtype)
            except LookupError as error:
                node.get_logger().warning(f'{name} skipped: {error}')
                continue
            self.publishers[name] = node.create_publisher(self.classes[name], name, info.qos)
        self._clock_msg = Clock()
        self._clock_pub = (node.create_publisher(
            Clock, CLOCK_TOPIC, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
            if clock else None)
        self.duration = self.reader.duration_ns / 1e9
        self.progress = ProgressLine('replay', self.duration, enabled=progress)
        self.published = 0
        self.pauses: list[float] = []
        """s the last pass was held up by, each time more than HELD_UP_S (the bag's time paused)."""

    def publish_clock(self, time_ns: int) -> None:
        """Set /clock to ``time_ns`` (bag time, ns)."""
        if self._clock_pub is not None:
            self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(time_ns, 1_000_000_000)
            self._clock_pub.publish(self._clock_msg)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until every publisher has a subscriber (True) or ``timeout`` s passed (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self.publishers.values()):
                return True
            time.sleep(0.05)
        return False

    def hold(self, seconds: float, time_ns: Optional[int] = None) -> None:
        """Publish /clock = ``time_ns`` (default: the bag's start time) every 50 ms for ``seconds`` s
        (subscribers connect meanwhile, or get the clock's last value surely)."""
        end = time.monotonic() + seconds
        while True:
            self.publish_clock(self.reader.start_ns if time_ns is None else time_ns)
            if time.monotonic() >= end:
                return
            time.sleep(0.05)

    def play_once(self) -> None:
        """One pass through the bag at ``rate``; each message, then /clock at its time; then /clock holds
        the last message's time for END_HOLD_S."""
        start_ns = self.reader.start_ns
        wall_start = None     # set when the first message is read (reading may take a moment)
        last_clock = None
        self.pauses = []
        for message in self.reader.messages(self.classes):
            if wall_start is None:
                wall_start = time.monotonic() - (message.time_ns - start_ns) * 1e-9 / self.rate
            due = wall_start + (message.time_ns - start_ns) * 1e-9 / self.rate
            delay = due - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            elif delay < -HELD_UP_S:
                wall_start -= delay
                self.pauses.append(-delay)
            self.publishers[message.topic].publish(message.data)
            self.published += 1
            if last_clock is None or message.time_ns > last_clock:
                self.publish_clock(message.time_ns)
                last_clock = message.time_ns
            self.progress.update((message.time_ns - start_ns) * 1e-9,
                                 f'x{self.rate:g}, {self.published} msgs')
        self.progress.finish(self.duration, f'x{self.rate:g}, {self.published} msgs')
        if self._clock_pub is not None and last_clock is not None:
            self.hold(END_HOLD_S, last_clock)

    def log_pauses(self) -> None:
        """One warning line if the last pass was held up (``pauses``)."""
        if self.pauses:
            self.node.get_logger().warning(
                f'held up {len(self.pauses)} time(s), {sum(self.pauses):.3f} s in all (longest '
                f'{max(self.pauses):.3f} s): the bag\'s time paused meanwhile, its messages kept their pace '
                '(a busy machine)')

    def close(self) -> None:
        """Close the bag."""
        self.reader.close()


@command
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run walker_dynamics replay BAG [--rate R] [--loop] [--topics ...]``.

    Exit codes: 0 played to the end, 1 bag unreadable, 2 bad option (or --topics naming no topic of the bag),
    130 Ctrl-C or SIGTERM."""
    argv = sys.argv if argv is None else argv
    from rclpy.utilities import remove_ros_args
    parser = build_parser()
    args = parser.parse_args(remove_ros_args(argv)[1:])
    if not (math.isfinite(args.rate) and args.rate > 0.0):
        parser.error('--rate must be a finite number > 0')
    if not (math.isfinite(args.delay) and args.delay >= 0.0):
        parser.error('--delay must be a finite number of seconds >= 0')

    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    # Ctrl-C and SIGTERM are Python's KeyboardInterrupt (also when started in the background, where SIGINT
    # comes in ignored): rclpy's handler would invalidate the context in the middle of a publish.
    interrupt_on_stop_signals()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = Node(NODE_NAME)
    player = None
    try:
        player = Player(node, args.bag, rate=args.rate, topics=args.topics, clock=not args.no_clock,
                        progress=not args.quiet)
        node.get_logger().info(
            f'{args.bag}: {player.duration:.2f} s, {len(player.publishers)} topics '
            f'({", ".join(player.publishers)}), rate x{args.rate:g}'
            + ('' if args.no_clock else ', publishing /clock'))
        if args.wait_for_subscribers and not player.wait_for_subscribers(WAIT_FOR_SUBSCRIBERS_TIMEOUT):
            node.get_logger().warning('not every topic has a subscriber; playing anyway')
        player.hold(args.delay)
        player.play_once()
        for line in player.reader.issue_summary():
            node.get_logger().warning(f'bag problem: {line}')
        player.log_pauses()
        while args.loop:
            player.hold(args.delay)
            player.play_once()
            player.log_pauses()
    except BagOpenError as error:
        node.get_logger().fatal(str(error))
        return EXIT_FAILED
    except TopicsError as error:
        node.get_logger().fatal(str(error))
        return EXIT_INVALID
    except KeyboardInterrupt:
        print(file=sys.stderr)
        node.get_logger().info('interrupted')
        return EXIT_INTERRUPTED
    finally:
        if player is not None:
            player.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
