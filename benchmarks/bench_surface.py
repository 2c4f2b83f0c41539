"""Surface build benchmark (issue 11 item 2): ms per SurfaceGrid.build, plain and flattened.

    python benchmarks/bench_surface.py [--arch cpu|cuda] [--reps 30] [--baseline REV]

The default preset's size: a 0.05 m cube, render.grid 96, the still pool of tests/data/still_pool.npz
(6,534 particles of 1.5 mm, the default preset without its magnet after 2 s). Builds of the grids
are interleaved (each rep builds each once, ti.sync() after each) and the minimum over the reps
is reported, with its ratio to the first grid. ``--baseline REV`` adds the SurfaceGrid of
``git show REV:ferro_art/render/surface.py``, run in the same process, and takes it as the first.
Also printed: the rendered surface's height RMS and slope RMS on the still pool (columns >= 3
spacings from the walls) and a 4 mm Gaussian mound's peak height (sigma 5 mm, on the lattice pool).
"""
import argparse
import importlib.util
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load_revision(rev):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:ferro_art/render/surface.py"],
                         check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "surface_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("surface_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def mound(x, amplitude=0.004, width=0.005, centre=(0.025, 0.025)):
    y = np.array(x, float)
    y[:, 2] += amplitude * np.exp(-((y[:, 0] - centre[0]) ** 2 + (y[:, 1] - centre[1]) ** 2) / (2 * width**2))
    return y


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--grid", type=int, default=96)
    ap.add_argument("--baseline", default="", metavar="REV", help="also time surface.py as of this git revision")
    args = ap.parse_args()
    from ferro_art.engine import backend

    arch = backend.init(args.arch)
    import taichi as ti
    from ferro_art.render.surface import FLATTEN, SurfaceGrid, grid_shape
    from ferro_art.render.surface_metrics import height_rms, slope_rms_deg, surface_height

    d = np.load(ROOT / "tests" / "data" / "still_pool.npz")  # uint16 fractions of the size
    x = (d["positions"].astype(float) / 65535 * d["size"]).astype(np.float32)
    size, s = d["size"], float(d["spacing"])
    grids = {}
    if args.baseline:
        grids[f"{args.baseline} (plain)"] = load_revision(args.baseline).SurfaceGrid(size, args.grid, s, 0.8)
    grids["plain"] = SurfaceGrid(size, args.grid, s, 0.8)
    grids[f"flatten {FLATTEN}"] = SurfaceGrid(size, args.grid, s, 0.8, flatten=FLATTEN)

    X = ti.Vector.field(3, ti.f32, shape=len(x))
    X.from_numpy(x)
    for g in grids.values():  # compile
        g.build(X, len(x))
    ti.sync()
    times = {k: [] for k in grids}
    for _ in range(args.reps):
        for k, g in grids.items():
            t0 = time.perf_counter()
            g.build(X, len(x))
            ti.sync()
            times[k].append(time.perf_counter() - t0)
    ref = min(times[next(iter(grids))])

    g = np.arange(s / 2, size[0], s)
    lat = np.stack(np.meshgrid(g, g, np.arange(s / 2, 0.009, s), indexing="ij"), -1).reshape(-1, 3)
    M = mound(lat)
    Mf = ti.Vector.field(3, ti.f32, shape=len(M))
    Mf.from_numpy(M.astype(np.float32))
    shape, dx = grid_shape(size, args.grid)
    print(f"arch {arch}; {len(x)} particles, grid {args.grid} {tuple(shape)}; ms per build (min / median of {args.reps})")
    print(f"{'method':>22} {'min':>7} {'median':>7} {'ratio':>6} {'rms [s]':>8} {'slope':>7} {'mound/A':>8}")
    for k, gr in grids.items():
        gr.build(X, len(x))
        phi = gr.phi.to_numpy()
        rms, _ = height_rms(phi, dx, size, 3 * s)
        slope = slope_rms_deg(phi, dx, size, 3 * s)
        gr.build(Mf, len(M))
        z = surface_height(gr.phi.to_numpy(), dx)
        far = np.median(z[3:12, 3:12])  # a corner of the pool, far from the mound
        t = np.array(times[k]) * 1e3
        print(f"{k:>22} {t.min():7.2f} {np.median(t):7.2f} {t.min() / (ref * 1e3):6.2f} {rms / s:8.4f} "
              f"{slope:6.2f}d {(np.nanmax(z) - far) / 0.004:8.3f}")


if __name__ == "__main__":
    main()
