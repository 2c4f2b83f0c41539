"""The container: calibration of the walls' density map (walls.py), and the clamp behind it.

The walls themselves are a density map of the box (walls.py): the pressure solvers push the fluid
off them. As the last line of defence the integrator clamps every fluid particle into the box and
removes its outward velocity, so that no particle ever leaves the container whatever the solver
does; the step stats count how many it caught (StepStats.clamped), and the containment tests
assert that it is rare.
"""

import numpy as np
import taichi as ti

from .kernels import cubic

# The clamp acts this close to the wall (in spacings): well inside the half spacing where the
# walls' pressure holds the fluid, so that it catches only what the pressure let through.
CLAMP_MARGIN = 0.05


@ti.kernel
def split_density(p: ti.template(), rho_f: ti.template(), rho_b: ti.template()):
    """Fluid and wall parts of each fluid particle's density ratio (for calibration)."""
    for i in range(p.nf[None]):
        f = p.V0 * cubic(0.0, p.h)
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            f += p.vol[j] * cubic((p.x[i] - p.x[j]).norm(), p.h)
        rho_f[i] = f
        rho_b[i] = p.walls.density_and_gradient(p.x[i])[0]


def calibrate_boundary(p, x_fluid: np.ndarray, size) -> float:
    """Scale the walls' map so that a lattice layer resting on a flat wall has rest density.

    The continuum wall stands for the fluid's own mirror image, which a lattice samples in layers:
    the two differ by a few per cent at the first layer. gamma is fitted on the particles of the
    first layer above the floor, away from the side walls. Returns gamma."""
    n = p.n_fluid
    p.walls.gamma[None] = 1.0
    # two per-step scratch fields of the particles hold the split (nothing allocated: a reset calls this)
    rf, rb = p.factor, p.s
    split_density(p, rf, rb)
    rf, rb = rf.to_numpy()[:n], rb.to_numpy()[:n]
    x = x_fluid
    floor = (x[:, 2] < p.spacing) & np.all((x[:, :2] > p.h) & (x[:, :2] < np.asarray(size)[:2] - p.h), axis=1)
    if floor.sum() < 4:
        return 1.0
    gamma = float(np.clip(np.median((1.0 - rf[floor]) / np.maximum(rb[floor], 1e-6)), 0.2, 2.0))
    p.walls.gamma[None] = gamma
    return gamma


@ti.func
def _contain(p: ti.template(), i, size, margin):
    """Clamp particle i into [margin, size - margin], its outward velocity removed; 1 if it was caught."""
    hit = 0
    for a in ti.static(range(3)):
        if p.x[i][a] < margin:
            p.x[i][a] = margin
            if p.v[i][a] < 0:
                p.v[i][a] = 0.0
            hit = 1
        elif p.x[i][a] > size[a] - margin:
            p.x[i][a] = size[a] - margin
            if p.v[i][a] > 0:
                p.v[i][a] = 0.0
            hit = 1
    return hit


@ti.kernel
def enforce_container(p: ti.template(), size: ti.types.vector(3, ti.f32), margin: ti.f32) -> ti.i32:
    """Clamp fluid into [margin, size - margin] and remove outward velocity; returns how many
    particles were clamped (once each, whatever the number of walls)."""
    clamped = 0
    for i in range(p.nf[None]):
        clamped += _contain(p, i, size, margin)
    return clamped


@ti.kernel
def drift_and_contain(p: ti.template(), dt: ti.f32, size: ti.types.vector(3, ti.f32), margin: ti.f32) -> ti.i32:
    """x += dt v, then the clamp of enforce_container, in one pass; returns how many it caught."""
    clamped = 0
    for i in range(p.nf[None]):
        p.x[i] += dt * p.v[i]
        clamped += _contain(p, i, size, margin)
    return clamped
