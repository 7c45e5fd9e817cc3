"""Read and check one sample NPZ; every problem raises :class:`AnyVisLocFormatError` naming the key."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.core.camera import (FLIP_Y, Camera, Pose, angle_between_rotations_deg, attitude_to_R,
                                       optical_axis_tilt_heading)
from anyvisloc_ros.core.npz import load_npz
from anyvisloc_ros.data.anyvisloc.reference import format_scene_id
from anyvisloc_ros.data.anyvisloc.sample import SAMPLE_NAME, PoseForm, Sample
from anyvisloc_ros.errors import AnyVisLocFormatError

__all__ = ['read_sample']

# Preference order when the data cannot tell two forms apart (only when y_local ~ 0).
_FORM_ORDER = (PoseForm.LOCAL_MIRRORED, PoseForm.LOCAL_REFLECTED, PoseForm.MAP)

# Below this tilt the heading of the optical axis is too ill-conditioned to compare.
_NADIR_TILT_DEG = 2.0
# float32-stored rotations are orthonormal to ~1e-7; anything worse than this is not a rotation.
_ORTHO_TOL = 1e-4
# Re-orthonormalize only beyond this, so float64 files written here round-trip bit-exactly.
_REORTHO_TOL = 1e-12

_REQUIRED_KEYS = ('image', 'K', 'dist', 'image_size', 'pose_c2w', 'pose_w2c', 'xyz', 'euler_deg')


def _load_npz(path: Path, trust_pickle: bool) -> dict[str, np.ndarray]:
    """Every array of the archive, eagerly and with bounded memory, so that damage surfaces here
    and names its key."""
    return load_npz(path, lambda key, problem: AnyVisLocFormatError(path, key, problem), allow_pickle=trust_pickle,
                    pickle_hint="re-run with trust_pickle=True only if you trust this file (pickle can run code)")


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
    """Read and check one ``Lxx_NNNN.npz``; every problem raises :class:`AnyVisLocFormatError`
    naming the file and the key: missing, truncated or corrupt file or entry, an entry whose
    header claims more than it holds (refused before allocating), pickled data unless
    ``trust_pickle``, a missing key, a wrong dtype or shape, a non-finite number, an image that
    disagrees with ``image_size``, a pose that is not a rotation or disagrees with the other fields.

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
    m = SAMPLE_NAME.match(path.name)
    sample_id = _text(path, data, 'sample_id', default=path.stem)
    scene_id = _text(path, data, 'scene_id', default=m['scene'] if m else sample_id.split('_')[0])
    return Sample(sample_id=sample_id, scene_id=format_scene_id(scene_id), image=image, camera=camera,
                  pose=pose, xyz_local=xyz, euler_deg=euler,
                  original_size=(int(original[0]), int(original[1])), uav_downsample=downsample,
                  path=path, pose_convention=form)
