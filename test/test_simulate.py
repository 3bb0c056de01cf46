"""The ``simulate`` command runs the demo scenario through the core and shows each contact mode."""
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from walker_dynamics.model import WalkerModel, WalkerParams
from walker_dynamics.scenario import Scenario
from walker_dynamics.tools.demo import simulate

pytestmark = pytest.mark.usefixtures('compiled_kernels')

CONFIG = Path(__file__).resolve().parents[1] / 'config'


def test_demo_scenario_on_the_wet_floor_walks_turns_slides_and_lifts():
    model = WalkerModel(WalkerParams.from_yaml(CONFIG / 'walker.yaml', CONFIG / 'wet_floor.yaml'))
    rows = list(simulate.rows(model, Scenario.from_yaml(CONFIG / 'scenarios' / 'demo.yaml'), 0.005))
    column = {name: i for i, name in enumerate(simulate.COLUMNS)}
    speeds = [r[column['v_forward']] for r in rows]
    assert 0.8 < max(speeds) < 1.6                             # walking pace, m/s
    yaws = [r[column['yaw']] for r in rows if r[0] < 8.5]
    assert max(yaws) > 0.3 and min(yaws[len(yaws) // 2:]) < max(yaws) - 0.3   # turned left, then right
    flags = [r[column['slip_mode']] for r in rows]
    assert any(f & 1 for f in flags) and any(f & 4 for f in flags)   # rear slid; a wheel lifted
    assert flags[-1] == 0


def test_cli_prints_a_table_and_rejects_a_bad_parameter(tmp_path):
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.demo.simulate', '--every', '0.5'],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and 'lifted' in done.stdout
    data = yaml.safe_load((CONFIG / 'walker.yaml').read_text())
    data['model_node']['ros__parameters']['model']['L_c'] = -0.04
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(data))
    done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.demo.simulate', '--params', str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "'L_c'" in done.stderr


def test_an_unusable_parameters_file_is_one_line_and_exit_2(tmp_path):
    """A missing file or one without a model_node section: before, from_yaml's reader turned a missing
    file into ParamsFileError, which simulate let through as a traceback."""
    (tmp_path / 'other.yaml').write_text('can_driver_node:\n  ros__parameters: {}\n')
    for name, message in (('missing.yaml', 'cannot read it'), ('other.yaml', 'has no model_node section')):
        done = subprocess.run([sys.executable, '-m', 'walker_dynamics.tools.demo.simulate', '--params',
                               str(tmp_path / name)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and message in done.stderr and len(done.stderr.splitlines()) == 1, done.stderr
