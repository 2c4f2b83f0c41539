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
    import numpy as np

    sg = renderer.spike_grid
    r = sg.ratio.to_numpy()
    g = np.clip(np.asarray(points, float) / sg.dxc, 0.0, np.array(r.shape) - 1 - 1e-4)
    i = np.floor(g).astype(int)
    f = g - i
    out = np.zeros(len(g))
    for c in np.ndindex(2, 2, 2):
        w = np.prod([f[:, a] if c[a] else 1.0 - f[:, a] for a in range(3)], axis=0)
        out += w * r[i[:, 0] + c[0], i[:, 1] + c[1], i[:, 2] + c[2]]
    return out
