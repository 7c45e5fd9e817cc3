"""Synthetic scenes and views: a procedural town written as an AnyVisLoc scene, a DSM ray-casting view
renderer, UAV view sampling that writes AnyVisLoc sample NPZs, and hard cases: views of a world that
differs from the reference map, and continuous flights with a sensor model (``anyvisloc synth``).

The names load on first use, so building the ``anyvisloc`` parser (which imports ``cli``) stays cheap.
"""
import importlib

_SOURCES = {
    'MODES': 'town', 'TownSpec': 'town', 'make_layout': 'town', 'rasterize': 'town', 'generate_town': 'town',
    'RenderResult': 'render', 'render_view': 'render',
    'ViewSpec': 'views', 'ViewSamplingConfig': 'views', 'sample_views': 'views', 'Photometric': 'views',
    'apply_photometric': 'views', 'render_views': 'views',
    'HARD_CASES_FILE': 'hard_cases', 'HardCase': 'hard_case_spec', 'parse_hard_cases': 'hard_case_spec',
    'write_hard_case_town': 'hard_cases', 'HardCaseRecorder': 'hard_cases',
    'FlightSpec': 'flight', 'Flight': 'flight', 'Segment': 'flight', 'fly': 'flight', 'parse_segments': 'flight',
    'FLIGHT_FILE': 'flight_record', 'SensorModel': 'flight_record', 'FlightRecord': 'flight_record',
    'read_flight_json': 'flight_record', 'write_flight_json': 'flight_record',
    'fly_over': 'flight_scene', 'flight_views': 'flight_scene',
}
__all__ = list(_SOURCES)


def __getattr__(name):
    if name not in _SOURCES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f'.{_SOURCES[name]}', __name__), name)
