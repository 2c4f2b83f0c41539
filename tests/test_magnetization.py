"""All-pairs magnetization: the Taichi product against numpy, the Krylov solve against a dense
direct solve, the demagnetized sphere against the exact 3 H0 / (3 + chi), failure reporting."""
import warnings

import numpy as np
import pytest
import taichi as ti

from ferro_art import magnetics
from ferro_art.engine import magnetization as mz
from ferro_art.engine import magnets as mg
from ferro_art.scene.animation import MagnetState

pytestmark = pytest.mark.gpu  # small scenes: also in the --arch vulkan CI subset (tests/README.md)

S = 1e-3  # particle spacing [m]
V = S**3
H0 = np.array([0.0, 0.0, 1.0e4])  # [A/m]


def lattice_sphere(radius_in_spacings):
    k = np.arange(-int(radius_in_spacings) - 1, int(radius_in_spacings) + 2)
    p = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3).astype(float)
    return p[np.linalg.norm(p, axis=1) <= radius_in_spacings] * S


def random_cloud(n, seed=0):
    """n particles at roughly one spacing apart (some closer: the regularisation is exercised)."""
    side = n ** (1 / 3)
    return np.random.default_rng(seed).random((n, 3)) * side * S


@pytest.fixture(scope="module")
def sphere():
    x = lattice_sphere(7.5)
    assert len(x) == 1791
    return x


def test_product_matches_dense_numpy():
    # float32 Taichi vs float64 numpy at N = 500: < 1e-4 relative (f32 sums of 500 terms ~1e-6)
    x = random_cloud(500, seed=1)
    h = np.random.default_rng(2).normal(size=(500, 3)) * 1e3
    solver = mz.solver_for(500)
    chi = 2.0
    assert solver.configure(x, 500, V, chi, S, None, 2.0 * S) == 500
    ref = chi * V * mz.dipole_sum_numpy(x, h, S)
    got = solver.dipole_sum(h)
    assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 1e-4
    assert np.abs(got - ref).max() / np.abs(ref).max() < 1e-4
    # the dense matrix is the same operator: A H = (1 + chi/3) H - chi V T H
    a = mz.dense_interaction_matrix(x, V, chi, S)
    assert np.allclose(a @ h.ravel(), ((1 + chi / 3) * h - ref).ravel(), rtol=1e-10, atol=1e-8)
    # neighbours-only product (cutoff 2 spacings) against the numpy cutoff sum
    ref_cut = chi * V * mz.dipole_sum_numpy(x, h, S, cutoff=2.0 * S)
    got_cut = solver.dipole_sum(h, use_cut=True)
    assert np.linalg.norm(got_cut - ref_cut) / np.linalg.norm(ref_cut) < 1e-4


def test_krylov_matches_direct_solve():
    # chi = 5 on a random cloud (pairs closer than a spacing included): GMRES to tol 1e-6
    # agrees with np.linalg.solve to ~1e-6 (float32 product)
    x = random_cloud(200, seed=3)
    b = mg.dipole_field(x, (0.0, 0.0, -0.01), (0.0, 0.0, 1.0))
    h_dense = mz.solve_dense(x, V, 5.0, b, S)
    h, info = magnetics.solve_magnetization(x, V, 5.0, b, tol=1e-6, return_info=True)
    assert info["converged"] and info["residual"] <= 1e-6
    assert np.linalg.norm(h - h_dense) / np.linalg.norm(h_dense) < 1e-5


@pytest.mark.parametrize("chi", [0.5, 1.0, 3.0, 5.0])
def test_sphere_of_particles_is_demagnetized(sphere, chi):
    # exact: H_in = 3 H0/(3 + chi), uniform, parallel to H0. Lattice sphere of 1791
    # particles: the mean over particles within 3 % (surface layer of the lattice sphere
    # gives +0.1 % at chi 0.5 ... +1.6 % at chi 5); without the -M/3 term it would be +33 %
    # at chi = 1 (M = chi H0), so the test tells the two apart
    h, info = magnetics.solve_magnetization(sphere, V, chi, H0, return_info=True)
    assert info["converged"]
    exact = 3 * H0[2] / (3 + chi)
    assert abs(h[:, 2].mean() / exact - 1) < 0.03
    assert np.abs(h[:, :2].mean(axis=0)).max() < 1e-3 * exact  # symmetric: no mean transverse field
    # the interior (r < R/2) is uniform to within 5 %: its bias (+0.2 % at chi 0.5, +4.2 % at
    # chi 5) comes from the staircase surface of the lattice and shrinks slowly with R
    inner = np.linalg.norm(sphere, axis=1) < 3.75 * S
    assert abs(h[inner, 2].mean() / exact - 1) < 0.05
    assert h[inner, 2].std() / exact < 0.02


@pytest.mark.parametrize("chi,m_over_h0", [(0.5, 0.4289), (1.0, 0.7520), (2.0, 1.2078)])
def test_sphere_matches_the_notes_independent_values(sphere, chi, m_over_h0):
    # docs/physics.md §5.4 quotes <M>/H0 on this same 1791-particle lattice sphere, computed
    # independently with a self-term (4 digits given): agree to the rounding (+-1e-4, plus 1e-4
    # for the tol)
    h = magnetics.solve_magnetization(sphere, V, chi, H0)
    assert chi * h[:, 2].mean() / H0[2] == pytest.approx(m_over_h0, abs=2e-4)


def test_fixed_point_fails_at_chi5_where_krylov_converges(sphere):
    # docs/physics.md §5.5: the fixed-point spectral radius passes 1 near chi ~ 2.5
    # (Clausius-Mossotti form)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        h, info = magnetics.solve_magnetization(sphere, V, 5.0, H0, method="fixed_point", max_iter=100, return_info=True)
    assert not info["converged"] and info["reason"]
    assert any("not converged" in str(x.message) for x in w)
    assert np.all(np.isfinite(h))
    hk, ik = magnetics.solve_magnetization(sphere, V, 5.0, H0, method="krylov", return_info=True)
    assert ik["converged"]
    # at small chi the paper's iteration converges to the same solution
    hf, i1 = magnetics.solve_magnetization(sphere, V, 0.5, H0, method="fixed_point", tol=1e-6, return_info=True)
    hk1 = magnetics.solve_magnetization(sphere, V, 0.5, H0, tol=1e-6)
    assert i1["converged"]
    assert np.linalg.norm(hf - hk1) / np.linalg.norm(hk1) < 1e-5


def test_neighbours_only_solves_the_truncated_system_and_misses_the_far_field():
    x = random_cloud(300, seed=4)
    h_cut_dense = mz.solve_dense(x, V, 3.0, H0, S, cutoff=2.0 * S)
    h_cut = magnetics.solve_magnetization(x, V, 3.0, H0, method="neighbours", tol=1e-6)
    assert np.linalg.norm(h_cut - h_cut_dense) / np.linalg.norm(h_cut_dense) < 1e-5
    h_all = mz.solve_dense(x, V, 3.0, H0, S)
    # "error 2" of the paper's Fig. 4: the truncated sum does not reach the all-pairs answer
    assert np.linalg.norm(h_cut - h_all) / np.linalg.norm(h_all) > 0.02


def test_coincident_particles_and_touching_magnet_give_finite_fields():
    # chi = 10, two particles exactly on top of each other, a bar magnet's pole inside the
    # cloud: the regularised T (1/r -> 1/max(r, s)) and the magnet core keep everything finite
    x = random_cloud(250, seed=5)
    x[1] = x[0]
    x[2] = x[0]
    bar = MagnetState("bar", tuple(x[10] - [0, 0, 0.01]), (0, 0, 1), 5.0, length=0.02)  # north pole on x[10]
    b = mg.external_field([bar], x)
    assert np.all(np.isfinite(b))
    h, info = magnetics.solve_magnetization(x, V, 10.0, b, return_info=True)
    assert info["converged"]
    assert np.all(np.isfinite(h))
    assert np.linalg.norm(h - mz.solve_dense(x, V, 10.0, b, S)) / np.linalg.norm(h) < 1e-4


def test_solver_on_taichi_fields_warm_start_and_nan_guard():
    # the engine's entry point: ti fields in, H and M = chi H fields out
    x = random_cloud(400, seed=6)
    n_max = 512
    xf = ti.Vector.field(3, ti.f32, shape=n_max)
    hf = ti.Vector.field(3, ti.f32, shape=n_max)
    xs = np.zeros((n_max, 3), np.float32)
    xs[:400] = x
    xf.from_numpy(xs)
    hs = np.zeros((n_max, 3), np.float32)
    hs[:400] = H0
    hf.from_numpy(hs)
    solver = mz.MagnetizationSolver(n_max)
    info = solver.solve(xf, 400, hf, V, 4.0, S)
    assert info["converged"] and info["iterations"] > 3 and info["seconds"] > 0
    h = solver.H.to_numpy()[:400]
    assert np.linalg.norm(h - mz.solve_dense(x, V, 4.0, H0, S)) / np.linalg.norm(h) < 1e-5
    assert np.allclose(solver.M.to_numpy()[:400], 4.0 * h, rtol=1e-6)
    # warm start from the previous solution: nothing left to do
    again = solver.solve(xf, 400, hf, V, 4.0, S)
    assert again["converged"] and again["iterations"] <= 1
    # a NaN in the applied field is reported, never propagated
    hs[7] = np.nan
    hf.from_numpy(hs)
    bad = solver.solve(xf, 400, hf, V, 4.0, S)
    assert not bad["converged"] and "non-finite" in bad["reason"]
    assert np.all(np.isfinite(solver.H.to_numpy()[:400]))
    ext = solver.solve(xf, 400, hf, V, 4.0, S, method="external")
    assert np.all(np.isfinite(solver.H.to_numpy()[:400]))
    assert not ext["converged"]


def test_convergence_history_krylov_beats_neighbours():
    x = lattice_sphere(4.5)  # 381 particles: dense reference
    rows_k = mz.convergence_history(x, V, 1.0, H0, "krylov", max_iter=15)
    rows_n = mz.convergence_history(x, V, 1.0, H0, "neighbours_fixed_point", max_iter=15)
    assert rows_k[0]["iteration"] == 0 and len(rows_k) >= 5
    assert rows_k[-1]["rmse_vs_reference"] < 1e-5
    assert all(r["seconds"] >= 0 for r in rows_k)
    # GMRES minimises the residual, so it falls monotonically -- in exact arithmetic. The true
    # residual is evaluated with a float32 all-pairs product (~380 terms a row), whose rounding
    # (eps_f32 ~ 6e-8 times a sum of that length) sets a floor that differs from CPU to CPU: there
    # it wanders by a few per cent. Above the floor: monotone within 0.1 %; at the floor: it stays there.
    res = [r["residual"] for r in rows_k]
    floor = 1e-6  # ~ 16 eps_f32: well above the product's rounding, well below the 1e-5 asserted above
    for a, b in zip(res, res[1:]):
        assert b <= a * (1 + 1e-3) or b < floor, (a, b)
    assert res[-1] < floor
    # neighbours-only never gets close (Fig. 4, error 2)
    assert min(r["rmse_vs_reference"] for r in rows_n) > 100 * rows_k[-1]["rmse_vs_reference"]


def test_solve_with_magnets_uses_the_magnet_set():
    # the engine path: MagnetSet -> H_ext field -> solve; same answer as numpy field + dense solve
    x = random_cloud(200, seed=8) + [0.0, 0.0, 0.005]
    coil = MagnetState("coil", (0.002, 0.003, -0.01), (0, 0, 1), 50.0, radius=0.01, turns=10)
    mags = mg.MagnetSet(2)
    mags.update([coil])
    xf = ti.Vector.field(3, ti.f32, shape=256)
    xs = np.zeros((256, 3), np.float32)
    xs[:200] = x
    xf.from_numpy(xs)
    solver = mz.MagnetizationSolver(256)
    info = solver.solve_with_magnets(xf, 200, mags, V, 2.0, S)
    assert info["converged"]
    ref = mz.solve_dense(x, V, 2.0, mg.external_field([coil], x), S)
    assert np.linalg.norm(solver.H.to_numpy()[:200] - ref) / np.linalg.norm(ref) < 1e-4


def test_public_operator_and_warm_start_api():
    # the operator and the solve as the report and the engine call them: configure -> apply /
    # dipole_sum on numpy (the dense matrix's product), solve on numpy arrays with an explicit x0,
    # reset / warm_state / set_warm_start
    x = random_cloud(300, seed=9)
    chi = 3.0
    b = mg.dipole_field(x, (0.0, 0.0, -0.01), (0.0, 0.0, 1.0))
    solver = mz.MagnetizationSolver(512)
    assert solver.configure(x, 300, V, chi, S) == 300
    h = np.random.default_rng(10).normal(size=(300, 3)) * 1e3
    a = mz.dense_interaction_matrix(x, V, chi, S)
    got = solver.apply(h)
    assert got.shape == (900,)
    assert np.linalg.norm(got - a @ h.ravel()) / np.linalg.norm(a @ h.ravel()) < 1e-5
    assert np.allclose(solver.dipole_sum(h).ravel(), (1 + chi / 3) * h.ravel() - got, rtol=1e-9, atol=1e-6)
    ref = mz.solve_dense(x, V, chi, b, S)
    m0 = solver.matvecs
    info = solver.solve(x, 300, b, V, chi, S, tol=1e-7, max_iter=100, warm_start=False)
    assert info["converged"] and info["residual_kind"] == "true"
    assert solver.matvecs - m0 == info["matvecs"]
    assert np.linalg.norm(solver.field_numpy() - ref) / np.linalg.norm(ref) < 1e-5
    w = solver.warm_state()
    assert np.allclose(w["h"], solver.field_numpy(), rtol=1e-6) and np.allclose(w["h_ext"], b)
    # warm: nothing left to do; reset: cold again, as many iterations as the first solve
    assert solver.solve(x, 300, b, V, chi, S, tol=1e-6, max_iter=100)["iterations"] == 0
    solver.reset()
    assert solver.warm_state() is None and not np.any(solver.H.to_numpy())
    cold = solver.solve(x, 300, b, V, chi, S, tol=1e-6, max_iter=100)
    assert cold["iterations"] > 3
    # an explicit warm start (the report's): the exact answer costs no iteration; x0 overrides it
    solver.set_warm_start(ref, b)
    assert solver.solve(x, 300, b, V, chi, S, tol=1e-6, max_iter=100)["iterations"] == 0
    again = solver.solve(x, 300, b, V, chi, S, tol=1e-6, max_iter=100, x0=b / (1 + chi / 3))
    assert again["iterations"] == cold["iterations"]


def test_loose_tolerance_trusts_the_gmres_estimate():
    # for tol >= TRUE_RESIDUAL_TOL a converged solve is not confirmed by one more product (the
    # estimate and the true residual differ by the float32 product's rounding, ~1e-6): one product
    # for the initial residual plus one per Krylov step, and the true residual still within tol
    x = random_cloud(400, seed=11)
    b = mg.dipole_field(x, (0.0, 0.0, -0.01), (0.0, 0.0, 1.0))
    solver = mz.MagnetizationSolver(512)
    for tol in (1e-4, 1e-3):
        info = solver.solve(x, 400, b, V, 2.0, S, tol=tol, max_iter=50, warm_start=False)
        assert info["converged"] and info["residual_kind"] == "estimate"
        assert info["matvecs"] == info["iterations"] + 1
        true = np.linalg.norm(b.ravel() - solver.apply(solver.field_numpy())) / np.linalg.norm(b)
        assert true <= tol * 1.01 + 1e-6, (tol, true, info["residual"])
    strict = solver.solve(x, 400, b, V, 2.0, S, tol=1e-6, max_iter=50, warm_start=False)
    assert strict["residual_kind"] == "true" and strict["matvecs"] == strict["iterations"] + 2
    confirmed = solver.solve(x, 400, b, V, 2.0, S, tol=1e-4, max_iter=50, warm_start=False, true_residual=True)
    assert confirmed["residual_kind"] == "true" and confirmed["matvecs"] == confirmed["iterations"] + 2


def test_magnet_set_upload_matches_the_closed_forms():
    # MagnetSet.update packs every magnet into one table (one kernel launch): the fields of a bar,
    # a coil and a dipole together, against the numpy closed forms
    states = [
        MagnetState("bar", (0.01, 0.0, -0.02), (0, 0, 1), 50.0, length=0.02),
        MagnetState("coil", (-0.01, 0.005, -0.015), (0, 1, 1), 20.0, radius=0.01, turns=5),
        MagnetState("dipole", (0.0, 0.02, -0.03), (1, 0, 1), 2.0),
    ]
    mags = mg.MagnetSet(4)
    mags.update(states)
    pts = random_cloud(64, seed=12) + [0.0, 0.0, 0.002]
    ref = mg.external_field(states, pts)
    got = mags.field_at(pts)
    assert np.abs(got - ref).max() / np.abs(ref).max() < 1e-4
    mags.update(states[:1])  # fewer magnets: the rest are off
    assert np.allclose(mags.field_at(pts), mg.external_field(states[:1], pts), rtol=1e-4, atol=1e-3)
