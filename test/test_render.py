"""The DSM ray-caster, checked against independent geometry.

The map's ortho carries a code in every pixel (R = column, G = row), so a rendered ground pixel
tells where on the map it looks; that must agree with (a) projecting the render's own ``xyz``
back through K + distortion (``Pose.project``, i.e. cv2.projectPoints) and with the ortho pixel
under ``xyz``; (b) on a flat DSM, a closed-form ray-plane intersection; (c) with a box building,
a closed-form ray-box intersection (occlusion); (d) walls are shaded as facades.
"""
from pathlib import Path

import cv2
import numpy as np
import pytest

from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.maps import open_anyvisloc
from anyvisloc_ros.data.synthetic.facades import auto_facade
from anyvisloc_ros.data.synthetic.raycast import (HIT_GROUND, HIT_OFFMAP, HIT_SKY, HIT_WALL, GridArray,
                                                  cast_rays)
from anyvisloc_ros.data.synthetic.render import render_view
from anyvisloc_ros.data.synthetic.shading import OFFMAP_RGB

SHARED = Path(__file__).resolve().parents[2] / 'shared'
AUTZEN = SHARED / 'data' / 'autzen' / 'anyvisloc' / 'Scene_01'

ORTHO_RES = 0.5
N = 256                      # ortho pixels per side: codes fit in one byte, so they stay linear
DSM_RES = 1.0
DSM_ORIGIN = (0.25, -0.25)   # DSM pixel (0, 0) centre: deliberately not the ortho's
DIST = np.array([-0.06, 0.012, 0.0008, -0.0006, 0.0])
BOX = dict(c0=60, c1=76, r0=30, r1=46, height=18.0)   # DSM cells of the building, rows north


def coded_ortho() -> np.ndarray:
    cc, rr = np.meshgrid(np.arange(N), np.arange(N))
    # B = 255 keeps every code off the "green canopy" test the generic wall shader applies
    return np.stack([cc, rr, np.full_like(cc, 255)], axis=-1).astype(np.uint8)


def dsm_grid():
    n = int(N * ORTHO_RES / DSM_RES)
    cc, rr = np.meshgrid(np.arange(n), np.arange(n))
    x = DSM_ORIGIN[0] + cc * DSM_RES
    y = DSM_ORIGIN[1] - rr * DSM_RES
    return x, y


def make_map(kind: str) -> ReferenceMap:
    x, y = dsm_grid()
    if kind == 'flat':
        dsm = np.full(x.shape, 7.5)
    elif kind == 'hills':   # smooth terrain, well below the wall threshold per cell
        dsm = 6.0 + 4.0 * np.sin(x / 17.0) * np.cos(y / 23.0) + 0.02 * x
    elif kind == 'box':
        dsm = np.full(x.shape, 2.0)
        dsm[BOX['r0']:BOX['r1'] + 1, BOX['c0']:BOX['c1'] + 1] = 2.0 + BOX['height']
    else:
        raise ValueError(kind)
    return ReferenceMap.from_arrays(coded_ortho(), dsm.astype(np.float32), ORTHO_RES, DSM_RES,
                                    dsm_origin=DSM_ORIGIN, name=kind)


def camera(dist=True, w=160, h=120, hfov=62.0) -> Camera:
    return Camera.from_fov(w, h, hfov, dist=DIST if dist else None)


def random_poses(rng, refmap, n, tilt_range):
    """Poses whose optical axis meets the ground well inside the map."""
    poses = []
    for _ in range(n):
        tilt = rng.uniform(*tilt_range)
        yaw = rng.uniform(0, 360)
        alt = rng.uniform(25.0, 55.0)
        centre = np.array([rng.uniform(40, 88), rng.uniform(-88, -40)])
        ground = float(refmap.dsm_height(centre[None])[0])
        off = alt * np.tan(np.radians(tilt))
        C = [centre[0] - off * np.sin(np.radians(yaw)), centre[1] - off * np.cos(np.radians(yaw)), ground + alt]
        poses.append(Pose.from_attitude(C, rng.normal(0, 3), tilt, yaw))
    return poses


def decode(rgb: np.ndarray) -> np.ndarray:
    """Code colour -> ortho (col, row)."""
    return rgb[..., :2].astype(np.float64)


def interior_ground(res, refmap, margin_px=12):
    """Ground pixels whose point lies well inside the map: codes are linear there, so any
    filtering (bilinear, pyramid levels of far pixels) still decodes to the point itself."""
    cr = refmap.ortho.map_to_pixel(res.xyz[..., :2].astype(np.float64))
    ok = (res.hit == HIT_GROUND) & np.all(np.isfinite(cr), axis=-1)
    with np.errstate(invalid='ignore'):
        ok &= (cr[..., 0] > margin_px) & (cr[..., 0] < N - 1 - margin_px)
        ok &= (cr[..., 1] > margin_px) & (cr[..., 1] < N - 1 - margin_px)
    return ok, cr


@pytest.mark.parametrize('kind', ['flat', 'hills'])
@pytest.mark.parametrize('tilt_range', [(0.0, 2.0), (25.0, 55.0)], ids=['nadir', 'oblique'])
def test_pixels_see_where_projection_says(kind, tilt_range):
    refmap = make_map(kind)
    cam = camera()
    rng = np.random.default_rng(7 if kind == 'flat' else 8)
    for pose in random_poses(rng, refmap, 3, tilt_range):
        res = render_view(refmap, cam, pose)
        assert res.image.shape == (cam.height, cam.width, 3) and res.image.dtype == np.uint8
        ok, cr = interior_ground(res, refmap)
        assert ok.mean() > 0.5, "most of the view should see the map"
        vv, uu = np.nonzero(ok)
        pick = rng.choice(len(vv), size=min(200, len(vv)), replace=False)
        v, u = vv[pick], uu[pick]
        X = res.xyz[v, u].astype(np.float64)
        # (a1) the point seen by pixel (u, v) projects back onto (u, v) through K + distortion
        uv, front = pose.project(X, cam)
        assert front.all()
        err = np.linalg.norm(uv - np.stack([u, v], axis=1), axis=1)
        assert err.max() < 0.05, f"reprojection error up to {err.max():.3f} px"
        # (a2) the point is on the DSM surface the map itself reports
        h = refmap.dsm_height(X[:, :2])
        assert np.abs(X[:, 2] - h).max() < 2e-3
        # (a3) the texture drawn there is the ortho pixel under that point
        code = decode(res.image[v, u])
        assert np.abs(code - cr[v, u]).max() <= 1.5
        assert np.abs(code - cr[v, u]).mean() <= 0.5
        # without the footprint filter the texture is plain bilinear: uint8 rounding only
        plain = render_view(refmap, cam, pose, mipmap=False)
        assert np.abs(decode(plain.image[v, u]) - cr[v, u]).max() <= 0.6
        # depth is the range along the optical axis
        depth = (X - pose.C) @ pose.R[:, 2]
        assert np.allclose(res.depth[v, u], depth, rtol=1e-5, atol=1e-3)


def test_flat_map_equals_ray_plane_intersection():
    refmap = make_map('flat')
    cam = camera()
    rng = np.random.default_rng(3)
    for pose in random_poses(rng, refmap, 3, (0.0, 50.0)):
        res = render_view(refmap, cam, pose)
        uu, vv = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ pose.R.T
        t = (7.5 - pose.C[2]) / d[:, 2]
        X = pose.C + t[:, None] * d
        cr = refmap.ortho.map_to_pixel(X[:, :2])
        inside = np.all((cr > 1) & (cr < N - 2), axis=1) & (t > 0)
        hit = res.hit.ravel()
        assert (hit[inside] == HIT_GROUND).all()
        got = res.xyz.reshape(-1, 3)[inside]
        assert np.abs(got - X[inside]).max() < 2e-3
        # well outside the map the rays are marked off-map, never drawn as ground
        outside = np.all((cr < -3) | (cr > N + 2), axis=1) & (t > 0)
        assert (hit[outside] == HIT_OFFMAP).all()


def _ray_box(C, d, lo, hi):
    """Closed-form slab test: (entry, exit) range of rays through an axis-aligned box
    (inf, inf where missed)."""
    with np.errstate(divide='ignore', invalid='ignore'):
        ta = (lo - C) / d
        tb = (hi - C) / d
    t_in = np.nanmax(np.minimum(ta, tb), axis=1)
    t_out = np.nanmin(np.maximum(ta, tb), axis=1)
    met = (t_out >= t_in) & (t_out > 0)
    return np.where(met, t_in, np.inf), np.where(met, t_out, np.inf)


def test_box_occludes_what_lies_behind_it():
    refmap = make_map('box')
    cam = camera(w=200, h=150)
    # centre of the building in the map frame
    bx0, by0 = DSM_ORIGIN[0] + BOX['c0'] * DSM_RES, DSM_ORIGIN[1] - BOX['r0'] * DSM_RES
    bx1, by1 = DSM_ORIGIN[0] + BOX['c1'] * DSM_RES, DSM_ORIGIN[1] - BOX['r1'] * DSM_RES
    cx, cy = 0.5 * (bx0 + bx1), 0.5 * (by0 + by1)
    # from the south, looking north at the building, 55 deg off nadir
    pose = Pose.from_attitude([cx + 3.0, cy - 45.0, 38.0], 0.0, 55.0, 356.0)
    res = render_view(refmap, cam, pose, facade=None)
    assert (res.hit == HIT_WALL).sum() > 300, "the south wall should fill a good part of the view"

    uu, vv = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    d = cam.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1)) @ pose.R.T
    top = 2.0 + BOX['height']
    # The bilinear DSM surface of the box lies between the box through the inner cell centres
    # and the box through the neighbouring (ground) cell centres.
    inner, inner_out = _ray_box(pose.C, d, np.array([bx0, by1, 2.0]), np.array([bx1, by0, top]))
    outer, _ = _ray_box(pose.C, d, np.array([bx0 - DSM_RES, by1 - DSM_RES, 2.0]),
                        np.array([bx1 + DSM_RES, by0 + DSM_RES, top]))
    t = np.linalg.norm(res.xyz.reshape(-1, 3).astype(np.float64) - pose.C, axis=1)
    # The marcher samples the surface every half cell, so a ray that only grazes a roof edge
    # (inside the building for less than that) may slip past; any deeper one must stop.
    horizontal = np.linalg.norm(d[:, :2], axis=1)
    with np.errstate(invalid='ignore'):
        through = np.isfinite(inner) & ((inner_out - inner) * horizontal > 0.5 * DSM_RES)
    assert through.sum() > 1000
    assert np.all(t[through] <= inner[through] + 1e-3), "a ray that meets the building must stop there"
    assert np.all(t[through] >= outer[through] - 1e-3)
    # those rays would have met the ground further on: occlusion, not a texture trick
    ground_t = (2.0 - pose.C[2]) / d[:, 2]
    assert np.all(ground_t[through] > t[through] + 1.0)
    # rays that miss even the outer box see the ground plane
    miss = ~np.isfinite(outer) & (res.hit.ravel() == HIT_GROUND)
    assert np.allclose(t[miss], ground_t[miss], atol=2e-3)


def test_nadir_over_flat_ground_has_no_walls():
    refmap = make_map('flat')
    pose = Pose.from_attitude([64.0, -64.0, 60.0], 0.0, 0.0, 30.0)
    res = render_view(refmap, camera(), pose)
    assert not (res.hit == HIT_WALL).any()
    assert (res.hit == HIT_GROUND).mean() > 0.99


def test_facades_are_not_roof_coloured():
    refmap = make_map('box')
    facade = np.zeros((N, N, 3), dtype=np.uint8)
    # the building footprint in ortho pixels, filled with its wall colour
    (c0, r0), (c1, r1) = refmap.ortho.map_to_pixel(np.array([
        [DSM_ORIGIN[0] + BOX['c0'] * DSM_RES, DSM_ORIGIN[1] - BOX['r0'] * DSM_RES],
        [DSM_ORIGIN[0] + BOX['c1'] * DSM_RES, DSM_ORIGIN[1] - BOX['r1'] * DSM_RES]])).round().astype(int)
    facade[r0:r1 + 1, c0:c1 + 1] = (205, 70, 45)
    cx = DSM_ORIGIN[0] + 0.5 * (BOX['c0'] + BOX['c1']) * DSM_RES
    cy = DSM_ORIGIN[1] - 0.5 * (BOX['r0'] + BOX['r1']) * DSM_RES
    cam = camera(w=200, h=150)
    medians = []
    for facade_arg in (facade, None):
        pose = Pose.from_attitude([cx - 40.0, cy - 30.0, 30.0], 0.0, 60.0, 53.0)
        res = render_view(refmap, cam, pose, facade=facade_arg)
        wall = res.hit == HIT_WALL
        assert wall.sum() > 300
        drawn = res.image[wall].astype(np.float64)
        # what a texture-draped (homography-like) renderer would have drawn there
        cr = refmap.ortho.map_to_pixel(res.xyz[wall][:, :2].astype(np.float64))
        smeared = coded_ortho()[np.clip(cr[:, 1].round().astype(int), 0, N - 1),
                                np.clip(cr[:, 0].round().astype(int), 0, N - 1)].astype(np.float64)
        dist = np.linalg.norm(drawn - smeared, axis=1)
        assert np.median(dist) > 60.0
        medians.append(np.median(drawn, axis=0))
        # windows: a facade is not one flat colour
        assert drawn.std(axis=0).max() > 12.0
    med = medians[0]
    assert med[0] > med[2] + 40, f"walls should carry the facade raster's red, got {med}"


def test_sky_and_offmap():
    refmap = make_map('flat')
    cam = camera(dist=False)
    # near the southern edge, looking north 80 deg off nadir: horizon in view, map ends ahead
    pose = Pose.from_attitude([64.0, -120.0, 20.0], 0.0, 80.0, 0.0)
    res = render_view(refmap, cam, pose)
    sky = res.hit == HIT_SKY
    off = res.hit == HIT_OFFMAP
    assert sky[0].all() and not sky[-1].any()
    assert np.isnan(res.xyz[sky]).all() and np.isnan(res.depth[sky]).all()
    img = res.image.astype(int)
    assert (img[sky][:, 2] > img[sky][:, 0]).all(), "sky is blue"
    assert off.any()
    assert (res.image[off] == np.array(OFFMAP_RGB, dtype=np.uint8)).all()
    # max_range turns far ground into sky
    near = render_view(refmap, cam, pose, max_range=60.0)
    assert (near.hit == HIT_SKY).sum() > sky.sum()
    assert np.nanmax(np.linalg.norm(near.xyz.reshape(-1, 3) - pose.C, axis=1)) <= 60.0 + 1e-3


def test_supersample_keeps_geometry_of_pixel_centres():
    refmap = make_map('box')
    cam = camera(w=120, h=90)
    pose = Pose.from_attitude([50.0, -70.0, 40.0], 2.0, 40.0, 20.0)
    one = render_view(refmap, cam, pose)
    for k in (2, 3):
        ss = render_view(refmap, cam, pose, supersample=k)
        assert ss.image.shape == one.image.shape
        np.testing.assert_array_equal(ss.hit, one.hit)
        np.testing.assert_allclose(ss.xyz, one.xyz, atol=1e-3)
        # antialiased, not different: the mean colour stays, edges soften
        assert np.abs(ss.image.astype(float).mean() - one.image.astype(float).mean()) < 3.0


def test_cast_rays_on_plain_arrays():
    """The marcher alone: a 3-cell-high step met from the low side is a wall, with the wall's
    outward normal pointing back to the camera side."""
    z = np.zeros((40, 40), dtype=np.float32)
    z[:, 20:] = 6.0                                   # a cliff facing west (towards -x)
    dsm = GridArray(data=z, origin=(0.0, 39.0), res=(1.0, 1.0))
    C = np.array([5.0, 20.0, 3.0])
    d = np.array([[1.0, 0.0, -0.02], [1.0, 0.0, -0.5]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cast = cast_rays(dsm, C, d)
    assert cast.kind[0] == HIT_WALL and cast.kind[1] == HIT_GROUND
    hit = C + cast.t[0] * d[0]
    assert 19.0 <= hit[0] <= 20.0
    np.testing.assert_allclose(cast.normal[0], [-1.0, 0.0], atol=1e-6)
    assert cast.wall_base[0] == pytest.approx(0.0, abs=0.5) and cast.wall_top[0] == pytest.approx(6.0, abs=0.5)
    ground = C + cast.t[1] * d[1]
    assert ground[2] == pytest.approx(0.0, abs=1e-6)


class _RecordingMap(ReferenceMap):
    """A real ReferenceMap that records the windows it is asked for."""

    def __init__(self, base: ReferenceMap):
        self.__dict__.update(base.__dict__)
        self.reads = []

    def read_ortho(self, col0, row0, width, height):
        self.reads.append(('ortho', width * height))
        return super().read_ortho(col0, row0, width, height)

    def read_ortho_region(self, xmin, ymin, xmax, ymax, gsd):
        img, grid = super().read_ortho_region(xmin, ymin, xmax, ymax, gsd)
        self.reads.append(('ortho', img.shape[0] * img.shape[1]))
        return img, grid

    def read_dsm_region(self, xmin, ymin, xmax, ymax, gsd):
        d, grid = super().read_dsm_region(xmin, ymin, xmax, ymax, gsd)
        self.reads.append(('dsm', d.size))
        return d, grid


def test_reads_only_the_window_the_view_sees():
    n = 2048
    rng = np.random.default_rng(0)
    ortho = rng.integers(0, 255, (n, n, 3), dtype=np.uint8)
    base = ReferenceMap.from_arrays(ortho, np.zeros((n // 2, n // 2), np.float32), 0.5, 1.0)
    refmap = _RecordingMap(base)
    pose = Pose.from_attitude([500.0, -500.0, 40.0], 0.0, 0.0, 0.0)
    res = render_view(refmap, camera(), pose)
    assert res.valid_fraction == 1.0
    ortho_px = max(px for kind, px in refmap.reads if kind == 'ortho')
    dsm_px = max(px for kind, px in refmap.reads if kind == 'dsm')
    assert ortho_px < 0.01 * n * n and dsm_px < 0.01 * (n // 2) ** 2


def test_autzen_views_are_mostly_valid():
    if not (AUTZEN / 'L01_reference.json').exists():
        pytest.skip(f"Autzen scene not available at {AUTZEN}")
    with open_anyvisloc(AUTZEN, 'aerial') as refmap:
        cam = Camera.from_fov(256, 192, 70.0, dist=DIST)
        xmin, ymin, xmax, ymax = refmap.bounds
        cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
        ground = float(refmap.dsm_height(np.array([[cx, cy]]))[0])
        for tilt, alt in ((0.0, 120.0), (45.0, 150.0)):
            off = alt * np.tan(np.radians(tilt))
            pose = Pose.from_attitude([cx, cy - off, ground + alt], 0.0, tilt, 0.0)
            res = render_view(refmap, cam, pose)
            assert res.valid_fraction > 0.9
            ok = res.hit == HIT_GROUND
            X = res.xyz[ok].astype(np.float64)
            uv, _ = pose.project(X, cam)
            vv, uu = np.nonzero(ok)
            assert np.abs(uv - np.stack([uu, vv], axis=1)).max() < 0.05
            assert np.nanmax(np.abs(X[:, 2] - refmap.dsm_height(X[:, :2]))) < 0.02
            # it draws the real photo: not one flat colour
            assert res.image[ok].std(axis=0).min() > 10.0


def test_generated_town_facades_come_from_its_facade_raster(tmp_path):
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    scene = generate_town(TownSpec(seed=4, size_px=384, gsd=0.5, dsm_gsd=0.5), tmp_path / 'town')
    with open_anyvisloc(scene, 'aerial') as refmap:
        facade = auto_facade(refmap)
        assert facade is not None and facade.shape[:2] == refmap.ortho.shape
        cam = camera(w=240, h=180)
        xmin, ymin, xmax, ymax = refmap.bounds
        cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
        ground = float(refmap.dsm_height(np.array([[cx, cy]]))[0])
        walls = 0
        for yaw in (0.0, 120.0, 240.0):
            off = 40.0 * np.tan(np.radians(60.0))
            C = [cx - off * np.sin(np.radians(yaw)), cy - off * np.cos(np.radians(yaw)), ground + 40.0]
            res = render_view(refmap, cam, Pose.from_attitude(C, 0.0, 60.0, yaw))
            assert res.valid_fraction > 0.5
            walls += int((res.hit == HIT_WALL).sum())
        assert walls > 100, "an oblique view over a town sees walls"
