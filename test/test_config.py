"""The config tree: YAML (plain and ROS form), presets, validation that names the parameter."""
import pytest

from anyvisloc_ros.config import ConfigError, build_config, describe, flatten, load_yaml, unflatten


def test_defaults_are_the_papers_ransac():
    cfg = build_config()
    assert (cfg.localizer.ransac_reproj_px, cfg.localizer.ransac_iterations,
            cfg.localizer.ransac_confidence) == (8.0, 2000, 0.999)


def test_preset_then_layers_override():
    cfg = build_config({'localizer': {'top_n': 3}}, preset='accurate')
    assert cfg.localizer.refine_matcher == 'lighterglue' and cfg.localizer.top_n == 3


@pytest.mark.parametrize('layer,name', [
    ({'localizer': {'top_n': 0}}, 'localizer.top_n'),
    ({'localizer': {'geometry': 'warp'}}, 'localizer.geometry'),
    ({'localizer': {'gates': {'min_inliers': 'many'}}}, 'localizer.gates.min_inliers'),
    ({'localizer': {'no_such': 1}}, 'localizer.no_such'),
    ({'gallery': {'altitude_min_m': 500.0}}, 'gallery.altitude_min_m'),
    ({'localizer': {'extractor': 'orb', 'matcher': 'lighterglue'}}, 'localizer.matcher'),
    ({'localizer': {'ransac_confidence': float('nan')}}, 'localizer.ransac_confidence'),
    ({'localizer': {'max_sigma_m': float('inf')}}, 'localizer.max_sigma_m'),
    ({'localizer': {'top_k': 100.5}}, 'localizer.top_k'),
    ({'gallery': {'cache_local_features': 'maybe'}}, 'gallery.cache_local_features'),
])
def test_invalid_values_name_the_parameter(layer, name):
    with pytest.raises(ConfigError, match=f"'{name}'"):
        build_config(layer)


def test_one_validator_for_config_leaves_and_node_parameters():
    from anyvisloc_ros.config import Config, coerce, field_meta
    typ, meta = field_meta(Config)['localizer.top_n']
    assert typ is int and meta['min'] == 1 and meta['max'] == 100
    assert coerce(7.0, typ, 'localizer.top_n', meta) == 7                       # an integral float
    assert build_config({'gallery': {'overlap': 0, 'cache_local_features': 'no'}}).gallery.overlap == 0.0
    assert coerce([1, 2, 3], list, 'm', {'length': 3}) == [1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match="parameter 'localizer.top_n': 101 is above the maximum 100"):
        coerce(101, typ, 'localizer.top_n', meta)
    with pytest.raises(ConfigError, match="parameter 'm': expected 3 numbers, got 2"):
        coerce([1.0, 2.0], list, 'm', {'length': 3})


def test_ros_form_yaml_and_flat_round_trip(tmp_path):
    p = tmp_path / 'loc.yaml'
    p.write_text("localizer:\n  ros__parameters:\n    localizer.top_n: 7\n    localizer.gates.min_inliers: 40\n"
                 "    models.provider: cuda\n")
    cfg = build_config(load_yaml(p))
    assert cfg.localizer.top_n == 7 and cfg.localizer.gates.min_inliers == 40 and cfg.models.provider == 'cuda'
    flat = flatten(cfg)
    assert build_config(unflatten(flat)) == cfg
    docs = describe()
    assert set(docs) == set(flat) and all(docs.values())


def test_plain_yaml(tmp_path):
    p = tmp_path / 'c.yaml'
    p.write_text("localizer:\n  strategy: top1\n")
    assert build_config(load_yaml(p)).localizer.strategy == 'top1'
    p.write_text("- not a mapping\n")
    with pytest.raises(ConfigError, match='mapping'):
        load_yaml(p)


def test_readme_documents_every_parameter():
    """The README's parameter tables must name every declared ROS parameter (no drift)."""
    from pathlib import Path

    from anyvisloc_ros.config import Config
    readme = (Path(__file__).resolve().parents[1] / 'README.md').read_text()
    names = set(flatten(Config()))
    from anyvisloc_ros.nodes.gallery_node import GALLERY_PARAMS
    from anyvisloc_ros.nodes.localizer_node import LOCALIZER_PARAMS
    names |= {p.name for p in GALLERY_PARAMS + LOCALIZER_PARAMS}
    missing = sorted(n for n in names if f"`{n}`" not in readme)
    assert not missing, f"README.md does not document: {missing}"


def test_config_files_carry_every_leaf():
    """config/*.yaml list every config-tree leaf with its default (the nodes' documented defaults)."""
    from pathlib import Path

    from anyvisloc_ros.config import Config
    flat = flatten(Config())
    for name in ('localizer.yaml', 'gallery.yaml'):
        path = Path(__file__).resolve().parents[1] / 'config' / name
        tree = {k: v for k, v in load_yaml(path).items() if k in ('models', 'gallery', 'localizer')}
        loaded = flatten(build_config(tree))
        text = path.read_text()
        missing = [k for k in flat if f"    {k}:" not in text]
        assert not missing, f"{name} lacks {missing}"
        if name == 'localizer.yaml':
            assert loaded == flat, {k: (loaded[k], flat[k]) for k in flat if loaded[k] != flat[k]}
