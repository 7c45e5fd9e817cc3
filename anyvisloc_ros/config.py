"""The one config tree.  Loaded from YAML (CLI tools) and from ROS parameters (nodes) alike.

Every leaf is a dataclass field whose ``metadata['doc']`` is its description; the nodes declare
each leaf as a ROS parameter named by its dotted path (``localizer.top_n``) with that text as the
descriptor, so YAML keys, ROS parameter names and this file never drift apart.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from anyvisloc_ros import catalog
from anyvisloc_ros.errors import ConfigError


def _f(default, doc: str, choices=None, lo=None, hi=None):
    meta = {'doc': doc}
    if choices is not None:
        meta['choices'] = tuple(choices)
    if lo is not None:
        meta['min'] = lo
    if hi is not None:
        meta['max'] = hi
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class ModelsConfig:
    models_dir: str = _f('', "Folder holding manifest.json and the ONNX files ('' = $ANYVISLOC_MODELS or <repo>/models).")
    provider: str = _f('cpu', "onnxruntime execution provider; falls back to cpu with a warning when missing.",
                       choices=('cpu', 'cuda', 'tensorrt'))
    threads: int = _f(0, "onnxruntime intra-op threads (0 = onnxruntime's default).", lo=0)
    spin: bool = _f(False, "Let onnxruntime's CPU threads busy-wait between runs (onnxruntime's default). Off: "
                    "the matching that runs between the models gets the cores (docs/benchmarks.md).")
    flush_denormals: bool = _f(True, "Run onnxruntime with denormal floats flushed to zero (FTZ/DAZ). The "
                               "attention softmaxes underflow into denormals, which x86 cores compute many "
                               "times slower; the matches do not change (docs/benchmarks.md, Denormals).")


@dataclass
class GalleryConfig:
    descriptor: str = _f('effnet_lite0_gem', "Global descriptor: a manifest 'global' model name, or 'vlad'.")
    altitude_min_m: float = _f(30.0, "Lowest flight height above ground the tiling must cover.", lo=1.0)
    altitude_max_m: float = _f(300.0, "Highest flight height above ground the tiling must cover.", lo=1.0)
    hfov_deg: float = _f(70.0, "Horizontal field of view assumed when sizing tiles.", lo=5.0, hi=170.0)
    overlap: float = _f(0.5, "Fractional overlap between neighbouring tiles of one level.", lo=0.0, hi=0.9)
    scale_step: float = _f(2 ** 0.5, "Ratio between successive tile ground sizes.", lo=1.1, hi=4.0)
    tile_px: int = _f(512, "Tile image size in pixels for local features (square).", lo=128, hi=2048)
    max_levels: int = _f(8, "Upper bound on the number of tile sizes.", lo=1, hi=16)
    cache_local_features: bool = _f(True, "Extract and cache local features for every tile.")
    cache_dir: str = _f('', "Gallery cache folder ('' = <scene>/.anyvisloc_cache or the user cache dir).")


@dataclass
class GateConfig:
    min_inliers: int = _f(35, "Fewest PnP inliers for a FIX.", lo=4)
    min_inlier_ratio: float = _f(0.10, "Fewest inliers / matches for a FIX.", lo=0.0, hi=1.0)
    max_reproj_rms_px: float = _f(5.0, "Largest inlier reprojection RMS (raw pixels) for a FIX.", lo=0.1)
    max_attitude_error_deg: float = _f(10.0, "Largest angle between PnP and IMU camera attitude.", lo=0.1, hi=180.0)
    max_altitude_error_m: float = _f(15.0, "Largest PnP-vs-prior altitude difference (plus 10 % of height).", lo=0.1)
    max_speed_mps: float = _f(40.0, "Largest speed implied by the jump from the last fix.", lo=0.1)
    ambiguity_ratio: float = _f(0.5, "NO_FIX when a distant runner-up has at least this share of the best inliers.",
                                lo=0.0, hi=1.0)
    ambiguity_distance_m: float = _f(20.0, "Runner-ups closer than this to the best are not ambiguous.", lo=0.0)
    max_sigma_m: float = _f(15.0, "Largest 1-sigma horizontal uncertainty for a FIX.", lo=0.01)
    prior_sigmas: float = _f(3.0, "Split attitude gate (heading_sigma_deg or tilt_sigma_deg > 0): the heading "
                             "and the tilt may each differ by max_attitude_error_deg plus this many sigmas of the "
                             "prior's declared heading or tilt uncertainty.", lo=0.0, hi=5.0)


@dataclass
class TrackingConfig:
    enabled: bool = _f(True, "Track the fixes: search near the predicted position (constant velocity, or the "
                       "odometry prior), globally when the track is lost; estimate the heading bias (the nodes; "
                       "the offline evaluation of independent samples never tracks).")
    max_misses: int = _f(5, "NO_FIX frames in a row after which the track is lost (global search).", lo=1)
    max_sigma_m: float = _f(100.0, "The track is lost when the predicted 1-sigma position error exceeds this.",
                            lo=1.0)
    confirm_fixes: int = _f(3, "Fixes in a row, the first from a global search, before a track is 'tracking'.",
                            lo=1, hi=100)
    jump_sigmas: float = _f(5.0, "A fix further than this many sigmas from the track's prediction (both covariances) "
                            "loses the track and starts a new one at it: a kidnap is reported as a loss (0 = "
                            "never).", lo=0.0)
    speed_sigma_mps: float = _f(15.0, "1-sigma of the speed before a track has measured it.", lo=0.1)
    accel_sigma_mps2: float = _f(2.0, "1-sigma of the acceleration the constant-velocity model allows.", lo=0.0)
    estimate_heading_bias: bool = _f(True, "Estimate the attitude prior's heading bias from the fixes and "
                                     "correct the heading with it.")
    heading_noise_deg: float = _f(2.0, "1-sigma of one fix's heading-bias measurement (PnP yaw minus Imu yaw).",
                                  lo=0.01, hi=90.0)
    heading_drift_deg_s: float = _f(0.05, "1-sigma drift of the heading bias per second.", lo=0.0)
    heading_bias_warn_deg: float = _f(10.0, "The tracking status WARNs that the compass needs calibrating when the "
                                      "estimated heading bias is larger than this.", lo=0.0, hi=180.0)


@dataclass
class LocalizerConfig:
    geometry: str = _f('rectify', "Query geometry: 'rectify' (ground-plane homography, ours) or 'baseline' (paper).",
                       choices=('rectify', 'baseline'))
    view_extent: str = _f('tile', "rectify: a tile-sized square around the optical axis ('tile') or the whole "
                          "clipped footprint ('footprint').", choices=('tile', 'footprint'))
    prior: str = _f('yp', "Attitude prior used: yaw+pitch, pitch only, or none.", choices=('yp', 'p', 'unknown'))
    strategy: str = _f('topn', "Candidate choice: top1, topn (re-rank by inliers), all, or none (direct search).",
                       choices=('top1', 'topn', 'all', 'none'))
    top_n: int = _f(5, "Candidates matched for 'topn'.", lo=1, hi=100)
    shortlist: int = _f(100, "rectify + topn: retrieved tiles screened by a cheap 2D-agreement check (MNN on the "
                            "strongest keypoints); the top_n best-agreeing are matched in full (0 = off: the "
                            "top_n retrieved are).", lo=0, hi=2000)
    shortlist_keypoints: int = _f(256, "Keypoints per image in the shortlist screen.", lo=32, hi=8192)
    extractor: str = _f('xfeat', f"Local features: {', '.join(catalog.EXTRACTORS)}.", choices=catalog.EXTRACTORS)
    matcher: str = _f('mnn', f"Matcher: {catalog.matcher_doc()}.", choices=tuple(catalog.MATCHERS))
    refine_matcher: str = _f('', "Stronger matcher re-run on the best candidates only ('' = none).",
                             choices=('', *catalog.REFINE_MATCHERS))
    refine_top: int = _f(2, "Candidates re-matched with refine_matcher.", lo=1, hi=20)
    refine_skip_inliers: int = _f(0, "No refine when the best candidate already has this many PnP inliers (0 = always "
                                  "refine; at 500 it cost sub-metre fixes on the towns, docs/benchmarks.md).",
                                  lo=0, hi=100000)
    refine_covisible_margin: float = _f(0.0, "Refine with only the keypoints the candidate's pose says are co-visible, "
                                        "each frame widened by this share of its side (0 = all keypoints).",
                                        lo=0.0, hi=2.0)
    refine_union: bool = _f(False, "Solve the refined candidate on its primary inliers and the refine matches together.")
    top_k: int = _f(2048, "Keypoints per image.", lo=64, hi=8192)
    query_max_px: int = _f(640, "Longest side of the rectified query.", lo=128, hi=4096)
    max_gsd_degradation: float = _f(4.0, "Clip the rectified view where the ground resolution is this much worse.",
                                    lo=1.0, hi=20.0)
    search_radius_m: float = _f(0.0, "With a position prior, search tiles within this radius (0 = from its sigma).",
                                lo=0.0)
    verify_2d: bool = _f(True, "rectify: skip PnP for candidates whose matches agree on no 2D similarity.")
    overlap_solve_ratio: float = _f(0.0, "A candidate whose tile overlaps a better-agreeing one that already has "
                                    "a pose gets PnP only if its 2D agreement is at least this share of that "
                                    "one's (0 = always; the ambiguity gate ignores such rivals).", lo=0.0, hi=1.0)
    pnp: str = _f('p3p', "Minimal solver inside RANSAC.", choices=('p3p', 'ap3p', 'epnp'))
    ransac_reproj_px: float = _f(8.0, "RANSAC reprojection threshold, raw pixels (paper: 8).", lo=0.1)
    ransac_iterations: int = _f(2000, "RANSAC iterations (paper: 2000).", lo=10)
    ransac_confidence: float = _f(0.999, "RANSAC confidence (paper: 0.999).", lo=0.5, hi=0.999999)
    refine: str = _f('sqpnp', "Refit on the inliers: sqpnp, lm or none.", choices=('sqpnp', 'lm', 'none'))
    covariance_scale: float = _f(1.0, "Inflation of the Jacobian covariance, calibrated by NEES (docs).", lo=0.01)
    sigma_floor_m: float = _f(0.5, "Floor on the horizontal 1-sigma (DSM and map georeferencing error).", lo=0.0)
    sigma_gsd_px: float = _f(2.5, "Horizontal 1-sigma added in view pixels (matching error scales with the GSD).",
                             lo=0.0)
    sigma_dsm_fraction: float = _f(0.2, "Horizontal 1-sigma added per metre of DSM cell size (a coarse DSM "
                                          "misplaces roof and tree heights; calibrated on a 30 m satellite DSM).",
                                   lo=0.0)
    tilt_prior_sigma_deg: float = _f(1.0, "1-sigma of the IMU's tilt (its gravity direction) as a prior in the chosen "
                                          "pose's refit; 0 = no prior (docs).", lo=0.0, hi=10.0)
    tilt_prior_n_eff: float = _f(50.0, "The inliers weigh as this many independent ones against the tilt prior.",
                                 lo=1.0)
    sigma_query_px: float = _f(3.0, "Horizontal 1-sigma added in camera pixels at the inliers' median depth "
                                    "(the image's own ground footprint; calibrated on dev seed 2001, docs).", lo=0.0)
    heading_sigma_deg: float = _f(0.0, "Declared 1-sigma of the attitude prior's heading (e.g. a magnetometer "
                                  "5-30 deg off); > 0 splits the attitude gate into a tilt check and a heading "
                                  "check that allows for it (0 = one combined gate).", lo=0.0, hi=90.0)
    heading_search_sigma_deg: float = _f(15.0, "Prior 'yp': with a heading 1-sigma (heading_sigma_deg, or the "
                                         "prior's own) of at least this, the query is also rectified at heading "
                                         "turns of heading_search_step_deg out to the heading gate's tolerance; the "
                                         "shortlist screen keeps the best heading_search_keep of them (0 = never; "
                                         "docs).", lo=0.0, hi=90.0)
    heading_search_step_deg: float = _f(30.0, "Heading step between searched hypotheses (the matchers hold about "
                                        "+-45 deg of in-plane rotation).", lo=5.0, hi=90.0)
    tilt_sigma_deg: float = _f(0.0, "Declared 1-sigma of the attitude prior's tilt (a gimbal angle that is not "
                               "reported, a badly levelled AHRS); > 0 splits the attitude gate and lets the tilt "
                               "check allow for it, weakens the tilt-prior refit to it, and from "
                               "tilt_search_sigma_deg on searches tilt hypotheses (0 = the tilt is good to a few "
                               "degrees).", lo=0.0, hi=45.0)
    tilt_search_sigma_deg: float = _f(5.0, "With a tilt 1-sigma (tilt_sigma_deg) of at least this, the query is "
                                      "also rectified at tilts tilt_search_step_deg apart out to the tilt check's "
                                      "tolerance, ranked with the heading hypotheses by the shortlist screen "
                                      "(0 = never; docs).", lo=0.0, hi=45.0)
    tilt_search_step_deg: float = _f(20.0, "Tilt step between searched hypotheses (XFeat + MNN found right poses "
                                     "from views rectified 10-25 deg off in tilt, docs).", lo=5.0, hi=45.0)
    search_sigmas: float = _f(2.0, "Searched heading and tilt hypotheses span max_attitude_error_deg plus this many "
                              "sigmas of the declared uncertainty (never more than gates.prior_sigmas: the search "
                              "never tries what the gate would refuse).", lo=0.0, hi=5.0)
    search_max_hypotheses: int = _f(16, "Most attitude hypotheses searched in a frame (heading turns crossed with "
                                    "tilts, the nearest kept; one axis alone never needs more than 12).", lo=1,
                                    hi=100)
    heading_search_keep: int = _f(2, "Searched attitude hypotheses (heading and tilt) kept for full matching and "
                                  "PnP.", lo=1, hi=12)
    rerectify_deg: float = _f(0.0, "Re-rectify the query with the best candidate's PnP attitude when that is this "
                              "far from the attitude its view was rectified with, and match its tile again; kept "
                              "only when the inliers grow (0 = never; 5 measured no change on the dev town, docs).",
                              lo=0.0, hi=90.0)
    gates: GateConfig = field(default_factory=GateConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)


@dataclass
class Config:
    models: ModelsConfig = field(default_factory=ModelsConfig)
    gallery: GalleryConfig = field(default_factory=GalleryConfig)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)


#: Documented presets: 'fast' meets the latency targets, 'accurate' the accuracy ones.
PRESETS: dict[str, dict] = {
    'fast': {'localizer': {'extractor': 'xfeat', 'matcher': 'mnn', 'top_k': 2048, 'query_max_px': 640,
                           'top_n': 5, 'shortlist': 100, 'overlap_solve_ratio': 0.8}},
    # The screen covers the whole tile level (up to 2000 tiles): about 1 s more at low altitude.
    # LighterGlue on the co-visible keypoints of MNN's winner, every frame, solved together with
    # MNN's inliers; same-place tiles deferred as in 'fast' (docs/benchmarks.md, The accurate
    # preset under 600 ms).
    'accurate': {'localizer': {'extractor': 'xfeat', 'matcher': 'mnn', 'refine_matcher': 'lighterglue',
                               'refine_top': 1, 'refine_union': True, 'refine_covisible_margin': 0.1,
                               'top_k': 2048, 'query_max_px': 640,
                               'top_n': 10, 'shortlist': 2000, 'overlap_solve_ratio': 0.8}},
    # LighterGlue on every one of the top-5 candidates: the slow upper bound of 'accurate'.
    'accurate-full': {'localizer': {'extractor': 'xfeat', 'matcher': 'lighterglue', 'top_k': 2048,
                                    'query_max_px': 640, 'top_n': 5}},
    'sift': {'localizer': {'extractor': 'sift', 'matcher': 'ratio', 'top_k': 4096}},
}


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def coerce(value, typ, name: str, meta: dict):
    """``value`` as ``typ`` (bool, int, float, str, or a list of floats), checked against ``meta``
    (``choices``, ``min``, ``max``, ``length`` of a list, ``allow_nan`` for a float meaning
    "unknown").  The one validator of config leaves and node parameters alike; raises ConfigError
    naming the parameter."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        typ = next(a for a in typing.get_args(typ) if a is not type(None))
    typ = typing.get_origin(typ) or typ
    try:
        if typ is bool:
            if isinstance(value, str):
                if value.lower() not in ('true', 'false', '1', '0', 'yes', 'no'):
                    raise ValueError
                value = value.lower() in ('true', '1', 'yes')
            elif not isinstance(value, (bool, int)):
                raise ValueError
            value = bool(value)
        elif typ is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            value = int(value)
        elif typ is float:
            value = _finite(value, meta.get('allow_nan', False))
        elif typ is str:
            if not isinstance(value, (str, Path)):
                raise ValueError
            value = str(value)
        elif typ in (list, tuple):
            if isinstance(value, (str, bytes)):
                raise ValueError
            value = [_finite(v, False) for v in value]
    except (TypeError, ValueError):
        expected = 'a list of finite numbers' if typ in (list, tuple) else typ.__name__
        raise ConfigError(f"parameter '{name}': expected {expected}, got {value!r}") from None
    if 'length' in meta and len(value) != meta['length']:
        raise ConfigError(f"parameter '{name}': expected {meta['length']} numbers, got {len(value)}")
    if 'choices' in meta and value not in meta['choices']:
        raise ConfigError(f"parameter '{name}': {value!r} is not one of {list(meta['choices'])}")
    if 'min' in meta and value == value and value < meta['min']:
        raise ConfigError(f"parameter '{name}': {value!r} is below the minimum {meta['min']}")
    if 'max' in meta and value == value and value > meta['max']:
        raise ConfigError(f"parameter '{name}': {value!r} is above the maximum {meta['max']}")
    return value


def _finite(value, allow_nan: bool) -> float:
    if isinstance(value, bool):
        raise ValueError
    value = float(value)
    if math.isinf(value) or (math.isnan(value) and not allow_nan):
        raise ValueError
    return value


def field_meta(cls) -> dict[str, tuple[type, dict]]:
    """Dotted leaf names -> (type, metadata) of a config dataclass tree (for ROS descriptors)."""
    out: dict[str, tuple[type, dict]] = {}
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            out.update({f"{f.name}.{k}": v for k, v in field_meta(t).items()})
        else:
            out[f.name] = (t, dict(f.metadata))
    return out


def _apply(obj, data: dict, prefix: str):
    if not isinstance(data, dict):
        raise ConfigError(f"parameter '{prefix.rstrip('.') or '<root>'}': expected a mapping, got {data!r}")
    hints = _hints(type(obj))
    names = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in data.items():
        name = prefix + key
        if key not in names:
            raise ConfigError(f"parameter '{name}': unknown (valid: {sorted(names)})")
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur):
            _apply(cur, value, name + '.')
        else:
            setattr(obj, key, coerce(value, hints[key], name, names[key].metadata))


def _check_cross(cfg: Config):
    g = cfg.gallery
    if g.altitude_min_m > g.altitude_max_m:
        raise ConfigError("parameter 'gallery.altitude_min_m': must not exceed gallery.altitude_max_m")
    pairs = {name: m.takes for name, m in catalog.MATCHERS.items()}
    loc = cfg.localizer
    if loc.refine_matcher and loc.extractor not in pairs[loc.refine_matcher]:
        raise ConfigError(f"parameter 'localizer.refine_matcher': {loc.refine_matcher!r} cannot match "
                          f"{loc.extractor!r} features (it takes {list(pairs[loc.refine_matcher])})")
    if loc.extractor not in pairs[loc.matcher]:
        raise ConfigError(f"parameter 'localizer.matcher': {loc.matcher!r} cannot match {loc.extractor!r} features "
                          f"(it takes {list(pairs[loc.matcher])})")


def build_config(*layers: dict, preset: str | None = None) -> Config:
    """Defaults, then the preset, then each layer (nested dicts) in order; validated."""
    cfg = Config()
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"preset {preset!r} is unknown (valid: {sorted(PRESETS)})")
        _apply(cfg, PRESETS[preset], '')
    for layer in layers:
        if layer:
            _apply(cfg, layer, '')
    _check_cross(cfg)
    return cfg


def load_yaml(path) -> dict:
    """A YAML file in either plain form or ROS form (``<node>: ros__parameters: {...}``)."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"config file {path}: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: top level must be a mapping")
    merged: dict = {}
    ros_form = False
    for value in data.values():
        if isinstance(value, dict) and 'ros__parameters' in value:
            ros_form = True
            merged.update(unflatten(value['ros__parameters']))
    return merged if ros_form else data


def flatten(obj, prefix: str = '') -> dict[str, object]:
    """Dotted leaf names -> values (the ROS parameter view of the tree)."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out.update(flatten(v, prefix + f.name + '.'))
        else:
            out[prefix + f.name] = v
    return out


def describe(obj=None, prefix: str = '') -> dict[str, str]:
    """Dotted leaf names -> description, for ROS ParameterDescriptors and the README."""
    obj = obj or Config()
    out: dict[str, str] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out.update(describe(v, prefix + f.name + '.'))
        else:
            out[prefix + f.name] = f.metadata.get('doc', '')
    return out


def unflatten(flat: dict) -> dict:
    out: dict = {}
    for key, value in flat.items():
        node = out
        parts = key.split('.')
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        if isinstance(value, dict):
            node.setdefault(parts[-1], {}).update(unflatten(value))
        else:
            node[parts[-1]] = value
    return out


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)
