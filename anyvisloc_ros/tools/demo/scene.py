"""The embedded demo scene: the project's own synthetic town and the sample bag made from it.

The town is deterministic (seed, size and GSD fixed here), so the bag's ground truth and the
regenerated map agree byte for byte; the localizer checks the map hash against the gallery.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

from anyvisloc_ros.data.anyvisloc import find_reference_json
from anyvisloc_ros.data.maps import open_anyvisloc
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views
from anyvisloc_ros.tools.replay.writer import ReplayOptions, replay

__all__ = ['DEMO_BAG', 'DEMO_OVERRIDES', 'ensure_scene', 'make_bag']

DEMO_SEED = 1
DEMO_SIZE_PX = 2048
DEMO_GSD = 0.25
DEMO_VIEWS = 12
DEMO_VIEW_SEED = 11
#: The demo flies 80-200 m above ground, so the gallery only needs those tile sizes.
DEMO_ALTITUDE = (80.0, 200.0)
DEMO_PITCH = (35.0, 90.0)
DEMO_OVERRIDES = [f'gallery.altitude_min_m={DEMO_ALTITUDE[0]}', f'gallery.altitude_max_m={DEMO_ALTITUDE[1]}']
REPO = Path(__file__).resolve().parents[3]
DEMO_BAG = REPO / 'bags' / 'demo_town'



def ensure_scene(root: Path) -> Path:
    scene = root / 'scene'
    try:
        find_reference_json(scene)
        print(f"[demo] scene: {scene} (already generated)")
        return scene
    except ValueError:
        pass
    t0 = time.perf_counter()
    generate_town(TownSpec(seed=DEMO_SEED, size_px=DEMO_SIZE_PX, gsd=DEMO_GSD), scene)
    print(f"[demo] scene: town seed {DEMO_SEED}, {DEMO_SIZE_PX} px at {DEMO_GSD} m/px "
          f"({DEMO_SIZE_PX * DEMO_GSD:.0f} m square, aerial + satellite) in {time.perf_counter() - t0:.1f} s -> {scene}")
    return scene


def make_bag(scene: Path, bag: Path, progress: bool) -> Path:
    """Render the demo views of ``scene`` and replay them into ``bag`` (what bags/README.md says)."""
    refmap = open_anyvisloc(scene, 'aerial')
    views = sample_views(refmap, ViewSamplingConfig(n=DEMO_VIEWS, seed=DEMO_VIEW_SEED, altitude_range=DEMO_ALTITUDE,
                                                    pitch_range=DEMO_PITCH))
    with tempfile.TemporaryDirectory() as tmp:
        samples = Path(tmp) / 'views'
        render_views(refmap, views, samples, 'L01', progress=progress)
        (samples / 'source.json').write_text(json.dumps({'scene': str(scene.resolve()), 'mode': 'aerial'}))
        if bag.exists():
            shutil.rmtree(bag)
        replay([samples], bag, ReplayOptions(jpeg_quality=85, progress=progress))
    size = sum(f.stat().st_size for f in bag.iterdir())
    print(f"[demo] bag: {len(views)} frames -> {bag} ({size / 1e6:.1f} MB)")
    return bag
