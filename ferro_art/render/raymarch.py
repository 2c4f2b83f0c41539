"""Ray march: the fluid's implicit surface in a glass box on a studio floor (Taichi).

Surface: ``F(p) = phi(p - h(p) d(p)) - 1/2`` where ``phi`` is the fluid fraction grid
(``surface.py``) and ``h d`` the spike displacement along the field (``spike_field.py``).

March: blocks of 4^3 cells are walked with a 3-D DDA and empty ones (``SurfaceGrid.occ``)
skipped; inside occupied blocks the step is the larger of ``march_step`` cells (a fixed
fraction of the wavelength where spikes are) and the safe distance from the Lipschitz bound of
``F`` (a Gaussian-smoothed fraction has |grad phi| <= 1 / (sigma sqrt(2 pi)); spikes multiply
it by at most 1 + slope); the first sign change is refined by bisection, the normal taken by
tetrahedral differences.

Shading is the studio's (``studio.py``): the black dielectric reflects the room, the glass
box adds a faint reflection and bright edges, the filmic curve tones the frame. Pixels on an
edge (silhouette, a spike in front of the surface behind it, or a strong brightness step) get
2 more rotated-grid samples.

Every frame's parameters are one typed record (``params.FrameParams``).
"""
import numpy as np
import taichi as ti

from . import studio
from .params import FrameParams
from .spike_field import SpikeField
from .surface import BLOCK, ISO

REFINE = 3  # root refinement evaluations per hit (Illinois; 6 bisections before: same error)
AA_SAMPLES = 2  # extra samples at high-contrast pixels (4: the full rotated grid; 2: half the cost)


@ti.data_oriented
class RayMarcher:
    def __init__(self, surface, spike_grid, width: int, height: int):
        self.surf = surface
        self.sg = spike_grid
        self.width, self.height = int(width), int(height)
        self.prm = FrameParams.field(shape=())
        self.spikes = SpikeField(spike_grid, self.prm)
        self.img = ti.Vector.field(3, ti.f32, shape=(self.height, self.width))
        self.luma = ti.field(ti.f32, shape=(self.height, self.width))
        self.depth = ti.field(ti.f32, shape=(self.height, self.width))
        self.flag = ti.field(ti.i32, shape=(self.height, self.width))
        self.out = ti.field(ti.u8, shape=(self.height, self.width, 3))
        self.size_v = ti.Vector(list(np.asarray(surface.size, np.float32)))
        self.n_aa = ti.field(ti.i32, shape=())

    # ------------------------------------------------------------------ sampling
    @ti.func
    def phi_at(self, p):
        g = p / self.surf.dx_v
        for a in ti.static(range(3)):
            g[a] = ti.min(ti.max(g[a], 0.0), self.surf.n_v[a] - 1 - 1e-4)
        i = ti.cast(ti.floor(g), ti.i32)
        f = g - i
        c00 = self.surf.phi[i] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 0, 0])] * f[0]
        c10 = self.surf.phi[i + ti.Vector([0, 1, 0])] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 1, 0])] * f[0]
        c01 = self.surf.phi[i + ti.Vector([0, 0, 1])] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 0, 1])] * f[0]
        c11 = self.surf.phi[i + ti.Vector([0, 1, 1])] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 1, 1])] * f[0]
        return (c00 * (1 - f[1]) + c10 * f[1]) * (1 - f[2]) + (c01 * (1 - f[1]) + c11 * f[1]) * f[2]

    @ti.func
    def field(self, p):
        """F(p) > 0 inside the fluid; the surface is F = 0."""
        disp, d, S, a = self.spikes.displacement(p)
        return self.phi_at(p - disp * d) - ISO, a

    # ------------------------------------------------------------------ tracing
    @ti.func
    def box_hit(self, o, d, lo, hi):
        t0 = -1e30
        t1 = 1e30
        for a in ti.static(range(3)):
            inv = 1.0 / d[a] if ti.abs(d[a]) > 1e-12 else 1e12 * (1.0 if d[a] >= 0 else -1.0)
            ta = (lo[a] - o[a]) * inv
            tb = (hi[a] - o[a]) * inv
            t0 = ti.max(t0, ti.min(ta, tb))
            t1 = ti.min(t1, ti.max(ta, tb))
        return t0, t1

    @ti.func
    def march(self, o, d, t0, t1):
        """First t in [t0, t1] with F >= 0 (-1 if none).

        Blocks are walked with a 3-D DDA (Amanatides & Woo): empty ones cost a compare and an
        add. In occupied blocks the step is bounded by the fluid fraction's Lipschitz bound
        (cheap, no pattern) and then by that of F. One loop does search and bisection so
        field() is inlined once (compile time grows with every inlined copy).
        """
        hit = -1.0
        step_min = self.prm[None].step
        lip = self.prm[None].lipschitz
        bsz = self.surf.dx_v * BLOCK
        nb = ti.Vector([self.surf.block_shape[0], self.surf.block_shape[1], self.surf.block_shape[2]])
        p0 = o + t0 * d
        b = ti.min(ti.max(ti.cast(ti.floor(p0 / bsz), ti.i32), 0), nb - 1)
        sgn = ti.Vector([0, 0, 0])
        tmax = ti.Vector([1e30, 1e30, 1e30])
        tdel = ti.Vector([1e30, 1e30, 1e30])
        for a in ti.static(range(3)):
            if d[a] > 1e-12:
                sgn[a] = 1
                tmax[a] = ((b[a] + 1) * bsz[a] - o[a]) / d[a]
                tdel[a] = bsz[a] / d[a]
            elif d[a] < -1e-12:
                sgn[a] = -1
                tmax[a] = (b[a] * bsz[a] - o[a]) / d[a]
                tdel[a] = -bsz[a] / d[a]
        t = t0
        t_prev = t0
        first = 1
        mode = 0  # 0: search, 1: bisection between ta (outside) and tb (inside)
        ta = 0.0
        tb = 0.0
        fa = 0.0  # F at t_prev (0: not sampled there, e.g. the face of a skipped block)
        fb = 0.0
        side = 0
        nbis = 0
        slope = 1.0
        at_exit = 0
        while True:
            tq = t
            if mode == 0:
                if t > t1 or (t == t1 and at_exit == 0):
                    # a long step may jump past the exit: the exit point itself is sampled once
                    # (else grazing rays miss the fluid's rounded edge against the glass)
                    if at_exit == 1 or t_prev >= t1:
                        break
                    at_exit = 1
                    t = t1
                tq = t
                te = ti.min(tmax[0], ti.min(tmax[1], tmax[2]))
                empty = self.surf.occ[b] == 0
                if at_exit == 1:
                    pass  # the exit sample: no block bookkeeping (the DDA may be past the box)
                elif empty or t >= te:
                    # leave this block: step the DDA to the neighbour across the nearest face
                    if empty:
                        t = ti.max(t, te)
                        t_prev = t
                        fa = 0.0
                        first = 0
                    ax = 0
                    if tmax[1] < tmax[ax]:
                        ax = 1
                    if tmax[2] < tmax[ax]:
                        ax = 2
                    b[ax] += sgn[ax]
                    tmax[ax] += tdel[ax]
                    if b[ax] < 0 or b[ax] >= nb[ax]:
                        if empty or t_prev >= t1:
                            break
                        # left the box from an occupied block: sample the exit point once
                        at_exit = 1
                        t = t1
                    continue
                amax = self.surf.block_amp[b]  # no spike reaching this block is taller
                slope = 1.0 + amax * self.prm[None].slope
            else:
                # Illinois regula falsi (bisection where F at ta is unknown): 3 evaluations
                # reach what 6 bisections did (step / 64) on these smooth brackets
                tq = 0.5 * (ta + tb)
                if fa < 0.0:
                    tq = tb - fb * (tb - ta) / (fb - fa)
            f = 0.0
            if mode == 0 and slope == 1.0:
                f = self.phi_at(o + tq * d) - ISO  # no spikes reach this block: F = phi - 1/2
            else:
                f, _ = self.field(o + tq * d)
            if mode == 0:
                if f >= 0.0:
                    if first == 1:
                        hit = t  # ray enters the box inside the fluid (fluid against the glass)
                        break
                    mode = 1
                    ta = t_prev
                    tb = t
                    fb = f
                else:
                    first = 0
                    t_prev = t
                    fa = f
                    # slope bound of F: spikes reaching this block are <= amax tall and their
                    # flanks rise at most amax k max|grad S| (FrameParams.slope = 1.2 k max|grad S|)
                    # (where spikes are, the smallest step is a fixed fraction of the wavelength)
                    smin = step_min if slope == 1.0 else self.prm[None].step_spike
                    t += ti.max(smin, -f * lip / slope)
            else:
                if f >= 0.0:
                    tb = tq
                    fb = f
                    if side == 1:
                        fa *= 0.5
                    side = 1
                else:
                    ta = tq
                    fa = f
                    if side == -1:
                        fb *= 0.5
                    side = -1
                nbis += 1
                if nbis == REFINE or tb - ta < 1e-7:
                    hit = tb
                    if fa < 0.0:
                        hit = tb - fb * (tb - ta) / (fb - fa)  # the root of the last bracket's chord
                    break
        return hit

    @ti.func
    def normal_at(self, p, h):
        # tetrahedral differences: 4 evaluations of F instead of 6 central differences (the
        # gradient up to O(h^2) all the same), looped so field() is inlined once
        g = ti.Vector([0.0, 0.0, 0.0])
        for q in range(4):
            e = ti.Vector([1.0 if (q == 0 or q == 3) else -1.0,
                           1.0 if (q == 2 or q == 3) else -1.0,
                           1.0 if (q == 1 or q == 3) else -1.0])
            v, _ = self.field(p + h * e)
            g += v * e
        return (-g).normalized(1e-12)

    @ti.func
    def glass(self, c, p, d, nrm, dist):
        # faint Fresnel reflection on a side wall plus a bright line along the box edges
        cosv = ti.abs(d.dot(nrm))
        fr = studio.fresnel_ti(cosv, studio.GLASS_F0)
        refl = d - 2.0 * d.dot(nrm) * nrm
        c = c * (1.0 - fr) + fr * studio.environment(refl, self.prm[None].key)
        w = self.prm[None].edge * dist
        near = 0
        for a in ti.static(range(3)):
            if ti.min(ti.abs(p[a]), ti.abs(p[a] - self.size_v[a])) < w:
                near += 1
        if near >= 2:
            c = c * 0.55 + ti.Vector([0.95, 0.96, 1.0]) * 0.45
        return c

    @ti.func
    def face_normal(self, p):
        # side face of the box nearest to p (x or y walls)
        n = ti.Vector([-1.0, 0.0, 0.0])
        dmin = ti.abs(p[0])
        if ti.abs(p[0] - self.size_v[0]) < dmin:
            dmin = ti.abs(p[0] - self.size_v[0])
            n = ti.Vector([1.0, 0.0, 0.0])
        if ti.abs(p[1]) < dmin:
            dmin = ti.abs(p[1])
            n = ti.Vector([0.0, -1.0, 0.0])
        if ti.abs(p[1] - self.size_v[1]) < dmin:
            dmin = ti.abs(p[1] - self.size_v[1])
            n = ti.Vector([0.0, 1.0, 0.0])
        return n, dmin

    @ti.func
    def trace(self, o, d):
        """(colour, distance to the fluid or -1)."""
        key = self.prm[None].key
        zero = ti.Vector([0.0, 0.0, 0.0])
        c = studio.backdrop(d)
        if d[2] < 0.0:
            tf = -o[2] / d[2]
            c = studio.stage_floor(o + tf * d, self.size_v)
        t0, t1 = self.box_hit(o, d, zero, self.size_v)
        hit = -1.0
        if t1 > ti.max(t0, 0.0):
            t0 = ti.max(t0, 0.0)
            hit = self.march(o, d, t0, t1)
            if hit >= 0.0:
                p = o + hit * d
                n = self.normal_at(p, 0.5 * self.surf.dx_v.min())
                nf, dwall = self.face_normal(p)
                if hit <= t0 + 1e-9 or dwall < 1e-6:
                    n = nf  # flat fluid face against the glass
                disp, dd, S, amp = self.spikes.displacement(p)
                # valleys between spikes see the neighbouring (black) spikes, not the room
                # (faded in with the height so the edge of the spiked region leaves no seam)
                valley = 0.45 * (1.0 - ti.sqrt(S)) * ti.min(amp * self.prm[None].k * 0.125, 1.0)
                c = studio.black_dielectric(d, n, key, valley)
            else:
                # no fluid: floor inside the box (already in c unless looking through the back wall)
                pe = o + t1 * d
                if pe[2] > 1e-6 * self.size_v[2] and t1 > 0.0:
                    nb, dwb = self.face_normal(pe)
                    if dwb < 1e-6 * self.size_v.max() + 1e-9:
                        c = self.glass(c, pe, d, nb, t1)
            pf = o + t0 * d
            nf0, dw0 = self.face_normal(pf)
            if dw0 < 1e-6 * self.size_v.max() + 1e-9 and pf[2] > 0.0:
                c = self.glass(c, pf, d, nf0, t0)
        return c, hit

    @ti.func
    def camera_ray(self, px, py):
        cam = self.prm[None]
        sx = (2.0 * px / self.width - 1.0) * cam.tan_half * cam.aspect
        sy = (1.0 - 2.0 * py / self.height) * cam.tan_half
        return cam.cam_pos, (cam.cam_fw + sx * cam.cam_rt + sy * cam.cam_up).normalized()

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _shade(self, refine: ti.i32):
        # refine 0: one sample at the pixel centre; 1: flagged pixels get AA_SAMPLES more on a
        # rotated grid, averaged with the centre sample. One kernel so trace() is compiled once.
        for y, x in self.img:
            nq = 1
            if refine == 1:
                nq = AA_SAMPLES if self.flag[y, x] == 1 else 0
            c = ti.Vector([0.0, 0.0, 0.0])
            for q in range(nq):
                ox = 0.0
                oy = 0.0
                if refine == 1:
                    # 2 samples: the diagonal pair (+-1/4, -+1/4)... of the 4-sample rotated grid
                    ox = 0.375 if q == 0 else (-0.375 if q == 1 else (-0.125 if q == 2 else 0.125))
                    oy = 0.125 if q == 0 else (-0.125 if q == 1 else (0.375 if q == 2 else -0.375))
                o, d = self.camera_ray(x + 0.5 + ox, y + 0.5 + oy)
                cq, tq = self.trace(o, d)
                c += cq
                if refine == 0:
                    self.depth[y, x] = tq
            if refine == 0:
                self.img[y, x] = c
                # display-space luma of the toned sample (what the edge flags compare)
                lum = (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]) * self.prm[None].exposure
                self.luma[y, x] = studio.srgb_ti(studio.filmic_ti(lum))
            elif nq > 0:
                self.img[y, x] = (self.img[y, x] + c) / (1.0 + nq)

    @ti.kernel
    def _flag(self, threshold: ti.f32, depth_jump: ti.f32):
        # supersample where the image has an edge: the fluid's silhouette or a spike in front
        # of the surface behind it (depth jump, or fluid next to no fluid), or a strong
        # brightness step (glass edges). Smooth highlights on a continuous surface are left
        # alone: they are not aliased and would cost the most expensive rays twice.
        self.n_aa[None] = 0
        for y, x in self.luma:
            m = self.luma[y, x]
            t = self.depth[y, x]
            diff = 0.0
            edge = 0
            for q in range(4):
                yy = ti.min(ti.max(y + (q == 0) - (q == 1), 0), self.height - 1)
                xx = ti.min(ti.max(x + (q == 2) - (q == 3), 0), self.width - 1)
                diff = ti.max(diff, ti.abs(self.luma[yy, xx] - m))
                tn = self.depth[yy, xx]
                if (tn < 0.0) != (t < 0.0):
                    edge = 1
                elif t > 0.0 and ti.abs(tn - t) > depth_jump * t:
                    edge = 1
            f = 1 if (diff > threshold or edge == 1) else 0
            self.flag[y, x] = f
            if f == 1:
                ti.atomic_add(self.n_aa[None], 1)

    @ti.kernel
    def _tonemap(self):
        # exposure, the filmic curve per channel, sRGB (studio.filmic, studio.srgb_encode)
        for y, x in self.img:
            c = self.img[y, x] * self.prm[None].exposure
            for a in ti.static(range(3)):
                v = studio.srgb_ti(studio.filmic_ti(c[a]))
                self.out[y, x, a] = ti.cast(ti.min(v * 255.0 + 0.5, 255.0), ti.u8)

    @ti.kernel
    def _field_at(self, pts: ti.types.ndarray(dtype=ti.math.vec3, ndim=1), out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for i in range(pts.shape[0]):
            f, _ = self.field(pts[i])
            out[i] = f

    def field_at(self, points) -> np.ndarray:
        """F at points (n, 3) (m): > 0 inside the fluid, including the spikes (for tests/tools)."""
        pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        out = np.zeros(len(pts), np.float32)
        self._field_at(pts, out)
        return out

    # ------------------------------------------------------------------ python API
    @ti.kernel
    def _set_params(self, prm: FrameParams):
        self.prm[None] = prm

    def set_params(self, prm):
        """This frame's :data:`FrameParams` (one kernel call)."""
        self._set_params(prm)

    def render(self, aa: bool = True, aa_threshold: float = 0.25, depth_jump: float = 0.02):
        self._shade(0)
        n_aa = 0
        if aa:
            self._flag(aa_threshold, depth_jump)
            n_aa = int(self.n_aa[None])
            if n_aa > 0:
                self._shade(1)
        self._tonemap()
        return n_aa
