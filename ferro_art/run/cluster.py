"""Cached frames rendered on Ray workers, written in frame order; independent jobs (sweeps) on Ray.

Ray is optional (``pip install "ferro-art[cluster]"``); :func:`require_ray` turns its absence into a
clear error. Each worker is a Ray actor holding one Taichi runtime and one Renderer
(cache.CachedFrameRenderer): the driver reads the cache's frame files and hands their bytes to the
actors (so the workers need no shared file system), each actor renders a batch and returns the RGB
arrays, and the driver writes them to the sink in frame order, keeping early arrivals until the
frames before them are in. An actor that dies (its process killed, its machine lost) shows up as a
RayActorError on its batches: the driver starts a replacement and renders those frames again.

CUDA: with arch "cuda" each actor asks Ray for one GPU (num_gpus=1), so Ray places one per GPU.
Not tested here (no GPU on the machine this was written on): docs/cluster.md says so.
"""
import os
import sys
import time
from collections import deque
from pathlib import Path

from ..progress import Progress
from .cache import CachedFrameRenderer, frame_path, frames_to_render, open_sink, read_manifest

INSTALL_HINT = 'pip install "ferro-art[cluster]"'


class ClusterError(ValueError):
    """Ray is missing or can not be reached (exit code 2)."""


def require_ray():
    try:
        import ray
    except ImportError:
        raise ClusterError(f"--workers needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def start_ray(address=None, num_cpus=None):
    """Join ``address`` (a running cluster, e.g. "auto" or "HOST:6379") or start a local Ray in this
    process. Returns (ray, started_here): a Ray started here is shut down by the caller."""
    ray = require_ray()
    if ray.is_initialized():
        return ray, False
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    # the workers import ferro_art as this process does (a source checkout on PYTHONPATH included)
    here = str(Path(__file__).resolve().parents[2])
    env = {"PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH", "")) if p)}
    try:
        if address:
            ray.init(address=address, runtime_env={"env_vars": env}, **kw)
        else:
            ray.init(num_cpus=num_cpus, runtime_env={"env_vars": env}, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise ClusterError(f"could not {'join the Ray cluster at ' + address if address else 'start a local Ray'}: {e}") from None
    return ray, True


class _Actor(CachedFrameRenderer):
    """The worker: CachedFrameRenderer plus a batch call (the Ray-remote class is made from this)."""

    def render_batch(self, batch):
        return [(k, self.render_bytes(data)) for k, data in batch]

    def ready(self):
        return os.getpid()


def worker_threads(workers: int) -> int:
    """Taichi threads per worker on one machine: the cores shared out (at least one)."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


class RayFrameRenderer:
    """Renders cached frames on ``workers`` Ray actors; :meth:`run` writes them in order.

    ``batch``: frames per call (amortises the call overhead; small keeps the reorder buffer small);
    ``threads``: Taichi CPU threads per actor (None: the machine's cores / workers).
    """

    def __init__(self, manifest, workers, width=None, height=None, arch="auto", batch=2, threads=None):
        import ray

        self.ray = ray
        self.manifest = manifest
        self.workers = int(workers)
        self.width, self.height, self.arch = width, height, arch
        self.batch = max(1, int(batch))
        self.threads = worker_threads(self.workers) if threads is None else int(threads)
        opts = dict(num_cpus=1, max_restarts=0, max_concurrency=1)
        if arch == "cuda":
            opts.update(num_gpus=1)  # one actor per GPU
        self._cls = ray.remote(**opts)(_Actor)
        self.actors = [self._new() for _ in range(self.workers)]
        # each actor's pid, asked for now: a call made later would queue behind its batches
        self._pids = ray.get([a.ready.remote() for a in self.actors])
        self.restarts = 0  # actors replaced after dying
        self.rerun_frames = 0  # frames rendered again because their actor died

    def _new(self):
        return self._cls.remote(self.manifest, self.width, self.height, self.arch, self.threads)

    def pids(self):
        """Process ids of the actors as started (a replacement's is asked for when it starts)."""
        return list(self._pids)

    def run(self, cache, frames, write, on_frame=None, bar=None, on_start=None):
        """Render frames 0..frames-1 of ``cache``; ``write(img)`` gets them in frame order.
        ``on_start(self)`` once the first batches are handed out, ``on_frame(k, img, self)`` after
        each write (tests kill a worker there). Returns the frames written."""
        from ray.exceptions import RayActorError

        ray = self.ray
        todo = deque([list(range(i, min(i + self.batch, frames))) for i in range(0, frames, self.batch)])
        pending = {}  # ObjectRef -> (actor index, batch)
        inflight = [0] * len(self.actors)
        done = {}  # frame -> image, waiting for the frames before it
        nxt = 0

        def submit(i):
            b = todo.popleft()
            data = [(k, frame_path(cache, k).read_bytes()) for k in b]
            ref = self.actors[i].render_batch.remote(data)
            pending[ref] = (i, b)
            inflight[i] += 1

        def fill():
            # two batches per actor in flight: one rendering, the next one already shipped
            for i in range(len(self.actors)):
                while todo and inflight[i] < 2:
                    submit(i)

        fill()
        if on_start is not None:
            on_start(self)
        while nxt < frames:
            if not pending:
                raise RuntimeError("no frame in flight, yet frames are missing")  # a bug, never input
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            i, b = pending.pop(ref)
            inflight[i] -= 1
            try:
                for k, img in ray.get(ref):
                    done[k] = img
            except RayActorError:
                # the actor died: its batches (this one and any other in flight) go back to the
                # queue, in front, and a fresh actor takes its place
                lost = [b] + [bb for r, (ii, bb) in list(pending.items()) if ii == i]
                for r in [r for r, (ii, _) in pending.items() if ii == i]:
                    del pending[r]
                inflight[i] = 0
                for bb in sorted(lost, reverse=True):
                    todo.appendleft(bb)
                self.rerun_frames += sum(len(bb) for bb in lost)
                self.restarts += 1
                if self.restarts > 3 * self.workers:  # a worker that can not even start: stop, say why
                    raise RuntimeError(f"{self.restarts} render workers died (see the Ray logs); giving up") from None
                print(f"render: worker {i} died; {sum(len(bb) for bb in lost)} frames go to a new worker",
                      file=sys.stderr, flush=True)
                self.actors[i] = self._new()
                self._pids[i] = None
            while nxt in done:
                img = done.pop(nxt)
                write(img)
                if on_frame is not None:
                    on_frame(nxt, img, self)
                nxt += 1
                if bar is not None:
                    bar.update(nxt, f"{self.workers} workers" + (f", {self.restarts} restarted" if self.restarts else ""))
            fill()
        return nxt

    def close(self):
        for a in self.actors:
            try:
                self.ray.kill(a)
            except Exception:  # noqa: BLE001 - an actor already gone is what we want
                pass


def render_from_cache_ray(cache, out, workers, frames=None, width=None, height=None, arch="auto",
                          address=None, progress=True, on_frame=None, batch=2, threads=None, on_start=None) -> int:
    """:func:`cache.render_from_cache` on ``workers`` Ray actors (a local Ray unless ``address``)."""
    cache = Path(cache)
    manifest = read_manifest(cache)
    n = frames_to_render(manifest, frames)
    ray, started = start_ray(address, num_cpus=None if address else max(workers, os.cpu_count() or 1))
    pool = None
    close = None
    written = 0
    bar = Progress(n, label="render") if progress else None
    try:
        pool = RayFrameRenderer(manifest, workers, width, height, arch, batch=batch, threads=threads)
        from .pipeline import render_settings
        from .cache import cache_scene

        cfg = render_settings(cache_scene(manifest), width, height, manifest["fps"])
        write, close, _ = open_sink(out, cfg.width, cfg.height, manifest["fps"], n, manifest)
        t0 = time.perf_counter()
        written = pool.run(cache, n, write, on_frame=on_frame, bar=bar, on_start=on_start)
        pool.wall_s = time.perf_counter() - t0
    finally:
        if close is not None:
            close()
        if bar:
            bar.close()
        if pool is not None:
            pool.close()
        if started:
            ray.shutdown()
    return written


# ---- independent jobs (sweeps, report runs) --------------------------------------------------------
def map_jobs(fn, jobs, workers=None, address=None, num_gpus=0):
    """``[fn(job) for job in jobs]``: here in turn (workers None), or as Ray tasks, each in a fresh
    worker process (one Taichi runtime per job: ti.init happens once per process). Yields
    (index, result) as they finish; a job's exception is its result (the caller reports it)."""
    if not workers:
        for i, job in enumerate(jobs):
            try:
                yield i, fn(job)
            except Exception as e:  # noqa: BLE001 - one failed variant must not stop the others
                yield i, e
        return
    ray, started = start_ray(address, num_cpus=None if address else max(workers, os.cpu_count() or 1))
    try:
        # num_cpus per task spreads the cores so at most `workers` jobs run at once on this machine
        cpus = max(1, (os.cpu_count() or 1) // workers) if not address else 1
        remote = ray.remote(num_cpus=cpus, num_gpus=num_gpus, max_calls=1, max_retries=1)(fn)
        refs = {remote.remote(job): i for i, job in enumerate(jobs)}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            i = refs.pop(ready[0])
            try:
                yield i, ray.get(ready[0])
            except Exception as e:  # noqa: BLE001
                yield i, getattr(e, "cause", None) or e
    finally:
        if started:
            ray.shutdown()
