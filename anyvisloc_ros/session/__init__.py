"""The nodes' logic without ROS: frame admission and sync, gallery acceptance, prior assembly,
statistics and the diagnostics model.  Nodes only wire parameters, topics and timers to it."""
from anyvisloc_ros.session.diagnostics import Level, RateWindow, Status, counts_text
from anyvisloc_ros.session.gallery import GalleryAcceptance, resolve_path
from anyvisloc_ros.session.gallery_build import GalleryBuild
from anyvisloc_ros.session.localizer_session import (BAD_INPUT_REASONS, DROPPED, FIX, NO_FIX, NO_GALLERY,
                                                     LocalizerSession, Outcome, SessionSettings, Stats)
from anyvisloc_ros.session.sync import AttitudeBuffer, LatestSlot, Push, ScalarBuffer, StampBuffer
from anyvisloc_ros.session.throttle import ThrottledLog
from anyvisloc_ros.session.tracking import FrameTracking

__all__ = [
    'BAD_INPUT_REASONS', 'DROPPED', 'FIX', 'NO_FIX', 'NO_GALLERY', 'AttitudeBuffer', 'FrameTracking',
    'GalleryAcceptance', 'GalleryBuild', 'LatestSlot', 'Level', 'LocalizerSession', 'Outcome', 'Push', 'RateWindow',
    'ScalarBuffer', 'SessionSettings', 'StampBuffer', 'Stats', 'Status', 'ThrottledLog', 'counts_text', 'resolve_path',
]
