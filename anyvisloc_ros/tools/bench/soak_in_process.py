"""``anyvisloc bench soak --in-process``: the soak's loop through the core in this process (no
nodes, no DDS), sampling this process, with glibc's heap counts beside RSS; for comparing the
two paths (docs/benchmarks.md, Soak)."""
from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import Config
from anyvisloc_ros.core import memory
from anyvisloc_ros.tools.bench.soak_metrics import Sample, process_probe, write_csv
from anyvisloc_ros.tools.evaluation.dds_eval import bag_anchor

__all__ = ['soak_in_process']


def soak_in_process(bag: Path, cfg: Config, out: Path, *, map_path: str, mode: str = 'aerial',
                    minutes: float = 5.0, sample_s: float = 10.0, progress: bool = True) -> list[Sample]:
    """The same loop through the core in this process (no DDS); samples this process."""
    from anyvisloc_ros.core.localizer import Frame, Prior
    from anyvisloc_ros.core.pipeline import make_localizer
    from anyvisloc_ros.data.maps import open_map
    from anyvisloc_ros.tools.common.bagio import iter_frames

    out.mkdir(parents=True, exist_ok=True)
    refmap = open_map(map_path, mode)
    loc = make_localizer(refmap, cfg, progress=False)
    anchor = bag_anchor(bag, refmap)
    frames = [f for f in iter_frames(bag) if f.image is not None and f.camera is not None
              and f.imu_R is not None and f.altitude is not None]
    mount = itf.default_mount()
    samples = [Sample(0.0, answers=0, latency_p50_ms=math.nan, latency_p95_ms=math.nan,
                      **process_probe(os.getpid()))]
    start = time.perf_counter()
    window: list[float] = []
    fixes = processed = 0
    while time.perf_counter() - start < minutes * 60.0:
        for f in frames:
            conv = float(anchor.grid_convergence_deg(f.gt_pose.C[:2])) if anchor is not None else 0.0
            prior = Prior(attitude=itf.imu_to_camera_R(f.imu_R, mount, conv), altitude=f.altitude,
                          altitude_ref='datum' if f.altitude_form == 'datum' else 'agl')
            loc.reset()
            t = time.perf_counter()
            res = loc.localize(Frame(image=f.image, camera=f.camera, stamp=f.stamp_ns * 1e-9), prior)
            window.append((time.perf_counter() - t) * 1e3)
            processed += 1
            fixes += res.ok
            now = time.perf_counter() - start
            if now >= samples[-1].t_s + sample_s:
                heap = memory.native_heap()
                s = Sample(round(now, 1), answers=len(window), latency_p50_ms=float(np.percentile(window, 50)),
                           latency_p95_ms=float(np.percentile(window, 95)),
                           counters={'frames_processed': processed, 'fixes': fixes},
                           heap_in_use_mib=heap['in_use_mib'], heap_free_mib=heap['free_mib'],
                           **process_probe(os.getpid()))
                samples.append(s)
                window = []
                if progress:
                    print(f"  t={s.t_s:6.0f} s  rss {s.rss_mib:7.1f} MiB  anon {s.anon_mib:7.1f}  heap in use "
                          f"{s.heap_in_use_mib:.1f} MiB, free {s.heap_free_mib:.1f}  p50 {s.latency_p50_ms:.0f} ms",
                          file=sys.stderr, flush=True)
    write_csv(samples, out / 'soak.csv')
    return samples
