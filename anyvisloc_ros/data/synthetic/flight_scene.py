"""A flight over a reference map, as the views ``anyvisloc synth --flight`` renders (docs/design.md, Flights)."""
from __future__ import annotations

import numpy as np

from ...core.camera import Camera, Pose, pitch_to_tilt
from .flight import Flight, FlightSpec, find_water, fly
from .flight_record import sample_ids
from .views import ViewSpec


def fly_over(refmap, spec: FlightSpec) -> Flight:
    """Fly ``spec`` over ``refmap`` (its DSM is the ground; a ``water`` segment heads for the
    flat low point :func:`find_water` finds on it)."""
    def ground(xy: np.ndarray) -> np.ndarray:
        return refmap.dsm_height(np.asarray(xy, dtype=np.float64))

    water = None
    if any(s.kind == 'water' for s in spec.segments):
        water = find_water(ground, refmap.bounds, spec.margin_frac)
        if water is None:
            raise ValueError("a water segment needs water on the map: no flat low area was found inside the "
                             "flight's box")
    return fly(spec, refmap.bounds, ground, water)


def flight_views(flight: Flight, camera: Camera, scene_id: str) -> list[ViewSpec]:
    """The frames with an image (camera-loss frames have none), as views to render, in time order."""
    ids = sample_ids(flight, scene_id)
    on = flight.camera_on
    views = []
    for i in np.flatnonzero(on):
        pose = Pose.from_attitude([flight.xy[i, 0], flight.xy[i, 1], flight.z[i]], float(flight.roll_deg[i]),
                                  pitch_to_tilt(float(flight.pitch_deg[i])), float(flight.yaw_deg[i]))
        views.append(ViewSpec(sample_id=ids[i], camera=camera, pose=pose, altitude_agl=float(flight.height_m[i]),
                              pitch_deg=float(flight.pitch_deg[i]), yaw_deg=float(flight.yaw_deg[i]),
                              roll_deg=float(flight.roll_deg[i])))
    return views


__all__ = ['flight_views', 'fly_over']
