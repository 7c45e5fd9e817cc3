"""Synthetic scenes and views: a procedural town written as an AnyVisLoc scene, a DSM ray-casting view
renderer, and UAV view sampling that writes AnyVisLoc sample NPZs (``anyvisloc synth``)."""
from .render import RenderResult, render_view
from .town import MODES, TownSpec, generate_town, make_layout, rasterize
from .views import Photometric, ViewSamplingConfig, ViewSpec, apply_photometric, render_views, sample_views

__all__ = ['MODES', 'TownSpec', 'make_layout', 'rasterize', 'generate_town', 'RenderResult', 'render_view',
           'ViewSpec', 'ViewSamplingConfig', 'sample_views', 'Photometric', 'apply_photometric', 'render_views']
