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
"""

import math

import numpy as np
import taichi as ti

ISO = 0.5  # surface level of the fluid fraction
_FIXED = 1 << 16  # fixed-point scale of one particle's trilinear weight (i32 deposit)
BLOCK = 4  # nodes per edge of an acceleration block (empty-space skipping)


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


def fluid_fraction_numpy(positions, particle_volume, container_size, cells_longest, sigma):
    """Numpy twin of :class:`SurfaceGrid` (deposit + reflecting Gaussian), for tests."""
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
    return mass


@ti.data_oriented
class SurfaceGrid:
    """Fluid fraction grid over the container [0, size] and its block-max acceleration grid.

    container_size: (Lx, Ly, Lz) m; cells_longest: cells along the longest side (render.grid);
    particle_spacing: the fluid's particle spacing (sets each particle's volume s^3 and the
    default smoothing); smoothing: Gaussian sigma in units of the spacing.
    """

    def __init__(self, container_size, cells_longest: int, particle_spacing: float, smoothing: float = 0.8):
        self.size = np.asarray(container_size, float)
        self.shape, self.dx = grid_shape(self.size, cells_longest)
        self.spacing = float(particle_spacing)
        self.particle_volume = self.spacing**3
        self.sigma = smoothing * self.spacing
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
        self._prev = (np.zeros(3, int), np.array(self.shape))  # region written last frame
        self._prev_bbox = (np.zeros(3, int), np.array(self.shape))  # nodes deposited last frame
        self.region = self._prev

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _clear_mass(self, lo: ti.types.vector(3, ti.i32), hi: ti.types.vector(3, ti.i32)):
        # only where the last deposit wrote (its node bbox)
        for i, j, k in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])):
            self.mass[i, j, k] = 0
        for a in range(3):
            self.bbox[a] = 1 << 30
            self.bbox[a + 3] = -1

    @ti.kernel
    def _deposit(self, x: ti.template(), n: ti.i32):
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

    @ti.kernel
    def _zero_region(self, lo: ti.types.vector(3, ti.i32), hi: ti.types.vector(3, ti.i32)):
        for i, j, k in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])):
            self.phi[i, j, k] = 0.0

    @ti.func
    def _reflect(self, j, m):
        # mirror at the walls (nodes 0 and m-1 lie on them)
        if j < 0:
            j = -j
        if j > m - 1:
            j = 2 * (m - 1) - j
        return j

    @ti.kernel
    def _blur_x(self, lo: ti.types.vector(3, ti.i32), hi: ti.types.vector(3, ti.i32), unit: ti.f32):
        # mass (fixed point) -> phi, along x; unit converts to fluid fraction
        r = self.radius_x
        for i, j, k in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])):
            acc = 0.0
            for t in range(-r, r + 1):
                ii = self._reflect(i + t, self.n_v[0])
                acc += self.taps[0, t + self.rmax] * ti.cast(self.mass[ii, j, k], ti.f32)
            self.phi[i, j, k] = acc * unit

    @ti.kernel
    def _blur_y(self, lo: ti.types.vector(3, ti.i32), hi: ti.types.vector(3, ti.i32), src_lo: ti.i32, src_hi: ti.i32):
        r = self.radius_y
        for i, j, k in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])):
            acc = 0.0
            for t in range(-r, r + 1):
                jj = self._reflect(j + t, self.n_v[1])
                if jj >= src_lo and jj < src_hi:  # the x pass left 0 outside the particles' rows
                    acc += self.taps[1, t + self.rmax] * self.phi[i, jj, k]
            self.tmp[i, j, k] = acc

    @ti.kernel
    def _blur_z(self, lo: ti.types.vector(3, ti.i32), hi: ti.types.vector(3, ti.i32), src_lo: ti.i32, src_hi: ti.i32):
        r = self.radius_z
        for i, j, k in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])):
            acc = 0.0
            for t in range(-r, r + 1):
                kk = self._reflect(k + t, self.n_v[2])
                if kk >= src_lo and kk < src_hi:
                    acc += self.taps[2, t + self.rmax] * self.tmp[i, j, kk]
            self.phi[i, j, k] = acc

    @ti.kernel
    def _block_max(self, lo: ti.types.vector(3, ti.i32), hi: ti.types.vector(3, ti.i32)):
        # max of phi over each block's nodes (corners included): trilinear phi inside a block
        # never exceeds it, so a block with max < ISO holds no surface. Only blocks in
        # [lo, hi) can have changed (phi is 0 outside this and last frame's region); the
        # occupancy is reset everywhere (last frame's spike dilation).
        for b in ti.grouped(self.occ):
            self.occ[b] = 0
        for b0, b1, b2 in ti.ndrange((lo[0], hi[0]), (lo[1], hi[1]), (lo[2], hi[2])):
            b = ti.Vector([b0, b1, b2])
            m = 0.0
            for c in ti.grouped(ti.ndrange(BLOCK + 1, BLOCK + 1, BLOCK + 1)):
                m = ti.max(m, self.phi[b * BLOCK + c])
            self.block_max[b] = m
            self.occ[b] = 1 if m >= ISO else 0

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
    def _mark_spiky(self, height: ti.template()):
        # occupied blocks with a spike height at any corner (coarse nodes = block corners)
        for b in ti.grouped(self.occ):
            m = 0.0
            for c in ti.static(ti.ndrange(2, 2, 2)):
                m = ti.max(m, height[b + ti.Vector(c)])
            self.occ_tmp[b] = 1 if (self.occ[b] == 1 and m > 0.0) else 0
            self.block_amp[b] = m

    @ti.kernel
    def _or_occ(self):
        for b in ti.grouped(self.occ):
            self.occ[b] = ti.max(self.occ[b], self.occ_tmp2[b])

    # ------------------------------------------------------------------ python API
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
        V = lambda a: ti.Vector([int(v) for v in a])  # noqa: E731
        self._clear_mass(V(self._prev_bbox[0]), V(self._prev_bbox[1]))
        if n > 0:
            self._deposit(x, n)
        bb = self.bbox.to_numpy()
        plo, phi_ = self._prev
        self._zero_region(V(plo), V(phi_))
        shape = np.array(self.shape)
        if n <= 0 or bb[3] < 0:
            self.region = (np.zeros(3, int), np.zeros(3, int))
            self._prev_bbox = (np.zeros(3, int), np.zeros(3, int))
        else:
            blo, bhi = bb[:3], np.minimum(bb[3:] + 1, shape)  # nodes the deposit touched
            self._prev_bbox = (blo, bhi)
            r = np.array(self.radius)
            lo = np.maximum(blo - r, 0)
            hi = np.minimum(bhi + r, shape)
            unit = self.particle_volume / float(np.prod(self.dx)) / _FIXED
            # each pass covers only where its output can be non-zero: x spreads along x, ...
            self._blur_x(V([lo[0], blo[1], blo[2]]), V([hi[0], bhi[1], bhi[2]]), unit)
            self._blur_y(V([lo[0], lo[1], blo[2]]), V([hi[0], hi[1], bhi[2]]), int(blo[1]), int(bhi[1]))
            self._blur_z(V(lo), V(hi), int(blo[2]), int(bhi[2]))
            self.region = (lo, hi)
        # blocks touching this or last frame's region
        ulo = np.minimum(self.region[0], plo) if self.region[1].any() else plo
        uhi = np.maximum(self.region[1], phi_)
        nb = np.array(self.block_shape)
        self._block_max(V(np.clip(ulo // BLOCK - 1, 0, nb)), V(np.clip(uhi // BLOCK + 1, 0, nb)))
        self._prev = self.region

    def dilate_blocks(self, reach_m: float, height=None, direction=None, up_fraction=1.0, down_fraction=1.0, spread=0.5):
        """Also mark blocks that spikes from an occupied, spiked block can reach.

        The displaced surface F(p) = phi(p - h d) lies within h of the undisplaced one, along d:
        up to up_fraction * reach_m forwards and down_fraction * reach_m backwards (the
        zero-mean profile rises 1 - <S>, sinks <S>). direction: the mean spike direction n
        (None: isotropic); each axis a is dilated by reach (|n_a| + spread), spread covering the
        local lean. height: the coarse spike height (nodes at block corners); None: dilate all
        occupied blocks. block_amp gets the largest spike height reaching each block.
        """
        if reach_m <= 0:
            self.block_amp.fill(0.0)
            return
        if height is None:
            self._copy(self.occ, self.occ_tmp)
            self.block_amp.fill(reach_m)
        else:
            self._mark_spiky(height)
        n = np.ones(3) if direction is None else np.abs(np.asarray(direction, float))
        bs = BLOCK * self.dx
        rr = []
        for a in range(3):
            ext = reach_m * min(n[a] + spread, 1.0) / bs[a]
            fwd = int(math.ceil(ext * up_fraction))
            bwd = int(math.ceil(ext * down_fraction))
            if direction is not None and np.asarray(direction)[a] < 0:
                fwd, bwd = bwd, fwd
            if direction is None or n[a] + spread < 1.0:  # lateral: lean either way
                fwd = bwd = max(fwd, bwd)
            rr.append((bwd, fwd))
        self._dilate(self.occ_tmp, self.occ_tmp2, 0, *rr[0])
        self._dilate(self.occ_tmp2, self.occ_tmp, 1, *rr[1])
        self._dilate(self.occ_tmp, self.occ_tmp2, 2, *rr[2])
        self._or_occ()
        if height is not None:
            self._dilate(self.block_amp, self.amp_tmp, 0, *rr[0])
            self._dilate(self.amp_tmp, self.block_amp, 1, *rr[1])
            self._dilate(self.block_amp, self.amp_tmp, 2, *rr[2])
            self._copy(self.amp_tmp, self.block_amp)

    @ti.kernel
    def _copy(self, src: ti.template(), dst: ti.template()):
        for b in ti.grouped(src):
            dst[b] = src[b]
