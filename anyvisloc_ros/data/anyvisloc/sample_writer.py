"""Write a sample NPZ (atomically: a crash never leaves a truncated sample behind)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.core.camera import FLIP_Y
from anyvisloc_ros.data.anyvisloc.sample import Sample

__all__ = ['write_sample']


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
