"""Property/fuzz tests of the CAN layer (hypothesis): what must never happen, for any input.

- no exception escapes a decoder, and no non-finite sample (wrench or stamp) ever leaves it, for
  random frames (IDs, standard/extended, DLC, bytes, NaN/Inf-bearing floats) at random receive
  times (NaN, Inf, backwards), through both profiles' decoders and the receiver's clock mapping;
- no chimera: with random frames of distinct samples lost, every decoded sample equals one whole
  original sample;
- a rebooted counter is accepted again after at most ``resync_after`` samples;
- every mutated profile either loads (and then decodes and encodes without an exception) or raises
  InvalidProfileKeyError naming a key.

Example counts are fixed (``max_examples``) and derandomized so CI is reproducible; the module
runs in about 12 s here (the profile mutations load the SRI DBC each time).
"""
from __future__ import annotations

import copy
import math
import struct
from pathlib import Path

import can
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from walker_dynamics.can import (BusDecoder, EmulatedDevice, InvalidProfileKeyError, Profile, Receiver, SensorDecoder,
                                 SensorEncoder, mounting_matrix)
from walker_dynamics.can.profile import TOP_LEVEL_KEYS

CONFIG = Path(__file__).absolute().parent.parent / 'config'
PROFILE_FILES = {'sri': 'can_profile_sri_m8123b2.yaml', 'ati': 'can_profile_ati_netft_short.yaml'}
PROFILES = {k: Profile.from_yaml(CONFIG / f) for k, f in PROFILE_FILES.items()}
BASES = {'sri': (0x000, 0x010), 'ati': (0x020, 0x030)}
PERIOD = 0.001                       # s, the profiles' sample period
HUGE = [[1e306 if r == c else 0.0 for c in range(6)] for r in range(6)]   # finite, overflows for |raw| > 180


def fuzz(examples: int):
    return settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def bus_of(kind: str) -> BusDecoder:
    """Both sensors of a profile: left with identity, right with a huge (but finite) calibration."""
    profile = PROFILES[kind]
    left, right = BASES[kind]
    return BusDecoder([SensorDecoder('left', profile, left),
                       SensorDecoder('right', profile, right, mounting_matrix([1] * 6, range(6), HUGE))])


SPECIAL_TIMES = st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 1e300, -1e300, 0.0])


@st.composite
def frames(draw, kind: str):
    """(id, extended, data, time) lists: mostly the sensors' own IDs, payloads with NaN/Inf floats."""
    profile = PROFILES[kind]
    ids = [base + f.offset for base in BASES[kind] for f in profile.frames]
    floats = st.floats(width=32, allow_nan=True, allow_infinity=True)
    payload = st.one_of(st.binary(max_size=8), st.binary(min_size=8, max_size=8),
                        st.tuples(floats, floats).map(lambda ab: struct.pack('<ff', *ab)))
    frame = st.tuples(st.one_of(st.sampled_from(ids), st.integers(0, 0x1FFFFFFF)), st.booleans(), payload,
                      st.one_of(st.none(), SPECIAL_TIMES, st.floats(allow_nan=True, allow_infinity=True)))
    out = []
    for k, (can_id, extended, data, t) in enumerate(draw(st.lists(frame, max_size=60))):
        out.append((can_id if extended else can_id & 0x7FF, extended, data, k * PERIOD / 3 if t is None else t))
    return out


def assert_finite(sample) -> None:
    assert all(math.isfinite(v) for v in sample.wrench), sample
    assert math.isfinite(sample.timestamp), sample


@fuzz(400)
@given(st.sampled_from(sorted(PROFILES)), st.data())
def test_random_frames_never_raise_and_never_give_a_nonfinite_sample(kind, data):
    bus = bus_of(kind)
    for can_id, extended, payload, t in data.draw(frames(kind)):
        sample = bus.feed(can_id, payload, t, is_extended_id=extended)
        if sample is not None:
            assert_finite(sample)


@fuzz(200)
@given(st.sampled_from(sorted(PROFILES)), st.data(),
       st.lists(st.one_of(SPECIAL_TIMES, st.floats(-1e12, 1e12)), min_size=1, max_size=30))
def test_the_clock_mapping_gives_finite_stamps_at_most_now_for_any_receive_time(kind, data, node_times):
    """Stamps are finite and within [now - 1 s, now] (to float rounding) whatever the receive times."""
    now = [0.0]
    receiver = Receiver(lambda: None, bus_of(kind), node_now=lambda: now[0])
    for k, (can_id, extended, payload, t) in enumerate(data.draw(frames(kind))):
        node = node_times[k % len(node_times)]
        now[0] = 1000.0 + k * PERIOD if not math.isfinite(node) else node
        receiver.handle(can.Message(arbitration_id=can_id, is_extended_id=extended, data=payload, timestamp=t))
        if receiver.samples:
            sample, stamp = receiver.samples.pop()
            assert_finite(sample)
            tol = 4 * math.ulp(max(abs(sample.timestamp), abs(now[0]), 1.0))
            assert math.isfinite(stamp) and now[0] - 1.0 - tol <= stamp <= now[0] + tol


def distinct_wrench(k: int) -> list[float]:
    """Sample k: every axis differs from the same axis of every other sample (within int16 ATI range)."""
    return [(k + 1) * 0.5, -(k + 1) * 0.25, (k + 1) * 1.5, (k + 1) * 0.003, -(k + 1) * 0.005, (k + 1) * 0.007]


@fuzz(300)
@given(st.sampled_from(sorted(PROFILES)), st.lists(st.booleans(), min_size=40 * 3, max_size=40 * 3),
       st.lists(st.floats(0.0, 0.4 * PERIOD), min_size=40 * 3, max_size=40 * 3))
def test_lost_frames_never_make_a_chimera_sample(kind, kept, jitter):
    """Random frames of 40 distinct samples lost, frame times jittered within 0.4 sample periods:
    every decoded sample equals one whole original sample (same counter, where there is one)."""
    profile = PROFILES[kind]
    encoder = SensorEncoder(profile, 0)
    originals = [encoder.encode(distinct_wrench(k), sample_number=k) for k in range(40)]
    reference = {}
    for k, sample_frames in enumerate(originals):         # each sample decoded alone: quantised like the device
        alone = BusDecoder([SensorDecoder('left', profile, 0)])
        reference[k] = [alone.feed(i, d, 0.0) for i, d in sample_frames][-1].wrench
    by_wrench = {w: k for k, w in reference.items()}
    bus = BusDecoder([SensorDecoder('left', profile, 0)])
    n = len(profile.frames)
    decoded = []
    for k, sample_frames in enumerate(originals):
        times = sorted(jitter[k * n:(k + 1) * n])
        for j, (can_id, payload) in enumerate(sample_frames):
            if kept[k * n + j]:
                sample = bus.feed(can_id, payload, k * PERIOD + times[j])
                if sample is not None:
                    decoded.append(sample)
    for sample in decoded:
        assert sample.wrench in by_wrench, sample
        if sample.sample_number is not None:
            assert by_wrench[sample.wrench] == sample.sample_number
    whole = sum(all(kept[k * n:(k + 1) * n]) for k in range(40))
    assert len(decoded) == whole


@fuzz(200)
@given(st.integers(0, 65535), st.integers(1, 50), st.integers(0, 65535), st.integers(1, 6))
def test_a_rebooted_counter_is_accepted_again_after_at_most_resync_after_samples(old, count, new, resync):
    ati = yaml.safe_load((CONFIG / PROFILE_FILES['ati']).read_text())
    ati['sample_counter']['resync_after'] = resync
    sensor = SensorDecoder('left', Profile.from_mapping(ati), 0)
    bus = BusDecoder([sensor])
    before = [(old + i) % 65536 for i in range(count)]
    after = [(new + i) % 65536 for i in range(3 * resync + 3)]
    accepted = []
    for k, number in enumerate(before + after):
        bus.feed(5, bytes(8), k * PERIOD)
        sample = bus.feed(6, struct.pack('<hhHH', 0, 0, 0, number), k * PERIOD + 0.0001)
        if sample is not None:
            accepted.append(sample.sample_number)
    assert accepted[:count] == before
    lost = len(after) - (len(accepted) - count)
    assert lost <= resync - 1 and accepted[-1] == after[-1]


def key_paths(node, prefix: str = ''):
    """Every key path of a YAML mapping: 'a', 'a.b', 'a[0]', 'a[0].b', ..."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        path = f'{prefix}[{key}]' if isinstance(node, list) else (f'{prefix}.{key}' if prefix else str(key))
        yield path
        yield from key_paths(value, path)


def parse(path: str) -> list:
    return [int(p) if p.isdigit() else p for p in path.replace('[', '.').replace(']', '').split('.') if p]


def resolves(data, path: str) -> bool:
    """True when ``path`` names a key present in ``data``."""
    node = data
    for part in parse(path):
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return False
    return True


WRONG = st.one_of(st.none(), st.booleans(), st.integers(-2**40, 2**40), st.sampled_from([-1, 0, 1, 7, 8, 9, 255, 256]),
                  st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                  st.sampled_from(['Fx', 'status', 'sample', 'counts_per_force', 'int16', 'big_endian', 'poll']),
                  st.lists(st.integers(-300, 300), max_size=8), st.just([[0.0] * 6] * 6),
                  st.just([[1e300 * (r == c) for c in range(6)] for r in range(6)]),
                  st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@fuzz(400)
@given(st.sampled_from(sorted(PROFILE_FILES)), st.data(), st.sampled_from(['replace', 'delete', 'add']), WRONG)
def test_every_mutated_profile_loads_or_names_the_key(kind, data, how, value):
    original = yaml.safe_load((CONFIG / PROFILE_FILES[kind]).read_text())
    mutated = copy.deepcopy(original)
    path = data.draw(st.sampled_from(sorted(key_paths(original))))
    *parents, last = parse(path)
    target = mutated
    for part in parents:
        target = target[part]
    if how == 'replace':
        target[last] = value
    elif how == 'delete':
        del target[last]
    elif isinstance(target[last], dict):
        target[last]['extra_key'] = value
        path = f'{path}.extra_key'
    else:
        target[last] = value
    try:
        profile = Profile.from_mapping(mutated, base_dir=CONFIG)
    except InvalidProfileKeyError as err:
        key = err.key
        assert parse(key) and str(parse(key)[0]) in TOP_LEVEL_KEYS, key
        assert str(err).startswith(f'{key}: ')
        parent = key.rsplit('.', 1)[0] if '.' in key else key
        assert (key == path or key.startswith(path) or path.startswith(key) or resolves(mutated, key)
                or resolves(mutated, parent)), (path, key)       # the key, or a required key of a present mapping
        return
    # a profile that loads must also work: decode, encode, emulate, without an exception
    sensor = SensorDecoder('left', profile, 0)
    bus = BusDecoder([sensor])
    device = EmulatedDevice(profile, {'left': 0}, lambda h, t: [1.0, -2.0, 3.0, 0.1, -0.2, 0.3])
    for can_id, payload in device.sample('left', 0.0):
        sample = bus.feed(can_id, payload, 0.0, is_extended_id=profile.extended_ids)
        if sample is not None:
            assert_finite(sample)
