"""AnyVisLoc scene folders: the reference JSON and the sample NPZs.

DESIGN.md section 4 is the specification.  The files are in the scene-local frame (x east,
y south, z up); what this module hands out (:class:`Sample.pose`) is in the ENU ``map`` frame,
converted here with the :mod:`anyvisloc_ros.core.camera` helpers.  The reference JSON keeps
its local coordinates (``MapMode``): map pixels are a local-frame concept.
"""
from __future__ import annotations

import json
import math
import os
import re
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.core.camera import (FLIP_Y, Camera, Pose, R_to_attitude, angle_between_rotations_deg,
                                       attitude_to_R, map_to_local, optical_axis_tilt_heading,
                                       tilt_to_pitch)


class AnyVisLocFormatError(ValueError):
    """A scene or sample file is malformed.  The message names the file and the field."""

    def __init__(self, path, field_name: str | None, problem: str):
        self.path = Path(path) if path is not None else None
        self.field = field_name
        where = f"{self.path}" + (f" [{field_name}]" if field_name else "")
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class MapMode:
    """One entry of ``modes`` in ``Lxx_reference.json`` (``aerial`` or ``satellite``).

    Pixel (r, c) of the map has its centre at local ``(c*rx, r*ry) + map_origin_local``;
    DSM pixel (r, c) at ``(c*dx, r*dy) + map_origin_local + dsm_origin_local``.
    """

    name: str
    map_path: Path
    dsm_path: Path
    map_resolution: tuple[float, float]
    dsm_resolution: tuple[float, float]
    map_origin_local: tuple[float, float] = (0.0, 0.0)
    dsm_origin_local: tuple[float, float] = (0.0, 0.0)
    # Keys beyond the standard six (e.g. the synthetic generator's ``facade_path``), kept verbatim.
    extra: dict = field(default_factory=dict)

    def to_json(self, scene_dir: Path) -> dict:
        def rel(p: Path) -> str:
            try:
                return str(Path(p).relative_to(scene_dir))
            except ValueError:
                return str(p)
        return {
            'map_path': rel(self.map_path),
            'dsm_path': rel(self.dsm_path),
            'map_resolution': [float(v) for v in self.map_resolution],
            'dsm_resolution': [float(v) for v in self.dsm_resolution],
            'map_origin_local': [float(v) for v in self.map_origin_local],
            'dsm_origin_local': [float(v) for v in self.dsm_origin_local],
            **self.extra,
        }


@dataclass(frozen=True)
class SceneReference:
    """A parsed ``Lxx_reference.json``."""

    path: Path
    scene_id: str
    modes: dict[str, MapMode]
    geo: dict | None = None          # the optional ``geo`` block, as written
    extra: dict = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return self.path.parent

    def mode(self, name: str) -> MapMode:
        if name not in self.modes:
            raise AnyVisLocFormatError(self.path, 'modes', f"no mode {name!r}; available: {sorted(self.modes)}")
        return self.modes[name]


_MODE_KEYS = ('map_path', 'dsm_path', 'map_resolution', 'dsm_resolution', 'map_origin_local',
              'dsm_origin_local')


def _pair(path, data: dict, key: str, default=None) -> tuple[float, float]:
    if key not in data:
        if default is not None:
            return default
        raise AnyVisLocFormatError(path, key, "missing key")
    v = data[key]
    if isinstance(v, (int, float)):
        v = [v, v]
    try:
        a, b = (float(x) for x in v)
    except (TypeError, ValueError):
        raise AnyVisLocFormatError(path, key, f"expected two numbers, got {v!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise AnyVisLocFormatError(path, key, f"values must be finite, got {v!r}")
    return a, b


def format_scene_id(scene_id) -> str:
    """``1`` / ``"1"`` / ``"L01"`` -> ``"L01"`` (the prefix of the scene's file names)."""
    s = str(scene_id)
    if s.isdigit():
        return f"L{int(s):02d}"
    return s


def find_reference_json(scene_dir) -> Path:
    scene_dir = Path(scene_dir)
    if scene_dir.is_file():
        return scene_dir
    hits = sorted(scene_dir.glob('*_reference.json'))
    if not hits:
        raise AnyVisLocFormatError(scene_dir, None, "no *_reference.json in the scene folder")
    if len(hits) > 1:
        raise AnyVisLocFormatError(scene_dir, None, f"several reference files: {[h.name for h in hits]}")
    return hits[0]


def read_reference(path) -> SceneReference:
    """Parse a reference JSON (or the scene folder that holds one) and check its map files exist."""
    path = find_reference_json(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise AnyVisLocFormatError(path, None, f"not readable JSON: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get('modes'), dict) or not data['modes']:
        raise AnyVisLocFormatError(path, 'modes', "missing or empty 'modes' object")
    modes = {}
    for name, m in data['modes'].items():
        where = f"modes.{name}"
        if not isinstance(m, dict):
            raise AnyVisLocFormatError(path, where, "must be an object")
        for key in ('map_path', 'dsm_path'):
            if key not in m:
                raise AnyVisLocFormatError(path, f"{where}.{key}", "missing key")
            f = path.parent / m[key]
            if not f.exists():
                raise AnyVisLocFormatError(path, f"{where}.{key}", f"file not found: {f}")
        mode = MapMode(
            name=name,
            map_path=path.parent / m['map_path'],
            dsm_path=path.parent / m['dsm_path'],
            map_resolution=_pair(path, m, 'map_resolution'),
            dsm_resolution=_pair(path, m, 'dsm_resolution'),
            map_origin_local=_pair(path, m, 'map_origin_local', (0.0, 0.0)),
            dsm_origin_local=_pair(path, m, 'dsm_origin_local', (0.0, 0.0)),
            extra={k: v for k, v in m.items() if k not in _MODE_KEYS},
        )
        if min(mode.map_resolution) <= 0 or min(mode.dsm_resolution) <= 0:
            raise AnyVisLocFormatError(path, f"{where}.map_resolution", "resolutions must be positive")
        modes[name] = mode
    geo = data.get('geo')
    if geo is not None and not isinstance(geo, dict):
        raise AnyVisLocFormatError(path, 'geo', "must be an object")
    sid = data.get('scene_id', path.name.split('_')[0])
    extra = {k: v for k, v in data.items() if k not in ('modes', 'geo', 'scene_id')}
    return SceneReference(path=path, scene_id=format_scene_id(sid), modes=modes, geo=geo, extra=extra)


def write_reference(scene_dir, scene_id, modes: dict[str, MapMode], geo: dict | None = None,
                    extra: dict | None = None) -> Path:
    scene_dir = Path(scene_dir)
    scene_dir.mkdir(parents=True, exist_ok=True)
    sid = format_scene_id(scene_id)
    body = {'scene_id': int(sid[1:]) if sid[1:].isdigit() else sid,
            'modes': {n: m.to_json(scene_dir) for n, m in modes.items()}}
    if geo is not None:
        body['geo'] = geo
    if extra:
        body.update(extra)
    out = scene_dir / f"{sid}_reference.json"
    out.write_text(json.dumps(body, indent=2) + "\n")
    return out


# ---------------------------------------------------------------------------------------------
# Sample NPZs (``Lxx_NNNN.npz``)
# ---------------------------------------------------------------------------------------------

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


# Preference order when the data cannot tell two forms apart (only when y_local ~ 0).
_FORM_ORDER = (PoseForm.LOCAL_MIRRORED, PoseForm.LOCAL_REFLECTED, PoseForm.MAP)

# Below this tilt the heading of the optical axis is too ill-conditioned to compare.
_NADIR_TILT_DEG = 2.0
# float32-stored rotations are orthonormal to ~1e-7; anything worse than this is not a rotation.
_ORTHO_TOL = 1e-4
# Re-orthonormalize only beyond this, so float64 files written here round-trip bit-exactly.
_REORTHO_TOL = 1e-12

_SAMPLE_NAME = re.compile(r'^(?P<scene>L\d+)_(?P<num>\d+)\.npz$')

_REQUIRED_KEYS = ('image', 'K', 'dist', 'image_size', 'pose_c2w', 'pose_w2c', 'xyz', 'euler_deg')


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


# --- reading -----------------------------------------------------------------------------------

def _load_npz(path: Path, trust_pickle: bool) -> dict[str, np.ndarray]:
    """Every array of the archive, eagerly, so that corruption surfaces here and names its key."""
    hint = "re-run with trust_pickle=True only if you trust this file (pickle can run code)"
    try:
        npz = np.load(path, allow_pickle=trust_pickle)
    except FileNotFoundError:
        raise AnyVisLocFormatError(path, None, "file not found") from None
    except ValueError as e:
        if 'pickle' in str(e).lower() and not trust_pickle:
            raise AnyVisLocFormatError(path, None, f"is a pickle, not an npz archive; {hint}") from None
        raise AnyVisLocFormatError(path, None, f"not a readable npz archive: {e}") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise AnyVisLocFormatError(path, None, f"not a readable npz archive (truncated or corrupt?): "
                                               f"{type(e).__name__}: {e}") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise AnyVisLocFormatError(path, None, f"not an npz archive (it holds a {type(npz).__name__})")
    out = {}
    with npz:
        for key in npz.files:
            try:
                out[key] = npz[key]
            except ValueError as e:
                if 'pickle' in str(e).lower() and not trust_pickle:
                    raise AnyVisLocFormatError(path, key, f"is an object array that needs pickle; {hint}") from None
                raise AnyVisLocFormatError(path, key, f"unreadable array: {e}") from None
            except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
                raise AnyVisLocFormatError(path, key, f"unreadable array (truncated or corrupt?): "
                                                      f"{type(e).__name__}: {e}") from None
    return out


def _numeric(path, data: dict, key: str, shape: tuple | None = None, *, sizes: tuple | None = None,
             finite: bool = True) -> np.ndarray:
    """``data[key]`` as float64, checked for a real numeric dtype, its shape and finiteness."""
    if key not in data:
        raise AnyVisLocFormatError(path, key, "missing key")
    a = data[key]
    if a.dtype.kind not in 'iuf' and not (a.dtype.kind == 'O' and a.size):
        raise AnyVisLocFormatError(path, key, f"expected a real numeric array, got dtype {a.dtype}")
    try:
        a = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnyVisLocFormatError(path, key, f"not convertible to numbers (dtype {data[key].dtype})") from None
    if shape is not None and a.shape != shape:
        raise AnyVisLocFormatError(path, key, f"expected shape {shape}, got {a.shape}")
    if sizes is not None:
        if a.ndim > 2 or (a.ndim == 2 and 1 not in a.shape) or a.size not in sizes:
            raise AnyVisLocFormatError(path, key, f"expected a vector of {' or '.join(map(str, sizes))} "
                                                  f"values, got shape {a.shape}")
        a = a.ravel()
    if finite and not np.all(np.isfinite(a)):
        raise AnyVisLocFormatError(path, key, f"values must be finite, got {a.tolist()}")
    return a


def _text(path, data: dict, key: str, default: str | None = None) -> str:
    if key not in data:
        if default is not None:
            return default
        raise AnyVisLocFormatError(path, key, "missing key")
    a = data[key]
    if a.size != 1:
        raise AnyVisLocFormatError(path, key, f"expected a single string, got shape {a.shape}")
    v = a.reshape(()).item()
    if isinstance(v, bytes):
        v = v.decode('utf-8', errors='replace')
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        v = int(v)  # a scene id stored as a number
    return str(v)


def _read_image(path: Path, data: dict) -> np.ndarray:
    if 'image' not in data:
        raise AnyVisLocFormatError(path, 'image', "missing key")
    img = data['image']
    if img.size:
        if img.dtype != np.uint8:
            raise AnyVisLocFormatError(path, 'image', f"expected uint8, got {img.dtype}")
        if img.ndim != 3 or img.shape[2] != 3:
            raise AnyVisLocFormatError(path, 'image', f"expected RGB (H, W, 3), got shape {img.shape}")
        return img
    # An empty image means the pixels live in a file beside the npz.
    rel = _text(path, data, 'image_relpath', default='')
    if not rel:
        raise AnyVisLocFormatError(path, 'image_relpath', "image is empty and image_relpath is missing")
    f = path.parent / rel
    if not f.is_file():
        raise AnyVisLocFormatError(path, 'image_relpath', f"image file not found: {f}")
    bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
    if bgr is None:
        raise AnyVisLocFormatError(path, 'image_relpath', f"OpenCV cannot decode the image file {f}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """Nearest orthonormal matrix with the same determinant sign (float32 files drift ~1e-7)."""
    if np.abs(R.T @ R - np.eye(3)).max() <= _REORTHO_TOL:
        return R
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _to_map(form: PoseForm, R: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The map-frame (R_map, C_map) a pose_c2w block means under ``form``."""
    if form is PoseForm.LOCAL_MIRRORED:
        return FLIP_Y @ R @ FLIP_Y, FLIP_Y @ C
    if form is PoseForm.LOCAL_REFLECTED:
        return FLIP_Y @ R, FLIP_Y @ C
    return R.copy(), C.copy()


def _attitude_mismatch(R_map: np.ndarray, euler: np.ndarray, tol: float) -> str | None:
    """Why the optical axis of ``R_map`` disagrees with euler_deg (tilt, heading), or None."""
    tilt, heading = optical_axis_tilt_heading(R_map)
    if abs(tilt - euler[1]) > tol:
        return f"optical-axis tilt {tilt:.2f} deg vs euler_deg tilt {euler[1]:.2f} deg"
    if max(tilt, euler[1]) >= _NADIR_TILT_DEG and abs(_wrap_deg(heading - euler[2])) > tol:
        return f"optical-axis heading {heading:.2f} deg vs euler_deg yaw {euler[2]:.2f} deg"
    return None


def _normalize_pose(path: Path, c2w: np.ndarray, w2c: np.ndarray, xyz: np.ndarray, euler: np.ndarray,
                    check_pose: bool, angle_tol: float, pos_tol: float) -> tuple[Pose, PoseForm]:
    """Detect the form of ``pose_c2w`` (see :class:`PoseForm`) and return the map-frame pose."""
    if np.abs(c2w[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise AnyVisLocFormatError(path, 'pose_c2w', f"bottom row must be [0, 0, 0, 1], got {c2w[3].tolist()}")
    R, C = c2w[:3, :3], c2w[:3, 3]
    ortho_err = np.abs(R.T @ R - np.eye(3)).max()
    if ortho_err > _ORTHO_TOL:
        raise AnyVisLocFormatError(path, 'pose_c2w', f"rotation block is not orthonormal "
                                                     f"(max |R^T R - I| = {ortho_err:.2e})")
    det = float(np.linalg.det(R))
    if check_pose:
        prod = c2w @ w2c
        rot_err = np.abs(prod[:3, :3] - np.eye(3)).max()
        trans_err = np.abs(prod[:3, 3]).max()
        if rot_err > 1e-5 or trans_err > pos_tol or np.abs(prod[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise AnyVisLocFormatError(path, 'pose_w2c', f"is not the inverse of pose_c2w (rotation error "
                                                         f"{rot_err:.2e}, translation error {trans_err:.3f} m)")
    centre_local = np.linalg.norm(C - xyz) <= pos_tol
    centre_flipped = np.linalg.norm(C - FLIP_Y @ xyz) <= pos_tol
    if det > 0:
        forms = [f for f, ok in ((PoseForm.LOCAL_MIRRORED, centre_local), (PoseForm.MAP, centre_flipped)) if ok]
    else:
        forms = [PoseForm.LOCAL_REFLECTED] if centre_local else []
    if not forms:
        if not check_pose:  # trust pose_c2w: the handedness alone picks the form
            form = PoseForm.LOCAL_MIRRORED if det > 0 else PoseForm.LOCAL_REFLECTED
            Rm, Cm = _to_map(form, R, C)
            return Pose(R=_orthonormal(Rm), C=Cm), form
        raise AnyVisLocFormatError(
            path, 'pose_c2w', f"camera centre {C.tolist()} (det R = {det:+.3f}) matches neither xyz "
            f"{xyz.tolist()} nor its y-flip within {pos_tol} m; accepted forms: "
            f"{[f.value for f in _FORM_ORDER]} (pass check_pose=False to trust pose_c2w)")
    candidates = []
    reasons = []
    for form in forms:
        Rm, Cm = _to_map(form, R, C)
        why = _attitude_mismatch(Rm, euler, angle_tol) if check_pose else None
        if why is None:
            candidates.append((form, Rm, Cm))
        else:
            reasons.append(f"as {form.value}: {why}")
    if not candidates:
        raise AnyVisLocFormatError(path, 'euler_deg', "disagrees with pose_c2w " + "; ".join(reasons)
                                   + f" (tolerance {angle_tol} deg; pass check_pose=False to trust pose_c2w)")
    if len(candidates) > 1:
        # Only at y_local ~ 0, with a heading the y-flip keeps (east, west, nadir): if the two
        # readings differ, the full attitude of euler_deg (roll included) has to decide.
        (f0, R0, _), (f1, R1, _) = candidates
        if angle_between_rotations_deg(R0, R1) > angle_tol:
            R_euler = attitude_to_R(*euler)
            d0, d1 = angle_between_rotations_deg(R0, R_euler), angle_between_rotations_deg(R1, R_euler)
            if abs(d0 - d1) < angle_tol:
                raise AnyVisLocFormatError(path, 'pose_c2w', f"ambiguous: fits both {f0.value} and {f1.value} "
                                                             f"and euler_deg cannot tell them apart")
            if d1 < d0:
                candidates = candidates[1:]
    form, Rm, Cm = candidates[0]
    return Pose(R=_orthonormal(Rm), C=Cm), form


def read_sample(path, *, trust_pickle: bool = False, check_pose: bool = True, angle_tol_deg: float = 2.0,
                pos_tol_m: float = 0.05) -> Sample:
    """Read and check one ``Lxx_NNNN.npz``; every problem raises :class:`AnyVisLocFormatError`.

    ``check_pose=False`` skips the cross-field pose checks (euler_deg agreement, pose_w2c being
    the inverse, and the centre matching xyz: the handedness of pose_c2w then picks the form).
    """
    path = Path(path)
    data = _load_npz(path, trust_pickle)
    for key in _REQUIRED_KEYS:
        if key not in data:
            raise AnyVisLocFormatError(path, key, f"missing key (the file has {sorted(data)})")
    image = _read_image(path, data)
    K = _numeric(path, data, 'K', (3, 3))
    dist = _numeric(path, data, 'dist', sizes=(4, 5, 8, 12, 14))
    size = _numeric(path, data, 'image_size', sizes=(2,))
    if tuple(size) != image.shape[:2]:
        raise AnyVisLocFormatError(path, 'image_size', f"says [H, W] = {size.astype(int).tolist()} but the "
                                                       f"image is {list(image.shape[:2])}")
    if 'original_size' in data:
        original = _numeric(path, data, 'original_size', sizes=(2,))
        if np.any(original <= 0) or np.any(original != np.round(original)):
            raise AnyVisLocFormatError(path, 'original_size',
                                       f"expected two positive integers, got {original.tolist()}")
    else:
        original = size
    downsample = float(_numeric(path, data, 'uav_downsample', sizes=(1,))[0]) if 'uav_downsample' in data else 1.0
    if downsample <= 0:
        raise AnyVisLocFormatError(path, 'uav_downsample', f"must be positive, got {downsample}")
    c2w = _numeric(path, data, 'pose_c2w', (4, 4))
    w2c = _numeric(path, data, 'pose_w2c', (4, 4))
    xyz = _numeric(path, data, 'xyz', sizes=(3,))
    euler = _numeric(path, data, 'euler_deg', sizes=(3,))
    try:
        camera = Camera(K=K, width=image.shape[1], height=image.shape[0], dist=dist)
    except ValueError as e:
        raise AnyVisLocFormatError(path, 'K', str(e)) from None
    pose, form = _normalize_pose(path, c2w, w2c, xyz, euler, check_pose, angle_tol_deg, pos_tol_m)
    m = _SAMPLE_NAME.match(path.name)
    sample_id = _text(path, data, 'sample_id', default=path.stem)
    scene_id = _text(path, data, 'scene_id', default=m['scene'] if m else sample_id.split('_')[0])
    return Sample(sample_id=sample_id, scene_id=format_scene_id(scene_id), image=image, camera=camera,
                  pose=pose, xyz_local=xyz, euler_deg=euler,
                  original_size=(int(original[0]), int(original[1])), uav_downsample=downsample,
                  path=path, pose_convention=form)


# --- writing -----------------------------------------------------------------------------------

def write_sample(path, sample: Sample, *, image_file: str | None = None) -> Path:
    """Write ``sample`` as an AnyVisLoc NPZ in form :attr:`PoseForm.LOCAL_MIRRORED`.

    ``path`` is the npz file, or a folder (then ``<sample_id>.npz`` inside it).  The image is
    embedded unless ``image_file`` (relative to the npz folder) is given; it is then written
    there with OpenCV and ``image_relpath`` names it.  Use a lossless format (PNG) if the file
    must read back bit-exactly.  The npz is written to a temporary name and renamed, so a crash
    never leaves a truncated sample behind.
    """
    path = Path(path)
    if path.is_dir():
        path = path / f"{sample.sample_id}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    R_local = FLIP_Y @ sample.pose.R @ FLIP_Y
    C_local = FLIP_Y @ sample.pose.C
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R_local, C_local
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R_local.T, -R_local.T @ C_local
    body = {
        'image': sample.image,
        'K': sample.camera.K,
        'dist': sample.camera.dist,
        'image_size': np.array(sample.image.shape[:2], dtype=np.int64),
        'original_size': np.array(sample.original_size, dtype=np.int64),
        'uav_downsample': np.float64(sample.uav_downsample),
        'pose_c2w': c2w,
        'pose_w2c': w2c,
        # The pose is the authority: derive xyz from it so the two can never disagree.
        'xyz': C_local,
        'euler_deg': np.asarray(sample.euler_deg, dtype=np.float64),
        'sample_id': np.str_(sample.sample_id),
        'scene_id': np.str_(sample.scene_id),
    }
    if image_file is not None:
        rel = Path(image_file)
        if rel.is_absolute() or '..' in rel.parts:
            raise ValueError(f"image_file must be a path relative to the npz folder, got {image_file!r}")
        f = path.parent / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(f), cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"OpenCV could not write the image {f} (unknown extension?)")
        body['image'] = np.zeros((0, 0, 3), dtype=np.uint8)
        body['image_relpath'] = np.str_(rel.as_posix())
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix='.npz.tmp')
    try:
        with os.fdopen(fd, 'wb') as fh:
            np.savez_compressed(fh, **body)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# --- scenes ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Scene:
    """A scene folder: its reference JSON and its sample files (sorted by sample id)."""

    reference: SceneReference
    folder: Path
    sample_paths: list[Path]

    @property
    def scene_id(self) -> str:
        return self.reference.scene_id

    def __len__(self) -> int:
        return len(self.sample_paths)


def _sample_sort_key(p: Path):
    m = _SAMPLE_NAME.match(p.name)
    return (int(m['scene'][1:]), int(m['num']), p.name) if m else (math.inf, math.inf, p.name)


VIEWS_SOURCE = 'source.json'


def is_views_folder(folder) -> bool:
    """Views rendered from another scene (``anyvisloc synth --from-scene``): samples plus a
    ``source.json`` naming the scene they belong to, and no reference of their own."""
    folder = Path(folder)
    return folder.is_dir() and (folder / VIEWS_SOURCE).is_file() and not any(folder.glob('*_reference.json'))


def views_source(folder) -> Path:
    """The scene a views folder's ``source.json`` names (relative paths are from the folder)."""
    src = Path(folder) / VIEWS_SOURCE
    try:
        scene = Path(json.loads(src.read_text())['scene'])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise AnyVisLocFormatError(src, 'scene', f"cannot read the scene it names: {e}") from None
    return scene if scene.is_absolute() else (Path(folder) / scene)


def open_scene(folder) -> Scene:
    """Open a scene folder, or a views folder (its reference is the scene ``source.json`` names).
    Samples are the ``Lxx_NNNN.npz`` in it or one folder below (other npz, such as gallery caches,
    are ignored), in numeric sample-id order."""
    folder = Path(folder)
    if is_views_folder(folder):
        reference = read_reference(views_source(folder))
    else:
        reference = read_reference(folder)
        folder = reference.folder
    found = [p for p in folder.glob('*.npz') if _SAMPLE_NAME.match(p.name)]
    found += [p for p in folder.glob('*/*.npz') if _SAMPLE_NAME.match(p.name)]
    return Scene(reference=reference, folder=folder, sample_paths=sorted(found, key=_sample_sort_key))


def find_scenes(root) -> list[Path]:
    """Scene folders (holding a ``*_reference.json``) and views folders (``source.json``): ``root`` itself if it is one, else
    the scenes up to two levels below it, sorted by path.  Raises if there are none."""
    root = Path(root)
    if not root.is_dir():
        raise AnyVisLocFormatError(root, None, "not a folder")
    if any(root.glob('*_reference.json')) or is_views_folder(root):
        return [root]
    hits = {p.parent for pattern in ('*/*_reference.json', '*/*/*_reference.json') for p in root.glob(pattern)}
    hits |= {p.parent for pattern in ('*/' + VIEWS_SOURCE, '*/*/' + VIEWS_SOURCE) for p in root.glob(pattern)
             if is_views_folder(p.parent)}
    if not hits:
        raise AnyVisLocFormatError(root, None, "no scene folders (with a *_reference.json) here or two levels below")
    return sorted(hits)


def iter_samples(scene_or_paths, **read_kw) -> Iterator[tuple[Path, Sample | AnyVisLocFormatError]]:
    """Yield ``(path, sample)``, or ``(path, error)`` for a bad file: never raises for bad data,
    so that callers report and skip.  Accepts a :class:`Scene`, a scene folder, or paths."""
    if isinstance(scene_or_paths, Scene):
        paths = scene_or_paths.sample_paths
    elif isinstance(scene_or_paths, (str, os.PathLike)) and Path(scene_or_paths).is_dir():
        paths = open_scene(scene_or_paths).sample_paths
    elif isinstance(scene_or_paths, (str, os.PathLike)):
        paths = [scene_or_paths]
    else:
        paths = scene_or_paths
    for p in paths:
        p = Path(p)
        try:
            yield p, read_sample(p, **read_kw)
        except AnyVisLocFormatError as e:
            yield p, e
