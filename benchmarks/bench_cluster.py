"""Cluster benchmark: frames per second against Ray workers on this machine, and the frame cache's cost.

    python benchmarks/bench_cluster.py [--preset presets/live.toml] [--frames 24] [--size 320x180]
                                       [--workers 1,2] [--arch cpu] [--keep DIR]

1. The preset is simulated into a frame cache (run/cache.py) in a temporary folder (``--keep``: in
   DIR, and reused when it is already there): bytes per frame (the frame file; the one snapshot
   kept for resuming listed apart), and ms per frame to write a frame file (atomically: temp
   file + rename) and to read one back (bytes + decode), both timed again over every frame.
2. The baseline, in this process: the cached frames rendered by one renderer with Taichi's
   default threads (all cores), twice: the first pass compiles, the second is the steady rate.
3. For each worker count, the same frames through ``RayFrameRenderer`` (a local Ray started once,
   one Taichi runtime per worker with cores/workers threads), twice with the same workers: the
   first pass includes starting them and their compile, the second is the steady rate, also as a
   ratio to the baseline of this same run.

The frames are PNG-encoded (to a temporary folder) in every case, so the sink costs the same.
On a 2-core machine the honest expectation is no gain: the one process already uses both cores.
"""
import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default=str(ROOT / "presets" / "live.toml"))
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="320x180")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--keep", default=None, help="cache folder to keep (and reuse)")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    counts = [int(c) for c in a.workers.split(",")]

    from ferro_art.run.cache import _atomic_write, frame_path, npz_load, read_manifest, simulate_to_cache, snapshot_path
    from ferro_art.scene import load_preset

    tmp = Path(tempfile.mkdtemp(prefix="bench_cluster_"))
    cache = Path(a.keep) if a.keep else tmp / "cache"
    scene = load_preset(a.preset)
    fps = scene.render.fps if scene.render else 30.0
    t0 = time.perf_counter()
    simulate_to_cache(scene, a.preset, cache, a.frames, fps, arch=a.arch, progress=False, health=False)
    sim_s = time.perf_counter() - t0
    m = read_manifest(cache)
    sizes = [frame_path(cache, k).stat().st_size for k in range(a.frames)]
    snap = snapshot_path(cache, a.frames - 1)
    # write and read again, timed per frame (the simulate pass above interleaves them with steps)
    wdir = tmp / "rewrite"
    wdir.mkdir()
    datas = [frame_path(cache, k).read_bytes() for k in range(a.frames)]
    t = time.perf_counter()
    for k, d in enumerate(datas):
        _atomic_write(wdir / f"frame_{k:05d}.npz", d)
    write_ms = (time.perf_counter() - t) / a.frames * 1e3
    t = time.perf_counter()
    for k in range(a.frames):
        npz_load(frame_path(cache, k).read_bytes())
    read_ms = (time.perf_counter() - t) / a.frames * 1e3
    print(f"preset {a.preset}: {m['particles']} particles, {a.frames} frames at {fps:g} fps, {w}x{h}, "
          f"{os.cpu_count()} CPUs")
    print(f"cache: {np.mean(sizes) / 1024:.1f} KiB per frame (snapshot kept for resuming: "
          f"{snap.stat().st_size / 1024:.1f} KiB, one), write {write_ms:.2f} ms/frame, read {read_ms:.2f} ms/frame; "
          f"simulate pass {sim_s:.1f} s ({sim_s / a.frames * 1e3:.0f} ms/frame, compile included)")

    from ferro_art.run.cache import CachedFrameRenderer, open_sink
    from ferro_art.run.cluster import RayFrameRenderer, start_ray

    def sink(name):
        write, close, _ = open_sink(tmp / name, w, h, fps, a.frames, m)
        return write

    # baseline: one renderer here; pass 1 compiles, pass 2 is the steady rate
    t0 = time.perf_counter()
    one = CachedFrameRenderer(m, w, h, a.arch)
    write = sink("one")
    for k in range(a.frames):
        write(one.render_bytes(datas[k]))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    write = sink("one_b")
    for k in range(a.frames):
        write(one.render_bytes(datas[k]))
    base = a.frames / (time.perf_counter() - t0)
    print(f"{'run':>22} {'first pass fps':>15} {'steady fps':>11} {'x baseline (steady)':>20}")
    print(f"{'1 process (baseline)':>22} {a.frames / first:15.2f} {base:11.2f} {1.0:20.2f}")
    ray, _ = start_ray(None, num_cpus=os.cpu_count())
    try:
        for n in counts:
            # first pass: the actors start and compile; second pass: the same actors, warm
            t0 = time.perf_counter()
            pool = RayFrameRenderer(m, n, w, h, a.arch)
            pool.run(cache, a.frames, sink(f"ray{n}"))
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            pool.run(cache, a.frames, sink(f"ray{n}_b"))
            steady = a.frames / (time.perf_counter() - t0)
            pool.close()
            print(f"{f'{n} Ray worker(s)':>22} {a.frames / first:15.2f} {steady:11.2f} {steady / base:20.2f}")
    finally:
        ray.shutdown()

if __name__ == "__main__":
    main()
