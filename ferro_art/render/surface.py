"""Implicit fluid surface on a grid, built from particle positions (Taichi).

The fluid fraction ``phi`` (1 in the bulk, 0 in air) is the particles' volume deposited on the
grid nodes with trilinear weights and then convolved with a separable Gaussian; the surface is
the level ``phi = 1/2``. Deposit + Gaussian is an isotropic kernel whose cost is one pass over
the particles plus three 1-D passes over the active part of the grid, independent of the
kernel width (a direct isotropic splat would touch (2R/dx)^3 nodes per particle). The Gaussian
(sigma ~ the particle spacing) removes the "ball-pit" bumps of a sum of small spheres.
(The paper uses Yu & Turk 2010 anisotropic kernels and extracts a mesh in 2 minutes per
frame; this is the real-time replacement.)

Determinism: the deposit uses integer (fixed-point) atomics, so the result does not depend
on thread order; the blur has no atomics. Two builds from the same input are bit-identical.

Boundary: the container walls mirror the deposit (reflecting blur), so fluid that touches a
wall or the floor has phi ~ 1 there instead of 1/2 (no gap along the glass).

All buffers are allocated once (``__init__``) and reused frame to frame; only the part of the
grid within the particles' bounding box (plus the blur radius) is rewritten.

Flattening (``flatten > 0``, issue 11: a resting pool renders flat): besides the fine field
phi_S (Gaussian, sigma_S = ``smoothing`` spacings) a wide one phi_L is built from the same deposit
(three box passes per axis, a Gaussian of sigma_L = ``flatten`` spacings to 1 %, whose cost does
not grow with the width: running sums), and the detail d = phi_S - phi_L is cored::

    phi = phi_S - b(phi_S) d tau^2 / (d^2 + tau^2),   b(p) = clamp(4 p (1 - p), 0, 1)

Small detail (|d| << tau: the SPH particle noise on a flat surface, a few hundredths of phi) is
replaced by the wide field; large detail (|d| >> tau: a heap, a droplet, a thin sheet, an edge) is
kept, so the large scale keeps the fine field's shape (no bias as |d| grows: the removed part
falls off as tau^2 / d). b limits the change to the band around the surface (phi = phi_S in the bulk and in the
air, so the written region stays the fine field's). Measured on a settled 6,534-particle pool
(tests/test_surface_smooth.py): surface height RMS 0.045 -> 0.029 spacings, slope RMS 1.9 -> 1.0
degrees, a 4 mm Gaussian mound's height unchanged to 0.2 % of it. Lipschitz: |phi - phi_S| <= tau/2
and |grad phi| <= f / (sigma_S sqrt(2 pi)), f = :func:`flatten_lipschitz_factor` (1.21 for the
defaults: the coring's slope reaches 9/8 near |d| = sqrt(3) tau); ``sigma`` is sigma_S / f so that
the ray marcher's bound 1 / (sigma sqrt(2 pi)) stays true (measured on the still pool with a mound:
0.88 of it; the plain Gaussian reaches 1.12 of its own bound where the pool is compressed).

Speed: the Gaussian passes are line passes with their taps in a sliding window (one read per
output); the three box filters of an axis run in one pass over each line; region loops run in
parallel over (i, j) and serially along k (a 3-D range with run-time bounds divides twice per
node). Together 0.55 of the earlier build's time on the default still (one-process A/B,
benchmarks/bench_render.py --still), the same field to the bit where the passes are unchanged
and to f32 rounding in the boxes (their intermediate sums now stay in f64). Issue 21 (the live
frame, render.grid 64): the build is two kernels instead of twelve (their Python argument handling
and thread-pool dispatches were a third of it; four on SPIR-V backends, see fuses_array_passes),
and each box pass runs LANES lines per thread in lockstep (a running sum is a chain of dependent
adds; the lanes' chains overlap), the field the same to the bit.
"""

import math

import numpy as np
import taichi as ti

ISO = 0.5  # surface level of the fluid fraction
_FIXED = 1 << 16  # fixed-point scale of one particle's trilinear weight (i32 deposit)
BLOCK = 4  # nodes per edge of an acceleration block (empty-space skipping)
FLATTEN = 2.5  # recommended wide sigma (spacings) of the flattening (SurfaceGrid(flatten=FLATTEN))
FLATTEN_TAU = 0.05  # coring threshold on phi_S - phi_L (fluid fraction)
BOX_PASSES = 3  # box filters per axis that make the wide Gaussian
LANES = 4  # lines per thread in the box passes (SurfaceGrid._box3)


def on_host() -> bool:
    """Taichi runs on the CPU (after ti.init): small loops then run serially, in the thread that
    launched the kernel, instead of as parallel tasks (a thread-pool dispatch each, ~40 us on this
    2-core machine, more than the loop). On a GPU they stay parallel."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


def fuses_array_passes() -> bool:
    """Several parallel loops that each keep a local array indexed at run time (the box passes'
    line buffers, SurfaceGrid._box3) can share one kernel: true on the LLVM backends (CPU, CUDA).

    Taichi 1.7's scalarize pass (ExtractLocalPointers) makes one constant per element offset of
    such arrays for the whole kernel and places it in the first offloaded task (top-level loop)
    that uses it; later tasks refer to that one. LLVM constants are module-wide, so that works;
    SPIR-V (Vulkan, Metal) compiles each task on its own and the later task's reference fails
    (``spirv_ir_builder: query_value Value "tmpN" does not yet exist``). A kernel with one such
    loop compiles everywhere (a minimal two-loop kernel reproduces it; bounds play no part)."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64, ti.cuda, ti.amdgpu)


def box_widths(sigma_cells: float, n: int = BOX_PASSES) -> list:
    """Odd box widths whose n-fold convolution has variance sigma_cells^2 (as near as odd widths give)."""
    s2 = float(sigma_cells) ** 2
    wl = int(math.floor(math.sqrt(12.0 * s2 / n + 1.0)))
    wl -= 1 if wl % 2 == 0 else 0
    wl = max(wl, 1)
    m = int(round((12.0 * s2 - n * wl * wl - 4 * n * wl - 3 * n) / (-4.0 * wl - 4.0)))
    m = min(max(m, 0), n)
    return [wl] * m + [wl + 2] * (n - m)


def box_kernel_peak(widths) -> float:
    """Largest tap of the convolution of the boxes (per node; the taps sum to 1)."""
    k = np.ones(1)
    for w in widths:
        k = np.convolve(k, np.ones(w) / w)
    return float(k.max())


def flatten_lipschitz_factor(tau: float, ratio: float) -> float:
    """max |grad phi| / max |grad phi_S| of the cored field, ratio = max|grad phi_L| / max|grad phi_S|.

    grad phi = (1 - b's - b s') grad phi_S + b s' grad phi_L (s the removed detail, s' = ds/dd,
    b' = db/dp): the bound is the largest |1 - b's - b s'| + ratio |b s'| over p in [0, 1] and
    any d (the removed detail is odd in d and negligible beyond |d| = 1).
    """
    p = np.linspace(0.0, 1.0, 801)[:, None]
    d = np.linspace(-1.0, 1.0, 8001)[None, :]
    t2 = tau * tau
    s = d * t2 / (d * d + t2)
    ds = t2 * (t2 - d * d) / (d * d + t2) ** 2
    b = np.clip(4.0 * p * (1.0 - p), 0.0, 1.0)
    db = 4.0 - 8.0 * p
    f = np.abs(1.0 - db * s - b * ds) + ratio * np.abs(b * ds)
    return float(f.max()) * 1.01  # 1 % for the sampling of p and d


def _reflect_idx(idx, m):
    idx = np.where(idx < 0, -idx, idx)
    idx = np.where(idx > m - 1, 2 * (m - 1) - idx, idx)
    return np.clip(idx, 0, m - 1)


def box_blur_numpy(field, dx, sigma):
    """Numpy twin of the wide blur: BOX_PASSES reflecting box filters per axis (x, then y, then z)."""
    out = np.asarray(field, float)
    for axis in range(3):
        m = out.shape[axis]
        for w in box_widths(sigma / dx[axis]):
            r = w // 2
            acc = np.zeros_like(out)
            for t in range(-r, r + 1):
                acc += np.take(out, _reflect_idx(np.arange(m) + t, m), axis=axis)
            out = acc / w
    return out


def flatten_numpy(phi_s, phi_l, tau=FLATTEN_TAU):
    """The coring of the detail d = phi_S - phi_L in the band around the surface (see the module doc)."""
    d = phi_s - phi_l
    b = np.clip(4.0 * phi_s * (1.0 - phi_s), 0.0, 1.0)
    return phi_s - b * d * tau * tau / (d * d + tau * tau)


def gaussian_taps(sigma_cells: float, radius: int) -> np.ndarray:
    """Normalised 1-D Gaussian taps (sum 1: the blur conserves the deposited volume)."""
    t = np.arange(-radius, radius + 1, dtype=float)
    w = np.exp(-0.5 * (t / max(sigma_cells, 1e-6)) ** 2)
    return w / w.sum()


def grid_shape(container_size, cells_longest: int):
    """Node counts and per-axis node spacing: nodes lie on [0, L] with node 0 on each wall."""
    size = np.asarray(container_size, float)
    cell = size.max() / cells_longest
    cells = np.maximum(np.rint(size / cell).astype(int), 2)
    # round up to whole blocks so blocks and the coarse spike grid align with the nodes
    cells = ((cells + BLOCK - 1) // BLOCK) * BLOCK
    dx = size / cells
    return tuple(int(c) + 1 for c in cells), dx


def fluid_fraction_numpy(positions, particle_volume, container_size, cells_longest, sigma,
                         flatten_sigma=0.0, tau=FLATTEN_TAU):
    """Numpy twin of :class:`SurfaceGrid` (deposit + reflecting Gaussian), for tests.

    sigma: the Gaussian's sigma (m); flatten_sigma: the wide sigma (m) of the flattening, 0: none.
    """
    shape, dx = grid_shape(container_size, cells_longest)
    n = np.array(shape)
    g = np.clip(np.asarray(positions, float) / dx, 0.0, n - 1 - 1e-4)
    i0 = np.floor(g).astype(int)
    f = g - i0
    mass = np.zeros(shape)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                w = (f[:, 0] if a else 1 - f[:, 0]) * (f[:, 1] if b else 1 - f[:, 1]) * (f[:, 2] if c else 1 - f[:, 2])
                np.add.at(mass, (i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c), w)
    mass *= particle_volume / np.prod(dx)
    deposit = mass
    for axis in range(3):
        s = sigma / dx[axis]
        r = max(1, int(math.ceil(3.0 * s)))
        taps = gaussian_taps(s, r)
        out = np.zeros_like(mass)
        m = shape[axis]
        for t in range(-r, r + 1):
            idx = np.arange(m) + t
            idx = np.where(idx < 0, -idx, idx)
            idx = np.where(idx > m - 1, 2 * (m - 1) - idx, idx)
            out += taps[t + r] * np.take(mass, idx, axis=axis)
        mass = out
    if flatten_sigma > 0.0:
        mass = flatten_numpy(mass, box_blur_numpy(deposit, dx, flatten_sigma), tau)
    return mass


@ti.data_oriented
class SurfaceGrid:
    """Fluid fraction grid over the container [0, size] and its block-max acceleration grid.

    container_size: (Lx, Ly, Lz) m; cells_longest: cells along the longest side (render.grid);
    particle_spacing: the fluid's particle spacing (sets each particle's volume s^3 and the
    default smoothing); smoothing: Gaussian sigma in units of the spacing; flatten: the wide sigma
    of the flattening in spacings (0: none, the plain Gaussian; :data:`FLATTEN` recommended).
    ``sigma`` (m) is the Gaussian's with flatten = 0; with flattening the smaller value that keeps
    |grad phi| <= 1 / (sigma sqrt(2 pi)) true (``sigma_fine`` is the Gaussian's).
    """

    def __init__(self, container_size, cells_longest: int, particle_spacing: float, smoothing: float = 0.8,
                 flatten: float = 0.0, fused=None):
        self.serial = on_host()
        # the box passes in the one blur kernel (None: where the backend compiles that); False: one
        # box pass per kernel, three kernels (fuses_array_passes; tests compare the two on the CPU)
        self.fused = fuses_array_passes() if fused is None else bool(fused)
        self.size = np.asarray(container_size, float)
        self.shape, self.dx = grid_shape(self.size, cells_longest)
        self.spacing = float(particle_spacing)
        self.particle_volume = self.spacing**3
        self.sigma_fine = self.sigma = smoothing * self.spacing
        self.radius = []
        taps = []
        for a in range(3):
            s = self.sigma / self.dx[a]
            # 3 sigma: the truncated Gaussian's side lobes would let the particle lattice show
            # as a ripple in grazing reflections (seen at 2.5 sigma)
            r = max(1, int(math.ceil(3.0 * s)))
            self.radius.append(r)
            taps.append(gaussian_taps(s, r))
        rmax = max(self.radius)
        tap_arr = np.zeros((3, 2 * rmax + 1), np.float32)
        for a in range(3):
            r = self.radius[a]
            tap_arr[a, rmax - r : rmax + r + 1] = taps[a]
        self.rmax = rmax
        self._tap_arr = tap_arr  # f32: the unrolled interior loops use the same taps as the field

        self.mass = ti.field(ti.i32, shape=self.shape)
        self.phi = ti.field(ti.f32, shape=self.shape)
        self.tmp = ti.field(ti.f32, shape=self.shape)
        self.taps = ti.field(ti.f32, shape=(3, 2 * rmax + 1))
        self.taps.from_numpy(tap_arr)
        self.bbox = ti.field(ti.i32, shape=6)  # node bbox of the particles: min xyz, max xyz
        self.block_shape = tuple((s - 1) // BLOCK for s in self.shape)
        self.block_max = ti.field(ti.f32, shape=self.block_shape)
        self.occ = ti.field(ti.i32, shape=self.block_shape)
        self.occ_tmp = ti.field(ti.i32, shape=self.block_shape)
        self.occ_tmp2 = ti.field(ti.i32, shape=self.block_shape)
        # largest spike height reaching each block (m): bounds the displacement in the march
        self.block_amp = ti.field(ti.f32, shape=self.block_shape)
        self.amp_tmp = ti.field(ti.f32, shape=self.block_shape)
        self.dx_v = ti.Vector(list(self.dx.astype(np.float32)))
        self.n_v = ti.Vector(list(self.shape))
        self.flatten = float(flatten)
        self.flatten_tau = FLATTEN_TAU
        if self.flatten > 0.0:
            self.sigma_wide = max(self.flatten * self.spacing, self.sigma_fine)
            self.box = [box_widths(self.sigma_wide / self.dx[a]) for a in range(3)]
            self.wide = ti.field(ti.f32, shape=self.shape)  # phi_L (and ping-pong buffer)
            # a line of _box3's local buffer: the axis plus the boxes' radii at both ends
            self._box_len = max(self.shape[a] + 2 * sum(w // 2 for w in self.box[a]) for a in range(3))
            self.wtmp = ti.field(ti.f32, shape=self.shape)
            # |grad phi_L| per axis <= the box kernel's peak tap / dx (unimodal taps, phi in [0, 1]);
            # sqrt(3) for any direction. phi_S: 1 / (sigma_S sqrt(2 pi)).
            bl = math.sqrt(3.0) * max(box_kernel_peak(self.box[a]) / self.dx[a] for a in range(3))
            bs = 1.0 / (self.sigma_fine * math.sqrt(2.0 * math.pi))
            self.lipschitz_factor = flatten_lipschitz_factor(self.flatten_tau, bl / bs)
            self.sigma = self.sigma_fine / self.lipschitz_factor
        else:
            self.sigma_wide = 0.0
            self.lipschitz_factor = 1.0
        self._prev = (np.zeros(3, int), np.array(self.shape))  # region written last frame
        self._prev_bbox = (np.zeros(3, int), np.array(self.shape))  # nodes deposited last frame
        self.region = self._prev

    # ------------------------------------------------------------------ kernels
    @ti.func
    def _clear_mass(self, lo, hi):
        # only where the last deposit wrote (its node bbox). Here and below, region loops run in
        # parallel over (i, j) and serially along k: a 3-D ndrange with bounds known only at run
        # time divides twice per node to find (i, j, k), 4.5x the time of the store itself
        for i, j in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1])):
            for k in range(lo[2], hi[2]):
                self.mass[i, j, k] = 0
        ti.loop_config(serialize=self.serial)
        for a in range(3):
            self.bbox[a] = 1 << 30
            self.bbox[a + 3] = -1

    @ti.func
    def _deposit(self, x: ti.template(), n):
        # trilinear deposit with integer atomics (order independent -> deterministic)
        for p in range(n):
            g = x[p] / self.dx_v
            for a in ti.static(range(3)):
                g[a] = ti.min(ti.max(g[a], 0.0), self.n_v[a] - 1 - 1e-4)
            i0 = ti.cast(ti.floor(g), ti.i32)
            f = g - i0
            for a in ti.static(range(3)):
                ti.atomic_min(self.bbox[a], i0[a])
                ti.atomic_max(self.bbox[a + 3], i0[a] + 1)
            for c in ti.static(ti.ndrange(2, 2, 2)):  # 8 corners, a tiny static unroll
                w = 1.0
                for a in ti.static(range(3)):
                    w *= f[a] if c[a] == 1 else 1.0 - f[a]
                ti.atomic_add(self.mass[i0 + ti.Vector(c)], ti.cast(w * _FIXED + 0.5, ti.i32))

    @ti.func
    def _zero_region(self, lo, hi):
        for i, j in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1])):
            for k in range(lo[2], hi[2]):
                self.phi[i, j, k] = 0.0

    @ti.func
    def _fetch(self, src: ti.template(), axis: ti.template(), I, j, vlo, vhi):
        # src at I with I[axis] = j mirrored at the walls; 0 outside [vlo, vhi) along axis (not
        # written this frame: the value there is 0)
        m = self.n_v[axis]
        if j < 0:
            j = -j
        if j > m - 1:
            j = 2 * (m - 1) - j
        j = ti.min(ti.max(j, 0), m - 1)
        v = ti.cast(0.0, ti.f64)
        if j >= vlo and j < vhi:
            J = I
            J[axis] = j
            v = ti.cast(src[J], ti.f64)
        return v

    @ti.func
    def _gauss(self, src: ti.template(), dst: ti.template(), axis: ti.template(), scale, lo, hi, vlo, vhi, zlo, zhi):
        # the Gaussian along axis into dst over [lo, hi): one line per thread, its 2r + 1 inputs in
        # a sliding window, so each output costs one read instead of 2r + 1 (0.6 of the per-node
        # form's time); the taps are summed in the same order as before. Inputs are mirrored at
        # the walls and 0 outside [vlo, vhi) along axis; lines whose z lies outside [zlo, zhi)
        # are written 0 without reading (the y pass: layers the x pass did not write, which the
        # z pass reads).
        r = ti.static(self.radius[axis])
        b = ti.static((axis + 1) % 3)
        c = ti.static((axis + 2) % 3)
        for u, v in ti.ndrange((lo[b], hi[b]), (lo[c], hi[c])):
            I = ti.Vector([0, 0, 0])
            I[b] = u
            I[c] = v
            live = I[2] >= zlo and I[2] < zhi  # axis 2: I[2] is 0 here, the caller passes zlo = 0
            win = ti.Vector([0.0] * (2 * r + 1))
            if live:
                for t in ti.static(range(2 * r + 1)):
                    win[t] = ti.cast(self._fetch(src, axis, I, lo[axis] - r + t, vlo, vhi), ti.f32)
            for i in range(lo[axis], hi[axis]):
                if live and i > lo[axis]:
                    for t in ti.static(range(2 * r)):
                        win[t] = win[t + 1]
                    win[2 * r] = ti.cast(self._fetch(src, axis, I, i + r, vlo, vhi), ti.f32)
                acc = 0.0
                for t in ti.static(range(2 * r + 1)):
                    acc += ti.static(self._tap(axis, t - r)) * win[t]
                J = I
                J[axis] = i
                dst[J] = acc * scale

    @ti.func
    def _box3(self, src: ti.template(), dst: ti.template(), axis: ti.template(), scale, lo, hi, vlo, vhi):
        # the BOX_PASSES box filters of one axis in one pass over each line (one line per thread,
        # in a local buffer: the lines of a pass no longer go through memory between passes,
        # 0.2-0.3 of the separate passes' time). The first box runs over the output range widened
        # by the later boxes' radii, read from the input mirrored at the walls (0 outside [vlo,
        # vhi): not written this frame); a box of a mirror-symmetric line is mirror-symmetric, so
        # the widened part equals the mirrored values the later boxes read. Each box is a running
        # sum in f64 (exact on the integer deposit), done in place: the value a step drops is kept
        # before it is overwritten.
        # Lanes: LANES neighbouring lines per thread, in lockstep. A running sum is one chain of
        # dependent f64 adds per line (latency-bound); the lanes' chains are independent, so the
        # core overlaps them (0.4-0.5 of the one-line time). Each lane does exactly the one-line
        # arithmetic, so the field is the same to the bit; a lane past the range repeats the last
        # line and writes nothing.
        rs = ti.static([w // 2 for w in self.box[axis]])
        assert ti.static(len(rs) == 3)
        r1, r2, r3 = ti.static(rs[0], rs[1], rs[2])
        b = ti.static((axis + 1) % 3)
        c = ti.static((axis + 2) % 3)
        L = ti.static(LANES)
        nv = (hi[c] - lo[c] + L - 1) // L
        for u, vq in ti.ndrange((lo[b], hi[b]), (0, nv)):
            buf = ti.Matrix([[0.0] * ti.static(self._box_len) for _ in range(L)], dt=ti.f64)
            e0 = lo[axis] - r2 - r3
            n1 = hi[axis] - lo[axis] + 2 * (r2 + r3)
            # the input lines, each value fetched once (the first box read most twice)
            for k in range(n1 + 2 * r1):
                for l in ti.static(range(L)):
                    I = ti.Vector([0, 0, 0])
                    I[b] = u
                    I[c] = ti.min(lo[c] + vq * L + l, hi[c] - 1)
                    buf[l, k] = self._fetch(src, axis, I, e0 - r1 + k, vlo, vhi)
            for q in ti.static(range(3)):  # the three boxes, in place
                rq = ti.static(rs[q])
                nq = n1 if q == 0 else (n1 - 2 * r2 if q == 1 else n1 - 2 * (r2 + r3))
                acc = ti.Vector([0.0] * L, dt=ti.f64)
                old = ti.Vector([0.0] * L, dt=ti.f64)
                for l in ti.static(range(L)):
                    for t in range(2 * rq + 1):
                        acc[l] += buf[l, t]
                    old[l] = buf[l, 0]
                    buf[l, 0] = acc[l]
                for k in range(1, nq):
                    for l in ti.static(range(L)):
                        acc[l] += buf[l, k + 2 * rq] - old[l]
                        old[l] = buf[l, k]
                        buf[l, k] = acc[l]
            for l in ti.static(range(L)):
                v = lo[c] + vq * L + l
                if v < hi[c]:
                    for k in range(hi[axis] - lo[axis]):
                        J = ti.Vector([0, 0, 0])
                        J[b] = u
                        J[c] = v
                        J[axis] = lo[axis] + k
                        dst[J] = ti.cast(buf[l, k] * scale, ti.f32)

    @ti.func
    def _core(self, lo, hi, tau):
        # phi = phi_S - b(phi_S) d tau^2 / (d^2 + tau^2), d = phi_S - phi_L (flatten_numpy)
        t2 = tau * tau
        for i, j in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1])):
            for k in range(lo[2], hi[2]):
                p = self.phi[i, j, k]
                d = p - self.wide[i, j, k]
                w = ti.min(ti.max(4.0 * p * (1.0 - p), 0.0), 1.0)
                self.phi[i, j, k] = p - w * d * t2 / (d * d + t2)

    # The build is two kernels: _splat (clear what the last frame wrote, deposit; returns the
    # deposit's node box) and _blur (every pass over its own range, the ranges handed over in one
    # int32 array, _bounds). Each pass is the former kernel of its name, unchanged; as separate
    # kernels their Python call overhead (vector arguments ~35 us each) was a third of the stage
    # at render.grid 64 (issue 21). Where the backend cannot compile the three box passes in one
    # kernel (SPIR-V: fuses_array_passes), _blur runs as three parts, one box pass each.
    _G, _X, _C, _B = 0, 30, 54, 60  # offsets in the bounds array: 3 Gaussian, 3 box passes, core, block max
    _NB = 66
    ALL = -1  # _blur's part: every pass

    @ti.func
    def _vec(self, bnd: ti.template(), o: ti.template()):
        return ti.Vector([bnd[o], bnd[o + 1], bnd[o + 2]])

    @ti.kernel
    def _splat(self, x: ti.template(), n: ti.i32, prev: ti.types.ndarray(dtype=ti.i32, ndim=1)) -> ti.types.vector(6, ti.i32):
        # prev: last frame's deposit box (lo, hi) and region (lo, hi)
        self._clear_mass(self._vec(prev, 0), self._vec(prev, 3))
        self._zero_region(self._vec(prev, 6), self._vec(prev, 9))
        self._deposit(x, n)
        return ti.Vector([self.bbox[a] for a in range(6)])

    @ti.kernel
    def _blur(self, bnd: ti.types.ndarray(dtype=ti.i32, ndim=1), unit: ti.f32, s0: ti.f64, s1: ti.f64, s2: ti.f64,
              tau: ti.f32, part: ti.template()):
        # part ALL: every pass, in this order; 0: the Gaussians and the x box, 1: the y box,
        # 2: the z box, the coring and the block max (the same passes in the same order, so the
        # three parts give the field of the one kernel to the bit)
        G = ti.static(self._G)
        if ti.static(part == self.ALL or part == 0):
            for a in ti.static(range(3)):
                src = ti.static((self.mass, self.phi, self.tmp)[a])
                dst = ti.static((self.phi, self.tmp, self.phi)[a])
                o = ti.static(G + 10 * a)
                self._gauss(src, dst, a, unit if a == 0 else 1.0, self._vec(bnd, o), self._vec(bnd, o + 3),
                            bnd[o + 6], bnd[o + 7], bnd[o + 8], bnd[o + 9])
        if ti.static(self.flatten > 0.0):
            X = ti.static(self._X)
            for a in ti.static(range(3)):
                if ti.static(part == self.ALL or part == a):
                    src = ti.static((self.mass, self.wide, self.wtmp)[a])
                    dst = ti.static((self.wide, self.wtmp, self.wide)[a])  # an odd number of passes ends in wide
                    o = ti.static(X + 8 * a)
                    self._box3(src, dst, a, (s0, s1, s2)[a], self._vec(bnd, o), self._vec(bnd, o + 3), bnd[o + 6],
                               bnd[o + 7])
        if ti.static(part == self.ALL or part == 2):
            if ti.static(self.flatten > 0.0):
                self._core(self._vec(bnd, self._C), self._vec(bnd, self._C + 3), tau)
            self._block_max(self._vec(bnd, self._B), self._vec(bnd, self._B + 3))

    def _flatten_bounds(self, bnd, blo, bhi, lo, hi, unit):
        """phi_L over the region [lo, hi) from the deposit (nodes [blo, bhi)), then the coring:
        the box passes' ranges into bnd; returns their scales."""
        shape = np.array(self.shape)
        # per axis, lines over the other two: along the processed axes their final range, along
        # the others the deposit's; the output along the axis: the region, where it can be non-zero
        cur_lo, cur_hi = list(blo), list(bhi)
        scales = []
        for a in range(3):
            reach = sum(w // 2 for w in self.box[a])
            llo, lhi = list(cur_lo), list(cur_hi)
            llo[a], lhi[a] = max(lo[a], blo[a] - reach, 0), min(hi[a], bhi[a] + reach, shape[a])
            scales.append((unit if a == 0 else 1.0) / float(np.prod(self.box[a])))
            o = self._X + 8 * a
            bnd[o:o + 8] = [*llo, *lhi, int(blo[a]), int(bhi[a])]
            cur_lo[a], cur_hi[a] = llo[a], lhi[a]
        bnd[self._C:self._C + 6] = [*lo, *hi]
        return scales

    @ti.func
    def _block_max(self, lo, hi):
        # max of phi over each block's nodes (corners included): trilinear phi inside a block
        # never exceeds it, so a block with max < ISO holds no surface. Only blocks in
        # [lo, hi) can have changed (phi is 0 outside this and last frame's region); the
        # occupancy is reset everywhere (last frame's spike dilation).
        ti.loop_config(serialize=self.serial)  # 4k blocks: less than a parallel loop's dispatch
        for b0 in range(self.block_shape[0]):
            for b1 in range(self.block_shape[1]):
                for b2 in range(self.block_shape[2]):
                    self.occ[b0, b1, b2] = 0
        for b0, b1 in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1])):
            for b2 in range(lo[2], hi[2]):
                m = 0.0
                for c0 in range(BLOCK + 1):
                    for c1 in range(BLOCK + 1):
                        for c2 in ti.static(range(BLOCK + 1)):
                            m = ti.max(m, self.phi[b0 * BLOCK + c0, b1 * BLOCK + c1, b2 * BLOCK + c2])
                self.block_max[b0, b1, b2] = m
                self.occ[b0, b1, b2] = 1 if m >= ISO else 0

    @ti.kernel
    def _dilate(self, src: ti.template(), dst: ti.template(), axis: ti.template(), r_minus: ti.i32, r_plus: ti.i32):
        # 1-D max filter along one axis of the block grid (separable dilation, looped):
        # b is reached from s = b - t for t in [-r_minus, r_plus] (displacements up to r_plus
        # blocks along +axis, r_minus along -axis)
        for b in ti.grouped(src):
            o = src[b]
            for t in range(-r_minus, r_plus + 1):
                c = b
                c[axis] -= t
                if c[axis] >= 0 and c[axis] < src.shape[axis]:
                    o = ti.max(o, src[c])
            dst[b] = o

    @ti.kernel
    def _or_occ(self):
        for b in ti.grouped(self.occ):
            self.occ[b] = ti.max(self.occ[b], self.occ_tmp2[b])

    # ------------------------------------------------------------------ python API
    def _tap(self, axis, t):
        """Gaussian tap t (-radius..radius) of an axis, as a Python float (a compile-time constant)."""
        return float(self._tap_arr[axis, self.rmax + t])

    @property
    def radius_x(self):
        return self.radius[0]

    @property
    def radius_y(self):
        return self.radius[1]

    @property
    def radius_z(self):
        return self.radius[2]

    def build(self, x, n: int):
        """Fluid fraction from the first n positions of ti.Vector.field(3) x (m)."""
        plo, phi_ = self._prev
        prev = np.array([*self._prev_bbox[0], *self._prev_bbox[1], *plo, *phi_], np.int32)
        bb = np.asarray(self._splat(x, max(int(n), 0), prev))
        shape = np.array(self.shape)
        bnd = np.zeros(self._NB, np.int32)  # every pass empty unless set below
        unit = self.particle_volume / float(np.prod(self.dx)) / _FIXED
        scales = [0.0, 0.0, 0.0]
        if n <= 0 or bb[3] < 0:
            self.region = (np.zeros(3, int), np.zeros(3, int))
            self._prev_bbox = (np.zeros(3, int), np.zeros(3, int))
        else:
            blo, bhi = bb[:3], np.minimum(bb[3:] + 1, shape)  # nodes the deposit touched
            self._prev_bbox = (blo, bhi)
            r = np.array(self.radius)
            lo = np.maximum(blo - r, 0)
            hi = np.minimum(bhi + r, shape)
            # each pass covers only where its output can be non-zero: x spreads along x, ...
            n = [int(v) for v in shape]
            G = self._G
            bnd[G:G + 10] = [lo[0], blo[1], blo[2], hi[0], bhi[1], bhi[2], 0, n[0], 0, n[2]]
            # the y pass also writes 0 in the layers the z pass reads beyond the deposit's (no guard
            # there; phi is 0 outside the rows the x pass wrote: everything outside the last region
            # was zeroed)
            zlo, zhi = max(int(blo[2]) - 2 * r[2], 0), min(int(bhi[2]) + 2 * r[2], n[2])
            bnd[G + 10:G + 20] = [lo[0], lo[1], zlo, hi[0], hi[1], zhi, 0, n[1], int(blo[2]), int(bhi[2])]
            bnd[G + 20:G + 30] = [*lo, *hi, zlo, zhi, 0, n[2]]
            if self.flatten > 0.0:
                scales = self._flatten_bounds(bnd, blo, bhi, lo, hi, unit)
            self.region = (lo, hi)
        # blocks touching this or last frame's region
        ulo = np.minimum(self.region[0], plo) if self.region[1].any() else plo
        uhi = np.maximum(self.region[1], phi_)
        nb = np.array(self.block_shape)
        bnd[self._B:self._B + 6] = [*np.clip(ulo // BLOCK - 1, 0, nb), *np.clip(uhi // BLOCK + 1, 0, nb)]
        if self.fused or self.flatten <= 0.0:  # without flattening there are no box passes
            self._blur(bnd, unit, *scales, self.flatten_tau, self.ALL)
        else:
            for part in range(3):
                self._blur(bnd, unit, *scales, self.flatten_tau, part)
        self._prev = self.region

    def dilate_blocks(self, reach_m: float, height=None, direction=None, up_fraction=1.0, down_fraction=1.0, spread=0.5):
        """Also mark blocks that spikes can reach, and bound the spike height in each block.

        The displaced surface F(p) = phi(p - h(p) d) lies within h(p) of the undisplaced one,
        along d: up to up_fraction * h forwards and down_fraction * h backwards (the zero-mean
        profile rises 1 - <S>, sinks <S>). h is read at the sample p itself, so a block b can
        hold surface only if a fluid block lies within the reach of b's own largest corner
        height (coarse nodes = block corners; trilinear h inside b never exceeds them).
        direction: the mean spike direction n (None: isotropic); each axis a reaches
        h (|n_a| + spread), spread covering the local lean. height: the coarse spike height;
        None: every occupied block dilated by reach_m. block_amp gets each block's height bound.
        (A block's own height, not the tallest spike anywhere: small spikes at the rim of the
        spiked region reach a block or two, not the 4 of the centre's, which halves the
        sampled band around a default pool.)
        """
        if reach_m <= 0:
            self.block_amp.fill(0.0)
            return
        n = np.ones(3) if direction is None else np.abs(np.asarray(direction, float))
        bs = BLOCK * self.dx
        per_m = [min(n[a] + spread, 1.0) / bs[a] for a in range(3)]  # blocks per metre of height
        sgn = [1] * 3 if direction is None else [1 if np.asarray(direction)[a] >= 0 else -1 for a in range(3)]
        lateral = [1 if (direction is None or n[a] + spread < 1.0) else 0 for a in range(3)]
        if height is None:
            self._copy(self.occ, self.occ_tmp)
            self.block_amp.fill(reach_m)
            rr = []
            for a in range(3):
                f = int(math.ceil(reach_m * per_m[a] * up_fraction))
                k = int(math.ceil(reach_m * per_m[a] * down_fraction))
                if sgn[a] < 0:
                    f, k = k, f
                if lateral[a]:
                    f = k = max(f, k)
                rr.append((k, f))
            self._dilate(self.occ_tmp, self.occ_tmp2, 0, *rr[0])
            self._dilate(self.occ_tmp2, self.occ_tmp, 1, *rr[1])
            self._dilate(self.occ_tmp, self.occ_tmp2, 2, *rr[2])
            self._or_occ()
            return
        # scalar arguments: a vector argument costs ~35 us of Python per call on this CPU
        self._reach(height, *(float(v) for v in per_m), float(up_fraction), float(down_fraction),
                    *(int(v) for v in sgn), *(int(v) for v in lateral))

    @ti.kernel
    def _reach(self, height: ti.template(), pm0: ti.f32, pm1: ti.f32, pm2: ti.f32, up: ti.f32, down: ti.f32,
               s0: ti.i32, s1: ti.i32, s2: ti.i32, l0: ti.i32, l1: ti.i32, l2: ti.i32):
        # gather: block b may hold surface if a fluid block s lies in its own spikes' reach,
        # s in [b - f, b + k] per axis (f: the rise along +axis when n_a >= 0, k: the sink);
        # into occ_tmp, then copied to occ (the gather reads occ)
        per_m = ti.Vector([pm0, pm1, pm2])
        sgn = ti.Vector([s0, s1, s2])
        lateral = ti.Vector([l0, l1, l2])
        for b in ti.grouped(self.occ):
            a = 0.0
            for c in ti.static(ti.ndrange(2, 2, 2)):
                a = ti.max(a, height[b + ti.Vector(c)])
            hit = self.occ[b]
            if hit == 0 and a > 0.0:
                lo = b
                hi = b
                for ax in ti.static(range(3)):
                    f = ti.cast(ti.ceil(a * per_m[ax] * up), ti.i32)
                    k = ti.cast(ti.ceil(a * per_m[ax] * down), ti.i32)
                    if sgn[ax] < 0:
                        tmp = f
                        f = k
                        k = tmp
                    if lateral[ax] == 1:
                        f = ti.max(f, k)
                        k = f
                    lo[ax] = ti.max(b[ax] - f, 0)
                    hi[ax] = ti.min(b[ax] + k, self.block_shape[ax] - 1)
                for i in range(lo[0], hi[0] + 1):
                    for j in range(lo[1], hi[1] + 1):
                        for l in range(lo[2], hi[2] + 1):
                            hit = ti.max(hit, self.occ[i, j, l])
            self.occ_tmp[b] = hit
            self.block_amp[b] = a if hit == 1 else 0.0
        ti.loop_config(serialize=self.serial)  # 4k blocks: less than a parallel loop's dispatch
        for i in range(self.block_shape[0]):
            for j in range(self.block_shape[1]):
                for l in range(self.block_shape[2]):
                    self.occ[i, j, l] = self.occ_tmp[i, j, l]

    @ti.kernel
    def _copy(self, src: ti.template(), dst: ti.template()):
        for b in ti.grouped(src):
            dst[b] = src[b]
