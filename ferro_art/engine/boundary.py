"""Solid container walls: Akinci et al. 2012 boundary particles, and a hard clamp.

The walls of the box [0, size] are sampled by one layer of particles at half a spacing outside
the wall (fluid sits half a spacing inside, so the two are one spacing apart). Each boundary
particle gets the volume V_b = 1 / sum_k W_bk over boundary neighbours (Akinci 2012, eq. 4), which
corrects for uneven sampling. The pressure solver pushes fluid off them; as a second line of
defence the integrator clamps every fluid particle into the box and removes its outward velocity,
so that no particle ever leaves the container whatever the solver does.
"""

import numpy as np
import taichi as ti

from .kernels import cubic


def wall_particles(size, spacing: float) -> np.ndarray:
    """Positions (M,3) of one layer of boundary particles on the six faces of the box [0,size]."""
    off = 0.5 * spacing
    lo = np.array([-off] * 3)
    hi = np.asarray(size, float) + off
    counts = [max(2, int(np.ceil((hi[a] - lo[a]) / spacing)) + 1) for a in range(3)]
    axes = [np.linspace(lo[a], hi[a], counts[a]) for a in range(3)]
    pts = []
    for a in range(3):
        b, c = [d for d in range(3) if d != a]
        B, C = np.meshgrid(axes[b], axes[c], indexing="ij")
        for val in (lo[a], hi[a]):
            p = np.empty((B.size, 3))
            p[:, a] = val
            p[:, b] = B.ravel()
            p[:, c] = C.ravel()
            pts.append(p)
    pts = np.concatenate(pts)
    # edges and corners were emitted by two or three faces: keep one copy
    key = np.round(pts / (0.25 * spacing)).astype(np.int64)
    _, idx = np.unique(key, axis=0, return_index=True)
    return pts[np.sort(idx)]


@ti.kernel
def boundary_volumes(p: ti.template()):
    """Akinci 2012: V_b = 1 / sum over boundary neighbours (self included) of W."""
    h2 = p.h * p.h
    for b in range(p.cap, p.n_total):
        ci = p.grid.cell_coord(p.x[b])
        s = cubic(0.0, p.h)
        for off in ti.grouped(ti.ndrange((-1, 2), (-1, 2), (-1, 2))):
            cc = ci + off
            if 0 <= cc[0] < p.grid.dims[0] and 0 <= cc[1] < p.grid.dims[1] and 0 <= cc[2] < p.grid.dims[2]:
                c = p.grid.cell_index(cc)
                for k in range(p.grid.cell_start[c], p.grid.cell_start[c + 1]):
                    j = p.grid.sorted[k]
                    if j >= p.cap and j != b:
                        r2 = (p.x[b] - p.x[j]).norm_sqr()
                        if r2 < h2:
                            s += cubic(ti.sqrt(r2), p.h)
        p.vol[b] = 1.0 / s


@ti.kernel
def split_density(p: ti.template(), rho_f: ti.template(), rho_b: ti.template()):
    """Fluid and boundary parts of each fluid particle's density ratio (for calibration)."""
    for i in range(p.nf[None]):
        f = p.V0 * cubic(0.0, p.h)
        b = 0.0
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            w = p.vol[j] * cubic((p.x[i] - p.x[j]).norm(), p.h)
            if j < p.cap:
                f += w
            else:
                b += w
        rho_f[i] = f
        rho_b[i] = b


def calibrate_boundary(p, x_fluid: np.ndarray, size) -> float:
    """Scale boundary volumes so that fluid resting on a flat wall has rest density.

    With one layer, Akinci's V_b over-counts the wall for our lattice (bottom layer at 1.07 rho0):
    the pressure solver would then kick the fluid off the floor at t = 0. gamma is fitted on the
    particles of the first layer above the floor, away from the side walls. Returns gamma.
    """
    n = p.n_fluid
    # two per-step scratch fields of the particles hold the split (nothing allocated: a reset calls this)
    rf, rb = p.factor, p.s
    split_density(p, rf, rb)
    rf, rb = rf.to_numpy()[:n], rb.to_numpy()[:n]
    x = x_fluid
    floor = (x[:, 2] < p.spacing) & np.all((x[:, :2] > p.h) & (x[:, :2] < np.asarray(size)[:2] - p.h), axis=1)
    if floor.sum() < 4:
        return 1.0
    gamma = float(np.clip(np.median((1.0 - rf[floor]) / np.maximum(rb[floor], 1e-6)), 0.2, 2.0))
    vol = p.vol.to_numpy()
    vol[p.cap:] *= gamma  # the boundary (slots from cap on)
    p.vol.from_numpy(vol)
    return gamma


@ti.kernel
def enforce_container(p: ti.template(), size: ti.types.vector(3, ti.f32), margin: ti.f32) -> ti.i32:
    """Clamp fluid into [margin, size - margin] and remove outward velocity; returns how many were clamped."""
    clamped = 0
    for i in range(p.nf[None]):
        for a in ti.static(range(3)):
            if p.x[i][a] < margin:
                p.x[i][a] = margin
                if p.v[i][a] < 0:
                    p.v[i][a] = 0.0
                clamped += 1
            elif p.x[i][a] > size[a] - margin:
                p.x[i][a] = size[a] - margin
                if p.v[i][a] > 0:
                    p.v[i][a] = 0.0
                clamped += 1
    return clamped
