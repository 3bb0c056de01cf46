"""The named array layouts: each tiles its array (offsets distinct, contiguous, adding up to its size), and
the slip-mode bits have one definition that the kernels, the state and the look-ahead agree on."""
from __future__ import annotations

import numpy as np
import pytest

from walker_dynamics.engine import layout as engine_layout
from walker_dynamics.engine import lookahead
from walker_dynamics.engine.runner import RunnerConfig
from walker_dynamics.model import LIFTED_BIT, Mode, WalkerModel, WalkerParams, WalkerState, contacts, slip_mode_byte
from walker_dynamics.model import layout as state_layout

from ros_fixtures import REPO

LAYOUTS = {'packed state': (state_layout.FIELDS, state_layout.STATE_SIZE),
           'coordinates': (state_layout.COORDINATES, 4), **engine_layout.LAYOUTS}


@pytest.mark.parametrize('name', sorted(LAYOUTS))
def test_a_layout_tiles_its_array(name):
    fields, size = LAYOUTS[name]
    offsets = [offset for offset, _ in fields]
    assert len(set(offsets)) == len(offsets), f'{name}: two parts at one offset'
    end = 0
    for offset, length in sorted(fields):
        assert length > 0 and offset == end, f'{name}: a part at {offset} where the previous one ends at {end}'
        end = offset + length
    assert end == size, f'{name}: the parts end at {end}, the declared size is {size}'


def test_the_settings_array_has_every_setting_at_its_name():
    config = RunnerConfig(rate_hz=100.0, substeps=4, input_timeout=0.3, max_force=900.0, max_torque=90.0,
                          max_catchup_ticks=7, resync_after=5, input_rate_hz=250.0, input_delay=0.02,
                          mounting={'left': (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0),
                                    'right': (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)},
                          initial_pose=(1.0, 2.0, 0.5))
    s, L = config.settings(), engine_layout
    assert s.shape == (L.SETTINGS_SIZE,)
    assert (s[L.PERIOD], s[L.DT], s[L.SUBSTEPS], s[L.INPUT_TIMEOUT], s[L.MAX_FORCE], s[L.MAX_TORQUE],
            s[L.MAX_CATCHUP_TICKS], s[L.RESYNC_AFTER], s[L.INPUT_RATE_HZ], s[L.INPUT_DELAY]) == (
        0.01, 0.0025, 4.0, 0.3, 900.0, 90.0, 7.0, 5.0, 250.0, 0.02)
    assert s[L.INITIAL_POSE:L.INITIAL_POSE + 3].tolist() == [1.0, 2.0, 0.5]
    assert s[L.MOUNTING:L.MOUNTING + 9].tolist() == list(config.mounting['left'])
    assert s[L.MOUNTING + L.ROTATION_SIZE:L.MOUNTING + 2 * L.ROTATION_SIZE].tolist() == list(config.mounting['right'])


def test_the_slip_mode_bits_are_the_flag_members():
    assert (contacts.REAR_SLIDING_BIT, contacts.CASTER_SLIDING_BIT, LIFTED_BIT, contacts.SLIDE_PREDICTED_BIT,
            contacts.LIFT_PREDICTED_BIT) == (1, 2, 4, 8, 16)
    assert lookahead.SLIDE_PREDICTED_BIT == Mode.SLIDE_PREDICTED and lookahead.LIFT_PREDICTED_BIT == Mode.LIFT_PREDICTED
    assert contacts.STATE_BITS == Mode.REAR_SLIDING | Mode.CASTER_SLIDING | Mode.LIFTED


def test_a_state_reports_the_bits_of_its_contacts_and_loads():
    """Bits from the sticking flags of the two lateral contacts and the sign of the normal forces, read at
    their named offsets; ``WalkerState.mode`` holds the lateral ones only."""
    model = WalkerModel(WalkerParams.from_yaml(REPO / 'config' / 'walker.yaml'))
    packed = model.initial_state().packed.copy()
    L = state_layout
    packed[L.STICKING + contacts.REAR_LATERAL] = 0.0
    packed[L.NORMAL + 2] = -1.0
    state = WalkerState(packed)
    assert slip_mode_byte(state) == Mode.REAR_SLIDING | Mode.LIFTED
    assert state.mode == Mode.REAR_SLIDING and state.lifted
    assert np.array_equal(state.lam, packed[L.FORCES:L.FORCES + 2])
