"""Build the parts of the localization pipeline from one :class:`~anyvisloc_ros.config.Config`.

The evaluator, the benchmarks and both ROS nodes go through these functions, so a config means
the same thing everywhere.
"""
from __future__ import annotations

from dataclasses import fields

from anyvisloc_ros.config import Config
from anyvisloc_ros.core.features import FeatureConfig, create_extractor, create_matcher
from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.gallery_build import build_gallery
from anyvisloc_ros.core.localizer import Localizer
from anyvisloc_ros.core.onnx_session import SessionSettings
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.core.retrieval import RetrievalConfig, create_descriptor


def _session_settings(cfg: Config) -> dict:
    """The :class:`SessionSettings` fields from ``models.*``, which uses the same names
    (``models_dir`` '' means the default folder)."""
    out = {f.name: getattr(cfg.models, f.name) for f in fields(SessionSettings)}
    out['models_dir'] = out['models_dir'] or None
    return out


def feature_config(cfg: Config) -> FeatureConfig:
    # Tiles and rectified queries are already at the working resolution: never resize them again.
    return FeatureConfig(**_session_settings(cfg), top_k=cfg.localizer.top_k, max_size=None)


def make_descriptor(cfg: Config):
    return create_descriptor(cfg.gallery.descriptor, RetrievalConfig(**_session_settings(cfg)))


def make_extractor(cfg: Config):
    return create_extractor(cfg.localizer.extractor, feature_config(cfg))


def make_matcher(cfg: Config):
    return create_matcher(cfg.localizer.matcher, feature_config(cfg))


def make_refine_matcher(cfg: Config):
    name = cfg.localizer.refine_matcher
    return create_matcher(name, feature_config(cfg)) if name else None


def make_gallery(refmap: ReferenceMap, cfg: Config, descriptor=None, extractor=None, *, cache_path=None,
                 progress: bool = True) -> Gallery:
    descriptor = descriptor or make_descriptor(cfg)
    if cfg.gallery.cache_local_features and extractor is None:
        extractor = make_extractor(cfg)
    return build_gallery(refmap, cfg.gallery, descriptor, extractor, cache_path=cache_path, progress=progress)


def make_localizer(refmap: ReferenceMap, cfg: Config, *, gallery: Gallery | None = None, progress: bool = True,
                   cache_path=None) -> Localizer:
    descriptor = make_descriptor(cfg)
    extractor = make_extractor(cfg)
    matcher = make_matcher(cfg)
    if gallery is None:
        gallery = make_gallery(refmap, cfg, descriptor, extractor, cache_path=cache_path, progress=progress)
    return Localizer(refmap, gallery, descriptor, extractor, matcher, cfg.localizer,
                     refine_matcher=make_refine_matcher(cfg))
