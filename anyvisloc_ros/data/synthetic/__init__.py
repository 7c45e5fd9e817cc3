"""Synthetic scenes and views: a procedural town written as an AnyVisLoc scene, a DSM ray-casting view
renderer, UAV view sampling that writes AnyVisLoc sample NPZs, and hard cases: views of a world that
differs from the reference map (``anyvisloc synth``)."""
from .hard_cases import HARD_CASES_FILE, HardCase, HardCaseRecorder, parse_hard_cases, write_hard_case_town
from .render import RenderResult, render_view
from .town import MODES, TownSpec, generate_town, make_layout, rasterize
from .views import Photometric, ViewSamplingConfig, ViewSpec, apply_photometric, render_views, sample_views

__all__ = ['MODES', 'TownSpec', 'make_layout', 'rasterize', 'generate_town', 'RenderResult', 'render_view',
           'ViewSpec', 'ViewSamplingConfig', 'sample_views', 'Photometric', 'apply_photometric', 'render_views',
           'HARD_CASES_FILE', 'HardCase', 'parse_hard_cases', 'write_hard_case_town', 'HardCaseRecorder']
