"""Local features and matchers behind one small interface.

An :class:`Extractor` turns an RGB image into :class:`Features`; a :class:`Matcher` turns two
``Features`` into :class:`Matches`.  Implementations:

* ONNX XFeat (``xfeat``, 2048 or 4096 keypoints) and ALIKED (``aliked_n16rot``, ``aliked_t16``),
  and the ONNX LightGlue family (``lighterglue`` for XFeat, ``lightglue`` for ALIKED): :mod:`.onnx`;
* OpenCV SIFT (RootSIFT descriptors) and ORB: :mod:`.classical`;
* mutual nearest neighbour (``mnn``), the ratio test (``ratio``, SIFT) and the Hamming
  cross-check (``hamming``, ORB): :mod:`.matchers`;
* the constructors by name: :mod:`.registry` (names and pairings: :mod:`anyvisloc_ros.catalog`).

Keypoints are always in pixels of the ORIGINAL image (OpenCV pixel-centre convention), whatever
resizing and padding happened inside (:mod:`.image`).
"""
from anyvisloc_ros.core.features.classical import OrbExtractor, SiftExtractor
from anyvisloc_ros.core.features.image import (PREPROCESSING, Prepared, bucket_side, prepare, resize_for, to_tensor,
                                               validate_image)
from anyvisloc_ros.core.features.matchers import (HammingMatcher, MnnMatcher, RatioMatcher, check_pair,
                                                  match_each, mutual_nearest, mutual_nearest_batch)
from anyvisloc_ros.core.features.onnx import OnnxExtractor, OnnxLightGlueMatcher
from anyvisloc_ros.core.features.registry import create_extractor, create_matcher
from anyvisloc_ros.core.features.types import (DEFAULT_BUCKETS, MIN_IMAGE_SIDE, Extractor, FeatureConfig, Features,
                                               Matcher, Matches)

__all__ = [
    'DEFAULT_BUCKETS', 'MIN_IMAGE_SIDE', 'PREPROCESSING',
    'Extractor', 'FeatureConfig', 'Features', 'Matcher', 'Matches', 'Prepared',
    'HammingMatcher', 'MnnMatcher', 'OnnxExtractor', 'OnnxLightGlueMatcher', 'OrbExtractor', 'RatioMatcher',
    'SiftExtractor',
    'bucket_side', 'check_pair', 'create_extractor', 'create_matcher', 'match_each', 'mutual_nearest',
    'mutual_nearest_batch', 'prepare', 'resize_for', 'to_tensor', 'validate_image',
]
