"""Sample UAV views over a reference map, render them, and write AnyVisLoc sample NPZs.

Views follow the AnyVisLoc flight envelope: altitude above the ground under the camera, pitch
of the optical axis from the horizontal (90 = nadir, the paper's convention; the NPZ stores the
tilt from nadir), heading uniform, a little roll.  The view centre is where the optical axis
first meets the DSM (ray cast, so a building in front counts), and it is kept on the map with a
margin.  Rendered images get a photometric change (exposure, gamma, white balance, blur, noise,
JPEG), so the query never matches the ortho pixel for pixel; the written pose is the exact one
the image was rendered from.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...core.camera import Camera, Pose, pitch_to_tilt
from ..anyvisloc import format_scene_id, sample_from_pose, write_sample
from .dsm_window import read_dsm_window
from .ranges import min_max
from .raycast import HIT_GROUND, HIT_WALL, cast_rays
from .render import render_view


@dataclass(frozen=True)
class ViewSpec:
    """One view to render: the camera, its exact pose, and the attitude it was drawn with."""

    sample_id: str
    camera: Camera
    pose: Pose
    altitude_agl: float          # metres above the DSM under the camera
    pitch_deg: float             # optical axis to the horizontal (90 = nadir)
    yaw_deg: float               # heading, clockwise from north
    roll_deg: float
    centre: tuple[float, float, float] = (math.nan, math.nan, math.nan)   # axis meets the DSM


@dataclass(frozen=True)
class ViewSamplingConfig:
    n: int
    seed: int = 0
    altitude_range: tuple[float, float] = (30.0, 300.0)    # metres above ground
    pitch_range: tuple[float, float] = (20.0, 90.0)        # from horizontal; 90 = nadir
    yaw_range: tuple[float, float] = (0.0, 360.0)
    roll_sigma_deg: float = 2.0
    width: int = 1024
    height: int = 768
    hfov_deg: float = 70.0
    dist: tuple[float, ...] = (-0.06, 0.015, 0.0005, -0.0004, 0.0)   # mild plumb_bob
    # the view centre stays this fraction of the map's smaller side away from its edges
    margin_frac: float = 0.1
    scene_id: str = 'L01'
    tries_per_view: int = 400

    def __post_init__(self):
        if int(self.n) < 0:
            raise ValueError(f"ViewSamplingConfig.n must be >= 0, got {self.n}")
        for name, lo, hi in (('altitude_range', 1.0, 1e5), ('pitch_range', 1.0, 90.0), ('yaw_range', -360.0, 720.0)):
            object.__setattr__(self, name, min_max(f'ViewSamplingConfig.{name}', getattr(self, name), lo, hi))
        if not (0.0 <= self.margin_frac < 0.5):
            raise ValueError(f"ViewSamplingConfig.margin_frac must be in [0, 0.5), got {self.margin_frac}")
        if not (1.0 < self.hfov_deg < 179.0):
            raise ValueError(f"ViewSamplingConfig.hfov_deg must be in (1, 179), got {self.hfov_deg}")
        if self.roll_sigma_deg < 0:
            raise ValueError(f"ViewSamplingConfig.roll_sigma_deg must be >= 0, got {self.roll_sigma_deg}")
        object.__setattr__(self, 'scene_id', format_scene_id(self.scene_id))

    def camera(self) -> Camera:
        return Camera.from_fov(int(self.width), int(self.height), float(self.hfov_deg), dist=np.asarray(self.dist))


def _optical_axis_hit(refmap, pose: Pose) -> np.ndarray | None:
    axis = pose.R[:, 2][None]
    dsm = read_dsm_window(refmap, pose.C, axis, None)
    if dsm is None:
        return None
    cast = cast_rays(dsm, pose.C, axis)
    if cast.kind[0] not in (HIT_GROUND, HIT_WALL):
        return None
    return pose.C + cast.t[0] * axis[0]


def sample_views(refmap, cfg: ViewSamplingConfig) -> list[ViewSpec]:
    """Draw ``cfg.n`` views over ``refmap`` (deterministic for ``cfg.seed``).

    Per view: a target centre inside the map's margin box, an altitude above ground, pitch, yaw
    and roll; the camera is placed back along the heading so that its axis points at the
    target, with its height set from the DSM under the camera itself.  A draw is rejected when
    the camera is off the DSM or the optical axis, ray cast through the DSM, ends outside the
    margin box.
    """
    rng = np.random.default_rng(int(cfg.seed))
    camera = cfg.camera()
    xmin, ymin, xmax, ymax = refmap.bounds
    m = cfg.margin_frac * min(xmax - xmin, ymax - ymin)
    box = (xmin + m, ymin + m, xmax - m, ymax - m)
    views = []
    for i in range(int(cfg.n)):
        for _ in range(int(cfg.tries_per_view)):
            target = np.array([rng.uniform(box[0], box[2]), rng.uniform(box[1], box[3])])
            agl = rng.uniform(*cfg.altitude_range)
            pitch = rng.uniform(*cfg.pitch_range)
            yaw = rng.uniform(*cfg.yaw_range) % 360.0
            roll = float(np.clip(rng.normal(0.0, cfg.roll_sigma_deg), -3 * cfg.roll_sigma_deg, 3 * cfg.roll_sigma_deg))
            g = float(refmap.dsm_height(target[None])[0])
            if not math.isfinite(g):
                continue
            tilt = pitch_to_tilt(pitch)
            back = np.array([math.sin(math.radians(yaw)), math.cos(math.radians(yaw))])
            tan_t = math.tan(math.radians(tilt))
            # The camera height depends on the ground under the camera, whose position depends
            # on the height: a few fixed-point steps settle it on gentle terrain.
            z = g + agl
            ok = True
            for _ in range(4):
                Cxy = target - back * (z - g) * tan_t
                gc = float(refmap.dsm_height(Cxy[None])[0])
                if not math.isfinite(gc):
                    ok = False
                    break
                z = gc + agl
            if not ok:
                continue
            Cxy = target - back * (z - g) * tan_t
            gc = float(refmap.dsm_height(Cxy[None])[0])
            if not math.isfinite(gc):
                continue
            pose = Pose.from_attitude([Cxy[0], Cxy[1], gc + agl], roll, tilt, yaw)
            centre = _optical_axis_hit(refmap, pose)
            if centre is None or not (box[0] <= centre[0] <= box[2] and box[1] <= centre[1] <= box[3]):
                continue
            views.append(ViewSpec(sample_id=f"{cfg.scene_id}_{i + 1:04d}", camera=camera, pose=pose,
                                  altitude_agl=float(agl), pitch_deg=float(pitch), yaw_deg=float(yaw),
                                  roll_deg=roll, centre=tuple(float(v) for v in centre)))
            break
        else:
            raise RuntimeError(
                f"sample_views: no valid view {i + 1} after {cfg.tries_per_view} draws; the map "
                f"({xmax - xmin:.0f} x {ymax - ymin:.0f} m) is too small for altitude {cfg.altitude_range} m "
                f"at pitch {cfg.pitch_range} deg (the camera must stay over the DSM): narrow the ranges "
                f"or use a larger map")
    return views


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Photometric:
    """Ranges of the photometric change drawn per image (uniform in each range).

    ``brightness`` is an offset in 8-bit levels, ``contrast`` a gain about mid-grey,
    ``temperature`` a relative warm (+) / cool (-) shift of the red and blue gains,
    ``blur_sigma`` a Gaussian blur in pixels, ``noise_sigma`` Gaussian noise in levels,
    ``jpeg_quality`` the JPEG round-trip quality (None: no JPEG).
    """

    gamma: tuple[float, float] = (0.8, 1.25)
    brightness: tuple[float, float] = (-18.0, 18.0)
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    temperature: tuple[float, float] = (-0.08, 0.08)
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    noise_sigma: tuple[float, float] = (0.0, 3.0)
    jpeg_quality: tuple[int, int] | None = (70, 95)
    seed: int = 0

    @classmethod
    def none(cls, seed: int = 0) -> Photometric:
        """The identity: images are written as rendered."""
        return cls(gamma=(1.0, 1.0), brightness=(0.0, 0.0), contrast=(1.0, 1.0), saturation=(1.0, 1.0),
                   temperature=(0.0, 0.0), blur_sigma=(0.0, 0.0), noise_sigma=(0.0, 0.0),
                   jpeg_quality=None, seed=seed)


def apply_photometric(image: np.ndarray, rng: np.random.Generator, cfg: Photometric) -> np.ndarray:
    """A photometrically changed copy of an RGB uint8 image (same size; geometry untouched)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"apply_photometric: expected RGB uint8 (H, W, 3), got {img.dtype} {img.shape}")
    u = lambda r: float(rng.uniform(*r))   # noqa: E731
    gamma, bright, contrast = u(cfg.gamma), u(cfg.brightness), u(cfg.contrast)
    sat, temp = u(cfg.saturation), u(cfg.temperature)
    sigma_blur, sigma_noise = u(cfg.blur_sigma), u(cfg.noise_sigma)
    quality = None if cfg.jpeg_quality is None else int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
    x = img.astype(np.float32) / 255.0
    x = np.power(x, gamma)
    x *= np.array([1.0 + temp, 1.0, 1.0 - temp], dtype=np.float32)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * sat
    x = (x - 0.5) * contrast + 0.5 + bright / 255.0
    if sigma_blur > 0.05:
        x = cv2.GaussianBlur(x, (0, 0), sigma_blur)
    if sigma_noise > 0:
        x = x + rng.normal(0.0, sigma_noise / 255.0, x.shape).astype(np.float32)
    out = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    if quality is not None:
        ok, buf = cv2.imencode('.jpg', cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("OpenCV could not encode the JPEG")
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def render_views(refmap, views: list[ViewSpec], out_dir, scene_id, photometric: Photometric | None = Photometric(),
                 progress: bool = True, *, supersample: int = 1, facade='auto', on_render=None) -> list[Path]:
    """Render each view, change it photometrically, and write ``<sample_id>.npz`` in ``out_dir``.

    One view at a time (nothing is collected in memory).  The photometric draw of view i uses
    the generator seeded with ``(photometric.seed, i)``, so a view renders the same whatever
    else is rendered with it.  ``on_render(view, render_result)``, if given, sees each render before
    its photometric change (the hard-case recorder reads what the view sees from it).  Returns the
    written paths.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sid = format_scene_id(scene_id)
    paths = []
    for i, v in enumerate(_progress(views, sid, progress)):
        path, _ = _render_one(refmap, i, views, out_dir, sid, photometric, supersample, facade, on_render)
        paths.append(path)
    return paths


def _progress(items, sid: str, on: bool):
    if not on:
        return items
    from tqdm import tqdm
    return tqdm(items, desc=f"render {sid}", unit='view')


def _render_one(refmap, i, views, out_dir, sid, photometric, supersample, facade, on_render):
    v = views[i]
    res = render_view(refmap, v.camera, v.pose, facade=facade, supersample=supersample)
    seen = None if on_render is None else on_render(v, res)
    image = res.image
    if photometric is not None:
        image = apply_photometric(image, np.random.default_rng([int(photometric.seed), i]), photometric)
    sample = sample_from_pose(v.sample_id, sid, image, v.camera, v.pose)
    return write_sample(out_dir / f"{v.sample_id}.npz", sample), seen


_WORKER: dict = {}     # one worker process's open map and the job's arguments


def _worker_start(scene_dir, mode, args):
    from ..maps import open_anyvisloc
    _WORKER['refmap'] = open_anyvisloc(scene_dir, mode)
    _WORKER['args'] = args


def _worker_render(i):
    return _render_one(_WORKER['refmap'], i, *_WORKER['args'])


def render_views_parallel(scene_dir, mode: str, views: list[ViewSpec], out_dir, scene_id, jobs: int,
                          photometric: Photometric | None = Photometric(), progress: bool = True, *,
                          supersample: int = 1, on_render=None) -> tuple[list[Path], list]:
    """:func:`render_views` of the scene folder's ``mode`` map in ``jobs`` processes (forked, each
    opening the map once); the samples are byte for byte those :func:`render_views` writes.

    ``on_render(view, render_result)`` runs in the workers: its return values come back, in view
    order, as the second item of the result (with the written paths as the first).
    """
    import multiprocessing
    if int(jobs) < 1:
        raise ValueError(f"render_views_parallel: jobs must be >= 1, got {jobs!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sid = format_scene_id(scene_id)
    args = (views, out_dir, sid, photometric, supersample, 'auto', on_render)
    with multiprocessing.get_context('fork').Pool(int(jobs), _worker_start, (scene_dir, mode, args)) as pool:
        done = list(_progress(pool.imap(_worker_render, range(len(views))), sid, progress))
    return [p for p, _ in done], [s for _, s in done]


__all__ = ['ViewSpec', 'ViewSamplingConfig', 'sample_views', 'Photometric', 'apply_photometric', 'render_views',
           'render_views_parallel']
