"""Particle magnetization by the all-pairs dipole sum (paper eq. 6, with the fixes of docs/physics.md §5).

The model
---------
Each particle j is a small uniformly magnetized body of volume V with magnetization
``M_j = chi H_j`` and moment ``m_j = V M_j``. ``H_j`` -- the field this module returns -- is
the *macroscopic* field inside the fluid at particle j (so ``M = chi H``, ``H = M / chi``): the
field that enters the Kelvin force ``mu0 (M.grad) H`` and the spike criterion (eq. 16).
It satisfies

    H_j = H_ext(x_j) + sum_{i != j} T(x_j - x_i) m_i  -  M_j / 3                     (*)

* ``T(r) = (3 r^ r^T - I) / (4 pi r^3)`` is the dipole tensor (the standard discrete form of
  eq. 6; the paper's extra ``grad(chi H)`` term of eq. 7-8 is not part of it,
  docs/physics.md §5.3).
* ``-M_j/3`` is the self (cavity / demagnetization) term: the field a uniformly magnetized
  sphere produces inside itself. Without it a sphere of particles in a uniform field H0 ends
  up with ``M = chi H0`` instead of the exact ``3 chi H0 / (3 + chi)``. Equivalently the
  particle is a Clausius-Mossotti dipole ``m = alpha H_loc`` with ``alpha = 3 V chi / (3 + chi)``
  and local (Lorentz) field ``H_loc = H + M/3``; both forms give the same H.
* Short-range regularisation: ``1/r -> 1/max(r, s)`` inside T with the smoothing length
  ``s`` (default: the particle spacing). T stays continuous at r = s, is bounded by
  ``2/(4 pi s^3)``, is ``-I/(4 pi s^3)`` for coincident particles (no NaN), and is exact for
  lattice neighbours at r >= s. Bounding the pair coupling also removes the point-dipole
  "polarization catastrophe" of two particles closer than ~0.8 spacings at large chi.

(*) is the linear system ``A H = H_ext`` with ``A = (1 + chi/3) I - chi V T`` (3N x 3N,
symmetric). Methods:

* ``krylov`` (default): restarted GMRES(30) in float64 numpy around the float32 Taichi
  all-pairs product ``T m``. Converges for any chi (tested to 10).
* ``fixed_point``: the paper's iteration in Clausius-Mossotti form,
  ``H <- (H_ext + T m(H)) / (1 + chi/3)``; its spectral radius passes 1 near chi ~ 2.5 on a
  sphere of particles, so it diverges there (reported, never silent).
* ``neighbours``: the paper's neighbours-only sum (pairs with r < cutoff, default 2 spacings),
  solved exactly by GMRES: the converged answer differs from the all-pairs one by the
  truncation error ("error 2" of Fig. 4). ``neighbours_fixed_point`` is the literal paper
  algorithm (truncated sum + fixed point).
* ``external``: ``H = H_ext`` (no particle interaction, no demagnetization).

The hot loop
------------
``MagnetizationSolver.apply`` / ``dipole_sum`` launch one kernel that folds the moments
``m~ = coef H`` from the numpy iterate and computes ``P_j = sum_i T~(x_j - x_i) m~_i`` for all targets
(writing ``diag H + sign P`` straight into a float64 numpy array: no field copies per product):
outer parallel loop over targets (one per thread on CUDA, blocks of targets per core on CPU),
inner loop over sources in tiles of ``TILE`` with float32 partial sums held in registers (no
atomics; the per-tile partial sums bound the float32 rounding); positions and moments are
struct-of-arrays: six 1D float32 fields, so the inner loop makes contiguous loads that LLVM
vectorises on the CPU (8 lanes; measured 2x slower with a 2D ``(3, n)`` field). Positions
are in units of the spacing and the ``V chi / (4 pi s^3)`` factor is folded into the
moments, so the loop is unit free. The i = j term is not branched away: with r clamped to s
it is exactly ``-m_j / s^3`` and is added back after the loop.

Flops per pair (FMA = 2, division and square root = 1 each): 3 (difference) + 5 (r^2) + 1 (clamp)
+ 1 (q = 3/d^2) + 2 (w = q sqrt(q)) + 5 (m.r) + 1 (s = q m.r) + 12 (per component: s dx - m,
times w, accumulate) = 30 (``FLOPS_PER_PAIR``). On the CPU the loop runs 8 lanes wide (ymm,
LLVM's choice) and is bound by the divider (one vdivps and one vsqrtps per 8 pairs, ~11 cycles on
this Xeon) with the FMA ports close behind (~19 vector operations per 8 pairs, 2 ports). Measured
(CPU time of the product at N = 6534, 2 cores): rsqrt + 1/d^2 + 1/d^3 23.5 ms, 1/d^2 then sqrt
21.3 ms, the q form 20.6 ms. A bit-trick rsqrt with two Newton steps (no divider) measured 20 %
slower (it moves the work onto the FMA ports), and a symmetric kernel (each pair once, its
transpose scattered into per-tile accumulators; tiles paired by a round-robin schedule so that
concurrent tasks never share a tile) 10-15 % less CPU time for 25 launches per product: not used.
"""
import math
import time
import warnings

import numpy as np
import taichi as ti

from . import backend

FOUR_PI = 4.0 * math.pi
FLOPS_PER_PAIR = 30
INV_SQRT27 = 1.0 / math.sqrt(27.0)  # 3^-1.5: the factor the hot loop leaves out of w = (3/d^2)^1.5
TILE = 1024  # sources per partial sum (float32 accumulation error ~ (TILE + N/TILE) eps)
METHODS = ("krylov", "fixed_point", "neighbours", "neighbours_fixed_point", "external")


# --------------------------------------------------------------------------------------
# numpy reference (float64)
# --------------------------------------------------------------------------------------
def dipole_tensor(r, smoothing):
    """Regularised dipole tensor T(r) (…,3,3): ``(3 r r^T / d^5 - I / d^3) / (4 pi)``, d = max(|r|, s)."""
    r = np.asarray(r, float)
    d = np.maximum(np.linalg.norm(r, axis=-1), smoothing)
    inv3 = 1.0 / d**3
    inv5 = inv3 / d**2
    t = 3.0 * r[..., :, None] * r[..., None, :] * inv5[..., None, None] - np.eye(3) * inv3[..., None, None]
    return t / FOUR_PI


def dipole_sum_numpy(positions, moments, smoothing, cutoff=None, targets=None, chunk=256, dtype=np.float64):
    """``sum_{i != j} T(x_j - x_i) m_i`` (N,3) for targets j (all by default), vectorised in chunks.

    The reference the Taichi product is tested and benchmarked against (float64 by default;
    memory bounded by ``chunk * N`` pairs at a time).
    """
    x = np.asarray(positions, dtype)
    m = np.asarray(moments, dtype)
    idx = np.arange(len(x)) if targets is None else np.asarray(targets)
    out = np.empty((len(idx), 3), dtype)
    s2 = dtype(smoothing * smoothing)
    for a in range(0, len(idx), chunk):
        tj = idx[a : a + chunk]
        r = x[tj, None, :] - x[None, :, :]  # (c, N, 3)
        r2 = np.einsum("cnk,cnk->cn", r, r)
        d2 = np.maximum(r2, s2)
        inv3 = d2**-1.5
        inv3[np.arange(len(tj)), tj] = 0.0  # i != j
        if cutoff is not None:
            inv3[r2 >= cutoff * cutoff] = 0.0
        mr = np.einsum("cnk,nk->cn", r, m)
        w = 3.0 * mr * inv3 / d2
        out[a : a + chunk] = (np.einsum("cn,cnk->ck", w, r) - inv3 @ m) * dtype(1.0 / FOUR_PI)
    return out


def dense_interaction_matrix(positions, volume, chi, spacing=None, smoothing=None, cutoff=None):
    """The 3N x 3N matrix A of (*), ``A H.ravel() = H_ext.ravel()`` (H ordered particle-major)."""
    x = np.asarray(positions, float)
    n = len(x)
    s = float(spacing) if spacing is not None else float(volume) ** (1.0 / 3.0)
    sm = s if smoothing is None else float(smoothing)
    r = x[:, None, :] - x[None, :, :]
    t = dipole_tensor(r, sm)
    t[np.arange(n), np.arange(n)] = 0.0
    if cutoff is not None:
        t[np.linalg.norm(r, axis=-1) >= cutoff] = 0.0
    a = -chi * volume * t.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
    a[np.diag_indices(3 * n)] += 1.0 + chi / 3.0
    return a


def solve_dense(positions, volume, chi, h_ext, spacing=None, smoothing=None, cutoff=None):
    """Direct solve of (*) with ``np.linalg.solve`` (small N only: O(N^3), 72 N^2 bytes)."""
    x = np.asarray(positions, float)
    b = np.broadcast_to(np.asarray(h_ext, float), x.shape).ravel()
    a = dense_interaction_matrix(x, volume, chi, spacing, smoothing, cutoff)
    return np.linalg.solve(a, b).reshape(-1, 3)


# --------------------------------------------------------------------------------------
# GMRES(m), float64, matrix-free
# --------------------------------------------------------------------------------------
TRUE_RESIDUAL_TOL = 1e-5  # below this tol, convergence is confirmed by a true residual (one more product)


# GMRES's vector work without BLAS: numpy's OpenBLAS runs dot / nrm2 / gemv of this size (3N ~ 2e4)
# on its own threads, which then spin-wait on the cores the Taichi kernels need. Measured in the
# default preset's time step on 2 cores: the stage's non-product time fell from 46 to 1 ms per step
# and the SPH's from 41 to 25 ms with OPENBLAS_NUM_THREADS=1; einsum's own loops do the same
# without touching the process's BLAS settings.
def _dot(a, b) -> float:
    return float(np.einsum("i,i->", a, b))


def _norm(a) -> float:
    return math.sqrt(_dot(a, a))


def _combine(vs, y):
    """``vs.T @ y`` (sum_k y_k vs[k]) without BLAS."""
    return np.einsum("ki,k->i", vs, y)


def _upper_solve(r, g):
    """``y`` with ``r y = g`` for the upper triangle of the k x k matrix r (k <= restart)."""
    k = len(g)
    y = np.zeros(k)
    for i in range(k - 1, -1, -1):
        y[i] = (g[i] - float(np.dot(r[i, i + 1 : k], y[i + 1 : k]))) / r[i, i]
    return y


def gmres(matvec, b, x0, tol=1e-6, max_iter=100, restart=30, callback=None, true_residual=None):
    """Restarted GMRES for ``matvec(x) = b`` (flat float64 vectors).

    Returns ``(x, info)``; info: iterations (Krylov steps), matvecs, residual (relative,
    ``|b - A x| / |b|``), residual_kind ("true": recomputed with a product; "estimate": GMRES's
    own least-squares residual), converged, reason. ``callback(iteration, x_k, residual_estimate)``
    is called after every Krylov step.

    ``true_residual``: whether a cycle that GMRES's estimate calls converged is confirmed with
    one more product ``b - A x``. None (default): only for ``tol < TRUE_RESIDUAL_TOL``. The
    estimate is exact for the operator as applied; the two differ by the float32 product's
    rounding (~1e-6 relative), which matters only near that floor (the stall check below). Above
    it the extra product (1 of the 5-6 a warm-started stage solve needs) buys nothing. A restart
    and the iteration cap always recompute the true residual.
    """
    bnorm = _norm(b)
    x = np.array(x0, dtype=float, copy=True)
    info = dict(iterations=0, matvecs=0, residual=0.0, residual_kind="true", converged=True, reason="")
    if bnorm == 0.0:
        x[:] = 0.0
        return x, info
    confirm = (tol < TRUE_RESIDUAL_TOL) if true_residual is None else bool(true_residual)
    r = b - matvec(x)
    info["matvecs"] += 1
    beta = _norm(r)
    res = beta / bnorm
    it = 0
    best_x, best_res = x.copy(), res
    while True:
        if not np.isfinite(res):
            info.update(converged=False, reason="non-finite residual")
            x, res = best_x, best_res
            break
        if res <= tol:
            break
        if it >= max_iter:
            info.update(converged=False, reason=f"max_iter={max_iter} reached")
            break
        m = min(restart, max_iter - it)
        vs = np.empty((m + 1, len(b)))  # rows past the last used one are never read
        hh = np.zeros((m + 1, m))
        cs = np.zeros(m)
        sn = np.zeros(m)
        g = np.zeros(m + 1)
        vs[0] = r / beta
        g[0] = beta
        k_used = 0
        est = res
        for k in range(m):
            w = matvec(vs[k])
            info["matvecs"] += 1
            it += 1
            for i in range(k + 1):  # modified Gram-Schmidt
                hh[i, k] = _dot(w, vs[i])
                w -= hh[i, k] * vs[i]
            hk = _norm(w)
            hh[k + 1, k] = hk
            if hk > 0.0:
                vs[k + 1] = w / hk
            for i in range(k):  # previous Givens rotations
                t = cs[i] * hh[i, k] + sn[i] * hh[i + 1, k]
                hh[i + 1, k] = -sn[i] * hh[i, k] + cs[i] * hh[i + 1, k]
                hh[i, k] = t
            den = math.hypot(hh[k, k], hh[k + 1, k])
            if den == 0.0 or not np.isfinite(den):
                k_used = k
                break
            cs[k], sn[k] = hh[k, k] / den, hh[k + 1, k] / den
            hh[k, k] = den
            hh[k + 1, k] = 0.0
            g[k + 1] = -sn[k] * g[k]
            g[k] = cs[k] * g[k]
            k_used = k + 1
            est = abs(g[k + 1]) / bnorm
            if callback is not None:
                y = _upper_solve(hh[: k + 1, : k + 1], g[: k + 1])
                callback(it, x + _combine(vs[: k + 1], y), est)
            if est <= tol or hk == 0.0:
                break
        if k_used == 0:
            info.update(converged=False, reason="GMRES breakdown (singular or non-finite operator)")
            break
        y = _upper_solve(hh[:k_used, :k_used], g[:k_used])
        x = x + _combine(vs[:k_used], y)
        if est <= tol and not confirm and np.all(np.isfinite(x)):
            res = est
            info["residual_kind"] = "estimate"
            break
        r = b - matvec(x)
        info["matvecs"] += 1
        beta = _norm(r)
        prev, res = res, beta / bnorm
        if np.isfinite(res) and res < best_res:
            best_x, best_res = x.copy(), res
        if np.isfinite(res) and res > tol and res > 0.5 * prev and est <= tol:
            # GMRES thinks it converged but the true residual does not follow: the float32
            # product's rounding floor is above tol
            info.update(converged=False, reason=f"stalled at residual {res:.2e} (float32 product floor)")
            x, res = best_x, best_res
            break
    info["iterations"] = it
    info["residual"] = float(res)
    return x, info


# --------------------------------------------------------------------------------------
# Taichi solver
# --------------------------------------------------------------------------------------
def _is_field(a) -> bool:
    return isinstance(a, ti.Field)


@ti.data_oriented
class MagnetizationSolver:
    """All-pairs magnetization of up to ``n_max`` particles.

    Fields: ``H`` (vec3, n_max): macroscopic field at each particle [A/m] (see module doc);
    ``M`` (vec3, n_max) = chi H [A/m]. Both are valid for the first n after :meth:`solve`.

    The operator (*) as a public API, for the engine, the report and the tests:

    * :meth:`configure` (positions and constants), then :meth:`apply` (``A H``) and
      :meth:`dipole_sum` (``chi V sum T H``), numpy in and out: one fused Taichi launch each;
    * :meth:`solve` (Taichi fields or numpy arrays in; H and M fields out; ``x0`` for an
      explicit initial guess), :meth:`solve_with_magnets`;
    * the warm start: :meth:`reset` (forget it), :meth:`warm_state` / :meth:`set_warm_start`.

    ``matvecs`` counts the all-pairs products since construction (benchmarks); with
    ``profile = True`` ``product_seconds`` sums their wall time (synchronised).
    """

    def __init__(self, n_max: int):
        self.n_max = int(n_max)
        n = self.n_max
        self.H = ti.Vector.field(3, ti.f32, shape=n)
        self.M = ti.Vector.field(3, ti.f32, shape=n)
        # struct-of-arrays staging for the hot loop: positions / spacing and folded moments as
        # separate 1D float32 fields (a (3, n) field doubles the loop's cost: its index math
        # defeats LLVM's vectoriser)
        self.px, self.py, self.pz = (ti.field(ti.f32, shape=n) for _ in range(3))
        self.mx, self.my, self.mz = (ti.field(ti.f32, shape=n) for _ in range(3))
        self._h_ext = None  # H_ext for solve_with_magnets, made on first use
        self._warm = None  # (H, H_ext) of the last solve: the warm start
        self.n = 0  # particles of the last configure
        self.chi = 0.0
        self.matvecs = 0
        self.profile = False
        self.product_seconds = 0.0
        self.last_info: dict = {}

    # ---- warm start --------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (the next solve starts cold, as the first one), in place."""
        self.H.fill(0.0)
        self.M.fill(0.0)
        self._warm = None
        self.last_info = {}

    def warm_state(self):
        """The warm start the next solve would use: ``dict(h=(n,3), h_ext=(n,3))`` (copies), or None."""
        if self._warm is None:
            return None
        return dict(h=self._warm[0].copy(), h_ext=None if self._warm[1] is None else self._warm[1].copy())

    def set_warm_start(self, h, h_ext=None) -> None:
        """Make ``h`` (n,3) the last solution; ``h_ext`` the applied field it was solved with
        (the next solve then adds the field's change, as after a solve), or None (``h`` alone)."""
        h = np.array(h, dtype=float).reshape(-1, 3)
        b = None if h_ext is None else np.array(np.broadcast_to(np.asarray(h_ext, float), h.shape))
        self._warm = (h, b)

    # ---- kernels -----------------------------------------------------------------------
    @ti.kernel
    def _load_positions(self, x_field: ti.template(), n: ti.i32, inv_s: ti.f32):
        for i in range(n):
            self.px[i] = x_field[i][0] * inv_s
            self.py[i] = x_field[i][1] * inv_s
            self.pz[i] = x_field[i][2] * inv_s

    @ti.kernel
    def _load_positions_array(self, x: ti.types.ndarray(dtype=ti.f64, ndim=2), n: ti.i32, inv_s: ti.f64):
        for i in range(n):
            self.px[i] = ti.cast(x[i, 0] * inv_s, ti.f32)
            self.py[i] = ti.cast(x[i, 1] * inv_s, ti.f32)
            self.pz[i] = ti.cast(x[i, 2] * inv_s, ti.f32)

    @ti.kernel
    def _field_to_array(self, f: ti.template(), n: ti.i32, out: ti.types.ndarray(dtype=ti.f64, ndim=2)):
        for i in range(n):
            for k in ti.static(range(3)):
                out[i, k] = ti.cast(f[i][k], ti.f64)

    @ti.kernel
    def _matvec(
        self,
        n: ti.i32,
        h: ti.types.ndarray(dtype=ti.f64, ndim=2),
        out: ti.types.ndarray(dtype=ti.f64, ndim=2),
        coef: ti.f64,
        diag: ti.f64,
        sign: ti.f64,
        rc2: ti.f32,
        cut2: ti.f32,
        use_cut: ti.template(),
    ):
        """out = diag h + sign P, P[j] = sum_{i != j} T~(x_j - x_i) m~_i, m~ = coef h (one launch:
        the moments, then the product); T~ = 3 r r^T/d^5 - I/d^3, d = max(r, rc)."""
        for i in range(n):
            self.mx[i] = ti.cast(coef * h[i, 0], ti.f32)
            self.my[i] = ti.cast(coef * h[i, 1], ti.f32)
            self.mz[i] = ti.cast(coef * h[i, 2], ti.f32)
        irc3 = 1.0 / (rc2 * ti.sqrt(rc2))
        ntiles = (n + TILE - 1) // TILE
        ti.loop_config(block_dim=128)
        for j in range(n):
            xj = self.px[j]
            yj = self.py[j]
            zj = self.pz[j]
            ax = 0.0
            ay = 0.0
            az = 0.0
            for t in range(ntiles):
                bx = 0.0
                by = 0.0
                bz = 0.0
                for i in range(t * TILE, ti.min((t + 1) * TILE, n)):
                    dx = xj - self.px[i]
                    dy = yj - self.py[i]
                    dz = zj - self.pz[i]
                    mx = self.mx[i]
                    my = self.my[i]
                    mz = self.mz[i]
                    r2 = dx * dx + dy * dy + dz * dz
                    # select, not ti.max: max carries NaN handling (2 extra instructions; 7 % slower)
                    d2 = ti.select(r2 > rc2, r2, rc2)
                    # q = 3/d^2 and w = q^1.5 = 3^1.5/d^3: one division and one square root (the
                    # divider is the bound) and two multiplications fewer than rsqrt, 1/d^2, 1/d^3 and
                    # 3 m.r/d^2 (12 % less CPU time); 3^1.5 is taken out after the loop
                    q = 3.0 / d2
                    w = q * ti.sqrt(q)
                    if ti.static(use_cut):
                        w = ti.select(r2 < cut2, w, 0.0)
                    s = (mx * dx + my * dy + mz * dz) * q
                    bx += (s * dx - mx) * w
                    by += (s * dy - my) * w
                    bz += (s * dz - mz) * w
                ax += bx
                ay += by
                az += bz
            # the i = j term above is T~(0) m_j = -m_j / rc^3: remove it
            out[j, 0] = diag * h[j, 0] + sign * ti.cast(ax * INV_SQRT27 + self.mx[j] * irc3, ti.f64)
            out[j, 1] = diag * h[j, 1] + sign * ti.cast(ay * INV_SQRT27 + self.my[j] * irc3, ti.f64)
            out[j, 2] = diag * h[j, 2] + sign * ti.cast(az * INV_SQRT27 + self.mz[j] * irc3, ti.f64)

    @ti.kernel
    def _store(self, n: ti.i32, h: ti.types.ndarray(dtype=ti.f64, ndim=2), chi: ti.f32):
        for i in range(n):
            v = ti.Vector([ti.cast(h[i, 0], ti.f32), ti.cast(h[i, 1], ti.f32), ti.cast(h[i, 2], ti.f32)])
            self.H[i] = v
            self.M[i] = chi * v

    # ---- operator ----------------------------------------------------------------------
    def configure(self, x, n, volume, chi, spacing, smoothing=None, cutoff=None) -> int:
        """Positions and constants of the operator (*) for :meth:`apply` / :meth:`dipole_sum`.

        x: ti.Vector.field(3) or array (N,3) [m] (its first n rows); volume [m^3]; spacing [m]
        (the unit of the hot loop; also the default smoothing length ``s``); cutoff [m] of the
        neighbours-only product (default 2 spacings). Returns n.
        """
        n = int(n)
        if n > self.n_max:
            raise ValueError(f"n = {n} > n_max = {self.n_max}")
        s = float(spacing)
        self.n = n
        self.chi = float(chi)
        self._coef = float(volume) * float(chi) / (FOUR_PI * s**3)  # m~ = coef * H
        sm = s if smoothing is None else float(smoothing)
        self._rc2 = (sm / s) ** 2
        cut = 2.0 * s if cutoff is None else float(cutoff)
        self._cut2 = (cut / s) ** 2
        if n > 0:
            if _is_field(x):
                self._load_positions(x, n, 1.0 / s)
            else:
                xa = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3)[:n])
                self._load_positions_array(xa, n, 1.0 / s)
        return n

    def _run(self, h, diag, sign, use_cut):
        n = self.n
        hh = np.ascontiguousarray(np.asarray(h, dtype=np.float64).reshape(n, 3))
        out = np.empty((n, 3), np.float64)
        if self.profile:
            ti.sync()
            t = time.perf_counter()
        self._matvec(n, hh, out, self._coef, float(diag), float(sign), self._rc2, self._cut2, bool(use_cut))
        if self.profile:
            ti.sync()
            self.product_seconds += time.perf_counter() - t
        self.matvecs += 1
        return out

    def dipole_sum(self, h, use_cut=False):
        """``sum_{i != j} chi V T(x_j - x_i) H_i`` (n,3) [A/m] for the positions of the last configure."""
        # T~(r/s) m~ = 4 pi s^3 T(r) (V chi / (4 pi s^3)) H = chi V T(r) H: already in A/m
        return self._run(h, 0.0, 1.0, use_cut)

    def apply(self, h, use_cut=False):
        """``A H`` (flat, 3n) of (*): ``(1 + chi/3) H - chi V sum T H``, the diagonal in float64."""
        return self._run(h, 1.0 + self.chi / 3.0, -1.0, use_cut).ravel()

    # ---- solve -------------------------------------------------------------------------
    def solve(
        self,
        x_field,
        n,
        h_ext_field,
        volume,
        chi,
        spacing,
        method="krylov",
        tol=1e-6,
        max_iter=100,
        warm_start=True,
        smoothing=None,
        cutoff=None,
        restart=30,
        callback=None,
        x0=None,
        true_residual=None,
    ) -> dict:
        """Solve (*) for the first n particles; the result goes to ``self.H`` and ``self.M``.

        x_field, h_ext_field: ti.Vector.field(3, f32) or numpy arrays ((N,3); H_ext also (3,))
        [m], [A/m]. Initial guess: ``x0`` (n,3) if given; else, with ``warm_start``, the last
        solution plus the change of H_ext since then (the particles' own field kept); else the
        uniform-sphere guess ``H_ext / (1 + chi/3)``. ``true_residual``: see :func:`gmres`.
        Returns a dict with iterations, matvecs (all-pairs products), residual (relative,
        |H_ext - A H| / |H_ext|; residual_kind says whether recomputed or GMRES's estimate),
        converged, seconds, method, reason (why not converged; "" otherwise). Never leaves NaN in
        H: on a non-finite residual it keeps the best finite iterate and says so.
        """
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        n = int(n)
        if n > self.n_max:
            raise ValueError(f"n = {n} > n_max = {self.n_max}")
        t0 = time.perf_counter()
        if _is_field(h_ext_field):
            b = np.empty((n, 3), np.float64)
            if n:
                self._field_to_array(h_ext_field, n, b)
        else:
            b = np.array(np.broadcast_to(np.asarray(h_ext_field, float), (n, 3)) if np.ndim(h_ext_field) == 1
                         else np.asarray(h_ext_field, float).reshape(-1, 3)[:n])
        info = dict(method=method, n=n, iterations=0, matvecs=0, residual=0.0, converged=True, reason="")
        if not np.all(np.isfinite(b)):
            info.update(converged=False, reason="non-finite H_ext")
            b = np.nan_to_num(b, nan=0.0, posinf=0.0, neginf=0.0)
        if method == "external" or n == 0:
            h = b
        else:
            self.configure(x_field, n, volume, chi, spacing, smoothing, cutoff)
            use_cut = method.startswith("neighbours")
            if x0 is not None:
                guess = np.asarray(x0, float).reshape(n, 3)
            else:
                guess = b / (1.0 + chi / 3.0)  # the uniform-sphere guess
                w = self._warm
                if warm_start and w is not None and len(w[0]) == n and np.all(np.isfinite(w[0])):
                    # plus the change of the applied field since then (the particles' own part kept):
                    # never more iterations than the plain warm start (docs/magnetization)
                    guess = w[0] if w[1] is None else w[0] + (b - w[1])
            if method in ("krylov", "neighbours"):
                hflat, ginfo = gmres(
                    lambda v: self.apply(v, use_cut), b.ravel(), guess.ravel(), tol, max_iter, restart, callback,
                    true_residual,
                )
                h = hflat.reshape(n, 3)
            else:
                h, ginfo = self._fixed_point(b, guess, chi, tol, max_iter, use_cut, callback)
            reason = info["reason"]
            info.update(ginfo)
            if reason:
                info.update(converged=False, reason=(reason + "; " + ginfo["reason"]).strip("; "))
        if not np.all(np.isfinite(h)):  # belt and braces: never hand NaN to the SPH
            h = b / (1.0 + chi / 3.0)
            info.update(converged=False, reason=(info["reason"] + "; non-finite H replaced").strip("; "))
        if n:
            self._store(n, np.ascontiguousarray(h, dtype=np.float64), float(chi))
        self._warm = (np.array(h, dtype=float), b.copy())
        info["seconds"] = time.perf_counter() - t0
        self.last_info = info
        return info

    def solve_with_magnets(self, x_field, n, magnets, volume, chi, spacing, **kwargs) -> dict:
        """:meth:`solve` with ``H_ext`` filled from a :class:`~ferro_art.engine.magnets.MagnetSet`."""
        if self._h_ext is None:
            self._h_ext = ti.Vector.field(3, ti.f32, shape=self.n_max)
        magnets.fill_external(x_field, int(n), self._h_ext)
        return self.solve(x_field, n, self._h_ext, volume, chi, spacing, **kwargs)

    def field_numpy(self, n=None):
        """H (n,3) of the last solve as float64 numpy (the float32 field the SPH reads)."""
        n = self.n if n is None else int(n)
        return self.H.to_numpy()[:n].astype(float)

    def _fixed_point(self, b, x0, chi, tol, max_iter, use_cut, callback):
        """The paper's iteration, Clausius-Mossotti form: H <- (H_ext + T m(H)) / (1 + chi/3)."""
        bnorm = _norm(b.ravel()) or 1.0
        h = x0.copy()
        best_h, best_res = h.copy(), np.inf
        res = np.inf
        info = dict(iterations=0, matvecs=0, converged=False, reason="", residual_kind="true")
        for it in range(max_iter + 1):
            p = self.dipole_sum(h, use_cut)
            info["matvecs"] += 1
            res = _norm((b - ((1.0 + chi / 3.0) * h - p)).ravel()) / bnorm
            if not np.isfinite(res):
                info["reason"] = "non-finite residual (diverged)"
                break
            if res < best_res:
                best_h, best_res = h.copy(), res
            if res <= tol:
                info["converged"] = True
                break
            if res > 1e3 * max(best_res, tol) and it > 3:
                info["reason"] = f"diverged (residual {res:.2e} after {it} iterations)"
                break
            if it == max_iter:
                info["reason"] = f"max_iter={max_iter} reached"
                break
            h = (b + p) / (1.0 + chi / 3.0)
            info["iterations"] = it + 1
            if callback is not None:
                callback(it + 1, h.ravel(), None)
        info["residual"] = float(best_res if not info["converged"] else res)
        return (h if info["converged"] else best_h), info


# --------------------------------------------------------------------------------------
# numpy API
# --------------------------------------------------------------------------------------
_SOLVERS: dict = {}


def solver_for(n: int) -> MagnetizationSolver:
    """A cached solver for n particles: one per power-of-two size (each new instance compiles
    its kernels). Shared: its warm start is whatever the last user left (see ``reset``)."""
    backend.init("auto")
    cap = max(256, 1 << (max(n, 1) - 1).bit_length())
    if cap not in _SOLVERS:
        _SOLVERS[cap] = MagnetizationSolver(cap)
    return _SOLVERS[cap]



def solve_magnetization(
    positions,
    particle_volume,
    chi,
    h_ext,
    method="krylov",
    tol=1e-6,
    max_iter=200,
    spacing=None,
    return_info=False,
    smoothing=None,
    cutoff=None,
    warm_start=False,
):
    """Macroscopic field H (N,3) [A/m] at each particle (``M = chi H``), see the module doc.

    positions (N,3) [m]; particle_volume [m^3]; h_ext (N,3) or (3,) [A/m]; spacing [m]
    defaults to ``particle_volume ** (1/3)`` (also the default smoothing length; the
    neighbours cutoff defaults to 2 spacings). If the solve does not converge a warning is
    issued and the best iterate is returned; ``return_info=True`` returns ``(H, info)``.
    ``warm_start=True`` starts from the cached solver's last solution of the same size.
    """
    x = np.asarray(positions, float).reshape(-1, 3)
    n = len(x)
    solver = solver_for(n)
    s = float(particle_volume) ** (1.0 / 3.0) if spacing is None else float(spacing)
    info = solver.solve(
        x, n, h_ext, particle_volume, chi, s, method, tol, max_iter,
        warm_start=warm_start, smoothing=smoothing, cutoff=cutoff,
    )
    h = solver.field_numpy(n)
    if not info["converged"]:
        warnings.warn(
            f"magnetization ({method}, chi={chi}) not converged: residual {info['residual']:.3e}"
            f" after {info['iterations']} iterations ({info['reason']})",
            RuntimeWarning,
            stacklevel=2,
        )
    return (h, info) if return_info else h


def convergence_history(
    positions,
    volume,
    chi,
    h_ext,
    method="krylov",
    max_iter=60,
    spacing=None,
    reference=None,
    tol=0.0,
    smoothing=None,
    cutoff=None,
):
    """Per-iteration convergence of one solve from the cold start (for Fig. 4-like reports).

    Returns a list of dicts ``(iteration, seconds, residual, rmse_vs_reference)``: the true
    relative residual of the full (all-pairs) system and the RMS of ``|H_k - H_ref|`` over the
    particles relative to the RMS of ``|H_ref|``. ``reference`` defaults to a tight Krylov
    solve of the all-pairs system (dense solve for N <= 600). Iteration 0 is the initial guess.
    """
    x = np.asarray(positions, float).reshape(-1, 3)
    b = np.broadcast_to(np.asarray(h_ext, float), x.shape).astype(float)
    s = float(volume) ** (1.0 / 3.0) if spacing is None else float(spacing)
    if reference is None:
        if len(x) <= 600:
            reference = solve_dense(x, volume, chi, b, s, smoothing)
        else:
            reference = solve_magnetization(x, volume, chi, b, "krylov", 3e-7, 500, s, smoothing=smoothing)
    ref = np.asarray(reference, float)
    ref_rms = float(np.sqrt(np.mean(np.sum(ref**2, axis=1)))) or 1.0
    solver = solver_for(len(x))
    n = len(x)
    rows = []
    bnorm = float(np.linalg.norm(b)) or 1.0
    clock = dict(start=time.perf_counter(), paused=0.0)

    def record(it, hk):
        # measuring costs an extra all-pairs product: keep it out of the solve's timing
        t_in = time.perf_counter()
        elapsed = t_in - clock["start"] - clock["paused"]
        hk = np.asarray(hk, float).reshape(-1, 3)
        res = float(np.linalg.norm(b.ravel() - solver.apply(hk, False))) / bnorm
        rmse = float(np.sqrt(np.mean(np.sum((hk - ref) ** 2, axis=1)))) / ref_rms
        rows.append(dict(iteration=it, seconds=elapsed, residual=res, rmse_vs_reference=rmse))
        clock["paused"] += time.perf_counter() - t_in

    solver.configure(x, n, volume, chi, s, smoothing, cutoff)
    record(0, b / (1.0 + chi / 3.0))
    clock.update(start=time.perf_counter(), paused=0.0)
    solver.solve(
        x, n, b, volume, chi, s, method, tol, max_iter,
        warm_start=False, smoothing=smoothing, cutoff=cutoff, callback=lambda it, hk, est: record(it, hk),
    )
    return rows
