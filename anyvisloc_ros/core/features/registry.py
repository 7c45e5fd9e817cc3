"""Extractor and matcher constructors by name.  The names and pairings are
:mod:`anyvisloc_ros.catalog`'s; this maps each to the class that implements it."""
from __future__ import annotations

from collections.abc import Callable

from anyvisloc_ros import catalog
from anyvisloc_ros.core.features.classical import OrbExtractor, SiftExtractor
from anyvisloc_ros.core.features.matchers import HammingMatcher, MnnMatcher, RatioMatcher
from anyvisloc_ros.core.features.onnx import OnnxExtractor, OnnxLightGlueMatcher
from anyvisloc_ros.core.features.types import Extractor, FeatureConfig, Matcher


def _xfeat_model(top_k: int | None) -> str:
    if top_k is None or top_k > 2048:
        return 'xfeat_4096'
    return 'xfeat_2048'


def _lightglue(name: str) -> Callable[[FeatureConfig], Matcher]:
    return lambda cfg: OnnxLightGlueMatcher(name, catalog.MATCHERS[name].model, cfg)


EXTRACTORS: dict[str, Callable[[FeatureConfig], Extractor]] = {
    'xfeat': lambda cfg: OnnxExtractor(_xfeat_model(cfg.top_k), cfg),
    'aliked_n16rot': lambda cfg: OnnxExtractor('aliked_n16rot', cfg),
    'aliked_t16': lambda cfg: OnnxExtractor('aliked_t16', cfg),
    'sift': SiftExtractor,
    'orb': OrbExtractor,
}

MATCHERS: dict[str, Callable[[FeatureConfig], Matcher]] = {
    'mnn': MnnMatcher,
    'lighterglue': _lightglue('lighterglue'),
    'lightglue': _lightglue('lightglue'),
    'ratio': RatioMatcher,
    'hamming': HammingMatcher,
}


def create_extractor(name: str, cfg: FeatureConfig | None = None) -> Extractor:
    """'xfeat' (2048 or 4096 keypoints by ``cfg.top_k``), 'aliked_n16rot', 'aliked_t16', 'sift',
    'orb', or the name of any manifest extractor.  A missing ONNX model raises ModelError."""
    cfg = cfg or FeatureConfig()
    key = name.strip().lower()
    if key in EXTRACTORS:
        return EXTRACTORS[key](cfg)
    if key.startswith(catalog.ONNX_EXTRACTOR_PREFIXES):
        return OnnxExtractor(key, cfg)
    raise ValueError(f"unknown extractor '{name}'; choose one of {', '.join(catalog.EXTRACTORS)}")


def create_matcher(name: str, cfg: FeatureConfig | None = None) -> Matcher:
    """'mnn', 'ratio' (SIFT), 'hamming' (ORB), 'lighterglue' (XFeat) or 'lightglue' (ALIKED)."""
    cfg = cfg or FeatureConfig()
    key = name.strip().lower()
    key = catalog.MATCHER_ALIASES.get(key, key)
    if key in MATCHERS:
        return MATCHERS[key](cfg)
    raise ValueError(f"unknown matcher '{name}'; choose one of {', '.join(catalog.MATCHERS)}")
