"""Closed forms of ferro_art.spikes: onset values, planforms, spacing law, spike state, volume."""
import math

import numpy as np
import pytest

from ferro_art import spikes as sp

pytestmark = pytest.mark.gpu  # small scenes: also in the --arch vulkan CI subset (tests/README.md)

# docs/physics.md §7.2: water-based fluid rho 1200, sigma 0.025, chi 1 (air above)
RHO, RHO_AIR, SIGMA, CHI, G = 1200.0, 1.2, 0.025, 1.0, 9.81


def _local_maxima(z):
    """Interior grid points strictly greater than their 8 neighbours."""
    c = z[1:-1, 1:-1]
    m = np.ones_like(c, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                m &= c > z[1 + di : z.shape[0] - 1 + di, 1 + dj : z.shape[1] - 1 + dj]
    i, j = np.nonzero(m)
    return i + 1, j + 1


def test_hexagonal_nearest_peak_spacing():
    # eq. 14 maxima form a triangular lattice with nearest distance 4 pi / (sqrt3 k)
    k = 700.0  # 1/m, about k_c
    h = 2e-5  # grid step: l = 10.4 mm -> 0.2 % resolution, refined below to < 0.1 %
    x = np.arange(0.0, 0.05, h)
    X, Y = np.meshgrid(x, x, indexing="ij")
    z = sp.hexagonal_height(X, Y, k, 1.0)
    i, j = _local_maxima(z)
    # sub-grid peak position by parabolic fit in each direction
    def refine(a, b, axis):
        zm = z[a - (axis == 0), b - (axis == 1)]
        z0 = z[a, b]
        zp = z[a + (axis == 0), b + (axis == 1)]
        return 0.5 * (zm - zp) / (zm - 2 * z0 + zp)
    px = x[i] + h * refine(i, j, 0)
    py = x[j] + h * refine(i, j, 1)
    assert np.allclose(z[i, j], 3.0, atol=1e-3)  # every maximum is a full peak (3 c0)
    pts = np.stack([px, py], 1)
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    nearest = d.min(axis=1)
    expected = 4.0 * math.pi / (math.sqrt(3.0) * k)
    assert len(pts) > 20
    # tolerance 1 % (the brief); sub-grid fit makes it much tighter in practice
    assert np.all(np.abs(nearest / expected - 1.0) < 0.01)
    # each interior peak has six nearest neighbours at that distance
    interior = (px > 0.012) & (px < 0.038) & (py > 0.012) & (py < 0.038)
    counts = (np.abs(d[interior] / expected - 1.0) < 0.01).sum(axis=1)
    assert np.all(counts == 6)


def _fft_peaks(z, n_peaks):
    F = np.abs(np.fft.fft2(z))
    F[0, 0] = 0.0
    flat = np.argsort(F.ravel())[::-1][:n_peaks]
    kx, ky = np.unravel_index(flat, F.shape)
    kx = np.where(kx > F.shape[0] // 2, kx - F.shape[0], kx)
    ky = np.where(ky > F.shape[1] // 2, ky - F.shape[1], ky)
    return F, F.ravel()[flat], kx, ky


def test_hexagonal_six_fold_fft():
    # domain of whole periods: x period 4 pi / (sqrt3 k), y period 4 pi / k -> exact FFT bins
    k = 1.0
    nx, ny = 3 * 64, 64
    Lx, Ly = 3 * 4 * math.pi / math.sqrt(3), 4 * math.pi  # 3 x-periods, 1 y-period
    x = np.arange(nx) * Lx / nx
    y = np.arange(ny) * Ly / ny
    X, Y = np.meshgrid(x, y, indexing="ij")
    z = sp.hexagonal_height(X, Y, k, 1.0)
    F, mags, ix, iy = _fft_peaks(z, 7)
    wx, wy = 2 * math.pi * ix / Lx, 2 * math.pi * iy / Ly
    radius = np.hypot(wx, wy)
    # six peaks of equal magnitude at |k| = k; the seventh is numerically zero
    assert np.allclose(mags[:6], mags[0], rtol=1e-9)
    assert mags[6] < 1e-9 * mags[0]
    assert np.allclose(radius[:6], k, rtol=1e-9)
    ang = np.sort(np.degrees(np.arctan2(wy[:6], wx[:6])) % 360.0)
    assert np.allclose(np.diff(ang), 60.0, atol=1e-6)


def test_square_four_fold_fft():
    k = 1.0
    n = 128
    L = 3 * 2 * math.pi
    x = np.arange(n) * L / n
    X, Y = np.meshgrid(x, x, indexing="ij")
    z = sp.square_height(X, Y, k, 1.0)
    F, mags, ix, iy = _fft_peaks(z, 5)
    wx, wy = 2 * math.pi * ix / L, 2 * math.pi * iy / L
    assert np.allclose(mags[:4], mags[0], rtol=1e-9)
    assert mags[4] < 1e-9 * mags[0]
    assert np.allclose(np.hypot(wx[:4], wy[:4]), k, rtol=1e-9)
    ang = np.sort(np.degrees(np.arctan2(wy[:4], wx[:4])) % 360.0)
    assert np.allclose(np.diff(ang), 90.0, atol=1e-6)
    # maxima on a square lattice of side 2 pi / k
    assert sp.square_height(0.0, 0.0, k, 1.0) == pytest.approx(2.0)
    assert sp.square_height(2 * math.pi / k, 2 * math.pi / k, k, 1.0) == pytest.approx(2.0)


def test_critical_values_match_notes():
    d_rho = RHO - RHO_AIR
    lam = sp.critical_wavelength(d_rho, G, SIGMA)
    Mc = sp.critical_magnetization(RHO, RHO_AIR, G, SIGMA, CHI)
    Hc = sp.critical_field(RHO, RHO_AIR, G, SIGMA, CHI)
    # docs/physics.md §7.2: lambda_c 9.2 mm, Mc 6.4 kA/m, applied B about 16 mT (2 digits there)
    assert lam == pytest.approx(9.2e-3, rel=0.01)
    assert Mc == pytest.approx(6.4e3, rel=0.01)
    assert sp.MU0 * Hc == pytest.approx(16e-3, rel=0.02)
    assert sp.critical_wavenumber(d_rho, G, SIGMA) == pytest.approx(2 * math.pi / lam, rel=1e-12)
    # the applied-field closed form of docs/physics.md §7.1 (with d_rho)
    Hc2 = 2 * (1 + CHI) * (2 + CHI) * math.sqrt(d_rho * G * SIGMA) / (CHI**2 * sp.MU0)
    assert Hc == pytest.approx(math.sqrt(Hc2), rel=1e-12)
    # the flat-layer relation M = chi H0 / (1 + chi) at onset
    assert Mc == pytest.approx(CHI * Hc / (1 + CHI), rel=1e-12)
    # a stiffer fluid (chi large) needs less magnetization: (1 + 1/r0) decreases with chi
    assert sp.critical_magnetization(RHO, RHO_AIR, G, SIGMA, 5.0) < Mc


def test_spike_wavelength_law():
    lam_c, Mc = 9.2e-3, 6400.0
    assert sp.spike_wavelength(Mc, Mc, lam_c, 0.25) == pytest.approx(lam_c)
    assert sp.spike_wavelength(0.5 * Mc, Mc, lam_c, 0.25) == pytest.approx(lam_c)  # below onset
    assert sp.spike_wavelength(2 * Mc, Mc, lam_c, 0.25) == pytest.approx(lam_c * 2 ** -0.25)
    w = sp.spike_wavelength(np.array([1.0, 1.5, 2.0, 3.0]) * Mc, Mc, lam_c, 0.25)
    assert np.all(np.diff(w) < 0)  # spacing shrinks with field (Fig. 8)
    assert w[-1] > 0.7 * lam_c  # ... modestly


def test_hysteresis_and_growth():
    Mc = 6400.0
    st = sp.SpikeState((1,), Mc, 9.2e-3, beta=0.3, tau=0.0, hysteresis=0.1)
    up = [0.5, 0.95, 1.05, 1.2]
    down = [1.05, 0.95, 0.91, 0.89, 0.5]
    h_up = [st.step(np.array([m * Mc]), 0.1)[0] for m in up]
    assert h_up[0] == 0.0 and h_up[1] == 0.0  # no spikes below Mc
    assert h_up[2] > 0.0 and h_up[3] > h_up[2]  # spikes above, taller with field
    h_down = [st.step(np.array([m * Mc]), 0.1)[0] for m in down]
    assert h_down[1] > 0.0 and h_down[2] > 0.0  # still on between 0.9 Mc and Mc
    assert h_down[3] == 0.0 and h_down[4] == 0.0  # off below (1 - 0.1) Mc
    # onset is a jump: at 0.95 Mc the same field gives spikes or not depending on history
    assert h_up[1] == 0.0 and h_down[1] == pytest.approx(0.3 * 9.2e-3 * 0.95)


def test_update_amplitude_exact_relaxation():
    a = sp.update_amplitude(0.0, 1.0, 0.15, 0.15)
    assert a == pytest.approx(1.0 - math.exp(-1.0), rel=1e-12)
    # two half steps equal one full step (exact exponential, not Euler)
    b = sp.update_amplitude(sp.update_amplitude(0.3, 1.0, 0.05, 0.15), 1.0, 0.05, 0.15)
    assert b == pytest.approx(sp.update_amplitude(0.3, 1.0, 0.1, 0.15), rel=1e-12)
    assert sp.update_amplitude(0.7, 0.0, 0.1, 0.0) == 0.0  # tau = 0: immediate


def test_height_convention_and_eq15():
    lam_c, Mc, Hc = 9.2e-3, 6400.0, 12800.0
    # peak-to-trough height beta lambda_c M / Mc, capped at one wavelength
    assert sp.spike_height(Mc, Mc, lam_c, 0.3) == pytest.approx(0.3 * lam_c)
    assert sp.spike_height(10 * Mc, Mc, lam_c, 0.3) == pytest.approx(lam_c)
    # the eq.-15 C0 = beta' H reproduces that height with the raw eq.-14 range 4.5 C0
    bp = sp.eq15_coefficient(0.3, lam_c, Hc)
    x = np.linspace(0, 0.03, 601)
    X, Y = np.meshgrid(x, x, indexing="ij")
    z = sp.hexagonal_height(X, Y, 700.0, bp * 1.2 * Hc)
    assert z.max() - z.min() == pytest.approx(0.3 * lam_c * 1.2, rel=2e-3)


def test_profile_sharpens_but_keeps_range():
    s = np.linspace(0, 1, 101)
    S = sp.spike_profile(s, 1.5)
    assert S[0] == 0.0 and S[-1] == 1.0 and np.all(np.diff(S) >= 0)
    # cone tip: near s = 1 (r^2 away from the peak) S falls linearly in r, not quadratically
    r = np.array([1e-3, 2e-3])
    drop = 1.0 - sp.spike_profile(1.0 - r**2, 1.0)
    assert drop[1] / drop[0] == pytest.approx(2.0, rel=1e-6)


def test_zero_mean_displacement_keeps_volume():
    # constant height over whole periods: mean displacement 0 (profile_mean subtracted)
    k = 1.0
    n = 256
    Lx, Ly = 4 * math.pi / math.sqrt(3), 4 * math.pi
    u = (np.arange(n) + 0.5) / n
    X, Y = np.meshgrid(u * Lx, u * Ly, indexing="ij")
    for w in (0.0, 1.0):
        disp = sp.spike_displacement(X * (1.0 if w == 0 else 2 * math.pi / Lx),
                                     Y * (1.0 if w == 0 else 2 * math.pi / Ly), k, 1.0, w_square=w)
        assert abs(disp.mean()) < 1e-6

    # a spiked disc on the brief's pool (0.05 x 0.05 x 0.009 m): field of a dipole below
    # the centre, hysteresis threshold, spikes up to one wavelength tall
    lam_c, Mc = 9.16e-3, 6400.0
    k = 2 * math.pi / lam_c
    h = 2.5e-4
    x = np.arange(0, 0.05, h) + h / 2
    X, Y = np.meshgrid(x, x, indexing="ij")
    r2 = (X - 0.025) ** 2 + (Y - 0.025) ** 2
    zc = 0.021  # magnet depth below the surface
    M = 3.0 * Mc * (zc**2 / (zc**2 + r2)) ** 2.5  # falls off like the axial dipole field
    on = sp.hysteresis_on(np.zeros_like(M, bool), M, Mc, 0.1)
    height = np.where(on, sp.spike_height(M, Mc, lam_c, 0.3), 0.0)
    disp = sp.spike_displacement(X - 0.025, Y - 0.025, k, height)
    pool_volume = 0.05 * 0.05 * 0.009
    dv = disp.sum() * h * h
    assert abs(dv) / pool_volume < 0.01
    # without the mean subtraction the same spikes add about 2 % (measured 2.0 %, corrected
    # -0.07 %): the correction is what keeps the change under 1 %
    raw = height * sp.spike_profile(sp.normalised_hexagonal(X - 0.025, Y - 0.025, k))
    assert raw.sum() * h * h / pool_volume > 0.015
    assert abs(dv) < 0.1 * raw.sum() * h * h


def test_pattern_coordinates_invariant_along_direction():
    # (u, v) do not change along the mean direction n: a point b of a flat surface normal to n
    # moves to b + h n exactly, and the lattice is the same at any height (the mound)
    rng = np.random.default_rng(1)
    d = np.array([np.sin(0.5), 0.0, np.cos(0.5)])  # 29 deg from vertical
    b = rng.uniform(0, 0.05, (50, 3))
    b[:, 2] = 0.009
    u0, v0 = sp.pattern_coordinates(b, (0.025, 0.025, 0.009), d)
    u1, v1 = sp.pattern_coordinates(b + 0.004 * d, (0.025, 0.025, 0.009), d)
    assert np.allclose(u0, u1, atol=1e-12) and np.allclose(v0, v1, atol=1e-12)
    # vertical motion does change them (the test can fail if n were ignored)
    u2, _ = sp.pattern_coordinates(b + [0, 0, 0.004], (0.025, 0.025, 0.009), d)
    assert np.max(np.abs(u2 - u0)) > 1e-3
    # lateral distances are metres on the plane: two points 5 mm apart along e1 are 5 mm apart
    e1, _ = sp.planform_axes(d)
    ua, _ = sp.pattern_coordinates([b[0], b[0] + 0.005 * e1], (0.025, 0.025, 0.009), d)
    assert ua[1] - ua[0] == pytest.approx(0.005)
    # lean: full deviation at lean = 1, none at 0
    e = sp.lean_direction([[0.0, 0.0, 1.0]], [0.6, 0.0, 0.8], 0.0)
    assert np.allclose(e[0], [0.6, 0.0, 0.8])
