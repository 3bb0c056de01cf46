"""One parameter vocabulary: each node's Specs are the one source of its
declaration, validation, ``--help`` and docs table; one parameters file (with a ``/**`` section)
reads the same in model_node (rclpy's own parsing of ``--params-file``) and in ``offline``."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import rclpy
import yaml

from walker_dynamics.interface.can_parameters import DRIVER_PARAMETERS, EMULATOR_PARAMETERS
from walker_dynamics.interface.model_parameters import PARAMETERS, shipped_parameters
from walker_dynamics.nodes import can_driver_node, emulated_driver, loadcell_emulator, model_node
from walker_dynamics.parameters import ParameterError, Spec, read_params_files
from walker_dynamics.tools import parameter_docs
from walker_dynamics.tools.offline.offline_run import load_settings

REPO = Path(__file__).absolute().parent.parent
MODEL_SPECS = list(PARAMETERS.values())
MAINS = {'model_node': (model_node.main, MODEL_SPECS), 'can_driver_node': (can_driver_node.main, DRIVER_PARAMETERS),
         'loadcell_emulator': (loadcell_emulator.main, EMULATOR_PARAMETERS),
         'can_driver_with_emulator': (emulated_driver.main, list({spec.name: spec for spec in (
             *EMULATOR_PARAMETERS, *DRIVER_PARAMETERS)}.values()))}


def help_lines(main, capsys) -> dict[str, str]:
    """name -> its line in ``main --help``."""
    with pytest.raises(SystemExit) as done:
        main(['--help'])
    assert done.value.code == 0
    return {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.startswith('  ')}


@pytest.mark.parametrize('node', MAINS)
def test_help_lists_every_spec_with_its_unit_range_default_and_whether_it_is_live(node, capsys):
    main, specs = MAINS[node]
    lines = help_lines(main, capsys)
    shipped = shipped_parameters()[1]
    for spec in specs:
        line = lines[spec.name]
        assert spec.description in line and (spec.unit == '' or f'  {spec.unit}, ' in line), line
        assert (f'range {spec.range}' in line) == bool(spec.range), line
        default = spec.default if spec.default is not None else shipped.get(spec.name)
        assert line.endswith(f'(default: {"unset" if default is None else repr(default)})'), line
        assert ('(read-only)' in line) != spec.live, line


@pytest.mark.parametrize('node', parameter_docs.tables())
def test_the_docs_tables_are_the_specs(node):
    """Every Spec is a row of its docs table with its kind, default, unit, range and live or read-only,
    and the table is exactly what the Specs generate (``python -m walker_dynamics.tools.parameter_docs``)."""
    page, specs, _ = parameter_docs.tables()[node]
    text = (REPO / 'docs' / page).read_text(encoding='utf-8')
    table = re.search(rf'<!-- parameters of {node}:.*?-->\n(.*?)\n<!-- end', text, re.DOTALL)[1]
    rows = {row.split(' | ')[0].strip('| `'): row.split(' | ') for row in table.splitlines()[2:]}
    assert list(rows) == [spec.name for spec in specs]
    for spec in specs:
        _, kind, _, unit, limits, live, meaning = rows[spec.name]
        assert kind.startswith(spec.kind) and unit == (spec.unit or '—') and limits == (spec.range or '—')
        assert live == ('live' if spec.live else 'read-only') and meaning.removesuffix(' |') == \
            spec.description.replace('|', '\\|')
    assert parameter_docs.stale(write=False) == [], 'regenerate: python -m walker_dynamics.tools.parameter_docs'


class Refused(ParameterError):
    pass


@pytest.mark.parametrize('spec, good, bad', [
    (Spec('rate_hz', 'float', 200.0, 'rate', 'Hz', '(0, 1000]'), [1000, 0.5], [0.0, 1000.5, -1, True, 'x', None]),
    (Spec('n', 'int', 3, 'count', range='[1, 10000]'), [1, 10000], [0, 10001, 2.0, False]),
    (Spec('v', 'floats', [0.0] * 2, 'variances', range='>= 0', length=2), [[0, 1.5]], [[0.0], [0, -1e-9], [0, 'a'],
                                                                                       'ab', [0, float('nan')]]),
    (Spec('c', 'floats', None, 'optional', length=1, optional=True), [None, [2.0]], [[], 3.0]),
    (Spec('s', 'str', 'a', 'name'), ['b'], ['', 3]),
    (Spec('log', 'str', '', 'file', empty=True), ['', 'x.asc'], [None, 1]),
])
def test_one_check_of_a_value_names_the_key(spec, good, bad):
    for value in good:
        assert spec.check(Refused, value) == (value if not isinstance(value, list) else [float(v) for v in value])
    for value in bad:
        with pytest.raises(Refused, match=rf"^invalid parameter '{spec.name}': "):
            spec.check(Refused, value)


WILDCARD_FILE = {
    '/**': {'ros__parameters': {'rate_hz': 100.0, 'max_force': 1300.0, 'horizon_period': 0.1}},
    'model_node': {'ros__parameters': {'max_force': 1400.0, 'model': {'mu_n': 0.3, 'k': 0.02}}},
}
"""A /** section (rate_hz, a max_force the node section overrides) and a node section (partial model)."""


@pytest.mark.ros
def test_one_parameters_file_with_a_wildcard_section_reads_the_same_in_model_node_and_offline(tmp_path):
    """model_node gets the file from rcl (``--params-file``: ``/**`` and ``model_node`` sections);
    offline reads it without rclpy (``parameters.read_params_files``): the same settings. Before, offline
    read the files one by one in file order and took 1400 N for max_force; rcl gives the node 1300 N
    (the ``/**`` section is first met in the second file, after walker.yaml's ``model_node``)."""
    base = yaml.safe_load((REPO / 'config' / 'walker.yaml').read_text(encoding='utf-8'))
    overlay = tmp_path / 'wildcard.yaml'
    overlay.write_text(yaml.safe_dump(WILDCARD_FILE), encoding='utf-8')
    files = [REPO / 'config' / 'walker.yaml', overlay]
    offline = load_settings(files)
    assert (offline.runner.rate_hz, offline.runner.max_force, offline.horizon.period) == (100.0, 1300.0, 0.1)
    assert (offline.params.mu_n, offline.params.k) == (0.3, 0.02) and 'max_force' not in base['model_node']
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', *[arg for path in files for arg in ('--params-file', str(path))]], context=context)
    try:
        node = model_node.ModelNode(context=context)
        try:
            assert node._settings == offline   # noqa: SLF001 - what configure made of the file
        finally:
            node.stop()
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


SECTIONS = {   # file -> its sections (name -> x), in file order
    'wild_then_node': {'/**': 1, 'model_node': 2}, 'node_then_wild': {'model_node': 2, '/**': 1},
    'node': {'model_node': 2}, 'wild': {'/**': 1}, 'slash_node_then_wild': {'/model_node': 3, '/**': 1},
    'all_three': {'/**': 1, '/model_node': 2, '/**/model_node': 4}, 'other': {'model_node': 5, 'another_node': 6},
}
ORDERS = [['wild_then_node'], ['node_then_wild'], ['node', 'wild'], ['wild', 'node'], ['slash_node_then_wild'],
          ['other', 'wild_then_node'], ['all_three'], ['wild', 'node_then_wild'], ['node', 'all_three', 'other']]


@pytest.mark.ros
@pytest.mark.parametrize('order', ORDERS, ids='+'.join)
def test_parameters_files_read_as_rcl_gives_them_to_a_node(order, tmp_path):
    """``read_params_files`` against rcl itself (a node given the files with ``--params-file``)."""
    for name, sections in SECTIONS.items():
        text = ''.join(f'{section}:\n  ros__parameters: {{x: {x}}}\n' for section, x in sections.items())
        (tmp_path / f'{name}.yaml').write_text(text, encoding='utf-8')
    files = [str(tmp_path / f'{name}.yaml') for name in order]
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', *[arg for path in files for arg in ('--params-file', path)]], context=context)
    try:
        node = rclpy.create_node('model_node', context=context, automatically_declare_parameters_from_overrides=True)
        given = node.get_parameter('x').value
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert read_params_files(files, 'model_node') == {'x': given}


SPEC_ONLY_RULES = {'pose_covariance_diagonal', 'twist_covariance_diagonal', 'input_qos_depth', 'output_qos_depth',
                   'diagnostics_period'}
"""model_node parameters whose range is checked by their Spec alone (no core config has the rule)."""


def outside(spec: Spec) -> list:
    """Values just outside the range of ``spec`` (each number of an array)."""
    match = re.match(r'^(?:(>=|>) *(\S+)|([(\[]) *([^,]+), *([^)\]]+?) *([)\]]))$', spec.range)
    step = 1 if spec.kind in ('int', 'ints') else 1e-9
    if match[1]:
        bound = float(match[2])
        values = [bound if match[1] == '>' else bound - step]
    else:
        low, high = float(match[4]), float(match[5])
        values = [low if match[3] == '(' else low - step, high if match[6] == ')' else high + step]
    values = [int(v) if spec.kind in ('int', 'ints') else v for v in values]
    return [[v] * spec.length for v in values] if spec.length else values


@pytest.mark.parametrize('spec', [s for s in MODEL_SPECS if s.range], ids=lambda s: s.name)
def test_the_range_of_a_spec_is_the_rule_of_the_settings_it_builds(spec, monkeypatch):
    """A value just outside a documented range is refused naming the key; and, but for the few whose
    Spec is their only rule, the core config (RunnerConfig, HorizonConfig, WalkerParams) refuses it by
    itself too: the Spec's range is what the core enforces, not a second, different rule."""
    from walker_dynamics import parameters
    from walker_dynamics.interface.model_parameters import settings_from, values_from_files
    values = values_from_files([REPO / 'config' / 'walker.yaml'])
    settings_from(values)
    for value in outside(spec):
        with pytest.raises(ParameterError, match=rf"^invalid parameter '{re.escape(spec.name)}': "):
            settings_from({**values, spec.name: value})
        with monkeypatch.context() as patch:
            patch.setattr(parameters, 'in_range', lambda text, v: True)
            if spec.name in SPEC_ONLY_RULES:
                settings_from({**values, spec.name: value})   # the list is exact: nothing else refuses it
                continue
            with pytest.raises(ParameterError, match=rf"^invalid parameter '{re.escape(spec.name)}': "):
                settings_from({**values, spec.name: value})
