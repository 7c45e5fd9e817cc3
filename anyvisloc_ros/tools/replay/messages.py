"""What each replayed sample's messages carry, and the ``rosbags`` message objects for them.

The per-sample physics (:func:`sample_state`) is plain numbers; the message contents come from
:mod:`anyvisloc_ros.codec`, the same builders the nodes use, and :class:`BagMessages` only makes
the ``rosbags`` objects, so the bag evaluator and tests can make the very same messages.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose, perturb_attitude
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.anyvisloc import Sample
from anyvisloc_ros.data.synthetic.flight_record import FlightFrame, SensorModel, apply_attitude_error
from anyvisloc_ros.interfaces import AltitudeRef
from anyvisloc_ros.tools.replay.options import PriorNoise

#: Orientation standard deviation written when no noise is asked for: an exact attitude would
#: claim a zero covariance, which filters treat as infinitely trustworthy.
ORIENTATION_SIGMA_FLOOR_DEG = 0.1

MSG_COMPRESSED = 'sensor_msgs/msg/CompressedImage'
MSG_IMAGE = 'sensor_msgs/msg/Image'
MSG_CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
MSG_IMU = 'sensor_msgs/msg/Imu'
MSG_POINT = 'geometry_msgs/msg/PointStamped'
MSG_RANGE = 'sensor_msgs/msg/Range'
MSG_POSE = 'geometry_msgs/msg/PoseStamped'
MSG_FIX = 'sensor_msgs/msg/NavSatFix'
MSG_STRING = 'std_msgs/msg/String'


@dataclass(frozen=True)
class SampleState:
    """What one sample's messages carry (ground truth and the noisy priors), in plain numbers."""

    stamp_ns: int
    pose: Pose                   # ground truth, map frame
    imu_R: np.ndarray            # base_link in true-north ENU (noisy)
    orientation_cov: np.ndarray  # 3x3 rad^2
    altitude: float              # datum height or AGL (noisy); NaN if unknown
    altitude_var: float
    fix_lla: np.ndarray          # ground truth (lat, lon, h_ellipsoid)
    convergence_deg: float


def sample_state(sample: Sample, stamp_ns: int, anchor: GeoAnchor, mount: np.ndarray, noise: PriorNoise,
                 rng: np.random.Generator, altitude_ref: AltitudeRef = AltitudeRef.DATUM,
                 refmap=None, flight: tuple[FlightFrame, SensorModel] | None = None) -> SampleState:
    """Compute the message contents of ``sample``.  Three normal deviates are drawn per sample
    whatever the sigmas, so the noise of sample k does not depend on which sigmas are zero.

    ``flight``: the sample's frame of a flight and the flight's sensor model; the frame's attitude
    and barometric errors go into the IMU and altitude (before the prior noise, if any), and the
    orientation covariance claims the model's noise (not its heading bias, which the IMU does not
    know)."""
    pose = sample.pose
    dy, dp, da = rng.standard_normal(3)
    R_meas, level_sigma, heading_sigma, baro_error, baro_sigma = pose.R, 0.0, 0.0, 0.0, 0.0
    if flight is not None:
        frame, sensor = flight
        R_meas = apply_attitude_error(pose.R, frame.level_error_deg, frame.heading_error_deg)
        level_sigma, heading_sigma = sensor.level_sigma_deg, sensor.heading_sigma_deg
        baro_error, baro_sigma = frame.baro_error_m, sensor.baro_sigma_m
    R_noisy = perturb_attitude(R_meas, dy * noise.yaw_deg, dp * noise.pitch_deg)
    conv = float(anchor.grid_convergence_deg(pose.C[:2]))
    imu_R = itf.camera_R_to_imu(R_noisy, mount, conv)
    s_tilt = math.radians(max(math.hypot(noise.pitch_deg, level_sigma), ORIENTATION_SIGMA_FLOOR_DEG))
    s_yaw = math.radians(max(math.hypot(noise.yaw_deg, heading_sigma), ORIENTATION_SIGMA_FLOOR_DEG))
    # The tilt error is about a horizontal axis whose direction follows the heading; the
    # covariance is about the fixed ENU axes, so both horizontal axes get the tilt variance.
    cov = np.diag([s_tilt ** 2, s_tilt ** 2, s_yaw ** 2])
    if AltitudeRef(altitude_ref) is AltitudeRef.AGL:
        ground = float(refmap.dsm_height(pose.C[None, :2])[0]) if refmap is not None else math.nan
        alt = float(pose.C[2]) - ground
    else:
        alt = float(pose.C[2])
    alt += baro_error + da * noise.altitude_m
    fix = anchor.map_to_wgs84(pose.C)
    return SampleState(stamp_ns=stamp_ns, pose=pose, imu_R=imu_R, orientation_cov=cov, altitude=alt,
                       altitude_var=noise.altitude_m ** 2 + baro_sigma ** 2, fix_lla=np.asarray(fix, dtype=np.float64),
                       convergence_deg=conv)


def jazzy_typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _f64(v) -> np.ndarray:
    return np.asarray(v, dtype=np.float64).reshape(-1)


class BagMessages:
    """Builds ``rosbags`` message objects for one sample from the codec's field values."""

    def __init__(self, typestore):
        self.ts = typestore
        self.T = typestore.types

    def header(self, stamp_ns: int, frame: str):
        Time = self.T['builtin_interfaces/msg/Time']
        return self.T['std_msgs/msg/Header'](stamp=Time(**codec.stamp_fields_ns(stamp_ns)), frame_id=frame)

    def compressed(self, stamp_ns: int, rgb: np.ndarray, quality: int):
        f = codec.compressed_image_fields(rgb, quality, fmt='jpeg')
        return self.T[MSG_COMPRESSED](header=self.header(stamp_ns, itf.FRAME_CAMERA), format=f['format'],
                                      data=np.frombuffer(f['data'], dtype=np.uint8))

    def image(self, stamp_ns: int, rgb: np.ndarray):
        f = codec.raw_image_fields(rgb)
        f['data'] = np.frombuffer(f['data'], dtype=np.uint8)
        return self.T[MSG_IMAGE](header=self.header(stamp_ns, itf.FRAME_CAMERA), **f)

    def camera_info(self, stamp_ns: int, camera: Camera):
        f = codec.camera_info_fields(camera)
        roi = self.T['sensor_msgs/msg/RegionOfInterest'](**f.pop('roi'))
        arrays = {k: _f64(f.pop(k)) for k in ('d', 'k', 'r', 'p')}
        return self.T[MSG_CAMERA_INFO](header=self.header(stamp_ns, itf.FRAME_CAMERA), roi=roi, **arrays, **f)

    def quaternion(self, R: np.ndarray):
        return self.T['geometry_msgs/msg/Quaternion'](**codec.quaternion_fields(R))

    def imu(self, st: SampleState):
        V3 = self.T['geometry_msgs/msg/Vector3']
        f = codec.imu_fields(st.imu_R, st.orientation_cov)
        return self.T[MSG_IMU](header=self.header(st.stamp_ns, itf.FRAME_BASE), orientation=self.quaternion(st.imu_R),
                               orientation_covariance=_f64(f['orientation_covariance']),
                               angular_velocity=V3(**f['angular_velocity']),
                               angular_velocity_covariance=_f64(f['angular_velocity_covariance']),
                               linear_acceleration=V3(**f['linear_acceleration']),
                               linear_acceleration_covariance=_f64(f['linear_acceleration_covariance']))

    def altitude(self, st: SampleState, ref: AltitudeRef):
        f = codec.altitude_fields(st.altitude, ref, st.altitude_var)
        if AltitudeRef(ref) is AltitudeRef.DATUM:
            point = self.T['geometry_msgs/msg/Point'](**f['point'])
            return self.T[MSG_POINT](header=self.header(st.stamp_ns, itf.FRAME_MAP), point=point)
        return self.T[MSG_RANGE](header=self.header(st.stamp_ns, itf.FRAME_BASE), **f)

    def gt_pose(self, st: SampleState):
        P = self.T['geometry_msgs/msg/Point']
        C = st.pose.C
        pose = self.T['geometry_msgs/msg/Pose'](position=P(x=float(C[0]), y=float(C[1]), z=float(C[2])),
                                                orientation=self.quaternion(st.pose.R))
        return self.T[MSG_POSE](header=self.header(st.stamp_ns, itf.FRAME_MAP), pose=pose)

    def gt_fix(self, st: SampleState):
        Fix = self.T[MSG_FIX]
        Status = self.T['sensor_msgs/msg/NavSatStatus']
        lat, lon, h = (float(v) for v in st.fix_lla)
        # Ground truth: exact, so no covariance is claimed (zeros, type UNKNOWN).
        return Fix(header=self.header(st.stamp_ns, itf.FRAME_MAP),
                   status=Status(status=codec.STATUS_FIX, service=0), latitude=lat, longitude=lon,
                   altitude=h, position_covariance=np.zeros(9),
                   position_covariance_type=codec.COVARIANCE_TYPE_UNKNOWN)

    def string(self, text: str):
        return self.T[MSG_STRING](data=text)


def qos(transient_local: bool = False, depth: int = 10):
    """The offered QoS recorded for a topic: reliable, keep-last ``depth``, volatile or transient-local."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    zero = QosTime(0, 0)  # RMW "unspecified": the middleware default (no deadline, no lifespan)
    return Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)
