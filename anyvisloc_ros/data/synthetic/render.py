"""Render a camera view of a reference map by ray casting its DSM height field.

Every pixel's ray (through K *and* the lens distortion) is marched from the camera centre
through the DSM to its first intersection (``raycast.py``), so buildings occlude what lies behind
them and the ground truth (``xyz``, ``depth``) is exact for the surface the renderer draws.  The
surface is the DSM sampled bilinearly, the same surface :meth:`ReferenceMap.dsm_height` returns,
which is what the localizer lifts its matches onto.  Wall hits are shaded as facades (windows,
floors, doors) instead of stretching the roof texture down the wall (``facades.py``).

Only the part of the map the view can see is read (``dsm_window.py``): the frustum is clipped to
the map's height range and bounds, and the ortho is read for the bounding box of the pixels that
hit it, at a ground resolution matched to the view, with a size cap so that a horizon view of a
43k x 43k map stays bounded in memory (``shading.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...core.camera import Camera, Pose
from .dsm_window import read_dsm_window
from .facades import auto_facade
from .raycast import HIT_GROUND, HIT_OFFMAP, HIT_SKY, HIT_WALL, RayCast, cast_rays
from .shading import shade


@dataclass(frozen=True)
class RenderResult:
    image: np.ndarray      # RGB uint8 (H, W, 3)
    xyz: np.ndarray        # (H, W, 3) float32 map-frame point seen by each pixel (NaN: none)
    depth: np.ndarray      # (H, W) float32 range along the optical axis (NaN = no hit)
    hit: np.ndarray        # (H, W) uint8: 0 sky/miss, 1 ground/roof, 2 wall, 3 off-map

    @property
    def valid_fraction(self) -> float:
        """Share of pixels that see mapped surface (ground, roof or wall)."""
        return float(np.mean((self.hit == HIT_GROUND) | (self.hit == HIT_WALL)))


def render_view(refmap, camera: Camera, pose: Pose, *, facade='auto', supersample: int = 1,
                max_range: float | None = None, mipmap: bool = True) -> RenderResult:
    """Render what ``camera`` at ``pose`` sees of ``refmap`` (a ``ReferenceMap``).

    ``facade``: ``'auto'`` uses the scene's facade raster when it declares one, an RGB array
    aligned with the ortho grid gives the wall colour of each building footprint, ``None``
    uses generic wall colours.  ``supersample`` k renders k x k rays per pixel and averages
    them (the geometry outputs are those of the pixel centre).  ``max_range`` turns surface
    beyond that range into sky.  ``mipmap`` filters the ortho by each pixel's ground footprint
    (off: plain bilinear at the read resolution).
    """
    k = int(supersample)
    if k < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    if isinstance(facade, str):
        if facade != 'auto':
            raise ValueError(f"facade must be 'auto', None or an RGB array, got {facade!r}")
        facade = auto_facade(refmap)
    elif facade is not None:
        facade = np.asarray(facade)
        if facade.ndim != 3 or facade.shape[2] < 3 or facade.shape[:2] != tuple(refmap.ortho.shape):
            raise ValueError(f"facade raster must be RGB with the ortho's shape {tuple(refmap.ortho.shape)}, "
                             f"got {facade.shape}")

    cam_k = camera.scaled(k) if k > 1 else camera
    w, h = camera.width, camera.height
    colour = _render_rays(refmap, cam_k, pose, facade, max_range, mipmap, want_colour=True)
    if k > 1:
        img = colour.image.reshape(h, k, w, k, 3).mean(axis=(1, 3))
        if k % 2 == 1:   # the middle sub-ray is the pixel centre's ray
            m = k // 2
            xyz = colour.xyz.reshape(h, k, w, k, 3)[:, m, :, m]
            depth = colour.depth.reshape(h, k, w, k)[:, m, :, m]
            hit = colour.hit.reshape(h, k, w, k)[:, m, :, m]
        else:
            geo = _render_rays(refmap, camera, pose, facade, max_range, mipmap, want_colour=False)
            xyz, depth, hit = geo.xyz, geo.depth, geo.hit
        image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return RenderResult(image=image, xyz=np.ascontiguousarray(xyz), depth=np.ascontiguousarray(depth),
                            hit=np.ascontiguousarray(hit))
    return colour


def _render_rays(refmap, camera: Camera, pose: Pose, facade, max_range, mipmap, want_colour: bool):
    w, h = camera.width, camera.height
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = camera.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
    dirs = rays_cam @ pose.R.T
    C = pose.C
    n = len(dirs)
    dsm = read_dsm_window(refmap, C, dirs, max_range)
    if dsm is None:   # the frustum misses the map entirely
        kind = np.where(dirs[:, 2] < 0, HIT_OFFMAP, HIT_SKY).astype(np.uint8)
        cast = RayCast(np.full(n, np.nan), kind, np.full((n, 2), np.nan), np.full(n, np.nan), np.full(n, np.nan))
    else:
        cast = cast_rays(dsm, C, dirs, max_range=max_range)
    t = cast.t
    pts = C + t[:, None] * dirs
    depth = (t * rays_cam[:, 2]).astype(np.float32)
    xyz = pts.astype(np.float32)
    hit = cast.kind
    image = None
    if want_colour:
        image = shade(refmap, camera, dirs, pts, t, cast, facade, mipmap)
        image = image.reshape(h, w, 3)
    return RenderResult(image=image, xyz=xyz.reshape(h, w, 3), depth=depth.reshape(h, w),
                        hit=hit.reshape(h, w))


__all__ = ['RenderResult', 'render_view']
