"""Divergence-free SPH (Bender & Koschier 2015/2017), in the density-ratio form.

Two Jacobi-style solves share one factor a_i = 1 / (|g_i|^2 + sum_j |V_j grad W_ij|^2), with
g_i = sum_j V_j grad W_ij + grad rho_w (the walls' map, walls.py):
- the divergence solve makes D(rho)/Dt = 0 (stable, few iterations),
- the density solve makes the predicted density rho + dt D(rho)/Dt = rho0 (a far compressed
  particle: at most MAX_DECOMPRESSION lower than now, per step).
Their per-particle stiffness k (pressure / rho0, in m^2/s^2) corrects velocities with
dv_i = -dt (sum_j V_j (k_i + k_j) grad W_ij + k_i grad rho_w), consistent with the factor a_i.
Both are warm-started from the previous step; k is clamped at 0 (no tension from pressure), so
pressure read-out = rho0 * k (the hydrostatic test checks it against rho g z). A solve's k carries
a 1/dt^2 (density) or 1/dt (divergence) of the step it was solved at, so a warm start handed to a
longer step is scaled by (dt_then / dt)^2 or dt_then / dt (never up: a shorter step keeps it).
Without this a sliver step's stiffness reached the next full step as a burst (84 m/s, stop 10).
And a step shorter than the one before removes only its share dt / dt_prev of the density error
(the error built up over a step of dt_prev): removing all of it within a 10 us step takes
velocities of error * h / dt (0.2 m/s for a 5e-4 error), which is the burst itself. Steps of
one size (a fixed step, the free CFL step) remove all of it, as before.

Reductions that decide the iteration count are summed as 64-bit integers (fixed point), which
makes them independent of thread order: same preset + seed -> the same iterations and result.
"""
import taichi as ti

from .kernels import cubic_grad

FIXED = 1e9  # fixed-point scale for order-independent sums of residuals
# Jacobi relaxation: the diagonal a_i neglects the coupling of neighbours through each other, and with
# warm starting the undamped update amplifies a checkerboard mode near walls (measured: it diverged on
# a resting pool at step 3); 0.5 is the IISPH choice and converges there.
RELAX = 0.5
# Most density error (fraction of rho0) the density solve removes in one step. A state far from rest
# (presets/stress/overlapping_blocks: two interleaved blocks, rho = 2 rho0) corrected at once needs
# velocities ~ h / dt: it overshot (9.6 rho0 the next step), hit max_iterations and burst at 3.4 m/s,
# 50x the kinetic energy gravity could supply. Measured caps: 0.05 and 0.1 left clumps compressed
# (mean compression 0.4 / 0.04 after 50 steps), 0.3 and 0.5 still burst (0.5-0.8 m/s); 0.2 decompressed
# in ~10 steps at 0.35 m/s. Ordinary errors (~1e-3) are far below it: normal scenes solve as before.
MAX_DECOMPRESSION = 0.2
WALL_NEIGHBOURS = 60.0  # neighbours per unit of wall density (9 / 0.15, see compute_factor)


@ti.kernel
def compute_factor(p: ti.template(), gw: ti.template(), gb: ti.template(), nb_eff: ti.template()):
    """a_i, and V_j grad W_ij of every neighbour pair, kept in gw for the step: positions do not move
    during the two solves, so each of their ~15 passes reads the gradient instead of recomputing it
    (measured: the solves took ~40 % less time on the live preset)."""
    for i in range(p.nf[None]):
        rho_wall, g_wall = p.walls.density_and_gradient(p.x[i])  # the walls' sums over their image
        gb[i] = g_wall
        # the walls count as the neighbours their image would give: a particle resting on the floor
        # misses 9 of its ~27 (one layer) and reads rho_w = 0.15 there
        nb_eff[i] = p.grid.nb_count[i] + WALL_NEIGHBOURS * rho_wall
        gsum = g_wall
        g2 = 0.0
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            g = p.vol[j] * cubic_grad(p.x[i] - p.x[j], p.h)
            gw[i, k] = g
            gsum += g
            g2 += g.norm_sqr()
        d = gsum.norm_sqr() + g2
        # too few neighbours (spray): no pressure, as in SPlisHSPlasH
        p.factor[i] = 1.0 / d if d > 1e-6 / (p.h * p.h) and nb_eff[i] >= 8 else 0.0


@ti.func
def density_rate(p: ti.template(), gw: ti.template(), gb: ti.template(), i):
    """D(rho/rho0)/Dt = sum_j V_j (v_i - v_j) . grad W_ij + v_i . grad rho_w  (walls at rest)."""
    d = p.v[i].dot(gb[i])
    for k in range(p.grid.nb_count[i]):
        j = p.grid.nb[i, k]
        d += (p.v[i] - p.v[j]).dot(gw[i, k])
    return d


# The solve's passes are ti.funcs, composed into one kernel per Jacobi iteration (update k, apply the
# increments, the next residual): a top-level loop of a ti.func called at a kernel's top level is a
# parallel loop of its own, run in order, so the result is the same, bit for bit, as one kernel per
# pass, at a third of the launches (on the live preset ~25 a step, ~80 us of Python and launch each).
DIVERGENCE, DENSITY = 0, 1


@ti.func
def _divergence_residual(p: ti.template(), gw: ti.template(), gb: ti.template(), nb_eff: ti.template(), dt):
    """s_i = D(rho/rho0)/Dt (signed, so the warm-started k can relax); error = mean compression * dt."""
    total = ti.i64(0)
    for i in range(p.nf[None]):
        d = density_rate(p, gw, gb, i)
        if p.rho[i] < 1.0 - 1e-3 or nb_eff[i] < 20:
            d = -1e30  # free surface / spray: no divergence pressure (k -> 0 in _update_k)
        else:
            total += ti.cast(ti.max(d, 0.0) * dt * FIXED, ti.i64)
        p.s[i] = d
    return total


@ti.func
def _density_residual(p: ti.template(), gw: ti.template(), gb: ti.template(), nb_eff: ti.template(), dt, share):
    total = ti.i64(0)
    for i in range(p.nf[None]):
        pred = p.rho[i] + dt * density_rate(p, gw, gb, i)
        target = ti.max(1.0, p.rho[i] - MAX_DECOMPRESSION)  # rest density unless far compressed
        # a step shorter than the limits allow removes only its share of the error (see DFSPH)
        target = p.rho[i] + (target - p.rho[i]) * share
        p.s[i] = pred - target
        total += ti.cast(ti.max(pred - target, 0.0) * FIXED, ti.i64)
    return total


@ti.func
def _residual(p: ti.template(), gw: ti.template(), gb: ti.template(), nb_eff: ti.template(), dt, share, kind: ti.template()):
    total = ti.i64(0)
    if ti.static(kind == DIVERGENCE):
        total = _divergence_residual(p, gw, gb, nb_eff, dt)
    else:
        total = _density_residual(p, gw, gb, nb_eff, dt, share)
    return total


@ti.func
def _update_k(p: ti.template(), kf: ti.template(), scale):
    """k_i <- max(k_i + s_i a_i * scale, 0); kf holds the increment to apply next in p.s."""
    for i in range(p.nf[None]):
        old = kf[i]
        new = 0.0
        if p.factor[i] > 0.0:
            new = ti.max(old + p.s[i] * p.factor[i] * scale, 0.0)
        kf[i] = new
        p.s[i] = new - old  # increment applied to velocities below


@ti.func
def _apply(p: ti.template(), gw: ti.template(), gb: ti.template(), inc: ti.template(), dv_out: ti.template(), dt):
    for i in range(p.nf[None]):
        dv = -inc[i] * gb[i]  # the walls: the particle's own pressure
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            dv -= (inc[i] + inc[j]) * gw[i, k]
        dv_out[i] = dv  # Jacobi: all increments from the old velocities, then applied at once
    for i in range(p.nf[None]):
        p.v[i] += dt * dv_out[i]


@ti.kernel
def _start(p: ti.template(), gw: ti.template(), gb: ti.template(), nb_eff: ti.template(), kf: ti.template(),
           dv: ti.template(), dt: ti.f32, warm: ti.f32, share: ti.f32, kick: ti.template(), kind: ti.template()) -> ti.i64:
    """[v += dt a (the non-pressure forces: the density solve)], the warm start k * warm applied, the
    first residual (in p.s; returns its fixed-point sum)."""
    if ti.static(kick):
        for i in range(p.nf[None]):
            p.v[i] += dt * p.a[i]
    for i in range(p.nf[None]):  # (not under an `if`: a loop there would not be a parallel one)
        kf[i] *= warm  # warm = 1: bit for bit unchanged
    _apply(p, gw, gb, kf, dv, dt)
    return _residual(p, gw, gb, nb_eff, dt, share, kind)


@ti.kernel
def _iterate(p: ti.template(), gw: ti.template(), gb: ti.template(), nb_eff: ti.template(), kf: ti.template(),
             dv: ti.template(), dt: ti.f32, scale: ti.f32, share: ti.f32, kind: ti.template()) -> ti.i64:
    """One Jacobi iteration: k from the residual, its increments applied, the next residual."""
    _update_k(p, kf, scale)  # leaves the increments in p.s
    _apply(p, gw, gb, p.s, dv, dt)
    return _residual(p, gw, gb, nb_eff, dt, share, kind)


@ti.data_oriented
class DFSPH:
    """The pressure-solver interface (see Simulation.step); holds the scratch of the two solves
    (their k fields, warm starts, live in Particles)."""

    name = "dfsph"

    def __init__(self, p, scene):
        self.p = p
        self.configure(scene)
        self.dv = ti.Vector.field(3, ti.f32, p.cap)
        self.gw = ti.Vector.field(3, ti.f32, (p.cap, p.grid.max_nb))  # V_j grad W_ij per neighbour slot
        self.gb = ti.Vector.field(3, ti.f32, p.cap)  # the walls' grad rho_w per particle
        self.nb_eff = ti.field(ti.f32, p.cap)  # neighbours, the walls' image counted
        self.last = {"density_iterations": 0, "divergence_iterations": 0, "density_error": 0.0}
        self.dt_k = None  # the step each warm start was solved at (None: none yet)
        self.dt_kv = None

    def configure(self, scene):
        self.cfg = scene.solver

    def reset(self):
        self.p.k.fill(0.0)  # the warm starts
        self.p.kv.fill(0.0)
        self.dt_k = self.dt_kv = None

    def warm_dt(self):
        """(dt of k, dt of kv): what a snapshot of k and kv must keep to be resumed exactly."""
        return (self.dt_k, self.dt_kv)

    def set_warm_dt(self, v):
        self.dt_k, self.dt_kv = v

    @staticmethod
    def warm_factor(dt_then, dt, power):
        """Scale of a warm start solved at dt_then for a step dt: (dt_then / dt)^power, at most 1."""
        if dt_then is None or dt <= dt_then:
            return 1.0
        return (dt_then / dt) ** power

    def before_forces(self, dt_prev):
        """The factor a_i for this step's positions, then D rho / Dt = 0 with last step's dt."""
        self.compute_factor()
        self.divergence_solve(dt_prev)

    def dt_limits(self, h, vmax):
        return {}  # incompressible: no sound speed

    def advance_velocities(self, dt, dt_prev=None):
        """v += dt a (non-pressure forces), then the density solve: rho* = rho0 (dt_prev: the
        step before; a shorter dt removes dt / dt_prev of the density error). The kick runs in the
        solve's first launch."""
        self.density_solve(dt, dt_prev)

    def stats(self):
        return dict(self.last)

    def pressure_ratio(self, n):
        """Pressure / rho0 of the first n fluid particles: both solves act as pressure on the
        velocities (Bender & Koschier 2017), so k + k_v."""
        return self.p.k.to_numpy()[:n] + self.p.kv.to_numpy()[:n]

    def compute_factor(self):
        compute_factor(self.p, self.gw, self.gb, self.nb_eff)

    def _solve(self, kf, kind, dt, tol, scale, dt_then, power, share=1.0, kick=False):
        p, n = self.p, self.p.n_fluid
        # warm start: apply last step's pressure first (Bender & Koschier 2017, section 4.3),
        # scaled to this step's length (see the module doc)
        f = self.warm_factor(dt_then, dt, power)
        args = (p, self.gw, self.gb, self.nb_eff, kf, self.dv, dt)
        total = _start(*args, f, share, kick, kind)
        it = 0
        while True:
            err = total / FIXED / n
            if (it >= self.cfg.min_iterations and err <= tol) or it >= self.cfg.max_iterations:
                break
            total = _iterate(*args, scale, share, kind)
            it += 1
        return it, err

    def divergence_solve(self, dt):
        it, err = self._solve(self.p.kv, DIVERGENCE, dt, self.cfg.max_divergence_error, RELAX / dt, self.dt_kv, 1)
        self.dt_kv = dt
        self.last["divergence_iterations"] = it
        self.last["divergence_error"] = err

    def density_solve(self, dt, dt_prev=None):
        share = 1.0 if not dt_prev or dt >= dt_prev else dt / dt_prev
        it, err = self._solve(self.p.k, DENSITY, dt, self.cfg.max_density_error, RELAX / (dt * dt), self.dt_k, 2,
                              share, kick=True)
        self.dt_k = dt
        self.last["density_iterations"] = it
        self.last["density_error"] = err
