"""Images: sensor_msgs/Image and CompressedImage -> RGB uint8 (H, W, 3), and back."""
from __future__ import annotations

import cv2
import numpy as np

from anyvisloc_ros.codec.errors import InputError

#: encoding -> (channels, cv2 conversion to RGB or None)
RAW_ENCODINGS = {
    'rgb8': (3, None),
    'bgr8': (3, cv2.COLOR_BGR2RGB),
    'mono8': (1, cv2.COLOR_GRAY2RGB),
    'rgba8': (4, cv2.COLOR_RGBA2RGB),
    'bgra8': (4, cv2.COLOR_BGRA2RGB),
}

#: image_transport's format string of the JPEGs this package writes.
JPEG_FORMAT = 'rgb8; jpeg compressed bgr8'
#: A compressed image whose header declares more pixels than this is refused before decoding
#: (OpenCV allocates the declared size first; a corrupt header could ask for gigabytes).
MAX_DECODED_PX = 1 << 26

_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
# JPEG start-of-frame markers (baseline, extended, progressive, lossless ...); C4, C8, CC are not frames.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _buffer(data) -> np.ndarray:
    # rclpy gives array('B') or bytes, rosbags a numpy array, mcap_ros2 bytes or a list.
    if isinstance(data, np.ndarray):
        return data.astype(np.uint8, copy=False).ravel()
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.frombuffer(bytes(data), dtype=np.uint8)


def decode_compressed(msg) -> np.ndarray:
    """CompressedImage (jpeg/png, any image_transport ``format`` string) -> RGB uint8.

    Raises :class:`InputError`: ``bad_encoding`` for a video format, ``empty_image`` for no data,
    ``corrupt_image`` for data that is not a PNG or JPEG, declares more than
    :data:`MAX_DECODED_PX` pixels (refused before anything is allocated), or does not decode."""
    fmt = (msg.format or '').lower()
    # image_transport formats read "jpeg", "png" or "<enc>; jpeg compressed <enc>"; anything else
    # (h264, theora, ...) is a video codec that is not decoded here.
    if fmt and not any(k in fmt for k in ('jpeg', 'jpg', 'png')):
        raise InputError('bad_encoding', f"CompressedImage format {msg.format!r} is not JPEG or PNG "
                                         "(video transports such as h264 or theora are not supported)")
    buf = _buffer(msg.data)
    if buf.size == 0:
        raise InputError('empty_image', f"CompressedImage (format {msg.format!r}) has no data")
    w, h = _declared_size(buf, msg.format)
    if w * h > MAX_DECODED_PX or w == 0 or h == 0:
        raise InputError('corrupt_image', f"CompressedImage (format {msg.format!r}): its header declares "
                                          f"{w}x{h} px (at most {MAX_DECODED_PX} px are decoded)")
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError('corrupt_image', f"CompressedImage (format {msg.format!r}): could not decode "
                                          f"{buf.size} bytes as an image (corrupt or unsupported codec)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _declared_size(buf: np.ndarray, fmt) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame, without decoding; any other
    data is refused (the ``format`` field promises JPEG or PNG)."""
    head = buf[:24].tobytes()
    if head.startswith(_PNG_MAGIC) and len(head) >= 24 and head[12:16] == b'IHDR':
        return int.from_bytes(head[16:20], 'big'), int.from_bytes(head[20:24], 'big')
    if head.startswith(b'\xff\xd8'):
        data = buf.tobytes()
        i = 2
        while i + 9 <= len(data) and data[i] == 0xFF:
            marker, length = data[i + 1], int.from_bytes(data[i + 2:i + 4], 'big')
            if marker in _JPEG_SOF:
                return int.from_bytes(data[i + 7:i + 9], 'big'), int.from_bytes(data[i + 5:i + 7], 'big')
            if marker == 0xFF:   # fill byte
                i += 1
                continue
            i += 2 + length
    raise InputError('corrupt_image', f"CompressedImage (format {fmt!r}): could not decode {buf.size} bytes: "
                                      "not a PNG or a JPEG with a frame header (corrupt or unsupported codec)")


def decode_raw(msg) -> np.ndarray:
    """sensor_msgs/Image in rgb8/bgr8/mono8/rgba8/bgra8 -> RGB uint8 (a copy).

    Raises :class:`InputError`: ``bad_encoding`` for another encoding, ``empty_image`` for a zero
    size, ``bad_image`` when step or the data are shorter than the size says (nothing larger than
    the message is ever allocated)."""
    enc = str(msg.encoding).strip().lower()
    if enc not in RAW_ENCODINGS:
        raise InputError('bad_encoding', f"Image encoding {msg.encoding!r} is not supported "
                                         f"(use one of {', '.join(RAW_ENCODINGS)})")
    ch, conv = RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise InputError('empty_image', f"Image is {w}x{h}")
    if step < w * ch:
        raise InputError('bad_image', f"Image step {step} is smaller than width*channels = {w * ch}")
    buf = _buffer(msg.data)
    if buf.size < step * h:
        raise InputError('bad_image', f"Image data has {buf.size} bytes, expected step*height = {step * h}")
    img = buf[:step * h].reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if conv is None:
        return np.ascontiguousarray(img)
    return cv2.cvtColor(img if ch > 1 else img[:, :, 0], conv)


def decode_image(msg) -> np.ndarray:
    """Either image message -> RGB uint8 (a CompressedImage is told by its ``format`` field)."""
    return decode_compressed(msg) if hasattr(msg, 'format') else decode_raw(msg)


def raw_image_fields(rgb: np.ndarray, encoding: str = 'rgb8') -> dict:
    """sensor_msgs/Image fields (no header) of an RGB (or mono) uint8 array."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    return {'height': int(img.shape[0]), 'width': int(img.shape[1]), 'encoding': encoding, 'is_bigendian': 0,
            'step': int(img.shape[1] * (img.shape[2] if img.ndim == 3 else 1)), 'data': img.tobytes()}


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode('.jpg', cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return buf.tobytes()


def compressed_image_fields(rgb: np.ndarray, quality: int = 90, fmt: str = JPEG_FORMAT) -> dict:
    """sensor_msgs/CompressedImage fields (no header): a JPEG of ``rgb``."""
    return {'format': fmt, 'data': encode_jpeg(rgb, quality)}
