"""Priors for dataset samples: the true attitude and altitude with Gaussian noise, as a flight
controller would give them (docs/design.md, Replay and evaluation).

The attitude noise is the replayer's model (:func:`~anyvisloc_ros.core.camera.perturb_attitude`):
tilt and heading of the optical axis.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from anyvisloc_ros.core.camera import perturb_attitude
from anyvisloc_ros.core.localizer import Prior
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import Sample
from anyvisloc_ros.errors import ConfigError

__all__ = ['PriorNoise', 'make_prior']


@dataclass(frozen=True)
class PriorNoise:
    """Standard deviations of the noise added to each prior; ``seed`` seeds the generator.

    ``position_m`` < 0 gives no position prior (the localizer searches the whole map); 0 gives
    the true position."""

    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    altitude_m: float = 0.0
    position_m: float = -1.0
    seed: int = 0

    def __post_init__(self):
        for name in ('yaw_deg', 'pitch_deg', 'altitude_m', 'position_m'):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"prior noise {name}: must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ('yaw_deg', 'pitch_deg', 'altitude_m'):
            if getattr(self, name) < 0:
                raise ConfigError(f"prior noise {name}: a standard deviation must be >= 0, got {getattr(self, name)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ConfigError(f"prior noise seed: must be an integer, got {self.seed!r}")

    def rng(self) -> np.random.Generator:
        """A fresh generator: every scene draws the same noise sequence."""
        return np.random.default_rng(self.seed)


def make_prior(sample: Sample, refmap: ReferenceMap, noise: PriorNoise, rng: np.random.Generator,
               altitude_ref: str = 'datum') -> Prior:
    """The prior for ``sample``: its true attitude and altitude (above the datum, or above the
    DSM under the camera for ``'agl'``) plus ``noise`` drawn from ``rng``."""
    d_yaw = rng.normal(0.0, noise.yaw_deg) if noise.yaw_deg > 0 else 0.0
    d_pitch = rng.normal(0.0, noise.pitch_deg) if noise.pitch_deg > 0 else 0.0
    R_prior = perturb_attitude(sample.pose.R, d_yaw, d_pitch)
    C = sample.pose.C
    if altitude_ref == 'agl':
        ground = refmap.dsm_height(C[None, :2])[0]
        alt = float(C[2] - (ground if math.isfinite(ground) else 0.0))
    else:
        alt = float(C[2])
    alt += rng.normal(0.0, noise.altitude_m) if noise.altitude_m > 0 else 0.0
    pos = cov = None
    if noise.position_m >= 0:
        pos = C[:2] + rng.normal(0.0, noise.position_m, 2) if noise.position_m > 0 else C[:2].copy()
        s = max(noise.position_m, 1.0)
        cov = np.eye(2) * s * s
    return Prior(attitude=R_prior, altitude=alt, altitude_ref=altitude_ref,
                 position=pos, position_cov=cov)
