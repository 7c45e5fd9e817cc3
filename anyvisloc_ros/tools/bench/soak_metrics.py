"""What a soak records and how it is judged: one :class:`Sample` per window (memory, fds and
threads of a process from /proc, latency, counters), written as CSV, plotted, and checked
against the issue-16 criteria by :func:`verdict`.  Used by ``anyvisloc bench soak``.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np


@dataclass
class Sample:
    """One row of soak.csv."""
    t_s: float
    rss_mib: float
    anon_mib: float
    fds: int
    threads: int
    answers: int                 # answers received in this window
    latency_p50_ms: float
    latency_p95_ms: float
    counters: dict = field(default_factory=dict)
    heap_in_use_mib: float = math.nan   # glibc's count, in-process runs only
    heap_free_mib: float = math.nan     # held by malloc, not in use

    def row(self) -> dict:
        d = asdict(self)
        d.update(d.pop('counters'))
        return d


# --------------------------------------------------------------------------------------------
# process probes


def process_probe(pid: int) -> dict:
    """RSS and anonymous memory (MiB), open fds and threads of process ``pid`` from /proc."""
    proc = Path(f'/proc/{pid}')
    rollup = _kib_fields((proc / 'smaps_rollup').read_text())
    status = (proc / 'status').read_text()
    threads = next(int(line.split()[1]) for line in status.splitlines() if line.startswith('Threads:'))
    return {'rss_mib': rollup['Rss'] / 1024, 'anon_mib': rollup['Anonymous'] / 1024,
            'fds': len(os.listdir(proc / 'fd')), 'threads': threads}


def _kib_fields(text: str) -> dict[str, int]:
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[-1] == 'kB':
            out[parts[0].rstrip(':')] = int(parts[1])
    return out



def write_csv(samples: list[Sample], path: Path) -> None:
    rows = [s.row() for s in samples]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def verdict(samples: list[Sample], warmup_s: float, rss_tolerance: float = 0.05,
            latency_tolerance: float = 0.25, closed_loop: bool = True, window_s: float = 60.0) -> dict:
    """The issue-16 criteria over the samples after ``warmup_s``.

    RSS is compared as the median of the ``window_s`` up to the end of the warm-up against the
    median of the last ``window_s``: one sample can catch a frame's big temporary arrays (tens
    of MiB) in flight, which is not growth.  Growth is one-sided: RSS may fall.
    """
    after = [s for s in samples if s.t_s >= warmup_s]
    if len(after) < 2:
        raise ValueError(f"the run is too short for a {warmup_s:.0f} s warm-up: "
                         f"{len(after)} samples after it (run longer or shorten --warmup-min)")
    ref_rss = float(np.median([s.rss_mib for s in samples if warmup_s - window_s <= s.t_s <= warmup_s]
                              or [after[0].rss_mib]))
    end_rss = float(np.median([s.rss_mib for s in after if s.t_s >= after[-1].t_s - window_s]))
    rss_growth = end_rss / ref_rss - 1
    lat = [s for s in after[1:] if s.answers]
    third = max(1, len(lat) // 3)
    first_p50 = float(np.median([s.latency_p50_ms for s in lat[:third]])) if lat else math.nan
    last_p50 = float(np.median([s.latency_p50_ms for s in lat[-third:]])) if lat else math.nan
    drift = last_p50 / first_p50 - 1 if lat else math.nan

    def spread(key):
        v = [getattr(s, key) for s in after]
        return int(max(v) - min(v))

    ref, last = after[0], after[-1]
    dropped = last.counters.get('dropped_frames', 0) - ref.counters.get('dropped_frames', 0)
    checks = {
        'rss_within_tolerance': rss_growth <= rss_tolerance,
        'fds_constant': spread('fds') == 0,
        'threads_constant': spread('threads') == 0,
        'no_latency_drift': bool(lat) and drift <= latency_tolerance,
        'no_dropped_frames': dropped == 0 or not closed_loop,
    }
    return {
        'warmup_s': warmup_s, 'rss_at_warmup_mib': ref_rss, 'rss_end_mib': end_rss,
        'rss_peak_mib': max(s.rss_mib for s in samples), 'rss_peak_after_warmup_mib': max(s.rss_mib for s in after),
        'rss_growth_after_warmup': rss_growth, 'anon_at_warmup_mib': ref.anon_mib, 'anon_end_mib': last.anon_mib,
        'fds_spread': spread('fds'), 'threads_spread': spread('threads'),
        'latency_p50_first_third_ms': first_p50, 'latency_p50_last_third_ms': last_p50, 'latency_drift': drift,
        'dropped_after_warmup': dropped, 'answers': sum(s.answers for s in samples),
        'checks': checks, 'pass': all(checks.values()),
    }


def plot(samples: list[Sample], path: Path, title: str, warmup_s: float) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t = np.array([s.t_s for s in samples]) / 60.0
    fig, ax = plt.subplots(4, 1, figsize=(7.5, 8.0), sharex=True)
    ax[0].plot(t, [s.rss_mib for s in samples], label='RSS')
    ax[0].plot(t, [s.anon_mib for s in samples], label='anonymous')
    ax[0].set_ylabel('MiB')
    ax[0].legend(loc='lower right')
    ax[1].plot(t, [s.latency_p50_ms for s in samples], label='p50')
    ax[1].plot(t, [s.latency_p95_ms for s in samples], label='p95')
    ax[1].set_ylabel('latency ms')
    ax[1].legend(loc='lower right')
    ax[2].plot(t, [s.fds for s in samples], label='fds')
    ax[2].plot(t, [s.threads for s in samples], label='threads')
    ax[2].set_ylabel('count')
    ax[2].legend(loc='lower right')
    for key in ('dropped_frames', 'stale_frames'):
        ax[3].plot(t, [s.counters.get(key, math.nan) for s in samples], label=key)
    ax[3].set_ylabel('frames')
    ax[3].set_xlabel('minutes')
    ax[3].legend(loc='upper left')
    for a in ax:
        a.axvline(warmup_s / 60.0, color='grey', lw=0.8, ls='--')
        a.grid(alpha=0.3)
    ax[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def close_last_window(samples: list[Sample], end: Sample) -> None:
    """The run's end closes the last window. The sampler stops on its own grid, so the end can
    fall just after a grid sample with no answer since: that window then extends to the end
    (the earlier sample's answers, the end's probe and counters) rather than adding an empty one."""
    if end.answers > 0 or len(samples) < 2:
        samples.append(end)
        return
    last = samples[-1]
    samples[-1] = replace(end, answers=last.answers, latency_p50_ms=last.latency_p50_ms,
                          latency_p95_ms=last.latency_p95_ms)
