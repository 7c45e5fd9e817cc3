"""ROS parameters of the nodes: the whole config tree plus each node's own parameters.

Every leaf of :class:`~anyvisloc_ros.config.Config` is declared under its dotted name
(``localizer.top_n``) with its description, so ``ros2 param describe`` documents it.  The
values are then validated by :func:`~anyvisloc_ros.config.coerce`, the one validator, which
names the parameter in its error.  Parameters are declared with dynamic typing so that
``overlap: 0`` in a YAML file is coerced to a float by that validator instead of being refused
by rclpy with a less helpful message.  A parameter given in the file but declared by nobody (a
typo) is an error too: silently ignoring it would run the node with a setting the user did not
ask for.

Every parameter is read once at start, so each is declared ``read_only`` (with the integer or
floating-point range of its bounds): ``ros2 param set`` then fails loudly instead of being
accepted and ignored (docs/design.md, ROS interface).
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterValueException

from anyvisloc_ros.config import Config, ConfigError, build_config, coerce, field_meta, flatten, unflatten
from anyvisloc_ros.session import resolve_path

#: Parameters rclpy declares by itself, or that configure rclpy itself.
_BUILTIN_PREFIXES = ('use_sim_time', 'qos_overrides.', 'start_type_description_service')
_INT64_MAX = 2**63 - 1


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

    @property
    def type(self) -> type:
        return list if isinstance(self.default, (list, tuple)) else type(self.default)

    @property
    def meta(self) -> dict:
        """The bounds in the config's metadata form (see :func:`~anyvisloc_ros.config.coerce`)."""
        meta = {'doc': self.doc}
        for key, v in (('choices', self.choices or None), ('min', self.lo), ('max', self.hi),
                       ('length', self.length)):
            if v is not None:
                meta[key] = v
        if self.allow_nan:
            meta['allow_nan'] = True
        return meta


def descriptor(typ, meta: dict) -> ParameterDescriptor:
    """A read-only descriptor with the description, the choices and the range of ``meta``."""
    text = meta.get('doc', '')
    if meta.get('choices'):
        text = f"{text} One of: {', '.join(map(str, meta['choices']))}."
    d = ParameterDescriptor(description=text, dynamic_typing=True, read_only=True)
    lo, hi = meta.get('min'), meta.get('max')
    # NaN ("unknown") is outside any range, so a parameter that may be NaN carries none.
    if (lo is not None or hi is not None) and not meta.get('allow_nan'):
        if typ is int:
            d.integer_range = [IntegerRange(from_value=int(lo if lo is not None else -_INT64_MAX - 1),
                                            to_value=int(hi if hi is not None else _INT64_MAX), step=0)]
        elif typ is float:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo if lo is not None else -sys.float_info.max),
                to_value=float(hi if hi is not None else sys.float_info.max), step=0.0)]
    return d


def _declare(node, name: str, default, typ, meta: dict):
    try:
        node.declare_parameter(name, default, descriptor(typ, meta))
    except InvalidParameterValueException as e:
        # rclpy refused an override outside the range: say it as the validator does.
        override = getattr(node, '_parameter_overrides', {}).get(name)
        if override is not None:
            coerce(override.value, typ, name, meta)
        raise ConfigError(f"parameter '{name}': {e}") from None


def declare_all(node, specs: list[NodeParam]):
    """Declare the config tree's leaves and ``specs`` on ``node``.  Raises ConfigError naming the
    parameter when a given value is outside its range."""
    meta = field_meta(Config)
    for name, default in flatten(Config()).items():
        _declare(node, name, default, *meta[name])
    declare_own(node, specs)


def declare_own(node, specs: list[NodeParam]):
    """Declare only ``specs`` (a node outside the config tree, e.g. the gps_input bridge)."""
    for p in specs:
        default = list(p.default) if isinstance(p.default, tuple) else p.default
        _declare(node, p.name, default, p.type, p.meta)


def read_own(node, specs: list[NodeParam]) -> dict:
    """The validated values of ``specs`` by name; refuses overrides no declared parameter takes."""
    _refuse_unknown(node)
    return {p.name: coerce(node.get_parameter(p.name).value, p.type, p.name, p.meta) for p in specs}


def _refuse_unknown(node):
    unknown = unknown_parameters(node)
    if unknown:
        raise ConfigError(f"parameter '{unknown[0]}': unknown to node '{node.get_name()}'"
                          + (f" (and {len(unknown) - 1} more: {unknown[1:]})" if len(unknown) > 1 else ''))


def unknown_parameters(node) -> list[str]:
    """Overrides (params file, ``-p``) that no declared parameter takes: typos."""
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    declared = set(node._parameters) if hasattr(node, '_parameters') else set()
    return sorted(n for n in overrides if n not in declared and not n.startswith(_BUILTIN_PREFIXES))


def read_all(node, specs: list[NodeParam]) -> tuple[Config, dict]:
    """(validated Config, node parameter values by name).  Raises ConfigError naming the parameter."""
    _refuse_unknown(node)
    values = {name: node.get_parameter(name).value for name in flatten(Config())}
    cfg = build_config(unflatten(values))
    return cfg, {p.name: coerce(node.get_parameter(p.name).value, p.type, p.name, p.meta) for p in specs}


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


def open_reference_map(values: dict):
    """Open the map named by the MAP_PARAMS values, with the anchor override applied.

    Raises ConfigError naming the parameter for missing files and bad anchors."""
    import dataclasses  # noqa: PLC0415

    from anyvisloc_ros.core.geo import GeoAnchor  # noqa: PLC0415
    from anyvisloc_ros.data.maps import open_map  # noqa: PLC0415

    path = resolve_path(values['map_path'])
    if not values['map_path'] or not path.exists():
        raise ConfigError(f"parameter 'map_path': {path} does not exist (relative paths are resolved against "
                          f"the working directory {resolve_path('.')})")
    try:
        if values['dsm_path']:
            dsm = resolve_path(values['dsm_path'])
            if not dsm.exists():
                raise ConfigError(f"parameter 'dsm_path': {dsm} does not exist")
            refmap = open_map(path, values['map_mode'], dsm_path=dsm)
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
