"""Renderer benchmark: ms per stage (surface splat + blur, spikes, march + shade) per frame.

    python benchmarks/bench_render.py [--arch cpu|cuda] [--frames 3] [--png DIR]
                                      [--n N ...] [--res WxH ...] [--tsv FILE] [--still | --live [--baseline REV]]

``--still``: the default still instead (issue 11's bar: <= 150 ms at 640 x 360 with spikes and AA on
this CPU): presets/default.toml's fluid and field 1 s after its magnet's closest keyframe
(tests/data/default_t9.npz), rendered with the preset's [render] settings (camera, grid 96) at
--res (default 640x360): AA and the sparse centre pass on (the default), AA off, and every pixel
traced (sparse off); "rays" is the number of centre rays traced.

``--live``: the live frame (issue 21's bar: <= 15 ms at 320 x 180 on this CPU): presets/live.toml's
fluid and field after 1 s of simulation with its magnet (simulated once on the CPU and kept in
out/bench_live_state.npz, git-ignored), rendered with the preset's [render] settings (grid 64, AA
off, the sparse pass) at its internal live size (render.live_scale of width x height: 320 x 180)
the way a live frame does (positions and field already in Taichi fields), plus the upscale to
640 x 360 that ``live`` does (cv2, INTER_LINEAR). Per stage the minimum and the median over
--frames frames (default 20 here) after warm-up, and the error figure: the share of pixels that
differ by more than 8 levels from the full trace (every pixel traced, sparse off; the still's
budget is 0.3 %), against this code's full trace and, when present, the reference image kept in
out/bench_live_ref.npy (written by the first run: the full trace of the code of that run).
``--profile``: Taichi's kernel profiler over the timed frames (ms per kernel). ``--baseline REV``:
also the renderer of that git revision (ferro_art/render as of REV, imported beside this one), its
frames interleaved with this code's, so both are timed under the same load.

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
    ap.add_argument("--live", action="store_true", help="the live frame (presets/live.toml at 320x180, 1 s state)")
    ap.add_argument("--profile", action="store_true", help="--live: Taichi's kernel profiler over the timed frames")
    ap.add_argument("--save", default="", help="--live: save the sparse and full frames as NPZ here")
    ap.add_argument("--baseline", default="", metavar="REV",
                    help="--live: also time ferro_art/render as of this git revision, frames interleaved")
    args = ap.parse_args()
    if args.still:
        return still(args)
    if args.live:
        return live(args)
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


LIVE_STATE = "out/bench_live_state.npz"
LIVE_REF = "out/bench_live_ref.npy"


def live_state(scene, seconds=1.0):
    """(positions, H) of presets/live.toml after `seconds` with its magnet (cached in LIVE_STATE)."""
    import os

    if os.path.exists(LIVE_STATE):
        d = np.load(LIVE_STATE)
        if float(d["seconds"]) == seconds:
            return d["x"], d["h"]
    from ferro_art.engine.simulation import Simulation

    t0 = time.perf_counter()
    sim = Simulation(scene, arch="cpu")
    sim.advance(seconds)
    x, h = sim.positions(), sim.magnetic_field()
    os.makedirs(os.path.dirname(LIVE_STATE), exist_ok=True)
    np.savez(LIVE_STATE, x=x, h=h, seconds=seconds)
    print(f"simulated {seconds} s of presets/live.toml in {time.perf_counter() - t0:.0f} s -> {LIVE_STATE}")
    return x, h


def render_revision(rev):
    """The ferro_art.render package as of git revision rev, imported beside the current one (as
    ferro_art._render_<rev>: its relative imports reach the current ferro_art for the rest)."""
    import importlib.util
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    names = subprocess.run(["git", "-C", str(root), "ls-tree", "--name-only", f"{rev}:ferro_art/render"],
                           check=True, capture_output=True, text=True).stdout.split()
    pkg = f"ferro_art._render_{rev.replace('-', '_').replace('~', '_')}"
    tmp = Path(tempfile.mkdtemp())
    for name in names:
        if name.endswith(".py"):
            src = subprocess.run(["git", "-C", str(root), "show", f"{rev}:ferro_art/render/{name}"],
                                 check=True, capture_output=True, text=True).stdout
            (tmp / name).write_text(src)
    spec = importlib.util.spec_from_file_location(pkg, tmp / "__init__.py", submodule_search_locations=[str(tmp)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[pkg] = mod
    spec.loader.exec_module(mod)
    return importlib.import_module(pkg + ".renderer")


def live(args):
    import os

    if args.profile:
        os.environ["TI_KERNEL_PROFILER"] = "1"
    from ferro_art.engine import backend

    arch = backend.init(args.arch)
    import taichi as ti
    from ferro_art.render.renderer import Renderer
    from ferro_art.run.pipeline import render_settings, renderer_look
    from ferro_art.scene import load_preset

    scene = load_preset("presets/live.toml")
    x, h = live_state(scene)
    rc = scene.render
    if args.res != [(640, 360), (1280, 720)]:
        w, hh = args.res[0]
    else:  # live.py's internal size
        w = max(16, int(rc.width * rc.live_scale) // 2 * 2)
        hh = max(16, int(rc.height * rc.live_scale) // 2 * 2)
    frames = args.frames if args.frames != 3 else 20
    cfg = render_settings(scene, w, hh)
    cap = max(len(x), 1)
    xf = ti.Vector.field(3, ti.f32, shape=cap)
    hf = ti.Vector.field(3, ti.f32, shape=cap)
    xf.from_numpy(x.astype(np.float32))
    hf.from_numpy(h.astype(np.float32))
    n = len(x)
    dt = 1.0 / float(rc.fps)

    def renderer(sparse, cls=Renderer):
        r = cls(cfg, scene.container.size, cap, particle_spacing=scene.particles.spacing,
                sparse=sparse, **renderer_look(scene, cfg))
        r.render(xf, n, hf, dt=10.0)  # warm-up (compile); dt >> tau: spikes grown
        for _ in range(3):
            r.render(xf, n, hf, dt=dt)
        return r

    # the renderers timed: this code's and, with --baseline REV, that revision's, their frames
    # interleaved (the same load for both: this 2-core machine is shared)
    timed = {"this": renderer(True)}
    if args.baseline:
        timed[args.baseline] = renderer(True, render_revision(args.baseline).Renderer)
    import cv2

    ow, oh = int(rc.width), int(rc.height)
    for r in timed.values():
        r.profile = True
    if args.profile:
        ti.profiler.clear_kernel_profiler_info()
    rows = {k: [] for k in timed}
    plain = {k: [] for k in timed}
    for _ in range(frames):
        for k, r in timed.items():
            t0 = time.perf_counter()
            img = r.render(xf, n, hf, dt=dt)
            ti.sync()
            t1 = time.perf_counter()
            big = cv2.resize(img, (ow, oh), interpolation=cv2.INTER_LINEAR) if (ow, oh) != (w, hh) else img
            t2 = time.perf_counter()
            rows[k].append(dict(r.timings, render=(t1 - t0) * 1e3, upscale=(t2 - t1) * 1e3, total=(t2 - t0) * 1e3))
    if args.profile:
        ti.profiler.print_kernel_profiler_info("count")
    # the frame as `live` runs it without --profile: no ti.sync() between stages
    for r in timed.values():
        r.profile = False
    for _ in range(frames):
        for k, r in timed.items():
            t0 = time.perf_counter()
            r.render(xf, n, hf, dt=dt)
            ti.sync()
            plain[k].append((time.perf_counter() - t0) * 1e3)

    r = timed["this"]
    full = renderer(False).render(xf, n, hf, dt=dt).astype(int)
    sparse = r.render(xf, n, hf, dt=dt).astype(int)
    err = float(np.mean(np.abs(sparse - full).max(-1) > 8))
    ref_txt = ""
    if os.path.exists(LIVE_REF):
        ref = np.load(LIVE_REF).astype(int)
        if ref.shape == full.shape:
            e_ref = float(np.mean(np.abs(sparse - ref).max(-1) > 8))
            e_full = float(np.mean(np.abs(full - ref).max(-1) > 8))
            ref_txt = f"; against {LIVE_REF}: this frame {e_ref * 100:.3f} %, this full trace {e_full * 100:.3f} %"
    else:
        np.save(LIVE_REF, full.astype(np.uint8))
        ref_txt = f"; full trace kept as {LIVE_REF}"
    if args.baseline:
        other = timed[args.baseline].render(xf, n, hf, dt=dt).astype(int)
        d = np.abs(sparse - other).max(-1)
        ref_txt += f"; against {args.baseline}'s frame: {int((d > 0).sum())} pixels differ, by at most {int(d.max())}"
    if args.save:
        np.savez(args.save, sparse=sparse.astype(np.uint8), full=full.astype(np.uint8))

    print(f"arch {arch}; the live frame: presets/live.toml after 1 s ({n} particles, grid {cfg.grid}, "
          f"aa {'on' if r.aa else 'off'}, sparse on) at {w}x{hh}, upscaled to {ow}x{oh}; ms over {frames} frames"
          + (f" (interleaved with {args.baseline}'s)" if args.baseline else ""))
    print(f"{'stage':>10}" + "".join(f" {k[:12] + ' min':>16} {'median':>7}" for k in timed))
    stages = ("surface", "spikes", "march", "readback", "render", "upscale", "total")
    for st in stages:
        print(f"{st:>10}" + "".join(f" {min(v[st] for v in rows[k]):16.2f} {float(np.median([v[st] for v in rows[k]])):7.2f}"
                                     for k in timed))
    print(f"{'no sync':>10}" + "".join(f" {min(plain[k]):16.2f} {float(np.median(plain[k])):7.2f}" for k in timed)
          + "   (render, no ti.sync between stages)")
    print(f"rays {r.last_traced} of {w * hh}; pixels > 8 levels off the full trace: "
          f"{int(round(err * w * hh))} ({err * 100:.3f} %, budget 0.3 %){ref_txt}")
    if args.tsv:
        with open(args.tsv, "a") as f:
            for st in stages:
                f.write(f"render\t{arch}\t{n}\t{w}x{hh} live {st}\t{float(np.median([v[st] for v in rows['this']])):.4f}\n")


if __name__ == "__main__":
    main()
