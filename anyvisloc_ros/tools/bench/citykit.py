"""The city-size map and its views, shared by ``anyvisloc bench city`` and ``anyvisloc bench scale``
(not a benchmark itself).

Rendering a town directly at 40000 x 40000 px and 0.07 m/px takes about two hours on one core
(12-22 s per 2048 px block, 400 blocks; measured 2026-12-16).  :func:`make_city` therefore renders
the town at ``base_gsd`` (0.28 m/px, 10000 px, seed 5) and upsamples its aerial map ``factor``
times (bilinear, pixel centres kept) into a 40000 px GeoTIFF at 0.07 m/px, streamed in row strips.
The DSM is the town's own (0.56 m cells), the satellite mode the town's.  The map has the size
and the GSD of a city map; its finest detail is that of the 0.28 m/px rendering.
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.result import Frame, Prior
from anyvisloc_ros.data.anyvisloc import find_reference_json, read_reference, write_reference
from anyvisloc_ros.data.anyvisloc.reference import MapMode
from anyvisloc_ros.data.synthetic import render
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town

__all__ = ['CAMERA', 'CitySpec', 'MemorySampler', 'View', 'city_views', 'make_city', 'status_kb']

#: The views' camera: 640 x 480, 70 degrees across, as the 'fast' preset's queries.
CAMERA = Camera.from_fov(640, 480, 70.0)
_STRIP_ROWS = 1024


@dataclass(frozen=True)
class CitySpec:
    seed: int = 5
    base_px: int = 10000
    base_gsd: float = 0.28
    factor: int = 4

    @property
    def size_px(self) -> int:
        return self.base_px * self.factor

    @property
    def gsd(self) -> float:
        return self.base_gsd / self.factor


def status_kb(key: str, pid: str = 'self') -> int:
    """A ``/proc/<pid>/status`` line in kB (VmRSS, VmHWM, RssAnon ...); 0 when absent."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith(key + ':'):
            return int(line.split()[1])
    return 0


class MemorySampler:
    """Peak ``RssAnon`` (heap: what must stay bounded) and ``VmRSS`` (also file-backed pages of
    memory maps, which the kernel drops under pressure), sampled every ``period_s``."""

    def __init__(self, period_s: float = 0.05):
        self.period = period_s
        self.peak_anon = self.peak_rss = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak_anon = max(self.peak_anon, status_kb('RssAnon'))
            self.peak_rss = max(self.peak_rss, status_kb('VmRSS'))
            time.sleep(self.period)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def make_city(root, spec: CitySpec = CitySpec(), log=print) -> tuple[Path, dict]:
    """The city scene folder under ``root`` (made unless there), and the seconds each step took."""
    root = Path(root)
    city = root / f"city_{spec.size_px}"
    times = {}
    try:
        find_reference_json(city)
        return city, times
    except ValueError:
        pass
    base = root / f"town_{spec.base_px}_{spec.base_gsd}"
    try:
        find_reference_json(base)
    except ValueError:
        t = time.perf_counter()
        generate_town(TownSpec(seed=spec.seed, size_px=spec.base_px, gsd=spec.base_gsd, dsm_gsd=2 * spec.base_gsd),
                      base, map_format='geotiff')
        times['render_town_s'] = time.perf_counter() - t
        log(f"rendered the {spec.base_px} px town at {spec.base_gsd} m/px in {times['render_town_s']:.0f} s")
    t = time.perf_counter()
    city.mkdir(parents=True, exist_ok=True)
    ref = read_reference(base)
    src = ref.mode('aerial')
    _upsample_tif(src.map_path, city / 'aerial_map.tif', spec.factor, spec.gsd)
    for name in ('aerial_dsm.npy', *(p.name for p in _mode_files(ref.mode('satellite')))):
        if not (city / name).exists():
            os.link(base / name, city / name)
    # Pixel (0, 0) of the base covers [-g/2, g/2]; its first upsampled pixel is centred f-1 halves
    # of a fine pixel inside that edge.  The DSM stays where it was on the ground.
    g = spec.gsd
    shift = -(spec.factor - 1) / 2.0 * g
    aerial = MapMode(name='aerial', map_path=city / 'aerial_map.tif', dsm_path=city / 'aerial_dsm.npy',
                     map_resolution=(g, g), dsm_resolution=src.dsm_resolution,
                     map_origin_local=(src.map_origin_local[0] + shift, src.map_origin_local[1] + shift),
                     dsm_origin_local=(src.dsm_origin_local[0] - shift, src.dsm_origin_local[1] - shift))
    sat = ref.mode('satellite')
    satellite = MapMode(name='satellite', map_path=city / sat.map_path.name, dsm_path=city / sat.dsm_path.name,
                        map_resolution=sat.map_resolution, dsm_resolution=sat.dsm_resolution,
                        map_origin_local=sat.map_origin_local, dsm_origin_local=sat.dsm_origin_local)
    extra = dict(ref.extra)
    extra['city'] = {'upsampled_from': str(base), 'factor': spec.factor, 'base_gsd': spec.base_gsd,
                     'interpolation': 'bilinear (cv2.INTER_LINEAR), pixel centres kept'}
    write_reference(city, ref.scene_id, {'aerial': aerial, 'satellite': satellite}, geo=ref.geo, extra=extra)
    times['upsample_s'] = time.perf_counter() - t
    log(f"upsampled it {spec.factor}x to {spec.size_px} px at {g} m/px in {times['upsample_s']:.0f} s")
    return city, times


def _mode_files(m: MapMode) -> list[Path]:
    return [m.map_path, m.dsm_path]


def _upsample_tif(src_path: Path, out: Path, f: int, gsd: float) -> None:
    """``src`` (a GeoTIFF) ``f`` times larger, as an uncompressed tiled GeoTIFF with average
    overviews, written strip by strip (bounded memory).  Uncompressed: a PNG of this size takes
    tens of minutes to deflate on one core, and tiles are read faster without inflating."""
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.transform import Affine
    from rasterio.windows import Window
    tmp = out.with_name(out.name + '.tmp')
    with rasterio.Env(GDAL_CACHEMAX=64), rasterio.open(src_path) as ds:
        h, w = ds.height, ds.width
        t = ds.transform
        profile = dict(driver='GTiff', width=w * f, height=h * f, count=3, dtype='uint8', crs=ds.crs,
                       transform=Affine(gsd, 0.0, t.c, 0.0, -gsd, t.f), tiled=True, blockxsize=512,
                       blockysize=512, photometric='RGB', BIGTIFF='YES')
        with rasterio.open(tmp, 'w', **profile) as dst:
            step = _STRIP_ROWS // f
            for b in range(0, h, step):
                # One source row of margin each side, so the strip interpolates like the whole image.
                lo, hi = max(0, b - 1), min(h, b + step + 1)
                rows = np.moveaxis(ds.read([1, 2, 3], window=Window(0, lo, w, hi - lo)), 0, -1)
                big = cv2.resize(np.ascontiguousarray(rows), (w * f, (hi - lo) * f), interpolation=cv2.INTER_LINEAR)
                # cv2 puts output row y at source row (y + 0.5) / f - 0.5, the whole image's rule
                # when the strip starts at a source row; the margin rows are cut off again.
                keep = big[(b - lo) * f:(b - lo) * f + (min(h, b + step) - b) * f]
                dst.write(np.moveaxis(keep, -1, 0), window=Window(0, b * f, w * f, len(keep)))
            dst.build_overviews([2, 4, 8, 16, 32], Resampling.average)
    os.replace(tmp, out)


# -- views -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class View:
    frame: Frame
    pose: Pose
    agl: float

    def prior(self, sigma_m: float | None) -> Prior:
        """The IMU attitude and height; with ``sigma_m``, a position prior that far off."""
        if sigma_m is None:
            return Prior(attitude=self.pose.R, altitude=self.agl)
        off = np.random.default_rng(int(self.frame.stamp)).normal(0.0, sigma_m, 2)
        return Prior(attitude=self.pose.R, altitude=self.agl, position=self.pose.C[:2] + off,
                     position_cov=np.eye(2) * sigma_m ** 2)


def city_views(refmap, n: int, cache: Path, seed: int = 0, inner: float = 0.8) -> list[View]:
    """``n`` views rendered from the map (ray cast over its DSM): 120-250 m above ground, nadir to
    35 degrees tilt, any heading, over the middle ``inner`` of the map's width.  Kept in ``cache``
    for reruns."""
    cache = Path(cache)
    if cache.exists():
        z = np.load(cache)
        if len(z['images']) >= n:
            return [View(Frame(z['images'][i], CAMERA, float(i)), Pose(z['R'][i], z['C'][i]), float(z['agl'][i]))
                    for i in range(n)]
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = refmap.bounds
    views = []
    m = (1.0 - inner) / 2.0
    for i in range(n):
        x = rng.uniform(xmin + m * (xmax - xmin), xmax - m * (xmax - xmin))
        y = rng.uniform(ymin + m * (ymax - ymin), ymax - m * (ymax - ymin))
        agl, tilt, yaw = rng.uniform(120, 250), rng.choice([0.0, rng.uniform(15, 35)]), rng.uniform(0, 360)
        ground = float(refmap.dsm_height(np.array([[x, y]]))[0])
        pose = Pose.from_attitude([x, y, ground + agl], 0.0, tilt, yaw)
        img = render.render_view(refmap, CAMERA, pose).image
        views.append(View(Frame(img, CAMERA, float(i)), pose, agl))
    np.savez(cache, images=np.stack([v.frame.image for v in views]), R=np.stack([v.pose.R for v in views]),
             C=np.stack([v.pose.C for v in views]), agl=np.array([v.agl for v in views]))
    return views

