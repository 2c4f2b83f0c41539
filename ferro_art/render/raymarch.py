"""Ray marcher and shading: black glossy ferrofluid in a glass box on a studio floor (Taichi).

Surface: ``F(p) = phi(p - h(p) d(p)) - 1/2`` where ``phi`` is the fluid fraction grid
(``surface.py``), ``d`` the outward spike direction and ``h`` the zero-mean procedural spike
displacement (``ferro_art.spikes``: eq. 14 hexagons or the eq.-13 square pattern, sharpened to
cones). The pattern coordinates (u, v) are those of p carried along ``d`` onto the plane normal
to the mean spike direction, so they do not change along ``d`` and a point b of the flat
surface goes exactly to ``b + h d``: spikes stand along the field (paper section 3.3).

March: blocks of 4^3 cells are walked with a 3-D DDA and empty ones (``SurfaceGrid.occ``)
skipped; inside occupied blocks the step is the larger of ``march_step`` cells (a fixed
fraction of the wavelength where spikes are) and the safe distance from the Lipschitz bound of
``F`` (a Gaussian-smoothed fraction has |grad phi| <= 1 / (sigma sqrt(2 pi)); spikes multiply
it by at most 1 + slope); the first sign change is refined by bisection, the normal taken by
tetrahedral differences.

Shading (the paper renders specular reflection only; real ferrofluid is black): Schlick
Fresnel reflection of a procedural studio (dim walls, a soft-box on the key light and a fill
soft-box), a sharp highlight of the key light, a trace of brown diffuse, and occlusion in the
spike valleys. Pixels on an edge (silhouette, a spike in front of the surface behind it, or a
strong brightness step) get 2 more rotated-grid samples.
"""
import math

import numpy as np
import taichi as ti

from ..spikes import LEAN
from .surface import BLOCK, ISO

# parameter slots of RayMarcher.prm (one small field, written once per frame)
P_CAM = 0  # position 0-2, forward 3-5, right 6-8, up 9-11, tan_half 12, aspect 13
P_LIGHT = 14  # 14-16 unit vector towards the key light
P_EXPOSURE = 17
P_STEP = 18  # smallest march step (m)
P_LIPSCHITZ = 19  # safe step per unit of -F (m)
P_SPIKES = 20  # 1: spikes active
P_K = 21
P_ORIGIN = 22  # 22-24
P_MEAN_HEX = 25
P_MEAN_SQ = 26
P_SHARP = 27
P_SQ_ABOVE = 28
P_SQ_BAND = 29
P_PATTERN = 30  # 0 auto, 1 hexagonal, 2 square
P_EDGE = 31  # glass edge half-width per unit distance (m/m)
P_AA = 32  # 1: adaptive supersampling on (informational; RayMarcher.render(aa=...) decides)
P_SLOPE = 34  # spike slope per unit height: 1.2 k max|grad S|
P_E1 = 35  # 35-37 planform axes, normal to the mean spike direction
P_E2 = 38  # 38-40
P_NDIR = 41  # 41-43 mean spike direction
P_STEP_SPIKE = 44  # smallest march step where spikes are (m)
P_LIP0 = 33  # safe step per unit of -(phi - 1/2) without spikes (m)
N_PRM = 48

SQRT3 = math.sqrt(3.0)
AA_SAMPLES = 2  # extra samples at high-contrast pixels (4: the full rotated grid; 2: half the cost)
FRESNEL_F0 = 0.05  # oil-based carrier, n ~ 1.55
GLASS_F0 = 0.04


@ti.data_oriented
class RayMarcher:
    def __init__(self, surface, spike_grid, width: int, height: int):
        self.surf = surface
        self.sg = spike_grid
        self.width, self.height = int(width), int(height)
        self.prm = ti.field(ti.f32, shape=N_PRM)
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
    def coarse_coords(self, p):
        g = p / self.sg.dxc_v
        for a in ti.static(range(3)):
            g[a] = ti.min(ti.max(g[a], 0.0), self.sg.n_v[a] - 1 - 1e-4)
        i = ti.cast(ti.floor(g), ti.i32)
        return i, g - i

    @ti.func
    def coarse_lerp(self, fld: ti.template(), i, f):
        r = fld[i] * 0.0
        for c in ti.static(ti.ndrange(2, 2, 2)):
            w = 1.0
            for a in ti.static(range(3)):
                w *= f[a] if c[a] == 1 else 1.0 - f[a]
            r += w * fld[i + ti.Vector(c)]
        return r

    @ti.func
    def shaped(self, s):
        # spikes.spike_profile with q = 1.5 (t sqrt t is cheaper than pow)
        t = 1.0 - ti.sqrt(ti.max(1.0 - ti.min(ti.max(s, 0.0), 1.0), 0.0))
        return t * ti.sqrt(t)

    @ti.func
    def spike_disp(self, p):
        """(displacement along d, d, shaped profile S in [0, 1], height a) at p; 0 where no spikes."""
        disp = 0.0
        d = ti.Vector([0.0, 0.0, 1.0])
        S = 0.5
        a = 0.0
        if self.prm[P_SPIKES] > 0.5:
            i, f = self.coarse_coords(p)
            hd = self.coarse_lerp(self.sg.height_dir, i, f)
            a = hd[0]
            if a > 1e-7:
                d = ti.Vector([hd[1], hd[2], hd[3]]).normalized(1e-12)
                rel = p - ti.Vector([self.prm[P_ORIGIN], self.prm[P_ORIGIN + 1], self.prm[P_ORIGIN + 2]])
                # pattern coordinates: p is carried along the local direction d onto the plane
                # through the origin normal to the mean spike direction n; (u, v) are its
                # coordinates there. They do not change along d, so the flat surface point b goes
                # exactly to b + h(u, v) d: spikes stand (and lean) along the local field, on one
                # lattice over the whole region (spikes.pattern_coordinates is the numpy twin)
                n = ti.Vector([self.prm[P_NDIR], self.prm[P_NDIR + 1], self.prm[P_NDIR + 2]])
                # lean: only LEAN of the local deviation from n is followed; the full deviation of
                # a small magnet's diverging field (50 deg at the rim) shears the outer cones into
                # fins (spikes.LEAN)
                d = (n + LEAN * (d - n)).normalized(1e-12)
                dn = ti.max(d.dot(n), 0.3)  # fields within 73 deg of n; beyond, clamped
                pp = rel - (rel.dot(n) / dn) * d
                e1 = ti.Vector([self.prm[P_E1], self.prm[P_E1 + 1], self.prm[P_E1 + 2]])
                e2 = ti.Vector([self.prm[P_E2], self.prm[P_E2 + 1], self.prm[P_E2 + 2]])
                u = pp.dot(e1)
                v = pp.dot(e2)
                k = self.prm[P_K]
                mode = self.prm[P_PATTERN]
                w = 0.0
                if mode > 1.5:
                    w = 1.0
                elif mode < 0.5:  # spikes.square_weight (smoothstep across square_above)
                    ratio = self.coarse_lerp(self.sg.ratio, i, f)
                    above = self.prm[P_SQ_ABOVE]
                    band = self.prm[P_SQ_BAND]
                    t = ti.min(ti.max((ratio - above * (1.0 - band)) / (2.0 * band * above), 0.0), 1.0)
                    w = t * t * (3.0 - 2.0 * t)
                s_hex = 0.0
                s_sq = 0.0
                if w < 1.0:
                    # eq. 14 normalised to [0, 1] (spikes.normalised_hexagonal), with
                    # cos(A + B) + cos(A - B) = 2 cos A cos B and cos 2B = 2 cos^2 B - 1
                    cb = ti.cos(0.5 * k * v)
                    fh = 2.0 * ti.cos(0.5 * SQRT3 * k * u) * cb + 2.0 * cb * cb - 1.0
                    s_hex = self.shaped((fh + 1.5) / 4.5)
                if w > 0.0:
                    s_sq = self.shaped((ti.cos(k * u) + ti.cos(k * v) + 2.0) * 0.25)
                S = (1.0 - w) * s_hex + w * s_sq
                disp = a * ((1.0 - w) * (s_hex - self.prm[P_MEAN_HEX]) + w * (s_sq - self.prm[P_MEAN_SQ]))
        return disp, d, S, a

    @ti.func
    def field(self, p):
        """F(p) > 0 inside the fluid; the surface is F = 0."""
        disp, d, S, a = self.spike_disp(p)
        return self.phi_at(p - disp * d) - ISO, a

    # ------------------------------------------------------------------ environment
    @ti.func
    def softbox(self, dvec, c, half_w, half_h, power):
        e1 = c.cross(ti.Vector([0.0, 0.0, 1.0])).normalized(1e-12)
        e2 = e1.cross(c)
        r = 0.0
        cz = dvec.dot(c)
        if cz > 0.0:
            a = dvec.dot(e1) / cz
            b = dvec.dot(e2) / cz
            sx = 1.0 - ti.min(ti.max((ti.abs(a) - half_w) / (0.25 * half_w) + 1.0, 0.0), 1.0)
            sy = 1.0 - ti.min(ti.max((ti.abs(b) - half_h) / (0.25 * half_h) + 1.0, 0.0), 1.0)
            r = power * sx * sy
        return r

    @ti.func
    def sky(self, dvec):
        # studio: bright ceiling, grey walls, darker below the horizon
        z = dvec[2]
        c = ti.Vector([0.0, 0.0, 0.0])
        if z >= 0.0:
            # dim studio walls, a little brighter towards the ceiling: the black fluid stays
            # black and the soft-boxes give the gloss
            c = ti.Vector([0.30, 0.31, 0.33]) + (ti.Vector([0.50, 0.51, 0.53]) - ti.Vector([0.30, 0.31, 0.33])) * ti.sqrt(z)
        else:
            c = ti.Vector([0.30, 0.29, 0.28]) * (1.0 + z * 0.5)
        return c

    @ti.func
    def env(self, dvec):
        L = ti.Vector([self.prm[P_LIGHT], self.prm[P_LIGHT + 1], self.prm[P_LIGHT + 2]])
        fill = ti.Vector([-L[0], -L[1], 0.35]).normalized(1e-12)
        c = self.sky(dvec)
        c += ti.Vector([1.0, 0.98, 0.95]) * self.softbox(dvec, L, 0.45, 0.3, 8.0)
        c += ti.Vector([0.85, 0.9, 1.0]) * self.softbox(dvec, fill, 0.7, 0.18, 4.0)
        return c

    @ti.func
    def backdrop(self, dvec):
        # what a ray that misses everything sees: a seamless light-grey studio wall
        z = ti.max(dvec[2], 0.0)
        return ti.Vector([0.80, 0.81, 0.83]) - 0.25 * z

    @ti.func
    def floor_color(self, p):
        # light floor with soft contact shadow around the container's foot
        lx, ly = self.size_v[0], self.size_v[1]
        dx = ti.max(ti.max(-p[0], p[0] - lx), 0.0)
        dy = ti.max(ti.max(-p[1], p[1] - ly), 0.0)
        dist = ti.sqrt(dx * dx + dy * dy)
        occl = 1.0 - 0.45 * ti.exp(-dist / (0.06 * ti.max(lx, ly)))
        r = ti.sqrt(p[0] * p[0] + p[1] * p[1]) / (6.0 * ti.max(lx, ly))
        return ti.Vector([0.74, 0.73, 0.71]) * occl * (1.0 - 0.3 * ti.min(r, 1.0))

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
        step_min = self.prm[P_STEP]
        lip = self.prm[P_LIPSCHITZ]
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
                slope = 1.0 + amax * self.prm[P_SLOPE]
            else:
                tq = 0.5 * (ta + tb)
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
                else:
                    first = 0
                    t_prev = t
                    # slope bound of F: spikes reaching this block are <= amax tall and their
                    # flanks rise at most amax k max|grad S| (P_SLOPE = 1.2 k max|grad S|)
                    # (where spikes are, the smallest step is a fixed fraction of the wavelength)
                    smin = step_min if slope == 1.0 else self.prm[P_STEP_SPIKE]
                    t += ti.max(smin, -f * lip / slope)
            else:
                if f >= 0.0:
                    tb = tq
                else:
                    ta = tq
                nbis += 1
                if nbis == 6:  # bisection error: step / 64
                    hit = tb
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
        fr = GLASS_F0 + (1.0 - GLASS_F0) * ti.pow(1.0 - cosv, 5.0)
        refl = d - 2.0 * d.dot(nrm) * nrm
        c = c * (1.0 - fr) + fr * self.env(refl)
        w = self.prm[P_EDGE] * dist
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
        L = ti.Vector([self.prm[P_LIGHT], self.prm[P_LIGHT + 1], self.prm[P_LIGHT + 2]])
        zero = ti.Vector([0.0, 0.0, 0.0])
        c = self.backdrop(d)
        if d[2] < 0.0:
            tf = -o[2] / d[2]
            c = self.floor_color(o + tf * d)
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
                disp, dd, S, amp = self.spike_disp(p)
                cosv = ti.max(-d.dot(n), 0.0)
                fr = FRESNEL_F0 + (1.0 - FRESNEL_F0) * ti.pow(1.0 - cosv, 5.0)
                refl = d - 2.0 * d.dot(n) * n
                # valleys between spikes see the neighbouring (black) spikes, not the sky
                # (faded in with the height so the edge of the spiked region leaves no seam)
                occl = 1.0 - 0.45 * (1.0 - ti.sqrt(S)) * ti.min(amp * self.prm[P_K] * 0.125, 1.0)
                hv = (L - d).normalized(1e-12)
                spec = ti.pow(ti.max(n.dot(hv), 0.0), 400.0) * 12.0
                diff = ti.max(n.dot(L), 0.0) * ti.Vector([0.012, 0.009, 0.007])
                c = fr * (self.env(refl) * occl + spec) + diff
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
        o = ti.Vector([self.prm[0], self.prm[1], self.prm[2]])
        fw = ti.Vector([self.prm[3], self.prm[4], self.prm[5]])
        rt = ti.Vector([self.prm[6], self.prm[7], self.prm[8]])
        up = ti.Vector([self.prm[9], self.prm[10], self.prm[11]])
        th = self.prm[12]
        aspect = self.prm[13]
        sx = (2.0 * px / self.width - 1.0) * th * aspect
        sy = (1.0 - 2.0 * py / self.height) * th
        return o, (fw + sx * rt + sy * up).normalized()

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
                cc = ti.min(c * self.prm[P_EXPOSURE], 1.0)
                self.luma[y, x] = ti.sqrt(0.3 * cc[0] + 0.59 * cc[1] + 0.11 * cc[2])  # ~display space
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
        # exposure, soft shoulder above 0.8 (soft-box reflections), sRGB-ish gamma
        for y, x in self.img:
            c = self.img[y, x] * self.prm[P_EXPOSURE]
            for a in ti.static(range(3)):
                v = c[a]
                if v > 0.8:
                    v = 0.8 + 0.2 * (1.0 - ti.exp(-(v - 0.8) / 0.2))
                v = ti.pow(ti.max(v, 0.0), 1.0 / 2.2)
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
    def set_params(self, prm: np.ndarray):
        self.prm.from_numpy(prm.astype(np.float32))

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
