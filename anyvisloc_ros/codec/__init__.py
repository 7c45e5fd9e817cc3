"""ROS messages <-> core types, without ROS: pure functions over duck-typed message objects.

rclpy messages, ``rosbags`` message classes and ``mcap_ros2`` objects share the field names, so
the nodes, the replayer and the bag reader decode and build through these same functions.
Decoders take a message and return numpy / core values, raising :class:`InputError` (a short
``reason`` code plus a message naming the field).  Builders return nested field dicts (no
header) that :func:`fill` sets on an rclpy message and the replayer passes to ``rosbags``.
"""
from anyvisloc_ros.codec.altitude import (ALTITUDE_MSGTYPES, RANGE_FOV_RAD, RANGE_MAX_M, RANGE_MIN_M,
                                          altitude_fields, altitude_ref_of, altitude_value)
from anyvisloc_ros.codec.camera_info import DISTORTION_MODELS, camera_from_info, camera_info_fields, distortion_fields
from anyvisloc_ros.codec.debug_image import draw_debug
from anyvisloc_ros.codec.errors import InputError
from anyvisloc_ros.codec.fields import (fill, header_fields, header_stamp_ns, stamp_fields, stamp_fields_ns,
                                        stamp_to_ns, stamp_to_sec)
from anyvisloc_ros.codec.gallery_cloud import (MANIFEST_FORMAT, cloud_to_gallery, gallery_cloud_fields,
                                               gallery_manifest, manifest_mismatches, parse_manifest)
from anyvisloc_ros.codec.image import (JPEG_FORMAT, MAX_DECODED_PX, RAW_ENCODINGS, compressed_image_fields,
                                       decode_compressed, decode_image, decode_raw, encode_jpeg, raw_image_fields)
from anyvisloc_ros.codec.imu import (imu_fields, imu_heading_sigma_deg, imu_orientation_cov, imu_rotation,
                                     quaternion_fields, quaternion_to_R)
from anyvisloc_ros.codec.odometry import PositionPrior, odometry_position
from anyvisloc_ros.codec.outputs import (COVARIANCE_TYPE_APPROXIMATED, COVARIANCE_TYPE_UNKNOWN, POSE_FRAMES,
                                         STATUS_FIX, STATUS_NO_FIX, navsatfix_fields, no_fix_navsatfix_fields,
                                         output_rotation, pose_fields)

__all__ = [
    'ALTITUDE_MSGTYPES', 'COVARIANCE_TYPE_APPROXIMATED', 'COVARIANCE_TYPE_UNKNOWN', 'DISTORTION_MODELS',
    'JPEG_FORMAT', 'MANIFEST_FORMAT', 'MAX_DECODED_PX', 'POSE_FRAMES', 'RANGE_FOV_RAD', 'RANGE_MAX_M', 'RANGE_MIN_M',
    'RAW_ENCODINGS', 'STATUS_FIX', 'STATUS_NO_FIX', 'InputError', 'PositionPrior',
    'altitude_fields', 'altitude_ref_of', 'altitude_value', 'camera_from_info', 'camera_info_fields',
    'cloud_to_gallery', 'compressed_image_fields', 'decode_compressed', 'decode_image', 'decode_raw',
    'distortion_fields', 'draw_debug', 'encode_jpeg', 'fill', 'gallery_cloud_fields', 'gallery_manifest',
    'header_fields', 'header_stamp_ns', 'imu_fields', 'imu_heading_sigma_deg', 'imu_orientation_cov',
    'imu_rotation', 'manifest_mismatches', 'navsatfix_fields', 'no_fix_navsatfix_fields', 'odometry_position',
    'output_rotation', 'parse_manifest',
    'pose_fields', 'quaternion_fields', 'quaternion_to_R', 'raw_image_fields', 'stamp_fields', 'stamp_fields_ns',
    'stamp_to_ns', 'stamp_to_sec',
]
