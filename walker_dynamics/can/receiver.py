"""A receive loop that survives every exception: recv -> decode -> stamped sample queue.

python-can's Notifier thread dies on the first exception from ``recv`` (python-can #1667), so
this module runs its own thread. A bus that raises is shut down and reopened with exponential
backoff (``backoff_min`` .. ``backoff_max`` s); every failure is counted. ``on_tick(bus)`` runs
after every ``recv`` (the commander's watchdog; an exception there counts as a bus failure too).
Frames with a non-finite receive time never get here as samples (the decoder drops and counts
them), so every stamp is finite. Samples are stamped at
receive with the node clock (via ClockMapper) and handed over through a bounded deque (appends and
pops are thread-safe); when the consumer falls behind, the oldest samples are dropped and counted.
Every exception survived is logged with its traceback (``logging``, logger ``walker_dynamics.can.receiver``)
and kept as ``last_error`` (one line, for /diagnostics); a decoder error repeated on every frame is logged
once with its traceback, then at DEBUG level until another one comes.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

import can

from .clock import ClockMapper
from .decoder import BusDecoder, Sample

OpenBus = Callable[[], can.BusABC]
LOG = logging.getLogger(__name__)


def recorded_pace(messages: Iterable[can.Message], skip: float = 3600.0) -> Iterator[can.Message]:
    """Yield ``messages`` with their recorded gaps (as ``can.MessageSync``, which sleeps forever on an Inf
    timestamp): messages with a non-finite time pass at once; a gap backwards or longer than ``skip`` s
    restarts the pacing."""
    anchor = last = None
    for msg in messages:
        t = msg.timestamp
        if math.isfinite(t):
            if last is None or not 0.0 <= t - last <= skip:
                anchor = time.monotonic() - t
            delay = t + anchor - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            last = t
        yield msg


class LogReplayBus(can.BusABC):
    """A python-can log file (.asc/.blf/.log/...) as a read-only bus, at recorded speed or at once."""

    def __init__(self, path: str, realtime: bool = True, **kwargs) -> None:
        self.channel_info = f'log file {path}'
        reader = can.LogReader(path)
        self._messages: Iterator[can.Message] = iter(recorded_pace(reader) if realtime else reader)
        self.finished = False
        super().__init__(channel=path, **kwargs)

    def _recv_internal(self, timeout):
        if self.finished:
            if timeout:
                time.sleep(min(timeout, 0.05))
            return None, False
        msg = next(self._messages, None)
        if msg is None:
            self.finished = True
        return msg, False

    def send(self, msg, timeout=None):
        raise can.CanOperationError('a log-file replay cannot send')


@dataclass
class ReceiverCounters:
    """Bus-level events of the receive loop."""

    recv_errors: int = 0      # exceptions from recv (the bus is then reopened)
    open_failures: int = 0    # failed attempts to (re)open the bus
    reopens: int = 0          # successful opens after the first
    queue_overflow: int = 0   # samples dropped because the consumer fell behind
    decode_errors: int = 0    # exceptions inside the decoder (a bug; survived and counted)


class Receiver:
    """Owns the bus and the receive thread; ``samples`` holds (Sample, node-clock stamp in s)."""

    def __init__(self, open_bus: OpenBus, decoder: BusDecoder, node_now: Callable[[], float],
                 on_open: Callable[[can.BusABC], None] | None = None,
                 on_tick: Callable[[can.BusABC], None] | None = None,
                 backoff_min: float = 0.1, backoff_max: float = 2.0, queue_size: int = 10000,
                 recv_timeout: float = 0.05) -> None:
        self.decoder = decoder
        self.counters = ReceiverCounters()
        self.samples: collections.deque[tuple[Sample, float]] = collections.deque(maxlen=queue_size)
        self.clock = ClockMapper()
        self.state = 'stopped'
        self.last_error = ''
        self.bus: can.BusABC | None = None
        self._open_bus = open_bus
        self._on_open = on_open
        self._on_tick = on_tick
        self._node_now = node_now
        self._backoff_min, self._backoff_max = backoff_min, backoff_max
        self._recv_timeout = recv_timeout
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._opened_once = False

    def start(self) -> None:
        self._stop.clear()
        self.state = 'opening'
        self._thread = threading.Thread(target=self._run, name='can-receiver', daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and shut the bus down."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close()
        self.state = 'stopped'

    def thread_cpu_time(self) -> float:
        """CPU seconds used by the receive thread so far (Linux per-thread clock)."""
        thread = self._thread
        if thread is None or thread.ident is None or not thread.is_alive():
            return 0.0
        try:
            return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
        except (OSError, AttributeError):
            return 0.0

    def _close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - a dying bus may raise anything; it is gone anyway
                pass

    def _run(self) -> None:
        backoff = self._backoff_min
        while not self._stop.is_set():
            if self.bus is None:
                if self._try_open():
                    backoff = self._backoff_min
                else:
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2.0, self._backoff_max)
                continue
            try:
                msg = self.bus.recv(timeout=self._recv_timeout)
                if msg is not None:
                    self.handle(msg)            # first: the watchdog then sees this frame counted
                if self._on_tick is not None:
                    self._on_tick(self.bus)
            except Exception as exc:  # noqa: BLE001 - survive everything, python-can #1667
                self.counters.recv_errors += 1
                self._fail(exc)
                self._stop.wait(backoff)
                continue
            if msg is None and getattr(self.bus, 'finished', False):
                self.state = 'finished'
                return

    def _try_open(self) -> bool:
        try:
            self.bus = bus = self._open_bus()
            if self._on_open is not None:
                self._on_open(bus)
        except Exception as exc:  # noqa: BLE001 - a failed open (or start command) closes the bus
            self.counters.open_failures += 1
            self._fail(exc)
            return False
        if self._opened_once:
            self.counters.reopens += 1
        self._opened_once = True
        self.state = 'open'
        return True

    def _fail(self, exc: BaseException) -> None:
        self.last_error = f'{type(exc).__name__}: {exc}'
        LOG.warning('CAN bus failed (%s), reopening it', self.last_error, exc_info=exc)
        self.state = 'reopening'
        self._close()

    def handle(self, msg: can.Message) -> None:
        """Decode one received message; queue its sample, if it closes one, with the node-clock stamp (s)."""
        try:
            sample = self.decoder.feed_message(msg)
        except Exception as exc:  # noqa: BLE001
            self.counters.decode_errors += 1
            error, self.last_error = self.last_error, f'decoder: {type(exc).__name__}: {exc}'
            LOG.log(logging.DEBUG if error == self.last_error else logging.ERROR,
                    'decoding a frame failed (%s), frame skipped', self.last_error, exc_info=exc)
            return
        if sample is None:
            return
        stamp = self.clock.to_node_time(msg.timestamp, self._node_now())
        samples = self.samples
        if len(samples) == samples.maxlen:
            self.counters.queue_overflow += 1
        samples.append((sample, stamp))
