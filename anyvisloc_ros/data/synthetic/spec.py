"""The town's parameters (:class:`TownSpec`) and its per-mode derived values (GSD, DSM cell, sun, offset).

Satellite misregistration: satellite pixel (r, c) shows the world at local
``(c * satellite_gsd, r * satellite_gsd) + satellite_shift_m`` while the reference JSON states
``(c * satellite_gsd, r * satellite_gsd)``; the shift is recorded in the ``synthetic`` JSON block.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GENERATOR_VERSION = 1
MODES = ('aerial', 'satellite')

# Facade styles: the id is stored in ``<mode>_facade_style.png``; the table goes to the JSON.
FACADE_STYLES = {
    1: {'name': 'plaster_house', 'floor_height_m': 2.9, 'window_spacing_m': 2.8, 'window_size_m': [1.1, 1.3]},
    2: {'name': 'brick_house', 'floor_height_m': 2.9, 'window_spacing_m': 2.6, 'window_size_m': [1.0, 1.4]},
    3: {'name': 'timber_house', 'floor_height_m': 2.8, 'window_spacing_m': 3.0, 'window_size_m': [0.9, 1.2]},
    4: {'name': 'office_glass', 'floor_height_m': 3.4, 'window_spacing_m': 1.5, 'window_size_m': [1.4, 2.6]},
    5: {'name': 'concrete_block', 'floor_height_m': 3.2, 'window_spacing_m': 2.4, 'window_size_m': [1.4, 1.5]},
    6: {'name': 'industrial_metal', 'floor_height_m': 4.5, 'window_spacing_m': 6.0, 'window_size_m': [2.0, 1.0]},
    7: {'name': 'shed', 'floor_height_m': 2.4, 'window_spacing_m': 0.0, 'window_size_m': [0.0, 0.0]},
}


def _int_ratio(num: float, den: float, num_name: str, den_name: str) -> int:
    k = num / den
    if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6:
        raise ValueError(f"TownSpec.{num_name} ({num}) must be an integer multiple of TownSpec.{den_name} "
                         f"({den}): each DSM pixel covers k x k map pixels")
    return int(round(k))


@dataclass(frozen=True)
class TownSpec:
    seed: int = 0
    size_px: int = 2048            # aerial map is size_px x size_px
    gsd: float = 0.25              # aerial map metres/pixel
    dsm_gsd: float = 0.5           # aerial DSM ("fine")
    satellite_gsd: float = 0.4     # 0.3-0.5 m, as in the paper
    satellite_dsm_gsd: float = 30.0
    satellite_shift_m: tuple[float, float] | None = None   # None = seeded random of 1.3-2.7 m
    scene_id: str = 'L01'
    # Sun (azimuth clockwise from north, elevation), degrees.  The satellite's sun differs so its
    # shadows differ from the aerial ones.
    aerial_sun_deg: tuple[float, float] = (225.0, 52.0)
    satellite_sun_deg: tuple[float, float] = (160.0, 38.0)

    def __post_init__(self):
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"TownSpec.seed must be a non-negative integer, got {self.seed!r}")
        if int(self.size_px) < 32:
            raise ValueError(f"TownSpec.size_px must be >= 32, got {self.size_px}")
        for name in ('gsd', 'dsm_gsd', 'satellite_gsd', 'satellite_dsm_gsd'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TownSpec.{name} must be a positive number, got {v!r}")
        _int_ratio(self.dsm_gsd, self.gsd, 'dsm_gsd', 'gsd')
        _int_ratio(self.satellite_dsm_gsd, self.satellite_gsd, 'satellite_dsm_gsd', 'satellite_gsd')
        for name in ('aerial_sun_deg', 'satellite_sun_deg'):
            az, el = getattr(self, name)
            if not (5.0 <= el <= 85.0):
                raise ValueError(f"TownSpec.{name}: elevation must be in [5, 85] degrees, got {el}")
        if self.satellite_shift_m is not None and len(self.satellite_shift_m) != 2:
            raise ValueError(f"TownSpec.satellite_shift_m must be (dx, dy) metres, got {self.satellite_shift_m!r}")

    @property
    def extent_m(self) -> float:
        return self.size_px * self.gsd

    def mode_gsd(self, mode: str) -> float:
        return self.gsd if check_mode(mode) == 'aerial' else self.satellite_gsd

    def mode_dsm_gsd(self, mode: str) -> float:
        return self.dsm_gsd if check_mode(mode) == 'aerial' else self.satellite_dsm_gsd

    def dsm_factor(self, mode: str) -> int:
        return int(round(self.mode_dsm_gsd(mode) / self.mode_gsd(mode)))

    def mode_size_px(self, mode: str) -> int:
        if check_mode(mode) == 'aerial':
            return int(self.size_px)
        return max(1, int(round(self.extent_m / self.satellite_gsd)))

    def resolved_shift(self) -> tuple[float, float]:
        """The satellite misregistration (dx east, dy south) in metres."""
        if self.satellite_shift_m is not None:
            return float(self.satellite_shift_m[0]), float(self.satellite_shift_m[1])
        rng = np.random.default_rng([int(self.seed), 0x5A7E])
        mag, ang = rng.uniform(1.3, 2.7), rng.uniform(0, 2 * np.pi)
        return round(float(mag * np.cos(ang)), 4), round(float(mag * np.sin(ang)), 4)

    def mode_offset(self, mode: str) -> tuple[float, float]:
        return (0.0, 0.0) if check_mode(mode) == 'aerial' else self.resolved_shift()

    def mode_sun(self, mode: str) -> tuple[float, float]:
        return self.aerial_sun_deg if check_mode(mode) == 'aerial' else self.satellite_sun_deg


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


__all__ = ['GENERATOR_VERSION', 'MODES', 'FACADE_STYLES', 'TownSpec', 'check_mode']
