"""``anyvisloc bench ray-overhead RUN_DIR``: what Ray adds to each sample of ``evaluate --ray``
(docs/benchmarks.md, Scale-out evaluation on Ray).

The actors here answer each :class:`~anyvisloc_ros.tools.common.runner.SampleJob` at once with a real
:class:`~anyvisloc_ros.tools.common.runner.Outcome` read from ``RUN_DIR/records.jsonl`` (an earlier
evaluation), with ``DEPTH`` calls queued per actor as ``RayPool`` does: the time per call is the
dispatch, the transfer both ways and the driver's bookkeeping, without any localization.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from anyvisloc_ros.tools.common.runner import Outcome, SampleJob
from anyvisloc_ros.tools.evaluation.checkpoint import RECORDS_FILE, record_from_json
from anyvisloc_ros.tools.evaluation.ray_eval import DEPTH, INSTALL_HINT, ray_installed

__all__ = ['configure', 'run']


def configure(p):
    p.add_argument('run_dir', help='an evaluate run folder (its records.jsonl gives the records sent back)')
    p.add_argument('--calls', type=int, default=2000)
    p.add_argument('--workers', type=int, nargs='*', default=[1, 2])
    p.add_argument('--cpus', type=int, default=2, help='CPUs of the private local Ray instance')


class _Answer:
    """An actor that returns a stored outcome for each job: Ray's part of a sample alone."""

    def __init__(self, outcomes: list[Outcome]):
        self.outcomes = outcomes

    def run(self, job: SampleJob) -> Outcome:
        return self.outcomes[job.index % len(self.outcomes)]


def _stored_outcomes(run_dir: Path) -> list[Outcome]:
    entries = [json.loads(line) for line in (run_dir / RECORDS_FILE).read_text().splitlines()[1:]]
    return [Outcome(SampleJob(i, run_dir, Path(e['sample']), i), record=record_from_json(e['record']))
            for i, e in enumerate(entries) if 'record' in e]


def run(args) -> int:
    if not ray_installed():
        print(f"anyvisloc bench ray-overhead: {INSTALL_HINT}")
        return 2
    import ray  # noqa: PLC0415

    outcomes = _stored_outcomes(Path(args.run_dir))
    if not outcomes:
        print(f"anyvisloc bench ray-overhead: no records in {Path(args.run_dir) / RECORDS_FILE}")
        return 2
    ray.init(address='local', num_cpus=args.cpus, include_dashboard=False, log_to_driver=False,
             object_store_memory=128 * 1024 ** 2)
    try:
        cls = ray.remote(_Answer).options(num_cpus=1)
        for n in args.workers:
            actors = [cls.remote(outcomes) for _ in range(n)]
            ray.get([a.run.remote(SampleJob(0, Path('.'), Path('.'), 0)) for a in actors])   # started
            jobs = [SampleJob(index=i, scene_dir=Path('.'), path=Path(f"s{i}"), scene_index=i)
                    for i in range(args.calls)]
            t0 = time.perf_counter()
            inflight = {}
            load = [0] * n
            k = 0
            done = 0
            while done < len(jobs):
                for slot in range(n):
                    while k < len(jobs) and load[slot] < DEPTH:
                        inflight[actors[slot].run.remote(jobs[k])] = slot
                        load[slot] += 1
                        k += 1
                (ref,), _ = ray.wait(list(inflight), num_returns=1)
                load[inflight.pop(ref)] -= 1
                ray.get(ref)
                done += 1
            dt = time.perf_counter() - t0
            print(f"workers {n}: {args.calls} calls in {dt:.2f} s = {dt / args.calls * 1e3:.2f} ms per sample "
                  f"(driver wall; {len(outcomes)} distinct records)")
            for a in actors:
                ray.kill(a)
    finally:
        ray.shutdown()
    return 0
