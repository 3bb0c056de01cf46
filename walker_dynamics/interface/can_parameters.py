"""The parameters of can_driver_node and loadcell_emulator (their Specs: one for the bus parameters
both take, one per node) and the checks of the values that need the profile or python-can. Units SI.
"""
from __future__ import annotations

from typing import Any, Sequence

import can

from walker_dynamics.can import CanProfileError, InvalidCanParameterError, Profile, resolve_config_path
from walker_dynamics.can.profile import MAX_EXTENDED_ID, MAX_STANDARD_ID
from walker_dynamics.parameters import AUTOSTART, HANDLES, Spec, check_all

MAX_TARE_SAMPLES = 10_000
"""Upper bound of ``tare_samples`` (10 s of a 1 kHz sensor)."""

BUS_PARAMETERS = (
    Spec('interface', 'str', 'virtual', "python-can interface ('virtual', 'socketcan', 'pcan', ...)"),
    Spec('channel', 'str', 'walker_can', "python-can channel ('can0', or a virtual bus name)", empty=True),
    Spec('bitrate', 'int', 1000000, 'passed to python-can (ignored by virtual/socketcan)', 'bit/s', '> 0'),
    Spec('profile', 'str', 'can_profile_sri_m8123b2.yaml',
         'protocol profile file: absolute, relative to cwd, or under share/walker_dynamics/config / source config/'),
    Spec('left.base_id', 'int', 0, 'base CAN ID of the left sensor (profile IDs are offsets from it; its IDs must '
         'fit 11 bits, or 29 for an extended-ID profile, and not overlap the other sensor\'s)'),
    Spec('right.base_id', 'int', 16, 'base CAN ID of the right sensor'),
)
"""The bus parameters, shared by the driver and the load-cell emulator."""

_SENSOR_PARAMETERS = (
    ('enabled', 'bool', True, 'decode and publish this sensor', {}),
    ('frame_id', 'str', '{h}_load_cell', 'header.frame_id of the WrenchStamped', {'empty': True}),
    ('topic', 'str', '/walker/{h}_handle/wrench', 'WrenchStamped output topic', {}),
    ('sign', 'floats', [1.0] * 6, 'sign per output axis (Fx, Fy, Fz, Tx, Ty, Tz), +1 or -1',
     {'length': 6, 'live': True}),
    ('axis_map', 'ints', [0, 1, 2, 3, 4, 5], 'output axis i = sensor axis axis_map[i] (a permutation)',
     {'length': 6, 'live': True}),
    ('calibration', 'floats', None, '36 numbers, row-major 6x6 raw -> wrench, non-singular (unset: the profile\'s '
     'matrix, else identity)', {'length': 36, 'optional': True, 'live': True}),
    ('bias', 'floats', [0.0] * 6, 'initial bias subtracted from the wrench (N, N·m)', {'length': 6, 'live': True}),
)

DRIVER_PARAMETERS = (
    *BUS_PARAMETERS,
    Spec('log_file', 'str', '', 'replay this python-can log (.asc, .blf, .log, any can.LogReader format) instead '
         'of a live bus', empty=True),
    Spec('log_realtime', 'bool', True, 'replay the log with the recorded gaps (can.MessageSync); false: as fast as '
         'possible'),
    Spec('rate_hz', 'float', 0.0, "sample rate (0: the profile's rate_hz): the poll rate of polled profiles, and "
         'for every profile the rate the assembly window is derived from (the frames of one sample must arrive '
         'within assembly_window / rate_hz s)', 'Hz', '>= 0'),
    Spec('timeout', 'float', 0.5, "without a valid sample before the sensor's diagnostics turn ERROR; also without "
         'a frame before a streaming sensor is sent start again', 's', '> 0', live=True),
    Spec('tare_samples', 'int', 100, 'samples averaged by the tare services', range=f'[1, {MAX_TARE_SAMPLES}]',
         live=True),
    Spec('tare_on_start', 'bool', False, 'tare both sensors with the first tare_samples samples (off: no silent '
         'auto-bias)'),
    Spec('publish_period', 'float', 0.002, 'between runs of the publishing timer', 's', '> 0'),
    Spec('diagnostics_period', 'float', 0.25, 'between /diagnostics messages', 's', '> 0'),
    Spec('reopen_backoff_min', 'float', 0.1, 'before the first reopen attempt of a failed bus (the backoff doubles)',
         's', '> 0'),
    Spec('reopen_backoff_max', 'float', 2.0, 'upper bound of the doubling reopen backoff', 's', '> 0'),
    *(Spec(f'{h}.{key}', kind, default.replace('{h}', h) if isinstance(default, str) else default, text, **extra)
      for h in HANDLES for key, kind, default, text, extra in _SENSOR_PARAMETERS),
    AUTOSTART,
)
"""can_driver_node's parameters, in the order of --help."""
SENSOR_KEYS = ('sign', 'axis_map', 'calibration', 'bias')
"""Per-handle parameters applied at run time (the sensor's wrench matrix and bias)."""

EMULATOR_PARAMETERS = (
    *BUS_PARAMETERS,
    Spec('scenario', 'str', 'scenarios/demo.yaml', 'scenario file (absolute, or under config/)'),
    Spec('rate_hz', 'float', 0.0, "streaming rate (0: the scenario's rate_hz)", 'Hz', '>= 0'),
    Spec('noise', 'bool', True, "add the scenario's noise (its force/torque standard deviations and seed)"),
    Spec('faults', 'bool', True, "inject the scenario's faults"),
    Spec('loop', 'bool', False, 'restart the scenario at its end (false: hold the last wrench)'),
)
"""loadcell_emulator's parameters (a plain node: all read once)."""


def checked(specs: Sequence[Spec], values: dict[str, Any]) -> dict[str, Any]:
    """``values`` checked against ``specs`` (kind, length, range); raises InvalidCanParameterError."""
    return check_all(InvalidCanParameterError, specs, values)


def load_profile(values: dict[str, Any]) -> Profile:
    """The profile named by the ``profile`` parameter; InvalidCanParameterError names what is wrong."""
    path = resolve_config_path(str(values['profile']))
    try:
        return Profile.from_yaml(path)
    except CanProfileError as exc:
        raise InvalidCanParameterError('profile', exc.reason if exc.name == 'profile' else f'{path}: {exc}') from exc


def check_base_ids(values: dict[str, Any], profile: Profile,
                   handles: tuple[str, ...] | list[str] = HANDLES) -> dict[str, int]:
    """Base IDs per handle: in range for the profile's IDs (11-bit, or 29-bit extended) and not overlapping."""
    base_ids: dict[str, int] = {}
    used: set[int] = set()
    for handle in handles:
        name = f'{handle}.base_id'
        base = int(values[name])
        ids = profile.ids(base)
        max_id = MAX_EXTENDED_ID if profile.extended_ids else MAX_STANDARD_ID
        if base < 0 or max(ids) > max_id:
            raise InvalidCanParameterError(name, f'{base} puts IDs outside 0..{max_id:#x}')
        if ids & used:
            raise InvalidCanParameterError(name, f'IDs {sorted(hex(i) for i in ids & used)} overlap another sensor')
        used |= ids
        base_ids[handle] = base
    return base_ids


def bus_kwargs(values: dict[str, Any]) -> dict[str, Any]:
    """``can.Bus`` arguments from the (checked) bus parameters; an interface python-can does not know
    raises InvalidCanParameterError (a typo is a start-up error, not a bus to reopen)."""
    interface = values['interface']
    if interface not in can.interfaces.VALID_INTERFACES:
        raise InvalidCanParameterError(
            'interface', f'{interface!r} is not a python-can interface (one of '
                         f'{", ".join(sorted(can.interfaces.VALID_INTERFACES))})')
    return dict(interface=interface, channel=values['channel'], bitrate=values['bitrate'], receive_own_messages=False)
