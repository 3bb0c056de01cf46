"""Pure tests of the CAN decoding layer: bytes in, numbers out (no ROS, no threads unless stated)."""
from __future__ import annotations

import math
import struct
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from walker_dynamics.can import (BusDecoder, CanProfileError, ClockMapper, DeviceLoop, EmulatedDevice, Profile,
                                 Receiver, SensorDecoder, SensorEncoder, command_message, mounting_matrix)

CONFIG = Path(__file__).absolute().parent.parent / 'config'
SRI = Profile.from_yaml(CONFIG / 'can_profile_sri_m8123b2.yaml')
ATI = Profile.from_yaml(CONFIG / 'can_profile_ati_netft_short.yaml')


def ati_frames(base, fx, tx, fy, ty, fz, tz, status=0, number=0):
    """Raw ATI short-format replies, counts as integers (little-endian int16/uint16)."""
    return [(base + 5, struct.pack('<hhhh', fx, tx, fy, ty)), (base + 6, struct.pack('<hhHH', fz, tz, status, number))]


def sri_frames(base, values):
    return [(base + 0x291 + i, struct.pack('<ff', *values[2 * i:2 * i + 2])) for i in range(3)]


def feed_all(bus: BusDecoder, frames, t=1.0):
    return [s for s in (bus.feed(i, d, t) for i, d in frames) if s is not None]


def test_sri_float32_little_endian_decodes_to_newton_and_matches_cantools():
    sensor = SensorDecoder('left', SRI, 0)
    values = [12.5, -3.25, -20.0, 0.125, -0.5, 1.75]
    samples = feed_all(BusDecoder([sensor]), sri_frames(0, values), t=3.5)
    assert len(samples) == 1
    assert samples[0].wrench == tuple(values)
    assert samples[0].timestamp == 3.5
    db = cantools.database.load_file(str(CONFIG / 'can_profile_sri_m8123b2.dbc'))
    decoded = {}
    for can_id, data in sri_frames(0, values):
        decoded.update(db.decode_message(can_id, data))
    assert [decoded[a] for a in SRI.axes] == pytest.approx(values, abs=0)


def test_sri_second_board_uses_ids_relative_to_its_base():
    left, right = SensorDecoder('left', SRI, 0), SensorDecoder('right', SRI, 0x10)
    bus = BusDecoder([left, right])
    assert right.frame_ids == [0x2A1, 0x2A2, 0x2A3]
    assert command_message(right, 'start').arbitration_id == 0x90
    assert bytes(command_message(right, 'start').data) == b'\x02'
    out = feed_all(bus, sri_frames(0x10, [1, 2, 3, 4, 5, 6]) + sri_frames(0, [6, 5, 4, 3, 2, 1]))
    assert [(s.handle, s.wrench) for s in out] == [('right', (1, 2, 3, 4, 5, 6)), ('left', (6, 5, 4, 3, 2, 1))]


def test_ati_int16_counts_divided_by_counts_per_unit():
    sensor = SensorDecoder('left', ATI, 0x20)
    (sample,) = feed_all(BusDecoder([sensor]), ati_frames(0x20, 600, -1500, -250, 32767, -32768, 7, number=9))
    assert sample.wrench == pytest.approx((12.0, -5.0, -655.36, -1.5, 32.767, 0.007), abs=1e-12)
    assert sample.sample_number == 9
    assert ATI.axis_resolution() == (0.02, 0.02, 0.02, 0.001, 0.001, 0.001)


def test_ati_overload_and_error_status_are_counted_not_published():
    sensor = SensorDecoder('left', ATI, 0)
    bus = BusDecoder([sensor])
    assert feed_all(bus, ati_frames(0, 1, 1, 1, 1, 1, 1, status=0x4000, number=1)) == []
    assert sensor.overload_active and sensor.counters.overload == 1
    assert feed_all(bus, ati_frames(0, 1, 1, 1, 1, 1, 1, status=0x8000, number=2)) == []
    assert sensor.counters.status_error == 1
    assert len(feed_all(bus, ati_frames(0, 1, 1, 1, 1, 1, 1, number=3))) == 1
    assert not sensor.overload_active


def test_sri_beyond_full_scale_is_overload():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    assert feed_all(bus, sri_frames(0, [0, 0, 2500.0, 0, 0, 0])) == []
    assert sensor.counters.overload == 1 and sensor.overload_active


def test_sample_numbers_out_of_order_rejected_gaps_counted_wrap_accepted():
    sensor = SensorDecoder('left', ATI, 0)
    bus = BusDecoder([sensor])
    numbers = [65533, 65534, 65534, 65530, 65535, 0, 3]
    accepted = [s.sample_number for n in numbers for s in feed_all(bus, ati_frames(0, 0, 0, 0, 0, 0, 0, number=n))]
    assert accepted == [65533, 65534, 65535, 0, 3]
    assert sensor.counters.out_of_order == 2     # 65534 repeated, 65530 backwards
    assert sensor.counters.missed == 2           # 1 and 2 never came


def test_nonfinite_floats_counted_and_never_published():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    for bad in (math.nan, math.inf, -math.inf):
        assert feed_all(bus, sri_frames(0, [1, 2, bad, 4, 5, 6])) == []
    assert sensor.counters.nonfinite == 3
    assert sensor.counters.samples == 0


def test_wrong_dlc_counted_and_partial_sample_discarded():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    frames = sri_frames(0, [1, 2, 3, 4, 5, 6])
    assert feed_all(bus, [frames[0], (frames[1][0], frames[1][1][:7]), frames[2]]) == []
    assert sensor.counters.bad_dlc == 1
    assert len(feed_all(bus, frames)) == 1


def test_multi_frame_assembly_needs_every_frame_in_order():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    a, b, c = sri_frames(0, [1, 2, 3, 4, 5, 6])
    assert feed_all(bus, [a, c]) == []               # middle frame lost
    assert feed_all(bus, [a, b, a, b, c]) != []      # a restarted sample still closes
    assert feed_all(bus, [b, c]) == []               # joined mid-sample
    assert sensor.counters.incomplete == 3
    assert sensor.counters.samples == 1


def test_unknown_ids_error_frames_and_host_commands_are_counted_on_the_bus():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    assert bus.feed(0x123, b'\x00' * 8, 0.0) is None
    assert bus.feed(0x80, b'\x02', 0.0) is None
    assert bus.feed(0x291, b'', 0.0, is_error_frame=True) is None
    assert (bus.counters.unknown_id, bus.counters.commands_seen, bus.counters.error_frames) == (1, 1, 1)
    assert sensor.counters.frames == 0


def test_overlapping_sensors_are_rejected():
    with pytest.raises(CanProfileError) as err:
        BusDecoder([SensorDecoder('left', SRI, 0), SensorDecoder('right', SRI, 1)])
    assert err.value.name == 'right.base_id'


def big_endian_gauge_profile(calibration):
    """A raw-gauge profile: 6 big-endian int16 gauges in two frames, a uint8 status, scale/offset."""
    gauge = [{'name': f'g{i}', 'start': 2 * (i % 3), 'type': 'int16', 'byte_order': 'big_endian',
              'scale': 0.5, 'offset': 1.0} for i in range(6)]
    return Profile.from_mapping({
        'name': 'gauges', 'mode': 'stream', 'rate_hz': 500,
        'frames': [{'offset': 1, 'signals': gauge[:3] + [{'name': 'st', 'start': 6, 'type': 'uint8'}]},
                   {'offset': 2, 'signals': gauge[3:]}],
        'axes': [f'g{i}' for i in range(6)], 'status': {'signal': 'st', 'overload_mask': 1},
        'calibration': calibration,
        'commands': {'start': {'offset': 0, 'data': [11]}, 'stop': {'offset': 0, 'data': [12]}}})


def test_raw_gauges_big_endian_scale_offset_and_calibration_matrix():
    rng = np.random.default_rng(3)
    cal = rng.normal(size=(6, 6)) + 4 * np.eye(6)
    profile = big_endian_gauge_profile(cal.tolist())
    gauges_raw = [100, -200, 300, -400, 500, -600]
    frames = [(1, struct.pack('>hhhB', *gauges_raw[:3], 0)), (2, struct.pack('>hhh', *gauges_raw[3:]))]
    sensor = SensorDecoder('left', profile, 0, mounting_matrix([1] * 6, range(6), profile.calibration))
    (sample,) = feed_all(BusDecoder([sensor]), frames)
    gauges = np.array(gauges_raw) * 0.5 + 1.0
    assert sample.wrench == pytest.approx(cal @ gauges, rel=1e-12)
    wrench = [5.0, -7.0, 30.0, 0.5, -0.25, 1.0]
    encoded = SensorEncoder(profile, 0).encode(wrench)
    (back,) = feed_all(BusDecoder([SensorDecoder('left', profile, 0, mounting_matrix([1] * 6, range(6), cal))]),
                       encoded)
    quantum = 0.5 * np.abs(cal).sum(axis=1) * 0.5       # half a gauge step through the matrix
    assert np.all(np.abs(np.array(back.wrench) - wrench) <= quantum)


def test_axis_remap_and_sign():
    matrix = mounting_matrix([1, -1, 1, 1, -1, 1], [1, 0, 2, 4, 3, 5], None)
    sensor = SensorDecoder('left', SRI, 0, matrix)
    (sample,) = feed_all(BusDecoder([sensor]), sri_frames(0, [1, 2, 3, 4, 5, 6]))
    assert sample.wrench == (2, -1, 3, 5, -4, 6)
    with pytest.raises(CanProfileError) as err:
        mounting_matrix([1, 1, 1, 1, 1, 2], range(6), None)
    assert err.value.name == 'sign'
    with pytest.raises(CanProfileError) as err:
        mounting_matrix([1] * 6, [0, 0, 1, 2, 3, 4], None)
    assert err.value.name == 'axis_map'


def test_tare_averages_the_next_samples_and_subtracts_the_bias():
    sensor = SensorDecoder('left', SRI, 0)
    bus = BusDecoder([sensor])
    sensor.request_tare(4)
    for fz in (-10.0, -11.0, -12.0):
        (sample,) = feed_all(bus, sri_frames(0, [1.0, 0, fz, 0, 0, 0.5]))
        assert sample.wrench[2] == fz                # published unbiased while averaging
    (sample,) = feed_all(bus, sri_frames(0, [1.0, 0, -13.0, 0, 0, 0.5]))
    assert sample.wrench[2] == -1.5                  # the bias applies from the last averaged sample on
    assert not sensor.tare_pending
    assert sensor.bias == pytest.approx((1.0, 0, -11.5, 0, 0, 0.5))
    (sample,) = feed_all(bus, sri_frames(0, [1.0, 0, -11.5, 0, 0, 0.5]))
    assert sample.wrench == pytest.approx((0,) * 6)


@pytest.mark.parametrize('key, value, name', [
    ('axes', ['Fx', 'Fy'], 'axes'),
    ('mode', 'push', 'mode'),
    ('rate_hz', -1, 'rate_hz'),
    ('frames', [{'offset': 5, 'signals': [{'name': 'Fx', 'start': 0, 'type': 'int12'}]}], 'frames[0].signals[0].type'),
    ('frames', [{'offset': 5, 'dlc': 4, 'signals': [{'name': 'Fx', 'start': 2, 'type': 'int32'}]}],
     'frames[0].signals[0].start'),
    ('commands', {}, 'commands.request'),
])
def test_invalid_profiles_name_the_key(key, value, name):
    import yaml
    data = yaml.safe_load((CONFIG / 'can_profile_ati_netft_short.yaml').read_text())
    data[key] = value
    with pytest.raises(CanProfileError) as err:
        Profile.from_mapping(data)
    assert err.value.name == name


def test_clock_mapper_takes_the_least_latency_and_resets_on_jumps():
    clock = ClockMapper(jump_threshold=1.0)
    assert clock.to_node_time(10.0, 110.003) == pytest.approx(110.003)
    assert clock.to_node_time(10.001, 110.0035) == pytest.approx(110.0035)     # less latency: adopted
    assert clock.to_node_time(10.002, 110.0082) == pytest.approx(110.0045037, abs=1e-7)  # more: barely moves
    assert clock.to_node_time(10.003, 500.0) == pytest.approx(500.0)             # jump (sim time)
    assert clock.resets == 1


def test_emulated_sri_is_silent_until_started_and_ati_answers_polls():
    sri = EmulatedDevice(SRI, {'left': 0, 'right': 0x10}, lambda h, t: [1, 2, 3, 4, 5, 6])
    assert sri.streaming_frames(0.0) == []
    sri.on_frame(0x90, b'\x02', 0.0)
    assert [i for i, _ in sri.streaming_frames(0.001)] == [0x2A1, 0x2A2, 0x2A3]
    sri.on_frame(0x90, b'\x00', 0.002)
    assert sri.streaming_frames(0.003) == []
    ati = EmulatedDevice(ATI, {'left': 0x20}, lambda h, t: [1, 2, 3, 0.1, 0.2, 0.3])
    sensor = SensorDecoder('left', ATI, 0x20)
    reply = ati.on_frame(0x20, b'\x02', 0.0)
    (sample,) = feed_all(BusDecoder([sensor]), reply)
    assert sample.wrench == pytest.approx((1, 2, 3, 0.1, 0.2, 0.3), abs=1e-12)


def test_emulated_scenario_plays_from_the_hosts_first_start_however_late():
    """Fault found in CI: a driver activated 3 s late skipped the scenario's first 3 s (the walk-off)."""
    for profile, base, first in ((SRI, 0, (0x80, b'\x02')), (ATI, 0x20, (0x20, b'\x02'))):
        seen = []
        device = EmulatedDevice(profile, {'left': base}, lambda h, t: seen.append(t) or [1, 2, 3, 0.1, 0.2, 0.3],
                                faults_at=lambda h, t: seen.append(t) or ())
        device.on_frame(*first, 3.0)       # the host starts (or first polls) 3 s after the device came up
        device.streaming_frames(3.25) if profile is SRI else device.on_frame(*first, 3.25)
        assert seen[-2:] == [0.25, 0.25]
        assert device.stream_origin == 3.0


def test_a_stalled_emulator_sends_the_samples_it_owes_each_at_its_own_time():
    """Fault found in CI: a device thread not scheduled for a while sent the sample of *now* a few times and
    skipped the rest, so a loaded machine cut pieces out of the scenario (the demo's walker went 3.4 m, not 8)."""
    from walker_dynamics.can.device import MAX_CATCH_UP_S
    clock, seen = [0.0], []
    device = EmulatedDevice(SRI, {'left': 0}, lambda h, t: seen.append(t) or [1, 2, 3, 0.1, 0.2, 0.3], rate_hz=1000.0)
    sender = can.Bus(interface='virtual', channel='stalled_emulator', preserve_timestamps=True)
    host = can.Bus(interface='virtual', channel='stalled_emulator')
    loop = DeviceLoop(device, sender, clock=lambda: clock[0])

    def wait_for(condition) -> None:
        deadline = time.monotonic() + 10.0
        while not condition():
            assert time.monotonic() < deadline
            time.sleep(0.005)
    loop.start()
    try:
        host.send(can.Message(arbitration_id=0x80, data=b'\x02', is_extended_id=False))   # start, at t = 0
        wait_for(lambda: device.stream_origin is not None)
        clock[0] = 0.1005                               # the thread was not scheduled for 0.1 s
        wait_for(lambda: len(seen) >= 100)
        stamps = [host.recv(1.0).timestamp for _ in range(3 * 100)][::3]
        clock[0] = 2.1005                               # then for 2 s: the last MAX_CATCH_UP_S of it are sent
        wait_for(lambda: len(seen) >= 100 + MAX_CATCH_UP_S * 1000 - 1)
    finally:
        loop.stop()
        sender.shutdown()
        host.shutdown()
    assert seen[:100] == pytest.approx(0.001 * np.arange(1, 101), abs=1e-12)     # each at its own time
    assert np.diff(stamps) == pytest.approx(0.001, abs=1e-6)    # and stamped with it (an epoch float: 2e-7 s)
    assert loop.skipped == pytest.approx(2000 - MAX_CATCH_UP_S * 1000, abs=1)
    assert seen[-1] == pytest.approx(2.1, abs=1e-9) and len(seen) == pytest.approx(100 + 500, abs=1)


def test_emulated_faults_are_rejected_by_the_decoder():
    faults = {'garbage': lambda h, t: ['garbage'], 'overload': lambda h, t: ['overload'],
              'dropout': lambda h, t: ['dropout']}
    for profile, base in ((SRI, 0), (ATI, 0x20)):
        for kind, faults_at in faults.items():
            sensor = SensorDecoder('left', profile, base)
            bus = BusDecoder([sensor])
            device = EmulatedDevice(profile, {'left': base}, lambda h, t: [1, 2, 3, 0.1, 0.2, 0.3], faults_at=faults_at)
            out = [s for _ in range(5) for s in feed_all(bus, device.sample('left', 0.0))]
            c = sensor.counters
            if kind == 'garbage':
                assert len(out) == 5 and bus.counters.unknown_id == 5 and c.bad_dlc == 5
                assert c.nonfinite == (5 if profile is SRI else 0)
            elif kind == 'overload':
                assert out == [] and c.overload == 5
            else:
                assert out == [] and c.frames == 0


class FlakyBus(can.BusABC):
    """A bus whose recv raises every third call; each instance counts as a fresh open."""

    opened = 0

    def __init__(self):
        FlakyBus.opened += 1
        self.calls = 0
        super().__init__(channel='flaky')

    def _recv_internal(self, timeout):
        self.calls += 1
        if self.calls % 3 == 0:
            raise can.CanOperationError('cable pulled')
        data = struct.pack('<ff', 1.0, 2.0)
        index = (self.calls - 1) % 3
        return can.Message(arbitration_id=0x291 + index, data=data, timestamp=float(self.calls),
                           is_extended_id=False), False

    def send(self, msg, timeout=None):
        pass


def test_receiver_survives_recv_exceptions_and_failed_opens():
    attempts = {'n': 0}

    def open_bus():
        attempts['n'] += 1
        if attempts['n'] == 2:
            raise OSError('no such device')
        return FlakyBus()

    sensor = SensorDecoder('left', SRI, 0)
    receiver = Receiver(open_bus, BusDecoder([sensor]), node_now=lambda: 0.0, backoff_min=0.001, backoff_max=0.004)
    receiver.start()
    try:
        import time
        deadline = time.monotonic() + 10.0
        while receiver.counters.reopens < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        receiver.stop()
    assert receiver.counters.reopens >= 3
    assert receiver.counters.recv_errors >= 3
    assert receiver.counters.open_failures == 1
    assert 'cable pulled' in receiver.last_error or 'no such device' in receiver.last_error
    assert sensor.counters.incomplete >= 3 and sensor.counters.samples == 0   # 0x293 never arrives


def test_receiver_logs_the_tracebacks_of_the_exceptions_it_survives(caplog):
    """The receive loop survives a decoder bug and a failing bus, and logs each with its traceback
    (where it was raised), not only a one-line string in ``last_error``."""
    class BrokenDecoder(BusDecoder):
        def feed_message(self, msg):
            raise ZeroDivisionError('a decoder bug')

    receiver = Receiver(FlakyBus, BrokenDecoder([SensorDecoder('left', SRI, 0)]), node_now=lambda: 0.0)
    with caplog.at_level('DEBUG', logger='walker_dynamics.can.receiver'):
        for _ in range(3):
            receiver.handle(can.Message(arbitration_id=0x291, data=bytes(8), timestamp=1.0, is_extended_id=False))
        assert receiver.counters.decode_errors == 3 and 'a decoder bug' in receiver.last_error
        receiver._fail(OSError('cable pulled'))   # noqa: SLF001 - what the loop calls on a recv exception
    decoder_records = [r for r in caplog.records if r.exc_info and r.exc_info[0] is ZeroDivisionError]
    assert [r.levelname for r in decoder_records] == ['ERROR', 'DEBUG', 'DEBUG'], 'a repeated bug: one ERROR'
    assert 'feed_message' in caplog.text and 'Traceback' in caplog.text
    assert any(r.exc_info and r.exc_info[0] is OSError and r.levelname == 'WARNING' for r in caplog.records)
