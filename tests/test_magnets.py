"""External magnet fields: closed forms against each other, against independent references
(Biot-Savart quadrature, finite differences, the notes' on-axis bar/dipole ratio) and the
Taichi twins against the numpy closed forms."""
import math

import numpy as np
import pytest

from ferro_art.engine import magnets as mg
from ferro_art.scene.animation import MagnetState

pytestmark = pytest.mark.gpu  # small scenes: also in the --arch vulkan CI subset (tests/README.md)


def _shell_points(n, r_lo, r_hi, centre=(0, 0, 0), seed=0):
    """Random points at distance r_lo..r_hi from centre (away from the sources)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.asarray(centre) + u * rng.uniform(r_lo, r_hi, size=(n, 1))


def _rel(a, b, axis=1):
    return np.linalg.norm(a - b, axis=axis) / np.linalg.norm(b, axis=axis)


DIPOLE = MagnetState("dipole", (0.01, -0.02, 0.005), (0.0, 0.6, 0.8), 2.5, length=0.02)
BAR = MagnetState("bar", (0.0, 0.0, -0.04), (0.0, 0.0, 1.0), 5.0, length=0.02)
COIL = MagnetState("coil", (0.0, 0.01, 0.0), (1.0, 0.0, 0.0), 3.0, radius=0.015, turns=20)


@pytest.fixture(scope="module")
def magnet_set():
    return mg.MagnetSet(4)


def test_dipole_field_closed_form_on_axis_and_equator():
    # H = 2m/(4 pi r^3) on the axis, -m/(4 pi r^3) on the equator: the textbook values
    m, r = 3.0, 0.05
    h = mg.dipole_field([[0, 0, r], [r, 0, 0]], (0, 0, 0), (0, 0, m))
    assert h[0] == pytest.approx([0, 0, 2 * m / (4 * math.pi * r**3)], rel=1e-12)
    assert h[1] == pytest.approx([0, 0, -m / (4 * math.pi * r**3)], rel=1e-12)


@pytest.mark.parametrize("state", [DIPOLE, BAR, COIL], ids=lambda s: s.type)
def test_taichi_field_and_gradient_match_numpy(magnet_set, state):
    # float32 Taichi vs float64 numpy at points 2..6 cm away from every source:
    # field rel. error < 1e-4 (f32 rounding ~1e-6); gradient < 1e-4 analytic, < 2e-3 for the
    # coil whose f32 gradient is a finite difference (step 1e-2: truncation ~1e-4)
    x = _shell_points(64, 0.02 + 0.5 * state.length, 0.06, state.position, seed=1)
    magnet_set.update([state])
    h_ti = magnet_set.field_at(x)
    h_np = mg.external_field([state], x)
    assert _rel(h_ti, h_np).max() < 1e-4
    g_ti = magnet_set.gradient_at(x)
    g_np = mg.external_field_gradient([state], x)
    tol = 2e-3 if state.type == "coil" else 1e-4
    assert _rel(g_ti, g_np, axis=(1, 2)).max() < tol


@pytest.mark.parametrize("state", [DIPOLE, BAR, COIL], ids=lambda s: s.type)
def test_gradient_matches_finite_differences_and_is_curl_and_div_free(state):
    # the analytic gradient against central differences of the field (float64, step 1e-6 m:
    # error ~ (1e-6/0.02)^2 ~ 1e-8); outside sources H = -grad(phi), so grad H is symmetric
    # (curl H = 0) and traceless (div H = 0 since div B = 0 and B = mu0 H there)
    x = _shell_points(32, 0.02 + 0.5 * state.length, 0.06, state.position, seed=2)
    g = mg.external_field_gradient([state], x)
    step = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = step
        fd = (mg.external_field([state], x + e) - mg.external_field([state], x - e)) / (2 * step)
        scale = np.linalg.norm(g, axis=(1, 2))
        assert (np.linalg.norm(g[:, :, j] - fd, axis=1) / scale).max() < 1e-5
    scale = np.linalg.norm(g, axis=(1, 2))
    assert (np.abs(np.trace(g, axis1=1, axis2=2)) / scale).max() < 1e-5
    assert (np.linalg.norm(g - g.transpose(0, 2, 1), axis=(1, 2)) / scale).max() < 1e-5


def test_bar_on_axis_ratio_to_dipole_matches_notes():
    # docs/physics.md §4.3: on the axis the two-charge field exceeds the dipole by
    # 1/(1 - L^2/(4 z^2))^2 (+78 % at z = L, +14 % at 2L, +2 % at 5L); an exact identity, so
    # tolerance 1e-9
    q, L = 5.0, 0.02
    for zl, pct in ((1.0, 0.78), (2.0, 0.14), (5.0, 0.02)):
        x = np.array([[0.0, 0.0, zl * L]])
        hb = mg.bar_field(x, (0, 0, 0), (0, 0, 1), q, L, core_radius=0.0)
        hd = mg.dipole_field(x, (0, 0, 0), (0, 0, q * L))
        ratio = hb[0, 2] / hd[0, 2]
        assert ratio == pytest.approx(1.0 / (1.0 - 1.0 / (4 * zl * zl)) ** 2, rel=1e-9)
        assert ratio - 1 == pytest.approx(pct, abs=0.01)


def test_bar_far_field_tends_to_dipole_as_L_over_r_squared():
    # eq. 4: m = q_m d. The two-charge field minus the dipole is the octupole-order term,
    # relative size ~ (L/r)^2: bounded by 1.0 (L/r)^2 and shrinking 64x from r = 5L to 40L
    # (within a factor 2, since the random directions differ)
    q, L = 5.0, 0.02
    u = np.array([0.3, -0.4, 0.866])
    u /= np.linalg.norm(u)
    errs = []
    for rl in (5.0, 10.0, 20.0, 40.0):
        x = _shell_points(50, rl * L, rl * L, seed=3)
        hb = mg.bar_field(x, (0, 0, 0), u, q, L)
        hd = mg.dipole_field(x, (0, 0, 0), q * L * u)
        e = _rel(hb, hd).max()
        assert e < 1.0 * (1 / rl) ** 2
        errs.append(e)
    assert 32 < errs[0] / errs[-1] < 128


def test_coil_on_axis_closed_form():
    # H_z = N I R^2 / (2 (R^2 + z^2)^1.5) exactly on the axis (float64 closed form vs AGM)
    i, r, nt = 2.0, 0.01, 7
    z = np.linspace(-0.05, 0.05, 11)
    x = np.c_[np.zeros_like(z), np.zeros_like(z), z]
    h = mg.coil_field(x, (0, 0, 0), (0, 0, 1), i, r, nt)
    expect = nt * i * r**2 / (2 * (r**2 + z**2) ** 1.5)
    assert np.allclose(h[:, 2], expect, rtol=1e-12)
    assert np.abs(h[:, :2]).max() == 0.0


def test_coil_off_axis_matches_biot_savart_quadrature():
    # an independent reference: the loop cut into 20000 straight segments (midpoint rule,
    # error ~ (2 pi/20000)^2 ~ 1e-7 away from the wire), H = I/(4 pi) sum dl x r / r^3
    i, a, nt = 1.5, 0.01, 3
    x = np.array([[0.004, 0.0, 0.002], [0.012, 0.003, -0.004], [0.0, 0.02, 0.01], [0.0095, 0.0, 0.0015]])
    phi = np.linspace(0.0, 2 * np.pi, 20001)
    p = np.c_[a * np.cos(phi), a * np.sin(phi), np.zeros_like(phi)]
    mid, dl = 0.5 * (p[1:] + p[:-1]), p[1:] - p[:-1]
    for xi, h in zip(x, mg.coil_field(x, (0, 0, 0), (0, 0, 1), i, a, nt, core_radius=1e-6)):
        r = xi - mid
        bs = nt * i / (4 * np.pi) * np.sum(np.cross(dl, r) / np.linalg.norm(r, axis=1)[:, None] ** 3, axis=0)
        assert np.linalg.norm(h - bs) / np.linalg.norm(bs) < 1e-5


def test_coil_far_field_is_dipole_of_moment_NIpiR2():
    i, a, nt = 2.0, 0.01, 10
    u = np.array([0.0, 0.6, 0.8])
    for rl, tol in ((20.0, 4e-3), (80.0, 3e-4)):  # next multipole ~ (R/r)^2: 2.5e-3, 1.6e-4
        x = _shell_points(40, rl * a, rl * a, seed=4)
        hc = mg.coil_field(x, (0, 0, 0), u, i, a, nt)
        hd = mg.dipole_field(x, (0, 0, 0), nt * i * math.pi * a * a * u)
        assert _rel(hc, hd).max() < tol


def test_external_field_sums_active_magnets_and_skips_off(magnet_set):
    off = MagnetState("bar", (0.0, 0.0, 0.0), (0, 0, 1), 100.0, on=False)
    x = _shell_points(20, 0.05, 0.08, seed=5)
    total = mg.external_field([DIPOLE, BAR, COIL, off], x)
    parts = sum(mg.external_field([s], x) for s in (DIPOLE, BAR, COIL))
    assert np.allclose(total, parts, rtol=1e-13, atol=0)
    magnet_set.update([DIPOLE, BAR, COIL, off])
    assert magnet_set.count[None] == 3
    assert _rel(magnet_set.field_at(x), total).max() < 1e-4
    # same compiled kernel, new values: the field follows a doubled strength exactly
    from dataclasses import replace

    magnet_set.update([replace(DIPOLE, strength=2 * DIPOLE.strength)])
    assert _rel(magnet_set.field_at(x), 2 * mg.external_field([DIPOLE], x)).max() < 1e-4


def test_fields_finite_at_the_sources(magnet_set):
    # "magnet touching the wall": evaluate exactly at the poles, the dipole centre, the wire
    pn = np.asarray(BAR.position) + 0.5 * BAR.length * np.asarray(BAR.direction)
    wire = np.asarray(COIL.position) + np.array([0.0, COIL.radius, 0.0])
    pts = np.array([pn, BAR.position, DIPOLE.position, wire, COIL.position])
    for st in (DIPOLE, BAR, COIL):
        h = mg.external_field([st], pts)
        g = mg.external_field_gradient([st], pts)
        assert np.all(np.isfinite(h)) and np.all(np.isfinite(g))
        magnet_set.update([st])
        assert np.all(np.isfinite(magnet_set.field_at(pts))) and np.all(np.isfinite(magnet_set.gradient_at(pts)))
    # inside a pole's core the charge field is that of a uniformly charged ball: q r / (4 pi c^3)
    c = mg.core_radius(BAR)
    h = mg.bar_field(pn + [0, 0, 0.5 * c], BAR.position, BAR.direction, BAR.strength, BAR.length, c)
    south = mg.charge_field(pn + [0, 0, 0.5 * c], pn - [0, 0, BAR.length], -BAR.strength, c)
    assert h[0] - south[0] == pytest.approx([0, 0, BAR.strength * 0.5 * c / (4 * math.pi * c**3)], rel=1e-12)


def test_h_external_callable_from_another_kernel(magnet_set):
    # the SPH engine calls magnets.h_external / grad_h_external from its own data-oriented
    # kernels; the values must be those of the numpy closed form
    import taichi as ti

    @ti.data_oriented
    class User:
        def __init__(self, mags, n):
            self.mags = mags
            self.x = ti.Vector.field(3, ti.f32, shape=n)
            self.h = ti.Vector.field(3, ti.f32, shape=n)
            self.div = ti.field(ti.f32, shape=n)

        @ti.kernel
        def run(self):
            for p in self.x:
                self.h[p] = self.mags.h_external(self.x[p])
                g = self.mags.grad_h_external(self.x[p])
                self.div[p] = g[0, 0] + g[1, 1] + g[2, 2]

    x = _shell_points(16, 0.03, 0.05, seed=7)
    magnet_set.update([BAR, DIPOLE])
    u = User(magnet_set, len(x))
    u.x.from_numpy(x.astype(np.float32))
    u.run()
    assert _rel(u.h.to_numpy(), mg.external_field([BAR, DIPOLE], x)).max() < 1e-4
    scale = np.linalg.norm(mg.external_field_gradient([BAR, DIPOLE], x), axis=(1, 2))
    assert (np.abs(u.div.to_numpy()) / scale).max() < 1e-4
