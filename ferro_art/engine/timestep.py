"""Adaptive time step: the smallest of the limits that keep explicit SPH stable.

- CFL:           dt <= cfl * h / v_max          (a particle moves less than a fraction of h)
- acceleration:  dt <= 0.25 sqrt(h / a_max)     (Monaghan 1992). a_max: with an implicit pressure
                 (DFSPH) the largest acceleration the pressure has not balanced: the net one over the
                 last step (all forces and both solves, |v - v_last| / dt_last) plus the change of the
                 non-pressure force since (|a - a_last|: a magnet switched on is seen at once), at most
                 the non-pressure a_max (never a shorter step than that) and at least |g| (a resting
                 pool keeps gravity's limit: at CFL alone, 6.9 ms on presets/stress/max_dt_x100, it
                 compressed 5.7x more). Otherwise (WCSPH, the first step after a reset or restore) the
                 non-pressure a_max. A force the pressure balances (the Kelvin pull under the free
                 surface of a pool over a magnet, ~6 g) moves nothing and does not shorten the step; one
                 that moves the fluid does (docs/physics.md 2.5)
- viscosity:     dt <= 0.125 l^2 / nu, l = h/2  (explicit diffusion; l is the smoothing length, half
                 the cubic spline's support h: with h itself the limit was 4x too large and a
                 viscous pool (nu = 5e-3, presets/stress/viscosity_x1000) blew up in 15 steps)
- capillary:     dt <= sqrt(rho0 dx^3 / (2 pi sigma))  (Brackbill 1992)
- sound (WCSPH): dt <= cfl * h / (c + v_max)
- the preset's max_dt.
Also the place where NaN/Inf is detected: the reductions see every velocity and acceleration.
The step's one read-back: the neighbour build's overflow counters come back in the same vector.
"""
import math

import taichi as ti


@ti.kernel
def max_speed_and_acceleration(p: ti.template(), inv_dt_last: ti.f32) -> ti.types.vector(7, ti.f32):
    """(max |v|, max |a|, count of non-finite values) over fluid particles, then this step's neighbour
    build: (neighbours dropped, particles that lost some, their largest count), then the largest
    unbalanced acceleration |v - v_last| * inv_dt_last + |a - a_last| (0 when inv_dt_last is 0): the net
    one over the last step and what the non-pressure forces changed since; v_last, a_last <- v, a.
    Folded in here so the step still waits for the device once; the counts are exact in f32 up to 2^24."""
    vmax = 0.0
    amax = 0.0
    anet = 0.0
    bad = 0.0
    for i in range(p.nf[None]):
        v2 = p.v[i].norm_sqr()
        a2 = p.a[i].norm_sqr()
        x2 = p.x[i].norm_sqr()
        if not (v2 < 1e30 and a2 < 1e30 and x2 < 1e30):  # false for NaN and Inf
            bad += 1.0
        else:
            ti.atomic_max(vmax, ti.sqrt(v2))
            ti.atomic_max(amax, ti.sqrt(a2))
            if inv_dt_last > 0:
                ti.atomic_max(anet, (p.v[i] - p.v_last[i]).norm() * inv_dt_last + (p.a[i] - p.a_last[i]).norm())
        p.v_last[i] = p.v[i]
        p.a_last[i] = p.a[i]
    g = p.grid
    return ti.Vector([vmax, amax, bad, ti.cast(g.overflow[None], ti.f32), ti.cast(g.overflowed[None], ti.f32),
                      ti.cast(g.worst[None], ti.f32), anet])


def choose_dt(solver, material, h, dx, vmax, amax, extra=None):
    """Return (dt, name of the limit that set it). ``extra``: the pressure solver's own limits
    (WCSPH: its sound speed)."""
    lim = {"max_dt": solver.max_dt, "cfl": solver.cfl * h / max(vmax, 1e-12), **(extra or {})}
    if amax > 0:
        lim["acceleration"] = 0.25 * math.sqrt(h / amax)
    if material.viscosity > 0:
        # Monaghan's 0.125 l^2 / nu is for the smoothing length l = h / 2 of the cubic spline (h = support);
        # measured: 0.05 h^2/nu still diverged, 0.03 h^2/nu held (stability report, viscosity_x1000)
        lim["viscosity"] = 0.125 * (0.5 * h) ** 2 / material.viscosity
    if material.surface_tension > 0 and material.surface_tension_model != "none":
        lim["capillary"] = math.sqrt(material.rest_density * dx**3 / (2 * math.pi * material.surface_tension))
    name = min(lim, key=lim.get)
    return lim[name], name
