"""What the localizer takes and gives: :class:`Frame` and :class:`Prior` in, :class:`Result` out
(with its :class:`Status` and, for a NO_FIX, its :class:`Reason`), and the :class:`Candidate`
tiles it weighed."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from anyvisloc_ros.core import pnp
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.tracking import TrackInfo


class Status(str, Enum):
    FIX = 'FIX'
    NO_FIX = 'NO_FIX'


class Reason(str, Enum):
    """Why a frame gave no fix.  The values are what logs, CSVs and diagnostics show."""

    BAD_IMAGE = 'bad_image'
    BAD_PRIOR = 'bad_prior'
    NO_GROUND = 'no_ground_in_view'
    OFF_MAP = 'off_map'
    FEW_MATCHES = 'few_matches'
    PNP_FAILED = 'pnp_failed'
    NO_CONSISTENT_CANDIDATE = 'no_consistent_candidate'
    FEW_INLIERS = 'few_inliers'
    LOW_INLIER_RATIO = 'low_inlier_ratio'
    HIGH_REPROJECTION = 'high_reprojection_error'
    ATTITUDE_MISMATCH = 'attitude_mismatch'
    ALTITUDE_MISMATCH = 'altitude_mismatch'
    JUMP = 'jump_from_last_fix'
    AMBIGUOUS = 'ambiguous'
    UNCERTAIN = 'uncertain'


@dataclass(frozen=True)
class Frame:
    image: np.ndarray          # RGB uint8 (H, W, 3)
    camera: Camera
    stamp: float = 0.0         # seconds


@dataclass(frozen=True)
class Prior:
    """What the drone's own sensors say.

    ``attitude`` is the body attitude in the map frame (R_wb, e.g. IMU orientation corrected for
    grid convergence); ``mount`` the body -> camera-optical rotation.  ``altitude`` is the
    height above ground (``altitude_ref='agl'``) or above the map datum (``'datum'``).
    ``heading_sigma_deg`` is the 1-sigma of the attitude's heading (None: the localizer's
    ``heading_sigma_deg``), e.g. of a heading already corrected by an estimated bias.
    """

    attitude: np.ndarray | None
    altitude: float
    altitude_ref: str = 'agl'
    mount: np.ndarray = field(default_factory=lambda: np.eye(3))
    position: np.ndarray | None = None       # map (x, y)
    position_cov: np.ndarray | None = None   # 2x2, m^2
    heading_sigma_deg: float | None = None

    @property
    def camera_R(self) -> np.ndarray | None:
        return None if self.attitude is None else np.asarray(self.attitude) @ np.asarray(self.mount)

    def validate(self):
        if not math.isfinite(self.altitude):
            raise ValueError(f"altitude prior is not finite ({self.altitude!r})")
        if self.altitude_ref not in ('agl', 'datum'):
            raise ValueError(f"altitude_ref must be 'agl' or 'datum', got {self.altitude_ref!r}")
        for name, R in (('attitude', self.attitude), ('mount', self.mount)):
            if R is None:
                continue
            R = np.asarray(R, dtype=np.float64)
            if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3) \
                    or np.linalg.det(R) < 0:
                raise ValueError(f"{name} prior is not a finite proper rotation")
        if self.position is not None:
            p = np.asarray(self.position, dtype=np.float64)
            if p.shape != (2,) or not np.all(np.isfinite(p)):
                raise ValueError("position prior must be two finite numbers")
        if self.position_cov is not None:
            # It sizes the search region: NaN there would empty it and read as "off the map".
            P = np.asarray(self.position_cov, dtype=np.float64)
            if P.shape != (2, 2) or not np.all(np.isfinite(P)):
                raise ValueError(f"position prior covariance must be a finite 2x2 matrix (m^2), got shape {P.shape}")
        if self.heading_sigma_deg is not None and not 0.0 <= self.heading_sigma_deg < math.inf:
            raise ValueError(f"heading sigma must be a finite number >= 0, got {self.heading_sigma_deg!r}")


@dataclass
class Candidate:
    tile_id: int
    rank: int                   # retrieval rank within its hypothesis (0 = best)
    similarity: float
    hypothesis: int             # index of the yaw hypothesis
    n_matches: int = 0
    n_inliers: int = 0
    reproj_rms: float = float('nan')
    pose: Pose | None = None
    solution: pnp.PnPSolution | None = field(default=None, repr=False)
    inlier_uv: np.ndarray | None = field(default=None, repr=False)
    inlier_xyz: np.ndarray | None = field(default=None, repr=False)
    n_agree: int = -1            # matches agreeing on a 2D similarity (-1: not checked)
    primary_inliers: int = 0     # PnP inliers with the primary matcher, before any refinement

    @property
    def floor_score(self) -> int:
        """Comparable evidence for the ambiguity gate, whether or not PnP ran."""
        return self.primary_inliers if self.pose is not None or self.n_agree < 0 else self.n_agree


@dataclass
class Result:
    status: Status
    reason: Reason | None
    detail: str = ''
    pose: Pose | None = None                 # camera pose in the map frame
    covariance: np.ndarray | None = None     # 6x6 (x, y, z, rx, ry, rz), map frame, calibrated
    n_inliers: int = 0
    n_matches: int = 0
    reproj_rms: float = float('nan')
    inliers_uv: np.ndarray | None = None     # raw pixels of the inliers
    inliers_xyz: np.ndarray | None = None    # their map points
    candidates: list[Candidate] = field(default_factory=list)
    retrieved: list[int] = field(default_factory=list)   # ranked tile ids (first hypothesis)
    level: int = -1
    view_gsd_m: float = float('nan')          # ground resolution of the matched query view
    query_gsd_m: float = float('nan')         # one camera pixel's ground footprint at the inliers' depth
    timings_ms: dict[str, float] = field(default_factory=dict)
    gates: dict[str, float] = field(default_factory=dict)
    stamp: float = 0.0
    track: TrackInfo | None = None            # the track it was localized on (None: tracking is off)

    @property
    def ok(self) -> bool:
        return self.status is Status.FIX

    @property
    def position(self) -> np.ndarray | None:
        return None if self.pose is None else self.pose.C

    @property
    def sigma_xy(self) -> float:
        """1-sigma of the horizontal error ellipse's major axis (m)."""
        if self.covariance is None:
            return float('nan')
        return float(math.sqrt(max(np.linalg.eigvalsh(self.covariance[:2, :2]).max(), 0.0)))
