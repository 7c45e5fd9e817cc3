"""Samples spread over Ray actors: ``anyvisloc evaluate --ray`` and ``anyvisloc sweep --ray``
(docs/design.md, Evaluation).

Each actor wraps one :class:`~anyvisloc_ros.tools.common.runner.SampleWorker`, so it loads the models and
each scene's gallery once.  The galleries are built first, one Ray task per map, before any actor
starts: the actors then load the cache file (``gallery.cache_dir``, or the map folder's cache, must be a
path every node reads).  Sample files are read by the actors from their paths, so the scenes
must be on storage every node sees, as the package and its models must be installed on each.

A worker that dies (killed, out of memory, its node lost) loses the calls it held.  The driver
sees each lost call as a :class:`ray.exceptions.RayActorError`, starts a replacement actor
(Ray places it on any node with CPUs free) and submits those samples again; an outcome is kept
once per sample, and its ``attempts`` says it was retried.  A sample that is lost
``MAX_ATTEMPTS`` times (it kills every worker that runs it) is reported as a bad sample.

Ray is optional (``pip install .[scale]``): this module imports it only when a pool starts.
"""
from __future__ import annotations

import logging
import os
from collections import deque

from anyvisloc_ros.config import Config
from anyvisloc_ros.core.pipeline import make_gallery
from anyvisloc_ros.data.maps import open_map, resolve_map
from anyvisloc_ros.tools.common.runner import Outcome, RunOptions, SampleJob, SampleWorker

__all__ = ['DEPTH', 'INSTALL_HINT', 'MAX_ATTEMPTS', 'RayPool', 'SampleActor', 'build_gallery_cache', 'ray_installed']

log = logging.getLogger(__name__)

INSTALL_HINT = "Ray is not installed; install the scale extra: pip install '.[scale]' (or: pip install 'ray>=2.30')"
MAX_ATTEMPTS = 3
#: Calls queued per actor: the next sample is already there when one finishes.
DEPTH = 2
#: Replacement actors a run may start before it gives up (the cluster is gone, not one worker).
MAX_REPLACEMENTS_PER_WORKER = 3
LOCAL_OBJECT_STORE_BYTES = 128 * 1024 ** 2   # jobs and records are small; images are read by the actors


def ray_installed() -> bool:
    try:
        import ray  # noqa: F401, PLC0415
    except ImportError:
        return False
    return True


def build_gallery_cache(cfg: Config, mode: str, map_path: str) -> int:
    """Build (or check) one map's gallery cache -> its tile count; a Ray task in :meth:`RayPool.start`."""
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    return len(make_gallery(open_map(map_path, mode), cfg, progress=False))


class SampleActor:
    """What each Ray actor holds: a SampleWorker for one config."""

    def __init__(self, cfg: Config, opts: RunOptions):
        logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
        self.worker = SampleWorker(cfg, opts)

    def pid(self) -> int:
        return os.getpid()

    def run(self, job: SampleJob) -> Outcome:
        return self.worker.run(job)


class RayPool:
    """A Ray connection and, per run, a set of :class:`SampleActor`.

    ``address`` None starts a private local Ray instance (``local_cpus`` CPUs, the machine's by
    default); otherwise it joins that cluster (``'auto'``: the one on this node).  ``workers``
    actors of ``worker_cpus`` CPUs each; by default as many as the cluster's CPUs hold."""

    def __init__(self, address: str | None = None, *, workers: int | None = None, worker_cpus: float = 1.0,
                 local_cpus: int | None = None):
        import ray  # noqa: PLC0415 - optional dependency

        self._ray = ray
        self._address = address
        self._local_cpus = local_cpus
        self._owns = False
        self.worker_cpus = worker_cpus
        self.workers = workers
        self._actor_cls = ray.remote(SampleActor).options(num_cpus=worker_cpus, max_restarts=0, max_task_retries=0)
        self._args = None
        self.actors: list = []
        self._pids: list = []

    def _connect(self) -> None:
        """Start or join Ray on the first run that has samples to do (a fully resumed run needs none)."""
        ray = self._ray
        if not ray.is_initialized():
            kw = {'include_dashboard': False, 'log_to_driver': False}
            if self._address is None:
                ray.init(address='local', num_cpus=self._local_cpus, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                         **kw)
            else:
                ray.init(address=self._address, **kw)
            self._owns = True
        if self.workers is None:
            self.workers = max(1, int(ray.cluster_resources().get('CPU', 1) // self.worker_cpus))

    @property
    def worker_pids(self) -> list[int]:
        """Process id of each worker (slot order), for logs and for tests that kill one; waits
        for a replacement worker to start."""
        return self._ray.get(self._pids) if self._pids else []

    def start(self, cfg: Config, opts: RunOptions, scene_dirs, progress: bool = True) -> dict:
        """Build the galleries, then start the actors of one config -> map key -> refmap."""
        from tqdm import tqdm  # noqa: PLC0415 - progress bars only where a run shows them

        self.stop()
        self._connect()
        keys = sorted({(str(resolve_map(d, opts.map_arg)), opts.mode) for d in scene_dirs})
        # One task per map, all at once: a many-scene job builds its galleries in parallel.
        build = self._ray.remote(build_gallery_cache).options(num_cpus=self.worker_cpus)
        refs = [build.remote(cfg, mode, path) for path, mode in keys]
        log.info("Ray: checking (building where missing) the gallery caches of %d maps", len(refs))
        for ref in tqdm(refs, desc='galleries', unit='map', disable=not progress or len(refs) < 2):
            self._ray.get(ref)
        maps = {key: open_map(*key) for key in keys}
        self._args = (cfg, opts)
        actors = [self._actor_cls.remote(cfg, opts) for _ in range(self.workers)]
        self._pids = [a.pid.remote() for a in actors]
        self.actors = actors
        log.info("Ray: %d workers of %g CPU (pids %s)", self.workers, self.worker_cpus, self.worker_pids)
        return maps

    def _replace(self, slot: int):
        self._ray.kill(self.actors[slot], no_restart=True)
        self.actors[slot] = self._actor_cls.remote(*self._args)
        self._pids[slot] = self.actors[slot].pid.remote()

    def run(self, jobs: list[SampleJob], on_outcome) -> None:
        """Run ``jobs`` on the actors; ``on_outcome(outcome)`` once per job, in completion order."""
        ray = self._ray
        queue = deque(jobs)
        lost = {j.index: 0 for j in jobs}   # calls of the job that died with their worker
        load = [0] * len(self.actors)
        generation = [0] * len(self.actors)
        inflight: dict = {}   # ObjectRef -> (job, slot, generation)
        replacements = 0
        while queue or inflight:
            for slot, actor in enumerate(self.actors):
                while queue and load[slot] < DEPTH:
                    job = queue.popleft()
                    inflight[actor.run.remote(job)] = (job, slot, generation[slot])
                    load[slot] += 1
            (ref,), _ = ray.wait(list(inflight), num_returns=1)
            job, slot, gen = inflight.pop(ref)
            if gen == generation[slot]:
                load[slot] -= 1
            try:
                out = ray.get(ref)
            except ray.exceptions.RayActorError as e:
                lost[job.index] += 1
                if gen == generation[slot]:   # the first lost call of this actor: replace it
                    replacements += 1
                    if replacements > MAX_REPLACEMENTS_PER_WORKER * len(self.actors):
                        raise RuntimeError(f"Ray workers keep dying ({replacements} replaced); last: {e}") from None
                    log.warning("Ray worker %d died; replacing it and retrying its samples", slot)
                    generation[slot] += 1
                    load[slot] = 0
                    self._replace(slot)
                if lost[job.index] < MAX_ATTEMPTS:
                    queue.appendleft(job)
                    continue
                out = Outcome(job, bad={'sample': str(job.path), 'reason': 'worker_died',
                                        'detail': f"a Ray worker died on each of {MAX_ATTEMPTS} attempts"},
                              attempts=MAX_ATTEMPTS)
            else:
                out.attempts = lost[job.index] + 1
            on_outcome(out)

    def stop(self) -> None:
        """End this run's actors (the Ray connection stays for the next run)."""
        for a in self.actors:
            self._ray.kill(a, no_restart=True)
        self.actors, self._pids = [], []

    def shutdown(self) -> None:
        self.stop()
        if self._owns:
            self._ray.shutdown()
            self._owns = False
