"""Stamps, headers and filling a message object from nested field values.

Builders in this package return nested dicts of plain values (field name -> value, or -> dict for
a sub-message) so the same content goes into an rclpy message (:func:`fill`) and a ``rosbags``
message class (which the replayer constructs from the same values).
"""
from __future__ import annotations

import math


def stamp_to_sec(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def header_stamp_ns(msg) -> int:
    return stamp_to_ns(msg.header.stamp)


def stamp_fields(t: float) -> dict:
    """Seconds -> ``{'sec', 'nanosec'}`` (nanosec rounded, carried into sec at 1e9)."""
    sec = math.floor(t)
    ns = int(round((t - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    return {'sec': int(sec), 'nanosec': ns}


def stamp_fields_ns(stamp_ns: int) -> dict:
    return {'sec': int(stamp_ns // 10**9), 'nanosec': int(stamp_ns % 10**9)}


def header_fields(stamp: dict, frame_id: str) -> dict:
    return {'stamp': dict(stamp), 'frame_id': str(frame_id)}


def fill(msg, fields: dict):
    """Set ``fields`` on the message object ``msg`` (sub-dicts fill sub-messages); returns ``msg``."""
    for name, value in fields.items():
        if isinstance(value, dict):
            fill(getattr(msg, name), value)
        else:
            setattr(msg, name, value)
    return msg
