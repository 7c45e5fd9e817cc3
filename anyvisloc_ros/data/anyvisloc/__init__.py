"""AnyVisLoc scene folders: the reference JSON and the sample NPZs (docs/design.md, AnyVisLoc files).

The files are in the scene-local frame (x east, y south, z up); what this package hands out
(:class:`Sample.pose`) is in the ENU ``map`` frame, converted with the
:mod:`anyvisloc_ros.core.camera` helpers.  The reference JSON keeps its local coordinates
(:class:`MapMode`): map pixels are a local-frame concept.
"""
from anyvisloc_ros.data.anyvisloc.reference import (MapMode, SceneReference, find_reference_json, format_scene_id,
                                                    read_reference, write_reference)
from anyvisloc_ros.data.anyvisloc.sample import SAMPLE_NAME, PoseForm, Sample, sample_from_pose
from anyvisloc_ros.data.anyvisloc.sample_reader import read_sample
from anyvisloc_ros.data.anyvisloc.sample_writer import write_sample
from anyvisloc_ros.data.anyvisloc.scene import (VIEWS_SOURCE, Scene, find_scenes, is_views_folder, iter_samples,
                                                open_scene, views_source)
# Re-exported so `from anyvisloc_ros.data.anyvisloc import AnyVisLocFormatError` keeps working; it is
# defined with the project's other error types.
from anyvisloc_ros.errors import AnyVisLocFormatError

__all__ = ['SAMPLE_NAME', 'VIEWS_SOURCE', 'AnyVisLocFormatError', 'MapMode', 'PoseForm', 'Sample', 'Scene',
           'SceneReference', 'find_reference_json', 'find_scenes', 'format_scene_id', 'is_views_folder',
           'iter_samples', 'open_scene', 'read_reference', 'read_sample', 'sample_from_pose', 'views_source',
           'write_reference', 'write_sample']
