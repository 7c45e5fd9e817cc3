"""Node parameters: the one validator, read-only ranged declarations, the shipped YAML files."""
import math
import py_compile
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter

from anyvisloc_ros.config import ConfigError, build_config, coerce, load_yaml
from anyvisloc_ros.nodes.gallery_node import GALLERY_PARAMS
from anyvisloc_ros.nodes.localizer_node import LOCALIZER_PARAMS
from anyvisloc_ros.nodes.params import NodeParam, declare_all, read_all

REPO = Path(__file__).resolve().parents[1]


def _check(p: NodeParam, value):
    return coerce(value, p.type, p.name, p.meta)


def test_node_param_coercion():
    assert _check(NodeParam('a', 0.05, ''), 1) == 1.0
    assert math.isnan(_check(NodeParam('n', float('nan'), '', allow_nan=True), float('nan')))
    assert _check(NodeParam('m', [0.0, 0.0, 0.0], '', length=3), [1, 2, 3]) == [1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match="'a'"):
        _check(NodeParam('a', 0.05, ''), 'x')
    with pytest.raises(ConfigError, match="'a'.*expected float"):
        _check(NodeParam('a', 0.05, ''), float('inf'))
    with pytest.raises(ConfigError, match="'n'.*expected float"):
        _check(NodeParam('n', 0.0, ''), float('nan'))
    with pytest.raises(ConfigError, match="'t'.*one of"):
        _check(NodeParam('t', 'raw', '', choices=('raw', 'compressed')), 'jpeg')
    with pytest.raises(ConfigError, match='3 numbers'):
        _check(NodeParam('m', [0.0, 0.0, 0.0], '', length=3), [1.0, 2.0])
    with pytest.raises(ConfigError, match='list of finite numbers'):
        _check(NodeParam('m', [0.0, 0.0, 0.0], '', length=3), [1.0, float('nan'), 2.0])
    with pytest.raises(ConfigError, match='minimum'):
        _check(NodeParam('s', 0.05, '', lo=0.0), -1.0)
    with pytest.raises(ConfigError, match="altitude_type.*'range' is not one of \\['datum', 'agl'\\]"):
        _check(next(p for p in LOCALIZER_PARAMS if p.name == 'altitude_type'), 'range')


def test_config_files_are_complete_and_valid():
    def flat(d, prefix=''):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    for name, specs in (('gallery', GALLERY_PARAMS), ('localizer', LOCALIZER_PARAMS)):
        path = REPO / 'config' / f'{name}.yaml'
        tree = load_yaml(path)
        build_config({k: v for k, v in tree.items() if k in ('models', 'gallery', 'localizer')})
        params = flat(next(iter(yaml.safe_load(path.read_text()).values()))['ros__parameters'])
        own = {p.name for p in specs}
        tree_keys = {k for k in params if k.split('.')[0] in ('models', 'gallery', 'localizer')}
        assert set(params) == own | tree_keys, f"{path}: unknown keys {set(params) - own - tree_keys}"
        for p in specs:                   # every node parameter is in the file, with its default
            assert p.name in params, f"{path}: {p.name} missing"
            default = list(p.default) if isinstance(p.default, tuple) else p.default
            assert _check(p, params[p.name]) == default or (p.allow_nan and math.isnan(params[p.name])), p.name
        assert '#' in path.read_text()


def test_launch_file_compiles(tmp_path):
    # cfile: keep the byte code out of the source tree.
    py_compile.compile(str(REPO / 'launch' / 'anyvisloc.launch.py'), cfile=str(tmp_path / 'launch.pyc'), doraise=True)


@pytest.fixture
def ros_context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def test_parameters_are_read_only_with_the_configs_ranges(ros_context):
    node = rclpy.create_node('params_test', context=ros_context,
                             parameter_overrides=[Parameter('gallery.overlap', value=0)])
    try:
        declare_all(node, LOCALIZER_PARAMS)
        cfg, own = read_all(node, LOCALIZER_PARAMS)
        assert cfg.gallery.overlap == 0.0 and own['altitude_type'] == 'datum'   # int 0 coerced to a float
        top_n = node.describe_parameter('localizer.top_n')
        assert top_n.read_only and [(r.from_value, r.to_value) for r in top_n.integer_range] == [(1, 100)]
        overlap = node.describe_parameter('gallery.overlap')
        assert [(r.from_value, r.to_value) for r in overlap.floating_point_range] == [(0.0, 0.9)]
        assert node.describe_parameter('sync_tolerance_s').floating_point_range[0].from_value == 0.0
        # NaN means "unknown" here, and NaN is in no range: the parameter carries none.
        assert not node.describe_parameter('anchor.geoid_undulation').floating_point_range
        for name, value in (('localizer.top_n', 7), ('sync_tolerance_s', 0.1), ('altitude_type', 'agl')):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and 'read-only' in result.reason, name
        assert node.get_parameter('localizer.top_n').value == 5
    finally:
        node.destroy_node()


def test_out_of_range_override_is_a_config_error(ros_context):
    node = rclpy.create_node('params_bad', context=ros_context,
                             parameter_overrides=[Parameter('localizer.top_n', value=0)])
    try:
        with pytest.raises(ConfigError, match="parameter 'localizer.top_n': 0 is below the minimum 1"):
            declare_all(node, LOCALIZER_PARAMS)
    finally:
        node.destroy_node()
