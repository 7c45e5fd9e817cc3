"""Composites one window of a mode's map: ground, water, roads, paint, hedges, cars, buildings, trees,
then light and the mode's look; returns the RGB, height-field and facade rasters."""
from __future__ import annotations

import cv2
import numpy as np

from .buildings import draw_buildings
from .canvas import Canvas, RasterWindow, Window
from .ground import composite, draw_fields, draw_markings, draw_water, texture
from .layout import TownLayout
from .lighting import light, pads
from .palette import AREA_ORDER, HAZE
from .spec import TownSpec, check_mode
from .vegetation import draw_trees
from .vehicles import draw_cars


def _check_layout(layout: TownLayout, spec: TownSpec):
    ls = layout.spec
    if (ls.seed, ls.size_px, ls.gsd) != (spec.seed, spec.size_px, spec.gsd):
        raise ValueError(f"rasterize: the layout was made from TownSpec(seed={ls.seed}, size_px={ls.size_px}, "
                         f"gsd={ls.gsd}), not from the spec given (seed={spec.seed}, size_px={spec.size_px}, "
                         f"gsd={spec.gsd})")


def rasterize_window(layout: TownLayout, spec: TownSpec, window: Window | tuple | None = None,
                     mode: str = 'aerial', *, season: str | None = None) -> RasterWindow:
    """Render one window of a mode's map (all four rasters).  See :func:`rasterize`.

    ``season`` ('summer' or 'autumn') overrides the mode's own (aerial summer, satellite autumn)."""
    check_mode(mode)
    if season not in (None, 'summer', 'autumn'):
        raise ValueError(f"rasterize: season must be 'summer' or 'autumn', got {season!r}")
    _check_layout(layout, spec)
    n = spec.mode_size_px(mode)
    if window is None:
        window = Window(0, 0, n, n)
    elif not isinstance(window, Window):
        window = Window(*(int(v) for v in window))
    if (window.rows < 1 or window.cols < 1 or window.row0 < 0 or window.col0 < 0
            or window.row0 + window.rows > n or window.col0 + window.cols > n):
        raise ValueError(f"rasterize: window {window} is outside the {mode} map of {n} x {n} px")
    pt, pb, pl, pr = pads(layout, spec, mode)
    ctx = Canvas(layout, spec, mode, window.row0 - pt, window.col0 - pl,
                 window.rows + pt + pb, window.cols + pl + pr, season)
    L = layout
    ground = L.terrain.grid(ctx.xs, ctx.ys)
    full = (slice(None), slice(None))
    rgb = texture(ctx, 'meadow', *full)
    draw_fields(ctx, rgb)
    areas = [L.areas[i] for i in ctx.select(L.index.areas)]
    for mat in AREA_ORDER:
        polys = [a.polygon for a in areas if a.material == mat]
        if polys:
            composite(ctx, rgb, ctx.poly_mask(polys), mat)
    lines = [L.lines[i] for i in ctx.select(L.index.lines)]
    for mat in ('track', 'path'):
        ls = [(ln.points, ln.width) for ln in lines if ln.material == mat]
        if ls:
            composite(ctx, rgb, ctx.line_mask(ls), mat)
    dsm = draw_water(ctx, rgb, ground)
    roads = [L.roads[i] for i in ctx.select(L.index.roads)]
    for mat, sel, width in (
            ('track', lambda r: r.kind == 'country', lambda r: r.width + 1.6),
            ('sidewalk', lambda r: r.sidewalk > 0, lambda r: r.width + 2 * (r.sidewalk + r.curb)),
            ('curb', lambda r: r.curb > 0, lambda r: r.width + 2 * r.curb),
            ('asphalt', lambda r: True, lambda r: r.width)):
        ls = [(r.points, width(r)) for r in roads if sel(r)]
        if ls:
            composite(ctx, rgb, ctx.line_mask(ls), mat)
    draw_markings(ctx, rgb)
    for mat in ('pool_rim', 'pool'):
        polys = [a.polygon for a in areas if a.material == mat]
        if polys:
            composite(ctx, rgb, ctx.poly_mask(polys), mat)
    for mat in ('hedge', 'fence'):
        ls = [ln for ln in lines if ln.material == mat]
        if not ls:
            continue
        composite(ctx, rgb, ctx.line_mask([(ln.points, ln.width) for ln in ls]), mat)
        himg = np.zeros((ctx.H, ctx.W), np.float32)
        for ln in ls:
            for sl, sub in ctx.stamp_line(ln.points, ctx.thickness(ln.width), aa=False):
                himg[sl][sub > 0] = ln.height
        np.copyto(dsm, np.maximum(dsm, dsm + himg), where=himg > 0)
    fac = np.zeros((ctx.H, ctx.W, 3), np.uint8)
    sty = np.zeros((ctx.H, ctx.W), np.uint8)
    draw_cars(ctx, rgb, dsm)
    draw_buildings(ctx, rgb, dsm, fac, sty)
    draw_trees(ctx, rgb, dsm)
    rgb = light(ctx, rgb, dsm)
    if mode == 'satellite':
        rgb = cv2.GaussianBlur(rgb, (0, 0), 0.8)
        grey = rgb.mean(axis=2, keepdims=True)
        rgb = (grey + np.float32(0.85) * (rgb - grey)) * np.float32(0.9) + np.float32(0.1) * HAZE
    rgb += ctx.noises[4][..., None] * np.float32(5.0)
    cr = slice(pt, pt + window.rows), slice(pl, pl + window.cols)
    out = np.clip(rgb[cr] + np.float32(0.5), 0, 255).astype(np.uint8)
    return RasterWindow(rgb=out, dsm=np.ascontiguousarray(dsm[cr], np.float32),
                        facade=np.ascontiguousarray(fac[cr]), facade_style=np.ascontiguousarray(sty[cr]))


def rasterize(layout: TownLayout, spec: TownSpec, window=None, mode: str = 'aerial'
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One window of the mode's map: (RGB uint8, height field float32, facade RGB uint8).

    ``window`` is a :class:`Window` or ``(row0, col0, rows, cols)`` in the mode's map pixels (default:
    the whole map).  The height field is on the map's pixel grid (terrain + buildings + canopy + cars);
    :func:`generate_town` block-averages it to the mode's DSM resolution.  Windows render with a halo
    wide enough for the longest shadow, so adjacent windows join exactly.
    """
    r = rasterize_window(layout, spec, window, mode)
    return r.rgb, r.dsm, r.facade


__all__ = ['rasterize_window', 'rasterize']
