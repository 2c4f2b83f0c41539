"""`ferro-art report look`: the picture measured (issue 11): how black the fluid is, how regular
the spike lattice, how smooth the pool, how high the mound.

The geometry measures read the renderer's implicit surface (``Renderer.field_at``: F > 0 inside
the fluid, spikes included, as of the last rendered frame), not the pixels, so they hold for any
camera:

* ``height_map``: the surface height z(x, y) on a regular grid of columns (the top crossing of
  F = 0 along each vertical line, linearly interpolated between samples);
* ``spike_tips``: the local maxima of that height map standing out of their surroundings;
* ``hexatic_order``: the bond-orientational order |psi_6| of each tip, |mean_j exp(6 i theta_j)|
  over its six nearest tips, for tips with a complete first shell (1 for a perfect triangular
  lattice, ~0.3 for random points);
* ``lattice_wavelength``: the planform's wavelength from the tips: the nearest-neighbour distance
  a of the triangular lattice of peaks of eq. 14 is 2 lambda / sqrt(3) (three plane waves of
  wavenumber k = 2 pi / lambda at 120 degrees), so lambda = (sqrt(3) / 2) a, a the mean bond.

Imports nothing heavy at import time (the CLI lists the report kinds by importing them).
"""
import math

SQRT3 = math.sqrt(3.0)


def height_map(renderer, x_range, y_range, step, z_range, dz):
    """(xs, ys, z) with z[i, j] the highest surface crossing on the vertical line (xs[i], ys[j])
    between z_range (NaN where the column holds no fluid). step, dz: column and sample spacing (m)."""
    import numpy as np

    xs = np.arange(x_range[0], x_range[1] + 0.5 * step, step)
    ys = np.arange(y_range[0], y_range[1] + 0.5 * step, step)
    zs = np.arange(z_range[0], z_range[1] + 0.5 * dz, dz)
    out = np.full((len(xs), len(ys)), np.nan)
    for i, x in enumerate(xs):  # one row of columns per call: bounded memory
        X, Y, Z = np.meshgrid([x], ys, zs, indexing="ij")
        pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
        f = renderer.field_at(pts).reshape(len(ys), len(zs))
        inside = f >= 0.0
        has = inside.any(axis=1)
        top = len(zs) - 1 - np.argmax(inside[:, ::-1], axis=1)  # last sample inside
        for j in np.nonzero(has)[0]:
            k = top[j]
            if k + 1 < len(zs):
                a, b = f[j, k], f[j, k + 1]
                out[i, j] = zs[k] + dz * a / (a - b)
            else:
                out[i, j] = zs[k]
    return xs, ys, out


def spike_tips(xs, ys, z, prominence, window=None):
    """(n, 3) tips: points of the height map that are the maximum of their (2 window + 1)^2
    neighbourhood and stand at least ``prominence`` (m) above its minimum."""
    import numpy as np

    step = float(xs[1] - xs[0])
    w = window or max(2, int(round(0.002 / step)))
    zz = np.where(np.isfinite(z), z, -np.inf)
    tips = []
    nx, ny = z.shape
    for i in range(w, nx - w):
        for j in range(w, ny - w):
            c = zz[i, j]
            if not np.isfinite(c):
                continue
            blk = zz[i - w:i + w + 1, j - w:j + w + 1]
            if c >= blk.max() and np.count_nonzero(blk == c) == 1 and c - blk[np.isfinite(blk)].min() >= prominence:
                tips.append((xs[i], ys[j], c))
    return np.array(tips).reshape(-1, 3)


def neighbours(tips, k=6):
    """Indices (n, k) of each tip's k nearest other tips, and their distances."""
    import numpy as np

    p = np.asarray(tips, float)[:, :2]
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    idx = np.argsort(d, axis=1)[:, :k]
    return idx, np.take_along_axis(d, idx, axis=1)


def hexatic_order(tips, shell=1.3):
    """|psi_6| per tip over its six nearest tips, for tips whose six nearest all lie within
    ``shell`` x the median nearest-neighbour distance (a complete first shell; the second shell
    of a triangular lattice lies at sqrt(3) x); NaN for the others (the region's edge)."""
    import numpy as np

    p = np.asarray(tips, float)[:, :2]
    out = np.full(len(p), np.nan)
    if len(p) < 7:
        return out
    idx, d = neighbours(p, 6)
    complete = d[:, 5] <= shell * float(np.median(d[:, 0]))
    v = p[idx] - p[:, None, :]
    psi = np.abs(np.exp(6j * np.arctan2(v[..., 1], v[..., 0])).mean(axis=1))
    out[complete] = psi[complete]
    return out


def lattice_wavelength(tips, shell=1.3):
    """The planform wavelength from the tips: (sqrt(3) / 2) x the mean length of the first-shell
    bonds (every pair closer than ``shell`` x the median nearest-neighbour distance; the mean of
    all bonds, not each tip's nearest, which is biased short by the tips' placement noise)."""
    import numpy as np

    p = np.asarray(tips, float)[:, :2]
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    bonds = d[np.triu(d <= shell * float(np.median(d.min(axis=1))), 1)]
    return 0.5 * SQRT3 * float(bonds.mean())


def ratio_at(renderer, points):
    """M / Mc at points (n, 3), trilinear from the renderer's spike grid (as of its last frame)."""
    return coarse_at(renderer, points, renderer.spike_grid.ratio.to_numpy())


def coarse_at(renderer, points, values):
    """Trilinear read at points (n, 3) of ``values``, an array on the spike grid's coarse nodes
    (as the march reads them, spike_field.SpikeField.coarse_lerp)."""
    import numpy as np

    sg = renderer.spike_grid
    g = np.clip(np.asarray(points, float) / sg.dxc, 0.0, np.array(values.shape[:3]) - 1 - 1e-4)
    i = np.floor(g).astype(int)
    f = g - i
    out = np.zeros(len(g))
    for c in np.ndindex(2, 2, 2):
        w = np.prod([f[:, a] if c[a] else 1.0 - f[:, a] for a in range(3)], axis=0)
        out += w * values[i[:, 0] + c[0], i[:, 1] + c[1], i[:, 2] + c[2]]
    return out


# --------------------------------------------------------------------------------------
# the report: the stored states rendered and measured (a few minutes; no long simulation)
# --------------------------------------------------------------------------------------
STILL = "tests/data/default_t9.npz"  # the default preset 1 s after its closest keyframe
POOL = "tests/data/still_pool.npz"  # the default preset without its magnet, at rest after 2 s
GRIDS = (64, 96, 128)


def add_arguments(parser):
    parser.add_argument("preset", nargs="?", default="presets/default.toml", help="the preset whose look is measured")
    parser.add_argument("--out", default="docs/look", help="where look.md and its images go")


def _luminance_stats(img, fluid):
    import numpy as np

    from ..render import studio

    y = studio.luminance(img)[fluid]
    return dict(fluid_px=float(fluid.mean()), median=float(np.median(y)), p10=float(np.percentile(y, 10)),
                highlights=float(np.mean(y >= 220.0)))


def run(args) -> int:
    import time
    from pathlib import Path

    import imageio.v3 as iio
    import numpy as np

    from .. import spikes as sp
    from ..engine import backend
    from ..render.renderer import FLATTEN, Renderer
    from ..render.surface import SurfaceGrid, grid_shape
    from ..render.surface_metrics import height_rms
    from ..run.pipeline import render_settings
    from ..scene import load_preset, with_changes

    t_start = time.perf_counter()
    arch = backend.init(getattr(args, "arch", "auto"))
    import taichi as ti

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = load_preset(args.preset)
    model = sp.spike_model(scene.material, scene.spikes, 9.81)
    d = np.load(STILL)
    x, h = d["x"], d["h"]
    L = ["# The look, measured", "",
         f"Regenerate: `ferro-art report look {args.preset} --out {args.out}` (arch {arch}).", "",
         f"States: `{STILL}` (the default preset 1 s after its magnet's closest keyframe, from a real "
         f"simulation: tests/data/make_default_t9.py) and `{POOL}` (the pool without its magnet, at rest "
         "after 2 s: tests/data/make_still_pool.py). The bars are issue 11's.", ""]

    # 1. material and light: the default still at the preset's size and camera
    r = Renderer(render_settings(scene), scene.container.size, len(x), model, particle_spacing=scene.particles.spacing)
    img = r.render_numpy(x, h, dt=10.0)
    ms = []
    for _ in range(3):
        t0 = time.perf_counter()
        img = r.render_numpy(x, h, dt=1.0 / 30.0)
        ti.sync()
        ms.append((time.perf_counter() - t0) * 1e3)
    fluid = r.marcher.depth.to_numpy() >= 0.0
    lum = _luminance_stats(img, fluid)
    iio.imwrite(out / "still.png", img)
    L += ["## 1. Material and light", "", "![the default still](still.png)", "",
          "| measure | value | bar |", "|---|---:|---|",
          f"| fluid pixels | {100 * lum['fluid_px']:.1f} % | |",
          f"| median fluid luminance | {lum['median']:.1f} / 255 | <= 30 |",
          f"| 10th percentile | {lum['p10']:.1f} / 255 | |",
          f"| fluid pixels >= 220 (highlights) | {100 * lum['highlights']:.2f} % | 0.3-5 % |",
          f"| frame time {r.width} x {r.height}, spikes, AA | {np.median(ms):.0f} ms (median of 3; this machine, "
          f"load {__import__('os').getloadavg()[0]:.1f}) | <= 150 ms (benchmarks/bench_render.py --still) |", ""]

    # 2. a smooth pool
    p = np.load(POOL)
    px = (p["positions"].astype(float) / 65535 * p["size"]).astype(np.float32)
    size, s = p["size"], float(p["spacing"])
    xf = ti.Vector.field(3, ti.f32, shape=len(px))
    xf.from_numpy(px)
    rows = []
    for f in (0.0, FLATTEN):
        g = SurfaceGrid(size, int(scene.render.grid), s, 0.8, flatten=f)
        g.build(xf, len(px))
        _, dx = grid_shape(size, int(scene.render.grid))
        rms, _ = height_rms(g.phi.to_numpy(), dx, size, 3 * s)
        rows.append((f, rms / s))
    L += ["## 2. A smooth pool", "",
          "Rendered surface height (phi = 1/2 along the grid's columns), RMS about its mean, columns >= 3 "
          "spacings from the walls:", "", "| surface | RMS [spacings] | bar |", "|---|---:|---|"]
    L += [f"| {'flattened (the renderer)' if f else 'plain Gaussian'} | {v:.4f} | <= 0.05 |" for f, v in rows]
    L += [""]

    # 3. the spike lattice at three grids
    L += ["## 3. The spike lattice", "",
          "Tips: maxima of the implicit surface's height map (0.25 mm columns) standing 1.5 mm out of their "
          "surroundings; |psi_6| over the six nearest tips of those with a complete first shell where "
          "M > 1.2 Mc; the wavelength from the mean first-shell bond (sqrt(3)/2 of it).", "",
          "| render.grid | tips | M > 1.2 Mc | complete shells | mean psi_6 | lambda from tips | 2 pi / k | "
          "error |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for grid in GRIDS:
        cfg = with_changes(render_settings(scene, 64, 36), grid=grid)
        rg = Renderer(cfg, scene.container.size, len(x), model, particle_spacing=scene.particles.spacing)
        rg.render_numpy(x, h, dt=10.0)
        xs, ys, z = height_map(rg, (0.001, scene.container.size[0] - 0.001), (0.001, scene.container.size[1] - 0.001),
                               0.00025, (0.002, 0.03), 0.0001)
        tips = spike_tips(xs, ys, z, prominence=1.5e-3)
        ratio = ratio_at(rg, tips)
        psi = hexatic_order(tips)
        strong = ratio > 1.2
        shell = strong & np.isfinite(psi)
        lam_k = 2.0 * np.pi / rg.spike_grid.k
        lam = lattice_wavelength(tips[strong]) if strong.sum() > 1 else float("nan")
        L.append(f"| {grid} | {len(tips)} | {int(strong.sum())} | {int(shell.sum())} | "
                 f"{np.mean(psi[shell]) if shell.any() else float('nan'):.3f} | {lam * 1e3:.2f} mm | {lam_k * 1e3:.2f} mm | "
                 f"{100 * (lam / lam_k - 1):+.1f} % |")
    L += ["", "Bars: |psi_6| >= 0.7 where M > 1.2 Mc; spacing within 2 % of lambda whatever render.grid.", "",
          "## 4. The mound", "",
          "tests/test_mound.py: a trough over a dipole settles to the ferrohydrodynamic Bernoulli balance "
          "(with the magnetic normal traction on); see its docstring for the numbers.", "",
          f"Whole report: {time.perf_counter() - t_start:.0f} s.", ""]
    (out / "look.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0
