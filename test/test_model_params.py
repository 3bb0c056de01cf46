"""Parameters load from the shipped YAML; every invalid value is a ValueError naming the parameter."""
import math

import pytest
import yaml

from walker_dynamics.model import InvalidParameterError, WalkerParams
from walker_dynamics.parameters import ParameterError

from model_fixtures import CONFIG


def shipped_mapping():
    with open(CONFIG, encoding='utf-8') as stream:
        return dict(yaml.safe_load(stream)['model_node']['ros__parameters']['model'])


def test_shipped_yaml_is_a_ros_parameters_file_with_every_physical_parameter():
    params = WalkerParams.from_yaml(CONFIG)
    # z1, z2 (load transfer) default to 0, so that parameter files written before them keep their meaning
    assert set(shipped_mapping()) == set(WalkerParams.required_names()) | {'z1', 'z2'}
    assert params.m == pytest.approx(params.m1 + params.m2)
    assert WalkerParams.from_mapping(shipped_mapping()) == params


INVALID = [
    ('z1', -0.1), ('z2', -0.01),
    ('m1', 0.0), ('m1', -9.0), ('m2', 0.0), ('L', 0.0), ('L_c', 0.0), ('L_c', -0.01), ('g', 0.0),
    ('mu', -0.01), ('mu_n', -0.5), ('k', -1.0), ('h', -0.1), ('x_lc', -0.2),
    ('I1', 0.3), ('I2', 1e-5), ('y_c', 0.03), ('regularization', 0.0), ('breakaway_margin', -1.0),
    ('stick_velocity', -1e-6),
]


@pytest.mark.parametrize('name, value', INVALID)
def test_out_of_range_values_name_the_parameter(name, value):
    values = shipped_mapping()
    values[name] = value
    with pytest.raises(InvalidParameterError) as error:
        WalkerParams.from_mapping(values)
    assert error.value.name == name and repr(name) in str(error.value)
    assert isinstance(error.value, ValueError)


@pytest.mark.parametrize('name', WalkerParams.names())
@pytest.mark.parametrize('value', [math.nan, math.inf, 'heavy', True, None])
def test_non_numbers_and_non_finite_values_name_the_parameter(name, value):
    values = shipped_mapping()
    values[name] = value
    with pytest.raises(InvalidParameterError, match=repr(name)):
        WalkerParams.from_mapping(values)


@pytest.mark.parametrize('name', WalkerParams.required_names())
def test_missing_parameter_is_named(name):
    values = shipped_mapping()
    del values[name]
    with pytest.raises(InvalidParameterError, match=f"'{name}'.*missing"):
        WalkerParams.from_mapping(values)


def test_unknown_parameter_is_named(tmp_path):
    data = {'model_node': {'ros__parameters': {'model': {**shipped_mapping(), 'wheel_radius': 0.1}}}}
    path = tmp_path / 'walker.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(InvalidParameterError, match="'wheel_radius'.*unknown"):
        WalkerParams.from_yaml(path)


def test_overlay_file_overrides_only_its_parameters():
    base = WalkerParams.from_yaml(CONFIG)
    wet = WalkerParams.from_yaml(CONFIG, CONFIG.parent / 'wet_floor.yaml')
    assert wet.mu_n == 0.15 and wet.mu_n < base.mu_n
    assert {n for n in WalkerParams.names() if getattr(wet, n) != getattr(base, n)} == {'mu_n'}


def test_a_wildcard_section_is_read_as_rcl_and_offline_read_it(tmp_path):
    """``/**`` applies to every node (rcl): before, from_yaml took the file's top level as the model's
    mapping and refused '/**' as an unknown parameter, while offline and model_node read it."""
    from walker_dynamics.interface.model_parameters import settings_from, values_from_files
    overlay = tmp_path / 'all_nodes.yaml'
    overlay.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'model': {'mu': 0.031, 'm1': 12.5}}}}))
    params = WalkerParams.from_yaml(CONFIG, overlay)
    assert (params.mu, params.m1) == (0.031, 12.5)
    assert params == settings_from(values_from_files([CONFIG, overlay])).params


@pytest.mark.parametrize('name', ['input_qos_depth', 'output_qos_depth'])
@pytest.mark.parametrize('value', [2**31, 2**32, 10**11])
def test_a_queue_depth_beyond_what_rmw_takes_is_refused_naming_the_bound(tmp_path, name, value):
    """Fault: a depth past a C int passed the spec and failed the node's configure or activate without
    a reason (rclpy's QoS profile refuses it); it is refused naming the largest depth that works."""
    from walker_dynamics.interface.model_parameters import MAX_QOS_DEPTH
    from walker_dynamics.tools.offline.offline_run import load_settings

    overlay = tmp_path / 'depth.yaml'
    overlay.write_text(f'model_node:\n  ros__parameters:\n    {name}: {value}\n', encoding='utf-8')
    with pytest.raises(ParameterError, match=f'{name}.*{MAX_QOS_DEPTH}'):
        load_settings([CONFIG, overlay])
    overlay.write_text(f'model_node:\n  ros__parameters:\n    {name}: {MAX_QOS_DEPTH}\n', encoding='utf-8')
    assert getattr(load_settings([CONFIG, overlay]), name) == MAX_QOS_DEPTH


def test_the_largest_queue_depth_is_the_largest_rclpy_takes():
    from rclpy.qos import QoSProfile

    from walker_dynamics.interface.model_parameters import MAX_QOS_DEPTH
    assert QoSProfile(depth=MAX_QOS_DEPTH).get_c_qos_profile().to_dict()['depth'] == MAX_QOS_DEPTH
    with pytest.raises(TypeError):
        QoSProfile(depth=MAX_QOS_DEPTH + 1).get_c_qos_profile()
