"""The CAN faults found, one test each: every test here failed before its fix.

Pure tests of the CAN layer (no ROS); the node-level ones (NaN stamps in a log, a power-cycled
sensor, malformed profiles at start-up) are in test_can_nodes.py.
"""
from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import can
import pytest
import yaml

from walker_dynamics.can import (BusDecoder, EmulatedDevice, InvalidProfileKeyError, Profile, Receiver,
                                 SensorCommander, SensorDecoder, command_message, mounting_matrix)

CONFIG = Path(__file__).absolute().parent.parent / 'config'
SRI = Profile.from_yaml(CONFIG / 'can_profile_sri_m8123b2.yaml')
ATI = Profile.from_yaml(CONFIG / 'can_profile_ati_netft_short.yaml')
PERIOD = 1.0 / ATI.rate_hz      # s, both profiles' sample period
ATI_DATA = yaml.safe_load((CONFIG / 'can_profile_ati_netft_short.yaml').read_text())


def ati_sample(bus: BusDecoder, number: int, t: float, fx: int = 0):
    """Feed one ATI short-format sample (counts) received at ``t``; the Sample or None."""
    first = bus.feed(5, struct.pack('<hhhh', fx, 0, 0, 0), t)
    assert first is None
    return bus.feed(6, struct.pack('<hhHH', 0, 0, 0, number), t + 0.0001)


def accepted_numbers(bus: BusDecoder, numbers) -> list[int]:
    out = []
    for k, n in enumerate(numbers):
        sample = ati_sample(bus, n, k * PERIOD)
        if sample is not None:
            out.append(sample.sample_number)
    return out


# 1. a rebooted box / one corrupted counter must not block the sensor until the counter passes the old value

def test_a_rebooted_ati_box_is_resynchronised_after_three_samples():
    sensor = SensorDecoder('left', ATI, 0)
    numbers = list(range(5000, 5010)) + list(range(0, 20))        # counter back to 0: the box rebooted
    accepted = accepted_numbers(BusDecoder([sensor]), numbers)
    assert accepted == list(range(5000, 5010)) + list(range(2, 20))  # 0 and 1 rejected, 2 resynchronises
    c = sensor.counters
    assert (c.out_of_order, c.resyncs, c.missed) == (2, 1, 0)


def test_one_corrupted_counter_loses_at_most_the_resync_samples():
    sensor = SensorDecoder('left', ATI, 0)
    numbers = [100, 101, 20000, 102, 103, 104, 105, 106]           # 20000: a corrupted (forward) counter
    assert accepted_numbers(BusDecoder([sensor]), numbers) == [100, 101, 20000, 104, 105, 106]
    assert sensor.counters.resyncs == 1
    backwards = SensorDecoder('left', ATI, 0)                       # a corrupted backwards counter: one lost
    assert accepted_numbers(BusDecoder([backwards]), [100, 101, 7, 102, 103]) == [100, 101, 102, 103]
    assert backwards.counters.resyncs == 0 and backwards.counters.out_of_order == 1


def test_resync_after_is_a_profile_key_and_needs_an_advancing_run():
    data = dict(ATI_DATA, sample_counter={'signal': 'sample', 'modulus': 65536, 'resync_after': 5})
    sensor = SensorDecoder('left', Profile.from_mapping(data), 0)
    # repeats of one stale counter are not a new sequence: never resynchronise on them
    assert accepted_numbers(BusDecoder([sensor]), [50, 51, 3, 3, 3, 3, 3, 3, 0, 1, 2, 3, 4, 5]) == [50, 51, 4, 5]
    assert sensor.counters.resyncs == 1


# 2. frames of two different samples must never be joined into one (a chimera)

def test_frames_of_two_samples_with_frames_lost_are_not_joined():
    sensor = SensorDecoder('left', ATI, 0)
    bus = BusDecoder([sensor])
    a_first = (5, struct.pack('<hhhh', 100, 0, 0, 0))               # sample A: first frame only
    b_last = (6, struct.pack('<hhHH', -300, 0, 0, 8))               # sample B: last frame only
    assert bus.feed(*a_first, 0.0) is None
    assert bus.feed(*b_last, PERIOD + 0.0001) is None               # one period later: another sample
    assert sensor.counters.incomplete == 2 and sensor.counters.samples == 0
    assert ati_sample(bus, 9, 2 * PERIOD) is not None               # the next whole sample is fine
    sri = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sri])
    frames = [(0x291 + i, struct.pack('<ff', 1.0, 2.0)) for i in range(3)]
    bus.feed(*frames[0], 0.0)
    bus.feed(*frames[1], 0.00005)
    assert bus.feed(*frames[2], PERIOD + 0.0001) is None            # third frame of the next sample
    assert sri.counters.incomplete == 2
    assert bus.feed(*frames[0], 3 * PERIOD) is None
    assert bus.feed(*frames[1], 3 * PERIOD + 0.0001) is None
    assert bus.feed(*frames[2], 3 * PERIOD - 0.0001) is None        # receive time going backwards: not one sample


def test_the_assembly_window_follows_the_sample_rate():
    slow = SensorDecoder('left', ATI, 0, rate_hz=100.0)             # polled at 100 Hz: 5 ms window
    assert slow.window == pytest.approx(0.005)
    bus = BusDecoder([slow])
    bus.feed(5, bytes(8), 0.0)
    assert bus.feed(6, bytes(8), 0.004) is not None


# 3. a 29-bit ID that equals a sensor's 11-bit ID is another device's frame

def test_extended_id_frames_never_reach_a_standard_id_profile():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    frames = [(0x291 + i, struct.pack('<ff', 1.0, 2.0)) for i in range(3)]
    other_device = [can.Message(arbitration_id=i, data=d, is_extended_id=True) for i, d in frames]
    assert [bus.feed_message(m) for m in other_device] == [None] * 3
    assert bus.counters.unknown_id == 3 and sensor.counters.frames == 0
    assert bus.feed_message(can.Message(arbitration_id=0x80, data=b'\x02', is_extended_id=True)) is None
    assert bus.counters.commands_seen == 0 and bus.counters.unknown_id == 4
    assert [bus.feed(i, d, 0.0) for i, d in frames][-1] is not None


def test_a_profile_may_declare_extended_ids():
    data = dict(ATI_DATA, extended_ids=True)
    data['frames'] = [dict(f, offset=f['offset'] + 0x1000000) for f in ATI_DATA['frames']]
    profile = Profile.from_mapping(data)
    sensor = SensorDecoder('left', profile, 0x20)
    bus = BusDecoder([sensor])
    device = EmulatedDevice(profile, {'left': 0x20}, lambda h, t: [1, 2, 3, 0.1, 0.2, 0.3])
    request = command_message(sensor, 'request')
    assert request.is_extended_id
    assert device.on_frame(request.arbitration_id, request.data, 0.0, is_extended_id=False) == []
    reply = device.on_frame(request.arbitration_id, request.data, 0.0, is_extended_id=True)
    assert [bus.feed(i, d, 0.0, is_extended_id=False) for i, d in reply] == [None, None]
    samples = [bus.feed(i, d, 0.001, is_extended_id=True) for i, d in reply]
    assert samples[-1].wrench == pytest.approx((1, 2, 3, 0.1, 0.2, 0.3), abs=1e-12)


# 4. every mistyped profile key is one InvalidProfileKeyError naming the key

def _with(path: str, value):
    """ATI_DATA with the value at ``path`` (dots and [i]) replaced; ``...`` deletes it."""
    data = yaml.safe_load(yaml.safe_dump(ATI_DATA))
    target, keys = data, path.replace('[', '.').replace(']', '').split('.')
    for key in keys[:-1]:
        target = target[int(key) if key.isdigit() else key]
    last = int(keys[-1]) if keys[-1].isdigit() else keys[-1]
    if value is ...:
        del target[last]
    else:
        target[last] = value
    return data


@pytest.mark.parametrize('path, value, key', [
    ('frames[0].signals[0].divisor', 0, 'frames[0].signals[0].divisor'),
    ('frames[0].signals[0].scale', True, 'frames[0].signals[0].scale'),
    ('frames[1].signals[1].offset', '0.5', 'frames[1].signals[1].offset'),      # a string where a number belongs
    ('frames[0].offset', -5, 'frames[0].offset'),
    ('frames[1].dlc', '8', 'frames[1].dlc'),
    ('commands.request.offset', -1, 'commands.request.offset'),
    ('commands.request.data', [256], 'commands.request.data[0]'),
    ('axes', ['Fx', 'Fx', 'Fz', 'Tx', 'Ty', 'Tz'], 'axes[1]'),                    # duplicate axes
    ('axes', ['Fx', 'Fy', 'Fz', 'Tx', 'Ty', 'status'], 'axes[5]'),                # a status field as an axis
    ('axes', ['sample', 'Fy', 'Fz', 'Tx', 'Ty', 'Tz'], 'axes[0]'),
    ('calibration', [[0.0] * 6] * 6, 'calibration'),                              # all-zero calibration
    ('calibration', [[True] * 6] * 6, 'calibration'),
    ('full_scale', [1, 1, 1, 1, 1, 'x'], 'full_scale[5]'),
    ('rate_hz', 'fast', 'rate_hz'),
    ('bitrate', 1e6, 'bitrate'),
    ('constants.counts_per_force', 0, 'constants.counts_per_force'),
    ('status.overload_mask', '0x4000', 'status.overload_mask'),
    ('sample_counter.modulus', 1, 'sample_counter.modulus'),
    ('sample_counter.resync_after', 0, 'sample_counter.resync_after'),
    ('frames[0].signals[0].start', 1.5, 'frames[0].signals[0].start'),
    ('frames[0].signals[0].name', 7, 'frames[0].signals[0].name'),
    ('frames[0].signals[0].divisr', 50, 'frames[0].signals[0].divisr'),            # a typo'd key
    ('frames[0].signals', None, 'frames[0].signals'),
    ('frames[0]', 'Fx', 'frames[0]'),
    ('commands', [1], 'commands'),
    ('extended_ids', 'yes', 'extended_ids'),
    ('assembly_window', 2, 'assembly_window'),
    ('mode', ..., 'mode'),
    ('status', False, 'status'),                                                  # a falsy non-mapping
])
def test_mistyped_profile_keys_raise_one_error_naming_the_key(path, value, key):
    with pytest.raises(InvalidProfileKeyError) as err:
        Profile.from_mapping(_with(path, value))
    assert err.value.key == key and str(err.value).startswith(key + ':')


# 5. non-finite receive times are dropped before assembly and the clock mapping

class StampBus(can.BusABC):
    """Replays ``messages`` once, then reports ``finished`` (as a log replay does)."""

    def __init__(self, messages):
        self.messages = list(messages)
        self.finished = False
        super().__init__(channel='stamps')

    def _recv_internal(self, timeout):
        self.finished = not self.messages
        return (self.messages.pop(0) if self.messages else None), False

    def send(self, msg, timeout=None):
        pass


def test_nonfinite_receive_times_are_counted_and_never_stamped():
    sensor = SensorDecoder('left', ATI, 0)
    times = [0.0, 0.001, math.nan, math.inf, 0.004, -math.inf, 0.006]
    messages = [can.Message(arbitration_id=can_id, data=data, timestamp=t, is_extended_id=False)
                for k, t in enumerate(times)
                for can_id, data in ((5, bytes(8)), (6, struct.pack('<hhHH', 0, 0, 0, k)))]
    receiver = Receiver(lambda: StampBus(messages), BusDecoder([sensor]), node_now=lambda: 1000.0)
    receiver.start()
    deadline = time.monotonic() + 5.0
    while receiver.state != 'finished' and time.monotonic() < deadline:
        time.sleep(0.01)
    receiver.stop()
    stamps = [stamp for _, stamp in receiver.samples]
    assert len(stamps) == 4 and all(math.isfinite(s) for s in stamps)
    assert sensor.counters.bad_stamp == 6 and receiver.clock.resets == 0


# 6. a finite calibration with huge entries must not let an Inf wrench out

def test_huge_calibration_entries_never_give_an_infinite_wrench():
    matrix = mounting_matrix([1] * 6, range(6), [[1e307 if r == c else 0.0 for c in range(6)] for r in range(6)])
    sensor = SensorDecoder('left', SRI, 0, matrix)
    bus = BusDecoder([sensor])

    def sample(values, t):
        frames = [(0x291 + i, struct.pack('<ff', *values[2 * i:2 * i + 2])) for i in range(3)]
        return [bus.feed(i, d, t) for i, d in frames][-1]

    assert sample([500.0, 0, 0, 0, 0, 0], 0.0) is None             # within full scale, 5e309 N: inf
    assert sensor.counters.nonfinite == 1
    assert sample([1.0, 0, 0, 0, 0, 0], 0.001).wrench[0] == pytest.approx(1e307)
    sensor.set_bias([-1.7e308, 0, 0, 0, 0, 0])
    assert sample([1.0, 0, 0, 0, 0, 0], 0.002) is None             # finite wrench - finite bias = inf
    assert sensor.counters.nonfinite == 2


def test_tare_of_huge_wrenches_gives_a_finite_bias():
    matrix = mounting_matrix([1] * 6, range(6), [[1.5e308 if r == c else 0.0 for c in range(6)] for r in range(6)])
    sensor = SensorDecoder('left', SRI, 0, matrix)
    bus = BusDecoder([sensor])
    sensor.request_tare(4)
    for k in range(4):
        frames = [(0x291 + i, struct.pack('<ff', 1.0, 0.0)) for i in range(3)]
        [bus.feed(i, d, k * PERIOD) for i, d in frames]
    assert not sensor.tare_pending and all(math.isfinite(b) for b in sensor.bias)
    assert sensor.bias[0] == pytest.approx(1.5e308)


# 12. a streaming sensor that power-cycles is started again (the node-level test is in test_can_nodes.py)

class SendLog(can.BusABC):
    def __init__(self):
        self.sent = []
        super().__init__(channel='sendlog')

    def _recv_internal(self, timeout):
        return None, False

    def send(self, msg, timeout=None):
        self.sent.append(msg)


def test_a_silent_streaming_sensor_gets_start_again_with_a_doubling_backoff():
    now = [0.0]
    sensor = SensorDecoder('left', SRI, 0)
    commander = SensorCommander([sensor], 1000.0, restart_after=0.5, clock=lambda: now[0])
    bus = SendLog()
    commander.on_open(bus)
    starts = []
    for step in range(1, 400):                                      # 4 s of silence, watched every 10 ms
        now[0] = step * 0.01
        before = len(bus.sent)
        commander.watchdog(bus)
        if len(bus.sent) > before:
            starts.append(round(now[0], 2))
    assert [bytes(m.data) for m in bus.sent] == [b'\x02'] * (len(starts) + 1)
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert 0.5 <= starts[0] <= 0.56                                 # silent for restart_after (a look per 50 ms)
    assert gaps[:3] == pytest.approx([0.1, 0.2, 0.4], abs=0.06)     # doubling backoff ...
    assert all(0.44 <= g <= 0.56 for g in gaps[3:]) and len(gaps) > 5   # ... up to 0.5 s
    assert commander.restarts['left'] == len(starts)
    sensor.counters.frames += 1                                     # data again: no more restarts
    commander.watchdog(bus)
    count = len(bus.sent)
    now[0] += 0.3
    commander.watchdog(bus)
    assert len(bus.sent) == count
