"""Query geometry: turn the raw camera image into a view comparable with the gallery tiles.

* ``rectify`` (ours): a ground-plane homography from the attitude and height priors gives a
  north-up, nadir-like view at the tile GSD, clipped where the ground resolution is more than
  ``max_degradation`` times worse than at the best-resolved point of the image.
* ``baseline`` (the seed paper): rotate by the prior yaw, scale by ``z / cos(tilt) / fx`` and
  centre-crop a square.

Either way the view keeps an exact map back to raw pixels (``to_raw``), so PnP runs on the real
pixels with the real K and distortion.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from anyvisloc_ros.core.camera import Camera
from anyvisloc_ros.errors import QueryGeometryError

# The ground must be at least this far below the ray direction's horizon to count (cos of angle).
_MIN_DOWN = 0.02


@dataclass(frozen=True)
class QueryView:
    """A warped query.  ``ground_xy`` of a view pixel is relative to the camera's nadir point."""

    image: np.ndarray            # RGB uint8 (h, w, 3), zeros outside ``mask``
    mask: np.ndarray             # bool (h, w): pixels that show the raw image
    gsd: float                   # metres per view pixel (nominal, on the ground plane)
    origin_xy: np.ndarray        # ground offset (east, north) of view pixel (0, 0) centre
    kind: str                    # 'rectify' or 'baseline'
    camera: Camera
    R_wc: np.ndarray | None      # attitude used (rectify)
    height: float                # camera height above the assumed ground plane
    affine: np.ndarray | None    # baseline: 2x3 view -> raw pixel map

    @property
    def size_m(self) -> float:
        return max(self.image.shape[:2]) * self.gsd

    def view_to_ground(self, uv) -> np.ndarray:
        """View pixels (N, 2) -> ground offsets (east, north) from the nadir point, metres."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return np.stack([self.origin_xy[0] + uv[:, 0] * self.gsd, self.origin_xy[1] - uv[:, 1] * self.gsd], axis=1)

    def centre_ground(self) -> np.ndarray:
        h, w = self.image.shape[:2]
        return self.view_to_ground([[(w - 1) / 2.0, (h - 1) / 2.0]])[0]

    def to_raw(self, uv) -> np.ndarray:
        """View pixels (N, 2) -> raw image pixels (N, 2), through the exact warp used."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.kind == 'baseline':
            return uv @ self.affine[:, :2].T + self.affine[:, 2]
        return ground_to_raw(self.view_to_ground(uv), self.height, self.R_wc, self.camera)


def ground_to_raw(ground_xy: np.ndarray, height: float, R_wc: np.ndarray, camera: Camera) -> np.ndarray:
    """Ground offsets (N, 2) on the plane ``height`` below the camera -> raw pixels (distorted)."""
    g = np.asarray(ground_xy, dtype=np.float64).reshape(-1, 2)
    X = np.concatenate([g, np.full((len(g), 1), -height)], axis=1)
    rvec, _ = cv2.Rodrigues(np.asarray(R_wc).T)
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, np.zeros(3), camera.K, camera.dist)
    return uv.reshape(-1, 2)


def axis_ground_offset(R_wc: np.ndarray, height: float, max_tilt_deg: float = 80.0) -> np.ndarray:
    """Where the optical axis meets the ground plane, as an offset (east, north) from the nadir point;
    beyond ``max_tilt_deg`` the axis is clamped so the point stays finite."""
    z = np.asarray(R_wc, dtype=np.float64)[:, 2]
    horiz = float(np.hypot(z[0], z[1]))
    if horiz < 1e-9:
        return np.zeros(2)
    tilt = min(math.atan2(horiz, max(-z[2], 1e-9)), math.radians(max_tilt_deg))
    return z[:2] / horiz * height * math.tan(tilt)


def footprint(camera: Camera, R_wc: np.ndarray, height: float, max_degradation: float,
              grid: int = 33) -> np.ndarray:
    """Ground offsets (M, 2) of raw pixels whose ground resolution is within the allowed loss.

    Range-direction GSD grows as 1/cos^2(theta) with the off-nadir angle theta, so points with
    cos(theta) < cos(theta_best) / sqrt(max_degradation) are dropped.
    """
    us = np.linspace(0, camera.width - 1, grid)
    vs = np.linspace(0, camera.height - 1, grid)
    uu, vv = np.meshgrid(us, vs)
    rays = camera.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1)) @ np.asarray(R_wc).T
    down = -rays[:, 2]                       # cos(off-nadir angle)
    ok = down > _MIN_DOWN
    if not np.any(ok):
        raise QueryGeometryError("the camera does not see the ground (every ray is above the horizon)")
    cos_limit = down[ok].max() / math.sqrt(max_degradation)
    ok &= down >= max(cos_limit, _MIN_DOWN)
    t = height / down[ok]
    return rays[ok, :2] * t[:, None]


def rectify_query(image: np.ndarray, camera: Camera, R_wc: np.ndarray, height: float, gsd: float, *,
                  max_px: int, max_degradation: float = 4.0, size_m: float | None = None,
                  centre=None) -> QueryView:
    """North-up, nadir-like view of the ground plane ``height`` below the camera.

    The view covers the clipped footprint's bounding box, or a ``size_m`` square around ``centre``
    (ground offset from the nadir point; default the footprint's centre), at ``gsd`` metres per
    pixel, coarsened if it would exceed ``max_px``.
    """
    if not (math.isfinite(height) and height > 0.5):
        raise QueryGeometryError(f"height above ground {height!r} m is not usable for rectification")
    pts = footprint(camera, R_wc, height, max_degradation)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if size_m is not None:
        c = (lo + hi) / 2.0 if centre is None else np.asarray(centre, dtype=np.float64)
        lo, hi = c - size_m / 2.0, c + size_m / 2.0
    extent = float(np.max(hi - lo))
    if extent / gsd > max_px:
        gsd = extent / max_px
    w = max(32, int(math.ceil((hi[0] - lo[0]) / gsd)))
    h = max(32, int(math.ceil((hi[1] - lo[1]) / gsd)))
    origin = np.array([lo[0] + gsd / 2.0, hi[1] - gsd / 2.0])
    view = QueryView(image=np.zeros((h, w, 3), np.uint8), mask=np.zeros((h, w), bool), gsd=gsd,
                     origin_xy=origin, kind='rectify', camera=camera, R_wc=np.asarray(R_wc, dtype=np.float64),
                     height=float(height), affine=None)
    # Exact raw coordinates on a coarse lattice, bilinearly refined: distortion is smooth, and this
    # keeps the per-frame warp cost independent of the view size.
    # cv2.resize aligns pixel centres: output pixel i samples input (i + 0.5) / step - 0.5, so the
    # lattice sits at (j + 0.5) * step - 0.5 to make output pixel i land exactly on view pixel i.
    # resize holds the edge node's value beyond the lattice, so one extra node on each side
    # (j = -1 and the far end) keeps the first and last half-step of view pixels exact too;
    # output pixel i + step is then view pixel i.
    step = 8
    gu = (np.arange(-1, w // step + 2, dtype=np.float64) + 0.5) * step - 0.5
    gv = (np.arange(-1, h // step + 2, dtype=np.float64) + 0.5) * step - 0.5
    GU, GV = np.meshgrid(gu, gv)
    raw = view.to_raw(np.stack([GU.ravel(), GV.ravel()], axis=1))
    # Points behind the camera project to garbage: keep the ones in front only.
    ground = view.view_to_ground(np.stack([GU.ravel(), GV.ravel()], axis=1))
    Xc = np.concatenate([ground, np.full((len(ground), 1), -height)], axis=1) @ view.R_wc
    raw[Xc[:, 2] <= 1e-3] = -1e6
    mx = cv2.resize(raw[:, 0].reshape(GV.shape).astype(np.float32), None,
                    fx=step, fy=step, interpolation=cv2.INTER_LINEAR)[step:step + h, step:step + w]
    my = cv2.resize(raw[:, 1].reshape(GV.shape).astype(np.float32), None,
                    fx=step, fy=step, interpolation=cv2.INTER_LINEAR)[step:step + h, step:step + w]
    inside = (mx >= 0) & (my >= 0) & (mx <= camera.width - 1) & (my <= camera.height - 1)
    # Pixels outside the allowed footprint (too oblique) are masked too.
    gx = origin[0] + np.arange(w)[None, :] * gsd
    gy = origin[1] - np.arange(h)[:, None] * gsd
    max_range = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
    inside &= np.hypot(gx, gy) <= max_range * 1.02
    # remap only interpolates; when the view is much coarser than the raw image, decimate the raw
    # image first (a pyramid level per halving) so the view is not aliased.
    src = image
    levels = int(math.floor(math.log2(max(gsd / (height / camera.fx), 1.0))))
    for _ in range(levels):
        src = cv2.pyrDown(src)
    if levels:
        # pyrDown's output pixel i is the Gaussian centred on input pixel 2i.
        f = 2.0 ** levels
        mx = mx / f
        my = my / f
    img = cv2.remap(src, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    img[~inside] = 0
    return QueryView(image=img, mask=inside, gsd=gsd, origin_xy=origin, kind='rectify', camera=camera,
                     R_wc=view.R_wc, height=float(height), affine=None)


def baseline_query(image: np.ndarray, camera: Camera, yaw_deg: float, tilt_deg: float, height: float,
                   gsd: float, size_px: int) -> QueryView:
    """The seed paper's protocol: rotate by yaw, scale by the slant-range GSD, centre-crop a square."""
    if not (math.isfinite(height) and height > 0.5):
        raise QueryGeometryError(f"height above ground {height!r} m is not usable")
    q_gsd = height / max(math.cos(math.radians(tilt_deg)), 0.05) / camera.fx
    s = q_gsd / gsd                        # view pixels per raw pixel
    cx, cy = (camera.width - 1) / 2.0, (camera.height - 1) / 2.0
    # Raw -> view: rotate about the image centre by yaw (image top turns to north), then scale.
    M = cv2.getRotationMatrix2D((cx, cy), -yaw_deg, s)
    M[:, 2] += np.array([(size_px - 1) / 2.0 - cx, (size_px - 1) / 2.0 - cy])
    img = cv2.warpAffine(image, M, (size_px, size_px), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    mask = cv2.warpAffine(np.full(image.shape[:2], 255, np.uint8), M, (size_px, size_px),
                          flags=cv2.INTER_NEAREST, borderValue=0) > 0
    inv = cv2.invertAffineTransform(M)
    # The view's ground frame is only nominal here (the paper ignores tilt); centre it on the
    # optical-axis ground point so a position prior still selects the right tiles.
    off = height * math.tan(math.radians(min(tilt_deg, 80.0)))
    yaw = math.radians(yaw_deg)
    centre = np.array([off * math.sin(yaw), off * math.cos(yaw)])
    half = (size_px - 1) / 2.0 * gsd
    origin = centre + np.array([-half, half])
    return QueryView(image=img, mask=mask, gsd=gsd, origin_xy=origin, kind='baseline', camera=camera, R_wc=None,
                     height=float(height), affine=inv)
