"""The nodes' logic without ROS: frame admission and sync, gallery acceptance, prior assembly,
statistics, the diagnostics model and the watched faults (file watches, model retries, clock
jumps).  Nodes only wire parameters, topics and timers to it."""
from anyvisloc_ros.session.clock_jump import BACK_JUMP_S, ClockJumps
from anyvisloc_ros.session.diagnostics import Guard, Level, RateWindow, Status, counts_text
from anyvisloc_ros.session.file_watch import FileSignature, FileWatch
from anyvisloc_ros.session.gallery import GalleryAcceptance, resolve_path
from anyvisloc_ros.session.gallery_build import GalleryBuild
from anyvisloc_ros.session.localizer_session import (BAD_INPUT_REASONS, NO_GALLERY, LocalizerSession,
                                                     SessionSettings, Stats)
from anyvisloc_ros.session.map_guard import MAP_CHANGED, MapGuard
from anyvisloc_ros.session.models import MODEL_UNAVAILABLE, LocalizerModels, ModelLoader, load_localizer_models
from anyvisloc_ros.session.outcome import DROPPED, FIX, NO_FIX, Outcome, outcome_status
from anyvisloc_ros.session.sync import AttitudeBuffer, LatestSlot, Push, ScalarBuffer, StampBuffer
from anyvisloc_ros.session.throttle import ThrottledLog
from anyvisloc_ros.session.tracking import FrameTracking

__all__ = [
    'BACK_JUMP_S', 'BAD_INPUT_REASONS', 'DROPPED', 'FIX', 'MAP_CHANGED', 'MODEL_UNAVAILABLE', 'NO_FIX', 'NO_GALLERY',
    'AttitudeBuffer', 'ClockJumps', 'FileSignature', 'FileWatch', 'FrameTracking', 'GalleryAcceptance', 'GalleryBuild',
    'Guard', 'LatestSlot', 'Level', 'LocalizerModels', 'LocalizerSession', 'MapGuard', 'ModelLoader', 'Outcome',
    'Push', 'RateWindow', 'ScalarBuffer', 'SessionSettings', 'StampBuffer', 'Stats', 'Status', 'ThrottledLog',
    'counts_text', 'load_localizer_models', 'outcome_status', 'resolve_path',
]
