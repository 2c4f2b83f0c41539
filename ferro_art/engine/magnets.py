"""External magnetic fields of the scene's magnets (SI: H in A/m, x in m).

Three magnet models, each as a pure numpy closed form (vectorised over points, float64)
and as a Taichi ``ti.func`` twin inside :class:`MagnetSet` (float32) that the SPH kernels call:

* ``dipole``: point dipole, paper eq. (5) in SI form ``H = (3 (m.r^) r^ - m) / (4 pi r^3)``
  (the paper divides by mu; in SI the field of a moment m [A m^2] has no mu,
  docs/physics.md §4.1).
* ``bar``: the paper's bar magnet (eq. 4): magnetic charges +q_m at the north pole
  ``position + direction L/2`` and -q_m at the south pole; a charge q_m [A m] gives
  ``H = q_m r / (4 pi r^3)``. Its far field is the dipole of moment ``q_m L direction``.
* ``coil``: a circular current loop of radius R with ``turns`` turns carrying ``current`` [A],
  off axis too, by the closed form in complete elliptic integrals K(k), E(k), which are
  evaluated with the arithmetic-geometric mean (AGM, quadratic convergence; 12 steps reach
  float64 precision for the k allowed by the core radius). On the axis it reduces to
  ``H = N I R^2 / (2 (R^2 + z^2)^1.5)``; far away it is the dipole ``m = N I pi R^2``.

Near-field regularisation (the "core radius")
---------------------------------------------
All three fields are singular at their sources (poles, dipole centre, wire). A particle or a
wall cell touching the magnet must still see a finite field, so every model clamps the
distance to its source from below by a core radius ``c`` (see :func:`core_radius`):

* charge:  ``1/r^3 -> 1/max(r, c)^3``: inside the core it is exactly the field of a
  uniformly charged ball of radius c (linear in r, zero at the centre; continuous at r = c).
* dipole:  ``1/r^3, 1/r^5 -> 1/max(r, c)^3, 1/max(r, c)^5``: continuous at r = c, bounded
  by ``2 |m| / (4 pi c^3)`` everywhere.
* coil:    the squared distance to the wire ``(R - rho)^2 + z^2`` is clamped below by c^2
  (the wire gets a thickness); the field stays finite on the wire.

Default cores: bar and dipole ``0.25 * length`` (the paper's magnet size), coil ``0.1 * radius``,
never below ``MIN_CORE`` = 0.1 mm.

Gradients ``dH_i/dx_j`` (3x3, row i = component, column j = derivative) are analytic for the
dipole and the charges (the clamped form differentiated consistently: inside a core the
1/r^n factors are constants) and central finite differences of the closed form for the coil
(relative step 1e-2 of the distance to the wire in float32, 1e-5 in float64; truncation
error ~ step^2).
"""

import math
from typing import Sequence

import numpy as np
import taichi as ti

MU0 = 4e-7 * math.pi
FOUR_PI = 4.0 * math.pi
MIN_CORE = 1e-4  # [m] lower bound for every core radius
AGM_STEPS = 12

KIND_DIPOLE, KIND_BAR, KIND_COIL = 0, 1, 2
KINDS = {"dipole": KIND_DIPOLE, "bar": KIND_BAR, "coil": KIND_COIL}


def core_radius(state) -> float:
    """Distance below which the field of ``state`` (a MagnetState) is clamped [m]."""
    if state.type == "coil":
        c = 0.1 * float(state.radius)
    else:
        c = 0.25 * float(state.length)
    return max(c, MIN_CORE)


# --------------------------------------------------------------------------------------
# numpy closed forms (float64)
# --------------------------------------------------------------------------------------
def _as_points(x):
    x = np.asarray(x, dtype=np.float64)
    return x.reshape(-1, 3)


def dipole_field(x, position, moment, core_radius: float = 0.0):
    """H [A/m] of a point dipole ``moment`` [A m^2] at ``position``, at points x (N,3)."""
    r = _as_points(x) - np.asarray(position, float)
    m = np.asarray(moment, float)
    d = np.maximum(np.linalg.norm(r, axis=1), max(core_radius, 1e-30))
    inv3 = 1.0 / d**3
    inv5 = inv3 / d**2
    mr = r @ m
    return (3.0 * mr[:, None] * r * inv5[:, None] - m[None, :] * inv3[:, None]) / FOUR_PI


def dipole_field_gradient(x, position, moment, core_radius: float = 0.0):
    """dH_i/dx_j (N,3,3) of :func:`dipole_field` (with the same core clamp)."""
    r = _as_points(x) - np.asarray(position, float)
    m = np.asarray(moment, float)
    rn = np.linalg.norm(r, axis=1)
    outside = rn >= core_radius
    d = np.maximum(rn, max(core_radius, 1e-30))
    inv5 = 1.0 / d**5
    inv7 = np.where(outside, inv5 / d**2, 0.0)  # inside the core 1/r^5 is a constant
    inv5o = np.where(outside, inv5, 0.0)  # d/dx of -m/r^3 vanishes inside too
    mr = r @ m
    eye = np.eye(3)[None]
    g = (
        3.0 * (r[:, :, None] * m[None, None, :] + mr[:, None, None] * eye) * inv5[:, None, None]
        - 15.0 * mr[:, None, None] * r[:, :, None] * r[:, None, :] * inv7[:, None, None]
        + 3.0 * m[None, :, None] * r[:, None, :] * inv5o[:, None, None]
    )
    return g / FOUR_PI


def charge_field(x, position, q_m, core_radius: float = 0.0):
    """H [A/m] of a magnetic point charge q_m [A m]: ``q_m r / (4 pi max(r, c)^3)``."""
    r = _as_points(x) - np.asarray(position, float)
    d = np.maximum(np.linalg.norm(r, axis=1), max(core_radius, 1e-30))
    return q_m * r / (FOUR_PI * d[:, None] ** 3)


def charge_field_gradient(x, position, q_m, core_radius: float = 0.0):
    """dH_i/dx_j (N,3,3) of :func:`charge_field`."""
    r = _as_points(x) - np.asarray(position, float)
    rn = np.linalg.norm(r, axis=1)
    outside = rn >= core_radius
    d = np.maximum(rn, max(core_radius, 1e-30))
    inv3 = 1.0 / d**3
    inv5 = np.where(outside, inv3 / d**2, 0.0)
    g = np.eye(3)[None] * inv3[:, None, None] - 3.0 * r[:, :, None] * r[:, None, :] * inv5[:, None, None]
    return q_m * g / FOUR_PI


def _poles(position, direction, length):
    p = np.asarray(position, float)
    u = np.asarray(direction, float)
    u = u / np.linalg.norm(u)
    return p + 0.5 * length * u, p - 0.5 * length * u


def bar_field(x, position, direction, q_m, length, core_radius: float | None = None):
    """H of the paper's two-charge bar magnet (eq. 4): +q_m at the north pole, -q_m at the south.

    ``core_radius`` defaults to ``max(0.25 length, MIN_CORE)``.
    """
    c = max(0.25 * length, MIN_CORE) if core_radius is None else core_radius
    pn, ps = _poles(position, direction, length)
    return charge_field(x, pn, q_m, c) + charge_field(x, ps, -q_m, c)


def bar_field_gradient(x, position, direction, q_m, length, core_radius: float | None = None):
    c = max(0.25 * length, MIN_CORE) if core_radius is None else core_radius
    pn, ps = _poles(position, direction, length)
    return charge_field_gradient(x, pn, q_m, c) + charge_field_gradient(x, ps, -q_m, c)


def elliptic_ke(m):
    """Complete elliptic integrals K(k), E(k) of parameter ``m = k^2`` (0 <= m < 1) by the AGM."""
    m = np.asarray(m, float)
    a = np.ones_like(m)
    b = np.sqrt(1.0 - m)
    s = 0.5 * m  # sum_n 2^(n-1) c_n^2, c_0 = k
    w = 1.0
    for _ in range(AGM_STEPS):
        c = 0.5 * (a - b)
        a, b = 0.5 * (a + b), np.sqrt(a * b)
        s = s + w * c * c
        w *= 2.0
    k = 0.5 * np.pi / a
    return k, k * (1.0 - s)


def _coil_axes(direction):
    u = np.asarray(direction, float)
    return u / np.linalg.norm(u)


def coil_field(x, position, direction, current, radius, turns=1, core_radius: float | None = None):
    """H [A/m] of a circular loop (radius R, ``turns`` turns of ``current`` A), off axis too.

    Closed form in K(k), E(k) (AGM); ``current > 0`` circulates right-handed about
    ``direction``, so the moment is ``+turns current pi R^2 direction``.
    """
    a = float(radius)
    c = max(0.1 * a, MIN_CORE) if core_radius is None else core_radius
    u = _coil_axes(direction)
    r = _as_points(x) - np.asarray(position, float)
    z = r @ u
    rho_vec = r - z[:, None] * u[None, :]
    rho = np.linalg.norm(rho_vec, axis=1)
    alpha2 = np.maximum((a - rho) ** 2 + z**2, c * c)  # squared distance to the wire, clamped
    beta2 = alpha2 + 4.0 * a * rho
    beta = np.sqrt(beta2)
    kk, ee = elliptic_ke(4.0 * a * rho / beta2)
    ni = turns * current
    s2 = a * a + rho**2 + z**2
    hz = ni / (2.0 * np.pi * beta) * (ee * (a * a - rho**2 - z**2) / alpha2 + kk)
    small = rho < 1e-3 * np.sqrt(a * a + z * z)
    rho_safe = np.where(small, 1.0, rho)
    hrho = ni * z / (2.0 * np.pi * beta * rho_safe) * (ee * s2 / alpha2 - kk)
    # near the axis the bracket cancels to O(rho^2); use the paraxial H_rho = -(rho/2) dHz/dz
    e_rho = rho_vec / rho_safe[:, None]
    # paraxial points: H_rho e_rho = (H_rho / rho) rho_vec, finite as rho -> 0
    par = 3.0 * ni * a * a * z / (4.0 * (a * a + z * z) ** 2.5)
    hrho_vec = np.where(small[:, None], par[:, None] * rho_vec, hrho[:, None] * e_rho)
    return hz[:, None] * u[None, :] + hrho_vec


def coil_field_gradient(x, position, direction, current, radius, turns=1, core_radius=None, rel_step=1e-5):
    """dH_i/dx_j of :func:`coil_field` by central differences (step rel_step * wire distance)."""
    pts = _as_points(x)
    a = float(radius)
    c = max(0.1 * a, MIN_CORE) if core_radius is None else core_radius
    u = _coil_axes(direction)
    r = pts - np.asarray(position, float)
    z = r @ u
    rho = np.linalg.norm(r - z[:, None] * u, axis=1)
    h = rel_step * np.sqrt(np.maximum((a - rho) ** 2 + z**2, c * c))
    g = np.empty((len(pts), 3, 3))
    for j in range(3):
        dx = np.zeros_like(pts)
        dx[:, j] = h
        hp = coil_field(pts + dx, position, direction, current, radius, turns, c)
        hm = coil_field(pts - dx, position, direction, current, radius, turns, c)
        g[:, :, j] = (hp - hm) / (2.0 * h[:, None])
    return g


def _state_field(st, x):
    c = core_radius(st)
    u = np.asarray(st.direction, float)
    if st.type == "dipole":
        return dipole_field(x, st.position, st.strength * u / np.linalg.norm(u), c)
    if st.type == "bar":
        return bar_field(x, st.position, u, st.strength, st.length, c)
    if st.type == "coil":
        return coil_field(x, st.position, u, st.strength, st.radius, st.turns, c)
    raise ValueError(f"unknown magnet type {st.type!r}")


def _state_gradient(st, x):
    c = core_radius(st)
    u = np.asarray(st.direction, float)
    if st.type == "dipole":
        return dipole_field_gradient(x, st.position, st.strength * u / np.linalg.norm(u), c)
    if st.type == "bar":
        return bar_field_gradient(x, st.position, u, st.strength, st.length, c)
    if st.type == "coil":
        return coil_field_gradient(x, st.position, u, st.strength, st.radius, st.turns, c)
    raise ValueError(f"unknown magnet type {st.type!r}")


def external_field(states: Sequence, x):
    """Sum of the fields [A/m] of the MagnetStates that are on, at points x (N,3)."""
    pts = _as_points(x)
    h = np.zeros_like(pts)
    for st in states:
        if st.on:
            h += _state_field(st, pts)
    return h


def external_field_gradient(states: Sequence, x):
    """Sum of dH_i/dx_j (N,3,3) of the MagnetStates that are on."""
    pts = _as_points(x)
    g = np.zeros((len(pts), 3, 3))
    for st in states:
        if st.on:
            g += _state_gradient(st, pts)
    return g


# --------------------------------------------------------------------------------------
# Taichi twin (float32)
# --------------------------------------------------------------------------------------
vec3 = ti.types.vector(3, ti.f32)
mat3 = ti.types.matrix(3, 3, ti.f32)

INV_4PI = 1.0 / FOUR_PI
INV_2PI = 1.0 / (2.0 * math.pi)


@ti.func
def charge_h(r, q, c):
    """Field of charge q at offset r (field point minus charge), core c."""
    d = ti.max(r.norm(), c)
    return (q * INV_4PI / (d * d * d)) * r


@ti.func
def charge_grad(r, q, c):
    rn = r.norm()
    d = ti.max(rn, c)
    inv3 = 1.0 / (d * d * d)
    inv5 = 0.0
    if rn >= c:
        inv5 = inv3 / (d * d)
    return (q * INV_4PI) * (inv3 * ti.Matrix.identity(ti.f32, 3) - 3.0 * inv5 * r.outer_product(r))


@ti.func
def dipole_h(r, m, c):
    d = ti.max(r.norm(), c)
    inv3 = 1.0 / (d * d * d)
    inv5 = inv3 / (d * d)
    return INV_4PI * (3.0 * m.dot(r) * inv5 * r - inv3 * m)


@ti.func
def dipole_grad(r, m, c):
    rn = r.norm()
    d = ti.max(rn, c)
    inv5 = 1.0 / (d * d * d * d * d)
    inv7 = 0.0
    inv5o = 0.0
    if rn >= c:
        inv7 = inv5 / (d * d)
        inv5o = inv5
    mr = m.dot(r)
    g = 3.0 * inv5 * (r.outer_product(m) + mr * ti.Matrix.identity(ti.f32, 3))
    g += -15.0 * mr * inv7 * r.outer_product(r) + 3.0 * inv5o * m.outer_product(r)
    return INV_4PI * g


@ti.func
def coil_h(r, u, ni, a, c):
    """Loop field at offset r from the centre; axis u, N*I = ni, radius a, core c (AGM K, E)."""
    z = r.dot(u)
    rho_vec = r - z * u
    rho = rho_vec.norm()
    alpha2 = ti.max((a - rho) * (a - rho) + z * z, c * c)
    beta2 = alpha2 + 4.0 * a * rho
    beta = ti.sqrt(beta2)
    m = 4.0 * a * rho / beta2
    # AGM for K(k) and E(k); k'^2 = alpha2/beta2 computed without cancellation
    aa = 1.0
    bb = ti.sqrt(alpha2 / beta2)
    s = 0.5 * m
    w = 1.0
    for _ in range(6):  # quadratic convergence: 6 steps reach f32 precision for k' >= ~1e-3
        cc = 0.5 * (aa - bb)
        aa, bb = 0.5 * (aa + bb), ti.sqrt(aa * bb)
        s += w * cc * cc
        w *= 2.0
    kk = 0.5 * math.pi / aa
    ee = kk * (1.0 - s)
    s2 = a * a + rho * rho + z * z
    hz = ni * INV_2PI / beta * (ee * (a * a - rho * rho - z * z) / alpha2 + kk)
    h = hz * u
    if rho < 1e-3 * ti.sqrt(a * a + z * z):
        # paraxial limit: H_rho = -(rho/2) dHz/dz, written as a multiple of rho_vec
        q = a * a + z * z
        h += (3.0 * ni * a * a * z / (4.0 * q * q * ti.sqrt(q))) * rho_vec
    else:
        hrho = ni * z * INV_2PI / (beta * rho) * (ee * s2 / alpha2 - kk)
        h += (hrho / rho) * rho_vec
    return h


@ti.data_oriented
class MagnetSet:
    """Magnet parameters in Taichi fields; ``update`` copies MagnetStates without recompiling.

    Use from any kernel: ``magnets.h_external(x)`` (vec3, A/m) and ``magnets.grad_h_external(x)``
    (3x3, dH_i/dx_j, A/m^2), summed over the magnets that are on.
    """

    def __init__(self, max_magnets: int = 8):
        self.max_magnets = int(max_magnets)
        n = self.max_magnets
        self.kind = ti.field(ti.i32, shape=n)
        self.pos = ti.Vector.field(3, ti.f32, shape=n)
        self.dirn = ti.Vector.field(3, ti.f32, shape=n)
        self.strength = ti.field(ti.f32, shape=n)  # q_m [A m] | |m| [A m^2] | N*I [A]
        self.length = ti.field(ti.f32, shape=n)
        self.radius = ti.field(ti.f32, shape=n)
        self.core = ti.field(ti.f32, shape=n)
        self.count = ti.field(ti.i32, shape=())
        self.states: list = []

    def update(self, states: Sequence) -> None:
        """Copy the MagnetStates that are on into the fields (values only: no recompile)."""
        states = list(states)
        if states == self.states:
            return  # the same magnets as last step (no input, no keyframe): 7 field uploads saved
        on = [s for s in states if s.on]
        if len(on) > self.max_magnets:
            raise ValueError(f"{len(on)} magnets on, MagnetSet holds {self.max_magnets}")
        n = self.max_magnets
        # one float32 table, one kernel launch (seven from_numpy uploads cost ~2 ms a step when
        # a keyframed magnet moves): kind, position, direction, strength, length, radius, core
        tab = np.zeros((n, 11), np.float32)
        tab[:, 6] = 1.0  # direction z for unused slots
        tab[:, 9] = 1.0  # radius
        tab[:, 10] = MIN_CORE
        for k, st in enumerate(on):
            if st.type not in KINDS:
                raise ValueError(f"unknown magnet type {st.type!r}")
            u = np.asarray(st.direction, float)
            u = u / np.linalg.norm(u)
            tab[k] = (KINDS[st.type], *st.position, *u, st.strength * (st.turns if st.type == "coil" else 1),
                      st.length, st.radius, core_radius(st))
        self._upload(tab, len(on))
        self.states = states

    @ti.kernel
    def _upload(self, tab: ti.types.ndarray(dtype=ti.f32, ndim=2), count: ti.i32):
        for k in range(self.max_magnets):
            self.kind[k] = ti.cast(tab[k, 0], ti.i32)
            self.pos[k] = ti.Vector([tab[k, 1], tab[k, 2], tab[k, 3]])
            self.dirn[k] = ti.Vector([tab[k, 4], tab[k, 5], tab[k, 6]])
            self.strength[k] = tab[k, 7]
            self.length[k] = tab[k, 8]
            self.radius[k] = tab[k, 9]
            self.core[k] = tab[k, 10]
        self.count[None] = count

    @ti.func
    def _h_one(self, k, x):
        r = x - self.pos[k]
        u = self.dirn[k]
        s = self.strength[k]
        c = self.core[k]
        h = ti.Vector([0.0, 0.0, 0.0])
        if self.kind[k] == KIND_DIPOLE:
            h = dipole_h(r, s * u, c)
        elif self.kind[k] == KIND_BAR:
            half = 0.5 * self.length[k] * u
            h = charge_h(r - half, s, c) + charge_h(r + half, -s, c)
        else:
            h = coil_h(r, u, s, self.radius[k], c)
        return h

    @ti.func
    def h_external(self, x):
        """H_ext(x) [A/m], sum over active magnets."""
        h = ti.Vector([0.0, 0.0, 0.0])
        for k in range(self.count[None]):
            h += self._h_one(k, x)
        return h

    @ti.func
    def grad_h_external(self, x):
        """dH_i/dx_j at x (3x3 matrix), sum over active magnets."""
        g = ti.Matrix.zero(ti.f32, 3, 3)
        for k in range(self.count[None]):
            r = x - self.pos[k]
            u = self.dirn[k]
            s = self.strength[k]
            c = self.core[k]
            if self.kind[k] == KIND_DIPOLE:
                g += dipole_grad(r, s * u, c)
            elif self.kind[k] == KIND_BAR:
                half = 0.5 * self.length[k] * u
                g += charge_grad(r - half, s, c) + charge_grad(r + half, -s, c)
            else:
                a = self.radius[k]
                z = r.dot(u)
                rho = (r - z * u).norm()
                step = 1e-2 * ti.sqrt(ti.max((a - rho) * (a - rho) + z * z, c * c))
                for j in ti.static(range(3)):
                    e = ti.Vector([0.0, 0.0, 0.0])
                    e[j] = step
                    dh = (coil_h(r + e, u, s, a, c) - coil_h(r - e, u, s, a, c)) / (2.0 * step)
                    for i in ti.static(range(3)):
                        g[i, j] += dh[i]
        return g

    @ti.kernel
    def fill_external(self, x_field: ti.template(), n: ti.i32, h_out_field: ti.template()):
        """h_out_field[p] = H_ext(x_field[p]) for p < n."""
        for p in range(n):
            h_out_field[p] = self.h_external(x_field[p])

    @ti.kernel
    def fill_external_gradient(self, x_field: ti.template(), n: ti.i32, g_out_field: ti.template()):
        """g_out_field[p] = grad H_ext(x_field[p]) (3x3 matrix field) for p < n."""
        for p in range(n):
            g_out_field[p] = self.grad_h_external(x_field[p])

    # numpy conveniences (tests, read-outs)
    def field_at(self, x) -> np.ndarray:
        """H_ext at points x (N,3) computed by the Taichi twin (float32)."""
        pts = np.ascontiguousarray(_as_points(x), dtype=np.float32)
        xf = ti.Vector.field(3, ti.f32, shape=len(pts))
        hf = ti.Vector.field(3, ti.f32, shape=len(pts))
        xf.from_numpy(pts)
        self.fill_external(xf, len(pts), hf)
        return hf.to_numpy()

    def gradient_at(self, x) -> np.ndarray:
        pts = np.ascontiguousarray(_as_points(x), dtype=np.float32)
        xf = ti.Vector.field(3, ti.f32, shape=len(pts))
        gf = ti.Matrix.field(3, 3, ti.f32, shape=len(pts))
        xf.from_numpy(pts)
        self.fill_external_gradient(xf, len(pts), gf)
        return gf.to_numpy()
