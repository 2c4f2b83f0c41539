"""Where the spikes are: local magnetization, field direction and spike state on a coarse grid.

Particles carry the field H (A/m). They deposit H (trilinear weights, fixed-point integer
atomics: deterministic) onto a coarse grid whose nodes are the surface grid's block corners
(4 surface cells apart). Per node this gives |M| = chi |H|, the field direction (flipped to
point out of the fluid, so spikes grow outwards whatever the magnet's polarity) and a spike
state that persists frame to frame: on above Mc, off below (1 - hysteresis) Mc, height
relaxing to beta lambda_c M / Mc with time constant tau (numpy twins in ``ferro_art.spikes``).
Nodes in the air just above the fluid get their values from filled-in neighbours, so a spike
tip that rises above the particles still knows its height.

The spikes themselves are evaluated procedurally at march time (``raymarch.py``): their tips
stay sharp at any grid size.
"""
import math

import numpy as np
import taichi as ti

from .surface import BLOCK, on_host

_FIXED = float(1 << 24)  # fixed-point scale for deposits (i64)
_HCLAMP = 1000.0  # |H| / H_ref clamp before the fixed-point deposit (overflow guard)
FILL_PASSES = 4  # coarse cells of air filled above the fluid (4 x 4 surface cells)
# Spike geometry in metres, not grid cells: the field is averaged, and the height's edge ramped,
# by a Gaussian of this many onset wavelengths (sigma), whatever render.grid (the node spacing)
SMOOTH_WAVELENGTHS = 0.25
MAX_TAPS = 12  # Gaussian radius cap in nodes (3 sigma at render.grid 256 is 9)


def gaussian_taps_m(sigma_m: float, dx: float, minus_var_cells: float = 0.0) -> np.ndarray:
    """Normalised 1-D taps of a Gaussian of sigma_m metres on nodes dx apart; minus_var_cells:
    variance (in nodes^2) the samples already carry (a trilinear deposit adds 1/6), taken off."""
    s2 = max((sigma_m / dx) ** 2 - minus_var_cells, 1e-6)
    r = min(MAX_TAPS, max(1, int(math.ceil(3.0 * math.sqrt(s2)))))
    t = np.arange(-r, r + 1, dtype=float)
    w = np.exp(-0.5 * t * t / s2)
    return w / w.sum()


@ti.func
def _face_offset(q):
    """Offset to the q-th of the six face neighbours, q = 0..5: +x, -x, +y, -y, +z, -z."""
    a = q // 2
    s = 1 - 2 * (q % 2)
    return ti.Vector([s if a == 0 else 0, s if a == 1 else 0, s if a == 2 else 0])


@ti.data_oriented
class SpikeGrid:
    """Coarse grid of field, magnetization and spike height over the container.

    surface: the :class:`SurfaceGrid` (sets the node layout); model: the scene's
    :class:`ferro_art.spikes.SpikeModel` (onset values, height and spacing laws, dynamics; it
    says whether the H handed over is the field in the fluid or the applied field).
    """

    def __init__(self, surface, model):
        self.surf = surface
        self.serial = on_host()  # the update's loops run serially on the CPU (see _update)
        self.shape = tuple(b + 1 for b in surface.block_shape)
        self.dxc = surface.dx * BLOCK
        self.wsum = ti.field(ti.i64, shape=self.shape)
        self.hsum = ti.Vector.field(3, ti.i64, shape=self.shape)
        self.ratio = ti.field(ti.f32, shape=self.shape)  # M / Mc
        self.ratio_b = ti.field(ti.f32, shape=self.shape)
        self.dir = ti.Vector.field(3, ti.f32, shape=self.shape)  # unit, out of the fluid
        self.dir_b = ti.Vector.field(3, ti.f32, shape=self.shape)
        self.valid = ti.field(ti.i32, shape=self.shape)
        self.valid_b = ti.field(ti.i32, shape=self.shape)
        self.on = ti.field(ti.i32, shape=self.shape)
        self.state_height = ti.field(ti.f32, shape=self.shape)  # peak-to-trough spike height, m
        self.height = ti.field(ti.f32, shape=self.shape)  # the same, smoothed: what is rendered
        # (height, direction) packed for the march: one 16-byte read per node instead of two arrays
        self.height_dir = ti.Vector.field(4, ti.f32, shape=self.shape)
        self.stats = ti.field(ti.i64, shape=11)  # sum h, h ratio, h x, h y, h z, max h, h dx, h dy, h dz, max smoothed h, max ratio
        self.dxc_v = ti.Vector(list(self.dxc.astype(np.float32)))
        self.n_v = ti.Vector(list(self.shape))
        # the Gaussian in metres: the field's weight and weighted H (float), a scratch pair, and
        # the taps per axis (field average; height ramp)
        self.wf = ti.field(ti.f32, shape=self.shape)
        self.hf = ti.Vector.field(3, ti.f32, shape=self.shape)
        self.wf_b = ti.field(ti.f32, shape=self.shape)
        self.hf_b = ti.Vector.field(3, ti.f32, shape=self.shape)
        self.h_b = ti.field(ti.f32, shape=self.shape)
        self.taps = ti.field(ti.f32, shape=(2, 3, 2 * MAX_TAPS + 1))
        self.configure(model)
        # per-frame pattern parameters (smoothed): k, origin
        self.k = 2.0 * math.pi / self.lambda_c
        self.origin = None
        self.max_height = 0.0
        self.max_ratio = 0.0
        self.mean_dir = np.array([0.0, 0.0, 1.0])

    def configure(self, model):
        """The spike model: plain values handed to the kernels as arguments, so a new scene's
        material and spikes need no new fields or compiled kernels."""
        self.model = model
        self.Mc, self.lambda_c = model.Mc, model.lambda_c
        self.h_ref = model.h_ref  # |H| giving M = Mc
        sigma = SMOOTH_WAVELENGTHS * self.lambda_c
        taps = np.zeros((2, 3, 2 * MAX_TAPS + 1), np.float32)
        self.radius = [[0, 0, 0], [0, 0, 0]]
        for a in range(3):
            for j, minus in enumerate((1.0 / 6.0, 0.0)):  # 0: the deposited field, 1: the height
                t = gaussian_taps_m(sigma, float(self.dxc[a]), minus)
                r = len(t) // 2
                taps[j, a, MAX_TAPS - r:MAX_TAPS + r + 1] = t
                self.radius[j][a] = r
        self.taps.from_numpy(taps)

    # The update is one kernel (``_update``) of serial loops: the grid is small (17^3 nodes at
    # render.grid 64), and on a CPU each parallel loop costs a thread-pool dispatch (~40 us on this
    # 2-core machine) and each kernel call its Python argument handling, which together were most
    # of the stage (19 kernels: 5.9 ms; one: see benchmarks/bench_render.py --live). Each loop
    # computes exactly what the kernel of its name did (deposits are integer atomics: the order
    # does not matter), so the state is bit-identical to the one of separate kernels.
    @ti.func
    def _clear(self):
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            self.wsum[I] = 0
            self.hsum[I] = ti.Vector([0, 0, 0], ti.i64)

    @ti.func
    def _deposit(self, x: ti.template(), h: ti.template(), n, inv_href):
        ti.loop_config(serialize=self.serial)
        for p in range(n):
            g = x[p] / self.dxc_v
            for a in ti.static(range(3)):
                g[a] = ti.min(ti.max(g[a], 0.0), self.n_v[a] - 1 - 1e-4)
            i0 = ti.cast(ti.floor(g), ti.i32)
            f = g - i0
            hv = h[p] * inv_href
            hv = ti.min(ti.max(hv, -_HCLAMP), _HCLAMP)
            for c in ti.static(ti.ndrange(2, 2, 2)):
                w = 1.0
                for a in ti.static(range(3)):
                    w *= f[a] if c[a] == 1 else 1.0 - f[a]
                I = i0 + ti.Vector(c)
                ti.atomic_add(self.wsum[I], ti.cast(w * _FIXED, ti.i64))
                for a in ti.static(range(3)):
                    ti.atomic_add(self.hsum[I][a], ti.cast(w * hv[a] * _FIXED, ti.i64))

    @ti.func
    def _mirror(self, J, m):
        # walls mirror the fluid (as the surface grid's blur does): node -1 is node 1 of the grid
        # whose last node index is m (clamped for offsets beyond one reflection)
        for a in ti.static(range(3)):
            if J[a] < 0:
                J[a] = -J[a]
            if J[a] > m[a]:
                J[a] = 2 * m[a] - J[a]
            J[a] = ti.min(ti.max(J[a], 0), m[a])
        return J

    @ti.func
    def _mirror1(self, j, m: ti.template()):
        # _mirror along one axis (the blurs move one index; the others stay on the grid)
        if j < 0:
            j = -j
        if j > m:
            j = 2 * m - j
        return ti.min(ti.max(j, 0), m)

    @ti.func
    def _clamped(self, J):
        return self._mirror(J, self.n_v - 1)  # a coarse node

    @ti.func
    def _to_float(self):
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            self.wf[I] = ti.cast(self.wsum[I], ti.f32) / _FIXED
            self.hf[I] = ti.Vector([ti.cast(self.hsum[I][a], ti.f32) for a in range(3)]) / _FIXED

    @ti.func
    def _blur_field(self, sw: ti.template(), sh: ti.template(), dw: ti.template(), dh: ti.template(),
                    axis: ti.template(), r):
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            w = 0.0
            h = ti.Vector([0.0, 0.0, 0.0])
            for t in range(-r, r + 1):
                J = I
                J[axis] = self._mirror1(I[axis] + t, self.shape[axis] - 1)
                c = self.taps[0, axis, MAX_TAPS + t]
                w += c * sw[J]
                h += c * sh[J]
            dw[I] = w
            dh[I] = h

    @ti.func
    def _blur_height(self, src: ti.template(), dst: ti.template(), axis: ti.template(), r):
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            acc = 0.0
            for t in range(-r, r + 1):
                J = I
                J[axis] = self._mirror1(I[axis] + t, self.shape[axis] - 1)
                acc += self.taps[1, axis, MAX_TAPS + t] * src[J]
            dst[I] = acc

    @ti.func
    def _finalize(self, w_min):
        # field per node; direction flipped to the outward side (see below)
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            w = ti.cast(self.wsum[I], ti.f32) / _FIXED
            if w > w_min:
                # the field: the Gaussian average in metres (validity from the node's own weight)
                hv = self.hf_b[I] / ti.max(self.wf_b[I], 1e-12)
                mag = hv.norm()
                # inward normal from the fine fluid fraction, which mirrors at the container
                # walls: only free surfaces have a gradient (fluid against the glass has none)
                gw = ti.Vector([0.0, 0.0, 0.0])
                F = I * BLOCK
                for a in ti.static(range(3)):
                    e = ti.Vector([2 if b == a else 0 for b in range(3)])
                    gw[a] = self.surf.phi[self._mirror(F + e, self.surf.n_v - 1)] - self.surf.phi[self._mirror(F - e, self.surf.n_v - 1)]
                d = ti.Vector([0.0, 0.0, 1.0])
                if mag > 1e-12:
                    d = hv / mag
                # out of the fluid: against grad(phi) where the node sees a free surface; in the
                # bulk (no gradient) upwards, which matches the free top surface
                if gw.norm() > 0.02:
                    if d.dot(gw) > 0.0:
                        d = -d
                elif d[2] < 0.0:
                    d = -d
                self.ratio[I] = mag  # |H| / h_ref = M / Mc
                self.dir[I] = d
                # 2: next to air (surface node), 1: interior
                air = 0
                for q in range(6):
                    J = I + _face_offset(q)
                    if (J >= 0).all() and (J < self.n_v).all():
                        if ti.cast(self.wsum[J], ti.f32) / _FIXED <= w_min:
                            air = 1
                self.valid[I] = 1 + air
            else:
                self.ratio[I] = 0.0
                self.dir[I] = ti.Vector([0.0, 0.0, 1.0])
                self.valid[I] = 0

    @ti.func
    def _fill(self, src_r: ti.template(), src_d: ti.template(), src_v: ti.template(),
              dst_r: ti.template(), dst_d: ti.template(), dst_v: ti.template()):
        # one ring of empty (air) nodes takes the mean of its valid face neighbours
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            dst_r[I] = src_r[I]
            dst_d[I] = src_d[I]
            dst_v[I] = src_v[I]
            if src_v[I] == 0:
                cnt = 0
                r = 0.0
                d = ti.Vector([0.0, 0.0, 0.0])
                for q in range(6):
                    J = I + _face_offset(q)
                    if (J >= 0).all() and (J < self.n_v).all():
                        if src_v[J] >= 1:
                            cnt += 1
                            r += src_r[J]
                            d += src_d[J]
                if cnt > 0:
                    dst_r[I] = r / cnt
                    dst_d[I] = d.normalized(1e-12)
                    dst_v[I] = 3  # filled (air above the fluid)

    @ti.func
    def _update_state(self, dt_over_tau, off_ratio, height_per_ratio, cap):
        # hysteresis + first-order growth/decay (numpy twins: spikes.hysteresis_on, update_amplitude)
        decay = ti.exp(-dt_over_tau)
        ti.loop_config(serialize=True)
        for a in range(11):
            self.stats[a] = 0
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            r = self.ratio[I]
            on = self.on[I]
            if r > 1.0:
                on = 1
            elif r < off_ratio:
                on = 0
            self.on[I] = on
            target = ti.min(height_per_ratio * r, cap) if on == 1 else 0.0
            h = target + (self.state_height[I] - target) * decay
            if h < 1e-9:
                h = 0.0
            self.state_height[I] = h
            if self.valid[I] >= 1:
                ti.atomic_max(self.stats[10], ti.cast(r * 4096.0, ti.i64))
            if h > 0.0 and self.valid[I] >= 2:  # statistics of the surface (and air) nodes only
                hq = h / self.dxc_v[2]  # height in coarse cells, fixed point
                ti.atomic_add(self.stats[0], ti.cast(hq * 4096.0, ti.i64))
                ti.atomic_add(self.stats[1], ti.cast(hq * r * 4096.0, ti.i64))
                for a in ti.static(range(3)):
                    ti.atomic_add(self.stats[2 + a], ti.cast(hq * I[a] * 4096.0, ti.i64))
                ti.atomic_max(self.stats[5], ti.cast(hq * 4096.0, ti.i64))
                for a in ti.static(range(3)):
                    ti.atomic_add(self.stats[6 + a], ti.cast(hq * self.dir[I][a] * 4096.0, ti.i64))

    @ti.func
    def _smooth_dir(self):
        # same filter on the direction (the air fill leaves kinks): gently curved spikes
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            acc = ti.Vector([0.0, 0.0, 0.0])
            for c in ti.static(ti.grouped(ti.ndrange(3, 3, 3))):  # unrolled: 0.1 of the looped time
                w = 1.0
                for a in ti.static(range(3)):
                    w *= 2.0 if c[a] == 1 else 1.0
                J = ti.min(ti.max(I + c - 1, 0), self.n_v - 1)
                if self.valid[J] >= 1:  # far air keeps its placeholder out of the average
                    acc += w * self.dir[J]
            self.dir_b[I] = self.dir[I]
            if self.valid[I] >= 1:
                self.dir_b[I] = acc.normalized(1e-12)
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            self.dir[I] = self.dir_b[I]

    @ti.func
    def _pack(self):
        # height (ramped by the Gaussian in metres: the on/off jump at the edge of the spiked
        # region becomes a ramp of ~a wavelength instead of a wall) with the direction
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            d = self.dir[I]
            hh = self.height[I]
            self.height_dir[I] = ti.Vector([hh, d[0], d[1], d[2]])
            if self.valid[I] >= 2:  # what the march samples near the surface
                ti.atomic_max(self.stats[9], ti.cast(hh / self.dxc_v[2] * 4096.0 + 1.0, ti.i64))

    @ti.kernel
    def _update(self, x: ti.template(), h: ti.template(), n: ti.i32, inv_href: ti.f32, w_min: ti.f32,
                dt_over_tau: ti.f32, off_ratio: ti.f32, height_per_ratio: ti.f32, cap: ti.f32,
                rf0: ti.i32, rf1: ti.i32, rf2: ti.i32, rh0: ti.i32, rh1: ti.i32, rh2: ti.i32) -> ti.types.vector(11, ti.i64):
        self._clear()
        self._deposit(x, h, n, inv_href)
        self._to_float()
        # separable Gaussian of the deposit, x -> y -> z (fields are named, not swapped)
        self._blur_field(self.wf, self.hf, self.wf_b, self.hf_b, 0, rf0)
        self._blur_field(self.wf_b, self.hf_b, self.wf, self.hf, 1, rf1)
        self._blur_field(self.wf, self.hf, self.wf_b, self.hf_b, 2, rf2)  # _finalize reads the _b pair
        self._finalize(w_min)
        for _ in ti.static(range(FILL_PASSES // 2)):  # even count: the result ends in the primary fields
            self._fill(self.ratio, self.dir, self.valid, self.ratio_b, self.dir_b, self.valid_b)
            self._fill(self.ratio_b, self.dir_b, self.valid_b, self.ratio, self.dir, self.valid)
        self._smooth_dir()
        self._update_state(dt_over_tau, off_ratio, height_per_ratio, cap)
        self._blur_height(self.state_height, self.height, 0, rh0)
        self._blur_height(self.height, self.h_b, 1, rh1)
        self._blur_height(self.h_b, self.height, 2, rh2)
        self._pack()
        return ti.Vector([self.stats[a] for a in range(11)], ti.i64)

    @ti.kernel
    def _lean(self, n0: ti.f32, n1: ti.f32, n2: ti.f32, lean: ti.f32):
        # the direction spikes are displaced along, per node: only `lean` of the local field's
        # deviation from the mean direction n (spikes.lean_direction), unit. Done once per node
        # here instead of per march sample (which then normalises the trilinear mean only)
        n = ti.Vector([n0, n1, n2])
        ti.loop_config(serialize=self.serial)
        for I in ti.grouped(ti.ndrange(self.shape[0], self.shape[1], self.shape[2])):
            hd = self.height_dir[I]
            d = ti.Vector([hd[1], hd[2], hd[3]]).normalized(1e-12)
            e = (n + lean * (d - n)).normalized(1e-12)
            self.height_dir[I] = ti.Vector([hd[0], e[0], e[1], e[2]])

    def reset(self):
        """Forget the spike state (all off, flat)."""
        self.on.fill(0)
        self.state_height.fill(0.0)
        self.height.fill(0.0)
        self.height_dir.fill(0.0)
        self.origin = None
        self.k = 2.0 * math.pi / self.lambda_c
        self.mean_dir = np.array([0.0, 0.0, 1.0])
        self.max_height = 0.0
        self.max_ratio = 0.0

    # the fields a frame's march and block dilation read after update(), plus the state the next
    # update integrates from (on, state_height): a frame cache (run/cache.py) stores these so a
    # frame can be rendered without re-running the spike history before it
    STATE_FIELDS = ("on", "state_height", "height", "height_dir", "ratio")

    def get_state(self) -> dict:
        """The spike state as of the last update: numpy copies of :attr:`STATE_FIELDS` and the
        pattern parameters (k, origin, mean_dir, max_height, max_ratio)."""
        st = {name: getattr(self, name).to_numpy() for name in self.STATE_FIELDS}
        st.update(k=np.float64(self.k), mean_dir=np.asarray(self.mean_dir, np.float64),
                  origin=np.full(3, np.nan) if self.origin is None else np.asarray(self.origin, np.float64),
                  max_height=np.float64(self.max_height), max_ratio=np.float64(self.max_ratio))
        return st

    def set_state(self, st: dict) -> None:
        """Restore what :meth:`get_state` returned (a grid of the same shape); no update is run."""
        for name in self.STATE_FIELDS:
            a = np.asarray(st[name])
            if a.shape[:3] != self.shape:
                raise ValueError(f"spike state {name}: shape {a.shape} does not fit this grid {self.shape}")
            getattr(self, name).from_numpy(a)
        origin = np.asarray(st["origin"], np.float64)
        self.origin = None if np.isnan(origin).any() else origin
        self.k = float(st["k"])
        self.mean_dir = np.asarray(st["mean_dir"], np.float64)
        self.max_height = float(st["max_height"])
        self.max_ratio = float(st["max_ratio"])

    def update(self, x, h, n, dt):
        """Deposit the field of n particles, update the spike state by dt, refresh k and origin."""
        m = self.model
        tau = m.time_constant
        dt_over_tau = 1e9 if tau <= 0.0 else float(dt) / tau
        hpr = m.beta * self.lambda_c  # height per (M / Mc): SpikeModel.height
        cap = m.cap * self.lambda_c
        rf, rh = self.radius
        # no field: nothing is deposited (x stands in for it; n = 0)
        stats = self._update(x, x if h is None else h, 0 if h is None else int(n), 1.0 / self.h_ref,
                             0.05,  # nodes with < 5 % of a particle's weight count as air
                             dt_over_tau, 1.0 - m.hysteresis, hpr, cap, *rf, *rh)
        st = np.asarray(stats, np.float64) / 4096.0
        # the largest smoothed height at surface/air nodes; interior nodes (stronger field nearer
        # the magnet) enter the trilinear height at the surface too: 25 % margin, at most the cap
        self.max_height = min(1.25 * st[9] * self.dxc[2], cap) if st[5] > 0.0 else 0.0
        self.max_ratio = float(st[10])  # largest M / Mc at a fluid node
        if st[0] > 0.0:
            mean_ratio = st[1] / st[0]
            centroid = st[2:5] / st[0] * self.dxc
            md = st[6:9]
            md = md / np.linalg.norm(md) if np.linalg.norm(md) > 1e-9 * st[0] else np.array([0.0, 0.0, 1.0])
            lam = float(m.wavelength(mean_ratio * m.Mc))
            k_new = 2.0 * math.pi / lam
            # pattern parameters follow the field with the spikes' own time constant so a
            # noisy field does not make the lattice jitter
            f = 1.0 - math.exp(-dt_over_tau)
            if self.origin is None:
                self.origin, self.k, self.mean_dir = centroid, k_new, md
            else:
                self.origin = self.origin + (centroid - self.origin) * f
                self.k = self.k + (k_new - self.k) * f
                m = self.mean_dir + (md - self.mean_dir) * f
                self.mean_dir = m / max(np.linalg.norm(m), 1e-12)
        else:
            self.origin = None
            self.k = 2.0 * math.pi / self.lambda_c
        self._lean(*(float(c) for c in self.mean_dir), float(self.model.lean))
        return self.max_height
