"""Renderer benchmark: ms per stage (surface splat + blur, spikes, march + shade) per frame.

    python benchmarks/bench_render.py [--arch cpu|cuda] [--frames 3] [--png DIR]
                                      [--n N ...] [--res WxH ...] [--tsv FILE] [--still]

``--still``: the default still instead (issue 11's bar: <= 150 ms at 640 x 360 with spikes and AA on
this CPU): presets/default.toml's fluid and field 1 s after its magnet's closest keyframe
(tests/data/default_t9.npz), rendered with the preset's [render] settings (camera, grid 96) at
--res (default 640x360): AA and the sparse centre pass on (the default), AA off, and every pixel
traced (sparse off); "rays" is the number of centre rays traced.

Scenes (the brief): a 0.05 m cube container with a pool 0.05 x 0.05 x 0.009 m of particles on
a lattice of spacing 1.5 mm (6534 particles) or 0.9 mm (31360 particles); without field, and
with the field of a point dipole (m = 1 A m^2, 12 mm below the floor's centre) giving a crown of
spikes. Resolutions 640x360 and 1280x720, render.grid 96, AA on. Each number is the minimum over
the timed frames (after one warm-up frame that also compiles), with ti.sync() between stages.

``--n N`` replaces the two spacings by a pool of about N particles each (the lattice of the
0.05 m square nearest to N, depth near 9 mm: 40960 is exactly 64 x 64 x 10 at 0.78 mm);
``--res`` replaces the two resolutions; ``--tsv FILE`` appends one tab-separated line per stage:
bench, arch, N, stage, ms (for benchmarks/gpu_check.sh).
"""
import argparse
import math
import time
from types import SimpleNamespace

import numpy as np


def pool(spacing, size=0.05, depth=0.009):
    g = np.arange(spacing / 2, size, spacing)
    gz = np.arange(spacing / 2, depth, spacing)
    return np.stack(np.meshgrid(g, g, gz, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)


def pool_of(n, size=0.05, depth=0.009):
    """(spacing, depth) of a pool lattice with as close to n particles as can be, depth near `depth`."""
    s0 = (size * size * depth / n) ** (1.0 / 3.0)
    best = None
    for nxy in range(max(1, round(size / s0) - 12), round(size / s0) + 13):
        nz = max(1, round(n / (nxy * nxy)))
        key = (abs(nxy * nxy * nz - n), abs(nz * size / nxy - depth))
        if best is None or key < best[0]:
            best = (key, nxy, nz)
    _, nxy, nz = best
    spacing = size / nxy
    return spacing, nz * spacing


def res_arg(v: str):
    try:
        w, h = (int(x) for x in v.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r}: WxH, e.g. 1280x720") from None
    return w, h


def dipole_field(P, pos, m):
    r = P.astype(float) - pos
    d = np.linalg.norm(r, axis=1, keepdims=True)
    rh = r / d
    return ((3 * (rh @ m)[:, None] * rh - m) / (4 * math.pi * d**3)).astype(np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--png", default="")
    ap.add_argument("--n", type=int, nargs="+", default=[], metavar="N",
                    help="pools of about N particles (default: spacings 1.5 and 0.9 mm)")
    ap.add_argument("--res", type=res_arg, nargs="+", default=[(640, 360), (1280, 720)], metavar="WxH")
    ap.add_argument("--tsv", default="", help="append bench/arch/N/stage/ms lines to this file")
    ap.add_argument("--still", action="store_true", help="the default still (presets/default.toml, tests/data/default_t9.npz)")
    args = ap.parse_args()
    if args.still:
        return still(args)
    pools = [pool_of(n) for n in args.n] or [(0.0015, 0.009), (0.0009, 0.009)]
    from ferro_art.engine import backend

    arch = backend.init(args.arch)
    import taichi as ti
    from ferro_art.render.renderer import Renderer

    from ferro_art.spikes import spike_model

    spikes = spike_model(dict(rest_density=1200.0, outer_density=1.2, surface_tension=0.025, susceptibility=1.0),
                         dict(enabled=True, beta=0.3, pattern="auto", square_above=3.0,
                              wavelength_exponent=0.25, time_constant=0.15, hysteresis=0.1))
    print(f"arch {arch}; ms per frame (min of {args.frames})")
    print(f"{'particles':>9} {'size':>9} {'field':>6} {'surface':>8} {'spikes':>7} {'march':>7} {'readback':>8} {'total':>7} {'aa px':>6}")
    for spacing, depth in pools:
        P = pool(spacing, depth=depth)
        H = dipole_field(P, np.array([0.025, 0.025, -0.012]), np.array([0.0, 0.0, 1.0]))
        for w, h in args.res:
            cfg = SimpleNamespace(width=w, height=h, fps=30.0, grid=96, camera_position=None, camera_target=None,
                                  fov=40.0, light_direction=(-0.4, -0.6, 1.0), march_step=0.5, exposure=1.0)
            r = Renderer(cfg, (0.05, 0.05, 0.05), len(P), spikes, particle_spacing=spacing)
            for field in (None, H):
                r.reset_spikes()
                r.profile = False
                r.render_numpy(P, field, dt=10.0)  # warm-up (compile); dt >> tau: spikes grown
                r.profile = True
                rows = []
                for _ in range(args.frames):
                    t0 = time.perf_counter()
                    img = r.render_numpy(P, field, dt=1 / 30)
                    ti.sync()
                    rows.append(dict(r.timings, total=(time.perf_counter() - t0) * 1e3))
                best = {k: min(row[k] for row in rows) for k in rows[0]}
                tag = "none" if field is None else "dipole"
                print(f"{len(P):>9} {w:>4}x{h:<4} {tag:>6} {best['surface']:8.1f} {best['spikes']:7.1f} "
                      f"{best['march']:7.1f} {best['readback']:8.1f} {best['total']:7.1f} {r.last_aa_pixels:>6}")
                if args.tsv:
                    with open(args.tsv, "a") as f:
                        for k in ("surface", "spikes", "march", "readback", "total"):
                            f.write(f"render\t{arch}\t{len(P)}\t{w}x{h} {tag} {k}\t{best[k]:.4f}\n")
                if args.png:
                    import imageio.v3 as iio

                    iio.imwrite(f"{args.png}/bench_{len(P)}_{w}x{h}_{tag}.png", img)


def still(args):
    from ferro_art.engine import backend

    arch = backend.init(args.arch)
    import taichi as ti
    from ferro_art.render.renderer import Renderer
    from ferro_art.run.pipeline import render_settings
    from ferro_art.scene import load_preset
    from ferro_art.spikes import spike_model

    scene = load_preset("presets/default.toml")
    d = np.load("tests/data/default_t9.npz")
    x, h = d["x"], d["h"]
    print(f"arch {arch}; the default still ({len(x)} particles, grid {scene.render.grid}); ms per frame, "
          f"median of {args.frames} (total also the minimum: this 2-core VM runs at two speeds)")
    print(f"{'size':>9} {'aa':>3} {'sparse':>6} {'surface':>8} {'spikes':>7} {'march':>7} {'readback':>8} "
          f"{'total':>7} {'min':>7} {'aa px':>6} {'rays':>7}")
    for w, hh in (args.res if args.res != [(640, 360), (1280, 720)] else [(640, 360)]):
        for aa, sparse in ((True, True), (False, True), (True, False)):
            r = Renderer(render_settings(scene, w, hh), scene.container.size, len(x),
                         spike_model(scene.material, scene.spikes, 9.81), particle_spacing=scene.particles.spacing,
                         aa=aa, sparse=sparse)
            r.render_numpy(x, h, dt=10.0)  # warm-up (compile); spikes grown
            r.profile = True
            rows = []
            for _ in range(args.frames):
                t0 = time.perf_counter()
                r.render_numpy(x, h, dt=1 / 30)
                ti.sync()
                rows.append(dict(r.timings, total=(time.perf_counter() - t0) * 1e3))
            med = {k: float(np.median([row[k] for row in rows])) for k in rows[0]}
            low = min(row["total"] for row in rows)
            print(f"{w:>4}x{hh:<4} {'on' if aa else 'off':>3} {'on' if sparse else 'off':>6} {med['surface']:8.1f} "
                  f"{med['spikes']:7.1f} {med['march']:7.1f} {med['readback']:8.1f} {med['total']:7.1f} {low:7.1f} "
                  f"{r.last_aa_pixels:>6} {r.last_traced:>7}")


if __name__ == "__main__":
    main()
