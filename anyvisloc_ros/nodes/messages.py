"""rclpy message objects from the codec's field dicts, and diagnostics statuses as DiagnosticArray.

The content of every message is decided in :mod:`anyvisloc_ros.codec` and
:mod:`anyvisloc_ros.session`; this module only makes the rclpy objects.
"""
from __future__ import annotations

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu, NavSatFix, PointCloud2, PointField
from std_msgs.msg import Header

from anyvisloc_ros import codec


def stamp(t: float) -> Time:
    return codec.fill(Time(), codec.stamp_fields(t))


def header(stamp_msg, frame_id: str) -> Header:
    return Header(stamp=stamp_msg, frame_id=frame_id)


def build(cls, fields: dict, stamp_msg=None, frame_id: str | None = None):
    """``cls()`` filled with ``fields`` and, when ``frame_id`` is given, a header."""
    msg = codec.fill(cls(), fields)
    if frame_id is not None:
        msg.header = header(stamp_msg, frame_id)
    return msg


def navsatfix(result, anchor, stamp_msg, frame_id: str) -> NavSatFix:
    return build(NavSatFix, codec.navsatfix_fields(result, anchor), stamp_msg, frame_id)


def no_fix_navsatfix(stamp_msg, frame_id: str) -> NavSatFix:
    return build(NavSatFix, codec.no_fix_navsatfix_fields(), stamp_msg, frame_id)


def pose(result, mount, pose_frame: str, stamp_msg, frame_id: str) -> PoseWithCovarianceStamped:
    return build(PoseWithCovarianceStamped, codec.pose_fields(result, mount, pose_frame), stamp_msg, frame_id)


def raw_image(rgb, stamp_msg, frame_id: str) -> Image:
    return build(Image, codec.raw_image_fields(rgb), stamp_msg, frame_id)


def compressed_image(rgb, stamp_msg=None, frame_id: str = '', quality: int = 90) -> CompressedImage:
    return build(CompressedImage, codec.compressed_image_fields(rgb, quality), stamp_msg or Time(), frame_id)


def camera_info(camera, stamp_msg, frame_id: str) -> CameraInfo:
    return build(CameraInfo, codec.camera_info_fields(camera), stamp_msg, frame_id)


def imu(R, stamp_msg, frame_id: str, orientation_cov=None) -> Imu:
    return build(Imu, codec.imu_fields(R, orientation_cov), stamp_msg, frame_id)


def gallery_cloud(gallery, stamp_msg, frame_id: str) -> PointCloud2:
    fields = codec.gallery_cloud_fields(gallery)
    points = [PointField(**f) for f in fields.pop('fields')]
    msg = build(PointCloud2, fields, stamp_msg, frame_id)
    msg.fields = points
    return msg


def diagnostic_array(statuses, stamp_msg) -> DiagnosticArray:
    """Session :class:`~anyvisloc_ros.session.Status` objects -> one DiagnosticArray."""
    return DiagnosticArray(header=Header(stamp=stamp_msg), status=[
        DiagnosticStatus(level=bytes([int(s.level)]), name=s.name, message=s.message, hardware_id=s.hardware_id,
                         values=[KeyValue(key=k, value=v) for k, v in s.values.items()]) for s in statuses])
