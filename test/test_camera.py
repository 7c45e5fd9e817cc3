"""Frames and attitude conventions (core/camera.py), checked against hand-derived cases."""
import numpy as np
import pytest

from anyvisloc_ros.core.camera import (Camera, Pose, R_to_attitude, R_to_quat_xyzw, attitude_to_R, local_to_map,
                                       perturb_attitude, pitch_to_tilt, quat_xyzw_to_R)


def test_nadir_north_up_axes():
    R = attitude_to_R(0, 0, 0)
    # optical axis down, image right = east, image down = south
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize('yaw,expected', [(0, (0, 1)), (90, (1, 0)), (180, (0, -1)), (270, (-1, 0))])
def test_yaw_is_clockwise_from_north(yaw, expected):
    z = attitude_to_R(0, 45, yaw)[:, 2]
    h = z[:2] / np.linalg.norm(z[:2])
    np.testing.assert_allclose(h, expected, atol=1e-9)
    assert z[2] == pytest.approx(-np.cos(np.radians(45)))


def test_attitude_round_trip_and_proper_rotation():
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = (rng.uniform(-30, 30), rng.uniform(0.5, 85), rng.uniform(0, 360))
        R = attitude_to_R(*a)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R_to_attitude(R), a, atol=1e-7)


def test_pitch_tilt_and_local_map():
    assert pitch_to_tilt(90) == 0 and pitch_to_tilt(20) == 70
    np.testing.assert_allclose(local_to_map([1.0, 2.0, 3.0]), [1.0, -2.0, 3.0])


def test_quaternions_refuse_nan_and_non_unit():
    R = attitude_to_R(3, 30, 200)
    np.testing.assert_allclose(quat_xyzw_to_R(R_to_quat_xyzw(R)), R, atol=1e-12)
    with pytest.raises(ValueError, match='finite'):
        quat_xyzw_to_R([np.nan, 0, 0, 1])
    with pytest.raises(ValueError, match='unit'):
        quat_xyzw_to_R([0, 0, 0.6, 1.3])


def test_camera_validation_and_scaling():
    with pytest.raises(ValueError):
        Camera(K=np.zeros((3, 3)), width=10, height=10)
    with pytest.raises(ValueError):
        Camera(K=np.eye(3), width=0, height=10)
    cam = Camera.from_fov(640, 480, 90.0)
    assert cam.fx == pytest.approx(320.0)
    half = cam.scaled(0.5)
    # pixel-centre convention: the principal point of the centre pixel maps to the centre pixel
    assert (half.width, half.height) == (320, 240)
    assert half.K[0, 2] == pytest.approx((cam.K[0, 2] + 0.5) * 0.5 - 0.5)


def test_pose_projection_and_opencv_round_trip():
    cam = Camera.from_fov(640, 480, 60.0)
    pose = Pose.from_attitude([10.0, -20.0, 100.0], 0, 0, 0)
    uv, front = pose.project(np.array([[10.0, -20.0, 0.0]]), cam)   # the nadir point
    assert front[0]
    np.testing.assert_allclose(uv[0], [cam.K[0, 2], cam.K[1, 2]], atol=1e-9)
    uv, _ = pose.project(np.array([[15.0, -20.0, 0.0]]), cam)      # 5 m east: to the right
    assert uv[0, 0] > cam.K[0, 2]
    r, t = pose.rvec_tvec()
    back = Pose.from_rvec_tvec(r, t)
    np.testing.assert_allclose(back.R, pose.R, atol=1e-12)
    np.testing.assert_allclose(back.C, pose.C, atol=1e-9)
    with pytest.raises(ValueError):
        Pose(R=np.diag([1.0, 1.0, -1.0]), C=np.zeros(3))


def test_perturb_attitude_moves_only_heading_and_tilt():
    R = attitude_to_R(4.0, 30.0, 100.0)
    np.testing.assert_allclose(R_to_attitude(perturb_attitude(R, 10.0, -5.0)), (4.0, 25.0, 110.0), atol=1e-7)
