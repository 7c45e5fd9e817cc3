"""Query geometry (core/rectify.py): the rectified and baseline views keep an exact map back to
raw pixels, the rectified view is north-up, and the footprint clip does what it says.

The warp is checked against first principles: the raw image sampled at ``to_raw(uv)`` must be
the view's colour at ``uv`` (on a smooth image, so a bilinear sample is the truth), and a ground
point projected by :meth:`Pose.project` (K and distortion) must land on ``to_raw`` of the view
pixel that shows it.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from anyvisloc_ros.core.camera import Camera, Pose, attitude_to_R
from anyvisloc_ros.core.rectify import (QueryGeometryError, baseline_query, footprint, ground_to_raw,
                                        rectify_query)

W, H = 480, 360
DIST = np.array([-0.12, 0.04, 0.001, -0.0015, 0.0])   # visible barrel distortion
CAMERA = Camera.from_fov(W, H, 60.0, dist=DIST)
HEIGHT = 120.0


def smooth_image(w: int = W, h: int = H) -> np.ndarray:
    """A smooth RGB image with a few grey levels per pixel of gradient in every channel.

    Smooth, so bilinear interpolation is exact to well under one grey level, and steep enough
    that a warp off by half a pixel is off by several grey levels.
    """
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 127.5 + 100 * np.sin(2 * np.pi * (xx / 53.0 + yy / 211.0))
    g = 127.5 + 100 * np.sin(2 * np.pi * (yy / 47.0 - xx / 173.0) + 1.0)
    b = 127.5 + 100 * np.cos(2 * np.pi * (xx + yy) / 67.0)
    return np.clip(np.rint(np.stack([r, g, b], axis=2)), 0, 255).astype(np.uint8)


def bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, C) float samples of ``img`` at sub-pixel (u, v) (pixel-centre convention, edge held)."""
    h, w = img.shape[:2]
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(int), w - 2)
    v0 = np.minimum(np.floor(v).astype(int), h - 2)
    du, dv = (u - u0)[:, None], (v - v0)[:, None]
    f = img.astype(np.float64)
    return (f[v0, u0] * (1 - du) * (1 - dv) + f[v0, u0 + 1] * du * (1 - dv)
            + f[v0 + 1, u0] * (1 - du) * dv + f[v0 + 1, u0 + 1] * du * dv)


def ground_to_view(view, ground_xy: np.ndarray) -> np.ndarray:
    """Inverse of QueryView.view_to_ground (written here from the documented convention)."""
    g = np.asarray(ground_xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([(g[:, 0] - view.origin_xy[0]) / view.gsd, (view.origin_xy[1] - g[:, 1]) / view.gsd], axis=1)


def mask_pixels(view, erode: int = 0) -> np.ndarray:
    m = view.mask.astype(np.uint8)
    if erode:
        m = cv2.erode(m, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8))
    v, u = np.nonzero(m)
    return np.stack([u, v], axis=1).astype(np.float64)


def raw_nadir_gsd(height: float = HEIGHT) -> float:
    return height / CAMERA.fx


ATTITUDES = [  # (roll, tilt, yaw)
    (0.0, 0.0, 0.0),
    (4.0, 12.0, 63.0),
    (-3.0, 35.0, 211.0),
]


@pytest.mark.parametrize('roll, tilt, yaw', ATTITUDES)
def test_rectified_colours_are_the_raw_image_at_to_raw(roll, tilt, yaw):
    img = smooth_image()
    R = attitude_to_R(roll, tilt, yaw)
    # Slightly coarser than the raw nadir GSD: no pyramid level, so the view is a pure remap.
    view = rectify_query(img, CAMERA, R, HEIGHT, 1.2 * raw_nadir_gsd(), max_px=2048)
    assert view.kind == 'rectify' and view.image.shape[:2] == view.mask.shape
    assert view.mask.mean() > 0.3
    px = mask_pixels(view, erode=1)   # the mask edge pixel itself may straddle the raw border
    rng = np.random.default_rng(1)
    sample = px[rng.choice(len(px), size=min(3000, len(px)), replace=False)]
    # Every mask pixel within 8 px of the view border too: the warp lattice ends there.
    hh, ww = view.mask.shape
    edge = px[(px[:, 0] < 8) | (px[:, 1] < 8) | (px[:, 0] > ww - 9) | (px[:, 1] > hh - 9)]
    for uv, what in ((sample, 'interior'), (edge, 'near the view border')):
        if not len(uv):
            continue
        raw = view.to_raw(uv)
        assert np.all((raw >= -0.5) & (raw <= [W - 0.5, H - 0.5])), "a mask pixel maps outside the raw image"
        want = bilinear(img, raw)
        got = view.image[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
        err = np.abs(got - want)
        assert err.mean() < 0.8 and err.max() < 2.0, (
            f"{what}: view colour differs from raw(to_raw(uv)) by mean {err.mean():.2f}, max {err.max():.2f} "
            f"grey levels (worst at view pixel {uv[np.argmax(err.max(axis=1))]})")


def test_coarse_view_is_decimated_but_still_aligned():
    """A view 3x coarser than the raw GSD goes through the image pyramid; it must stay aligned."""
    img = smooth_image()
    R = attitude_to_R(0.0, 20.0, 140.0)
    view = rectify_query(img, CAMERA, R, HEIGHT, 3.0 * raw_nadir_gsd(), max_px=2048)
    px = mask_pixels(view, erode=2)
    raw = view.to_raw(px)
    # Compare against the raw image blurred like the pyramid (one pyrDown level = 5x5 Gaussian).
    ref = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.1)
    want = bilinear(ref, raw)
    got = view.image[px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.float64)
    err = np.abs(got - want)
    assert err.mean() < 1.5, f"pyramid view misaligned: mean error {err.mean():.2f} grey levels"


@pytest.mark.parametrize('roll, tilt, yaw', ATTITUDES)
def test_ground_point_projects_to_to_raw_of_its_view_pixel(roll, tilt, yaw):
    C = np.array([812.0, -455.0, 37.0 + HEIGHT])
    pose = Pose.from_attitude(C, roll, tilt, yaw)
    view = rectify_query(smooth_image(), CAMERA, pose.R, HEIGHT, 0.3, max_px=1024)
    px = mask_pixels(view, erode=1)
    uv = px[np.random.default_rng(2).choice(len(px), 400, replace=False)] + 0.37   # sub-pixel too
    g = view.view_to_ground(uv)
    X = np.concatenate([C[:2] + g, np.full((len(g), 1), C[2] - HEIGHT)], axis=1)
    proj, front = pose.project(X, CAMERA)
    assert np.all(front)
    np.testing.assert_allclose(ground_to_view(view, g), uv, atol=1e-9)   # the inverse used below
    err = np.linalg.norm(view.to_raw(uv) - proj, axis=1)
    assert err.max() < 0.05, f"to_raw is {err.max():.3f} px from the projected ground point"
    # And the other way: a ground point seen at a raw pixel is at the view pixel to_raw inverts.
    raw = proj[:50]
    rays = CAMERA.pixel_rays(raw) @ pose.R.T
    t = HEIGHT / -rays[:, 2]
    g2 = rays[:, :2] * t[:, None]
    np.testing.assert_allclose(view.to_raw(ground_to_view(view, g2)), raw, atol=0.05)


def _dot_image(points_uv, radius: int = 3) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    for u, v in points_uv:
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), radius * 16, (255, 255, 255), -1, cv2.LINE_AA,
                   shift=4)
    return img


def _blob_centroids(gray: np.ndarray) -> np.ndarray:
    n, _, stats, cents = cv2.connectedComponentsWithStats((gray > 40).astype(np.uint8))
    return cents[1:][stats[1:, cv2.CC_STAT_AREA] >= 3]


def _weighted_centroid(gray: np.ndarray, near_uv, r: int = 10) -> np.ndarray:
    u0, v0 = int(round(near_uv[0])), int(round(near_uv[1]))
    win = gray[max(v0 - r, 0):v0 + r + 1, max(u0 - r, 0):u0 + r + 1].astype(np.float64)
    vv, uu = np.mgrid[max(v0 - r, 0):max(v0 - r, 0) + win.shape[0], max(u0 - r, 0):max(u0 - r, 0) + win.shape[1]]
    return np.array([(uu * win).sum(), (vv * win).sum()]) / win.sum()


def test_rectified_view_is_north_up():
    """A ground feature east of nadir is to the right of nadir in the view, north is up."""
    yaw = 70.0   # the raw image's top points east-north-east: nothing lines up by accident
    R = attitude_to_R(0.0, 8.0, yaw)
    east, north = np.array([[30.0, 0.0]]), np.array([[0.0, 30.0]])
    raw_e = ground_to_raw(east, HEIGHT, R, CAMERA)[0]
    raw_n = ground_to_raw(north, HEIGHT, R, CAMERA)[0]
    view = rectify_query(_dot_image([raw_e, raw_n]), CAMERA, R, HEIGHT, 0.25, max_px=2048)
    gray = view.image[:, :, 0]
    nadir = ground_to_view(view, [[0.0, 0.0]])[0]
    ce = _weighted_centroid(gray, ground_to_view(view, east)[0])
    cn = _weighted_centroid(gray, ground_to_view(view, north)[0])
    assert len(_blob_centroids(gray)) == 2
    # east: to the right (30 m = 120 px at 0.25 m/px), same row
    assert ce[0] - nadir[0] == pytest.approx(120.0, abs=1.0) and abs(ce[1] - nadir[1]) < 1.0
    # north: up (smaller row), same column
    assert nadir[1] - cn[1] == pytest.approx(120.0, abs=1.0) and abs(cn[0] - nadir[0]) < 1.0


def test_footprint_grows_with_max_degradation():
    R = attitude_to_R(0.0, 45.0, 30.0)
    extents, areas = [], []
    for md in (1.5, 2.0, 4.0, 8.0):
        pts = footprint(CAMERA, R, HEIGHT, md)
        r = np.hypot(pts[:, 0], pts[:, 1])
        down = HEIGHT / np.hypot(HEIGHT, r)          # cos(off-nadir angle) of each kept point
        all_pts = footprint(CAMERA, R, HEIGHT, 1e9)
        best = (HEIGHT / np.hypot(HEIGHT, np.hypot(all_pts[:, 0], all_pts[:, 1]))).max()
        # the clip: the range-direction GSD (1/cos^2) is at most md times the best one
        assert np.all(down >= best / math.sqrt(md) - 1e-9)
        extents.append(r.max())
        view = rectify_query(smooth_image(), CAMERA, R, HEIGHT, 0.5, max_px=4096, max_degradation=md)
        areas.append(view.mask.sum() * view.gsd ** 2)
    assert all(a < b for a, b in zip(extents, extents[1:])), f"footprint range does not grow: {extents}"
    assert all(a < b for a, b in zip(areas, areas[1:])), f"rectified ground area does not grow: {areas}"


def test_nadir_footprint_is_not_clipped():
    """At nadir with a 60 deg lens the corners lose < 2x GSD: a 2x and an 8x clip keep everything."""
    R = attitude_to_R(0.0, 0.0, 0.0)
    a, b = footprint(CAMERA, R, HEIGHT, 2.0), footprint(CAMERA, R, HEIGHT, 8.0)
    assert a.shape == b.shape == (33 * 33, 2)


@pytest.mark.parametrize('tilt', [120.0, 180.0])
def test_sky_only_attitude_raises(tilt):
    R = attitude_to_R(0.0, tilt, 10.0)
    with pytest.raises(QueryGeometryError):
        footprint(CAMERA, R, HEIGHT, 4.0)
    with pytest.raises(QueryGeometryError):
        rectify_query(smooth_image(), CAMERA, R, HEIGHT, 0.5, max_px=640)


@pytest.mark.parametrize('height', [0.0, -5.0, float('nan'), float('inf')])
def test_unusable_height_raises(height):
    R = attitude_to_R(0.0, 0.0, 0.0)
    with pytest.raises(QueryGeometryError):
        rectify_query(smooth_image(), CAMERA, R, height, 0.5, max_px=640)
    with pytest.raises(QueryGeometryError):
        baseline_query(smooth_image(), CAMERA, 0.0, 0.0, height, 0.5, 256)


def test_max_px_coarsens_the_view():
    R = attitude_to_R(0.0, 30.0, 0.0)
    view = rectify_query(smooth_image(), CAMERA, R, HEIGHT, 0.05, max_px=300)
    assert max(view.image.shape[:2]) <= 301 and view.gsd > 0.05


# --------------------------------------------------------------------------------------------
# baseline protocol

@pytest.mark.parametrize('yaw, tilt', [(0.0, 0.0), (90.0, 0.0), (217.0, 30.0)])
def test_baseline_affine_maps_back_to_raw(yaw, tilt):
    rng = np.random.default_rng(3)
    # a jittered 3x2 grid: dots well apart, sub-pixel positions
    gu, gv = np.meshgrid([150.0, 240.0, 330.0], [110.0, 250.0])
    dots = np.stack([gu.ravel(), gv.ravel()], axis=1) + rng.uniform(-10, 10, (6, 2))
    img = _dot_image(dots)
    gsd = 0.4
    view = baseline_query(img, CAMERA, yaw, tilt, HEIGHT, gsd, 512)
    assert view.kind == 'baseline' and view.image.shape == (512, 512, 3)
    cents = _blob_centroids(view.image[:, :, 0])
    assert len(cents) == len(dots)
    refined = np.array([_weighted_centroid(view.image[:, :, 0], c) for c in cents])
    back = view.to_raw(refined)
    # each view dot maps back onto exactly one raw dot
    d = np.linalg.norm(back[:, None, :] - dots[None, :, :], axis=2)
    assert np.all(d.min(axis=1) < 0.3), f"baseline to_raw is {d.min(axis=1).max():.2f} px off"
    assert len(set(d.argmin(axis=1))) == len(dots)
    # the scale is the slant-range GSD over the tile GSD
    s = HEIGHT / math.cos(math.radians(tilt)) / CAMERA.fx / gsd
    assert np.linalg.det(view.affine[:, :2]) == pytest.approx(1.0 / s ** 2, rel=1e-9)


def test_baseline_rotates_heading_to_north_up():
    """Heading east (yaw 90): what is at the top of the raw image (east) goes to the right."""
    cx, cy = (W - 1) / 2, (H - 1) / 2
    img = _dot_image([(cx, cy - 80.0)])
    view = baseline_query(img, CAMERA, 90.0, 0.0, HEIGHT, HEIGHT / CAMERA.fx, 512)
    c = _blob_centroids(view.image[:, :, 0])
    assert len(c) == 1
    centre = (512 - 1) / 2
    assert c[0][0] - centre == pytest.approx(80.0, abs=1.0) and abs(c[0][1] - centre) < 1.0
    # the nominal ground frame: the view centre is the nadir point at nadir, east is +x
    g = view.view_to_ground([[c[0][0], c[0][1]]])[0]
    assert g[0] == pytest.approx(80.0 * view.gsd, abs=0.5) and abs(g[1]) < 0.5
