"""ROS parameters of the nodes: the whole config tree plus each node's own parameters.

Every leaf of :class:`~anyvisloc_ros.config.Config` is declared under its dotted name
(``localizer.top_n``) with its description, so ``ros2 param describe`` documents it.  The
values are then validated by :func:`~anyvisloc_ros.config.build_config`, which names the
parameter in its error.  Parameters are declared with dynamic typing so that ``overlap: 0``
in a YAML file is coerced to a float by the one validator instead of being refused by rclpy
with a less helpful message.  A parameter given in the file but declared by nobody (a typo)
is an error too: silently ignoring it would run the node with a setting the user did not ask
for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rcl_interfaces.msg import ParameterDescriptor

from anyvisloc_ros.config import Config, ConfigError, build_config, describe, flatten, unflatten

#: Parameters rclpy declares by itself, or that configure rclpy itself.
_BUILTIN_PREFIXES = ('use_sim_time', 'qos_overrides.', 'start_type_description_service')


@dataclass(frozen=True)
class NodeParam:
    """A node-specific parameter (not in the config tree).  Its type is the type of ``default``."""

    name: str
    default: object
    doc: str
    choices: tuple = ()
    lo: float | None = None
    hi: float | None = None
    allow_nan: bool = False     # NaN = "unknown" (ROS parameters have no None)
    length: int | None = None   # for list parameters


def coerce(p: NodeParam, value):
    """``value`` checked against ``p``; raises ConfigError naming the parameter."""
    d = p.default

    def bad(why):
        return ConfigError(f"parameter '{p.name}': {why}")

    if isinstance(d, bool):
        if not isinstance(value, bool):
            raise bad(f"expected true or false, got {value!r}")
    elif isinstance(d, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad(f"expected an integer, got {value!r}")
    elif isinstance(d, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad(f"expected a number, got {value!r}")
        value = float(value)
        if math.isnan(value) and not p.allow_nan:
            raise bad("must not be NaN")
        if math.isinf(value):
            raise bad("must be finite")
    elif isinstance(d, str):
        if not isinstance(value, str):
            raise bad(f"expected a string, got {value!r}")
    elif isinstance(d, (list, tuple)):
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                           for v in value):
            raise bad(f"expected a list of numbers, got {value!r}")
        value = [float(v) for v in value]
        if p.length is not None and len(value) != p.length:
            raise bad(f"expected {p.length} numbers, got {len(value)}")
        if not all(math.isfinite(v) for v in value):
            raise bad("values must be finite")
    if p.choices and value not in p.choices:
        raise bad(f"{value!r} is not one of {list(p.choices)}")
    if p.lo is not None and isinstance(value, (int, float)) and not math.isnan(value) and value < p.lo:
        raise bad(f"{value!r} is below the minimum {p.lo}")
    if p.hi is not None and isinstance(value, (int, float)) and not math.isnan(value) and value > p.hi:
        raise bad(f"{value!r} is above the maximum {p.hi}")
    return value


def _doc(text: str, choices=()) -> ParameterDescriptor:
    if choices:
        text = f"{text} One of: {', '.join(map(str, choices))}."
    return ParameterDescriptor(description=text, dynamic_typing=True)


def declare_all(node, specs: list[NodeParam]):
    """Declare the config tree's leaves and ``specs`` on ``node``."""
    docs = describe(Config())
    for name, default in flatten(Config()).items():
        node.declare_parameter(name, default, _doc(docs[name]))
    for p in specs:
        default = list(p.default) if isinstance(p.default, tuple) else p.default
        node.declare_parameter(p.name, default, _doc(p.doc, p.choices))


def unknown_parameters(node) -> list[str]:
    """Overrides (params file, ``-p``) that no declared parameter takes: typos."""
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    declared = set(node._parameters) if hasattr(node, '_parameters') else set()
    return sorted(n for n in overrides if n not in declared and not n.startswith(_BUILTIN_PREFIXES))


def read_all(node, specs: list[NodeParam]) -> tuple[Config, dict]:
    """(validated Config, node parameter values by name).  Raises ConfigError naming the parameter."""
    unknown = unknown_parameters(node)
    if unknown:
        raise ConfigError(f"parameter '{unknown[0]}': unknown to node '{node.get_name()}'"
                          + (f" (and {len(unknown) - 1} more: {unknown[1:]})" if len(unknown) > 1 else ''))
    values = {name: node.get_parameter(name).value for name in flatten(Config())}
    cfg = build_config(unflatten(values))
    own = {p.name: coerce(p, node.get_parameter(p.name).value) for p in specs}
    return cfg, own


# -- the reference map (both nodes) ------------------------------------------------------------

MAP_PARAMS = [
    NodeParam('map_path', 'demo/scene', "Reference map: an AnyVisLoc scene folder or *_reference.json, an ortho "
              "GeoTIFF (with dsm_path), or a folder holding ortho.tif + dsm.tif.  A relative path is resolved "
              "against the node's current working directory."),
    NodeParam('map_mode', 'aerial', "Which map of an AnyVisLoc scene to use.", choices=('aerial', 'satellite')),
    NodeParam('dsm_path', '', "DSM GeoTIFF when map_path is an ortho GeoTIFF ('' otherwise)."),
    NodeParam('anchor.crs', '', "Geo anchor override: projected CRS of the map grid, e.g. 'EPSG:32610' "
              "('' = use the map's own anchor, if any)."),
    NodeParam('anchor.origin_easting', 0.0, "Geo anchor override: easting of the map origin (centre of ortho "
              "pixel (0, 0)), metres."),
    NodeParam('anchor.origin_northing', 0.0, "Geo anchor override: northing of the map origin, metres."),
    NodeParam('anchor.height_offset', 0.0, "Geo anchor override: map z + this = height in the CRS's vertical "
              "datum, metres."),
    NodeParam('anchor.geoid_undulation', float('nan'), "Geoid height N (ellipsoid - geoid) of the area, metres; "
              "NaN = unknown.  Used where no geoid grid gives N (see anchor.vertical_datum).  Also applies to "
              "the map's own anchor.", allow_nan=True, lo=-120.0, hi=120.0),
    NodeParam('anchor.vertical_datum', '', "Vertical datum of the map heights: ellipsoidal, egm96 or egm2008 "
              "(N from the geoid grid), unknown (N = anchor.geoid_undulation, or 0 with the vertical variance "
              "widened to cover the geoid); '' = the map's own declaration (unknown if none).",
              choices=('', 'ellipsoidal', 'egm96', 'egm2008', 'unknown')),
    NodeParam('anchor.geoid_grid', '', "Geoid grid file (PROJ .gtx/.tif) for anchor.vertical_datum ('' = the "
              "datum's standard grid, e.g. egm96_15.gtx from proj-data, searched in the PROJ data dirs)."),
]


def resolve_path(p: str):
    from pathlib import Path  # noqa: PLC0415
    path = Path(p).expanduser()
    return path if path.is_absolute() else Path.cwd() / path


def open_reference_map(values: dict):
    """Open the map named by the MAP_PARAMS values, with the anchor override applied.

    Raises ConfigError naming the parameter for missing files and bad anchors."""
    import dataclasses  # noqa: PLC0415

    from anyvisloc_ros.core.geo import GeoAnchor  # noqa: PLC0415
    from anyvisloc_ros.core.pipeline import open_map  # noqa: PLC0415
    from anyvisloc_ros.core.refmap import ReferenceMap  # noqa: PLC0415

    path = resolve_path(values['map_path'])
    if not values['map_path'] or not path.exists():
        raise ConfigError(f"parameter 'map_path': {path} does not exist (relative paths are resolved against "
                          f"the working directory {resolve_path('.')})")
    try:
        if values['dsm_path']:
            dsm = resolve_path(values['dsm_path'])
            if not dsm.exists():
                raise ConfigError(f"parameter 'dsm_path': {dsm} does not exist")
            refmap = ReferenceMap.open(path, mode=values['map_mode'], dsm_path=dsm)
        else:
            refmap = open_map(path, values['map_mode'])
    except ConfigError:
        raise
    except (OSError, ValueError) as e:
        raise ConfigError(f"parameter 'map_path': cannot open {path}: {e}") from None
    und = values['anchor.geoid_undulation']
    und = None if math.isnan(und) else und
    vertical = {k: values[f'anchor.{k}'] for k in ('vertical_datum', 'geoid_grid') if values[f'anchor.{k}']}
    try:
        if values['anchor.crs']:
            refmap.anchor = GeoAnchor.from_parameters(values['anchor.crs'], values['anchor.origin_easting'],
                                                      values['anchor.origin_northing'],
                                                      values['anchor.height_offset'], und, **vertical)
        elif refmap.anchor is not None:
            if und is not None:
                vertical['geoid_undulation'] = und
            refmap.anchor = dataclasses.replace(refmap.anchor, **vertical)
    except ValueError as e:
        raise ConfigError(f"parameter 'anchor.crs': {e}") from None
    if refmap.anchor is not None:
        from anyvisloc_ros.core.vertical import GeoidError, vertical_reference  # noqa: PLC0415
        try:
            vertical_reference(refmap.anchor)   # logs the one warning when the altitude is uncertain
        except GeoidError as e:
            raise ConfigError(f"parameter 'anchor.geoid_grid': {e}") from None
    return refmap
