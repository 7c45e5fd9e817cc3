"""One AnyVisLoc query (:class:`Sample`) and the forms its stored pose may take."""
from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from anyvisloc_ros.core.camera import Camera, Pose, R_to_attitude, map_to_local, tilt_to_pitch
from anyvisloc_ros.data.anyvisloc.reference import format_scene_id

__all__ = ['SAMPLE_NAME', 'PoseForm', 'Sample', 'sample_from_pose']

#: ``Lxx_NNNN.npz``: the file name of a sample (other npz in a scene folder are not samples).
SAMPLE_NAME = re.compile(r'^(?P<scene>L\d+)_(?P<num>\d+)\.npz$')


class PoseForm(str, Enum):
    """The forms of ``pose_c2w`` the reader accepts (detected per sample, never assumed).

    ``R_map`` / ``C_map`` below are the camera-to-map rotation and centre of :class:`Pose`;
    ``F`` is :data:`~anyvisloc_ros.core.camera.FLIP_Y`.
    """

    #: centre = ``xyz`` (local), det +1, ``R = F R_map F``: a y-mirrored camera in the left-handed
    #: local frame.  The only proper rotation that keeps both the local frame and the centre;
    #: :func:`write_sample` writes this form.
    LOCAL_MIRRORED = 'local_mirrored'
    #: centre = ``xyz`` (local), det -1, ``R = F R_map``: a right-handed camera written straight
    #: into the left-handed local frame.
    LOCAL_REFLECTED = 'local_reflected'
    #: centre = ``F xyz``, det +1, ``R = R_map``: already in the right-handed (x, -y, z) frame the
    #: benchmark solves PnP in (which is the ENU ``map`` frame).
    MAP = 'map'


@dataclass(frozen=True, eq=False)
class Sample:
    """One UAV query: image, intrinsics and the ground-truth pose in the ENU ``map`` frame."""

    sample_id: str
    scene_id: str
    image: np.ndarray            # RGB uint8 (H, W, 3)
    camera: Camera
    pose: Pose                   # map frame (x east, y north, z up), det +1
    xyz_local: np.ndarray        # (3,) scene-local (x east, y south, z up), as stored
    euler_deg: np.ndarray        # (3,) [roll, tilt_from_nadir, yaw clockwise from north]
    original_size: tuple[int, int]
    uav_downsample: float
    path: Path | None = None
    # Which form the file's pose_c2w was in (see PoseForm); write_sample always writes LOCAL_MIRRORED.
    pose_convention: PoseForm = PoseForm.LOCAL_MIRRORED

    def __post_init__(self):
        img = self.image
        if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3
                and img.shape[2] == 3):
            raise ValueError(f"sample {self.sample_id}: image must be RGB uint8 (H, W, 3), got "
                             f"{getattr(img, 'dtype', type(img))} {getattr(img, 'shape', '')}")
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"sample {self.sample_id}: image is {img.shape[1]}x{img.shape[0]} but the "
                             f"camera is {self.camera.width}x{self.camera.height}")
        xyz = np.asarray(self.xyz_local, dtype=np.float64).reshape(3)
        eul = np.asarray(self.euler_deg, dtype=np.float64).reshape(3)
        object.__setattr__(self, 'xyz_local', xyz)
        object.__setattr__(self, 'euler_deg', eul)
        object.__setattr__(self, 'original_size', tuple(int(v) for v in self.original_size))
        object.__setattr__(self, 'uav_downsample', float(self.uav_downsample))
        object.__setattr__(self, 'pose_convention', PoseForm(self.pose_convention))
        if self.path is not None:
            object.__setattr__(self, 'path', Path(self.path))

    @property
    def roll_deg(self) -> float:
        return float(self.euler_deg[0])

    @property
    def tilt_deg(self) -> float:
        """Tilt of the optical axis from nadir (0 = straight down), as the benchmark code uses it."""
        return float(self.euler_deg[1])

    @property
    def pitch_deg(self) -> float:
        """Pitch from the horizontal (90 = nadir), as the paper and the issues quote it."""
        return tilt_to_pitch(self.tilt_deg)

    @property
    def yaw_deg(self) -> float:
        return float(self.euler_deg[2])

    @property
    def altitude(self) -> float:
        """z of the camera (heights in the public release are shifted by the mean DSM elevation)."""
        return float(self.pose.C[2])


def sample_from_pose(sample_id, scene_id, image, camera: Camera, pose: Pose,
                     original_size=None, uav_downsample: float = 1.0) -> Sample:
    """Build a sample from a map-frame pose, deriving ``xyz_local`` and ``euler_deg`` from it.

    ``original_size`` defaults to the image size times ``uav_downsample`` (the factor the
    stored image was shrunk by).
    """
    if original_size is None:
        original_size = (int(round(camera.height * uav_downsample)), int(round(camera.width * uav_downsample)))
    roll, tilt, yaw = R_to_attitude(pose.R)
    return Sample(sample_id=str(sample_id), scene_id=format_scene_id(scene_id), image=image,
                  camera=camera, pose=pose, xyz_local=map_to_local(pose.C),
                  euler_deg=np.array([roll, tilt, yaw]), original_size=original_size,
                  uav_downsample=uav_downsample)
