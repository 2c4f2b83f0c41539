"""Kelvin force on the magnetised fluid (the paper's eq. 10-12, with the sign fixed), and the
magnetic normal traction at the free surface.

For a linear fluid (M = chi H) with curl-free H the Kelvin force density is
    f = mu0 (M . grad) H = grad(phi),  phi = mu0 chi |H|^2 / 2,
which points toward the stronger field (the printed minus sign of eq. 10 is wrong;
docs/physics.md §6.1).
The gradient is taken by SPH in the *difference* form
    grad phi_i = sum_j V_j / rho_j (phi_j - phi_i) grad W_ij,
which vanishes for a constant phi even where the neighbourhood is cut by the free surface.
Eq. 12's plain sum (phi_j alone) and its symmetric variant (phi_i + phi_j) do not: at the surface they
leave a spurious force normal to the surface proportional to phi itself, the surface artefact of
dipole SPH (Shao, Huang, Michels 2022; docs/physics.md §6.3); tests/test_kelvin_force.py measures the
symmetric variant against the difference form. Near the magnet the field is steep; the acceleration
is capped at `kelvin_force_max` g so one step can not fling particles through the wall.

Normal traction. With the Kelvin body force the stress balance at a free surface against air is
``p* + mu0 M_n^2 / 2 = p0`` (Rosensweig, Ferrohydrodynamics, the ferrohydrodynamic Bernoulli equation
with the magnetic normal traction; M_n the normal component of M just inside): the field's jump across
the surface pulls the surface outwards. SPH's free surface has p = 0 and no such pull, and the
difference-form body force does not make it (the jump lies outside the fluid's particles): without it
the mound over a magnet follows mu0 chi H^2 / 2 alone, half the balance at chi = 1 in a normal field
(tests/test_mound.py measures both). It enters as a gauge: with p' = p* + psi, psi any smooth
field in the fluid equal to mu0 M_n^2 / 2 on the free surface, the surface condition becomes p' = 0
(what SPH imposes) and the body force grad(phi + psi); the flow is the same, only the pressure is
shifted, and p' stays >= 0 (SPH has no tension). ferro-art takes psi = mu0 (M . u)^2 / 2 with u the
scene's up (against gravity): exact where the free surface is level; on a tilted surface it puts
(M . u)^2 for (M . n)^2 (tests/test_mound.py: on its rim's 17 degree flank, where M lies nearly along
the surface, 0.4 Pa for 7.4 Pa, 0.5 mm or 6 % of the 8 mm mound). A vertical free surface in a vertical
field would get a traction it should not have; the scenes here (a pool over a magnet) have none.
With the traction a level surface under a normal field is unstable above the Rosensweig onset Mc
(docs/physics.md §7), as it should be: the SPH then grows its own surface waves there (presets/stress/
chi_10.toml, M = 1.6 Mc at chi = 10: the pool no longer rests, 0.44 m/s after 60 steps). So it is
off unless the preset asks for it (magnetization.normal_traction; tests/data/mound.toml does).

Pressure gauge (docs/physics.md 6.6). In a pool over a magnet the potential is largest at the floor.
There the pressure balances a Kelvin acceleration of 10-40 g, and as an explicit force that set the
time step (0.25 sqrt(h / a): 1 ms). The pressure it leaves at the floor is stiff (k ~ 1 m^2/s^2),
so only dropping the limit let the floor particles shake. The potential's part above its free-surface
maximum C, (phi - C)+, vanishes on the whole free surface, so it is a pure pressure: the force is taken
from min(phi, C), the same flow, the pressure lower by (phi - C)+. C is the largest potential within h
of the particles without pressure or neighbours (the free surface, and spray: surface_potential),
so that no surface particle's force changes. A bulk particle taken for surface only raises C, the
safe side.
"""
import taichi as ti

from .kernels import cubic_grad

MU0 = 4e-7 * 3.141592653589793
SURFACE_DENSITY = 0.97  # below this density ratio a particle counts as free surface (the top layer reads 0.6-0.9)
# The ceiling's rise per step, at most. A bulk particle under the magnet whose k touches 0 for a step
# counts as surface and would lift the ceiling to the floor's potential (x25 on presets/live.toml) for
# that step, and the acceleration limit with it (1 ms). 1.25 a step follows a magnet brought up
# x1000 within 30 steps (~0.1 s); a falling ceiling follows at once.
CAP_RISE = 1.25


@ti.func
def _potential(h, chi, traction, up):
    """phi + traction psi at one particle: mu0 chi |H|^2 / 2 + traction mu0 (chi H . up)^2 / 2
    (traction 0 adds exactly 0: the Kelvin force alone, bit for bit as before the traction)."""
    mu = chi * h.dot(up)
    return 0.5 * MU0 * chi * h.norm_sqr() + traction * (0.5 * MU0 * mu * mu)


@ti.func
def is_free_surface(p: ti.template(), i):
    """No pressure after the last solve (k = 0), or too few neighbours (rho < SURFACE_DENSITY): the
    free surface and spray, with bulk particles whose k touches 0 (the safe side: more, not fewer)."""
    return p.k[i] <= 0.0 or p.rho[i] < SURFACE_DENSITY


@ti.kernel
def _surface_potential(p: ti.template(), H: ti.template(), chi: ti.f32, traction: ti.f32,
                       up: ti.types.vector(3, ti.f32), out: ti.template()):
    """out[None] <- the largest potential phi + psi within h of the free surface: over the particles
    that carry no pressure (k = 0 after the last density solve) or lack neighbours
    (is_free_surface) and their neighbours, rising by at most CAP_RISE a step from the last
    value (out[None] itself; +inf after a reset)."""
    c = 0.0
    for i in range(p.nf[None]):
        if is_free_surface(p, i):
            # the neighbours too: a surface particle's force is its neighbours' potential differences,
            # so none of them may be capped (with the surface's own potential as the ceiling, the top
            # layer lost its pull: tests/data/mound.toml kept no mound)
            m = _potential(H[i], chi, traction, up)
            for k in range(p.grid.nb_count[i]):
                m = ti.max(m, _potential(H[p.grid.nb[i, k]], chi, traction, up))
            ti.atomic_max(c, m)
    out[None] = ti.min(c, out[None] * CAP_RISE)


@ti.kernel
def _kelvin_force(p: ti.template(), H: ti.template(), chi: ti.f32, a_max: ti.f32, symmetric: ti.i32,
                  traction: ti.f32, up: ti.types.vector(3, ti.f32), cap: ti.template()):
    c = cap[None]
    for i in range(p.nf[None]):
        phi_i = ti.min(_potential(H[i], chi, traction, up), c)
        g = ti.Vector([0.0, 0.0, 0.0])
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            phi_j = ti.min(_potential(H[j], chi, traction, up), c)
            w = p.vol[j] / p.rho[j] * cubic_grad(p.x[i] - p.x[j], p.h)
            if symmetric:
                g += (phi_i + phi_j) * w  # symmetric variant of eq. 12's sum: spurious normal force at the surface
            else:
                g += (phi_j - phi_i) * w
        acc = g / (p.rho0 * p.rho[i])
        n = acc.norm()
        if n > a_max:
            acc *= a_max / n
        p.a[i] += acc


_NO_CAP = {}


def _no_cap():
    """A 0-d field holding +inf (per Taichi runtime: fields die with ti.reset)."""
    f = _NO_CAP.get("f")
    if f is None:
        f = _NO_CAP["f"] = ti.field(ti.f32, ())
    f[None] = float("inf")
    return f


def surface_potential(p, H, chi, out, traction=0.0, up=(0.0, 0.0, 1.0)):
    """out[None] = the largest Kelvin potential (phi + psi, in J/m^3) on the free surface (see the
    module doc: the pressure gauge). Stays on the device: no read-back."""
    _surface_potential(p, H, float(chi), float(traction), ti.Vector([float(c) for c in up]), out)


def add_kelvin_force(p, H, chi, a_max, symmetric=0, traction=0.0, up=(0.0, 0.0, 1.0), cap=None):
    """Add the Kelvin acceleration (capped at ``a_max`` m/s^2) to p.a.

    ``traction`` 1: with the free surface's normal traction as the gauge term mu0 (M . up)^2 / 2;
    0: the Kelvin body force alone. ``up``: unit vector against gravity. ``cap``: a 0-d field with the
    potential's ceiling (surface_potential; the module doc's pressure gauge); None: none.
    """
    _kelvin_force(p, H, float(chi), float(a_max), int(symmetric), float(traction), ti.Vector([float(c) for c in up]),
                  cap if cap is not None else _no_cap())
