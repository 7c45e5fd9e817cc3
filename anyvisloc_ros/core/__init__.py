"""The ROS-free core (numpy, OpenCV, onnxruntime, pyproj): map, gallery, features and the
localizer's stages.  ``localize(frame, prior) -> Result`` is :class:`localizer.Localizer`;
its stages are the modules below, each handing the next a typed record."""

__all__ = [
    'camera', 'covariance', 'features', 'gallery', 'gallery_file', 'gates', 'geo', 'heading', 'localizer', 'metrics',
    'npz', 'onnx_models', 'onnx_session', 'pipeline', 'pnp', 'query', 'rectify', 'refmap', 'result', 'retrieval',
    'screen', 'tracking',
]
